"""Ground-truth task metrics."""

import jax.numpy as jnp
import numpy as np

from wpjax.sim import make_scene
from wpjax.sim.metrics import coverage, pose_errors, push_t_summary, success_at_any_time


def test_pose_errors_wrap_yaw():
    pos, yaw = pose_errors(jnp.array([0.03, 0.04, np.pi - 0.05]), jnp.array([0.0, 0.0, -np.pi]))
    np.testing.assert_allclose(pos, 0.05, rtol=1e-6)
    np.testing.assert_allclose(yaw, 0.05, atol=1e-5)


def test_success_needs_both_errors_at_the_same_time():
    pos = jnp.array([[0.01, 0.2, 0.06]])
    yaw = jnp.array([[0.5, 0.1, 0.1]])
    np.testing.assert_array_equal(success_at_any_time(pos, yaw)[0], [False, False, True, True])


def test_coverage_of_the_t():
    sc = make_scene("push_t")
    goal = sc.goal
    np.testing.assert_allclose(coverage(sc.table, 1, goal, goal), 1.0, atol=1e-4)
    far = goal.at[0, 0].add(0.3)
    assert float(coverage(sc.table, 1, far, goal)) == 0.0
    # Sliding the T along its stem axis by 15 mm: the overlap is computable by hand.
    # Stem (30 x 105 incl. the 15 mm overlap region) and crossbar (120 x 30) shifted along y:
    # crossbar overlap 120 x 15 + crossbar-over-stem 30 x 15 + stem overlap 30 x 75.
    yaw = float(goal[0, 2])
    d = 0.015 * np.array([-np.sin(yaw), np.cos(yaw)])
    shifted = goal.at[0, :2].add(jnp.asarray(d, jnp.float32))
    expect = (120 * 15 + 30 * 15 + 30 * 75) / 6300
    np.testing.assert_allclose(coverage(sc.table, 1, shifted, goal), expect, atol=0.01)


def test_push_t_summary():
    sc = make_scene("push_t")
    g = np.asarray(sc.goal)
    traj = np.repeat(g[None, None], 4, axis=1).repeat(2, axis=0)  # [2, 4, 1, 3]
    traj[1, :, 0, 0] += 0.06  # second trajectory always 6 cm off
    s = push_t_summary(sc, traj)
    assert s["success_2.5cm_frac"] == 0.5 and s["success_7.5cm_frac"] == 1.0
    assert s["coverage95_frac"] == 0.5
    np.testing.assert_allclose(s["final_err_cm_median"], 3.0, atol=1e-4)
