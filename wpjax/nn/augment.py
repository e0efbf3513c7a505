"""Image augmentation shared by the trainers (action prior, Diffusion Policy, ACT, progress)."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def random_shift(key: jax.Array, frames: jax.Array, pixels: int) -> jax.Array:
    """Shift ``frames [n, H, W, C]`` (any dtype) by one random offset in ``[−pixels, pixels]²``,
    the same for all ``n`` frames, padding with the edge pixels (DrQ-style); ``pixels == 0``
    returns ``frames`` unchanged."""
    if pixels == 0:
        return frames
    n, h, w, c = frames.shape
    padded = jnp.pad(frames, ((0, 0), (pixels, pixels), (pixels, pixels), (0, 0)), mode="edge")
    dy, dx = jax.random.randint(key, (2,), 0, 2 * pixels + 1)
    return jax.lax.dynamic_slice(padded, (0, dy, dx, 0), (n, h, w, c))
