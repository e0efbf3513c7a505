"""Group normalisation (statistics in float32) and DIAMOND's adaptive group norm."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

GROUP_SIZE = 32
EPS = 1e-5


def num_groups(channels: int, group_size: int = GROUP_SIZE) -> int:
    """DIAMOND's group count ``max(1, channels // group_size)``; errors if it does not divide.

    Args:
        channels: number of channels C.
        group_size: nominal channels per group (32).

    Returns:
        The number of groups.

    Raises:
        ValueError: if C is not positive or not divisible by the group count.
    """
    if channels <= 0:
        raise ValueError(f"group norm needs a positive channel count, got {channels}")
    groups = max(1, channels // group_size)
    if channels % groups:
        raise ValueError(
            f"group norm over {channels} channels: {groups} groups (C // {group_size}) do not "
            f"divide C; use a channel count that is a multiple of {groups} (e.g. of {group_size})"
        )
    return groups


def group_norm(
    x: jax.Array, groups: int, eps: float = EPS, fast_variance: bool = False
) -> jax.Array:
    """Normalise ``x`` ``[B, ..., C]`` per example and group, without affine parameters.

    Statistics are computed in float32 whatever the input dtype; the result has the input dtype.
    The variance is ``mean((x - mean)²)`` (two passes over ``x``), or with ``fast_variance``
    ``max(mean(x²) - mean², 0)``: both sums in one pass, so XLA reads ``x`` once for the
    statistics instead of twice (what ``flax.nnx.GroupNorm(use_fast_variance=True)`` does); in
    float32 it loses precision only where ``|mean|`` is hundreds of times the spread.
    """
    *lead, c = x.shape
    xg = x.astype(jnp.float32).reshape(*lead, groups, c // groups)  # [B, ..., G, C/G]
    axes = tuple(range(1, xg.ndim - 2)) + (xg.ndim - 1,)
    mean = jnp.mean(xg, axis=axes, keepdims=True)
    if fast_variance:
        mean_sq = jnp.mean(jnp.square(xg), axis=axes, keepdims=True)
        var = jnp.maximum(mean_sq - jnp.square(mean), 0.0)
    else:
        var = jnp.mean(jnp.square(xg - mean), axis=axes, keepdims=True)
    y = (xg - mean) * jax.lax.rsqrt(var + eps)
    return y.reshape(x.shape).astype(x.dtype)


class GroupNorm(nnx.Module):
    """Group norm with a learned per-channel scale and bias (DIAMOND's plain ``GroupNorm``).

    Args:
        channels: number of channels C (groups from :func:`num_groups`).
        dtype: compute dtype of the output.
        fast_variance: one-pass statistics (see :func:`group_norm`).
        rngs: unused (kept for a uniform constructor signature).
    """

    def __init__(
        self,
        channels: int,
        *,
        dtype: jnp.dtype = jnp.float32,
        fast_variance: bool = False,
        rngs: nnx.Rngs,
    ):
        del rngs
        self.groups = num_groups(channels)
        self.dtype = dtype
        self.fast_variance = fast_variance
        self.scale = nnx.Param(jnp.ones((channels,), jnp.float32))
        self.bias = nnx.Param(jnp.zeros((channels,), jnp.float32))

    def __call__(self, x: jax.Array) -> jax.Array:
        """``x`` ``[B, ..., C]`` → same shape."""
        y = group_norm(x, self.groups, fast_variance=self.fast_variance)
        return (y * self.scale[...].astype(y.dtype) + self.bias[...].astype(y.dtype)).astype(
            self.dtype
        )


class AdaGroupNorm(nnx.Module):
    """Adaptive group norm: ``GN(x)·(1 + scale) + shift`` with (scale, shift) = Linear(cond).

    Args:
        channels: number of channels C of ``x``.
        cond_dim: width of the condition vector.
        dtype: compute dtype.
        fast_variance: one-pass statistics (see :func:`group_norm`).
        rngs: parameter initialisation.
    """

    def __init__(
        self,
        channels: int,
        cond_dim: int,
        *,
        dtype: jnp.dtype = jnp.float32,
        fast_variance: bool = False,
        rngs: nnx.Rngs,
    ):
        self.channels = channels
        self.groups = num_groups(channels)
        self.fast_variance = fast_variance
        self.linear = nnx.Linear(cond_dim, 2 * channels, dtype=dtype, rngs=rngs)

    def __call__(self, x: jax.Array, cond: jax.Array) -> jax.Array:
        """``x`` ``[B, H, W, C]``, ``cond`` ``[B, D]`` → ``[B, H, W, C]``."""
        if x.shape[-1] != self.channels:
            raise ValueError(f"AdaGroupNorm expects {self.channels} channels, got {x.shape}")
        scale, shift = jnp.split(self.linear(cond), 2, axis=-1)  # [B, C] each
        bcast = (x.shape[0],) + (1,) * (x.ndim - 2) + (self.channels,)
        y = group_norm(x, self.groups, fast_variance=self.fast_variance)
        return y * (1 + scale.reshape(bcast)) + shift.reshape(bcast)
