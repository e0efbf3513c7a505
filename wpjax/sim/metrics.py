"""Ground-truth task metrics: pose errors, success at distance thresholds, area coverage.

Push-T success in this project: at some time the T's yaw error is below 0.3 rad and its
position error below a threshold (2.5, 5, 7.5 or 10 cm). Positions are those of the T's centre
of mass (its body frame). Coverage is the benchmark's own metric: the fraction of the goal T's
area covered by the current T (success there means >= 95%).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from wpjax.sim.geometry import ShapeTable, object_sdf
from wpjax.sim.render import coverage as pixel_coverage

THRESHOLDS_M = (0.025, 0.05, 0.075, 0.10)
YAW_THRESHOLD = 0.3
COVERAGE_SUCCESS = 0.95


def wrap_angle(a):
    """Angles wrapped to [-pi, pi)."""
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


def pose_errors(pose, goal):
    """Position error (m) and absolute yaw error (rad) of ``pose [..., 3]`` vs ``goal [3]``."""
    pos = jnp.linalg.norm(pose[..., :2] - goal[..., :2], axis=-1)
    yaw = jnp.abs(wrap_angle(pose[..., 2] - goal[..., 2]))
    return pos, yaw


def success_at_any_time(pos_err, yaw_err, thresholds=THRESHOLDS_M,
                        yaw_threshold: float = YAW_THRESHOLD):
    """Whether, at some step, both errors are within bounds: ``bool [..., n_thresholds]``.

    Args:
        pos_err, yaw_err: ``[..., T]`` errors along a trajectory.
    """
    th = jnp.asarray(thresholds)
    ok = (pos_err[..., None] < th) & (yaw_err[..., None] < yaw_threshold)  # [..., T, n]
    return jnp.any(ok, axis=-2)


def _goal_grid(table: ShapeTable, obj: int, spacing: float):
    """Grid points (object frame) covering the object's bounding box, and the cell area."""
    sel = table.obj == obj
    lo = (table.pos[sel] - table.half[sel] - table.radius[sel, None]).min(0)
    hi = (table.pos[sel] + table.half[sel] + table.radius[sel, None]).max(0)
    n = np.ceil((hi - lo) / spacing).astype(int) + 2
    xs = lo[0] - spacing + (np.arange(n[0]) + 0.5) * spacing
    ys = lo[1] - spacing + (np.arange(n[1]) + 0.5) * spacing
    gx, gy = np.meshgrid(xs, ys)
    return np.stack([gx.ravel(), gy.ravel()], -1).astype(np.float32)


def coverage(table: ShapeTable, n_objects: int, body_poses, goal_poses, obj: int = 0,
             spacing: float = 0.001):
    """Fraction of the goal object's area covered by the object at ``body_poses``.

    Both shapes are rasterised with anti-aliased coverage on a ``spacing`` grid over the goal
    object's bounding box (1 mm by default: well under 1% error for the T). Only for objects
    made of one rigid body (the T, a cube).
    """
    local = jnp.asarray(_goal_grid(table, obj, spacing))
    g = goal_poses[int(np.asarray(table.body)[np.asarray(table.obj) == obj][0])]
    c, s = jnp.cos(g[2]), jnp.sin(g[2])
    pts = jnp.stack([g[0] + c * local[:, 0] - s * local[:, 1],
                     g[1] + s * local[:, 0] + c * local[:, 1]], -1)
    far = jnp.full((2,), 1e3, jnp.float32)  # keep the pusher out of the way
    d_goal, _ = object_sdf(table, n_objects, pts, goal_poses, far)
    d_now, _ = object_sdf(table, n_objects, pts, body_poses, far)
    a_goal = pixel_coverage(d_goal[obj], spacing)
    a_now = pixel_coverage(d_now[obj], spacing)
    return jnp.sum(a_goal * a_now) / jnp.sum(a_goal)


def push_t_summary(scene, poses_traj, goal=None) -> dict:
    """Success rates and errors over a batch of push-T trajectories.

    Args:
        scene: the push-T scene.
        poses_traj: ``[B, T, n_bodies, 3]`` ground-truth poses.
        goal: ``[n_bodies, 3]``, default ``scene.goal``.

    Returns:
        A flat dict: ``success_<cm>cm_frac`` for each threshold, ``coverage95_frac`` (coverage
        >= 95% at some time), ``final_err_cm_median``, ``final_yaw_err_rad_median``,
        ``best_coverage_mean``.
    """
    goal = scene.goal if goal is None else jnp.asarray(goal)
    poses_traj = jnp.asarray(poses_traj)
    pos, yaw = pose_errors(poses_traj[..., 0, :], goal[0])  # [B, T]
    succ = np.asarray(success_at_any_time(pos, yaw))  # [B, n]
    cov = jax.vmap(jax.vmap(lambda p: coverage(scene.table, scene.n_objects, p, goal)))(
        poses_traj)
    cov = np.asarray(cov)
    out = {f"success_{th * 100:g}cm_frac": float(succ[:, i].mean())
           for i, th in enumerate(THRESHOLDS_M)}
    out["coverage95_frac"] = float((cov.max(-1) >= COVERAGE_SUCCESS).mean())
    out["best_coverage_mean"] = float(cov.max(-1).mean())
    out["final_err_cm_median"] = float(np.median(np.asarray(pos[:, -1])) * 100)
    out["final_yaw_err_rad_median"] = float(np.median(np.asarray(yaw[:, -1])))
    return out
