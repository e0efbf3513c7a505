"""Closed loop in plan segments: search a plan, track it with CEM-MPC until it ends or drifts,
search again from where the world is.

This is the episode of WorldPlanner (Alg. 1 + Alg. 2) as one pure function of the planner's
building blocks, shared by the oracle on the true simulator
(:mod:`wpjax.planning.oracle_loop`) and the agent that plans in a learned world model
(:mod:`wpjax.agent`). It imports no model: the environment, the MPC's model and the planner
come in as an :class:`~wpjax.planning.Environment`, a :class:`~wpjax.planning.TrackingProblem`
and a ``plan_fn``.

Why segments rather than the runner's own re-planning: under ``vmap`` a ``lax.cond`` with a
batched predicate runs both branches, so a runner that may re-plan in any update would run a
full search in every update of every problem; here each segment runs exactly one search per
problem, and the runner (:func:`wpjax.planning.run_episode`) gets a ``plan_fn`` that returns an
empty plan, which ends its episode at the first drift above ``d_max``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
from jax import lax

from wpjax.planning.cem import TrackingProblem
from wpjax.planning.mcts import Plan
from wpjax.planning.runner import Environment, RunnerConfig, run_episode
from wpjax.planning.tree import Array, PyTree


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SegmentedEpisode:
    """The log of one segmented episode; ``S = max_steps``, ``P = max_replans + 1`` plans.

    Attributes:
        actions: ``[S, A]`` executed actions (zeros past ``num_steps``).
        observations: pytree ``[S, ...]`` observation after each action (the start's
            observation before the first step is ``initial_observation``); entries past
            ``num_steps`` repeat the last one (the world rests), so a batch's logs align.
        plan_id: ``[S] int32`` the segment (plan) each action followed; ``-1`` past the end.
        valid: ``[S] bool`` steps executed.
        initial_observation: pytree, the observation of the start state.
        final_state: the environment state after the last step.
        num_steps: ``[] int32`` steps executed.
        num_plans: ``[] int32`` plans searched (segments run).
        num_drift_stops: ``[] int32`` segments ended by a drift above ``d_max``.
        stopped: ``[] bool`` ended by ``stop_fn``.
        plans: :class:`~wpjax.planning.Plan` ``[P, ...]``, every plan as searched (zeros
            unused), also those ``accept_fn`` refused.
        accepted: ``[P] bool`` whether each plan was executed (false for unused slots).
        plan_start: environment state ``[P, ...]`` each plan started from.
        plan_steps: ``[P] int32`` steps executed while following each plan.
    """

    actions: Array
    observations: PyTree
    plan_id: Array
    valid: Array
    initial_observation: PyTree
    final_state: PyTree
    num_steps: Array
    num_plans: Array
    num_drift_stops: Array
    stopped: Array
    plans: Plan
    accepted: Array
    plan_start: PyTree
    plan_steps: Array


def refuse_unless(plan: Plan, use: Array) -> Plan:
    """``plan`` when ``use``, else the same plan emptied (length 0, nothing valid)."""
    return dataclasses.replace(
        plan,
        valid=plan.valid & use,
        length=jnp.where(use, plan.length, 0),
        num_chunks=jnp.where(use, plan.num_chunks, 0),
    )


def hold_last(buf: Array, initial: Array, steps: Array) -> Array:
    """``buf [S, ...]`` with entries from ``steps`` on replaced by entry ``steps − 1`` (by
    ``initial`` when ``steps = 0``): a log whose world rests after its last step."""
    valid = jnp.arange(buf.shape[0]) < steps
    fill = jnp.where(steps > 0, buf[jnp.maximum(steps - 1, 0)], initial)
    return jnp.where(valid.reshape((-1,) + (1,) * (buf.ndim - 1)), buf, fill[None])


def _zeros(spec: PyTree) -> PyTree:
    return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), spec)


def _stack(tree: PyTree, n: int) -> PyTree:
    return jax.tree.map(lambda x: jnp.zeros((n, *jnp.shape(x)), jnp.asarray(x).dtype), tree)


def _report_if(progress_fn: Callable[[Array, Array], None]) -> Callable:
    """``progress_fn`` called only for an active problem (the host side of the callback)."""

    def report(seg, steps, active) -> None:
        if bool(active):
            progress_fn(seg, steps)

    return report


def segmented_episode(
    env: Environment,
    tracker: TrackingProblem,
    plan_fn: Callable[[Array, PyTree], Plan],
    plan_spec: Plan,
    start: PyTree,
    runner_config: RunnerConfig,
    key: Array,
    accept_fn: Callable[[Plan], Array] | None = None,
    stop_fn: Callable[[PyTree, Array], Array] | None = None,
    progress_fn: Callable[[Array, Array], None] | None = None,
) -> SegmentedEpisode:
    """One episode from ``start`` (unbatched; ``vmap`` it for a batch).

    A ``lax.while_loop`` over segments. Segment ``j`` (key ``fold_in(key, j)`` split into
    (plan, track)):

    1. ``plan_fn(k_plan, env.model_state_fn(env.params, state))`` searches a plan.
    2. If ``accept_fn(plan)`` is false the plan is emptied: the segment executes nothing and the
       next one searches again from the same state with a fresh key.
    3. :func:`~wpjax.planning.run_episode` tracks the plan with CEM-MPC, ``h_exec`` steps per
       update, until its end or a drift above ``d_max``.
    4. Its steps are appended to the log (a segment stops at the step budget ``max_steps``).

    The loop ends after ``max_steps`` steps, after ``max_replans + 1`` plans, or when
    ``stop_fn(observations [L], valid [L])`` says so for a segment's log.

    Args:
        env: the world the plan is executed in.
        tracker: the MPC's model and costs.
        plan_fn: ``plan_fn(key, model_state) -> Plan`` (e.g. MCTS in a model).
        plan_spec: the plan's shapes (``jax.ShapeDtypeStruct`` leaves), for the log buffers;
            ``L = plan_spec.actions.shape[0]`` is a segment's longest length.
        start: the start environment state.
        runner_config: step budget, ``h_exec``, ``d_max``, plan budget (``max_replans``) and
            CEM settings, all static.
        key: PRNG key.
        accept_fn: whether to execute a plan (``None``: always).
        stop_fn: early stop on a segment's observations (``None``: never).
        progress_fn: host callback ``progress_fn(segment, steps)`` after each segment
            (``jax.debug.callback``; under ``vmap`` once per problem and segment, not for the
            problems that have already finished).

    Returns:
        The :class:`SegmentedEpisode`.
    """
    s_max, n_plans = runner_config.max_steps, runner_config.max_replans + 1
    seg_len = plan_spec.actions.shape[0]
    a_dim = plan_spec.actions.shape[-1]
    seg_cfg = dataclasses.replace(runner_config, max_steps=seg_len, max_replans=1)
    obs0 = env.observe_fn(env.params, start)

    def stop_plan(k: Array, state: PyTree) -> Plan:  # an empty plan ends the runner's episode
        del k, state
        return _zeros(plan_spec)

    carry0 = dict(
        state=start,
        steps=jnp.int32(0),
        seg=jnp.int32(0),
        drift_stops=jnp.int32(0),
        stopped=jnp.zeros((), bool),
        actions=jnp.zeros((s_max, a_dim), jnp.float32),
        observations=_stack(obs0, s_max),
        plan_id=jnp.full((s_max,), -1, jnp.int32),
        plans=_stack(_zeros(plan_spec), n_plans),
        accepted=jnp.zeros((n_plans,), bool),
        plan_start=_stack(start, n_plans),
        plan_steps=jnp.zeros((n_plans,), jnp.int32),
    )

    def cond(c: dict) -> Array:
        return (c["seg"] < n_plans) & (c["steps"] < s_max) & ~c["stopped"]

    def body(c: dict) -> dict:
        k_plan, k_track = jax.random.split(jax.random.fold_in(key, c["seg"]))
        searched = plan_fn(k_plan, env.model_state_fn(env.params, c["state"]))
        use = jnp.ones((), bool) if accept_fn is None else accept_fn(searched)
        # Under vmap the loop runs its body for every problem until all are done: a problem
        # whose episode has ended (cond false) gets an empty plan, and no segment runs past
        # the step budget, so that no step is taken that the log drops (an environment that
        # acts on the world, wpjax.envs.ExternalBatch, would execute it).
        pl = refuse_unless(searched, use & cond(c))
        pl = dataclasses.replace(pl, length=jnp.minimum(pl.length, s_max - c["steps"]))
        ep = run_episode(env, tracker, stop_plan, pl, c["state"], seg_cfg, k_track)
        n = ep.num_steps
        idx = c["steps"] + jnp.arange(seg_len)
        ok = ep.valid & (idx < s_max)
        idx = jnp.where(ok, idx, s_max)  # out of range: dropped
        put = lambda buf, x: buf.at[idx].set(x.astype(buf.dtype), mode="drop")  # noqa: E731
        stopped = c["stopped"]
        if stop_fn is not None:
            stopped = stopped | stop_fn(ep.observations, ok)
        seg = c["seg"]
        if progress_fn is not None:
            # Under vmap the loop runs its body for every problem until all are done; the
            # callback is skipped for problems whose episode has already ended.
            jax.debug.callback(_report_if(progress_fn), seg, n, cond(c))
        return dict(
            state=ep.final_state,
            steps=c["steps"] + n,
            seg=seg + 1,
            drift_stops=c["drift_stops"] + ep.num_replans,
            stopped=stopped,
            actions=put(c["actions"], ep.actions),
            observations=jax.tree.map(put, c["observations"], ep.observations),
            plan_id=put(c["plan_id"], jnp.full((seg_len,), seg, jnp.int32)),
            plans=jax.tree.map(lambda b, x: b.at[seg].set(x), c["plans"], searched),
            accepted=c["accepted"].at[seg].set(use),
            plan_start=jax.tree.map(lambda b, x: b.at[seg].set(x), c["plan_start"], c["state"]),
            plan_steps=c["plan_steps"].at[seg].set(n),
        )

    c = lax.while_loop(cond, body, carry0)
    steps = jnp.minimum(c["steps"], s_max)
    valid = jnp.arange(s_max) < steps
    return SegmentedEpisode(
        actions=c["actions"],
        observations=jax.tree.map(lambda b, x: hold_last(b, x, steps), c["observations"], obs0),
        plan_id=c["plan_id"],
        valid=valid,
        initial_observation=obs0,
        final_state=c["state"],
        num_steps=steps,
        num_plans=c["seg"],
        num_drift_stops=c["drift_stops"],
        stopped=c["stopped"],
        plans=c["plans"],
        accepted=c["accepted"],
        plan_start=c["plan_start"],
        plan_steps=c["plan_steps"],
    )


__all__ = ["SegmentedEpisode", "hold_last", "refuse_unless", "segmented_episode"]
