"""Closed-loop behaviour-cloning policies on the true simulator, their metrics and registry.

**The policy contract** (what a baseline module provides; Diffusion Policy does it in
:mod:`wpjax.baselines.diffusion_policy`, ACT in :mod:`wpjax.baselines.act`, whose
``act_ensemble`` re-queries every step and averages the recomputed chunks of its last queries,
ACT's temporal ensembling, within this contract):

- ``load_policy(path) -> Policy``, a module-level function taking a run directory of the
  method's ``train/`` script (or its ``params/`` sub-directory) and returning a :class:`Policy`.
  Register it in :data:`LOADERS` under the method's name (``"module:function"``, imported on
  first use) or at run time with :func:`register_policy`; ``eval/baselines_push_t.py
  --policy <name>=<path>`` then evaluates it.
- ``Policy.act(params, obs, key) -> actions [n, A]`` with ``n >= exec_steps``: a pure,
  jittable function (the runner ``vmap``s it over episodes and calls it under ``lax.scan``).
  ``obs`` is a :class:`~wpjax.world_model.WorldModelState` of the last ``Policy.history``
  frames (uint8 ``[history, H, W, C]``, oldest first, the newest one rendered from the current
  state) and the actions that led to them (``[history, A]``, m/s; ``obs.actions[-1]`` is the
  last executed action) — the same state type the planners' action prior samples from, so a
  policy that also exposes ``sample(params, state, key, num)`` serves as a prior. The runner
  passes a :class:`PolicyObs`, a world-model state that also carries the pusher centre at each
  frame (``pusher [history, 2]``, m): proprioception, which a policy may use (Diffusion
  Policy and ACT with ``pusher_obs``) or ignore; a policy that uses it cannot serve as a
  prior, since the world model's states have no pusher position. At the start of an episode
  the first frame (and pusher position) is repeated ``history`` times and the actions are
  zeros. The returned actions are pusher velocities in m/s; the runner executes the first
  ``exec_steps`` of them (clipped to the scene's action limit), then queries again.
- ``Policy.resolution`` is the frame size the policy was trained on (the scene renders at it);
  ``Policy.params`` are passed to ``act`` as a traced argument; ``Policy.info`` is a JSON-able
  dict the evaluation records (config, checkpoint step).

Evaluation protocol (:func:`evaluate_policy`; REFERENCE.md, push-T): ``num_starts`` (100)
fixed random starts ``scene.reset(jax.random.split(PRNGKey(EVAL_START_SEED), num_starts)[i])``
with :data:`EVAL_START_SEED` = 100 (the demonstrations use other starts), ``runs`` (5) runs
per start with policy keys ``jax.random.split(fold_in(PRNGKey(policy_seed), run),
num_starts)[i]``, episodes of 300 steps (54 s). Success at a threshold: at some step (the
state after an action) the T's position error is below it and its yaw error below 0.3 rad;
coverage: ≥ 95% of the goal T's area covered at some step (:mod:`wpjax.sim.metrics`).
"""

from __future__ import annotations

import dataclasses
import importlib
import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from wpjax.sim import Scene, SimState
from wpjax.sim.metrics import (
    COVERAGE_SUCCESS,
    THRESHOLDS_M,
    YAW_THRESHOLD,
    coverage,
    pose_errors,
    success_at_any_time,
)
from wpjax.world_model import WorldModelState

EVAL_START_SEED = 100
"""Seed of the fixed push-T evaluation starts of the BC baselines."""
NUM_STARTS, NUM_RUNS, EPISODE_STEPS = 100, 5, 300

ActFn = Callable[[Any, WorldModelState, jax.Array], jax.Array]
"""``act(params, obs, key) -> actions [n >= exec_steps, A]`` (m/s); see the module docstring."""


@dataclasses.dataclass(frozen=True, eq=False)
class Policy:
    """A loaded closed-loop policy (see the module docstring for the contract).

    Attributes:
        name: method name (the registry key).
        act: the pure policy function.
        params: its parameters (any pytree of arrays).
        history: frames (and actions) in the observation.
        exec_steps: actions executed per query (the action horizon).
        resolution: frame size the scene must render at (None: any).
        info: JSON-able description recorded with the results.
    """

    name: str
    act: ActFn
    params: Any
    history: int
    exec_steps: int
    resolution: int | None
    info: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.history < 1 or self.exec_steps < 1 or (self.resolution or 8) < 8:
            raise ValueError(f"Policy {self.name!r}: history >= 1, exec_steps >= 1 and "
                             f"resolution >= 8 needed, got {self.history}, {self.exec_steps}, "
                             f"{self.resolution}")  # fmt: skip


def _zero_policy(path: str | None) -> Policy:
    """Does nothing (the pusher rests): the floor of every metric."""
    del path

    def act(params, obs, key):
        return jnp.zeros((1, obs.actions.shape[-1]), jnp.float32)

    return Policy("zero", act, None, history=1, exec_steps=1, resolution=None)


LOADERS: dict[str, str | Callable[[str | None], Policy]] = {
    "diffusion_policy": "wpjax.baselines.diffusion_policy:load_policy",
    "act": "wpjax.baselines.act:load_policy",
    "act_ensemble": "wpjax.baselines.act:load_ensemble_policy",
    "zero": _zero_policy,
}
"""Method name → ``load_policy(path) -> Policy`` (a callable, or ``"module:function"``). A
name ending in ``_pusher`` is a policy that observes the pusher (``pusher_obs``), and only
such a policy loads under it, so a results row says which kind it is."""
for _name in ("diffusion_policy", "act", "act_ensemble"):  # the same, trained with pusher_obs
    LOADERS[_name + "_pusher"] = LOADERS[_name]


def register_policy(name: str, loader: str | Callable[[str | None], Policy]) -> None:
    """Add (or replace) a method in :data:`LOADERS`."""
    LOADERS[name] = loader


def load_policy(method: str, path: str | None) -> Policy:
    """Load ``method``'s policy from ``path`` through :data:`LOADERS`.

    Raises:
        ValueError: unknown method, or its module or loader cannot be imported.
    """
    if method not in LOADERS:
        raise ValueError(f"unknown policy {method!r}; known: {sorted(LOADERS)}")
    loader = LOADERS[method]
    if isinstance(loader, str):
        module, _, fn = loader.partition(":")
        try:
            loader = getattr(importlib.import_module(module), fn)
        except (ImportError, AttributeError) as e:
            raise ValueError(f"policy {method!r}: cannot import {LOADERS[method]} ({e})") from e
    policy = loader(path)
    uses = bool(policy.info.get("pusher_obs", False))
    if uses != method.endswith("_pusher"):
        other = method + "_pusher" if uses else method.removesuffix("_pusher")
        raise ValueError(f"policy {method!r}: {path} was trained "
                         f"{'with' if uses else 'without'} the pusher observation "
                         f"(pusher_obs); evaluate it as {other!r}")  # fmt: skip
    return dataclasses.replace(policy, name=method)


# --------------------------------------------------------------------------- the closed loop


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Rollout:
    """One closed-loop episode (``S`` steps; batch it with a leading axis).

    Attributes:
        actions: ``[S, A]`` executed actions (clipped to the limit).
        poses: ``[S, n_bodies, 3]`` object poses after each action.
        pusher: ``[S, 2]`` pusher centre after each action.
        initial_poses: ``[n_bodies, 3]`` poses at the start.
        frames: ``[S + 1, H, W, C]`` the frames the policy saw (the start's first), or an
            empty ``[0]`` array unless recorded.
    """

    actions: jax.Array
    poses: jax.Array
    pusher: jax.Array
    initial_poses: jax.Array
    frames: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PolicyObs(WorldModelState):
    """A policy's observation: the world-model state (``frames``, ``actions``) and the pusher
    centre at each of its frames, ``pusher`` float32 ``[h, 2]`` (m, oldest first)."""

    pusher: jax.Array  # [h, 2] float32


def initial_observation(frame: jax.Array, history: int, action_dim: int,
                        pusher: jax.Array | None = None) -> WorldModelState:  # fmt: skip
    """The first observation: ``frame`` repeated ``history`` times, zero actions; with the
    start's ``pusher`` centre ``[2]`` a :class:`PolicyObs` (that position repeated too)."""
    frames = jnp.broadcast_to(frame[None], (history, *frame.shape))
    actions = jnp.zeros((history, action_dim), jnp.float32)
    if pusher is None:
        return WorldModelState(frames=frames, actions=actions)
    pusher = jnp.broadcast_to(jnp.asarray(pusher, jnp.float32)[None], (history, 2))
    return PolicyObs(frames=frames, actions=actions, pusher=pusher)


def rollout_episode(
    scene: Scene,
    act: ActFn,
    params: Any,
    start: SimState,
    key: jax.Array,
    *,
    history: int,
    exec_steps: int,
    max_steps: int,
    record_frames: bool = False,
) -> Rollout:
    """Run a policy for ``max_steps`` steps from ``start`` (unbatched; ``lax.scan``).

    Query ``q`` (key ``fold_in(key, q)``) returns a chunk whose first ``exec_steps`` actions are
    executed one by one, each followed by a render that enters the observation; then the next
    query. The last query's chunk is cut at ``max_steps``.
    """
    limit = scene.action_limit
    queries = math.ceil(max_steps / exec_steps)
    frame0 = scene.render(start)
    obs0 = initial_observation(frame0, history, scene.action_dim, scene.pusher(start))

    def query(carry, q):
        sim, obs = carry
        chunk = jnp.asarray(act(params, obs, jax.random.fold_in(key, q)), jnp.float32)
        if chunk.ndim != 2 or chunk.shape[0] < exec_steps or chunk.shape[1] != scene.action_dim:
            raise ValueError(f"act must return [>= {exec_steps}, {scene.action_dim}] actions, "
                             f"got {chunk.shape}")  # fmt: skip
        chunk = jnp.clip(chunk[:exec_steps], -limit, limit)

        def step(c, a):
            sim, obs = c
            sim = scene.step(sim, a)
            frame = scene.render(sim)
            pusher = jnp.asarray(scene.pusher(sim), jnp.float32)
            obs = PolicyObs(frames=jnp.concatenate([obs.frames[1:], frame[None]]),
                            actions=jnp.concatenate([obs.actions[1:], a[None]]),
                            pusher=jnp.concatenate([obs.pusher[1:], pusher[None]]))  # fmt: skip
            rec = (a, scene.poses(sim), pusher, frame if record_frames else None)
            return (sim, obs), rec

        return jax.lax.scan(step, (sim, obs), chunk)

    _, (a, poses, pusher, frames) = jax.lax.scan(query, (start, obs0), jnp.arange(queries))
    flat = lambda x: x.reshape((-1, *x.shape[2:]))[:max_steps]  # noqa: E731
    frames = (jnp.concatenate([frame0[None], flat(frames)]) if record_frames
              else jnp.zeros((0,), jnp.uint8))  # fmt: skip
    return Rollout(actions=flat(a), poses=flat(poses), pusher=flat(pusher),
                   initial_poses=scene.poses(start), frames=frames)  # fmt: skip


_RUN_CACHE: dict = {}


def run_policy(
    scene: Scene,
    policy: Policy,
    starts: SimState,
    keys: jax.Array,
    max_steps: int = EPISODE_STEPS,
    batch: int | None = None,
    record_frames: bool = False,
) -> Rollout:
    """:func:`rollout_episode` for a batch of starts: one jitted, ``vmap``-ped call per slice
    of ``batch`` episodes (default: all at once; the last slice is padded). Host arrays."""
    if policy.resolution is not None and scene.config.resolution != policy.resolution:
        raise ValueError(f"policy {policy.name!r} expects {policy.resolution}-px frames but the "
                         f"scene renders {scene.config.resolution} px")  # fmt: skip
    n = int(starts.qpos.shape[0])
    if keys.shape[0] != n:
        raise ValueError(f"need one key per start: {keys.shape[0]} keys for {n} starts")
    batch = n if batch is None else min(batch, n)
    sig = (scene, policy.act, policy.history, policy.exec_steps, max_steps, record_frames)
    fn = _RUN_CACHE.get(sig)
    if fn is None:
        one = lambda p, s, k: rollout_episode(  # noqa: E731
            scene, policy.act, p, s, k, history=policy.history, exec_steps=policy.exec_steps,
            max_steps=max_steps, record_frames=record_frames)
        fn = _RUN_CACHE[sig] = jax.jit(jax.vmap(one, in_axes=(None, 0, 0)))
    outs = []
    for i in range(0, n, batch):
        idx = np.minimum(np.arange(i, i + batch), n - 1)  # pad the last slice
        part = jax.tree.map(lambda x, idx=idx: x[idx], (starts, keys))
        res = jax.device_get(fn(policy.params, *part))
        keep = min(batch, n - i)
        outs.append(jax.tree.map(lambda x, keep=keep: x[:keep], res))
    return jax.tree.map(lambda *x: np.concatenate(x), *outs)


# --------------------------------------------------------------------------- metrics


def episode_metrics(scene: Scene, poses: np.ndarray, goal: np.ndarray | None = None) -> dict:
    """Per-episode ground-truth metrics of ``poses [B, S, n_bodies, 3]`` (after each action).

    Returns:
        ``success [B, len(THRESHOLDS_M)]`` bool (position below the threshold and yaw below
        0.3 rad at some step), ``best_coverage [B]``, ``coverage95 [B]`` bool (best coverage
        ≥ 95%), ``min_err_cm``, ``final_err_cm``, ``final_yaw_err_rad`` ``[B]``.
    """
    goal = scene.goal if goal is None else jnp.asarray(goal)
    poses = jnp.asarray(poses)
    pos, yaw = pose_errors(poses[..., 0, :], goal[0])  # [B, S]
    succ = success_at_any_time(pos, yaw)  # [B, n]
    cov_one = jax.vmap(lambda p: coverage(scene.table, scene.n_objects, p, goal))  # [S]
    best = jax.lax.map(lambda p: jnp.max(cov_one(p)), poses)  # [B], one episode at a time
    best = np.asarray(best)
    return {
        "success": np.asarray(succ),
        "best_coverage": best,
        "coverage95": best >= COVERAGE_SUCCESS,
        "min_err_cm": np.asarray(pos.min(-1)) * 100,
        "final_err_cm": np.asarray(pos[:, -1]) * 100,
        "final_yaw_err_rad": np.asarray(yaw[:, -1]),
    }


def eval_starts(scene: Scene, num_starts: int = NUM_STARTS,
                seed: int = EVAL_START_SEED) -> SimState:
    """The fixed evaluation starts ``scene.reset(split(PRNGKey(seed), num_starts)[i])``."""
    return jax.jit(jax.vmap(scene.reset))(jax.random.split(jax.random.PRNGKey(seed), num_starts))


def evaluate_policy(
    scene: Scene,
    policy: Policy,
    num_starts: int = NUM_STARTS,
    runs: int = NUM_RUNS,
    max_steps: int = EPISODE_STEPS,
    seed: int = EVAL_START_SEED,
    policy_seed: int = 0,
    batch: int | None = None,
    starts: SimState | None = None,
) -> tuple[dict, Rollout]:
    """The evaluation protocol of the module docstring: every (run, start) as one batch.

    Returns:
        ``(metrics, rollouts)``: :func:`episode_metrics` reshaped to ``[runs, num_starts, ...]``
        and the :class:`Rollout` of every episode ``[runs · num_starts, ...]`` (run-major).
    """
    if num_starts < 1 or runs < 1 or max_steps < 1:
        raise ValueError(f"need num_starts, runs, max_steps >= 1: {num_starts}, {runs}, "
                         f"{max_steps}")  # fmt: skip
    starts = eval_starts(scene, num_starts, seed) if starts is None else starts
    n = int(starts.qpos.shape[0])
    keys = jnp.concatenate([jax.random.split(jax.random.fold_in(jax.random.PRNGKey(policy_seed),
                                                                r), n)
                            for r in range(runs)])  # fmt: skip
    tiled = jax.tree.map(lambda x: jnp.concatenate([x] * runs), starts)
    ro = run_policy(scene, policy, tiled, keys, max_steps, batch)
    m = episode_metrics(scene, ro.poses)
    return {k: v.reshape(runs, n, *v.shape[1:]) for k, v in m.items()}, ro


def closed_loop_validator(scene: Scene, policy: Policy, num_starts: int, max_steps: int,
                          seed: int, starts: SimState | None = None,
                          ) -> Callable[[Any], dict[str, float]]:  # fmt: skip
    """``validate(params) -> metrics``: ``policy`` with ``params`` on ``num_starts`` fixed starts
    (:func:`eval_starts` of ``seed``, or ``starts``), one run each, ``max_steps`` steps
    (compiled once; the parameters are traced). Metrics: ``val_success_<d>cm`` per threshold,
    ``val_min_err_cm`` (mean closest approach) and ``val_failure`` (1 − mean success over the
    thresholds)."""
    if num_starts < 1:
        raise ValueError(f"closed-loop validation needs num_starts >= 1, got {num_starts}")
    starts = eval_starts(scene, num_starts, seed) if starts is None else starts

    def validate(params: Any) -> dict[str, float]:
        m, _ = evaluate_policy(scene, dataclasses.replace(policy, params=params),
                               num_starts=num_starts, runs=1, max_steps=max_steps,
                               starts=starts)  # fmt: skip
        success = np.asarray(m["success"], np.float64).mean(axis=(0, 1))  # [thresholds]
        out = {f"val_success_{th * 100:g}cm": float(v)
               for th, v in zip(THRESHOLDS_M, success, strict=True)}  # fmt: skip
        out["val_min_err_cm"] = float(np.mean(m["min_err_cm"]))
        out["val_failure"] = float(1.0 - success.mean())
        return out

    return validate


def with_validation(evaluate: Callable[[Any], dict] | None, policy: Policy,
                    val: Any) -> Callable[[Any], dict] | None:  # fmt: skip
    """``evaluate`` (None: nothing) followed by :func:`closed_loop_validator` of ``policy`` on
    scene ``val.scene`` at the policy's resolution, as ``val`` (a
    :class:`~wpjax.baselines.diffusion_policy.ClosedLoopValConfig`) sets it; ``evaluate``
    unchanged when ``val.starts`` is 0."""
    if not val.starts:
        return evaluate
    from wpjax.sim import make_scene

    scene = make_scene(val.scene, resolution=policy.resolution)
    validate = closed_loop_validator(scene, policy, val.starts, val.steps, val.seed)

    def both(params: Any) -> dict:
        return {**(evaluate(params) if evaluate is not None else {}), **validate(params)}

    return both


def summary_rows(method: str, metrics: dict, **common: Any) -> list[dict]:
    """One row per threshold and one for coverage: mean and std over runs of the success
    fraction (``metrics`` as returned by :func:`evaluate_policy`)."""
    runs, n = metrics["coverage95"].shape
    base = dict(scene="push_t", method=method, runs=runs, starts=n, **common)
    rows = []
    for i, th in enumerate(THRESHOLDS_M):
        frac = metrics["success"][:, :, i].mean(1)  # [runs]
        rows.append(dict(base, criterion=f"pos<{th * 100:g}cm&yaw<{YAW_THRESHOLD:g}rad",
                         threshold_cm=th * 100, yaw_threshold_rad=YAW_THRESHOLD,
                         success_mean=float(frac.mean()), success_std=float(frac.std()),
                         success_min=float(frac.min()), success_max=float(frac.max())))  # fmt: skip
    frac = metrics["coverage95"].mean(1)
    rows.append(dict(base, criterion=f"coverage>={COVERAGE_SUCCESS:.0%}", threshold_cm=None,
                     yaw_threshold_rad=None, success_mean=float(frac.mean()),
                     success_std=float(frac.std()), success_min=float(frac.min()),
                     success_max=float(frac.max()),
                     best_coverage_mean=float(metrics["best_coverage"].mean()),
                     final_err_cm_median=float(np.median(metrics["final_err_cm"]))))  # fmt: skip
    return rows




def summary_table(rows: list[dict]) -> str:
    """Markdown: one line per method of :func:`summary_rows` rows, success mean ± std per
    criterion."""
    crits = list(dict.fromkeys(r["criterion"] for r in rows))
    heads = [f"≤{th * 100:g} cm" for th in THRESHOLDS_M] + ["coverage ≥95%"]
    names = dict(zip(crits, heads, strict=False))
    lines = ["| method | " + " | ".join(names.get(c, c) for c in crits) + " |",
             "|---|" + "---|" * len(crits)]  # fmt: skip
    for method in dict.fromkeys(r["method"] for r in rows):
        by = {r["criterion"]: r for r in rows if r["method"] == method}
        cells = [f"{100 * by[c]['success_mean']:.0f}% ± {100 * by[c]['success_std']:.0f}"
                 if c in by else "" for c in crits]  # fmt: skip
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


__all__ = [
    "EPISODE_STEPS",
    "EVAL_START_SEED",
    "LOADERS",
    "NUM_RUNS",
    "NUM_STARTS",
    "ActFn",
    "Policy",
    "PolicyObs",
    "Rollout",
    "closed_loop_validator",
    "episode_metrics",
    "eval_starts",
    "evaluate_policy",
    "initial_observation",
    "load_policy",
    "register_policy",
    "rollout_episode",
    "run_policy",
    "summary_rows",
    "summary_table",
    "with_validation",
]
