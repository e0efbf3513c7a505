"""Planning problems for the agent: start states from held-out play data, goal images, and the
reward of each method (geometric, progress, masked latent) as a potential.

Starts (:func:`held_out_starts`): states of held-out play episodes (the episode split of the
world model's training, ``train_test_split_episodes(E, held_out_fraction, split_seed)``), at
uniformly drawn steps ``t >= h`` (so a real history of ``h`` frames and actions exists), by a
documented seed. Each start brings the simulator state ``(qpos_t, qvel_t)`` (restored exactly),
the frames ``t − h + 1 … t`` and the actions that led to them.

A start file (:func:`save_starts`, :func:`load_starts`) fixes a drawn set for good: MJX is
chaotic over a 1,250-step play episode, so play data regenerated on another machine (or on a
GPU at all, whose reductions are not bit-reproducible) holds other states at the same episodes
and steps. The file keeps the states, histories and the draw's settings, with the SHA-256 of
the dataset's fields they came from, in one compressed ``.npz``.

Goal image (:func:`goal_image`): the T at the goal pose with the pusher where it is at the start
when that is clear of the goal T (more than its radius + 1 cm from the goal T's outline), else
at the board corner nearest the start's pusher that is clear. The image-conditioned rewards
compare with it; the geometric reward compares tracked poses with the goal poses directly.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
import numpy as np

from wpjax.agent.core import ValueFn, state_value
from wpjax.data import Dataset, train_test_split_episodes
from wpjax.sim.geometry import object_sdf

if TYPE_CHECKING:  # the task helpers take a scene; the budgets need no MuJoCo
    from wpjax.sim import Scene, SimState

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class StartSet:
    """Start states with their camera histories (host arrays, leading axis ``[B]``).

    Attributes:
        sim: :class:`~wpjax.sim.SimState` ``[B, ...]``.
        frames: uint8 ``[B, h, H, W, C]``, oldest first; the last is the start's frame.
        actions: ``[B, h, A]``, ``actions[:, i]`` led to ``frames[:, i]``.
        episode: ``[B]`` the held-out episode of each start.
        step: ``[B]`` its step in that episode.
        seed: the seed that drew them.
    """

    sim: SimState
    frames: np.ndarray
    actions: np.ndarray
    episode: np.ndarray
    step: np.ndarray
    seed: int

    def __len__(self) -> int:
        return int(self.episode.shape[0])

    def take(self, idx: np.ndarray) -> StartSet:
        """The starts at ``idx``."""
        idx = np.asarray(idx)
        return StartSet(
            sim=jax.tree.map(lambda x: np.asarray(x)[idx], self.sim),
            frames=self.frames[idx],
            actions=self.actions[idx],
            episode=self.episode[idx],
            step=self.step[idx],
            seed=self.seed,
        )


def held_out_starts(
    ds: Dataset,
    num: int,
    seed: int,
    history: int,
    held_out_fraction: float = 0.1,
    split_seed: int = 0,
) -> StartSet:
    """``num`` starts from the held-out episodes of ``ds`` (module docstring).

    Start ``i`` is episode ``held_out[e_i]`` at step ``t_i`` with ``(e, t)`` drawn by
    ``np.random.default_rng(seed)``: ``e`` uniform over held-out episodes, ``t`` uniform in
    ``[h, length − 1]``; without repeats of a pair.

    Raises:
        ValueError: when the dataset lacks a field or holds too few eligible steps.
    """
    from wpjax.sim import SimState  # the scene's state type (imports MuJoCo)

    for f in ("frames", "actions", "qpos", "qvel"):
        if not ds.has(f):
            raise ValueError(f"{ds.path}: the starts need field {f!r}, missing")
    if num < 1 or history < 1:
        raise ValueError(f"held_out_starts: num and history must be >= 1, got {num}, {history}")
    _, test = train_test_split_episodes(ds.num_episodes, held_out_fraction, split_seed)
    lengths = ds.episode_lengths[test]
    eligible = np.maximum(lengths - history, 0)  # steps t in [h, L - 1]
    if eligible.sum() < num:
        raise ValueError(f"{ds.path}: {eligible.sum()} eligible held-out steps for {num} starts")
    rng = np.random.default_rng(seed)
    chosen: set[tuple[int, int]] = set()
    while len(chosen) < num:
        e = int(rng.integers(len(test)))
        if eligible[e] == 0:
            continue
        chosen.add((e, int(rng.integers(history, lengths[e]))))
    pairs = sorted(chosen, key=lambda p: (p[0], p[1]))
    order = np.random.default_rng(seed + 1).permutation(len(pairs))  # not sorted by episode
    pairs = [pairs[i] for i in order]
    episode = np.array([test[e] for e, _ in pairs], np.int64)
    step = np.array([t for _, t in pairs], np.int64)
    g = ds.episode_starts[episode] + step  # global index of each start
    frames = np.stack([ds["frames"][i - history + 1 : i + 1] for i in g])
    actions = np.stack([ds["actions"][i - history : i] for i in g]).astype(np.float32)
    sim = SimState(qpos=np.asarray(ds["qpos"][g], np.float32),
                   qvel=np.asarray(ds["qvel"][g], np.float32))  # fmt: skip
    return StartSet(sim=sim, frames=frames, actions=actions, episode=episode, step=step, seed=seed)


STARTS_FORMAT = "wpjax-starts"
START_HISTORY = 4  # frames of history a start file's starts bring (the shipped world models')
_EXTRA = "extra_"  # the key prefix of save_starts' extra arrays
_START_FIELDS = {"frames": np.uint8, "actions": np.float32, "qpos": np.float32,
                 "qvel": np.float32, "episode": np.int64, "step": np.int64}  # fmt: skip


def save_starts(path, starts: StartSet, extra: dict[str, np.ndarray] | None = None,
                **meta: Any) -> Path:
    """Write ``starts`` to the start file ``path`` (``.npz``, atomically) with ``meta`` (JSON
    values: how they were drawn) next to the arrays; returns ``path``.

    ``extra``: more per-start arrays (leading axis ``[B]``; e.g. the goal state and frame of
    each push-chain problem), kept under their names and returned by :func:`load_starts` in
    ``meta["extra"]``.
    """
    import json

    from wpjax.fileio import atomic_path

    path = Path(path)
    if path.suffix != ".npz":
        raise ValueError(f"save_starts: {path} must end in .npz")
    extra = {k: np.asarray(v) for k, v in (extra or {}).items()}
    for k, v in extra.items():
        if v.ndim == 0 or v.shape[0] != len(starts):
            raise ValueError(f"save_starts: extra {k!r} has shape {v.shape}, not "
                             f"[{len(starts)}, …]")
    doc = dict(format=STARTS_FORMAT, version=1, seed=int(starts.seed), count=len(starts),
               history=int(starts.frames.shape[1]), extra=sorted(extra), **meta)  # fmt: skip
    arrays = dict(frames=starts.frames, actions=starts.actions, qpos=starts.sim.qpos,
                  qvel=starts.sim.qvel, episode=starts.episode, step=starts.step)  # fmt: skip
    arrays = {k: np.asarray(v, _START_FIELDS[k]) for k, v in arrays.items()}
    arrays |= {_EXTRA + k: v for k, v in extra.items()}
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez_compressed(f, meta=np.array(json.dumps(doc, sort_keys=True)), **arrays)
    return path


def save_drawn_starts(path, ds: Dataset, starts: StartSet, held_out_fraction: float,
                      split_seed: int, extra: dict[str, np.ndarray] | None = None,
                      **meta: Any) -> Path:
    """:func:`save_starts` for starts drawn from the dataset ``ds`` (by :func:`held_out_starts`
    or the like): the file records the episode split, the frames' resolution and the dataset
    (its path, metadata and the SHA-256 of each field), so that :func:`check_start_file` can
    tell a file of another scene, split or seed."""
    from wpjax.checkpoint import portable_path

    sha = {k: v["sha256"] for k, v in ds.meta["fields"].items()}
    return save_starts(path, starts, extra, held_out_fraction=held_out_fraction,
                       split_seed=split_seed, resolution=int(ds["frames"].shape[1]),
                       dataset=dict(path=portable_path(ds.path), sha256=sha,
                                    metadata=ds.metadata), **meta)  # fmt: skip


def check_start_file(path, starts: StartSet, meta: dict, *, seed: int, num: int,
                     held_out_fraction: float, split_seed: int, scene: str | None = None,
                     history: int | None = None) -> None:
    """Whether the start file ``path`` (``starts, meta`` from :func:`load_starts`) holds at
    least ``num`` starts drawn with ``seed`` on the episode split ``(held_out_fraction,
    split_seed)``, from play data of ``scene`` and with ``history`` frames (each checked when
    given; a file without the scene's record passes that check).

    Raises:
        ValueError: naming the file and the first setting that differs.
    """
    for key, want in (("held_out_fraction", held_out_fraction), ("split_seed", split_seed)):
        if meta.get(key) != want:
            raise ValueError(f"--{key.replace('_', '-')} {want} differs from the "
                             f"{meta.get(key)} of the start file {path}")  # fmt: skip
    if starts.seed != seed or len(starts) < num:
        raise ValueError(f"{path} holds {len(starts)} starts of seed {starts.seed}, not {num} "
                         f"of seed {seed}")  # fmt: skip
    drawn_in = ((meta.get("dataset") or {}).get("metadata") or {}).get("scene")
    if scene is not None and drawn_in not in (None, scene):
        raise ValueError(f"{path} holds {drawn_in} starts, not {scene} ones")
    if history is not None and starts.frames.shape[1] != history:
        raise ValueError(f"{path} holds histories of {starts.frames.shape[1]} frames, the world "
                         f"model needs {history} (the draw depends on it: save the starts "
                         f"again)")  # fmt: skip


def load_starts(path) -> tuple[StartSet, dict]:
    """``(starts, meta)`` of a start file written by :func:`save_starts`; ``meta["extra"]``
    holds its extra arrays by name (empty without).

    Raises:
        ValueError: naming the file and what is wrong (missing, not a start file, a field
            missing or of the wrong shape or dtype, non-finite states).
    """
    import json
    import zipfile

    from wpjax.sim import SimState

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"start file {path} does not exist")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise ValueError(f"start file {path} is not a readable .npz ({e})") from e
    try:
        meta = json.loads(str(arrays.pop("meta")))
    except (KeyError, ValueError) as e:
        raise ValueError(f"{path} is not a wpjax start file (no valid 'meta')") from e
    if not isinstance(meta, dict) or meta.get("format") != STARTS_FORMAT:
        raise ValueError(f"{path} is not a wpjax start file (its 'meta' is not one)")
    bad = [k for k in ("seed", "history", "count") if not isinstance(meta.get(k), int)]
    if bad:
        raise ValueError(f"start file {path}: its meta lacks integer {bad}")
    missing = sorted(set(_START_FIELDS) - set(arrays))
    if missing:
        raise ValueError(f"start file {path} lacks {missing}")
    n, h = len(arrays["episode"]), meta["history"]
    want = dict(frames=(n, h), actions=(n, h), qpos=(n,), qvel=(n,), episode=(n,), step=(n,))
    ndim = dict(frames=5, actions=3, qpos=2, qvel=2, episode=1, step=1)
    for k, lead in want.items():
        a = arrays[k]
        if a.dtype != _START_FIELDS[k] or a.shape[: len(lead)] != lead or a.ndim != ndim[k]:
            raise ValueError(f"start file {path}: {k} is {a.dtype} {a.shape}, expected "
                             f"{np.dtype(_START_FIELDS[k])} with leading axes {lead}")  # fmt: skip
    if n != meta.get("count") or not all(np.isfinite(arrays[k]).all()
                                         for k in ("actions", "qpos", "qvel")):  # fmt: skip
        raise ValueError(f"start file {path}: {n} starts against meta count "
                         f"{meta.get('count')}, or non-finite actions or states")  # fmt: skip
    extra = {k[len(_EXTRA):]: v for k, v in arrays.items() if k.startswith(_EXTRA)}
    if sorted(extra) != sorted(meta.get("extra", [])):
        raise ValueError(f"start file {path}: extra arrays {sorted(extra)} against meta "
                         f"{meta.get('extra', [])}")  # fmt: skip
    for k, v in extra.items():
        if v.ndim == 0 or v.shape[0] != n or (v.dtype.kind == "f" and not np.isfinite(v).all()):
            raise ValueError(f"start file {path}: extra {k!r} is {v.dtype} {v.shape}, expected "
                             f"leading axis {n} and finite values")  # fmt: skip
    meta["extra"] = extra
    sim = SimState(qpos=arrays["qpos"], qvel=arrays["qvel"])
    return StartSet(sim=sim, frames=arrays["frames"], actions=arrays["actions"],
                    episode=arrays["episode"], step=arrays["step"], seed=int(meta["seed"])), meta


def goal_image(scene: Scene, start: SimState, goal: Array | None = None) -> Array:
    """The goal frame of a start (module docstring): uint8 ``[H, W, C]``."""
    goal = scene.goal if goal is None else jnp.asarray(goal)
    c = scene.config
    clear = c.pusher_radius + 0.01
    lim = c.board_half - c.pusher_radius - 0.005
    here = scene.pusher(start)
    corners = jnp.array([[sx * lim, sy * lim] for sx in (-1, 1) for sy in (-1, 1)])
    cands = jnp.concatenate([here[None], corners[jnp.argsort(
        jnp.linalg.norm(corners - here, axis=-1))]])  # fmt: skip
    d, _ = object_sdf(scene.table, scene.n_objects, cands, goal, jnp.zeros(2))  # [n_obj, 5]
    ok = jnp.min(d, axis=0) > clear
    pusher = cands[jnp.argmax(ok)]
    return scene.render(scene.state_from_poses(goal, pusher))


def turned_goal_images(scene: Scene, start: SimState, goal: Array, turns: Array) -> Array:
    """:func:`goal_image` of ``goal`` poses ``[n_objects, 3]`` with object 0 turned about its
    centre of mass by each yaw offset of ``turns`` ``[K]`` (rad): uint8 ``[K, H, W, C]``. The
    pusher is placed for each turned pose as :func:`goal_image` places it (jit- and
    vmap-able)."""
    turns = jnp.asarray(turns, jnp.float32)
    moves = jnp.zeros((turns.shape[0], 3), jnp.float32).at[:, 2].set(turns)
    return moved_goal_images(scene, start, goal, moves)


def dataset_turner(ds: Dataset, option: str) -> Callable[..., np.ndarray]:
    """``turn(qpos [B, nq], offsets [B, K], yaw_from=None) -> uint8 [B, K, H, W, C]`` for a
    push-T dataset: each state's :func:`turned_goal_images` (the T turned about its centre of
    mass by each yaw offset, rad; jitted), with ``yaw_from`` ``[B, nq]`` the T first given that
    state's yaw. The training scripts' turned-frame objectives render with it.

    Raises:
        DatasetError: the dataset lacks ``qpos`` or its scene is not push-T (the message names
            ``option``, the setting that asked for it).
    """
    from wpjax.data import DatasetError
    from wpjax.sim import make_scene

    scene_name = ds.metadata.get("scene")
    if scene_name != "push_t" or not ds.has("qpos"):
        raise DatasetError(f"{ds.path}: {option} turns the T of a push_t dataset with field "
                           f"'qpos'; this one has scene {scene_name!r} and fields "
                           f"{sorted(ds.fields)}")  # fmt: skip
    scene = make_scene("push_t", **ds.metadata["scene_config"])

    def one(qpos, offsets, yaw_qpos):
        state = scene.set_state(None, qpos)
        poses = scene.poses(state)
        poses = poses.at[0, 2].set(scene.poses(scene.set_state(None, yaw_qpos))[0, 2])
        return turned_goal_images(scene, state, poses, offsets)

    render = jax.jit(jax.vmap(one))

    def turn(qpos, offsets, yaw_from=None):
        qpos = np.asarray(qpos, np.float32)
        yaw_qpos = qpos if yaw_from is None else np.asarray(yaw_from, np.float32)
        return np.asarray(render(qpos, np.asarray(offsets, np.float32), yaw_qpos))

    return turn


def random_turns(rng: np.random.Generator, batch: int, turns: int) -> np.ndarray:
    """Yaw offsets ``[batch, turns]`` for the turned-frame objectives: the first 0, the others
    uniform in [−π, π)."""
    offsets = rng.uniform(-np.pi, np.pi, (batch, turns)).astype(np.float32)
    offsets[:, 0] = 0.0
    return offsets


def moved_goal_images(scene: Scene, start: SimState, goal: Array, moves: Array) -> Array:
    """:func:`goal_image` of ``goal`` poses ``[n_objects, 3]`` with object 0 moved by each row
    ``(dx, dy, dyaw)`` of ``moves`` ``[K, 3]`` (m, m, rad; the turn about its centre of mass):
    uint8 ``[K, H, W, C]``, the pusher placed as :func:`goal_image` places it (jit- and
    vmap-able)."""
    goal = jnp.asarray(goal, jnp.float32)
    moves = jnp.asarray(moves, jnp.float32)
    if moves.ndim != 2 or moves.shape[-1] != 3:
        raise ValueError(f"moves must be [K, 3] (dx, dy, dyaw), got shape {moves.shape}")
    moved = jnp.broadcast_to(goal, (moves.shape[0], *goal.shape)).at[:, 0].add(moves)
    return jax.vmap(lambda g: goal_image(scene, start, g))(moved)


@dataclasses.dataclass(frozen=True, eq=False)
class RewardMethod:
    """One reward of the table as the agent needs it.

    Attributes:
        name: the method's name (``"geometric"``, ``"progress"``, ``"latent_masked"``).
        value_fn: ``φ(params, frames [T, H, W, C], goal) -> [T]``.
        params: the reward's parameters.
        goal_fn: ``goal_fn(params, start_frame [H, W, C], goal_frame [H, W, C], goal_poses)``
            → the goal pytree ``value_fn`` takes (computed once per problem); with
            :func:`run_method`'s ``goal_extra``, that problem's slice of it is a fifth argument.
    """

    name: str
    value_fn: ValueFn
    params: Any
    goal_fn: Callable[[Any, Array, Array, Array], Any]


def geometric_method(tracker, tracker_params, config=None) -> RewardMethod:
    """The pose tracker's geometric reward; the goal is the goal poses."""
    from wpjax.rewards import GeometricRewardConfig, geometric_reward

    reward = geometric_reward(tracker, config or GeometricRewardConfig())
    return RewardMethod(
        "geometric",
        state_value(reward, 2),
        tracker_params,
        lambda p, start, goal_frame, goal_poses: jnp.asarray(goal_poses, jnp.float32),
    )


def progress_method(progress, progress_params) -> RewardMethod:
    """The progress (video) reward; the goal is the start frame and the goal frame."""
    from wpjax.rewards import ProgressGoal

    return RewardMethod(
        "progress",
        state_value(progress.reward, 2),
        progress_params,
        lambda p, start, goal_frame, goal_poses: ProgressGoal(start=start, goal=goal_frame),
    )


def latent_masked_method(encode, encoder_params, scene: Scene) -> RewardMethod:
    """The masked latent distance (objects only: the pusher is masked out); the goal is the
    embedding of the masked goal frame."""
    from wpjax.rewards import LatentRewardConfig, latent_reward, scene_segmenter

    reward = latent_reward(encode, LatentRewardConfig(masked=True),
                           scene_segmenter(scene.object_names))  # fmt: skip
    return RewardMethod(
        "latent_masked",
        state_value(reward, 2),
        encoder_params,
        lambda p, start, goal_frame, goal_poses: reward.embed(p, goal_frame[None])[0],
    )


REWARDS = ("geometric", "progress", "latent_masked")


def load_method(reward: str, checkpoint, scene: Scene) -> RewardMethod:
    """One of :data:`REWARDS` from its checkpoint: the pose tracker's for ``"geometric"``, the
    progress reward's for ``"progress"``, the latent encoder's for ``"latent_masked"``.

    Raises:
        ValueError: for another name; the loaders' errors for a missing or corrupt checkpoint.
    """
    if reward == "geometric":
        from wpjax.rewards import GeometricRewardConfig, load_tracker

        tracker, params = load_tracker(checkpoint)
        cfg = GeometricRewardConfig(action_limit=float(scene.action_limit))
        return geometric_method(tracker, params, cfg)
    if reward == "progress":
        from wpjax.rewards import load_progress

        progress, params, _ = load_progress(checkpoint)
        return progress_method(progress, params)
    if reward == "latent_masked":
        from wpjax.rewards import load_encoder

        encode, params = load_encoder(checkpoint)
        return latent_masked_method(encode, params, scene)
    raise ValueError(f"unknown reward {reward!r}; expected one of {REWARDS}")


def _budgets():
    from wpjax.planning.oracle_settings import PlannerBudgets

    default = PlannerBudgets(expansions=32, replan_threshold=0.08, max_replans=4)
    tiny = PlannerBudgets(
        children=3, expansions=3, sim_rollouts=1, sim_horizon=1, max_depth=2, mpc_samples=4,
        mpc_zero_mean=0, mpc_elites=2, mpc_iterations=1, max_steps=16, max_replans=1,
        replan_threshold=0.08,
    )  # fmt: skip
    return default, tiny


AGENT_BUDGETS, TINY_AGENT_BUDGETS = _budgets()
"""The agent's MCTS + MPC budgets: the oracle's (:mod:`wpjax.planning.oracle_settings`) with 32
expansions instead of 48 (each world-model step is 3 U-Net calls), at most 5 plans, and a drift
threshold of 0.08 RMS image difference ([0, 1] units: about what a T displaced by a few cm
changes in a 64-px frame); and CPU-check sizes."""


def run_method(scene: Scene, world_model, wm_params, prior, prior_params,
               method: RewardMethod, starts: StartSet, goal_poses, goal_frames, budgets,
               key: Array, min_plan_return: float | None = 0.0,
               goal_extra: Any = None, verbose: bool = True,
               mesh: Any = None, compiled: dict | None = None,
               compile_only: bool = False) -> tuple[Any, float, float]:
    """The agent with ``method``'s reward on a batch of problems, closed loop on ``scene``.

    Problem ``b`` starts at ``starts[b]`` and aims at ``goal_poses[b]`` (``[n_bodies, 3]``)
    shown by ``goal_frames[b]`` (uint8; ``None``: :func:`goal_image` of the goal poses).
    ``goal_extra`` (a pytree with leading ``[B]``, or ``None``) carries what else a problem's
    goal needs, e.g. which objects it is about; ``method.goal_fn`` gets ``goal_extra[b]``.
    ``verbose`` prints a line before compiling and before running: the batch is one jitted
    computation, so nothing is reported while it runs (minutes on a CPU). ``mesh`` splits the
    batch over its devices (:func:`wpjax.parallel.planning_mesh`; ``None``: one device).
    ``compiled``: a dict that keeps the compiled agent by batch size, for the next call with
    the same models, method, budgets and batch size (e.g. the slices of one evaluation); it
    is then not compiled again, and ``compile_s`` is 0. ``compile_only`` compiles into
    ``compiled`` and runs nothing (episode ``None``, ``wall_s`` 0): only the shapes and dtypes
    of the parameters count then, so a program compiled with a model's initial parameters
    (e.g. while it trains) runs the trained ones of the same config.

    Returns:
        ``(episode, compile_s, wall_s)``: the :class:`~wpjax.agent.AgentEpisode` on the host
        (leading ``[B]``), the compile time and the run time without it.
    """
    import time

    if compile_only and compiled is None:
        raise ValueError("run_method: compile_only needs a `compiled` dict to keep the program")
    from wpjax.agent.core import Agent, AgentConfig, AgentParams
    from wpjax.agent.episode import run_agent
    from wpjax.planning.oracle_settings import planner_configs

    limit = float(scene.action_limit)
    agent = Agent(world_model, prior, method.value_fn, AgentConfig(action_limit=limit))
    params = AgentParams(world_model=wm_params, prior=prior_params, reward=method.params)
    mcts, runner = planner_configs(budgets, limit)
    goal_poses = jnp.asarray(goal_poses, jnp.float32)
    if goal_frames is None:
        sims = jax.tree.map(jnp.asarray, starts.sim)
        goal_frames = jax.jit(jax.vmap(lambda s, g: goal_image(scene, s, g)))(sims, goal_poses)

    def env_start(sim, frames, actions, g_poses, g_frame, extra):
        more = () if goal_extra is None else (extra,)
        g = method.goal_fn(method.params, frames[-1], g_frame, g_poses, *more)
        return agent.env_state(scene, params, sim, frames, actions, g)

    extra = None if goal_extra is None else jax.tree.map(jnp.asarray, goal_extra)
    env = jax.jit(jax.vmap(env_start))(
        jax.tree.map(jnp.asarray, starts.sim), jnp.asarray(starts.frames),
        jnp.asarray(starts.actions), goal_poses, jnp.asarray(goal_frames), extra)  # fmt: skip
    b = int(goal_poses.shape[0])
    program, compile_s = (compiled or {}).get(b), 0.0
    if program is None:
        if verbose:
            where = "" if mesh is None else f" split over {mesh.devices.size} devices"
            print(f"agent: compiling for a batch of {b} problems{where}", flush=True)
        t0 = time.perf_counter()
        program = run_agent.lower(agent, scene, params, env, mcts, None, runner, key,
                                  min_plan_return=min_plan_return, mesh=mesh).compile()
        compile_s = time.perf_counter() - t0
        if compiled is not None:
            compiled[b] = program
    if compile_only:
        return None, compile_s, 0.0
    if verbose:
        print(f"agent: compiled in {compile_s:.1f} s; running the {b} problems as one jitted "
              f"batch (no progress is reported inside it)", flush=True)  # fmt: skip
    t0 = time.perf_counter()
    ep = jax.device_get(jax.block_until_ready(program(params, env, key)))
    return ep, compile_s, time.perf_counter() - t0


__all__ = [
    "AGENT_BUDGETS",
    "REWARDS",
    "START_HISTORY",
    "STARTS_FORMAT",
    "TINY_AGENT_BUDGETS",
    "RewardMethod",
    "StartSet",
    "check_start_file",
    "dataset_turner",
    "geometric_method",
    "goal_image",
    "held_out_starts",
    "latent_masked_method",
    "load_method",
    "load_starts",
    "moved_goal_images",
    "progress_method",
    "random_turns",
    "run_method",
    "save_drawn_starts",
    "save_starts",
    "turned_goal_images",
]
