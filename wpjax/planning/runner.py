"""Closed loop: track a plan with CEM-MPC in an environment, re-plan when it drifts.

Each MPC update (one ``lax.while_loop`` iteration, the whole episode under ``jit``):

1. Observe the environment and compare with the plan's expected observation at the current
   plan index ``p`` (the plan's frame after ``p`` steps; the observation at planning time for
   ``p = 0``) with ``Environment.drift_fn``.
2. If the drift exceeds ``d_max`` (``replan_threshold``) and re-plans are left, call
   ``plan_fn(key, model_state)`` for a new plan from here and restart at ``p = 0``.
3. Optimise the next ``W`` actions with :func:`wpjax.planning.cem.track` around the plan's
   actions ``p … p + W − 1`` (zeros past the plan's end), following its frames (the last frame
   repeated past the end).
4. Execute ``h_exec`` of them (fewer at the end of the plan or of the step budget).

The episode ends at the end of the plan (``reached_end``) or after ``max_steps`` steps. The
:class:`Episode` holds everything needed to replay and inspect it: every action, observation,
plan index and plan id per step, the drift and re-plan flag per update, every plan used and the
observation it started from. Replaying ``actions`` from the same start state with the same
``env.step_fn`` reproduces the observations exactly.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
from jax import lax

from wpjax.planning.cem import CEMConfig, TrackingProblem, squared_distance, track
from wpjax.planning.mcts import Plan
from wpjax.planning.tree import Array, PyTree, take


def rms_distance(obs: PyTree, expected: PyTree) -> Array:
    """Root-mean-square difference of two observation pytrees (a scalar)."""
    one = jax.tree.map(lambda x: jnp.asarray(x)[None], (obs, expected))
    return jnp.sqrt(squared_distance(None, *one)[0])


def _identity_state(params: PyTree, env_state: PyTree) -> PyTree:
    return env_state


def _static(**kwargs: object) -> object:
    return dataclasses.field(metadata={"static": True}, **kwargs)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Environment:
    """The world the plan is executed in, as pure functions.

    Attributes:
        step_fn: ``step_fn(params, env_state, action [A]) -> env_state``.
        observe_fn: ``observe_fn(params, env_state) -> obs`` (a camera frame: the same pytree
            as one frame of the plan).
        model_state_fn: ``model_state_fn(params, env_state) -> state`` of the model the MPC and
            the planner roll out in (identity when the model is the environment itself; for a
            world model, keep the frame/action history inside ``env_state``).
        drift_fn: ``drift_fn(obs, expected) -> []`` distance compared with ``d_max``.
        params: parameters of the functions.
        step_if_fn: ``step_if_fn(params, env_state, action, on []) -> env_state``, the step
            where ``on`` and the state unchanged elsewhere, or ``None``. Without it the runner
            steps under ``lax.cond(on, step_fn, ...)``, which under ``vmap`` computes the step
            for every problem (a select) and cannot hold a host effect; with it the runner
            calls it unconditionally, so an environment that acts on the world (a batch of
            external environments, :class:`wpjax.envs.ExternalBatch`) sees ``on`` itself.
    """

    step_fn: Callable[[PyTree, PyTree, Array], PyTree] = _static()
    observe_fn: Callable[[PyTree, PyTree], PyTree] = _static()
    model_state_fn: Callable[[PyTree, PyTree], PyTree] = _static(default=_identity_state)
    drift_fn: Callable[[PyTree, PyTree], Array] = _static(default=rms_distance)
    params: PyTree = None
    step_if_fn: Callable[[PyTree, PyTree, Array, Array], PyTree] | None = _static(default=None)


@dataclasses.dataclass(frozen=True)
class RunnerConfig:
    """Static closed-loop settings.

    Attributes:
        max_steps: environment step budget ``S`` (also the log length).
        exec_steps: ``h_exec`` steps executed per MPC update.
        replan_threshold: ``d_max``; ``inf`` never re-plans.
        max_replans: ``R`` re-plans at most (plan buffer holds ``R + 1`` plans).
        cem: the MPC settings.
    """

    max_steps: int = 64
    exec_steps: int = 2
    replan_threshold: float = math.inf
    max_replans: int = 4
    cem: CEMConfig = dataclasses.field(default_factory=CEMConfig)

    def __post_init__(self) -> None:
        if self.max_steps < 1 or self.exec_steps < 1 or self.max_replans < 0:
            raise ValueError("RunnerConfig: max_steps, exec_steps >= 1 and max_replans >= 0")
        if self.exec_steps > self.cem.window:
            raise ValueError(
                f"RunnerConfig.exec_steps={self.exec_steps} exceeds the MPC window "
                f"{self.cem.window}"
            )


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Episode:
    """The log of one closed-loop episode; ``S = max_steps``, ``U = max_steps``, ``R`` re-plans.

    Attributes:
        actions: ``[S, A]`` executed actions.
        observations: pytree ``[S, ...]`` observation after each action.
        plan_index: ``[S] int32`` plan step each action was meant to execute.
        plan_id: ``[S] int32`` plan it belonged to (0: the initial plan, r: the r-th re-plan).
        valid: ``[S] bool`` steps executed.
        update_step: ``[U] int32`` env step at which each MPC update ran (-1: unused).
        drift: ``[U]`` drift measured at each update.
        replanned: ``[U] bool`` whether the update re-planned.
        plans: :class:`Plan` with a leading ``[R + 1]`` axis, every plan used (zeros unused).
        plan_start_obs: pytree ``[R + 1, ...]`` observation each plan started from.
        initial_observation: pytree, the observation before the first step.
        final_state: the environment state after the last executed step.
        num_steps: ``[] int32`` steps executed.
        num_updates: ``[] int32`` MPC updates.
        num_replans: ``[] int32`` re-plans.
        reached_end: ``[] bool`` the last plan was followed to its end.
    """

    actions: Array
    observations: PyTree
    plan_index: Array
    plan_id: Array
    valid: Array
    update_step: Array
    drift: Array
    replanned: Array
    plans: Plan
    plan_start_obs: PyTree
    initial_observation: PyTree
    final_state: PyTree
    num_steps: Array
    num_updates: Array
    num_replans: Array
    reached_end: Array


def _set(buf: PyTree, i: Array, x: PyTree, on: Array | bool = True) -> PyTree:
    return jax.tree.map(lambda b, v: b.at[i].set(jnp.where(on, v.astype(b.dtype), b[i])), buf, x)


@functools.partial(jax.jit, static_argnames=("plan_fn", "config"))
def run_episode(
    env: Environment,
    tracker: TrackingProblem,
    plan_fn: Callable[[Array, PyTree], Plan] | None,
    initial_plan: Plan | None,
    env_state: PyTree,
    config: RunnerConfig,
    key: Array,
) -> Episode:
    """Run one episode (see the module docstring).

    Args:
        env: the environment.
        tracker: the MPC's model and costs.
        plan_fn: ``plan_fn(key, model_state) -> Plan`` (static; a new closure recompiles), or
            ``None`` for no re-planning.
        initial_plan: the plan to track; ``None`` calls ``plan_fn`` first.
        env_state: the start state.
        config: static settings.
        key: PRNG key, split into (initial plan, loop); update ``u`` uses
            ``fold_in(loop_key, u)`` split into (re-plan, MPC).

    Returns:
        The :class:`Episode`.
    """
    cem, s_max, h = config.cem, config.max_steps, config.exec_steps
    k_first, key = jax.random.split(key)
    obs0 = env.observe_fn(env.params, env_state)
    if initial_plan is None:
        if plan_fn is None:
            raise ValueError("run_episode needs an initial_plan or a plan_fn")
        initial_plan = plan_fn(k_first, env.model_state_fn(env.params, env_state))
    a_dim = initial_plan.actions.shape[-1]
    stack = lambda x, n: jnp.zeros((n, *jnp.shape(x)), jnp.asarray(x).dtype)  # noqa: E731
    n_plans = config.max_replans + 1
    log = dict(
        actions=jnp.zeros((s_max, a_dim), jnp.float32),
        observations=jax.tree.map(lambda x: stack(x, s_max), obs0),
        plan_index=jnp.full(s_max, -1, jnp.int32),
        plan_id=jnp.full(s_max, -1, jnp.int32),
        update_step=jnp.full(s_max, -1, jnp.int32),
        drift=jnp.zeros(s_max, jnp.float32),
        replanned=jnp.zeros(s_max, bool),
        plans=_set(jax.tree.map(lambda x: stack(x, n_plans), initial_plan), 0, initial_plan),
        plan_start_obs=_set(jax.tree.map(lambda x: stack(x, n_plans), obs0), 0, obs0),
    )
    carry0 = dict(
        env_state=env_state,
        plan=initial_plan,
        start_obs=obs0,
        p=jnp.int32(0),
        plan_id=jnp.int32(0),
        steps=jnp.int32(0),
        updates=jnp.int32(0),
        replans=jnp.int32(0),
        done=initial_plan.length <= 0,
        log=log,
    )

    def update(c: dict) -> dict:
        k_plan, k_mpc = jax.random.split(jax.random.fold_in(key, c["updates"]))
        obs = env.observe_fn(env.params, c["env_state"])
        prev = take(c["plan"].observations, jnp.maximum(c["p"] - 1, 0))
        expected = jax.tree.map(lambda s, q: jnp.where(c["p"] > 0, q, s), c["start_obs"], prev)
        drift = env.drift_fn(obs, expected).astype(jnp.float32)
        log = dict(c["log"])
        if plan_fn is not None:
            need = (drift > config.replan_threshold) & (c["replans"] < config.max_replans)

            def replan(c: dict) -> dict:
                new = plan_fn(k_plan, env.model_state_fn(env.params, c["env_state"]))
                r = c["replans"] + 1
                lg = dict(
                    c["log"],
                    plans=_set(c["log"]["plans"], r, new),
                    plan_start_obs=_set(c["log"]["plan_start_obs"], r, obs),
                )
                return dict(
                    c, plan=new, start_obs=obs, p=jnp.int32(0), plan_id=r, replans=r, log=lg
                )

            c = lax.cond(need, replan, lambda c: c, c)
            log = dict(c["log"], replanned=c["log"]["replanned"].at[c["updates"]].set(need))
        plan, p = c["plan"], c["p"]
        # The MPC window around the plan.
        idx = p + jnp.arange(cem.window)  # [W]
        in_plan = idx < plan.length
        ci = jnp.clip(idx, 0, jnp.maximum(plan.length - 1, 0))
        nominal = jnp.where(in_plan[:, None], plan.actions[ci], 0.0)  # [W, A]
        reference = take(plan.observations, ci)  # [W, ...]
        model_state = env.model_state_fn(env.params, c["env_state"])
        actions = track(tracker, model_state, nominal, reference, cem, k_mpc).actions  # [W, A]
        n_exec = jnp.minimum(jnp.minimum(h, plan.length - p), s_max - c["steps"])

        def execute(carry: tuple, j: Array) -> tuple[tuple, None]:
            state, lg = carry
            on = j < n_exec
            if env.step_if_fn is not None:  # the environment takes `on` itself
                state = env.step_if_fn(env.params, state, actions[j], on)
            else:
                # a step not taken is not computed (unbatched): an external environment's step
                # may act on the world (wpjax.envs.External); under vmap this is a select
                state = lax.cond(on, lambda s: env.step_fn(env.params, s, actions[j]),
                                 lambda s: s, state)  # fmt: skip
            i = jnp.minimum(c["steps"] + j, s_max - 1)
            lg = dict(
                lg,
                actions=_set(lg["actions"], i, actions[j], on),
                observations=_set(lg["observations"], i, env.observe_fn(env.params, state), on),
                plan_index=_set(lg["plan_index"], i, p + j, on),
                plan_id=_set(lg["plan_id"], i, c["plan_id"], on),
            )
            return (state, lg), None

        log = dict(
            log,
            update_step=log["update_step"].at[c["updates"]].set(c["steps"]),
            drift=log["drift"].at[c["updates"]].set(drift),
        )
        (env_state, log), _ = lax.scan(execute, (c["env_state"], log), jnp.arange(h))
        p, steps = p + n_exec, c["steps"] + n_exec
        return dict(
            c,
            env_state=env_state,
            p=p,
            steps=steps,
            updates=c["updates"] + 1,
            done=(p >= plan.length) | (steps >= s_max),
            log=log,
        )

    c = lax.while_loop(lambda c: ~c["done"] & (c["updates"] < s_max), update, carry0)
    log = c["log"]
    return Episode(
        actions=log["actions"],
        observations=log["observations"],
        plan_index=log["plan_index"],
        plan_id=log["plan_id"],
        valid=log["plan_id"] >= 0,
        update_step=log["update_step"],
        drift=log["drift"],
        replanned=log["replanned"],
        plans=log["plans"],
        plan_start_obs=log["plan_start_obs"],
        initial_observation=obs0,
        final_state=c["env_state"],
        num_steps=c["steps"],
        num_updates=c["updates"],
        num_replans=c["replans"],
        reached_end=c["p"] >= c["plan"].length,
    )
