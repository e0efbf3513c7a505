"""The oracle's closed loop: MCTS on the true simulator, CEM-MPC tracking, re-planning.

Built on the problem builders of :mod:`wpjax.planning.oracle` (reward, prior, distances); see
:func:`oracle_episode` for how segments of planning and tracking alternate.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
from jax import lax

from wpjax.planning.cem import CEMConfig
from wpjax.planning.mcts import MCTSConfig, Plan, plan
from wpjax.planning.oracle import (
    Frame,
    OracleConfig,
    environment,
    observe,
    planning_problem,
    replay,
    tracking_problem,
)
from wpjax.planning.runner import RunnerConfig, run_episode
from wpjax.planning.tree import Array, take
from wpjax.sim import Scene, SimState
from wpjax.sim.metrics import wrap_angle

DEFAULT_CONFIG = OracleConfig()


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class OracleEpisode:
    """One closed-loop oracle episode; ``S = max_steps``, ``P = max_replans + 1`` plans,
    ``L = plan_chunks·T_chunk`` plan steps.

    Attributes:
        actions: ``[S, 2]`` executed actions (zeros past ``num_steps``).
        qpos: ``[S, nq]`` sim state after each action.
        qvel: ``[S, nv]``.
        poses: ``[S, n_bodies, 3]`` object poses after each action; the last one is repeated
            past ``num_steps`` (the objects rest), so trajectories of a batch align.
        pusher: ``[S, 2]`` pusher centre after each action (repeated likewise).
        plan_id: ``[S] int32`` the plan each action followed; ``-1`` past the end.
        valid: ``[S] bool`` steps executed.
        initial_poses: ``[n_bodies, 3]`` poses at the start.
        num_steps: ``[] int32`` steps executed.
        num_plans: ``[] int32`` MCTS plans made.
        num_drift_stops: ``[] int32`` segments ended by drift above ``d_max``.
        stopped_at_success: ``[] bool`` ended by ``OracleConfig.stop_pos_m``.
        plans: :class:`~wpjax.planning.Plan` ``[P, ...]``, every plan as executed (zeros
            unused; a plan rejected by ``min_plan_return`` has length 0).
        plan_start: :class:`~wpjax.sim.SimState` ``[P, ...]`` the state each plan started from.
        plan_steps: ``[P] int32`` steps executed while following each plan.
        open_loop_poses: ``[L, n_bodies, 3]`` the first plan's actions replayed open loop on the
            sim from the start (zero actions past the plan's end, so the objects come to rest).
        open_loop_gap_m: ``[]`` largest position gap between that replay and the plan's own
            predicted poses (0 up to float noise: the planner's model is the sim).
    """

    actions: Array
    qpos: Array
    qvel: Array
    poses: Array
    pusher: Array
    plan_id: Array
    valid: Array
    initial_poses: Array
    num_steps: Array
    num_plans: Array
    num_drift_stops: Array
    stopped_at_success: Array
    plans: Plan
    plan_start: SimState
    plan_steps: Array
    open_loop_poses: Array
    open_loop_gap_m: Array


def _plan_spec(frame: Frame, a_dim: int, chunks: int, t_chunk: int) -> Plan:
    """The shapes of an MCTS :class:`~wpjax.planning.Plan` of the oracle (without tracing the
    search: MJX traces are slow)."""
    n = chunks * t_chunk
    sds = jax.ShapeDtypeStruct
    return Plan(
        actions=sds((n, a_dim), jnp.float32),
        observations=jax.tree.map(lambda x: sds((n, *x.shape), x.dtype), frame),
        rewards=sds((n,), jnp.float32),
        values=sds((chunks,), jnp.float32),
        nodes=sds((chunks,), jnp.int32),
        valid=sds((n,), jnp.bool_),
        length=sds((), jnp.int32),
        num_chunks=sds((), jnp.int32),
    )


def _resolve(runner_config: RunnerConfig, cem_config: CEMConfig | None) -> RunnerConfig:
    return (
        runner_config if cem_config is None else dataclasses.replace(runner_config, cem=cem_config)
    )


def oracle_episode(
    scene: Scene,
    start: SimState,
    mcts_config: MCTSConfig,
    runner_config: RunnerConfig,
    key: Array,
    config: OracleConfig = DEFAULT_CONFIG,
    progress_fn: Callable[[Array, Array], None] | None = None,
) -> OracleEpisode:
    """One closed-loop episode from ``start`` (unbatched; :func:`run_oracle` batches it).

    The episode is a ``lax.while_loop`` over plan *segments*. Segment ``j`` (key
    ``fold_in(key, j)`` split into (plan, track)):

    1. MCTS plans from the current sim state (:func:`wpjax.planning.plan` on
       :func:`planning_problem`).
    2. :func:`wpjax.planning.run_episode` tracks it with CEM-MPC on the sim, ``h_exec`` steps
       per update, until the plan's end or until the drift exceeds ``d_max``
       (``runner_config.replan_threshold``). The runner would call its ``plan_fn`` there; it
       gets one that returns an empty plan, which ends the segment at once.
    3. The segment's steps are appended to the episode log.

    A plan whose ground-truth return does not exceed ``config.min_plan_return`` is not
    executed (its length is set to 0: the segment executes nothing, the T rests, and the next
    segment searches again from the same state with a fresh key).

    The loop ends after ``max_steps`` steps (``runner_config.max_steps``; a last segment that
    runs past it is cut there), after ``max_replans + 1`` plans, or at success when
    ``config.stop_pos_m`` is set. Why segments rather than the runner's own re-planning: under
    ``vmap`` a ``lax.cond`` with a batched predicate runs both branches, so a runner that may
    re-plan in any update would run a full MCTS search in every update of every problem; here
    each segment runs exactly one search per problem.

    Args:
        scene: the scene (the world model and the world).
        start: the start state.
        mcts_config: MCTS settings (static).
        runner_config: the episode's step budget, ``h_exec``, ``d_max``, re-plan budget and
            CEM settings (static).
        key: PRNG key.
        config: oracle settings (static).
        progress_fn: optional host callback ``progress_fn(segment, steps)`` after each segment
            (``jax.debug.callback``; under ``vmap`` once per problem), for progress reports.

    Returns:
        The :class:`OracleEpisode`.
    """
    env, tracker = environment(scene, config), tracking_problem(scene, config)
    s_max, n_plans = runner_config.max_steps, runner_config.max_replans + 1
    seg_len = mcts_config.plan_chunks * config.chunk_steps
    seg_cfg = dataclasses.replace(runner_config, max_steps=seg_len, max_replans=1)
    goal = scene.goal

    def make_plan(k: Array, state: SimState) -> Plan:
        return plan(planning_problem(scene, state, config), mcts_config, k)

    obs0 = observe(scene, start)
    a_dim = scene.action_dim
    plan_spec = _plan_spec(obs0, a_dim, mcts_config.plan_chunks, config.chunk_steps)
    zeros = lambda spec: jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), spec)  # noqa: E731

    def stop_plan(k: Array, state: SimState) -> Plan:  # an empty plan ends the segment
        del k, state
        return zeros(plan_spec)

    stack = lambda x, n: jnp.zeros((n, *x.shape), x.dtype)  # noqa: E731
    carry0 = dict(
        state=start,
        steps=jnp.int32(0),
        seg=jnp.int32(0),
        drift_stops=jnp.int32(0),
        success=jnp.zeros((), bool),
        actions=jnp.zeros((s_max, a_dim), jnp.float32),
        qpos=stack(start.qpos, s_max),
        qvel=stack(start.qvel, s_max),
        poses=stack(obs0.poses, s_max),
        pusher=stack(obs0.pusher, s_max),
        plan_id=jnp.full((s_max,), -1, jnp.int32),
        plans=jax.tree.map(lambda x: stack(x, n_plans), zeros(plan_spec)),
        plan_start=jax.tree.map(lambda x: stack(x, n_plans), start),
        plan_steps=jnp.zeros((n_plans,), jnp.int32),
    )

    def cond(c: dict) -> Array:
        return (c["seg"] < n_plans) & (c["steps"] < s_max) & ~c["success"]

    def body(c: dict) -> dict:
        k_plan, k_track = jax.random.split(jax.random.fold_in(key, c["seg"]))
        pl = make_plan(k_plan, c["state"])
        if config.min_plan_return is not None:
            use = jnp.sum(pl.rewards) > config.min_plan_return
            pl = dataclasses.replace(
                pl,
                valid=pl.valid & use,
                length=jnp.where(use, pl.length, 0),
                num_chunks=jnp.where(use, pl.num_chunks, 0),
            )
        ep = run_episode(env, tracker, stop_plan, pl, c["state"], seg_cfg, k_track)
        n = ep.num_steps
        idx = c["steps"] + jnp.arange(seg_len)
        ok = ep.valid & (idx < s_max)
        idx = jnp.where(ok, idx, s_max)  # out of range: dropped
        put = lambda buf, x: buf.at[idx].set(x.astype(buf.dtype), mode="drop")  # noqa: E731
        obs = ep.observations
        last = jnp.maximum(n - 1, 0)
        state = jax.tree.map(lambda a, b: jnp.where(n > 0, a, b), take(obs.state, last), c["state"])
        if config.stop_pos_m is None:
            success = c["success"]
        else:
            pos = jnp.linalg.norm(obs.poses[:, 0, :2] - goal[0, :2], axis=-1)
            yaw = jnp.abs(wrap_angle(obs.poses[:, 0, 2] - goal[0, 2]))
            hit = ok & (pos < config.stop_pos_m) & (yaw < config.stop_yaw_rad)
            success = c["success"] | jnp.any(hit)
        seg = c["seg"]
        if progress_fn is not None:
            jax.debug.callback(progress_fn, seg, n)
        return dict(
            state=state,
            steps=c["steps"] + n,
            seg=seg + 1,
            drift_stops=c["drift_stops"] + ep.num_replans,
            success=success,
            actions=put(c["actions"], ep.actions),
            qpos=put(c["qpos"], obs.state.qpos),
            qvel=put(c["qvel"], obs.state.qvel),
            poses=put(c["poses"], obs.poses),
            pusher=put(c["pusher"], obs.pusher),
            plan_id=put(c["plan_id"], jnp.full((seg_len,), seg, jnp.int32)),
            plans=jax.tree.map(lambda b, x: b.at[seg].set(x), c["plans"], pl),
            plan_start=jax.tree.map(lambda b, x: b.at[seg].set(x), c["plan_start"], c["state"]),
            plan_steps=c["plan_steps"].at[seg].set(n),
        )

    c = lax.while_loop(cond, body, carry0)
    steps = jnp.minimum(c["steps"], s_max)
    valid = jnp.arange(s_max) < steps
    last = jnp.maximum(steps - 1, 0)

    def hold(buf: Array, initial: Array) -> Array:  # repeat the last valid entry
        fill = jnp.where(steps > 0, buf[last], initial)
        return jnp.where(valid.reshape((-1,) + (1,) * (buf.ndim - 1)), buf, fill[None])

    first = take(c["plans"], 0)
    _, replayed = replay(scene, start, first.actions)
    gap = jnp.linalg.norm(replayed.poses[..., :2] - first.observations.poses[..., :2], axis=-1)
    gap = jnp.max(jnp.where(first.valid[:, None], gap, 0.0))
    return OracleEpisode(
        actions=c["actions"],
        qpos=c["qpos"],
        qvel=c["qvel"],
        poses=hold(c["poses"], obs0.poses),
        pusher=hold(c["pusher"], obs0.pusher),
        plan_id=c["plan_id"],
        valid=valid,
        initial_poses=obs0.poses,
        num_steps=steps,
        num_plans=c["seg"],
        num_drift_stops=c["drift_stops"],
        stopped_at_success=c["success"],
        plans=c["plans"],
        plan_start=c["plan_start"],
        plan_steps=c["plan_steps"],
        open_loop_poses=replayed.poses,
        open_loop_gap_m=gap,
    )


@functools.partial(
    jax.jit,
    static_argnames=(
        "scene",
        "mcts_config",
        "cem_config",
        "runner_config",
        "config",
        "progress_fn",
    ),
)
def run_oracle(
    scene: Scene,
    start_states: SimState,
    mcts_config: MCTSConfig,
    cem_config: CEMConfig | None,
    runner_config: RunnerConfig,
    key: Array,
    config: OracleConfig = DEFAULT_CONFIG,
    progress_fn: Callable[[Array, Array], None] | None = None,
) -> OracleEpisode:
    """Closed-loop MCTS + MPC on the true sim for a batch of starts (jitted, ``vmap``-ped).

    Args:
        scene: the scene (static; its identity keys the compile cache).
        start_states: :class:`~wpjax.sim.SimState` ``[B, ...]``.
        mcts_config: MCTS settings.
        cem_config: MPC settings; ``None``: ``runner_config.cem``.
        runner_config: closed-loop settings (``max_steps`` is the whole episode's budget,
            ``max_replans`` the number of plans after the first).
        key: PRNG key, split ``B`` ways (one per start).
        config: oracle settings.
        progress_fn: see :func:`oracle_episode` (``segment`` and the segment's ``steps``).

    Returns:
        :class:`OracleEpisode` with a leading ``[B]`` axis.
    """
    rc = _resolve(runner_config, cem_config)
    b = start_states.qpos.shape[0]
    one = functools.partial(
        oracle_episode,
        scene,
        mcts_config=mcts_config,
        runner_config=rc,
        config=config,
        progress_fn=progress_fn,
    )
    return jax.vmap(lambda s, k: one(s, key=k))(start_states, jax.random.split(key, b))


__all__ = ["OracleEpisode", "oracle_episode", "run_oracle"]
