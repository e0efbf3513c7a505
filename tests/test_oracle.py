"""The oracle demonstrator: reward, prior, MCTS and the closed loop with the push-T sim as model.

MJX compiles slowly on the CPU, so the sim-backed checks share one tiny :func:`run_oracle` call
(a module fixture) and one jitted replay.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wpjax.planning import CEMConfig, MCTSConfig, RunnerConfig
from wpjax.planning.oracle import (
    Frame,
    OracleConfig,
    RewardParams,
    chunk_prior,
    follow_distance,
    observe,
    pose_error_units,
    pose_reward,
    potential,
    replay,
)
from wpjax.planning.oracle_loop import run_oracle
from wpjax.sim import make_scene
from wpjax.sim.geometry import object_sdf

GOAL = jnp.array([[0.0, 0.0, jnp.pi / 4]])
PARAMS = RewardParams()


@pytest.fixture(scope="module")
def scene():
    return make_scene("push_t")


def _frame(poses, pusher, prev_poses, prev_pusher):
    z = jnp.zeros(poses.shape[:-2] + (5,))
    return Frame(poses, pusher, prev_poses, prev_pusher, state=(z, z))


def test_potential_and_reward_peak_at_goal_and_are_differentiable():
    key = jax.random.PRNGKey(0)
    near = GOAL[0, :2] + jnp.array([0.03, 0.0])  # a pusher within the contact radius
    assert float(potential(PARAMS, GOAL, near, GOAL)) == pytest.approx(0.0, abs=1e-6)
    # random configurations all score below the goal, and further is worse
    k1, k2, k3 = jax.random.split(key, 3)
    poses = GOAL + jax.random.normal(k1, (256, 1, 3)) * jnp.array([0.1, 0.1, 1.0])
    pushers = jax.random.uniform(k2, (256, 2), minval=-0.25, maxval=0.25)
    phi = potential(PARAMS, poses, pushers, GOAL)
    assert phi.shape == (256,) and bool(jnp.all(phi < 0.0))
    shifts = jnp.array([0.0, 0.01, 0.03, 0.1])[:, None, None] * jnp.array([[1.0, 0.0, 0.0]])
    ladder = potential(PARAMS, GOAL + shifts, jnp.broadcast_to(near, (4, 2)), GOAL)
    assert bool(jnp.all(jnp.diff(ladder) < 0.0))
    # the success thresholds are one unit each: 5 cm alone or 0.3 rad alone is about -1
    assert float(pose_error_units(PARAMS, GOAL + jnp.array([0.05, 0, 0]), GOAL)) == pytest.approx(
        1.0, abs=0.03
    )
    assert float(pose_error_units(PARAMS, GOAL + jnp.array([0, 0, 0.3]), GOAL)) == pytest.approx(
        1.0, abs=0.03
    )

    # progress reward: from a fixed previous configuration, a step that ends at the goal
    # with no action is the best step; the sum over a window telescopes
    prev = jnp.broadcast_to(GOAL + jnp.array([0.04, -0.02, 0.2]), (256, 1, 3))
    prev_p = jnp.broadcast_to(near + 0.01, (256, 2))
    actions = jax.random.uniform(k3, (256, 2), minval=-0.2, maxval=0.2)
    r = pose_reward(PARAMS, _frame(poses, pushers, prev, prev_p), actions, GOAL)
    r_goal = pose_reward(
        PARAMS, _frame(GOAL[None], near[None], prev[:1], prev_p[:1]), jnp.zeros((1, 2)), GOAL
    )
    assert r.shape == (256,) and float(r_goal[0]) > float(r.max())
    chain = jnp.stack([prev[0], poses[0], poses[1], GOAL])  # [4, 1, 3]
    p_chain = jnp.stack([prev_p[0], near, near, near])
    window = _frame(chain[1:], p_chain[1:], chain[:-1], p_chain[:-1])
    r_win = pose_reward(PARAMS, window, jnp.zeros((3, 2)), GOAL)
    telescoped = potential(PARAMS, chain[-1], p_chain[-1], GOAL) - potential(
        PARAMS, chain[0], p_chain[0], GOAL
    )
    np.testing.assert_allclose(float(r_win.sum()), float(telescoped), rtol=1e-5, atol=1e-5)

    # jax.grad works, is finite everywhere (even exactly at the goal) and points uphill
    def total(poses, pusher, actions):
        return pose_reward(PARAMS, _frame(poses, pusher, prev[:1], prev_p[:1]), actions, GOAL).sum()

    for at in (GOAL[None], poses[:1]):
        g = jax.grad(total, argnums=(0, 1, 2))(at, near[None], actions[:1])
        assert all(bool(jnp.all(jnp.isfinite(x))) for x in g)
    g_pose = jax.grad(total)(poses[:1], pushers[:1], actions[:1])
    assert float(jnp.linalg.norm(g_pose)) > 0.0
    stepped = poses[:1] + 1e-3 * g_pose / jnp.linalg.norm(g_pose)
    assert float(total(stepped, pushers[:1], actions[:1])) > float(
        total(poses[:1], pushers[:1], actions[:1])
    )
    # the follow distance is zero on the plan itself and in cm²
    f = _frame(poses[:4], pushers[:4], poses[:4], pushers[:4])
    np.testing.assert_allclose(follow_distance(OracleConfig().distance, f, f), 0.0, atol=1e-9)
    moved = _frame(poses[:4] + jnp.array([0.01, 0, 0]), pushers[:4], poses[:4], pushers[:4])
    np.testing.assert_allclose(follow_distance(OracleConfig().distance, moved, f), 1.0, rtol=1e-4)


def test_prior_chunks_are_smooth_and_within_limits(scene):
    config = OracleConfig()
    prior = jax.jit(chunk_prior(scene, config), static_argnums=3)
    limit = scene.action_limit
    states = [scene.reset(k) for k in jax.random.split(jax.random.PRNGKey(1), 4)]
    chunks = [prior(None, s, jax.random.PRNGKey(i), 64) for i, s in enumerate(states)]
    chunks = np.stack([np.asarray(c) for c in chunks])  # [4, 64, T, 2]
    assert chunks.shape == (4, 64, config.chunk_steps, 2)
    assert np.all(np.abs(chunks) <= limit + 1e-6)
    # smooth: consecutive actions change little, far less than independent random actions
    jumps = np.abs(np.diff(chunks, axis=2))
    white = np.abs(np.diff(np.random.default_rng(0).uniform(-limit, limit, chunks.shape), axis=2))
    assert jumps.max() < 0.4 * limit and jumps.mean() < 0.25 * white.mean()
    # chunks move: mean speed at least a quarter of the limit; and they are diverse
    speed = np.linalg.norm(chunks, axis=-1)
    assert speed.mean() > 0.25 * limit
    assert np.std(chunks[:, :, -1], axis=1).min() > 0.2 * limit
    # the play-like bias: more chunks start heading at the T than uniform headings would
    s = states[0]
    to_t = np.asarray(scene.poses(s)[0, :2] - scene.pusher(s))
    cos = chunks[0, :, 1] @ to_t / (np.linalg.norm(chunks[0, :, 1], axis=-1) * np.linalg.norm(to_t))
    assert np.mean(cos > 0.9) > 0.3  # uniform headings: P(cos > 0.9) = 0.14
    # the first action blends in the pusher's current velocity (continuity between chunks)
    v = jnp.array([0.15, -0.1])
    going = dataclasses.replace(s, qvel=s.qvel.at[:2].set(v))
    first = [np.asarray(prior(None, x, jax.random.PRNGKey(9), 256))[:, 0] for x in (going, s)]
    shift = np.median(first[0] - first[1], axis=0)  # same draws; clipping aside, carry * v
    np.testing.assert_allclose(shift, config.carry * np.asarray(v), atol=1e-4)


# --- the sim-backed checks share one tiny closed-loop run ----------------------------------

TINY_MCTS = MCTSConfig(
    num_children=6,
    num_expansions=6,
    max_iterations=6,
    num_sim_rollouts=1,
    sim_horizon=0,
    ucb_c=0.5,
    min_visits=0,
    simulate_all_children=True,
    max_depth=3,
    max_plan_chunks=3,
    answer="path_return",
)
TINY_RUNNER = RunnerConfig(
    max_steps=16,
    exec_steps=2,
    replan_threshold=0.03,
    max_replans=2,
    cem=CEMConfig(
        window=4,
        num_knots=2,
        num_samples=4,
        num_elites=2,
        num_iterations=1,
        sigma_init=0.05,
        sigma_min=0.005,
        action_limit=0.2,
    ),
)
TINY_ORACLE = OracleConfig(chunk_steps=4, prior_knots=2)


def near_goal_start(scene):
    """The T 4 cm from the goal along +x at the goal yaw, the pusher just behind it (+x)."""
    t = jnp.asarray(scene.goal).at[0, 0].add(0.04)  # [1, 3]
    ray = t[0, :2] + jnp.linspace(0.0, 0.15, 301)[:, None] * jnp.array([1.0, 0.0])
    d_obj, _ = object_sdf(scene.table, scene.n_objects, ray, t, jnp.zeros(2))
    clear = d_obj[0] > scene.config.pusher_radius + 0.002
    return scene.state_from_poses(t, ray[jnp.argmax(clear)])


@pytest.fixture(scope="module")
def oracle_run(scene):
    starts = jax.tree.map(
        lambda a, b: jnp.stack([a, b]), near_goal_start(scene), scene.reset(jax.random.PRNGKey(3))
    )
    ep = run_oracle(scene, starts, TINY_MCTS, None, TINY_RUNNER, jax.random.PRNGKey(0), TINY_ORACLE)
    return starts, jax.device_get(ep)


def test_one_mcts_plan_on_the_sim_improves_the_ground_truth_error(scene, oracle_run):
    starts, ep = oracle_run
    first = jax.tree.map(lambda x: x[0, 0], ep.plans)  # start 0, plan 0
    n = int(first.length)
    assert n > 0 and n % TINY_ORACLE.chunk_steps == 0
    start_err = float(pose_error_units(PARAMS, jnp.asarray(ep.initial_poses[0]), scene.goal))
    # the plan's own prediction (the sim's states) and its open-loop replay on the sim agree...
    assert float(ep.open_loop_gap_m[0]) < 1e-4
    end = jnp.asarray(ep.open_loop_poses[0, n - 1])
    end_err = float(pose_error_units(PARAMS, end, scene.goal))
    # ...and the executed plan brings the T closer to the goal (pose error in threshold units)
    assert end_err < start_err - 0.05, (start_err, end_err)
    pos_before = float(jnp.linalg.norm(ep.initial_poses[0, 0, :2] - scene.goal[0, :2]))
    pos_after = float(jnp.linalg.norm(end[0, :2] - scene.goal[0, :2]))
    assert pos_after < pos_before
    assert float(first.rewards[:n].sum()) > 0.0  # its ground-truth return is positive
    # the plan's actions are prior chunks: within the limit
    assert np.all(np.abs(first.actions) <= scene.action_limit + 1e-6)


def test_closed_loop_runs_on_the_sim_and_its_log_replays(scene, oracle_run):
    starts, ep = oracle_run
    s_max = TINY_RUNNER.max_steps
    for b in range(2):
        n = int(ep.num_steps[b])
        assert 0 < n <= s_max and np.all(ep.valid[b, :n]) and not np.any(ep.valid[b, n:])
        assert 1 <= int(ep.num_plans[b]) <= TINY_RUNNER.max_replans + 1
        assert np.all(np.abs(ep.actions[b]) <= scene.action_limit + 1e-6)
        ids = ep.plan_id[b, :n]
        assert ids[0] == 0 and np.all(np.diff(ids) >= 0) and ids[-1] < ep.num_plans[b]
        steps = ep.plan_steps[b, : int(ep.num_plans[b])]
        assert steps.sum() >= n  # the last segment may run past the budget (cut there)
        # each later plan starts from the state the previous segment ended in
        ends = np.cumsum(steps)[:-1]
        for j, e in enumerate(ends):
            if 0 < e <= n:
                np.testing.assert_allclose(ep.plan_start.qpos[b, j + 1], ep.qpos[b, e - 1])
        # padded poses hold the last executed pose
        assert np.all(ep.poses[b, n:] == ep.poses[b, n - 1])

    # the logged actions, replayed on the sim from the starts, give the logged states
    replay_all = jax.jit(jax.vmap(functools.partial(replay, scene)))
    _, frames = replay_all(starts, jnp.asarray(ep.actions))
    for b in range(2):
        n = int(ep.num_steps[b])
        np.testing.assert_allclose(frames.state.qpos[b, :n], ep.qpos[b, :n], atol=1e-5)
        np.testing.assert_allclose(frames.poses[b, :n], ep.poses[b, :n], atol=1e-5)
        np.testing.assert_allclose(frames.state.qvel[b, :n], ep.qvel[b, :n], atol=1e-3)
    # the first observation of the log is the start's
    np.testing.assert_allclose(
        ep.initial_poses, np.asarray(jax.vmap(lambda s: observe(scene, s).poses)(starts))
    )
