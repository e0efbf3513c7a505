"""U-Net building blocks (NHWC): conditioned res block, self-attention, down/up sampling."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from wpjax.nn.norm import AdaGroupNorm, GroupNorm

_PAD1 = ((1, 1), (1, 1))  # PyTorch-style symmetric padding of a 3x3 kernel
_ZERO = nnx.initializers.zeros_init()


def conv3x3(
    c_in: int,
    c_out: int,
    *,
    stride: int = 1,
    zero_init: bool = False,
    dtype: jnp.dtype = jnp.float32,
    rngs: nnx.Rngs,
) -> nnx.Conv:
    """A 3x3 convolution with padding 1 (zero-initialised kernel and bias if ``zero_init``)."""
    extra = {"kernel_init": _ZERO} if zero_init else {}
    return nnx.Conv(
        c_in, c_out, (3, 3), strides=stride, padding=_PAD1, dtype=dtype, rngs=rngs, **extra
    )


class SelfAttention2d(nnx.Module):
    """Multi-head self-attention over the pixels of a feature map, pre-norm, residual.

    ``x + out(attention(GN(x)))`` with ``C // head_dim`` heads; the output projection is
    zero-initialised so the block starts as the identity. (DIAMOND adds the attention output to
    ``GN(x)`` instead of ``x``; here the residual is the usual un-normalised input.)

    Args:
        channels: number of channels C.
        head_dim: channels per head (8 in DIAMOND).
        dtype: compute dtype (logits and softmax are float32).
        fast_variance: one-pass group-norm statistics (see :func:`wpjax.nn.norm.group_norm`).
        rngs: parameter initialisation.
    """

    def __init__(
        self,
        channels: int,
        head_dim: int = 8,
        *,
        dtype: jnp.dtype = jnp.float32,
        fast_variance: bool = False,
        rngs: nnx.Rngs,
    ):
        self.heads = max(1, channels // head_dim)
        if channels % self.heads:
            raise ValueError(
                f"attention: {channels} channels not divisible into {self.heads} heads"
            )
        self.dtype = dtype
        self.norm = GroupNorm(channels, dtype=dtype, fast_variance=fast_variance, rngs=rngs)
        self.qkv = nnx.Linear(channels, 3 * channels, dtype=dtype, rngs=rngs)
        self.out = nnx.Linear(channels, channels, kernel_init=_ZERO, dtype=dtype, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        """``x`` ``[B, H, W, C]`` → same shape."""
        b, h, w, c = x.shape
        qkv = self.qkv(self.norm(x)).reshape(b, h * w, 3, self.heads, c // self.heads)
        q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]  # [B, T, N, Dh]
        logits = jnp.einsum("btnd,bsnd->bnts", q, k, preferred_element_type=jnp.float32)
        probs = jax.nn.softmax(logits * (c // self.heads) ** -0.5, axis=-1)  # [B, N, T, T]
        y = jnp.einsum("bnts,bsnd->btnd", probs.astype(v.dtype), v).reshape(b, h, w, c)
        return x + self.out(y)


class ResBlock(nnx.Module):
    """DIAMOND's residual block, conditioned through adaptive group norm.

    ``AdaGN → SiLU → conv3x3 → AdaGN → SiLU → conv3x3 (zero-init)``, plus the input (through a
    1x1 conv when the channel count changes), then optional self-attention.

    Args:
        c_in: input channels.
        c_out: output channels.
        cond_dim: width of the condition vector.
        attention: add a :class:`SelfAttention2d` after the residual sum.
        head_dim: channels per attention head.
        dtype: compute dtype.
        fast_variance: one-pass group-norm statistics (see :func:`wpjax.nn.norm.group_norm`).
        rngs: parameter initialisation.
    """

    def __init__(
        self,
        c_in: int,
        c_out: int,
        cond_dim: int,
        *,
        attention: bool = False,
        head_dim: int = 8,
        dtype: jnp.dtype = jnp.float32,
        fast_variance: bool = False,
        rngs: nnx.Rngs,
    ):
        gn = {"dtype": dtype, "fast_variance": fast_variance, "rngs": rngs}
        self.skip = nnx.Conv(c_in, c_out, (1, 1), dtype=dtype, rngs=rngs) if c_in != c_out else None
        self.norm1 = AdaGroupNorm(c_in, cond_dim, **gn)
        self.conv1 = conv3x3(c_in, c_out, dtype=dtype, rngs=rngs)
        self.norm2 = AdaGroupNorm(c_out, cond_dim, **gn)
        self.conv2 = conv3x3(c_out, c_out, zero_init=True, dtype=dtype, rngs=rngs)
        self.attention = (
            SelfAttention2d(c_out, head_dim, **gn) if attention else None
        )

    def __call__(self, x: jax.Array, cond: jax.Array) -> jax.Array:
        """``x`` ``[B, H, W, C_in]``, ``cond`` ``[B, D]`` → ``[B, H, W, C_out]``."""
        r = x if self.skip is None else self.skip(x)
        x = self.conv1(jax.nn.silu(self.norm1(x, cond)))
        x = self.conv2(jax.nn.silu(self.norm2(x, cond)))
        x = x + r
        return x if self.attention is None else self.attention(x)


class Downsample(nnx.Module):
    """Halve the resolution with a stride-2 3x3 convolution (channels unchanged)."""

    def __init__(self, channels: int, *, dtype: jnp.dtype = jnp.float32, rngs: nnx.Rngs):
        self.conv = conv3x3(channels, channels, stride=2, dtype=dtype, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        """``[B, H, W, C]`` → ``[B, H/2, W/2, C]``."""
        return self.conv(x)


class Upsample(nnx.Module):
    """Double the resolution: nearest-neighbour ×2 then a 3x3 convolution."""

    def __init__(self, channels: int, *, dtype: jnp.dtype = jnp.float32, rngs: nnx.Rngs):
        self.conv = conv3x3(channels, channels, dtype=dtype, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        """``[B, H, W, C]`` → ``[B, 2H, 2W, C]``."""
        b, h, w, c = x.shape
        x = jnp.broadcast_to(x[:, :, None, :, None, :], (b, h, 2, w, 2, c))
        return self.conv(x.reshape(b, 2 * h, 2 * w, c))
