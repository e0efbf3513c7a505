"""A small pre-norm transformer over token sequences ``[B, N, D]`` (ViT-style blocks).

``TransformerBlock``: ``x + attn(LN(x))``, then ``x + MLP(LN(x))`` with a GELU MLP; kernels
LeCun-normal (Flax's default), or, with ``zero_init``, the output projections of both branches
zero so that a fresh block is the identity. (ViT's truncated normal σ 0.02 suits wide models;
at the widths of a small reward head, 16–128, it left the attention uniform and the progress
model stalled on a plateau for hundreds of steps where LeCun-normal learned in tens.)
``Transformer``: ``depth`` blocks and a final LayerNorm. Attention logits and softmax run in
float32 whatever the compute dtype.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

_ZERO = nnx.initializers.zeros_init()
_INIT = nnx.initializers.lecun_normal()


class TransformerBlock(nnx.Module):
    """Pre-norm multi-head self-attention + MLP block.

    Args:
        width: token width D (divisible by ``heads``).
        heads: attention heads.
        mlp_ratio: hidden width of the MLP over D.
        zero_init: zero-initialise the two output projections (the block starts as identity).
        dtype: compute dtype (parameters stay float32).
        rngs: parameter initialisation.
    """

    def __init__(self, width: int, heads: int, mlp_ratio: int = 4, *, zero_init: bool = False,
                 dtype: jnp.dtype = jnp.float32, rngs: nnx.Rngs):  # fmt: skip
        if width < 1 or heads < 1 or width % heads:
            raise ValueError(f"transformer width {width} must be divisible by heads {heads}")
        if mlp_ratio < 1:
            raise ValueError(f"transformer mlp_ratio must be >= 1, got {mlp_ratio}")
        kw = {"dtype": dtype, "rngs": rngs}
        out_init = _ZERO if zero_init else _INIT
        self.heads = heads
        self.norm1 = nnx.LayerNorm(width, **kw)
        self.qkv = nnx.Linear(width, 3 * width, kernel_init=_INIT, **kw)
        self.out = nnx.Linear(width, width, kernel_init=out_init, **kw)
        self.norm2 = nnx.LayerNorm(width, **kw)
        self.fc1 = nnx.Linear(width, mlp_ratio * width, kernel_init=_INIT, **kw)
        self.fc2 = nnx.Linear(mlp_ratio * width, width, kernel_init=out_init, **kw)

    def __call__(self, x: jax.Array) -> jax.Array:
        """Tokens ``[B, N, D]`` → ``[B, N, D]``."""
        b, n, d = x.shape
        qkv = self.qkv(self.norm1(x)).reshape(b, n, 3, self.heads, d // self.heads)
        q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]  # [B, N, H, Dh]
        logits = jnp.einsum("bthd,bshd->bhts", q, k, preferred_element_type=jnp.float32)
        probs = jax.nn.softmax(logits * (d // self.heads) ** -0.5, axis=-1)  # [B, H, N, N]
        a = jnp.einsum("bhts,bshd->bthd", probs.astype(v.dtype), v).reshape(b, n, d)
        x = x + self.out(a)
        return x + self.fc2(jax.nn.gelu(self.fc1(self.norm2(x))))


class Transformer(nnx.Module):
    """``depth`` :class:`TransformerBlock` s followed by a LayerNorm.

    Args:
        width: token width D.
        depth: number of blocks (>= 1).
        heads: attention heads per block.
        mlp_ratio: MLP hidden width over D.
        zero_init: zero-initialise every block's output projections.
        dtype: compute dtype.
        rngs: parameter initialisation.
    """

    def __init__(self, width: int, depth: int, heads: int, mlp_ratio: int = 4, *,
                 zero_init: bool = False, dtype: jnp.dtype = jnp.float32,
                 rngs: nnx.Rngs):  # fmt: skip
        if depth < 1:
            raise ValueError(f"transformer depth must be >= 1, got {depth}")
        kw = {"zero_init": zero_init, "dtype": dtype, "rngs": rngs}
        self.blocks = nnx.List(
            [TransformerBlock(width, heads, mlp_ratio, **kw) for _ in range(depth)]
        )
        self.norm = nnx.LayerNorm(width, dtype=dtype, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        """Tokens ``[B, N, D]`` → normalised tokens ``[B, N, D]``."""
        for block in self.blocks:
            x = block(x)
        return self.norm(x)
