"""Tests of the EDM core: preconditioners, schedule, noise, loss and samplers."""

import dataclasses
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wpjax import diffusion as edm

# Exact-sampling settings: no offset noise, no clamps, EDM start, Heun with many steps.
EXACT = edm.EDMConfig(
    offset_noise=0.0,
    sigma_max=80.0,
    num_steps=32,
    sampler="heun",
    init_noise="sigma_max",
    clamp_denoised=False,
    clamp_sample=False,
)


def exact_net(posterior_mean, config):
    """Raw network F whose preconditioned denoiser is ``posterior_mean(x, sigma)``."""

    def net_fn(x_in, c_noise, cond):
        del cond
        sigma_eff = jnp.exp(4.0 * c_noise)
        sigma = jnp.sqrt(jnp.maximum(sigma_eff**2 - config.offset_noise**2, 0.0))
        pc = edm.preconditioners(sigma, config)
        x = x_in / pc.c_in
        return (posterior_mean(x, sigma) - pc.c_skip * x) / pc.c_out

    return net_fn


def gaussian_posterior_mean(mu, std):
    mu, var = jnp.asarray(mu), jnp.asarray(std) ** 2
    return lambda x, sigma: mu + var / (var + sigma**2) * (x - mu)


def mixture_posterior_mean(weights, mus, stds):
    """E[x0 | x] for a 1-D Gaussian mixture observed with N(0, σ²) noise; x is ``[1]``."""
    w, mu, var = (jnp.asarray(a) for a in (weights, mus, np.square(stds)))

    def mean(x, sigma):
        tot = var + sigma**2  # [K]
        logp = jnp.log(w) - 0.5 * jnp.log(tot) - 0.5 * (x - mu) ** 2 / tot
        resp = jax.nn.softmax(logp)
        return jnp.sum(resp * (mu + var / tot * (x - mu)), keepdims=True)

    return mean


def draw(net_fn, config, shape, n, seed=0):
    keys = jax.random.split(jax.random.key(seed), n)
    fn = jax.jit(jax.vmap(lambda k: edm.sample(net_fn, k, shape, None, config)))
    return np.asarray(fn(keys))


@pytest.mark.parametrize(
    "sigma, offset, expected",
    [
        # hand-computed: s = sqrt(σ²+o²); c_in = 1/sqrt(s²+¼), c_skip = ¼/(s²+¼),
        # c_out = s/2/sqrt(s²+¼), c_noise = ln(s)/4
        (1.0, 0.3, (0.863868, 0.186567, 0.450953, 0.010772)),
        (0.5, 0.0, (1.414214, 0.5, 0.353553, -0.173287)),
        (0.002, 0.3, (1.714976, 0.735285, 0.257252, -0.300988)),
        (5.0, 0.3, (0.198654, 0.009866, 0.497527, 0.402809)),
    ],
)
def test_preconditioners_match_hand_values(sigma, offset, expected):
    config = edm.EDMConfig(offset_noise=offset)
    pc = edm.preconditioners(jnp.float32(sigma), config)
    np.testing.assert_allclose(np.array(pc), expected, atol=2e-6)


def test_preconditioners_broadcast_over_batch():
    sigmas = jnp.array([0.1, 1.0, 10.0])
    pc = edm.preconditioners(sigmas, edm.EDMConfig())
    assert all(c.shape == (3,) for c in pc)
    # the noisy input is scaled to unit variance when x0 has std σ_d: c_in²(σ_eff² + σ_d²) = 1
    s = edm.effective_sigma(sigmas, edm.EDMConfig())
    np.testing.assert_allclose(pc.c_in**2 * (s**2 + 0.25), 1.0, rtol=1e-6)


def test_diamond_schedule():
    sig = np.asarray(edm.karras_sigmas(edm.EDMConfig()))
    np.testing.assert_allclose(sig, [5.0, 0.283, 0.002, 0.0], atol=5e-4)
    assert sig.dtype == np.float32
    one = np.asarray(edm.karras_sigmas(edm.EDMConfig(num_steps=1)))
    np.testing.assert_allclose(one, [5.0, 0.0])


def test_config_validation():
    with pytest.raises(ValueError, match="sampler"):
        edm.EDMConfig(sampler="rk4")
    with pytest.raises(ValueError, match="init_noise"):
        edm.EDMConfig(init_noise="zeros")
    with pytest.raises(ValueError, match="num_steps"):
        edm.EDMConfig(num_steps=0)
    assert edm.num_network_calls(edm.EDMConfig()) == 3
    with pytest.warns(UserWarning, match="offset_noise"):  # Heun's correction at σ_min 0.002
        heun = edm.EDMConfig(sampler="heun", num_steps=18)
    assert edm.num_network_calls(heun) == 35
    with warnings.catch_warnings():  # no warning without offset noise, or with σ_min ≥ offset
        warnings.simplefilter("error")
        edm.EDMConfig(sampler="heun", offset_noise=0.0)
        edm.EDMConfig(sampler="heun", sigma_min=0.3)
        edm.EDMConfig(sampler="euler")


def test_training_sigma_distribution():
    config = edm.EDMConfig()
    s = np.asarray(edm.sample_training_sigma(jax.random.key(0), config, (20000,)))
    assert s.min() >= 0.002 and s.max() <= 20.0
    assert abs(np.log(s).mean() + 0.4) < 0.05
    assert abs(np.log(s).std() - 1.2) < 0.05


def test_offset_noise_is_constant_per_image_and_channel():
    config = edm.EDMConfig(offset_noise=0.3)
    x0 = jnp.zeros((4, 8, 8, 3))
    # σ = 0 isolates the offset noise; σ has the batch shape, so each image gets its own offset
    noisy = np.asarray(edm.add_noise(jax.random.key(1), x0, jnp.zeros(4), config))
    np.testing.assert_allclose(noisy.std(axis=(1, 2)), 0.0, atol=1e-6)
    per_channel = noisy[:, 0, 0, :]  # [4, 3]
    assert np.unique(per_channel).size == 12
    # unbatched: scalar σ, one constant per channel
    one = np.asarray(edm.add_noise(jax.random.key(2), x0[0], 0.0, config))
    np.testing.assert_allclose(one.std(axis=(0, 1)), 0.0, atol=1e-6)
    # no offset: pure σ·ε
    plain = edm.add_noise(jax.random.key(3), x0[0], 2.0, edm.EDMConfig(offset_noise=0.0))
    assert abs(float(plain.std()) - 2.0) < 0.3


def test_denoise_is_skip_plus_scaled_output():
    config = edm.EDMConfig()
    x = jax.random.normal(jax.random.key(0), (5, 5, 2))
    const = lambda x_in, c_noise, cond: jnp.full_like(x_in, cond)  # noqa: E731
    pc = edm.preconditioners(0.7, config)
    d = edm.denoise(const, x, 0.7, 2.0, config)
    np.testing.assert_allclose(d, pc.c_skip * x + pc.c_out * 2.0, rtol=1e-6)
    with pytest.raises(ValueError, match="net_fn returned shape"):
        edm.denoise(lambda x_in, c, cond: x_in[0], x, 0.7, None, config)


def test_loss_zero_for_exact_denoiser_of_point_mass():
    # Data = one fixed image: the exact denoiser is D ≡ x0 at every σ, even with offset noise.
    config = edm.EDMConfig()  # offset noise on
    x0 = jax.random.uniform(jax.random.key(0), (6, 6, 3), minval=-1, maxval=1)
    net_fn = exact_net(lambda x, sigma: x0, config)
    keys = jax.random.split(jax.random.key(1), 64)
    losses, denoised = jax.vmap(lambda k: edm.loss_and_denoised(net_fn, k, x0, None, config))(keys)
    assert float(losses.max()) < 1e-6
    np.testing.assert_allclose(denoised, jnp.broadcast_to(x0, denoised.shape), atol=1e-4)
    # a wrong denoiser has a clearly positive loss
    bad = exact_net(lambda x, sigma: 0.5 * x0, config)
    bad_loss = jax.vmap(lambda k: edm.loss(bad, k, x0, None, config))(keys)
    assert float(bad_loss.mean()) > 1e-2


def test_grad_through_loss():
    config = edm.EDMConfig()
    x0 = jnp.linspace(-1, 1, 24).reshape(4, 2, 3)

    def net_fn(params, x_in, c_noise, cond):
        return params["w"] * x_in + params["b"] * c_noise + cond

    def total(params, key):
        keys = jax.random.split(key, 8)
        f = lambda k: edm.loss(lambda *a: net_fn(params, *a), k, x0, 0.1, config)  # noqa: E731
        return jnp.mean(jax.vmap(f)(keys))

    params = {"w": jnp.float32(0.3), "b": jnp.float32(-0.2)}
    grads = jax.jit(jax.grad(total))(params, jax.random.key(0))
    for g in jax.tree.leaves(grads):
        assert np.isfinite(g) and abs(float(g)) > 0


def test_sample_start_noise():
    net_fn = exact_net(gaussian_posterior_mean(0.0, 0.5), EXACT)
    key = jax.random.key(3)
    noise = jax.random.normal(key, (4,))
    for init, scale in (("unit", 1.0), ("sigma_max", EXACT.sigma_max)):
        config = dataclasses.replace(EXACT, init_noise=init, num_steps=4)
        got = edm.sample(net_fn, key, (4,), None, config)
        np.testing.assert_allclose(got, edm.solve(net_fn, scale * noise, None, config))


def test_single_euler_step_returns_denoiser_estimate_and_clamps():
    config = edm.EDMConfig(num_steps=1)
    net_fn = exact_net(lambda x, sigma: jnp.full_like(x, 3.0), config)
    x = jnp.ones((3, 3, 3))
    np.testing.assert_allclose(edm.solve(net_fn, x, None, config), 1.0)  # clamped to [-1, 1]
    loose = dataclasses.replace(config, clamp_denoised=False, clamp_sample=False)
    np.testing.assert_allclose(edm.solve(net_fn, x, None, loose), 3.0, rtol=1e-5)


@pytest.mark.parametrize("sampler", ["heun", "euler"])
def test_sampler_reproduces_2d_gaussian(sampler):
    mu, std = np.array([0.3, -0.5]), np.array([0.4, 1.0])
    config = EXACT if sampler == "heun" else dataclasses.replace(EXACT, num_steps=256)
    x = draw(exact_net(gaussian_posterior_mean(mu, std), config), config, (2,), 4096)
    np.testing.assert_allclose(x.mean(0), mu, atol=0.05)
    np.testing.assert_allclose(x.std(0), std, rtol=0.05)


def test_heun_reproduces_gaussian_mixture():
    w, mus, stds = np.array([0.3, 0.7]), np.array([-1.0, 1.0]), np.array([0.2, 0.3])
    x = draw(exact_net(mixture_posterior_mean(w, mus, stds), EXACT), EXACT, (1,), 4096)[:, 0]
    mean = (w * mus).sum()
    var = (w * (stds**2 + mus**2)).sum() - mean**2
    assert abs(x.mean() - mean) < 0.05
    assert abs(x.var() / var - 1) < 0.08
    assert abs((x < 0).mean() - 0.3) < 0.03  # the modes keep their weights


def test_few_step_sampler_is_biased_without_enough_steps():
    # Sanity check of the test itself: 2 Euler steps from σ_max 80 do not match the data.
    std = np.array([0.4])
    config = dataclasses.replace(EXACT, sampler="euler", num_steps=2)
    x = draw(exact_net(gaussian_posterior_mean(0.0, std), config), config, (1,), 2048)
    assert abs(x.std() / 0.4 - 1) > 0.1
