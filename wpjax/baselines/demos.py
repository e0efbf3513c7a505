r"""Oracle demonstrations for behaviour cloning: MCTS + CEM-MPC on the true push-T simulator.

    python -m wpjax.baselines.demos --num 100 --seed 200 --out data/push_t_demos
    python -m wpjax.baselines.demos --tiny --num 2 --out runs/push_t_demos_tiny    # CPU check

The demonstrator is the oracle of :mod:`wpjax.planning.oracle` (MCTS plans on the MJX scene
itself with the ground-truth pose reward, CEM-MPC tracks them closed loop, re-planning on
drift), run by :func:`wpjax.planning.oracle_loop.run_oracle`. Only successful episodes become
demonstrations.

Starts (documented, fixed): start ``i`` is ``scene.reset(jax.random.split(PRNGKey(--seed),
--max-starts)[i])``; rounds of ``--round-size`` consecutive starts run as one jitted,
``vmap``-ped call, until ``--num`` episodes succeeded or the pool is used up. The default seed
is :data:`DEMO_START_SEED` (200); the seeds of the evaluation starts are refused: 0
(``eval/oracle_push_t.py``) and :data:`wpjax.baselines.rollout.EVAL_START_SEED` (100, the BC
evaluation of ``eval/baselines_push_t.py``), so no demonstration starts where an evaluation
does. Planner keys: round ``r`` uses ``fold_in(PRNGKey(--plan-seed), r)``, split per start.

Success criterion (``--success-cm``, ``--success-yaw``; default 2.5 cm and 0.3 rad, the
strictest threshold of the push-T table, so the demonstrations show the precision the table
asks for): the T's centre of mass within 2.5 cm of the goal's and its yaw within 0.3 rad,
after some executed action. The oracle is told to stop at that criterion (``stop_pos_m``). An
episode is **trimmed** at the first state that meets it (state ``j``, reached by action
``j − 1``) and followed by a **hold** of ``--hold`` steps (default 8, one Diffusion-Policy
action horizon, 1.44 s) of zero actions simulated from there: the pusher stops and the T
stays, so a policy also learns to stop at the goal. Episodes that never meet the criterion are
dropped. ``held_success`` in the metadata says whether the T still met it at the end of the
hold.

Dataset (the play format of :mod:`wpjax.data`, ``meta.json`` ``"kind": "demos"``): per step
``t`` of an episode of ``j + hold + 1`` steps, ``frames`` (rendered from state ``t``),
``actions`` (the action taken after frame ``t``: the oracle's for ``t < j``, zeros after),
``qpos``, ``qvel``, ``poses`` and ``contact``; ``scene.step(state_t, action_t)`` reproduces
state ``t + 1``. Metadata: scene, config, dt, action limit, resolution, seeds, criterion, hold,
oracle settings and one record per episode (``start_index``, ``success_step`` = ``j``,
``held_success``, start errors). At most ``--num`` episodes are written, the successful ones
of the lowest start indices.

Resuming: each finished round is kept under ``--work-dir`` (default ``<out>.work``; states and
actions only, frames are rendered at the end) with the settings it was made with; a re-run
with the same settings skips finished rounds (the 10-minute slots of a GPU box), a different
setting is an error, except ``--round-size`` and ``--max-replans``, which later rounds may
change (:data:`PER_ROUND`: each round file records its own, and the dataset's ``rounds``
metadata lists them). Round ``r`` takes the starts after those of the rounds before it. A
round runs until its slowest episode ends, one full-batch search per segment, so a few
episodes that keep re-planning set its length: a lower ``--max-replans`` shortens it and drops
only the episodes that would have needed more plans. The work directory is removed once the
dataset is written, unless ``--keep-work``: it is small (states and actions, ~1 MB a round),
so it can travel between machines where the rendered dataset cannot, and a run with it
finished renders and writes the dataset in a minute.

Cost (the oracle budgets of ``eval/oracle_push_t.py``; every budget is a flag; an estimate for
one H100, not a measurement): MJX is latency-bound there (~20 ms a control step at batch 512,
~32 ms at 1024, ``bench_sim_gpu.json``). A round of 64 problems searches with 512 children
and 1024 rollouts in flight: an MCTS plan (48 iterations of 8 + 16 sequential steps) takes
~30 s, at most 10 plans an episode, and the MPC adds ~12 sequential steps per 2 executed
(~1 min over 300 steps): about 6–7 minutes a round after a compile of 1–2 minutes, so one
round fits a 10-minute slot (the default ``--round-size 64``); re-run the same command until
it writes the dataset. A 2-core CPU takes minutes per round even with ``--tiny``.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import shutil
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh

import wpjax  # noqa: F401  (XLA flags before JAX starts)
from wpjax.baselines.rollout import EVAL_START_SEED
from wpjax.data.writer import DatasetWriter
from wpjax.fileio import atomic_path
from wpjax.parallel import add_devices_flag, mesh_from_args
from wpjax.planning import MCTSConfig, RunnerConfig
from wpjax.planning.oracle import OracleConfig
from wpjax.planning.oracle_loop import run_oracle
from wpjax.planning.oracle_settings import (
    DEFAULT_BUDGETS,
    OracleBudgets,
    Progress,
    add_budget_flags,
    budgets_from_args,
    oracle_configs,
)
from wpjax.sim import Scene, SimState, make_scene
from wpjax.sim.metrics import pose_errors

DEMO_START_SEED = 200
"""Seed of the demonstration starts (differs from every evaluation's start seed)."""
ORACLE_EVAL_SEED = 0
"""Seed of the starts of ``eval/oracle_push_t.py``."""
RESERVED_SEEDS = {ORACLE_EVAL_SEED: "eval/oracle_push_t.py",
                  EVAL_START_SEED: "eval/baselines_push_t.py"}  # fmt: skip


@dataclasses.dataclass(frozen=True)
class DemoCriterion:
    """What a demonstration must show and how it ends.

    Attributes:
        pos_m: position error (m) of the T's centre of mass the episode must get below.
        yaw_rad: yaw error (rad) it must get below at the same step.
        hold_steps: zero-action steps appended after the first successful state.
    """

    pos_m: float = 0.025
    yaw_rad: float = 0.3
    hold_steps: int = 8

    def __post_init__(self) -> None:
        if not self.pos_m > 0 or not self.yaw_rad > 0 or self.hold_steps < 0:
            raise ValueError(f"DemoCriterion needs pos_m > 0, yaw_rad > 0, hold_steps >= 0: {self}")


def demo_configs(
    b: OracleBudgets, action_limit: float, criterion: DemoCriterion | None = None
) -> tuple[MCTSConfig, RunnerConfig, OracleConfig]:
    """The oracle's settings for ``b`` (:func:`~wpjax.planning.oracle_settings.oracle_configs`);
    with a ``criterion`` the oracle stops an episode once it is met."""
    if criterion is None:
        return oracle_configs(b, action_limit)
    return oracle_configs(b, action_limit, criterion.pos_m, criterion.yaw_rad)


RoundRunner = Callable[[Scene, SimState, jax.Array], Any]
"""``runner(scene, starts [B], key) -> log`` for one round; the log has ``actions [B, S, A]``,
``qpos [B, S, nq]``, ``qvel [B, S, nv]`` (the state *after* each action) and ``num_steps
[B]`` (steps executed; later entries are ignored), e.g. an
:class:`~wpjax.planning.oracle_loop.OracleEpisode`."""


def oracle_runner(budgets: OracleBudgets, criterion: DemoCriterion,
                  progress: Progress | None = None, mesh: Mesh | None = None) -> RoundRunner:
    """The round runner of the oracle demonstrator (``run_oracle`` with ``budgets``; a round's
    starts split over ``mesh``'s devices, :func:`wpjax.parallel.planning_mesh`)."""

    def run(scene: Scene, starts: SimState, key: jax.Array):
        mcts, runner, oracle = demo_configs(budgets, float(scene.action_limit), criterion)
        if progress is not None:
            progress.start(int(starts.qpos.shape[0]) * runner.max_steps)
        return run_oracle(scene, starts, mcts, None, runner, key, oracle, progress_fn=progress,
                          mesh=mesh)  # fmt: skip

    return run


# --------------------------------------------------------------------------- trimming


def _finish_one(scene: Scene, criterion: DemoCriterion, start: SimState, actions, qpos, qvel, n):
    """Trim one logged episode at its first successful state and append the hold.

    Returns fixed-size ``[S + 1 + H]`` arrays (``H = max(hold, 1)``) of the states before each
    step and the actions, plus ``success_step`` (−1: never) and ``held`` (the criterion still
    met at the end of the hold).
    """
    s, h = actions.shape[0], max(criterion.hold_steps, 1)
    q = jnp.concatenate([start.qpos[None], qpos.astype(start.qpos.dtype)])  # [S + 1, nq]
    v = jnp.concatenate([start.qvel[None], qvel.astype(start.qvel.dtype)])
    goal = scene.goal[0]

    def ok(qp):
        pos, yaw = pose_errors(scene.poses(SimState(qp, v[0]))[0], goal)
        return (pos < criterion.pos_m) & (yaw < criterion.yaw_rad)

    t = jnp.arange(s + 1)
    hit = jax.vmap(ok)(q) & (t >= 1) & (t <= n)  # state t is reached by action t - 1
    found = jnp.any(hit)
    j = jnp.where(found, jnp.argmax(hit), 0)

    def hold_step(state, a):
        new = scene.step(state, a)
        return new, new

    _, held = jax.lax.scan(hold_step, SimState(q[j], v[j]), jnp.zeros((h, actions.shape[1])))
    idx = jnp.arange(s + 1 + h)
    from_log = (idx <= j)[:, None]
    k = jnp.clip(idx - j - 1, 0, h - 1)
    out_q = jnp.where(from_log, q[jnp.clip(idx, 0, s)], held.qpos[k])
    out_v = jnp.where(from_log, v[jnp.clip(idx, 0, s)], held.qvel[k])
    out_a = jnp.where((idx < j)[:, None], actions[jnp.clip(idx, 0, s - 1)], 0.0)
    last = held.qpos[criterion.hold_steps - 1] if criterion.hold_steps else q[j]
    return dict(qpos=out_q, qvel=out_v, actions=out_a.astype(jnp.float32),
                success_step=jnp.where(found, j, -1), held=found & ok(last))  # fmt: skip


_FINISH_CACHE: dict = {}


def finish_round(scene: Scene, criterion: DemoCriterion, starts: SimState, log: Any) -> dict:
    """:func:`_finish_one` over a round (one jitted, ``vmap``-ped call); host arrays."""
    fn = _FINISH_CACHE.get((scene, criterion))
    if fn is None:
        one = lambda *a: _finish_one(scene, criterion, *a)  # noqa: E731
        fn = _FINISH_CACHE[(scene, criterion)] = jax.jit(jax.vmap(one))
    out = fn(starts, jnp.asarray(log.actions), jnp.asarray(log.qpos), jnp.asarray(log.qvel),
             jnp.asarray(log.num_steps))  # fmt: skip
    return jax.device_get(out)


def kept_episodes(finished: dict, hold_steps: int, first_index: int) -> list[dict]:
    """Successful episodes of a finished round, trimmed to ``success_step + hold + 1`` steps."""
    eps = []
    for b, j in enumerate(np.asarray(finished["success_step"])):
        if j < 0:
            continue
        n = int(j) + hold_steps + 1
        eps.append(dict(start_index=first_index + b, success_step=int(j),
                        held_success=bool(finished["held"][b]),
                        qpos=finished["qpos"][b, :n], qvel=finished["qvel"][b, :n],
                        actions=finished["actions"][b, :n]))  # fmt: skip
    return eps


# --------------------------------------------------------------------------- rounds on disk


# Settings that may change between the rounds of one work directory: how many starts a round
# batches and how many re-plans an episode may use. Neither changes an episode that succeeds
# within the plans it got (segment ``j`` plans with ``fold_in(key, j)``, whatever the cap, and
# the ``vmap``-ped episodes do not interact), so a round run with fewer re-plans only drops
# the episodes that needed more; each round file records its own values.
PER_ROUND = ("round_size", "max_replans")


def _save_round(path: Path, eps: list[dict], tried: int, wall_s: float, first: int,
                round_size: int, max_replans: int) -> None:
    arrays = {"tried": np.int64(tried), "wall_s": np.float64(wall_s), "first": np.int64(first),
              "round_size": np.int64(round_size), "max_replans": np.int64(max_replans),
              "lengths": np.asarray([len(e["actions"]) for e in eps], np.int64)}  # fmt: skip
    for k in ("start_index", "success_step", "held_success"):
        arrays[k] = np.asarray([e[k] for e in eps])
    for k in ("qpos", "qvel", "actions"):
        arrays[k] = np.concatenate([e[k] for e in eps]) if eps else np.zeros((0, 1), np.float32)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez(f, **arrays)


def _load_round(path: Path, legacy: dict) -> tuple[list[dict], dict]:
    """The episodes of a round file and its record (``first`` start, ``tried``, ``wall_s``,
    ``round_size``, ``max_replans``); files written before rounds recorded their own layout
    take it from ``legacy`` (the work directory's first settings and the round's index)."""
    try:
        with np.load(path) as z:
            bounds = np.concatenate([[0], np.cumsum(z["lengths"])])
            eps = [dict(start_index=int(z["start_index"][i]),
                        success_step=int(z["success_step"][i]),
                        held_success=bool(z["held_success"][i]),
                        **{k: z[k][bounds[i] : bounds[i + 1]] for k in ("qpos", "qvel", "actions")})
                   for i in range(len(z["lengths"]))]  # fmt: skip
            rec = {k: (int(z[k]) if k in z else legacy[k])
                   for k in ("first", "round_size", "max_replans")}  # fmt: skip
            rec.update(tried=int(z["tried"]), wall_s=float(z["wall_s"]))
    except (OSError, KeyError, ValueError) as e:
        raise ValueError(f"{path}: not a readable demonstration round ({e}); remove it to "
                         "plan that round again") from e  # fmt: skip
    return eps, rec


def _stable(settings: dict) -> dict:
    """``settings`` without the :data:`PER_ROUND` ones (the work directory's identity)."""
    out = {k: v for k, v in settings.items() if k not in PER_ROUND}
    if "budgets" in out:
        out["budgets"] = {k: v for k, v in out["budgets"].items() if k not in PER_ROUND}
    return out


def _check_work_dir(work: Path, settings: dict) -> dict:
    """Checks (or writes) ``work/settings.json``; returns the settings it was first made with
    (their :data:`PER_ROUND` values describe round files that predate per-round records)."""
    file = work / "settings.json"
    if file.is_file():
        old = json.loads(file.read_text())
        a, b = _stable(old), _stable(settings)
        if a != b:
            changed = sorted(k for k in a.keys() | b.keys() if a.get(k) != b.get(k))
            raise ValueError(
                f"{work}: holds rounds made with different settings ({', '.join(changed)}); "
                "remove it or pass another --work-dir"
            )
        return old
    work.mkdir(parents=True, exist_ok=True)
    with atomic_path(file) as tmp:
        tmp.write_text(json.dumps(settings, indent=2) + "\n")
    return settings


# --------------------------------------------------------------------------- the dataset


def _render_all(scene: Scene, qpos: np.ndarray, qvel: np.ndarray, block: int = 2048) -> dict:
    """Frames, poses and contacts of ``N`` states, rendered in fixed-size jitted blocks."""

    @jax.jit
    def one_block(q, v):
        def obs(qp, qv):
            st = SimState(qp, qv)
            return scene.render(st), scene.poses(st), scene.contacts(st)

        return jax.vmap(obs)(q, v)

    n = len(qpos)
    block = min(block, n)
    out = {"frames": [], "poses": [], "contact": []}
    for i in range(0, n, block):
        q, v = qpos[i : i + block], qvel[i : i + block]
        pad = block - len(q)
        if pad:  # the last block is run at full size (one compile) and cut
            q, v = np.concatenate([q, np.repeat(q[-1:], pad, 0)]), np.concatenate(
                [v, np.repeat(v[-1:], pad, 0)])
        f, p, c = jax.device_get(one_block(jnp.asarray(q), jnp.asarray(v)))
        for k, x in zip(out, (f, p, c), strict=True):
            out[k].append(x[: block - pad])
    return {k: np.concatenate(v) for k, v in out.items()}


def write_demos(out: Path, scene: Scene, eps: list[dict], metadata: dict,
                overwrite: bool = False) -> Path:
    """Render the kept episodes and write them as one dataset (atomically)."""
    qpos = np.concatenate([e["qpos"] for e in eps]).astype(np.float32)
    qvel = np.concatenate([e["qvel"] for e in eps]).astype(np.float32)
    obs = _render_all(scene, qpos, qvel)
    fields = {
        "frames": (scene.image_shape, np.uint8),
        "actions": ((scene.action_dim,), np.float32),
        "qpos": ((scene.nq,), np.float32),
        "qvel": ((scene.nv,), np.float32),
        "poses": ((scene.n_bodies, 3), np.float32),
        "contact": ((scene.n_objects,), np.bool_),
    }
    lengths = [len(e["actions"]) for e in eps]
    with DatasetWriter(out, fields, lengths, metadata, overwrite=overwrite) as w:
        w.write_all("frames", obs["frames"])
        w.write_all("poses", obs["poses"])
        w.write_all("contact", obs["contact"])
        w.write_all("qpos", qpos)
        w.write_all("qvel", qvel)
        w.write_all("actions", np.concatenate([e["actions"] for e in eps]))
    return out


def make_demos(
    out: str | Path,
    num: int,
    seed: int = DEMO_START_SEED,
    *,
    resolution: int = 64,
    round_size: int = 64,
    max_starts: int | None = None,
    plan_seed: int = 1,
    budgets: OracleBudgets = DEFAULT_BUDGETS,
    criterion: DemoCriterion = DemoCriterion(),
    work_dir: str | Path | None = None,
    keep_work: bool = False,
    overwrite: bool = False,
    runner: RoundRunner | None = None,
    reset_fn: Callable[[jax.Array], SimState] | None = None,
    scene: Scene | None = None,
    verbose: bool = True,
    mesh: Mesh | None = None,
) -> Path:
    """Run the demonstrator and write at most ``num`` successful episodes to ``out``.

    Args:
        out: dataset directory to create.
        num: demonstrations wanted.
        seed: seed of the start pool (see the module docstring; evaluation seeds are refused).
        resolution: frame size.
        round_size: starts per batched oracle call.
        max_starts: size of the start pool (default ``4 · num``, at least one round).
        plan_seed: seed of the planner keys.
        budgets: oracle budgets.
        criterion: success criterion and hold.
        work_dir: where finished rounds are kept (default ``<out>.work``).
        keep_work: keep the work directory after writing the dataset.
        overwrite: replace an existing dataset at ``out``.
        runner: round runner (default: the oracle with ``budgets``); tests pass a scripted one.
        reset_fn: start sampler ``key -> SimState`` (default ``scene.reset``).
        scene: the scene (default ``make_scene("push_t", resolution=resolution)``).
        verbose: print progress.
        mesh: split each round over this mesh's devices (the default runner only; the same
            episodes as on one device).

    Returns:
        The dataset path.

    Raises:
        ValueError: bad arguments, a work directory made with other settings, or no episode
            succeeded.
        FileExistsError: ``out`` exists and ``overwrite`` is False.
    """
    out = Path(out)
    max_starts = max(4 * num, round_size) if max_starts is None else max_starts
    if num < 1 or round_size < 1 or max_starts < num:
        raise ValueError(f"need num >= 1, round_size >= 1 and max_starts >= num; got num={num}, "
                         f"round_size={round_size}, max_starts={max_starts}")  # fmt: skip
    if seed in RESERVED_SEEDS:
        raise ValueError(f"seed {seed} draws the evaluation starts of {RESERVED_SEEDS[seed]}; "
                         f"use another (default {DEMO_START_SEED})")  # fmt: skip
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out}: already exists; pass --overwrite to replace it")
    scene = scene or make_scene("push_t", resolution=resolution)
    if scene.name != "push_t":
        raise ValueError(f"the demonstrator's success criterion is push-T's, got {scene.name}")
    log = print if verbose else (lambda *a, **k: None)
    runner_name = "oracle" if runner is None else getattr(runner, "__qualname__", "custom")
    runner = runner or oracle_runner(budgets, criterion, Progress() if verbose else None, mesh)
    reset_fn = reset_fn or scene.reset
    work = Path(work_dir) if work_dir is not None else out.with_name(out.name + ".work")
    settings = dict(seed=seed, max_starts=max_starts, round_size=round_size, plan_seed=plan_seed,
                    budgets=dataclasses.asdict(budgets), criterion=dataclasses.asdict(criterion),
                    runner=runner_name)
    first_settings = _check_work_dir(work, settings)
    legacy = dict(round_size=first_settings.get("round_size", round_size),
                  max_replans=first_settings.get("budgets", {}).get("max_replans",
                                                                    budgets.max_replans))

    keys = jax.random.split(jax.random.PRNGKey(seed), max_starts)
    reset = jax.jit(jax.vmap(reset_fn))
    log(f"demos: {num} wanted from up to {max_starts} starts (seed {seed}) in rounds of "
        f"{round_size} (up to {budgets.max_replans} re-plans), {jax.devices()[0].platform}; "
        f"success = T within {criterion.pos_m * 100:g} cm and {criterion.yaw_rad:g} rad, hold "
        f"{criterion.hold_steps} steps", flush=True)  # fmt: skip
    kept, tried, rounds, t_start = [], 0, [], time.perf_counter()
    first, r = 0, 0
    while first < max_starts and len(kept) < num:
        file = work / f"round_{r:04d}.npz"
        if file.is_file():  # a finished round: its own size and re-plan cap
            legacy["first"] = r * legacy["round_size"]  # (only files without a layout use it)
            eps, rec = _load_round(file, legacy)
            if rec["first"] != first:
                raise ValueError(f"{file}: starts at start {rec['first']}, but the rounds "
                                 f"before it end at {first}; the work directory is "
                                 "inconsistent")  # fmt: skip
            n_tried = rec["tried"]
            how = f"loaded from {file}"
        else:
            t0 = time.perf_counter()
            n_new = min(round_size, max_starts - first)
            idx = np.arange(first, first + round_size) % max_starts  # the last round is padded
            starts = reset(keys[idx])
            ep = runner(scene, starts, jax.random.fold_in(jax.random.PRNGKey(plan_seed), r))
            ep = jax.block_until_ready(ep)
            fin = finish_round(scene, criterion, starts, ep)
            eps = [e for e in kept_episodes(fin, criterion.hold_steps, first)
                   if e["start_index"] < first + n_new]  # fmt: skip
            rec = dict(first=first, round_size=round_size, max_replans=budgets.max_replans,
                       tried=n_new, wall_s=time.perf_counter() - t0)  # fmt: skip
            _save_round(file, eps, n_new, rec["wall_s"], first, round_size, budgets.max_replans)
            n_tried, how = n_new, "planned"
        rounds.append(dict(rec, kept=len(eps)))
        tried += n_tried
        kept += eps
        elapsed = time.perf_counter() - t_start
        eta = elapsed / len(kept) * (num - len(kept)) if kept and len(kept) < num else 0.0
        log(f"  round {r + 1} ({how}; {rec['round_size']} a batch, up to {rec['max_replans']} "
            f"re-plans): starts {first}-{first + n_tried - 1}: {len(eps)}/{n_tried} "
            f"successful; {min(len(kept), num)}/{num} demos, {tried} starts tried "
            f"({100 * len(kept) / max(tried, 1):.0f}% success), round {rec['wall_s']:.0f} s, "
            f"ETA ~{eta:.0f} s", flush=True)  # fmt: skip
        first, r = first + n_tried, r + 1
    if not kept:
        raise ValueError(f"no episode met the criterion in {tried} starts; nothing written "
                         f"(rounds kept in {work})")  # fmt: skip
    if len(kept) < num:
        log(f"  warning: only {len(kept)} of {num} demonstrations from {tried} starts "
            f"(raise --max-starts for more)", flush=True)  # fmt: skip
    success_rate = len(kept) / tried
    kept = kept[:num]
    goal = np.asarray(scene.goal[0])
    records = []
    for e in kept:
        pos, yaw = pose_errors(jnp.asarray(scene.poses(SimState(e["qpos"][0], e["qvel"][0]))[0]),
                               goal)  # fmt: skip
        records.append(dict(start_index=e["start_index"], success_step=e["success_step"],
                            length=len(e["actions"]), held_success=e["held_success"],
                            start_err_cm=float(pos) * 100,
                            start_yaw_err_rad=float(yaw)))  # fmt: skip
    mcts, runner_cfg, oracle = demo_configs(budgets, float(scene.action_limit), criterion)
    metadata = {
        "kind": "demos",
        "scene": scene.name,
        "scene_config": dataclasses.asdict(scene.config),
        "object_names": list(scene.object_names),
        "dt": scene.dt,
        "action_limit": scene.action_limit,
        "resolution": scene.config.resolution,
        "n_views": len(scene.cameras),
        "seed": seed,
        "start_rule": f"scene.reset(jax.random.split(PRNGKey({seed}), {max_starts})[start_index])",
        "plan_seed": plan_seed,
        "success_pos_m": criterion.pos_m,
        "success_yaw_rad": criterion.yaw_rad,
        "hold_steps": criterion.hold_steps,
        "starts_tried": tried,
        "success_rate": success_rate,
        "budgets": dataclasses.asdict(budgets),
        "oracle": json.loads(json.dumps(dataclasses.asdict(oracle), default=str)),
        "rounds": rounds,
        "episodes": records,
        "frame_convention": "frame t is rendered from (qpos_t, qvel_t), before action t",
        "generator": "wpjax.baselines.demos",
        "jax_version": jax.__version__,
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    }
    write_demos(out, scene, kept, metadata, overwrite=overwrite)
    if not keep_work:
        shutil.rmtree(work, ignore_errors=True)
    steps = sum(r["length"] for r in records)
    log(f"wrote {out}: {len(kept)} demonstrations, {steps} steps "
        f"({steps * scene.dt / 60:.1f} min), mean length {steps / len(kept):.0f} steps, "
        f"{time.perf_counter() - t_start:.0f} s", flush=True)  # fmt: skip
    return out


# --------------------------------------------------------------------------- command line


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m wpjax.baselines.demos", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("--num", type=int, required=True, help="demonstrations wanted (<= 100 usual)")
    p.add_argument("--seed", type=int, default=DEMO_START_SEED, help="seed of the start pool")
    p.add_argument("--out", required=True, help="dataset directory to create")
    p.add_argument("--tiny", action="store_true", help="CPU-check budgets, 16 px, rounds of 2")
    p.add_argument("--resolution", type=int, default=None, help="frame size (default 64)")
    p.add_argument("--round-size", type=int, default=None, help="starts per batched call")
    p.add_argument("--max-starts", type=int, default=None, help="start pool (default 4 * num)")
    p.add_argument("--plan-seed", type=int, default=1, help="planner key seed")
    p.add_argument("--success-cm", type=float, default=2.5, help="position criterion (cm)")
    p.add_argument("--success-yaw", type=float, default=0.3, help="yaw criterion (rad)")
    p.add_argument("--hold", type=int, default=8, help="zero-action steps after success")
    p.add_argument("--work-dir", default=None, help="finished rounds (default <out>.work)")
    p.add_argument("--keep-work", action="store_true", help="keep --work-dir after writing")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
    add_devices_flag(p)
    add_budget_flags(p)
    args = p.parse_args(argv)
    args.mesh = mesh_from_args(p, args)
    if args.num < 1:
        p.error(f"--num must be >= 1, got {args.num}")
    if args.seed in RESERVED_SEEDS:
        p.error(f"--seed {args.seed} draws the evaluation starts of {RESERVED_SEEDS[args.seed]}; "
                f"use another (default {DEMO_START_SEED})")  # fmt: skip
    args.resolution = args.resolution or (16 if args.tiny else 64)
    args.round_size = args.round_size or (2 if args.tiny else 64)
    for name in ("resolution", "round_size", "max_starts"):
        v = getattr(args, name)
        if v is not None and v < (8 if name == "resolution" else 1):
            p.error(f"--{name.replace('_', '-')} must be >= {8 if name == 'resolution' else 1}, "
                    f"got {v}")  # fmt: skip
    if args.max_starts is not None and args.max_starts < args.num:
        p.error(f"--max-starts ({args.max_starts}) must be >= --num ({args.num})")
    if not args.success_cm > 0 or not args.success_yaw > 0 or args.hold < 0:
        p.error("--success-cm and --success-yaw must be > 0 and --hold >= 0")
    if Path(args.out).exists() and not args.overwrite:
        p.error(f"{args.out} already exists; pass --overwrite to replace it")
    try:
        args.budgets = budgets_from_args(args, tiny=args.tiny)
        args.criterion = DemoCriterion(args.success_cm / 100, args.success_yaw, args.hold)
        demo_configs(args.budgets, 0.2, args.criterion)  # validates the budgets
    except ValueError as e:
        p.error(str(e))
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        make_demos(args.out, args.num, args.seed, resolution=args.resolution,
                   round_size=args.round_size, max_starts=args.max_starts,
                   plan_seed=args.plan_seed, budgets=args.budgets, criterion=args.criterion,
                   work_dir=args.work_dir, keep_work=args.keep_work,
                   overwrite=args.overwrite, mesh=args.mesh)  # fmt: skip
    except (ValueError, FileExistsError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
