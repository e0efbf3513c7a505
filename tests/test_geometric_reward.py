"""The geometric reward: the objective on poses, the reward on frames, and its gradients."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wpjax.rewards.geometric import (
    GeometricRewardConfig,
    action_cost,
    geometric_reward,
    pose_cost,
    pose_reward,
)
from wpjax.rewards.tracker import Tracker, TrackerConfig
from wpjax.rewards.tracker_data import TrackerDataConfig, synthetic_batch

CFG = GeometricRewardConfig()
T_PERIOD = jnp.asarray([2 * math.pi])
CUBE_PERIODS = jnp.asarray([math.pi / 2] * 3)


@pytest.fixture(scope="module")
def tiny():
    cfg = TrackerConfig(scene="push_t", resolution=16, channels=(8, 8), blocks=(1, 0),
                        keypoints=2, head_width=8)
    tracker, params = Tracker.create(cfg, jax.random.key(3, impl="unsafe_rbg"))
    # Scale the parameters up so the random tracker's output depends visibly on its input.
    params = jax.tree.map(lambda p: 3.0 * p, params)
    batch = jax.jit(lambda s: synthetic_batch(tracker, TrackerDataConfig(), s))(
        np.arange(4, dtype=np.uint32))
    return tracker, params, batch


def test_pose_reward_is_maximal_at_the_goal_and_respects_the_periods():
    goal = jnp.asarray([[0.0, 0.0, math.pi / 4]])
    rng = np.random.default_rng(0)
    others = goal + jnp.asarray(rng.normal(0, [0.05, 0.05, 0.5], (200, 1, 3)), jnp.float32)
    zero = jnp.zeros((1, 2))
    at_goal = pose_reward(CFG, goal[None], zero, goal, T_PERIOD)
    assert float(at_goal[0]) == 0.0
    r = pose_reward(CFG, others, jnp.zeros((200, 2)), goal, T_PERIOD)
    assert bool(jnp.all(r < 0))
    # Scales: 5 cm of position error or 0.3 rad of yaw error cost ≈ 1.
    shifted = goal.at[0, 0].add(0.05)
    turned = goal.at[0, 2].add(0.3)
    assert float(pose_cost(CFG, shifted, goal, T_PERIOD)) == pytest.approx(1.0, abs=0.03)
    assert float(pose_cost(CFG, turned, goal, T_PERIOD)) == pytest.approx(1.0, abs=0.03)
    # Monotone in each error; the T's yaw error peaks at a half turn, a cube's at 1/8 turn.
    costs = [float(pose_cost(CFG, goal.at[0, 2].add(d), goal, T_PERIOD))
             for d in (0.0, 0.5, 1.5, math.pi)]
    assert costs == sorted(costs)
    cubes = jnp.zeros((3, 3))
    quarter = cubes.at[:, 2].add(math.pi / 2)
    assert float(pose_cost(CFG, quarter, cubes, CUBE_PERIODS)) == pytest.approx(0.0, abs=1e-6)
    eighth = cubes.at[0, 2].add(math.pi / 4)
    assert float(pose_cost(CFG, eighth, cubes, CUBE_PERIODS)) > float(
        pose_cost(CFG, cubes.at[0, 2].add(0.3), cubes, CUBE_PERIODS))


def test_action_term():
    a = jnp.asarray([[0.0, 0.0], [0.2, 0.0], [0.2, -0.2]])
    np.testing.assert_allclose(action_cost(CFG, a), [0.0, 0.01, 0.02], rtol=1e-6)
    r = pose_reward(CFG, jnp.zeros((3, 1, 3)), a, jnp.zeros((1, 3)), T_PERIOD)
    np.testing.assert_allclose(r, [0.0, -0.01, -0.02], atol=1e-6)


def test_reward_on_frames_shapes_goal_frame_jit_and_vmap(tiny):
    tracker, params, batch = tiny
    reward = geometric_reward(tracker)
    assert geometric_reward(tracker) is reward  # cached: one function object per tracker
    frames, actions = batch["frames"], jnp.zeros((4, 2))
    goal = jnp.asarray([[0.0, 0.0, math.pi / 4]])
    r = jax.jit(reward)(params, frames, actions, goal)
    assert r.shape == (4,) and r.dtype == jnp.float32 and bool(jnp.all(jnp.isfinite(r)))
    # Same as the objective on the tracked poses.
    poses = tracker.poses(params, frames)
    np.testing.assert_allclose(r, pose_reward(CFG, poses, actions, goal, tracker.periods),
                               rtol=1e-5)
    # A goal frame: its own tracked poses; the goal frame itself scores the maximum, 0.
    r_frame = jax.jit(reward)(params, frames, actions, frames[2])
    assert float(r_frame[2]) == pytest.approx(0.0, abs=1e-5)
    assert int(jnp.argmax(r_frame)) == 2
    # vmap over a batch of trajectories (jitted: one program, not op by op).
    rb = jax.jit(jax.vmap(reward, in_axes=(None, 0, 0, None)))(
        params, jnp.stack([frames, frames[::-1]]), jnp.zeros((2, 4, 2)), goal)
    np.testing.assert_allclose(rb[0], r, rtol=1e-5)
    np.testing.assert_allclose(rb[1], r[::-1], rtol=1e-5)
    with pytest.raises(ValueError, match="goal must be poses"):
        reward(params, frames, actions, jnp.zeros((2, 3)))


def test_gradients_are_finite_and_match_finite_differences(tiny):
    tracker, params, batch = tiny
    reward = geometric_reward(tracker)
    x = batch["frames"].astype(jnp.float32) / 127.5 - 1.0  # float frames in [-1, 1]
    actions = jnp.asarray(np.random.default_rng(1).uniform(-0.2, 0.2, (4, 2)), jnp.float32)
    goal = jnp.asarray([[0.02, -0.01, 0.5]])
    w = jnp.asarray([1.0, -0.5, 2.0, 0.7])  # a weighted sum of the per-step rewards

    def total(x, a):
        return jnp.sum(w * reward(params, x, a, goal))

    value_and_grad = jax.jit(jax.value_and_grad(total, argnums=(0, 1)))  # values and gradient
    _, (gx, ga) = value_and_grad(x, actions)
    assert bool(jnp.all(jnp.isfinite(gx))) and bool(jnp.all(jnp.isfinite(ga)))
    assert float(jnp.abs(gx).max()) > 0.0
    np.testing.assert_allclose(ga, -w[:, None] * 2 * CFG.action_weight * actions /
                               CFG.action_limit**2, rtol=1e-5)

    def f(x, a):
        return value_and_grad(x, a)[0]

    rng = np.random.default_rng(2)
    for _ in range(3):  # directional derivatives along random directions
        v = jnp.asarray(rng.normal(size=x.shape), jnp.float32)
        v = v / jnp.linalg.norm(v)
        h = 1e-2
        fd = (float(f(x + h * v, actions)) - float(f(x - h * v, actions))) / (2 * h)
        assert float(jnp.vdot(gx, v)) == pytest.approx(fd, rel=0.05, abs=1e-3)
    # Also at the goal itself (softened norms: a finite, zero gradient of the pose term).
    at_goal = tracker.poses(params, x[:1])[0]
    g0 = jax.jit(jax.grad(lambda x: reward(params, x, jnp.zeros((1, 2)), at_goal)[0]))(x[:1])
    assert bool(jnp.all(jnp.isfinite(g0))) and float(jnp.abs(g0).max()) < 1e-3
