"""The JAX camera: areas, centroids, shapes, occlusion and gradients."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wpjax.sim import make_scene
from wpjax.sim.scenes import OBJECT_COLOURS, T_AREA


@functools.cache
def scene(name, resolution=64, n_views=1):
    return make_scene(name, resolution=resolution, n_views=n_views)


def random_t_poses(n, seed=0):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-0.15, 0.15, (n, 2))
    yaw = rng.uniform(-np.pi, np.pi, (n, 1))
    return np.concatenate([xy, yaw], -1)[:, None].astype(np.float32)  # [n, 1, 3]


@pytest.mark.parametrize("resolution", [64, 96])
def test_t_area_and_centroid(resolution):
    sc = scene("push_t", resolution)
    cam = sc.cameras[0]
    px = cam.pixel_size(resolution)
    far = jnp.array([-0.23, -0.23])

    @jax.jit
    def masks(poses):
        return sc.masks(sc.state_from_poses(poses, far), amodal=True)[0]

    grid = np.arange(resolution) + 0.5
    for poses in random_t_poses(8):
        m = np.asarray(masks(jnp.asarray(poses)))
        area = m.sum() * px * px
        assert abs(area - T_AREA) / T_AREA < 0.03
        col = (m.sum(0) * grid).sum() / m.sum()
        row = (m.sum(1) * grid).sum() / m.sum()
        expect = np.asarray(cam.to_pixels(poses[0, :2], resolution))
        assert np.hypot(col - expect[0], row - expect[1]) < 0.5


def test_cube_areas_and_colours():
    sc = scene("push_cubes")
    poses = jnp.array([[-0.1, 0.0, 0.3], [0.05, 0.1, -0.7], [0.1, -0.12, 1.2]])
    s = sc.state_from_poses(poses, jnp.array([-0.22, 0.22]))
    m = np.asarray(jax.jit(lambda s: sc.masks(s, amodal=True))(s))
    px = sc.cameras[0].pixel_size(sc.config.resolution)
    true = (2 * sc.config.cube_half) ** 2
    np.testing.assert_allclose(m.sum((1, 2)) * px * px, true, rtol=0.03)
    img = np.asarray(jax.jit(sc.render)(s))
    for i, name in enumerate(sc.object_names):
        col, row = np.asarray(sc.cameras[0].to_pixels(poses[i, :2], 64)).astype(int)
        np.testing.assert_allclose(img[row, col] / 255.0, OBJECT_COLOURS[name], atol=0.01)


@pytest.mark.parametrize("name", ["push_t", "push_cubes", "push_chain"])
def test_image_shapes_and_views(name):
    for res, views in [(64, 1), (96, 2)]:
        sc = scene(name, res, views)
        s = jax.jit(sc.reset)(jax.random.PRNGKey(0))
        img = sc.render(s)
        assert img.shape == (res, res, 3 * views) and img.dtype == jnp.uint8
        assert sc.masks(s).shape == (sc.n_objects, res, res)
        assert float(sc.masks(s).sum()) > 5.0  # objects are visible
    with pytest.raises(ValueError, match="n_views"):
        make_scene(name, n_views=3)


def test_pusher_occludes_visible_mask():
    sc = scene("push_t")
    s = sc.state_from_poses(jnp.array([[0.0, 0.0, 0.0]]), jnp.array([0.0, 0.0]))
    amodal = float(sc.masks(s, amodal=True).sum())
    visible = float(sc.masks(s).sum())
    px = sc.cameras[0].pixel_size(64)
    disc = np.pi * sc.config.pusher_radius ** 2 / px ** 2
    assert abs((amodal - visible) - disc) / disc < 0.1


def test_float_render_is_differentiable():
    sc = scene("push_t", 32)
    s0 = sc.state_from_poses(jnp.array([[0.0, 0.0, 0.4]]), jnp.array([-0.2, -0.2]))
    target = sc.render_float(sc.state_from_poses(jnp.array([[0.02, 0.0, 0.4]]),
                                                 jnp.array([-0.2, -0.2])))

    def loss(qpos):
        img = sc.render_float(sc.set_state(None, qpos))
        return jnp.sum((img - target) ** 2)

    g = jax.grad(loss)(s0.qpos)
    assert np.isfinite(np.asarray(g)).all()
    assert float(g[2]) < 0.0  # moving the T toward the target in x lowers the loss
