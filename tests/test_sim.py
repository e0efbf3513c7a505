"""Physics checks of the three MJX scenes."""

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from wpjax.sim import make_scene
from wpjax.sim.geometry import object_sdf, shape_world_poses

NAMES = ["push_t", "push_cubes", "push_chain"]


@functools.cache
def scene(name):
    return make_scene(name)


@functools.cache
def _stepper(name):
    """Jitted: n control steps with a fixed action (n traced: one compile per scene)."""
    sc = scene(name)

    @jax.jit
    def run(state, action, n):
        return jax.lax.fori_loop(0, n, lambda _, s: sc.step(s, action), state)

    return run


def stepper(name, n):
    return lambda state, action: _stepper(name)(state, action, n)


@pytest.mark.parametrize("name", NAMES)
def test_put_model_and_supported_collisions(name):
    sc = scene(name)
    m = mjx.put_model(sc.mj_model)  # raises for collision pairs MJX does not implement
    assert m.nq == sc.nq
    kinds = {int(t) for t in sc.mj_model.geom_type}
    assert int(mujoco.mjtGeom.mjGEOM_CYLINDER) not in kinds
    # One control step runs and stays finite.
    s = stepper(name, 1)(jax.jit(sc.reset)(jax.random.PRNGKey(0)), jnp.array([0.1, -0.1]))
    assert np.isfinite(np.asarray(s.qpos)).all()


def test_unknown_option_and_scene():
    with pytest.raises(ValueError, match="resolutoin"):
        make_scene("push_t", resolutoin=64)
    with pytest.raises(ValueError, match="push_x"):
        make_scene("push_x")


@pytest.mark.parametrize("name", NAMES)
def test_free_pusher_tracks_commanded_velocity(name):
    sc = scene(name)
    # Objects at their goal (centre), pusher in a free corner moving away from them.
    s = sc.state_from_poses(sc.goal, jnp.array([-0.2, -0.2]))
    v = jnp.array([0.1, 0.05])
    s = stepper(name, 1)(s, v)  # let the actuator settle
    p0 = sc.pusher(s)
    s = stepper(name, 3)(s, v)
    measured = (sc.pusher(s) - p0) / (3 * sc.dt)
    np.testing.assert_allclose(measured, v, rtol=0.05)
    # Commands are clipped to the action limit.
    s = stepper(name, 1)(sc.state_from_poses(sc.goal, jnp.array([-0.2, -0.2])),
                         jnp.array([5.0, 0.0]))
    assert abs(float(s.qvel[0]) - sc.action_limit) < 0.02 * sc.action_limit


@pytest.mark.parametrize("name", ["push_t", "push_cubes"])
def test_pushed_object_moves_then_stops(name):
    sc = scene(name)
    s = sc.state_from_poses(sc.goal, jnp.array([-0.13, 0.0]))
    s = stepper(name, 6)(s, jnp.array([0.15, 0.0]))
    moved = sc.poses(s)[0, 0] - sc.goal[0, 0]
    assert moved > 0.03
    s = stepper(name, 2)(s, jnp.zeros(2))  # released: comes to rest within one step
    p1 = sc.poses(s)
    s = stepper(name, 5)(s, jnp.zeros(2))
    np.testing.assert_allclose(sc.poses(s), p1, atol=1e-4)
    assert np.abs(np.asarray(s.qvel)).max() < 1e-3


def test_pushing_one_cube_moves_another():
    sc = scene("push_cubes")
    # Red cube between the pusher and the green one; yellow far away.
    poses = jnp.array([[0.0, 0.0, 0.0], [0.06, 0.0, 0.0], [0.0, 0.18, 0.0]])
    s = sc.state_from_poses(poses, jnp.array([-0.05, 0.0]))
    s = stepper("push_cubes", 6)(s, jnp.array([0.15, 0.0]))
    p = sc.poses(s)
    assert float(p[1, 0]) > 0.06 + 0.02  # green moved by cube-cube contact
    assert float(sc.object_distances(s)[1]) > 0.01  # ...and the pusher never touched it
    np.testing.assert_allclose(p[2], poses[2], atol=1e-4)  # yellow untouched


@functools.cache
def _batch_stepper(name):
    """Jitted: a batch of states driven by ``actions [steps, batch, 2]`` (one compile per scene
    and shape: the random-pushing and the batching checks share it)."""
    sc = scene(name)

    @jax.jit
    def run(s0, actions):
        def body(s, a):
            s = jax.vmap(sc.step)(s, a)
            return s, (jax.vmap(sc.poses)(s), s)

        _, (poses, states) = jax.lax.scan(body, s0, actions)
        return poses, states

    return run


PUSH_KEY, RESET_KEY = jax.random.split(jax.random.PRNGKey(1)), jax.random.PRNGKey(2)


@functools.cache
def resets(name):
    """One jitted, vmapped reset per scene: 4 starts for the random pushing (keys from
    ``PUSH_KEY[0]``), then 32 for the reset checks (keys from ``RESET_KEY``)."""
    sc = scene(name)
    keys = jnp.concatenate([jax.random.split(PUSH_KEY[0], 4), jax.random.split(RESET_KEY, 32)])
    return jax.jit(jax.vmap(sc.reset))(keys)


@functools.cache
def random_pushing(name, steps=40, batch=4):
    """Drive the pusher with full-speed random actions, switching every 4 steps."""
    sc = scene(name)
    s0 = jax.tree.map(lambda x: x[:batch], resets(name))
    acts = jax.random.uniform(PUSH_KEY[1], (steps // 4, batch, 2), minval=-1, maxval=1)
    acts = jnp.repeat(acts, 4, axis=0) * sc.action_limit
    return _batch_stepper(name)(s0, acts)


@pytest.mark.parametrize("name", NAMES)
def test_objects_stay_on_board(name):
    sc = scene(name)
    poses, states = random_pushing(name)
    pusher = np.asarray(states.qpos[..., :2])
    centres, yaws = jax.vmap(jax.vmap(lambda p, q: shape_world_poses(sc.table, p, q)))(
        poses, jnp.asarray(pusher))
    # The farthest extent of each shape from the board centre along x and y.
    half, rad = sc.table.half, sc.table.radius
    c, s = np.abs(np.cos(np.asarray(yaws))), np.abs(np.sin(np.asarray(yaws)))
    ext_x = np.abs(np.asarray(centres[..., 0])) + c * half[:, 0] + s * half[:, 1] + rad
    ext_y = np.abs(np.asarray(centres[..., 1])) + s * half[:, 0] + c * half[:, 1] + rad
    limit = sc.config.board_half + 0.003  # contact softness allows a few mm of penetration
    assert ext_x.max() < limit and ext_y.max() < limit
    assert np.isfinite(np.asarray(states.qpos)).all()


def test_chain_links_stay_joined_and_poses_match_mujoco():
    sc = scene("push_chain")
    _, states = random_pushing("push_chain")
    qpos = np.asarray(states.qpos).reshape(-1, sc.nq)[::7]
    L = sc.config.link_length
    for q in qpos:
        d = mujoco.MjData(sc.mj_model)
        d.qpos[:] = q
        mujoco.mj_kinematics(sc.mj_model, d)
        ids = [mujoco.mj_name2id(sc.mj_model, mujoco.mjtObj.mjOBJ_BODY, f"link{i}")
               for i in range(sc.config.n_links)]
        xpos, xmat = d.xpos[ids, :2], d.xmat[ids].reshape(-1, 3, 3)
        ends = xpos + xmat[:, :2, 0] * L / 2
        starts = xpos - xmat[:, :2, 0] * L / 2
        gaps = np.linalg.norm(ends[:-1] - starts[1:], axis=-1)
        assert gaps.max() < 1e-3
        ours = np.asarray(sc.poses(sc.set_state(None, q)))
        np.testing.assert_allclose(ours[:, :2], xpos, atol=1e-5)
        yaw = np.arctan2(xmat[:, 1, 0], xmat[:, 0, 0])
        np.testing.assert_allclose(np.cos(ours[:, 2] - yaw), 1.0, atol=1e-6)


@pytest.mark.parametrize("name", NAMES)
def test_step_is_deterministic_and_batchable(name):
    sc = scene(name)
    s = jax.jit(sc.reset)(jax.random.PRNGKey(5))
    a = jnp.array([0.12, -0.07])
    s1, s2 = stepper(name, 1)(s, a), stepper(name, 1)(s, a)
    np.testing.assert_array_equal(s1.qpos, s2.qpos)
    np.testing.assert_array_equal(s1.qvel, s2.qvel)
    # A batch of identical states steps to identical results (the vmapped, scanned program of
    # the random-pushing checks; its first step).
    batch = jax.tree.map(lambda x: jnp.stack([x] * 4), s)
    _, states = _batch_stepper(name)(batch, jnp.broadcast_to(a, (40, 4, 2)))
    out = jax.tree.map(lambda x: x[0], states)
    np.testing.assert_array_equal(out.qpos[0], out.qpos[3])
    np.testing.assert_array_equal(out.qvel[0], out.qvel[3])
    np.testing.assert_allclose(out.qpos[0], s1.qpos, atol=1e-6)


@pytest.mark.parametrize("name", NAMES)
def test_reset_is_valid(name):
    sc = scene(name)
    states = jax.tree.map(lambda x: x[4:], resets(name))  # 32 starts
    poses = jax.vmap(sc.poses)(states)
    pusher = jax.vmap(sc.pusher)(states)
    assert np.abs(np.asarray(pusher)).max() < sc.config.board_half - sc.config.pusher_radius
    gaps = jax.vmap(sc.object_distances)(states)
    assert float(gaps.min()) > 0.005  # pusher clear of every object
    assert np.abs(np.asarray(states.qvel)).max() == 0.0
    if name == "push_cubes":  # cubes do not overlap: no point of one lies inside another
        for p in np.asarray(poses):
            d, _ = object_sdf(sc.table, 3, jnp.asarray(p[:, :2]), jnp.asarray(p), jnp.zeros(2))
            off_diag = np.asarray(d)[~np.eye(3, dtype=bool)]
            assert off_diag.min() > 0.0
    # Poses round-trip through state_from_poses.
    s2 = sc.state_from_poses(poses[0], pusher[0])
    np.testing.assert_allclose(sc.poses(s2), poses[0], atol=1e-5)


def test_set_state_checks_shapes():
    sc = scene("push_t")
    with pytest.raises(ValueError, match="qpos must have 5"):
        sc.set_state(None, np.zeros(4))
    with pytest.raises(ValueError, match="qvel must have 5"):
        sc.set_state(None, np.zeros(5), np.zeros(3))
    with pytest.raises(ValueError, match="body_poses"):
        sc.state_from_poses(np.zeros((2, 3)), np.zeros(2))
