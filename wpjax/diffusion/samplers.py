"""Karras σ schedule and deterministic Euler / Heun samplers of the EDM probability-flow ODE.

The ODE is dx/dσ = (x − D(x; σ)) / σ. The schedule runs from σ_max down to σ_min in
``num_steps`` Karras steps (exponent ρ) and ends with a trailing 0, so there are
``num_steps`` solver steps; the last one (to σ = 0) is always an Euler step, whose result is
exactly the last denoiser estimate D. Heun therefore costs ``2·num_steps − 1`` network calls,
Euler ``num_steps``. All sizes are static (the config is a frozen dataclass); the loop is a
``lax.scan`` (not unrolled, so the network is compiled once for Euler, three times for Heun).

Starting noise: DIAMOND starts from *unit-variance* noise, N(0, I), even though its schedule
begins at σ_max = 5 (REFERENCE.md, DIAMOND / EDM: "start from unit-variance noise"). This is the
default (``init_noise="unit"``). With so few steps the model acts as a conditional predictor
and this works well; it does not sample the data distribution exactly. ``init_noise="sigma_max"``
gives EDM's start σ_max·N(0, I), the correct one for sampling a distribution.

Heun and offset noise do not mix at small σ. With DIAMOND's offset noise folded into the
preconditioners (:mod:`wpjax.diffusion.edm`), the denoiser at a small σ does not pass its
input through: as σ → 0, c_skip tends to σ_d²/(offset² + σ_d²) (0.74 with the defaults) and
c_out to offset·σ_d/√(offset² + σ_d²) (0.26), where plain EDM has c_skip → 1 and c_out → 0. The
slope (x − D)/σ at a small σ is then a difference of terms of order 1 divided by σ, and an error
δ of the network's output enters it as c_out·δ/σ. Heun's correction at σ_next = σ_min weights
that slope by |σ_next − σ|/2: for the step 0.283 → 0.002 of the DIAMOND schedule, an error δ
moves the sample by about 0.26 × 70·δ ≈ 18·δ. The shipped world model's frames fall apart
(first generated step, 8 windows of fresh play: median PSNR 18.8 dB with Heun against 48.0 dB
with Euler, 42.2 dB with Heun and σ_min 0.3; ``eval/world_model_fidelity.py --steps 4
--episodes 8 --sampler heun [--sigma-min 0.3]``, ``eval/results/world_model_sampler_*``).
Euler never forms a slope at σ_min, because its last step returns D. :class:`EDMConfig` warns
about Heun with ``sigma_min`` below ``offset_noise``. The action prior and Diffusion Policy use
Heun without offset noise.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from wpjax.diffusion.edm import EDMConfig, NetFn, denoise


def karras_sigmas(config: EDMConfig) -> jax.Array:
    """The sampling schedule σ_i = (σ_max^(1/ρ) + i/(N−1)·(σ_min^(1/ρ) − σ_max^(1/ρ)))^ρ, then 0.

    Args:
        config: EDM hyper-parameters (``num_steps`` = N, ``sigma_min``, ``sigma_max``, ``rho``).

    Returns:
        float32 ``[N + 1]``, decreasing, ``[σ_max, ..., σ_min, 0]`` (``[σ_max, 0]`` if N = 1).
    """
    n = config.num_steps
    ramp = np.linspace(0.0, 1.0, n) if n > 1 else np.zeros(1)
    lo = config.sigma_min ** (1.0 / config.rho)
    hi = config.sigma_max ** (1.0 / config.rho)
    sigmas = (hi + ramp * (lo - hi)) ** config.rho
    return jnp.asarray(np.append(sigmas, 0.0), jnp.float32)


def num_network_calls(config: EDMConfig) -> int:
    """How many times the sampler calls the network per sample."""
    return config.num_steps if config.sampler == "euler" else 2 * config.num_steps - 1


def solve(net_fn: NetFn, x_init: jax.Array, cond: Any, config: EDMConfig) -> jax.Array:
    """Integrate the probability-flow ODE from ``x_init`` at σ_max down to σ = 0.

    Deterministic (no churn). ``x_init`` is used as given: scale it yourself, or use
    :func:`sample`, which draws and scales the starting noise according to ``init_noise``.

    Args:
        net_fn: raw network ``F(x_in, c_noise, cond)`` for one example (scalar ``c_noise``).
        x_init: starting point ``[..., C]``.
        cond: conditioning passed to ``net_fn``.
        config: EDM hyper-parameters (``sampler``, ``num_steps``, clamps).

    Returns:
        The sample, float32, shaped like ``x_init``.
    """
    sigmas = karras_sigmas(config)  # [N + 1]
    low, high = config.clamp_range

    def estimate(x: jax.Array, sigma: jax.Array) -> jax.Array:
        d = denoise(net_fn, x, sigma, cond, config)
        return jnp.clip(d, low, high) if config.clamp_denoised else d

    def body(x: jax.Array, pair: tuple[jax.Array, jax.Array]) -> tuple[jax.Array, None]:
        sigma, sigma_next = pair
        slope = (x - estimate(x, sigma)) / sigma
        x_next = x + (sigma_next - sigma) * slope
        if config.sampler == "heun":  # never on the last step, which is Euler
            slope_next = (x_next - estimate(x_next, sigma_next)) / sigma_next
            x_next = x + (sigma_next - sigma) * 0.5 * (slope + slope_next)
        return x_next, None

    x = jnp.asarray(x_init, jnp.float32)
    if config.sampler == "euler":
        # One scan over all steps: the network appears once in the compiled program. The last
        # step (to σ = 0) gives x + (0 − σ)·(x − D)/σ = D up to rounding.
        x, _ = jax.lax.scan(body, x, (sigmas[:-1], sigmas[1:]))
    else:
        x, _ = jax.lax.scan(body, x, (sigmas[:-2], sigmas[1:-1]))
        x = estimate(x, sigmas[-2])  # final Euler step to σ = 0: exactly D
    return jnp.clip(x, low, high) if config.clamp_sample else x


def initial_noise(key: jax.Array, shape: tuple[int, ...], config: EDMConfig) -> jax.Array:
    """The sampler's starting point: N(0, I), times σ_max with ``init_noise="sigma_max"``."""
    x = jax.random.normal(key, shape, jnp.float32)
    return config.sigma_max * x if config.init_noise == "sigma_max" else x


def sample(
    net_fn: NetFn, key: jax.Array, shape: tuple[int, ...], cond: Any, config: EDMConfig
) -> jax.Array:
    """Draw one sample: starting noise per ``config.init_noise``, then :func:`solve`.

    Args:
        net_fn: raw network ``F(x_in, c_noise, cond)`` for one example.
        key: PRNG key for the starting noise.
        shape: shape of the sample, e.g. ``(H, W, C)``.
        cond: conditioning passed to ``net_fn``.
        config: EDM hyper-parameters.

    Returns:
        float32 sample of ``shape``.
    """
    return solve(net_fn, initial_noise(key, shape, config), cond, config)
