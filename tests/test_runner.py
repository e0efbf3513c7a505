"""Closed-loop runner on the point-mass toy: tracking, re-planning on a push, replay."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from wpjax.planning import (
    CEMConfig,
    Environment,
    MCTSConfig,
    Plan,
    PlanningProblem,
    RunnerConfig,
    TrackingProblem,
    plan,
    rollout,
    run_episode,
)

GOAL = jnp.array([0.6, 0.4])
BUF = 32  # plan buffer length (steps)
HORIZON = 20  # steps of a straight-line plan


def model_step(_, x, action, key):
    x = x + 0.1 * jnp.clip(action, -1.0, 1.0)
    return x, x


def env_step(kick, state, action):
    """The true world: the same point mass, pushed by ``kick`` once, at step 9."""
    x, _ = model_step(None, state["x"], action, None)
    x = jnp.where(state["t"] == 9, x + kick, x)
    return {"x": x, "t": state["t"] + 1}


def env(kick) -> Environment:
    return Environment(
        step_fn=env_step,
        observe_fn=lambda p, s: s["x"],
        model_state_fn=lambda p, s: s["x"],
        params=jnp.asarray(kick, jnp.float32),
    )


def line_plan(key, x):
    """A feasible plan: constant velocity from ``x`` to the goal in ``HORIZON`` steps."""
    a = jnp.clip((GOAL - x) / (0.1 * HORIZON), -1.0, 1.0)
    actions = jnp.zeros((BUF, 2)).at[:HORIZON].set(a)
    _, obs = rollout(model_step, None, x, actions, key)
    valid = jnp.arange(BUF) < HORIZON
    return Plan(
        actions=actions,
        observations=jnp.where(valid[:, None], obs, 0.0),
        rewards=jnp.zeros(BUF),
        values=jnp.zeros(BUF // 4),
        nodes=jnp.full(BUF // 4, -1),
        valid=valid,
        length=jnp.int32(HORIZON),
        num_chunks=jnp.int32(HORIZON // 4),
    )


TRACKER = TrackingProblem(step_fn=model_step)
CONFIG = RunnerConfig(
    max_steps=48,
    exec_steps=2,
    replan_threshold=0.1,
    max_replans=2,
    cem=CEMConfig(
        window=4,
        num_knots=2,
        num_samples=16,
        num_elites=4,
        num_iterations=4,
        sigma_init=0.1,
        action_limit=1.0,
    ),
)
START = {"x": jnp.array([-0.5, -0.3]), "t": jnp.int32(0)}


def _replay(kick, actions):
    s, xs = START, []
    for a in actions:
        s = env_step(jnp.asarray(kick, jnp.float32), s, a)
        xs.append(s["x"])
    return np.stack(xs)


def test_tracks_a_feasible_plan_to_its_end():
    initial = line_plan(jax.random.key(0), START["x"])
    ep = jax.device_get(
        run_episode(env([0.0, 0.0]), TRACKER, line_plan, initial, START, CONFIG, jax.random.key(1))
    )
    n = int(ep.num_steps)
    assert bool(ep.reached_end) and n == HORIZON and int(ep.num_replans) == 0
    assert int(ep.num_updates) == HORIZON // CONFIG.exec_steps
    np.testing.assert_array_equal(ep.plan_index[:n], np.arange(n))
    assert np.all(ep.plan_id[:n] == 0) and np.all(~ep.valid[n:])
    np.testing.assert_allclose(ep.observations[n - 1], initial.observations[HORIZON - 1], atol=2e-2)
    np.testing.assert_allclose(ep.observations[n - 1], GOAL, atol=2e-2)
    assert np.all(ep.drift[: ep.num_updates] < CONFIG.replan_threshold)
    np.testing.assert_array_equal(ep.update_step[: ep.num_updates], np.arange(0, n, 2))
    # the log replays: the same actions from the same start give the same observations
    np.testing.assert_allclose(_replay([0.0, 0.0], ep.actions[:n]), ep.observations[:n], atol=1e-6)


def test_push_triggers_a_replan_and_the_new_plan_is_followed():
    kick = [0.0, -0.35]
    initial = line_plan(jax.random.key(0), START["x"])
    ep = jax.device_get(
        run_episode(env(kick), TRACKER, line_plan, initial, START, CONFIG, jax.random.key(1))
    )
    u = int(ep.num_updates)
    events = np.flatnonzero(ep.replanned[:u])
    assert int(ep.num_replans) == 1 and events.size == 1
    # the push happens in step 9 (executed by the update at step 8); the next update re-plans
    assert ep.update_step[events[0]] == 10
    assert ep.drift[events[0]] > CONFIG.replan_threshold
    assert np.all(ep.drift[: events[0]] < CONFIG.replan_threshold)
    n = int(ep.num_steps)
    assert bool(ep.reached_end) and n == 10 + HORIZON
    np.testing.assert_array_equal(ep.plan_id[:n], [0] * 10 + [1] * HORIZON)
    np.testing.assert_array_equal(ep.plan_index[10:n], np.arange(HORIZON))
    np.testing.assert_allclose(ep.observations[n - 1], GOAL, atol=2e-2)
    # the stored re-plan starts where the push left the point
    np.testing.assert_allclose(ep.plan_start_obs[1], ep.observations[9], atol=1e-6)
    np.testing.assert_allclose(ep.plans.observations[1, HORIZON - 1], GOAL, atol=1e-5)
    np.testing.assert_allclose(_replay(kick, ep.actions[:n]), ep.observations[:n], atol=1e-6)


def test_mcts_as_the_planner_inside_the_loop():
    """The runner calls an MCTS ``plan`` (initial plan and re-plans) under one ``jit``."""

    def prior(_, x, key, num):
        d = jax.random.uniform(key, (num, 1, 2), minval=-1.0, maxval=1.0)
        return jnp.broadcast_to(d, (num, 4, 2))

    def reward(_, frames, actions, goal):  # progress; the toy's previous point is known
        dist = lambda x: jnp.linalg.norm(x - goal, axis=-1)  # noqa: E731
        return dist(frames - 0.1 * jnp.clip(actions, -1.0, 1.0)) - dist(frames)

    config = MCTSConfig(
        num_children=4,
        num_expansions=24,
        max_iterations=96,
        num_sim_rollouts=2,
        sim_horizon=1,
        ucb_c=0.5,
        max_plan_chunks=8,
        answer="path_return",
    )

    def mcts_plan(key, x):
        problem = PlanningProblem(
            step_fn=model_step, prior_fn=prior, reward_fn=reward, goal=GOAL, root_state=x
        )
        return plan(problem, config, key)

    cfg = dataclasses.replace(CONFIG, max_steps=40)
    ep = jax.device_get(
        run_episode(env([0.0, -0.35]), TRACKER, mcts_plan, None, START, cfg, jax.random.key(2))
    )
    n = int(ep.num_steps)
    assert n > 0 and int(ep.num_replans) >= 1
    first = ep.plans.observations[0, ep.plans.length[0] - 1]
    start_d = float(jnp.linalg.norm(START["x"] - GOAL))
    assert float(jnp.linalg.norm(first - GOAL)) < 0.5 * start_d  # the plan heads for the goal
    assert float(np.linalg.norm(ep.observations[n - 1] - GOAL)) < 0.5 * start_d
    np.testing.assert_allclose(
        _replay([0.0, -0.35], ep.actions[:n]), ep.observations[:n], atol=1e-6
    )


def test_segment_progress_reports_each_active_problem_once_per_segment():
    """Under vmap, a problem that has finished gets no more progress callbacks: the reports
    are exactly the executed segments (the pushed problem needs two, the other one)."""
    from wpjax.planning.segments import segmented_episode

    spec = jax.eval_shape(line_plan, jax.random.key(0), START["x"])
    calls = []

    def one(kick, key):
        def stop(obs, valid):  # end the episode once the goal is reached
            return jnp.any(valid & (jnp.linalg.norm(obs - GOAL, axis=-1) < 0.02))

        return segmented_episode(env(kick), TRACKER, line_plan, spec, START, CONFIG, key, None,
                                 stop, lambda seg, n: calls.append((int(seg), int(n))))  # fmt: skip

    keys = jax.random.split(jax.random.key(0), 2)
    ep = jax.device_get(jax.jit(jax.vmap(one))(jnp.array([0.0, 0.3]), keys))
    jax.effects_barrier()
    assert ep.num_plans.tolist() == [1, 2]
    want = [(s, int(ep.plan_steps[b, s])) for b in range(2) for s in range(ep.num_plans[b])]
    assert sorted(calls) == sorted(want)
    assert sum(n for _, n in calls) == int(ep.num_steps.sum())
