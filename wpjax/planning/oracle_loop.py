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
from jax.sharding import Mesh

from wpjax.parallel import split_batch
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
from wpjax.planning.runner import RunnerConfig
from wpjax.planning.segments import refuse_unless, segmented_episode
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

    :func:`wpjax.planning.segments.segmented_episode` with the true sim as both the world and
    the model: each segment plans with MCTS from the current sim state
    (:func:`wpjax.planning.plan` on :func:`planning_problem`) and tracks the plan with CEM-MPC
    on the sim until its end or until the drift exceeds ``d_max``
    (``runner_config.replan_threshold``).

    A plan whose ground-truth return does not exceed ``config.min_plan_return`` is not
    executed (the segment executes nothing, the T rests, and the next segment searches again
    from the same state with a fresh key). The loop ends after ``max_steps`` steps
    (``runner_config.max_steps``), after ``max_replans + 1`` plans, or at success when
    ``config.stop_pos_m`` is set.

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
    goal = scene.goal

    def make_plan(k: Array, state: SimState) -> Plan:
        return plan(planning_problem(scene, state, config), mcts_config, k)

    accept_fn = None
    if config.min_plan_return is not None:
        accept_fn = lambda pl: jnp.sum(pl.rewards) > config.min_plan_return  # noqa: E731
    stop_fn = None
    if config.stop_pos_m is not None:

        def stop_fn(obs: Frame, ok: Array) -> Array:
            pos = jnp.linalg.norm(obs.poses[:, 0, :2] - goal[0, :2], axis=-1)
            yaw = jnp.abs(wrap_angle(obs.poses[:, 0, 2] - goal[0, 2]))
            return jnp.any(ok & (pos < config.stop_pos_m) & (yaw < config.stop_yaw_rad))

    obs0 = observe(scene, start)
    spec = _plan_spec(obs0, scene.action_dim, mcts_config.plan_chunks, config.chunk_steps)
    ep = segmented_episode(
        env, tracker, make_plan, spec, start, runner_config, key, accept_fn, stop_fn, progress_fn
    )
    obs = ep.observations
    plans = jax.vmap(refuse_unless)(ep.plans, ep.accepted)  # refused plans: length 0
    first = take(plans, 0)
    _, replayed = replay(scene, start, first.actions)
    gap = jnp.linalg.norm(replayed.poses[..., :2] - first.observations.poses[..., :2], axis=-1)
    gap = jnp.max(jnp.where(first.valid[:, None], gap, 0.0))
    return OracleEpisode(
        actions=ep.actions,
        qpos=jnp.where(ep.valid[:, None], obs.state.qpos, 0.0),
        qvel=jnp.where(ep.valid[:, None], obs.state.qvel, 0.0),
        poses=obs.poses,
        pusher=obs.pusher,
        plan_id=ep.plan_id,
        valid=ep.valid,
        initial_poses=obs0.poses,
        num_steps=ep.num_steps,
        num_plans=ep.num_plans,
        num_drift_stops=ep.num_drift_stops,
        stopped_at_success=ep.stopped,
        plans=plans,
        plan_start=ep.plan_start,
        plan_steps=ep.plan_steps,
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
        "mesh",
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
    mesh: Mesh | None = None,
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
        mesh: split the batch over this mesh's devices (:func:`wpjax.parallel.split_batch`,
            the same keys as on one device); ``None``: one device.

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

    def local(start_states, keys):
        return jax.vmap(lambda s, k: one(s, key=k))(start_states, keys)

    keys = jax.random.split(key, b)
    return split_batch(local, mesh, (True, True))(start_states, keys)


__all__ = ["OracleEpisode", "oracle_episode", "run_oracle"]
