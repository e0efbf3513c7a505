"""The latent-distance reward: distances, goal forms, masking, gradients, and the monotonicity
evaluation's pieces, on tiny random encoders and rendered push-T frames."""

import importlib.util
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wpjax.rewards.encoders import EncoderConfig, conv_encoder, pixel_encoder
from wpjax.rewards.latent import (
    LatentRewardConfig,
    ObjectGoal,
    colour_segmenter,
    cosine_distance,
    l2_distance,
    latent_reward,
    mask_frames,
    scene_segmenter,
    spearman,
)
from wpjax.sim import make_scene, scenes

ROOT = Path(__file__).resolve().parent.parent
TINY = EncoderConfig(resolution=16, channels=(8, 8), blocks=(1, 1), head_channels=4, hidden=16,
                     embed_dim=8)
AWAY = (1.0, 1.0)


@pytest.fixture(scope="module")
def scene16():
    return make_scene("push_t", resolution=16)


@pytest.fixture(scope="module")
def scene32():
    return make_scene("push_t", resolution=32)


def render(scene, poses, pushers):
    """uint8 frames and visible masks of T poses ``[N, 3]`` with pushers ``[N, 2]``."""
    def one(p, q):
        state = scene.state_from_poses(p[None], q)
        return scene.render(state), scene.masks(state)

    return jax.jit(jax.vmap(one))(jnp.asarray(poses, jnp.float32), jnp.asarray(pushers,
                                                                               jnp.float32))


@pytest.fixture(scope="module")
def tiny():
    return conv_encoder(TINY, jax.random.key(0))


def test_distances_match_numpy():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(5, 7)).astype(np.float32), rng.normal(size=(5, 7)).astype(np.float32)
    np.testing.assert_allclose(l2_distance(a, b), np.linalg.norm(a - b, axis=-1), rtol=1e-5)
    cos = np.sum(a * b, -1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
    np.testing.assert_allclose(cosine_distance(a, b), 1 - cos, rtol=1e-5, atol=1e-6)
    assert float(l2_distance(a[0], a[0])) == pytest.approx(0.0, abs=1e-7)
    assert float(cosine_distance(a[0], 3 * a[0])) == pytest.approx(0.0, abs=1e-6)
    assert float(cosine_distance(a[0], -a[0])) == pytest.approx(2.0, abs=1e-6)


def test_reward_formula_on_pixels(scene16):
    encode, params = pixel_encoder(16)  # identity on 16x16 images: d is the pixel distance
    frames, _ = render(scene16, [[0.0, 0.0, 0.5], [0.1, 0.0, 0.0], [-0.1, 0.1, 2.0]], [AWAY] * 3)
    goal = frames[0]
    actions = jnp.array([[0.1, 0.0], [0.0, -0.2], [0.05, 0.05]])
    x = np.asarray(frames, np.float32).reshape(3, -1) / 255
    g = np.asarray(goal, np.float32).reshape(-1) / 255
    for dist in ("l2", "cosine"):
        cfg = LatentRewardConfig(alpha=2.0, distance=dist, action_weight=3.0)
        r = latent_reward(encode, cfg)(params, frames, actions, goal)
        d = (np.linalg.norm(x - g, axis=-1) if dist == "l2" else
             1 - x @ g / (np.linalg.norm(x, axis=-1) * np.linalg.norm(g)))
        want = -3.0 * np.sum(np.asarray(actions) ** 2, -1) - 2.0 * d
        np.testing.assert_allclose(r, want, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("dist", ["l2", "cosine"])
@pytest.mark.parametrize("masked", [False, True])
def test_reward_is_maximal_at_the_goal_image(scene16, tiny, dist, masked):
    encode, params = tiny
    rng = np.random.default_rng(1)
    poses = np.concatenate([rng.uniform([-0.15, -0.15, -3], [0.15, 0.15, 3], (6, 3)),
                            np.asarray(scene16.goal)], 0)  # the last is the goal pose
    frames, _ = render(scene16, poses, [AWAY] * 7)
    seg = scene_segmenter(scene16.object_names) if masked else None
    reward = latent_reward(encode, LatentRewardConfig(distance=dist, masked=masked), seg)
    r = np.asarray(jax.jit(reward)(params, frames, jnp.zeros((7, 2)), frames[-1]))
    assert r.shape == (7,)
    assert int(np.argmax(r)) == 6 and r[6] == pytest.approx(0.0, abs=1e-5)
    assert np.all(r[:6] < -1e-4)


def test_goal_forms_agree_and_vmap(scene16, tiny):
    encode, params = tiny
    frames, _ = render(scene16, [[0.0, 0.0, 0.1], [0.05, 0.0, 0.3], [0.1, 0.0, 0.6]], [AWAY] * 3)
    reward = latent_reward(encode)
    a = jnp.zeros((3, 2))
    r_img = reward(params, frames, a, frames[0])
    r_emb = reward(params, frames, a, reward.embed(params, frames[:1])[0])
    r_seq = reward(params, frames, a, jnp.stack([frames[0]] * 3))  # one goal per step
    np.testing.assert_allclose(r_img, r_emb, atol=1e-6)
    np.testing.assert_allclose(r_img, r_seq, atol=1e-6)
    per_step = reward(params, frames, a, reward.embed(params, frames[::-1]))
    assert float(per_step[1]) == pytest.approx(0.0, abs=1e-6)  # frame 1 is its own goal
    batch = jnp.stack([frames, frames[::-1]])  # [2, T, H, W, C]
    vm = jax.vmap(reward, in_axes=(None, 0, None, None))(params, batch, a, frames[0])
    np.testing.assert_allclose(vm[1], r_img[::-1], atol=1e-6)


def test_bad_input_errors(tiny, scene16):
    encode, params = tiny
    frames = jnp.zeros((3, 16, 16, 3), jnp.uint8)
    with pytest.raises(ValueError, match="segmenter"):
        latent_reward(encode, LatentRewardConfig(masked=True))
    with pytest.raises(ValueError, match="distance"):
        LatentRewardConfig(distance="l1")
    reward = latent_reward(encode)
    with pytest.raises(ValueError, match="actions must be"):
        reward(params, frames, jnp.zeros((2, 2)), frames[0])
    with pytest.raises(ValueError, match="goal"):
        reward(params, frames, jnp.zeros((3, 2)), jnp.zeros((1, 1, 1, 1, 1)))
    with pytest.raises(ValueError, match="encoder expects images"):
        reward(params, jnp.zeros((3, 32, 32, 3)), jnp.zeros((3, 2)), frames[0])
    with pytest.raises(ValueError, match="masks must be"):
        mask_frames(frames, jnp.zeros((3, 1, 8, 8)))
    with pytest.raises(ValueError, match="no colour"):
        scene_segmenter(["teapot"])


def test_masked_reward_ignores_the_pusher(scene32):
    encode, params = conv_encoder(EncoderConfig(resolution=32, channels=(8, 8, 8),
                                                blocks=(1, 1, 0), head_channels=4, hidden=16,
                                                embed_dim=8), jax.random.key(3))
    pose = [0.05, 0.02, 0.4]  # the T near the centre; pushers clear of it, or out of view
    pushers = [AWAY, (-0.18, -0.18), (0.18, -0.15), (-0.15, 0.17)]
    frames, masks = render(scene32, [pose] * 4, pushers)
    assert not np.array_equal(np.asarray(frames[0]), np.asarray(frames[1]))
    seg = scene_segmenter(scene32.object_names)
    np.testing.assert_allclose(mask_frames(frames, seg(frames)), mask_frames(frames, masks),
                               atol=0.02)  # the colour key finds what the renderer drew
    a, goal = jnp.zeros((4, 2)), frames[0]
    plain = jax.jit(latent_reward(encode))(params, frames, a, goal)
    masked = jax.jit(latent_reward(encode, LatentRewardConfig(masked=True), seg))(params, frames,
                                                                                 a, goal)
    assert float(jnp.min(plain[1:])) < -1e-3  # the pusher moves the plain embedding...
    np.testing.assert_allclose(masked, 0.0, atol=1e-4)  # ...not the masked one
    pre = latent_reward(encode)(params, mask_frames(frames, masks), a, mask_frames(goal[None],
                                                                                   masks[:1])[0])
    np.testing.assert_allclose(pre, 0.0, atol=1e-4)  # renderer masks: the same


def _fd_check(f, x, key, h=1e-2, rtol=3e-2):
    """Directional derivative of f at x along a random direction: jax.grad vs central FD."""
    v = jax.random.normal(key, x.shape)
    v = v / jnp.max(jnp.abs(v))
    g = jax.jit(jax.grad(f))(x)
    assert bool(jnp.all(jnp.isfinite(g)))
    analytic = float(jnp.sum(g * v))
    fj = jax.jit(f)
    numeric = float((fj(x + h * v) - fj(x - h * v)) / (2 * h))
    assert analytic == pytest.approx(numeric, rel=rtol, abs=1e-4)


@pytest.mark.parametrize("dist", ["l2", "cosine"])
def test_gradients_match_finite_differences(scene16, tiny, dist):
    """Away from the goal image: at it the L2 distance has a kink (a norm at 0, smoothed only
    by ε = 1e-6), where the gradient's direction is the rounding noise between the goal's
    embedding and the frame's, which differs across CPUs; finiteness there is the next test."""
    encode, params = tiny
    frames, masks = render(scene16, [[0.0, 0.0, 0.1], [0.05, -0.05, 1.0], [-0.1, 0.1, 2.0],
                                     [0.08, 0.06, -0.7]], [(0.1, 0.1)] * 4)  # fmt: skip
    goal, frames, masks = frames[0], frames[1:], masks[1:]
    x = jnp.asarray(frames, jnp.float32) / 255.0
    acts = jnp.array([[0.1, -0.05], [0.02, 0.0], [-0.1, 0.15]])
    reward = latent_reward(encode, LatentRewardConfig(distance=dist, action_weight=0.5))
    keys = jax.random.split(jax.random.key(4), 3)
    _fd_check(lambda f: jnp.sum(reward(params, f, acts, goal)), x, keys[0])
    _fd_check(lambda a: jnp.sum(reward(params, x, a, goal)), acts, keys[1], h=1e-3)
    # Fixed (renderer) masks are constants, so the masked path matches finite differences too.
    _fd_check(lambda f: jnp.sum(reward(params, mask_frames(f, masks), acts, goal)), x, keys[2])


@pytest.mark.parametrize("dist", ["l2", "cosine"])
@pytest.mark.parametrize("masked", [False, True])
def test_gradients_finite_at_the_goal_and_through_colour_masks(scene16, tiny, dist, masked):
    encode, params = tiny
    frames, _ = render(scene16, [[0.0, 0.0, 0.1], [0.05, -0.05, 1.0]], [(0.1, 0.1)] * 2)
    x = jnp.asarray(frames, jnp.float32) / 255.0
    seg = colour_segmenter([scenes.OBJECT_COLOURS["t"]])
    reward = latent_reward(encode, LatentRewardConfig(distance=dist, masked=masked), seg)
    f = jax.jit(jax.grad(lambda f, a: jnp.sum(reward(params, f, a, x[0])), argnums=(0, 1)))
    gf, ga = f(x, jnp.zeros((2, 2)))  # frame 0 is the goal itself: d = 0 there
    assert bool(jnp.all(jnp.isfinite(gf))) and bool(jnp.all(jnp.isfinite(ga)))
    assert float(jnp.max(jnp.abs(gf))) > 0


def test_spearman():
    assert spearman([1, 2, 3, 4], [10, 20, 30, 40]) == pytest.approx(1.0)
    assert spearman([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    assert spearman([1, 2, 2, 3], [1, 2, 3, 4]) == pytest.approx(0.9486833, abs=1e-6)  # ties
    assert np.isnan(spearman([1, 1, 1], [1, 2, 3]))
    rng = np.random.default_rng(0)
    x, y = rng.normal(size=50), rng.normal(size=50)
    stats = pytest.importorskip("scipy.stats")
    assert spearman(x, y) == pytest.approx(stats.spearmanr(x, y).statistic, abs=1e-9)


def _eval_module():
    spec = importlib.util.spec_from_file_location("eval_latent_reward",
                                                  ROOT / "eval" / "latent_reward.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_eval_sequences_and_statistics(scene16):
    ev = _eval_module()
    for pusher in ("away", "fixed"):
        frames, masks, goal, goal_masks, true = ev.make_sequences(scene16, jax.random.key(0), 3,
                                                                  6, pusher)
        assert frames.shape == (3, 6, 16, 16, 3) and masks.shape == (3, 6, 1, 16, 16)
        assert goal.shape == (3, 16, 16, 3) and goal_masks.shape == (3, 1, 16, 16)
        true = np.asarray(true)
        assert np.all(np.diff(true, axis=1) < 0) and np.allclose(true[:, -1], 0, atol=1e-5)
        if pusher == "away":  # the last frame is the goal image
            np.testing.assert_array_equal(np.asarray(frames[:, -1]), np.asarray(goal))
    stats = ev.sequence_stats(true, true)  # a perfect distance
    assert stats["spearman_pose_median"] == pytest.approx(1.0)
    assert stats["spearman_step_median"] == pytest.approx(1.0)
    assert stats["monotone_frac_median"] == 1.0 and stats["d_end_over_start_median"] < 1e-4
    encode, params = pixel_encoder(16)
    seq = (frames, masks, goal, goal_masks, true)
    d = ev.distances(encode, params, seq, "l2", "renderer", scene_segmenter(("t",)))
    assert d.shape == (3, 6) and np.all(np.isfinite(d))


@pytest.fixture(scope="module")
def cubes16():
    return make_scene("push_cubes", resolution=16)


def _cube_frames(scene, moves):
    """Frames of the three cubes, cube ``j`` shifted by ``moves[t][j]`` (m, along x)."""
    base = np.array([[-0.1, 0.0, 0.0], [0.0, 0.1, 0.0], [0.1, -0.05, 0.0]], np.float32)

    def one(p):
        return scene.render(scene.state_from_poses(p, jnp.array(AWAY, jnp.float32)))

    poses = np.stack([base + np.array([[dx, 0.0, 0.0] for dx in m], np.float32) for m in moves])
    return jax.jit(jax.vmap(one))(jnp.asarray(poses))


def test_object_goal_one_hot_equals_the_single_object_reward(cubes16):
    encode, params = pixel_encoder(16)
    frames = _cube_frames(cubes16, [(0, 0, 0), (0.04, 0, 0), (0, 0.04, 0), (0, 0, 0.04)])
    a, goal = jnp.zeros((4, 2)), frames[0]
    everything = latent_reward(encode, LatentRewardConfig(masked=True),
                               scene_segmenter(cubes16.object_names))
    for j, name in enumerate(cubes16.object_names):
        alone = latent_reward(encode, LatentRewardConfig(masked=True), scene_segmenter((name,)))
        want = alone(params, frames, a, goal)
        select = jnp.zeros(3).at[j].set(1.0)
        got = jax.jit(everything)(params, frames, a, ObjectGoal(goal, select))
        np.testing.assert_allclose(got, want, atol=1e-6)
        z = everything.embed(params, goal[None], select)[0]  # embedded goals: the same
        np.testing.assert_allclose(everything(params, frames, a, ObjectGoal(z, select)), want,
                                   atol=1e-6)
        moved = [t for t in range(1, 4) if t - 1 != j]  # steps moving only other cubes
        np.testing.assert_allclose(got[np.array(moved)], 0.0, atol=1e-6)
        assert float(got[j + 1]) < -1e-2  # moving the selected cube costs
    np.testing.assert_allclose(everything(params, frames, a, ObjectGoal(goal, jnp.ones(3))),
                               everything(params, frames, a, goal), atol=1e-6)


def test_object_goal_errors(cubes16):
    encode, params = pixel_encoder(16)
    frames = _cube_frames(cubes16, [(0, 0, 0)])
    masked = latent_reward(encode, LatentRewardConfig(masked=True),
                           scene_segmenter(cubes16.object_names))
    with pytest.raises(ValueError, match=r"select must be \[n_objects\] = \[3\]"):
        masked(params, frames, jnp.zeros((1, 2)), ObjectGoal(frames[0], jnp.ones(2)))
    with pytest.raises(ValueError, match="needs a masked reward"):
        latent_reward(encode)(params, frames, jnp.zeros((1, 2)), ObjectGoal(frames[0],
                                                                            jnp.ones(3)))
