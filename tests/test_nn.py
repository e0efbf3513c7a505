"""Tests of the NNX building blocks and the DIAMOND denoising U-Net."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from wpjax import nn

TINY = nn.DenoiserConfig(history=2, levels=(8, 8), cond_dim=16, action_dim=2)


def rngs(seed=0):
    # RBG keys: threefry initialisers compile slowly on this CPU (one program per shape).
    return nnx.Rngs(jax.random.key(seed, impl="unsafe_rbg"))


def randn(*shape, seed=0):
    return jnp.asarray(np.random.default_rng(seed).standard_normal(shape, np.float32))


def call_args(config, b, h, w, seed=0):
    """Random inputs of the right shapes for ``Denoiser.__call__``."""
    c, n, a = config.frame_channels, config.history, config.action_dim
    shapes = [(b, h, w, c), (b,), (b, n, h, w, c), (b, n, a)]
    return tuple(randn(*s, seed=seed + i) for i, s in enumerate(shapes))


def abstract(config):
    return nnx.eval_shape(lambda: nn.Denoiser(config, rngs=nnx.Rngs(0)))


forward = nnx.jit(lambda model, *args: model(*args))


@pytest.fixture(scope="module")
def tiny():
    return nn.Denoiser(TINY, rngs=rngs())


def test_fourier_features_fixed_and_not_trainable():
    f = nn.FourierFeatures(16, seed=3)
    out = f(jnp.array([0.0, 0.5, -1.0]))
    assert out.shape == (3, 16)
    np.testing.assert_allclose(out[0, :8], 1.0)  # cos(0)
    np.testing.assert_allclose(out[0, 8:], 0.0)  # sin(0)
    assert not jax.tree.leaves(nnx.state(f, nnx.Param))
    assert jax.tree.leaves(nnx.state(f, nn.Buffer))[0].shape == (8,)
    np.testing.assert_array_equal(f.weight[...], nn.FourierFeatures(16, seed=3).weight[...])
    with pytest.raises(ValueError, match="even"):
        nn.FourierFeatures(7)


def test_num_groups():
    assert nn.num_groups(8) == 1
    assert nn.num_groups(64) == 2
    assert nn.num_groups(128) == 4
    assert nn.num_groups(48) == 1
    with pytest.raises(ValueError, match="100 channels"):
        nn.num_groups(100)


def test_group_norm_normalises_per_group():
    x = randn(2, 4, 4, 64) * 3 + 1
    y = np.asarray(nn.group_norm(x, 2)).reshape(2, 16, 2, 32)
    np.testing.assert_allclose(y.mean(axis=(1, 3)), 0.0, atol=1e-5)
    np.testing.assert_allclose(y.std(axis=(1, 3)), 1.0, atol=1e-3)
    assert nn.group_norm(x.astype(jnp.bfloat16), 2).dtype == jnp.bfloat16


def test_group_norm_fast_variance_matches_two_pass():
    # a large common offset is where one-pass statistics lose precision first
    x = randn(2, 8, 8, 64, seed=3) * 2 + 50
    np.testing.assert_allclose(
        nn.group_norm(x, 2, fast_variance=True), nn.group_norm(x, 2), rtol=1e-3, atol=1e-3
    )
    const = jnp.full((1, 4, 4, 32), 7.0)  # zero variance: clamped at 0, output 0, never NaN
    np.testing.assert_array_equal(nn.group_norm(const, 1, fast_variance=True), 0.0)
    cfg = nn.DenoiserConfig(levels=(32, 32), res_blocks=1, cond_dim=16, fast_variance=True)
    den = nn.Denoiser(cfg, rngs=rngs())
    assert den.norm_out.fast_variance and den.down[0][0].norm1.fast_variance
    assert den.mid[0].attention.norm.fast_variance


def test_ada_group_norm_scale_shift():
    norm = nn.AdaGroupNorm(8, 4, rngs=rngs())
    x, cond = randn(2, 4, 4, 8, seed=1), randn(2, 4, seed=2)
    scale, shift = jnp.split(norm.linear(cond), 2, axis=-1)
    expected = nn.group_norm(x, 1) * (1 + scale[:, None, None]) + shift[:, None, None]
    np.testing.assert_allclose(norm(x, cond), expected, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="expects 8 channels"):
        norm(jnp.zeros((2, 4, 4, 16)), cond)


def test_blocks_shapes_and_identity_init():
    r = rngs()
    x, cond = randn(2, 8, 8, 16), jnp.ones((2, 4))
    assert nn.Downsample(16, rngs=r)(x).shape == (2, 4, 4, 16)
    up = nn.Upsample(16, rngs=r)
    np.testing.assert_allclose(up(x), up.conv(x.repeat(2, axis=1).repeat(2, axis=2)), atol=1e-5)
    # zero-initialised second conv and attention output: the block starts as its skip path
    same = nn.ResBlock(16, 16, 4, attention=True, rngs=r)
    np.testing.assert_array_equal(same(x, cond), x)
    wider = nn.ResBlock(16, 24, 4, rngs=r)
    np.testing.assert_allclose(wider(x, cond), wider.skip(x), atol=1e-6)
    attn = nn.SelfAttention2d(16, rngs=r)
    assert attn.heads == 2
    np.testing.assert_array_equal(attn(x), x)


def test_attention_is_permutation_equivariant():
    attn = nn.SelfAttention2d(8, head_dim=4, rngs=rngs())
    attn.out.kernel[...] = randn(*attn.out.kernel.shape, seed=1)
    x = randn(1, 4, 4, 8, seed=2)
    perm = np.random.default_rng(3).permutation(16)
    y = attn(x).reshape(1, 16, 8)[:, perm]
    y_perm = attn(x.reshape(1, 16, 8)[:, perm].reshape(1, 4, 4, 8)).reshape(1, 16, 8)
    np.testing.assert_allclose(y, y_perm, atol=1e-5)


@pytest.mark.parametrize(
    "config, size",
    [
        (TINY, (16, 16)),
        (TINY, (16, 24)),
        (nn.DenoiserConfig(history=3, levels=(8, 16, 16), cond_dim=24, frame_channels=6), (32, 16)),
        (nn.DenoiserConfig(frame_channels=9, action_dim=3), (64, 64)),
    ],
)
def test_denoiser_output_shape(config, size):
    model = abstract(config)
    out = jax.eval_shape(lambda m, *a: m(*a), model, *call_args(config, 3, *size))
    assert out.shape == (3, *size, config.frame_channels)
    assert out.dtype == jnp.float32


def test_initial_output_is_exactly_zero(tiny):
    out = forward(tiny, *call_args(TINY, 2, 16, 16))
    assert out.shape == (2, 16, 16, 3)
    assert float(jnp.abs(out).max()) == 0.0


def test_output_depends_on_every_input_once_trained(tiny):
    model = nnx.clone(tiny)
    for i, (_, p) in enumerate(nnx.iter_graph(model)):  # perturb the zero-initialised kernels
        if isinstance(p, nnx.Param) and float(jnp.abs(p[...]).max()) == 0.0:
            p[...] = 0.1 * randn(*p.shape, seed=i)
    args = call_args(TINY, 2, 16, 16)
    base = forward(model, *args)
    for i in range(4):
        moved = list(args)
        moved[i] = args[i] + 0.5
        assert float(jnp.abs(forward(model, *moved) - base).max()) > 1e-4, f"input {i} ignored"


def test_bfloat16_compute_with_float32_params():
    config = nn.DenoiserConfig(history=2, levels=(8, 8), cond_dim=16, dtype="bfloat16")
    model = abstract(config)
    dtypes = {p.dtype for p in jax.tree.leaves(nnx.state(model, nnx.Param))}
    assert dtypes == {jnp.dtype(jnp.float32)}
    args = call_args(config, 1, 16, 16)
    jaxpr = jax.make_jaxpr(lambda m, *a: m(*a))(model, *args)
    convs = [e for e in jaxpr.eqns if e.primitive.name == "conv_general_dilated"]
    assert convs and all(v.aval.dtype == jnp.bfloat16 for e in convs for v in e.invars)
    assert jax.eval_shape(lambda m, *a: m(*a), model, *args).dtype == jnp.float32


def test_diamond_parameter_count():
    model = abstract(nn.DenoiserConfig())  # 64x64 is not needed to count; 3 channels, A = 2
    n = nn.count_params(model)
    print(f"DIAMOND-sized denoiser (3 channels, 2-D actions, h=4): {n:,} parameters")
    assert abs(n - 4.41e6) < 0.05e6
    # the only non-trainable array is the Fourier frequencies
    buffers = jax.tree.leaves(nnx.state(model, nnx.Not(nnx.Param)))
    assert [b.shape for b in buffers] == [(128,)]


def test_attention_only_in_the_middle_by_default():
    model = abstract(nn.DenoiserConfig())
    with_attn = [path for path, m in nnx.iter_graph(model) if isinstance(m, nn.SelfAttention2d)]
    assert len(with_attn) == 2 and all(path[0] == "mid" for path in with_attn)
    on = abstract(nn.DenoiserConfig(attention_levels=(False, False, False, True)))
    levels = {p[1] for p, m in nnx.iter_graph(on) if isinstance(m, nn.SelfAttention2d)}
    assert {p[0] for p, m in nnx.iter_graph(on) if isinstance(m, nn.SelfAttention2d)} == {
        "mid",
        "down",
        "up",
    }
    assert levels - {0, 1} == {3}


def test_bad_inputs_raise():
    model = abstract(TINY)
    x, c, past, act = call_args(TINY, 1, 16, 16)
    with pytest.raises(ValueError, match="divisible by 2"):
        jax.eval_shape(lambda m: m(*call_args(TINY, 1, 15, 16)), model)
    deep = abstract(nn.DenoiserConfig(history=2, levels=(8, 8, 8, 8), cond_dim=16))
    with pytest.raises(ValueError, match="divisible by 8"):
        jax.eval_shape(lambda m: m(*call_args(deep.config, 1, 20, 16)), deep)
    with pytest.raises(ValueError, match="past_actions"):
        jax.eval_shape(lambda m: m(x, c, past, act[:, :1]), model)
    with pytest.raises(ValueError, match="noisy frame"):
        jax.eval_shape(lambda m: m(x[..., :2], c, past, act), model)
    with pytest.raises(ValueError, match="cond_dim"):
        nn.DenoiserConfig(history=3, cond_dim=256)
    with pytest.raises(ValueError, match="attention_levels"):
        nn.DenoiserConfig(attention_levels=(True,))
