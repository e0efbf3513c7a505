"""Colour-key segmentation and image-moment poses against rendered push-T frames."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wpjax.segment import colour_mask, moment_pose, pose_errors, t_pose_from_frame
from wpjax.sim import scenes
from wpjax.sim.scene import make_scene


@pytest.fixture(scope="module")
def rendered():
    scene = make_scene("push_t", resolution=64)
    rng = np.random.default_rng(0)
    lim = scene.config.board_half - 0.085
    n = 10
    poses = np.stack(
        [rng.uniform(-lim, lim, n), rng.uniform(-lim, lim, n), rng.uniform(-np.pi, np.pi, n)], 1
    ).astype(np.float32)
    poses[:4, 2] = [0.0, np.pi / 2, np.pi - 1e-3, -np.pi / 2]  # axis-aligned and near the wrap

    def one(p):
        state = scene.state_from_poses(p[None], jnp.array([0.4, 0.4]))  # pusher out of view
        return scene.render(state), scene.poses(state)[0]

    frames, true = jax.jit(jax.vmap(one))(jnp.asarray(poses))
    return scene, frames, true


def test_moment_pose_matches_rendered_poses(rendered):
    scene, frames, true = rendered
    est = jax.jit(jax.vmap(lambda f: t_pose_from_frame(scene, f)))(frames)  # works under vmap
    pos_err, yaw_err = pose_errors(est, true)
    assert float(jnp.max(pos_err)) < 0.003
    assert float(jnp.max(yaw_err)) < 0.05
    np.testing.assert_allclose(np.asarray(est[:, 3]), scenes.T_AREA, rtol=0.05)


def test_single_frame_and_hard_mask(rendered):
    scene, frames, true = rendered
    est = t_pose_from_frame(scene, frames[0])
    assert est.shape == (4,)
    hard = colour_mask(frames[0], scenes.OBJECT_COLOURS["t"], 0.3, background=None)
    assert set(np.unique(np.asarray(hard)).tolist()) <= {0.0, 1.0}
    pose = moment_pose(hard, scene.cameras[0], scene.config.resolution)
    assert float(pose_errors(pose, true[0])[0]) < 0.006  # pixel size 8 mm


def test_min_coverage_ignores_a_faint_tint(rendered):
    """Leaving out pixels covered 0.2 or less measures rendered T's nearly as well as the full
    soft mask does, and a faint wash of the T's colour over part of the board (as a 1-step
    world-model frame can carry) moves the full soft measurement but not this one."""
    scene, frames, true = rendered
    est = jax.jit(jax.vmap(lambda f: t_pose_from_frame(scene, f, min_coverage=0.2)))(frames)
    pos_err, yaw_err = pose_errors(est, true)
    assert float(jnp.max(pos_err)) < 0.003 and float(jnp.max(yaw_err)) < 0.08
    assert float(jnp.median(yaw_err)) < 0.02
    t_col = np.asarray(scenes.OBJECT_COLOURS["t"], np.float32)
    frame = np.asarray(frames[1], np.float32) / 255.0
    away = np.asarray(colour_mask(frames[1], scenes.OBJECT_COLOURS["t"], 0.25)) < 0.01
    wash = np.zeros(frame.shape[:2], bool)
    wash[:20, :] = True  # a 20-row band of the image, on the pixels away from the T
    wash &= away
    tinted = np.where(wash[..., None], 0.9 * frame + 0.1 * t_col, frame)
    tinted = jnp.asarray(np.round(tinted * 255), jnp.uint8)
    soft_err = pose_errors(t_pose_from_frame(scene, tinted), true[1])
    cut_err = pose_errors(t_pose_from_frame(scene, tinted, min_coverage=0.2), true[1])
    assert float(soft_err[0]) > 0.01 or float(soft_err[1]) > 0.2  # the tint pulls the soft one
    assert float(cut_err[0]) < 0.003 and float(cut_err[1]) < 0.08


def test_empty_mask_is_nan():
    scene = make_scene("push_t", resolution=16)
    pose = moment_pose(jnp.zeros((16, 16)), scene.cameras[0], 16)
    assert np.isnan(np.asarray(pose[:3])).all() and float(pose[3]) == 0.0


def test_low_resolution_ignores_wall_blends():
    scene = make_scene("push_t", resolution=16)  # border pixels blend background and walls
    poses = jnp.array([[0.05, -0.04, 0.7], [-0.1, 0.08, -2.5]])

    def one(p):
        state = scene.state_from_poses(p[None], jnp.array([0.4, 0.4]))
        return t_pose_from_frame(scene, scene.render(state))

    est = jax.vmap(one)(poses)
    pos_err, yaw_err = pose_errors(est, poses)
    assert float(jnp.max(pos_err)) < 0.005 and float(jnp.max(yaw_err)) < 0.1
    np.testing.assert_allclose(np.asarray(est[:, 3]), scenes.T_AREA, rtol=0.15)
