"""EDM preconditioning, training noise and the denoising loss (DIAMOND's variant).

The denoiser is written in terms of a raw network ``F``::

    D(x; σ) = c_skip(σ)·x + c_out(σ)·F(c_in(σ)·x, c_noise(σ), cond)

with DIAMOND's offset noise folded into the preconditioners: every coefficient is computed from
``σ_eff = sqrt(σ² + offset²)`` (``offset = EDMConfig.offset_noise``), and
``c_noise = ln(σ_eff) / 4``.

Everything here is pure and works on one example of any shape: ``x`` is ``[..., C]`` with the
channel axis last, ``sigma`` is a scalar, or an array whose shape is the leading *batch* axes of
``x`` (it is broadcast over the trailing axes). The network is passed in as a function
``net_fn(x_in, c_noise, cond) -> F`` so the same code serves the world model, the action prior
and Diffusion Policy. Write ``net_fn`` for one example and ``jax.vmap`` the caller.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

NetFn = Callable[[jax.Array, jax.Array, Any], jax.Array]
"""Raw denoiser network ``F(x_in, c_noise, cond) -> output`` (same shape as ``x_in``)."""

_SAMPLERS = ("euler", "heun")
_INIT_NOISE = ("unit", "sigma_max")


@dataclasses.dataclass(frozen=True)
class EDMConfig:
    """EDM hyper-parameters; the defaults are DIAMOND's (REFERENCE.md, DIAMOND / EDM).

    Attributes:
        sigma_data: standard deviation of the data (σ_d).
        p_mean: mean of ln σ during training.
        p_std: standard deviation of ln σ during training.
        sigma_min_train: lower clip of the training σ.
        sigma_max_train: upper clip of the training σ.
        offset_noise: std of the per-channel constant noise added in training (0 disables it);
            also folded into the preconditioners as σ_eff = sqrt(σ² + offset²).
        sigma_min: smallest non-zero σ of the sampling schedule.
        sigma_max: largest σ of the sampling schedule.
        rho: Karras schedule exponent ρ.
        num_steps: number of solver steps (the schedule has ``num_steps + 1`` entries, the last
            one 0).
        sampler: ``"euler"`` (one network call a step) or ``"heun"`` (two, except the last step
            which is Euler, as in EDM).
        init_noise: ``"unit"`` (DIAMOND: start from N(0, I) whatever σ_max) or ``"sigma_max"``
            (EDM: start from σ_max·N(0, I), the correct start for sampling the data
            distribution).
        clamp_denoised: clamp every denoiser estimate D to ``clamp_range`` inside the sampler
            (DIAMOND clamps after each call).
        clamp_sample: clamp the final sample to ``clamp_range``.
        clamp_range: (low, high) used by both clamps.
    """

    sigma_data: float = 0.5
    p_mean: float = -0.4
    p_std: float = 1.2
    sigma_min_train: float = 0.002
    sigma_max_train: float = 20.0
    offset_noise: float = 0.3
    sigma_min: float = 0.002
    sigma_max: float = 5.0
    rho: float = 7.0
    num_steps: int = 3
    sampler: str = "euler"
    init_noise: str = "unit"
    clamp_denoised: bool = True
    clamp_sample: bool = True
    clamp_range: tuple[float, float] = (-1.0, 1.0)

    def __post_init__(self) -> None:
        if self.sampler not in _SAMPLERS:
            raise ValueError(f"EDMConfig.sampler must be one of {_SAMPLERS}, got {self.sampler!r}")
        if self.init_noise not in _INIT_NOISE:
            raise ValueError(
                f"EDMConfig.init_noise must be one of {_INIT_NOISE}, got {self.init_noise!r}"
            )
        if not isinstance(self.num_steps, int) or self.num_steps < 1:
            raise ValueError(f"EDMConfig.num_steps must be an int >= 1, got {self.num_steps!r}")
        if not 0 < self.sigma_min < self.sigma_max:
            raise ValueError(
                "EDMConfig needs 0 < sigma_min < sigma_max, got "
                f"sigma_min={self.sigma_min}, sigma_max={self.sigma_max}"
            )
        if not 0 < self.sigma_min_train <= self.sigma_max_train:
            raise ValueError(
                "EDMConfig needs 0 < sigma_min_train <= sigma_max_train, got "
                f"{self.sigma_min_train}, {self.sigma_max_train}"
            )
        if self.sigma_data <= 0 or self.p_std < 0 or self.offset_noise < 0 or self.rho <= 0:
            raise ValueError(
                "EDMConfig needs sigma_data > 0, p_std >= 0, offset_noise >= 0 and rho > 0"
            )
        low, high = self.clamp_range
        if not low < high:
            raise ValueError(f"EDMConfig.clamp_range must be (low, high), got {self.clamp_range}")
        if (self.sampler == "heun" and self.num_steps > 1 and self.offset_noise > 0
                and self.sigma_min < self.offset_noise):  # fmt: skip
            warnings.warn(
                f"EDMConfig: Heun with offset_noise {self.offset_noise} and sigma_min "
                f"{self.sigma_min} < offset_noise: its correction at small σ amplifies the "
                "network's error (see wpjax.diffusion.samplers); use sampler='euler' or "
                "sigma_min >= offset_noise",
                stacklevel=3,
            )


class Preconditioners(NamedTuple):
    """The four EDM coefficients, each with the shape of ``sigma``."""

    c_in: jax.Array
    c_skip: jax.Array
    c_out: jax.Array
    c_noise: jax.Array


def effective_sigma(sigma: jax.Array, config: EDMConfig) -> jax.Array:
    """σ_eff = sqrt(σ² + offset²), the noise level the preconditioners see."""
    sigma = jnp.asarray(sigma, jnp.float32)
    return jnp.sqrt(sigma**2 + config.offset_noise**2)


def preconditioners(sigma: jax.Array, config: EDMConfig) -> Preconditioners:
    """EDM preconditioning coefficients with offset noise folded in.

    Args:
        sigma: noise level(s), any shape.
        config: EDM hyper-parameters.

    Returns:
        ``Preconditioners`` (c_in, c_skip, c_out, c_noise), each shaped like ``sigma``.
    """
    s = effective_sigma(sigma, config)
    sd2 = config.sigma_data**2
    norm = jnp.sqrt(s**2 + sd2)
    return Preconditioners(
        c_in=1.0 / norm,
        c_skip=sd2 / (s**2 + sd2),
        c_out=s * config.sigma_data / norm,
        c_noise=jnp.log(s) / 4.0,
    )


def _expand(a: jax.Array, x: jax.Array) -> jax.Array:
    """Append unit axes so that ``a`` (leading batch axes of ``x``) broadcasts against ``x``."""
    a = jnp.asarray(a, jnp.float32)
    if a.ndim > x.ndim or a.shape != x.shape[: a.ndim]:
        raise ValueError(
            f"sigma of shape {a.shape} must be a scalar or the leading axes of x {x.shape}"
        )
    return a.reshape(a.shape + (1,) * (x.ndim - a.ndim))


def denoise(
    net_fn: NetFn, x_noisy: jax.Array, sigma: jax.Array, cond: Any, config: EDMConfig
) -> jax.Array:
    """The preconditioned denoiser D = c_skip·x + c_out·F(c_in·x, c_noise, cond).

    Args:
        net_fn: raw network ``F(x_in, c_noise, cond)``; ``c_noise`` has the shape of ``sigma``.
        x_noisy: noisy data, ``[..., C]``.
        sigma: noise level, scalar or the leading batch axes of ``x_noisy``.
        cond: anything the network conditions on (passed through).
        config: EDM hyper-parameters.

    Returns:
        The estimate of the clean data, float32, shaped like ``x_noisy`` (not clamped).
    """
    d, _ = denoise_with_output(net_fn, x_noisy, sigma, cond, config)
    return d


def denoise_with_output(
    net_fn: NetFn, x_noisy: jax.Array, sigma: jax.Array, cond: Any, config: EDMConfig
) -> tuple[jax.Array, jax.Array]:
    """Like :func:`denoise` but also returns the raw network output F (float32)."""
    x_noisy = jnp.asarray(x_noisy, jnp.float32)
    pc = preconditioners(sigma, config)
    c_in, c_skip, c_out = (_expand(c, x_noisy) for c in pc[:3])
    out = net_fn(c_in * x_noisy, pc.c_noise, cond).astype(jnp.float32)
    if out.shape != x_noisy.shape:
        raise ValueError(f"net_fn returned shape {out.shape}, expected {x_noisy.shape}")
    return c_skip * x_noisy + c_out * out, out


def sample_training_sigma(
    key: jax.Array, config: EDMConfig, shape: tuple[int, ...] = ()
) -> jax.Array:
    """Draw training noise levels: ln σ ~ N(p_mean, p_std²), clipped to the training range.

    Args:
        key: PRNG key.
        config: EDM hyper-parameters.
        shape: shape of the returned array (``()`` for one example).

    Returns:
        σ, float32 of ``shape``.
    """
    log_sigma = config.p_mean + config.p_std * jax.random.normal(key, shape, jnp.float32)
    return jnp.clip(jnp.exp(log_sigma), config.sigma_min_train, config.sigma_max_train)


def add_noise(key: jax.Array, x0: jax.Array, sigma: jax.Array, config: EDMConfig) -> jax.Array:
    """Noise clean data for training: x0 + offset·ε_c + σ·ε.

    ``ε_c`` is one standard-normal constant per example and channel (the last axis), shared by
    every other axis (pixels, time steps); ``ε`` is i.i.d. standard normal.

    Args:
        key: PRNG key.
        x0: clean data ``[*batch, ..., C]``.
        sigma: noise level, scalar or ``batch``-shaped (its axes are the batch axes of ``x0``).
        config: EDM hyper-parameters.

    Returns:
        The noisy data, float32, shaped like ``x0``.
    """
    key_offset, key_noise = jax.random.split(key)
    x0 = jnp.asarray(x0, jnp.float32)
    s = _expand(sigma, x0)
    nb = jnp.ndim(sigma)  # number of batch axes
    if x0.ndim == nb:  # no channel axis: every element is its own channel
        offset_shape = x0.shape
    else:
        offset_shape = x0.shape[:nb] + (1,) * (x0.ndim - nb - 1) + x0.shape[-1:]
    eps_c = jax.random.normal(key_offset, offset_shape, jnp.float32)
    eps = jax.random.normal(key_noise, x0.shape, jnp.float32)
    return x0 + config.offset_noise * eps_c + s * eps


def network_target(
    x0: jax.Array, x_noisy: jax.Array, sigma: jax.Array, config: EDMConfig
) -> jax.Array:
    """The regression target of F: (x0 − c_skip·x_noisy) / c_out."""
    pc = preconditioners(sigma, config)
    x_noisy = jnp.asarray(x_noisy, jnp.float32)
    c_skip, c_out = _expand(pc.c_skip, x_noisy), _expand(pc.c_out, x_noisy)
    return (jnp.asarray(x0, jnp.float32) - c_skip * x_noisy) / c_out


def loss_and_denoised(
    net_fn: NetFn, key: jax.Array, x0: jax.Array, cond: Any, config: EDMConfig
) -> tuple[jax.Array, jax.Array]:
    """Denoising loss of one example and the model's estimate of the clean data.

    Draws σ from the training distribution, noises ``x0`` (with offset noise) and regresses the
    raw network output F onto :func:`network_target` with a mean squared error (DIAMOND's loss,
    equal to EDM's λ(σ)-weighted loss on D).

    Args:
        net_fn: raw network ``F(x_in, c_noise, cond)`` for one example.
        key: PRNG key.
        x0: one clean example ``[..., C]`` (e.g. a frame ``[H, W, C]``).
        cond: conditioning passed to ``net_fn``.
        config: EDM hyper-parameters.

    Returns:
        ``(loss, denoised)``: the scalar MSE and D (float32, like ``x0``, not clamped).
    """
    key_sigma, key_noise = jax.random.split(key)
    sigma = sample_training_sigma(key_sigma, config)
    x_noisy = add_noise(key_noise, x0, sigma, config)
    denoised, out = denoise_with_output(net_fn, x_noisy, sigma, cond, config)
    target = network_target(x0, x_noisy, sigma, config)
    return jnp.mean((out - target) ** 2), denoised


def loss(net_fn: NetFn, key: jax.Array, x0: jax.Array, cond: Any, config: EDMConfig) -> jax.Array:
    """Scalar denoising loss of one example (see :func:`loss_and_denoised`)."""
    return loss_and_denoised(net_fn, key, x0, cond, config)[0]
