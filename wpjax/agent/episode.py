"""Closed-loop episodes of the agent: MCTS in the world model, CEM-MPC tracking in the world
model, execution in the true simulator, and the ground truth of what happened.

:func:`agent_episode` is :func:`wpjax.planning.segments.segmented_episode` with the agent's
problems (:mod:`wpjax.agent.core`); :func:`run_agent` batches it over start states as one
jitted, ``vmap``-ped call. Besides the closed loop, every episode also reports the first plan
two other ways (issue 7's three protocols):

1. *inside the world model*: the first plan's generated frames (``first_plan``; judge them with
   a pose tracker, :func:`wpjax.agent.judge.tracked_poses`);
2. *open loop on the simulator*: the first plan's actions replayed from the start state
   (``open_loop_poses``);
3. *closed loop*: the executed episode (``poses``), each step's ground-truth poses recovered by
   replaying the executed actions from the start state (the simulator is deterministic, so the
   replay is the episode).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
from jax.sharding import Mesh

from wpjax.agent.core import Agent, AgentFrame, AgentParams, EnvState
from wpjax.parallel import split_batch
from wpjax.planning.cem import CEMConfig
from wpjax.planning.mcts import MCTSConfig, Plan, plan
from wpjax.planning.runner import RunnerConfig
from wpjax.planning.segments import SegmentedEpisode, hold_last, segmented_episode
from wpjax.planning.tree import Array, rollout, take

if TYPE_CHECKING:  # the scene needs MuJoCo; external episodes do not
    from wpjax.sim import Scene, SimState


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class AgentEpisode:
    """One episode of the agent; ``S = max_steps``, ``L = plan_chunks·T_chunk``.

    Attributes:
        log: the :class:`~wpjax.planning.segments.SegmentedEpisode` (camera frames as
            :class:`~wpjax.agent.AgentFrame` observations, actions, every plan).
        poses: ``[S, n_bodies, 3]`` ground-truth object poses after each executed action; the
            last one repeats past ``log.num_steps``.
        pusher: ``[S, 2]`` ground-truth pusher centre, likewise.
        initial_poses: ``[n_bodies, 3]`` at the start.
        first_plan: the first :class:`~wpjax.planning.Plan` as searched (its
            ``observations`` are the world model's frames), executed or not
            (``log.accepted[0]``).
        open_loop_poses: ``[L, n_bodies, 3]`` the first plan's actions replayed on the
            simulator from the start (zero actions past its end).
        open_loop_pusher: ``[L, 2]`` the pusher along that replay.
    """

    log: SegmentedEpisode
    poses: Array
    pusher: Array
    initial_poses: Array
    first_plan: Plan
    open_loop_poses: Array
    open_loop_pusher: Array


def plan_spec(agent: Agent, mcts_config: MCTSConfig, image_shape: tuple[int, ...]) -> Plan:
    """The shapes of the agent's MCTS plans (``jax.ShapeDtypeStruct`` leaves)."""
    n, chunks = mcts_config.plan_chunks * agent.chunk, mcts_config.plan_chunks
    a_dim = agent.world_model.config.denoiser.action_dim
    sds = jax.ShapeDtypeStruct
    frame = AgentFrame(
        image=sds((n, *image_shape), jnp.uint8),
        value=sds((n,), jnp.float32),
        prev_value=sds((n,), jnp.float32),
    )
    return Plan(
        actions=sds((n, a_dim), jnp.float32),
        observations=frame,
        rewards=sds((n,), jnp.float32),
        values=sds((chunks,), jnp.float32),
        nodes=sds((chunks,), jnp.int32),
        valid=sds((n,), jnp.bool_),
        length=sds((), jnp.int32),
        num_chunks=sds((), jnp.int32),
    )


def _replay(scene: Scene, sim: SimState, actions: Array) -> tuple[Array, Array]:
    """Ground-truth ``(poses [T, n, 3], pusher [T, 2])`` of ``actions [T, A]`` from ``sim``."""

    def step(params, state, action, key):
        del params, key
        new = scene.step(state, action)
        return new, (scene.poses(new), scene.pusher(new))

    _, (poses, pusher) = rollout(step, None, sim, actions, jax.random.key(0))
    return poses, pusher


def _segments(
    agent: Agent,
    world,
    params: AgentParams,
    start: EnvState,
    mcts_config: MCTSConfig,
    runner_config: RunnerConfig,
    key: Array,
    min_plan_return: float | None,
    progress_fn: Callable[[Array, Array], None] | None,
) -> SegmentedEpisode:
    """The agent's segmented closed loop in ``world`` (see :func:`agent_episode`)."""
    env, tracker = agent.environment(world, params), agent.tracking_problem(params)

    def plan_fn(k: Array, state) -> Plan:
        return plan(agent.planning_problem(params, state), mcts_config, k)

    accept_fn = None
    if min_plan_return is not None:
        accept_fn = lambda pl: jnp.sum(pl.rewards) > min_plan_return  # noqa: E731
    spec = plan_spec(agent, mcts_config, start.agent.model.frames.shape[1:])
    return segmented_episode(
        env, tracker, plan_fn, spec, start, runner_config, key, accept_fn, None, progress_fn
    )


def agent_episode(
    agent: Agent,
    scene: Scene,
    params: AgentParams,
    start: EnvState,
    mcts_config: MCTSConfig,
    runner_config: RunnerConfig,
    key: Array,
    min_plan_return: float | None = 0.0,
    progress_fn: Callable[[Array, Array], None] | None = None,
) -> AgentEpisode:
    """One closed-loop episode from ``start`` (unbatched; :func:`run_agent` batches it).

    Each segment searches a plan with MCTS in the world model from the current camera history
    and tracks it with CEM-MPC in the world model, executing ``h_exec`` steps per update on
    the simulator, until the plan ends or the camera image drifts from the plan's frame by
    more than ``d_max`` (RMS, [0, 1] units; ``runner_config.replan_threshold``).

    Args:
        agent: the agent (static).
        scene: the simulator the plans are executed in (static).
        params: the agent's parameters.
        start: the start (:meth:`Agent.env_state`).
        mcts_config: MCTS settings (static).
        runner_config: the episode's step budget, ``h_exec``, ``d_max``, plan budget
            (``max_replans + 1`` segments) and CEM settings (static).
        key: PRNG key.
        min_plan_return: execute a plan only if its predicted (shaped) return exceeds this;
            ``None``: execute every plan.
        progress_fn: host callback ``progress_fn(segment, steps)`` after each segment.

    Returns:
        The :class:`AgentEpisode`.
    """
    log = _segments(agent, scene, params, start, mcts_config, runner_config, key,
                    min_plan_return, progress_fn)  # fmt: skip
    poses, pusher = _replay(scene, start.sim, log.actions)
    poses0, pusher0 = scene.poses(start.sim), scene.pusher(start.sim)

    first = take(log.plans, 0)
    planned = jnp.where(first.valid[:, None], first.actions, 0.0)  # the plan as searched
    open_loop, open_pusher = _replay(scene, start.sim, planned)
    return AgentEpisode(
        log=log,
        poses=hold_last(poses, poses0, log.num_steps),
        pusher=hold_last(pusher, pusher0, log.num_steps),
        initial_poses=poses0,
        first_plan=first,
        open_loop_poses=open_loop,
        open_loop_pusher=open_pusher,
    )


@functools.partial(
    jax.jit,
    static_argnames=(
        "agent",
        "scene",
        "mcts_config",
        "cem_config",
        "runner_config",
        "min_plan_return",
        "progress_fn",
        "mesh",
    ),
)
def run_agent(
    agent: Agent,
    scene: Scene,
    params: AgentParams,
    starts: EnvState,
    mcts_config: MCTSConfig,
    cem_config: CEMConfig | None,
    runner_config: RunnerConfig,
    key: Array,
    min_plan_return: float | None = 0.0,
    progress_fn: Callable[[Array, Array], None] | None = None,
    mesh: Mesh | None = None,
) -> AgentEpisode:
    """Closed-loop episodes for a batch of starts (jitted, ``vmap``-ped over starts).

    Args:
        agent: the agent (static; identity-hashed).
        scene: the simulator (static).
        params: the agent's parameters (shared by the batch).
        starts: :class:`~wpjax.agent.EnvState` ``[B, ...]`` (goals included, one per start).
        mcts_config: MCTS settings.
        cem_config: MPC settings; ``None``: ``runner_config.cem``.
        runner_config: closed-loop settings.
        key: PRNG key, split ``B`` ways.
        min_plan_return: see :func:`agent_episode`.
        progress_fn: see :func:`agent_episode`.
        mesh: split the batch over this mesh's devices
            (:func:`wpjax.parallel.split_batch`: each device plans its own problems, with the
            same keys as on one device); ``None``: one device.

    Returns:
        :class:`AgentEpisode` with a leading ``[B]`` axis.
    """
    if cem_config is not None:
        runner_config = dataclasses.replace(runner_config, cem=cem_config)
    b = starts.sim.qpos.shape[0]

    def local(params, starts, keys):
        one = functools.partial(
            agent_episode,
            agent,
            scene,
            params,
            mcts_config=mcts_config,
            runner_config=runner_config,
            min_plan_return=min_plan_return,
            progress_fn=progress_fn,
        )
        return jax.vmap(lambda s, k: one(s, key=k))(starts, keys)

    keys = jax.random.split(key, b)
    return split_batch(local, mesh, (False, True, True))(params, starts, keys)


def external_episode(
    agent: Agent,
    external,
    params: AgentParams,
    frames: Array,
    actions: Array,
    goal,
    mcts_config: MCTSConfig,
    runner_config: RunnerConfig,
    key: Array,
    min_plan_return: float | None = 0.0,
) -> SegmentedEpisode:
    """One closed-loop episode of the agent in an external environment (jitted, unbatched).

    The same loop as :func:`agent_episode` (MCTS and CEM-MPC in the world model, re-planning
    on image drift), executed through ``external`` (a :class:`wpjax.envs.External` just
    :meth:`~wpjax.envs.External.reset`, whose ``observe`` returns the frames the world model
    sees): each committed action runs once on the real environment, in order, and
    ``external.success`` afterwards is the environment's own success signal. There is no
    ground-truth replay (the environment's state is not known to JAX); ``external.infos`` holds
    what the environment reported after every step.

    Args:
        agent: the agent.
        external: the environment, reset.
        params: the agent's parameters.
        frames: ``uint8 [h, H, W, C]`` the history (oldest first; the last is the reset's
            observation; repeat it for a fresh start).
        actions: ``[h, A]`` the actions that led to ``frames`` (zeros for a fresh start).
        goal: the reward's goal.
        mcts_config, runner_config, key, min_plan_return: as for :func:`agent_episode`.

    Returns:
        The :class:`~wpjax.planning.segments.SegmentedEpisode`.
    """
    from wpjax.envs.external import ExternalState

    start_world = ExternalState(t=jnp.int32(external.steps),
                                action=jnp.zeros(external.action_dim, jnp.float32))  # fmt: skip
    start = agent.env_state(external, params, start_world, frames, actions, goal)
    return _external_segments(agent, external, params, start, mcts_config, runner_config, key,
                              min_plan_return)  # fmt: skip


def external_episodes(
    agent: Agent,
    batch,
    params: AgentParams,
    frames: Array,
    actions: Array,
    goals,
    mcts_config: MCTSConfig,
    runner_config: RunnerConfig,
    keys: Array,
    min_plan_return: float | None = 0.0,
) -> SegmentedEpisode:
    """A batch of :func:`external_episode` as one jitted, ``vmap``-ped call: problem ``b`` in
    ``batch.externals[b]`` (a :class:`wpjax.envs.ExternalBatch` just
    :meth:`~wpjax.envs.ExternalBatch.reset`), every environment stepped once per step of the
    batch (one host call), each executing exactly the steps its problem's log holds.

    Args:
        agent: the agent.
        batch: the environments, reset.
        params: the agent's parameters (shared).
        frames: ``uint8 [B, h, H, W, C]`` each problem's history (as :func:`external_episode`).
        actions: ``[B, h, A]``.
        goals: the reward's goal with a leading ``[B]`` axis.
        mcts_config, runner_config, min_plan_return: as for :func:`agent_episode`.
        keys: ``[B]`` PRNG keys, one per problem (problem ``b`` then runs as
            :func:`external_episode` with ``keys[b]`` would, up to the numerics of a batch).

    Returns:
        The :class:`~wpjax.planning.segments.SegmentedEpisode` with a leading ``[B]`` axis.
    """
    from wpjax.envs.external import ExternalState

    n = len(batch)
    if jnp.shape(frames)[0] != n or jnp.shape(actions)[0] != n or jnp.shape(keys)[0] != n:
        raise ValueError(f"external_episodes: {n} environments, but frames, actions and keys "
                         f"hold {jnp.shape(frames)[0]}, {jnp.shape(actions)[0]} and "
                         f"{jnp.shape(keys)[0]} problems")  # fmt: skip
    world = ExternalState(t=jnp.asarray([e.steps for e in batch.externals], jnp.int32),
                          action=jnp.zeros((n, batch.action_dim), jnp.float32),
                          env=jnp.arange(n, dtype=jnp.int32))  # fmt: skip
    starts = jax.vmap(lambda w, f, a, g: agent.env_state(batch, params, w, f, a, g))(
        world, frames, actions, goals)
    return _external_batch_segments(agent, batch, params, starts, mcts_config, runner_config,
                                    keys, min_plan_return)  # fmt: skip


# one compilation per (agent, external, settings): the episodes of one External reuse it
_external_segments = jax.jit(
    lambda agent, ext, params, start, mcts, runner, key, min_ret: _segments(
        agent, ext, params, start, mcts, runner, key, min_ret, None),
    static_argnums=(0, 1, 4, 5, 7),
)  # fmt: skip


_external_batch_segments = jax.jit(
    lambda agent, batch, params, starts, mcts, runner, keys, min_ret: jax.vmap(
        lambda s, k: _segments(agent, batch, params, s, mcts, runner, k, min_ret, None))(
        starts, keys),
    static_argnums=(0, 1, 4, 5, 7),
)  # fmt: skip


__all__ = ["AgentEpisode", "agent_episode", "external_episode", "external_episodes",
           "plan_spec", "run_agent"]
