"""The play policy and play-data statistics."""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from wpjax.data.stats import play_statistics
from wpjax.sim import make_scene
from wpjax.sim.play import PlayConfig, init_play_state, play_step


def play_program(name, batch=2, steps=80):
    """A fresh scene and the jitted play rollout: ``run(key)`` -> poses, contacts, actions."""
    sc = make_scene(name, resolution=16)
    cfg = PlayConfig()

    def step(carry, key):
        sim, ps = carry
        a, ps = play_step(sc, cfg, ps, sim, key)
        out = (sc.poses(sim), sc.contacts(sim), a)
        return (sc.step(sim, a), ps), out

    @jax.jit
    def run(key):
        def one(k):
            k0, k1 = jax.random.split(k)
            carry = (sc.reset(k0), init_play_state(sc))
            return jax.lax.scan(step, carry, jax.random.split(k1, steps))[1]

        return jax.vmap(one)(jax.random.split(key, batch))

    return sc, run


@functools.cache
def play_rollout(name, batch=2, steps=80, seed=0):
    sc, run = play_program(name, batch, steps)
    return sc, [np.asarray(x) for x in run(jax.random.PRNGKey(seed))]


def test_play_is_smooth_purposeful_and_bounded():
    sc, (poses, contact, actions) = play_rollout("push_t")
    assert np.abs(actions).max() <= sc.action_limit + 1e-6
    # Smooth: consecutive commands differ far less than the command range.
    jerk = np.linalg.norm(np.diff(actions, axis=1), axis=-1)
    assert np.median(jerk) < 0.25 * sc.action_limit
    # Purposeful: the pusher reaches the T and moves it in every episode.
    assert contact.any(-1).mean(axis=1).min() > 0.1
    travel = np.linalg.norm(poses[:, -1, 0, :2] - poses[:, 0, 0, :2], axis=-1)
    turned = np.abs(np.diff(np.unwrap(poses[:, :, 0, 2], axis=1), axis=1)).sum(1)
    assert (travel > 0.02).all() or (turned > 0.2).all()


def test_play_is_deterministic_per_key():
    """A fresh scene and trace lower to the very same program (so nothing but the key feeds
    the randomness), and that program, compiled once, repeats itself for a key."""
    sc, run = play_program("push_cubes", steps=20)
    key = jax.random.PRNGKey(0)
    lowered = run.lower(key)
    _, fresh = play_program("push_cubes", steps=20)
    assert fresh.lower(key).as_text() == lowered.as_text()
    compiled = lowered.compile()
    a = np.asarray(compiled(key)[2])
    np.testing.assert_array_equal(a, np.asarray(compiled(key)[2]))
    assert not np.allclose(a, np.asarray(compiled(jax.random.PRNGKey(1))[2]))
    assert a.shape == (2, 20, 2) and np.abs(a).max() <= sc.action_limit + 1e-6


def test_play_statistics_on_known_tracks():
    n = 1200
    # The T visits the centre of each of 100 cells once... plus extra frames in one cell.
    cx = (np.arange(10) + 0.5) / 10 * 0.5 - 0.25
    xy = np.stack(np.meshgrid(cx, cx), -1).reshape(-1, 2)
    xy = np.concatenate([xy, np.zeros((n - 100, 2))])
    yaw = np.linspace(-np.pi, np.pi, n, endpoint=False)
    poses = np.concatenate([xy, yaw[:, None]], -1)[:, None].astype(np.float32)
    contact = np.zeros((n, 1), bool)
    contact[: n // 4] = True
    actions = np.full((n, 2), 0.1, np.float32)
    (row,) = play_statistics("push_t", poses, contact, actions, board_half=0.25)
    assert row["grid_cells_visited_frac"] == 1.0
    assert abs(row["contact_any_frac"] - 0.25) < 1e-9
    np.testing.assert_allclose(row["yaw_bin_min_frac"], 1 / 12, atol=1e-3)
    np.testing.assert_allclose(row["action_speed_mean_m_per_s"], 0.1 * np.sqrt(2), rtol=1e-5)
    # Cubes are binned modulo a quarter turn: yaw and yaw + pi/2 fall in the same bin.
    cubes = np.repeat(poses, 3, axis=1)
    cubes[:, :, 2] = np.where(np.arange(n)[:, None] % 2 == 0, 0.1, 0.1 + np.pi / 2)
    rows = play_statistics("push_cubes", cubes, np.zeros((n, 3), bool), actions, 0.25)
    assert all(r["yaw_bin_max_frac"] == 1.0 for r in rows)
    chain = jnp.zeros((n, 8, 3))
    assert play_statistics("push_chain", chain, contact, actions, 0.25)[0]["object"] == "chain"
