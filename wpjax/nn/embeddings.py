"""Noise-level embeddings: fixed random Fourier features stored as a non-trainable variable."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx


class Buffer(nnx.Variable):
    """A fixed, non-trainable array of a module (``nnx.split(model, nnx.Param, ...)`` keeps it
    out of the trainable parameters, so optimisers and weight decay never touch it)."""


class FourierFeatures(nnx.Module):
    """Random Fourier features of a scalar: ``[cos(2π·t·w), sin(2π·t·w)]`` with w ~ N(0, 1).

    The frequencies ``w`` are drawn once at construction from ``seed`` (with NumPy, so they do
    not depend on the JAX PRNG implementation and a model rebuilt from its config gets the same
    ones) and never trained (a :class:`Buffer`).

    Args:
        dim: output width (even); ``dim // 2`` frequencies.
        seed: seed of the frequencies.
    """

    def __init__(self, dim: int, *, seed: int = 0):
        if dim % 2:
            raise ValueError(f"FourierFeatures dim must be even, got {dim}")
        self.dim = dim
        w = np.random.default_rng(seed).standard_normal(dim // 2).astype(np.float32)
        self.weight = Buffer(jnp.asarray(w))

    def __call__(self, t: jax.Array) -> jax.Array:
        """Embed ``t`` ``[...]`` into ``[..., dim]`` (float32)."""
        f = 2.0 * math.pi * jnp.asarray(t, jnp.float32)[..., None] * self.weight[...]  # [..., D/2]
        return jnp.concatenate([jnp.cos(f), jnp.sin(f)], axis=-1)  # [..., D]
