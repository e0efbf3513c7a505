"""Tests of the world model: state, step, rollout, batching and the training loss."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from wpjax import nn
from wpjax import world_model as wm_lib

H = W = 16
CONFIG = wm_lib.WorldModelConfig(
    denoiser=nn.DenoiserConfig(history=2, levels=(8, 8), res_blocks=1, cond_dim=16)
)


def init_key(seed):
    # Threefry's initialisers compile slowly on this CPU (one program per parameter shape):
    # RBG keys make model creation ~5x faster. (RBG is not vmap-consistent, so the sampler and
    # loss keys below are ordinary threefry keys.)
    return jax.random.key(seed, impl="unsafe_rbg")


def key(seed):
    return jax.random.key(seed)


@pytest.fixture(scope="module")
def model():
    """A tiny world model with perturbed parameters, so that every input matters."""
    wm, params = wm_lib.WorldModel.create(CONFIG, init_key(0))
    rng = np.random.default_rng(0)
    params = jax.tree.map(lambda p: p + 0.05 * rng.standard_normal(p.shape, np.float32), params)
    return wm, params, jax.jit(wm.step), jax.jit(wm.rollout)


def random_state(seed, n=2, a=2):
    rng = np.random.default_rng(seed)
    frames = rng.integers(0, 256, (n, H, W, 3), dtype=np.uint8)
    return wm_lib.init_state(frames, rng.standard_normal((n, a)))


def assert_frames_close(a, b):
    """Equal up to a rare 1-level rounding flip (batched / scanned programs round differently)."""
    diff = np.abs(np.asarray(a, np.int32) - np.asarray(b, np.int32))
    assert diff.max() <= 1 and (diff > 0).mean() < 0.01


def test_frame_conversion():
    frames = np.arange(256, dtype=np.uint8)
    x = wm_lib.frames_to_float(frames)
    assert x.dtype == jnp.float32 and float(x.min()) == -1.0 and float(x.max()) == 1.0
    np.testing.assert_array_equal(wm_lib.float_to_frames(x), frames)
    np.testing.assert_array_equal(wm_lib.float_to_frames(jnp.array([-3.0, 3.0])), [0, 255])
    q = wm_lib.quantize(jnp.array([0.001, 2.0]))
    np.testing.assert_allclose(q, [1 / 255, 1.0], atol=1e-6)


def test_init_state_checks():
    state = random_state(0)
    assert state.frames.dtype == jnp.uint8 and state.actions.dtype == jnp.float32
    assert len(jax.tree.leaves(state)) == 2  # a pytree of two arrays
    with pytest.raises(ValueError, match="uint8"):
        wm_lib.init_state(np.zeros((2, H, W, 3), np.float32), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="actions"):
        wm_lib.init_state(np.zeros((2, H, W, 3), np.uint8), np.zeros((3, 2)))


def test_step_shapes_dtypes_and_history_shift(model):
    wm, params, step, _ = model
    state = random_state(1)
    action = jnp.array([0.3, -0.7])
    new, frame = step(params, state, action, key(1))
    assert frame.shape == (H, W, 3) and frame.dtype == jnp.uint8
    assert new.frames.shape == state.frames.shape and new.frames.dtype == jnp.uint8
    assert new.actions.shape == state.actions.shape and new.actions.dtype == jnp.float32
    np.testing.assert_array_equal(new.frames[:-1], state.frames[1:])
    np.testing.assert_array_equal(new.frames[-1], frame)
    np.testing.assert_array_equal(new.actions[:-1], state.actions[1:])
    np.testing.assert_array_equal(new.actions[-1], action)
    with pytest.raises(ValueError, match="action must be"):
        wm.step(params, state, jnp.zeros(3), key(1))
    with pytest.raises(ValueError, match="state.frames"):
        wm.step(params, random_state(2, n=3), action, key(1))


def test_with_fast_variance_serves_the_same_parameters(model):
    wm, params, step, _ = model
    fast = wm_lib.with_fast_variance(wm)
    assert fast.config.denoiser.fast_variance and not wm.config.denoiser.fast_variance
    assert wm_lib.with_fast_variance(wm, False) is wm
    assert wm_lib.with_fast_variance(fast, False).config == wm.config
    net = fast.network(params)  # the same parameter tree merges into the new graph
    assert net.down[0][0].norm1.fast_variance and net.norm_out.fast_variance
    state, action = random_state(3), jnp.array([0.2, 0.5])
    # float32: one network up to rounding, so the sampled frames agree to a level or so
    a = np.asarray(step(params, state, action, key(4))[1], np.int32)
    b = np.asarray(jax.jit(fast.step)(params, state, action, key(4))[1], np.int32)
    assert np.abs(a - b).max() <= 1


def test_rollout_equals_manual_steps_and_vmaps(model):
    wm, params, step, rollout = model
    t_steps = 3
    state = random_state(3)
    actions = jnp.asarray(np.random.default_rng(4).standard_normal((t_steps, 2)), jnp.float32)
    final, frames = rollout(params, state, actions, key(5))
    assert frames.shape == (t_steps, H, W, 3) and frames.dtype == jnp.uint8

    s = state
    for t, k in enumerate(jax.random.split(key(5), t_steps)):
        s, f = step(params, s, actions[t], k)
        assert_frames_close(f, frames[t])
    assert_frames_close(s.frames, final.frames)
    np.testing.assert_array_equal(s.actions, final.actions)
    assert not np.array_equal(frames[0], frames[1])  # the model really is conditioned

    # vmap over a batch of states, action sequences and keys
    batch = jax.tree.map(lambda *xs: jnp.stack(xs), state, random_state(6))
    keys = jnp.stack([key(5), key(7)])
    acts = jnp.stack([actions, -actions])
    b_final, b_frames = jax.jit(jax.vmap(wm.rollout, in_axes=(None, 0, 0, 0)))(
        params, batch, acts, keys
    )
    assert b_frames.shape == (2, t_steps, H, W, 3)
    assert_frames_close(b_frames[0], frames)
    _, other = rollout(params, random_state(6), -actions, key(7))
    assert_frames_close(b_frames[1], other)


def test_loss_batch_checks(model):
    wm, params, _, _ = model
    good = np.zeros((1, 3, H, W, 3), np.uint8)
    with pytest.raises(ValueError, match="T >= h"):
        wm.loss(params, {"frames": good[:, :2], "actions": np.zeros((1, 2, 2))}, key(0))
    with pytest.raises(ValueError, match="uint8"):
        wm.loss(params, {"frames": good.astype(np.float32), "actions": np.zeros((1, 3, 2))}, key(0))
    with pytest.raises(ValueError, match="actions"):
        wm.loss(params, {"frames": good, "actions": np.zeros((1, 1, 2))}, key(0))


def test_tiny_model_overfits_constant_frames():
    """Finite gradients (self-fed window), and a single batch is fitted quickly.

    The batch is fixed, noise included: the same key every step. (With fresh σ and noise each
    step the EDM loss of this tiny net falls ~3x in 100 steps, then drops slowly: at small σ the
    target needs a precise σ-dependent cancellation of the noisy input.)
    """
    wm, params = wm_lib.WorldModel.create(CONFIG, init_key(10))
    h = CONFIG.denoiser.history
    frames = np.full((4, h + 2, H, W, 3), 180, np.uint8)  # h + 2 frames: one self-fed step
    frames[..., 1] = 40
    actions = np.random.default_rng(0).uniform(-1, 1, (4, h + 2, 2)).astype(np.float32)
    batch = {"frames": frames, "actions": actions}
    opt = optax.adam(3e-3)
    opt_state = opt.init(params)

    @jax.jit
    def train_step(params, opt_state, k):
        loss, grads = jax.value_and_grad(wm.loss)(params, batch, k)
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss, grads

    k = init_key(12)  # RBG: halves the compile time of the noise sampling
    losses = []
    for i in range(151):
        new_params, opt_state, loss, grads = train_step(params, opt_state, k)
        losses.append(float(loss))  # the loss of ``params`` before this update
        leaves = jax.tree.leaves(grads)
        if i in (0, 150):
            assert all(bool(jnp.isfinite(g).all()) for g in leaves)
        params = new_params
    # at init only the zero-initialised output layer gets a gradient; after training all do
    zero = [
        jax.tree_util.keystr(p)
        for p, g in jax.tree_util.tree_leaves_with_path(grads)
        if float(jnp.abs(g).max()) == 0
    ]
    assert not zero, f"no gradient reaches {zero}"
    print(f"overfit: loss {losses[0]:.4f} -> {losses[50]:.4f} (50) -> {losses[150]:.4f} (150)")
    assert np.isfinite(losses).all()
    assert losses[50] < losses[0] / 3
    assert losses[150] < losses[0] / 8


def test_distill_loss_matches_samplers_and_a_one_step_student_learns_the_teacher(model):
    """The distillation loss is the gap between the two samplers' frames from the same noise:
    0 for a model against itself, > 0 for 1 Euler step against the teacher's 3; training the
    1-step student on a fixed batch (noise included) shrinks it; mismatched pairs are refused."""
    import dataclasses

    teacher, t_params, _, _ = model
    one = wm_lib.with_sampler(teacher, num_steps=1)
    h = CONFIG.denoiser.history
    rng = np.random.default_rng(3)
    frames = rng.integers(0, 256, (3, h + 2, H, W, 3), dtype=np.uint8)  # one self-fed step
    batch = {"frames": frames, "actions": rng.uniform(-1, 1, (3, h + 2, 2)).astype(np.float32)}
    k = key(4)
    one.check_teacher(teacher)
    # a model against itself: only the student's missing clamps could differ
    unclamped_edm = dataclasses.replace(CONFIG.edm, clamp_denoised=False, clamp_sample=False)
    same = dataclasses.replace(teacher, config=dataclasses.replace(CONFIG, edm=unclamped_edm))
    assert float(jax.jit(same.distill_loss, static_argnums=3)(t_params, batch, k, same,
                                                              t_params)) == 0.0  # fmt: skip
    # by hand, one window of h + 1 frames: the teacher's 3-step frame and the student's
    # 1-step frame from one noise draw
    x = wm_lib.frames_to_float(frames[0, : h + 1])
    acts = jnp.asarray(batch["actions"][0, : h + 1])
    noise = jax.random.normal(jax.random.split(k, 1)[0], (H, W, 3))
    solve = jax.jit(lambda m, e: wm_lib.diffusion.solve(m.net_fn(t_params), noise,
                                                        (x[:h], acts[:h]), e),
                    static_argnums=(0, 1))  # fmt: skip
    target = solve(teacher, CONFIG.edm)
    pred = solve(one, dataclasses.replace(unclamped_edm, num_steps=1))
    by_hand = float(jnp.mean(jnp.square(pred - target)))
    got = jax.jit(lambda f, a: one.example_distill_loss(t_params, f, a, k, teacher, t_params))(
        frames[0, : h + 1], acts)
    np.testing.assert_allclose(float(got), by_hand, rtol=1e-5)
    loss_fn = jax.jit(lambda p: one.distill_loss(p, batch, k, teacher, t_params))
    start = float(loss_fn(t_params))
    assert by_hand > 1e-4 and start > 1e-4
    opt = optax.adam(1e-3)
    params, opt_state = t_params, opt.init(t_params)

    @jax.jit
    def train_step(params, opt_state):
        loss, grads = jax.value_and_grad(lambda p: one.distill_loss(p, batch, k, teacher,
                                                                    t_params))(params)
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    for _ in range(25):
        params, opt_state, loss = train_step(params, opt_state)
        assert np.isfinite(float(loss))
    print(f"distill: loss {start:.4g} -> {float(loss_fn(params)):.4g} in 25 steps")
    assert float(loss_fn(params)) < start / 2
    # pairs that cannot be distilled
    other = wm_lib.WorldModel.create(wm_lib.WorldModelConfig(
        denoiser=dataclasses.replace(CONFIG.denoiser, levels=(8, 16))), init_key(1))[0]
    with pytest.raises(ValueError, match=r"differs from the student's in \['levels'\]"):
        one.check_teacher(other)
    with pytest.raises(ValueError, match="same noise"):
        wm_lib.with_sampler(one, init_noise="sigma_max").check_teacher(teacher)
    fast = dataclasses.replace(CONFIG.denoiser, fast_variance=True, dtype="bfloat16")
    wm_lib.WorldModel.create(wm_lib.WorldModelConfig(denoiser=fast), init_key(2))[0] \
        .check_teacher(teacher)  # numerics may differ
