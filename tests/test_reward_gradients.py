"""Gradients of every reward with respect to actions through a short world-model rollout.

A tiny random world model rolls out two steps from a fixed history with
:meth:`WorldModel.rollout_float`; each reward (geometric on a tiny tracker, latent distance on a
tiny encoder, progress on a tiny progress model; the last two with ``-m slow``) scores the
generated frames; ``jax.grad`` of the summed reward with respect to the actions must be finite,
non-zero, and agree with central finite differences (``quantization="none"``: a smooth function
of the actions). The straight-through rollout must reproduce :meth:`WorldModel.rollout`'s frames
and pass finite, non-zero gradients to the actions (checked once, on a fixed linear function of
its frames: the straight-through estimator is the world model's, whatever scores the frames).
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wpjax import config as config_lib
from wpjax import nn
from wpjax import world_model as wm_lib
from wpjax.rewards import progress as P
from wpjax.rewards.encoders import EncoderConfig, conv_encoder
from wpjax.rewards.geometric import geometric_reward
from wpjax.rewards.latent import LatentRewardConfig, latent_reward
from wpjax.rewards.tracker import Tracker, TrackerConfig

H = 16
WM = wm_lib.WorldModelConfig(
    denoiser=nn.DenoiserConfig(history=2, levels=(8, 8), res_blocks=1, cond_dim=16)
)
T = 2  # generated steps


def rbg(seed):  # fast model initialisation on the CPU (see tests/test_world_model.py)
    return jax.random.key(seed, impl="unsafe_rbg")


@pytest.fixture(scope="module")
def world():
    wm, params = wm_lib.WorldModel.create(WM, rbg(0))
    rng = np.random.default_rng(0)
    # Perturbed so that the zero-initialised output layers do not hide the actions.
    params = jax.tree.map(lambda p: p + 0.1 * rng.standard_normal(p.shape, np.float32), params)
    frames = rng.integers(0, 256, (2, H, H, 3), dtype=np.uint8)
    state = wm_lib.init_state(frames, rng.uniform(-0.2, 0.2, (2, 2)))
    actions = jnp.asarray(rng.uniform(-0.2, 0.2, (T, 2)), jnp.float32)
    return wm, params, state, actions


def tracker_reward():
    cfg = TrackerConfig(scene="push_t", resolution=H, channels=(8, 8), blocks=(1, 0),
                        keypoints=2, head_width=8)  # fmt: skip
    tracker, params = Tracker.create(cfg, rbg(3))
    params = jax.tree.map(lambda p: 3.0 * p, params)
    reward = geometric_reward(tracker)
    goal = jnp.asarray([[0.02, -0.01, 0.5]])
    return lambda x, a: reward(params, x, a, goal)  # tracker frames: float in [-1, 1]


def latent():
    encode, params = conv_encoder(
        EncoderConfig(resolution=H, channels=(8, 8), blocks=(1, 1), head_channels=4, hidden=16,
                      embed_dim=8), jax.random.key(0))  # fmt: skip
    reward = latent_reward(encode, LatentRewardConfig())
    goal = jnp.asarray(np.random.default_rng(5).uniform(0, 1, (H, H, 3)), jnp.float32)
    return lambda x, a: reward(params, (x + 1) / 2, a, goal)  # latent frames: float in [0, 1]


def progress():
    root = __import__("pathlib").Path(__file__).resolve().parents[1]
    cfg = config_lib.load_config(str(root / "configs" / "progress_tiny.py")).model
    cfg = dataclasses.replace(cfg, action_cost=0.5)
    reward, params = P.ProgressReward.create(cfg, rbg(3))
    rng = np.random.default_rng(6)
    goal = P.ProgressGoal(jnp.asarray(rng.uniform(0, 1, (H, H, 3)), jnp.float32),
                          jnp.asarray(rng.uniform(0, 1, (H, H, 3)), jnp.float32))  # fmt: skip
    return lambda x, a: reward.reward(params, (x + 1) / 2, a, goal)


REWARDS = {"geometric": tracker_reward, "latent": latent, "progress": progress}


def test_straight_through_rollout_matches_rollout(world):
    wm, params, state, actions = world
    _, frames = jax.jit(wm.rollout)(params, state, actions, jax.random.key(1))
    w = jnp.asarray(np.random.default_rng(8).normal(size=(T, H, H, 3)), jnp.float32)

    def linear(a):  # a fixed linear function of the frames (default: straight-through)
        x = wm.rollout_float(params, state, a, jax.random.key(1))
        return jnp.vdot(w, x), x

    (_, x), g_st = jax.jit(jax.value_and_grad(linear, has_aux=True))(actions)  # one program
    assert x.dtype == jnp.float32 and x.shape == (T, H, H, 3)
    diff = np.abs(np.asarray(wm_lib.float_to_frames(x), np.int32) - np.asarray(frames, np.int32))
    assert diff.max() <= 1 and (diff > 0).mean() < 0.01  # rare rounding flips between programs
    # gradients pass through the quantisation to the actions
    assert g_st.shape == actions.shape and np.isfinite(g_st).all()
    assert float(jnp.abs(g_st).max()) > 0.0
    with pytest.raises(ValueError, match="quantization"):
        wm.rollout_float(params, state, actions, jax.random.key(1), quantization="round")
    with pytest.raises(ValueError, match="actions must be"):
        wm.rollout_float(params, state, actions[:, :1], jax.random.key(1))


# Each reward's own gradient is checked against finite differences in its module (test_geometric_
# reward, test_latent_reward, test_progress_reward); through the rollout, one reward in the default
# run checks the composition, the other two run with ``-m slow`` (~12 s of compiling each).
@pytest.mark.parametrize("name", [
    "geometric",
    pytest.param("latent", marks=pytest.mark.slow),
    pytest.param("progress", marks=pytest.mark.slow),
])  # fmt: skip
def test_reward_gradient_through_rollout_matches_finite_differences(world, name):
    wm, params, state, actions = world
    reward = REWARDS[name]()
    weights = jnp.asarray([1.0, -0.7])

    def smooth(a):
        x = wm.rollout_float(params, state, a, jax.random.key(1), quantization="none")
        return jnp.dot(weights, reward(x, a))

    value_and_grad = jax.jit(jax.value_and_grad(smooth))  # one program for values and gradient
    value, g = value_and_grad(actions)
    assert np.isfinite(float(value)) and np.isfinite(g).all()
    assert float(jnp.abs(g).max()) > 0.0
    rng = np.random.default_rng(7)
    for _ in range(2):  # directional derivatives along random directions
        d = jnp.asarray(rng.normal(size=actions.shape), jnp.float32)
        d = d / jnp.linalg.norm(d)
        eps = 1e-3
        up, down = (float(value_and_grad(actions + sign * eps * d)[0]) for sign in (1, -1))
        fd = (up - down) / (2 * eps)
        assert float(jnp.vdot(g, d)) == pytest.approx(fd, rel=0.05, abs=1e-4)
