"""DIAMOND's action-conditioned denoising U-Net (NHWC), the raw network F of the world model.

Input: the noisy next frame (already scaled by c_in) stacked channel-wise after the ``h`` past
frames (clean, already scaled by 1/σ_data), oldest first: ``(h + 1)·C`` channels, with
``C = 3·n_views``. Condition: one ``cond_dim`` vector, ``MLP(fourier(c_noise) + actions)`` where
``actions`` is the concatenation of the ``h`` past actions, each linearly embedded to
``cond_dim // h`` (64 each for the DIAMOND sizes). As in DIAMOND's code, the noise embedding
and the concatenated action embeddings are *summed* (both are ``cond_dim`` wide), then fed to a
two-layer SiLU MLP; the result drives the adaptive group norm of every res block.

Levels: ``res_blocks`` res blocks per level on the way down; on the way up one more
(``res_blocks + 1``), each concatenating one skip (the level's input and every block output of
the way down, in reverse). Between levels: stride-2 conv down, nearest ×2 + conv up. Middle:
two res blocks with self-attention at the lowest resolution. Output: GN → SiLU → zero-init
conv to ``C`` channels, so the freshly initialised network outputs exactly 0.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import nnx

from wpjax.nn.blocks import Downsample, ResBlock, Upsample, conv3x3
from wpjax.nn.embeddings import FourierFeatures
from wpjax.nn.norm import GroupNorm


@dataclasses.dataclass(frozen=True)
class DenoiserConfig:
    """Sizes of the denoising U-Net; the defaults are DIAMOND's (for 2-D continuous actions).

    Attributes:
        frame_channels: channels C of one frame (``3 × n_views``).
        action_dim: size A of one continuous action.
        history: number h of past frames and actions conditioned on.
        levels: channel width of each U-Net level (resolution halves between levels).
        res_blocks: res blocks per level on the way down (``res_blocks + 1`` on the way up).
        attention_levels: per level, whether its res blocks have self-attention (``None``: none;
            the middle blocks always have it).
        cond_dim: width of the condition vector (even, divisible by ``history``).
        head_dim: channels per attention head.
        fourier_seed: seed of the fixed Fourier-feature frequencies (fixed by the config, so a
            model rebuilt from its config has the same ones).
        dtype: compute dtype, ``"float32"`` or ``"bfloat16"`` (parameters stay float32).
        fast_variance: group norms take their variance in one pass over the activations
            (``mean(x²) − mean²``, see :func:`wpjax.nn.norm.group_norm`) instead of two. The same
            network function up to rounding, with less memory traffic; off by default, so that
            checkpoints trained before it existed keep their exact numerics.
    """

    frame_channels: int = 3
    action_dim: int = 2
    history: int = 4
    levels: tuple[int, ...] = (64, 64, 64, 64)
    res_blocks: int = 2
    attention_levels: tuple[bool, ...] | None = None
    cond_dim: int = 256
    head_dim: int = 8
    fourier_seed: int = 0
    dtype: str = "float32"
    fast_variance: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "levels", tuple(self.levels))
        if self.attention_levels is not None:
            object.__setattr__(self, "attention_levels", tuple(self.attention_levels))
            if len(self.attention_levels) != len(self.levels):
                raise ValueError(
                    f"DenoiserConfig.attention_levels has {len(self.attention_levels)} entries "
                    f"for {len(self.levels)} levels"
                )
        if not self.levels or min(self.levels) <= 0:
            raise ValueError(f"DenoiserConfig.levels must be positive widths, got {self.levels}")
        for name in ("frame_channels", "action_dim", "history", "res_blocks", "head_dim"):
            if getattr(self, name) < 1:
                raise ValueError(f"DenoiserConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.cond_dim % 2 or self.cond_dim % self.history:
            raise ValueError(
                f"DenoiserConfig.cond_dim ({self.cond_dim}) must be even and divisible by "
                f"history ({self.history})"
            )
        if self.dtype not in ("float32", "bfloat16"):
            raise ValueError(f"DenoiserConfig.dtype must be float32 or bfloat16, got {self.dtype}")

    @property
    def compute_dtype(self) -> jnp.dtype:
        """The ``jnp`` compute dtype."""
        return jnp.dtype(self.dtype)

    @property
    def size_multiple(self) -> int:
        """Frame height and width must be multiples of this (``2^(levels − 1)``)."""
        return 2 ** (len(self.levels) - 1)

    def attention_at(self, level: int) -> bool:
        """Whether the res blocks of ``level`` have self-attention."""
        return bool(self.attention_levels[level]) if self.attention_levels else False


class Denoiser(nnx.Module):
    """The U-Net F; see the module docstring for the architecture.

    Args:
        config: sizes.
        rngs: parameter initialisation (the fixed Fourier frequencies come from
            ``config.fourier_seed`` instead).
    """

    def __init__(self, config: DenoiserConfig, *, rngs: nnx.Rngs):
        self.config = config
        c, dt = config, config.compute_dtype
        kw = {"dtype": dt, "rngs": rngs}
        gn = {**kw, "fast_variance": c.fast_variance}
        d = c.cond_dim
        self.noise_embed = FourierFeatures(d, seed=c.fourier_seed)
        self.action_embed = nnx.Linear(c.action_dim, d // c.history, **kw)
        self.cond_mlp1 = nnx.Linear(d, d, **kw)
        self.cond_mlp2 = nnx.Linear(d, d, **kw)
        self.conv_in = conv3x3((c.history + 1) * c.frame_channels, c.levels[0], **kw)

        n, lv = c.res_blocks, c.levels
        attn = {"head_dim": c.head_dim, **gn}
        down, up, downsamples, upsamples = [], [], [], []
        for i, c2 in enumerate(lv):
            c1 = lv[max(0, i - 1)]
            a = {"attention": c.attention_at(i), **attn}
            down.append(nnx.List([ResBlock(c1 if j == 0 else c2, c2, d, **a) for j in range(n)]))
            ins, outs = [2 * c2] * n + [c1 + c2], [c2] * n + [c1]
            pairs = zip(ins, outs, strict=True)
            up.append(nnx.List([ResBlock(ci, co, d, **a) for ci, co in pairs]))
            if i > 0:
                downsamples.append(Downsample(c1, **kw))
                upsamples.append(Upsample(c1, **kw))
        self.down = nnx.List(down)  # [level][block]
        self.up = nnx.List(up)  # [level][block], applied deepest level first
        self.downsamples = nnx.List(downsamples)  # before level i + 1
        self.upsamples = nnx.List(upsamples)  # after the up blocks of level i + 1
        self.mid = nnx.List([ResBlock(lv[-1], lv[-1], d, attention=True, **attn) for _ in range(2)])
        self.norm_out = GroupNorm(lv[0], **gn)
        self.conv_out = conv3x3(lv[0], c.frame_channels, zero_init=True, **kw)

    def condition(self, c_noise: jax.Array, past_actions: jax.Array) -> jax.Array:
        """The condition vector: ``c_noise`` ``[B]``, actions ``[B, h, A]`` → ``[B, D]``."""
        b = past_actions.shape[0]
        dt = self.config.compute_dtype
        act = self.action_embed(past_actions.astype(dt)).reshape(b, -1)  # [B, h·D/h]
        cond = self.noise_embed(c_noise).astype(dt) + act  # [B, D]
        return self.cond_mlp2(jax.nn.silu(self.cond_mlp1(cond)))

    def _check(self, x: jax.Array, c_noise, past_frames, past_actions) -> None:
        c = self.config
        if x.ndim != 4 or x.shape[-1] != c.frame_channels:
            raise ValueError(f"noisy frame must be [B, H, W, {c.frame_channels}], got {x.shape}")
        b, h, w, _ = x.shape
        if h % c.size_multiple or w % c.size_multiple:
            raise ValueError(
                f"frame size {h}x{w} must be divisible by {c.size_multiple} "
                f"(2^(levels-1) for {len(c.levels)} levels)"
            )
        want = {
            "c_noise": (b,),
            "past_frames": (b, c.history, h, w, c.frame_channels),
            "past_actions": (b, c.history, c.action_dim),
        }
        got = {"c_noise": c_noise, "past_frames": past_frames, "past_actions": past_actions}
        for name, shape in want.items():
            if jnp.shape(got[name]) != shape:
                raise ValueError(f"{name} must be {list(shape)}, got {list(jnp.shape(got[name]))}")

    def __call__(
        self,
        x_noisy: jax.Array,
        c_noise: jax.Array,
        past_frames: jax.Array,
        past_actions: jax.Array,
    ) -> jax.Array:
        """Raw network output F.

        Args:
            x_noisy: noisy next frame scaled by c_in, ``[B, H, W, C]``.
            c_noise: noise embedding input ``ln(σ_eff)/4``, ``[B]``.
            past_frames: clean past frames scaled by 1/σ_data, oldest first, ``[B, h, H, W, C]``.
            past_actions: past actions, ``[B, h, A]``; entry i is the action taken after past
                frame i (the last one leads to the frame being denoised).

        Returns:
            F, float32 ``[B, H, W, C]``.
        """
        self._check(x_noisy, c_noise, past_frames, past_actions)
        dt = self.config.compute_dtype
        b, h, w, c = x_noisy.shape
        hist = jnp.moveaxis(past_frames, 1, 3).reshape(b, h, w, -1)  # [B, H, W, h·C]
        x = jnp.concatenate([hist, x_noisy], axis=-1).astype(dt)  # [B, H, W, (h+1)·C]
        cond = self.condition(c_noise, past_actions)  # [B, D]

        x = self.conv_in(x)  # [B, H, W, L0]
        skips = []
        for i, blocks in enumerate(self.down):
            if i > 0:
                x = self.downsamples[i - 1](x)
            skips.append(x)
            for block in blocks:
                x = block(x, cond)
                skips.append(x)
        for block in self.mid:
            x = block(x, cond)
        for k, blocks in enumerate(reversed(self.up)):
            i = len(self.up) - 1 - k  # level
            if i < len(self.up) - 1:
                x = self.upsamples[i](x)
            for block in blocks:
                x = block(jnp.concatenate([x, skips.pop()], axis=-1), cond)
        x = self.conv_out(jax.nn.silu(self.norm_out(x)))  # [B, H, W, C]
        return x.astype(jnp.float32)


def count_params(module: nnx.Module) -> int:
    """Number of trainable (``nnx.Param``) scalars of a module (also for abstract modules)."""
    return sum(int(p.size) for p in jax.tree.leaves(nnx.state(module, nnx.Param)))
