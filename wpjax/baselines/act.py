"""ACT (Action Chunking with Transformers): a CVAE transformer behaviour-cloning baseline.

Zhao et al.'s ACT on push-T (policies see frames; with ``pusher_obs`` also the pusher):

- **Chunks**: a query predicts ``k = chunk`` actions from the newest frame on. ACT's 100 would
  be 18 s of a 54-s push-T episode at dt 0.18 s; push-T uses 16 (2.9 s, Diffusion Policy's
  prediction horizon), executing ``exec_horizon`` = 8 a query, or temporal ensembling.
- **Observation**: the newest ``obs_horizon`` frames (push-T 1, ACT's single image; with a
  velocity-controlled pusher and a quasi-static T one frame shows the state). No past actions.
  With ``pusher_obs`` the pusher centres at those frames (in units of ``pusher_scale``) enter
  as one more memory token, as ACT's joint positions do; off by default (the pusher is in the
  image), and a policy with it cannot serve as a prior on world-model states.
- **Backbone**: Diffusion Policy's ResNet-18-layout trunk with group norm, from scratch
  (:class:`~wpjax.baselines.diffusion_policy.ImageEncoder` without its keypoint head); each
  cell of its last map (4×4 at 64 px) is a token, projected to ``width``, with fixed 2-D sine
  positions and a learned embedding per frame, as in ACT/DETR.
- **CVAE encoder** (training only): a transformer over ``[CLS, Linear(a_1 … a_k)]`` + learned
  positions; the CLS output gives ``(μ, log σ²)`` of ``q(z | a)``, ``latent_dim`` 32 (ACT's
  also sees joint positions; none here). Its output layer starts at zero (``q`` = the prior);
  the CLS token and the decoder queries start as unit-variance embeddings.
- **Decoder**: a transformer encoder (``encoder_layers``, 4) over ``[Linear(z), image
  tokens]``; ``decoder_layers`` (1, ACT's effective depth) of: ``k`` learned queries →
  cross-attention to that memory → self-attention + MLP
  (:class:`~wpjax.nn.transformer.TransformerBlock`); LayerNorm; a linear head. Queries attend
  to the memory first (a first self-attention of learned queries would see constants only).
- **Loss**: ``L1(â, a) + kl_weight · KL(q(z | a) ‖ N(0, I))``, actions in units of the limit,
  L1 averaged over steps and components, KL summed over the latent and averaged over the batch
  (:func:`kl_divergence`), ``kl_weight`` 10 (ACT's). Windows are padded at the episode ends as
  Diffusion Policy's are (the last action repeats: in the demonstrations a zero of the hold).
- **Inference**: ``z = 0``, the prior's mean, so a chunk is a deterministic function of the
  frames; outputs are clipped to ``±action_limit``.

Interfaces (one example; ``vmap`` for batches):

- :meth:`ACT.sample` is the action prior's ``sample(params, state, key, num) -> [num, k, A]``
  on a :class:`~wpjax.world_model.WorldModelState` (its last ``obs_horizon`` frames): ``z_i ~
  N(0, temperature² I)`` per chunk, so chunks differ (diversity for a planner); with
  ``temperature=0`` every chunk is the deterministic ``z = 0`` one that :meth:`ACT.act` runs.
- :func:`load_policy` (registry name ``act``): chunked execution, history ``obs_horizon``,
  ``exec_horizon`` actions a query.
- :func:`load_ensemble_policy` (``act_ensemble``): ACT's **temporal ensembling** inside the
  stateless contract of :mod:`wpjax.baselines.rollout`. The runner queries every step
  (``exec_steps = 1``) with a history of ``obs_horizon + m − 1`` frames (``m =
  ensemble_window ≤ k``). Since a query's chunk depends on its frames only (``z = 0``), the
  chunks of the last ``m`` queries are recomputed from those frames (each frame encoded once,
  the transformer run on ``m`` windows) instead of being kept in a buffer, and the action for
  now is ``Σ_a w_a · chunk_{t−a}[a] / Σ_a w_a`` with ``w_a = exp(ensemble_decay · a)`` — ACT's
  ``exp(−m·i)``, oldest ``i = 0`` first. Queries from before the episode started are left
  out: the runner's first observation repeats the first frame with zero actions, so a slot
  whose frame equals the next one *and* whose next action is exactly (0, 0) counts as padding,
  with everything older. (A genuinely executed action of exactly zero while the image stays
  the same would shorten the average; a linear head does not output exact zeros.)
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from pathlib import Path

import jax
import jax.numpy as jnp
from flax import nnx

from wpjax.baselines.diffusion_policy import (
    ClosedLoopValConfig,
    DPDataConfig,
    DPNetConfig,
    ImageEncoder,
    batch_pusher,
    obs_pusher,
    scaled_pusher,
)
from wpjax.checkpoint import PARAMS_DIR, load_params, portable_path, read_params_config
from wpjax.nn import StaticModel, random_shift
from wpjax.nn.transformer import Transformer, TransformerBlock
from wpjax.train_loop import LoopConfig, OptimConfig
from wpjax.world_model import WorldModelState, frames_to_float

_EMBED = nnx.initializers.normal(0.02)  # positions, added to content tokens
_TOKEN = nnx.initializers.normal(1.0)  # tokens that are embeddings only (CLS, queries)
_ZERO = nnx.initializers.zeros_init()


@dataclasses.dataclass(frozen=True)
class ACTNetConfig:
    """Sizes of :class:`ACTNet`.

    Attributes:
        frame_channels: channels C of one frame (``3 × n_views``).
        action_dim: size A of one action.
        obs_horizon: frames per query (the newest ones).
        chunk: ``k``, actions predicted per query.
        encoder_widths: channels of the backbone stages (ResNet-18: 64-128-256-512).
        encoder_blocks: basic res blocks per stage (ResNet-18: 2).
        stem_stride: stride of the backbone's 3×3 stem.
        width: transformer token width D (divisible by ``heads`` and by 4).
        heads: attention heads.
        mlp_ratio: MLP hidden width over D.
        encoder_layers: transformer encoder layers over the image tokens and the latent.
        decoder_layers: decoder layers (cross-attention + self-attention + MLP).
        cvae_layers: layers of the CVAE encoder over the action chunk.
        latent_dim: size of the latent z.
        pusher_obs: a memory token of the pusher centres at the observed frames
            (proprioception).
        pusher_scale: metres per unit of that input (about the board's half-width).
        dtype: compute dtype, ``"float32"`` or ``"bfloat16"`` (parameters stay float32).
    """

    frame_channels: int = 3
    action_dim: int = 2
    obs_horizon: int = 1
    chunk: int = 16
    encoder_widths: tuple[int, ...] = (64, 128, 256, 512)
    encoder_blocks: int = 2
    stem_stride: int = 2
    width: int = 256
    heads: int = 8
    mlp_ratio: int = 4
    encoder_layers: int = 4
    decoder_layers: int = 1
    cvae_layers: int = 4
    latent_dim: int = 32
    pusher_obs: bool = False
    pusher_scale: float = 0.25
    dtype: str = "float32"

    def __post_init__(self) -> None:
        object.__setattr__(self, "encoder_widths", tuple(self.encoder_widths))
        if not self.pusher_scale > 0:
            raise ValueError(f"ACTNetConfig.pusher_scale must be > 0, got {self.pusher_scale}")
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, int) and not isinstance(v, bool) and v < 1:
                raise ValueError(f"ACTNetConfig.{f.name} must be >= 1, got {v}")
        if not self.encoder_widths or min(self.encoder_widths) < 1:
            raise ValueError(f"ACTNetConfig.encoder_widths must be non-empty positive: "
                             f"{self.encoder_widths}")  # fmt: skip
        if self.width % self.heads or self.width % 4:
            raise ValueError(f"ACTNetConfig.width={self.width} must be divisible by heads="
                             f"{self.heads} and by 4 (2-D sine positions)")  # fmt: skip
        if self.dtype not in ("float32", "bfloat16"):
            raise ValueError(f"ACTNetConfig.dtype must be float32 or bfloat16: {self.dtype}")


@dataclasses.dataclass(frozen=True)
class ACTConfig:
    """The network, the loss, the augmentation and the two ways of executing chunks.

    Attributes:
        net: sizes.
        action_limit: per-component limit (m/s); actions are learnt in its units.
        kl_weight: β of the KL term (ACT: 10).
        shift_pixels: training random shift of the frames (±px, one offset per window).
        exec_horizon: actions executed per query by :func:`load_policy` (≤ chunk).
        ensemble_window: ``m``, chunks averaged by temporal ensembling (≤ chunk).
        ensemble_decay: ACT's ``m`` coefficient: weights ``exp(decay · age)`` (oldest most).
    """

    net: ACTNetConfig = ACTNetConfig()
    action_limit: float = 0.2
    kl_weight: float = 10.0
    shift_pixels: int = 4
    exec_horizon: int = 8
    ensemble_window: int = 16
    ensemble_decay: float = 0.01

    def __post_init__(self) -> None:
        if self.action_limit <= 0 or self.kl_weight < 0 or self.shift_pixels < 0:
            raise ValueError(f"ACTConfig needs action_limit > 0, kl_weight >= 0 and "
                             f"shift_pixels >= 0: {self}")  # fmt: skip
        for name in ("exec_horizon", "ensemble_window"):
            if not 1 <= getattr(self, name) <= self.net.chunk:
                raise ValueError(f"ACTConfig.{name}={getattr(self, name)} must lie in "
                                 f"[1, net.chunk={self.net.chunk}]")  # fmt: skip


@dataclasses.dataclass(frozen=True)
class ACTTrainConfig:
    """Everything ``train/act.py`` needs besides the dataset and output paths.

    ``data`` and ``val`` (closed-loop validation, off by default) are read as Diffusion
    Policy's are; ``ema_decay``: the largest decay of the weight average (0: none, as in ACT;
    the exported parameters are then the trained ones).
    """

    model: ACTConfig = ACTConfig()
    data: DPDataConfig = DPDataConfig()
    optim: OptimConfig = OptimConfig()
    train: LoopConfig = LoopConfig()
    ema_decay: float = 0.0
    val: ClosedLoopValConfig = ClosedLoopValConfig()

    def __post_init__(self) -> None:
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ACTTrainConfig.ema_decay must lie in [0, 1), got {self.ema_decay}")


# --------------------------------------------------------------------------- networks


def kl_divergence(mu: jax.Array, logvar: jax.Array) -> jax.Array:
    """``KL(N(μ, diag exp(logvar)) ‖ N(0, I))`` summed over the last axis: ``[..., L] → [...]``."""
    return 0.5 * jnp.sum(mu**2 + jnp.exp(logvar) - 1.0 - logvar, axis=-1)


def sine_positions(h: int, w: int, dim: int) -> jax.Array:
    """Fixed 2-D sine embedding of an ``h × w`` grid (row-major): ``[h·w, dim]`` (``dim % 4 ==
    0``): ``sin, cos`` of the row, then of the column, at frequencies ``10000^(−4i/dim)``."""
    freqs = 10000.0 ** (-jnp.arange(dim // 4) / (dim // 4))  # [dim/4]
    ys, xs = jnp.meshgrid(jnp.arange(h), jnp.arange(w), indexing="ij")
    ay, ax = ys.reshape(-1, 1) * freqs, xs.reshape(-1, 1) * freqs  # [h·w, dim/4]
    return jnp.concatenate([jnp.sin(ay), jnp.cos(ay), jnp.sin(ax), jnp.cos(ax)], -1)


def _attention_f32(query, key, value, **kwargs):
    """Flax's dot-product attention with float32 logits and softmax whatever the dtype."""
    kwargs["dtype"] = jnp.float32
    f32 = lambda x: x.astype(jnp.float32)  # noqa: E731
    return nnx.dot_product_attention(f32(query), f32(key), f32(value), **kwargs).astype(
        value.dtype)  # fmt: skip


class _Backbone(ImageEncoder):
    """Diffusion Policy's encoder trunk without its keypoint head: ``[B, H, W, C]`` in [−1, 1]
    → the last feature map ``[B, h, w, C_last]``."""

    def __init__(self, c: DPNetConfig, *, rngs: nnx.Rngs):
        super().__init__(c, rngs=rngs)
        del self.keypoints, self.out  # ACT attends over the map itself

    def __call__(self, x: jax.Array) -> jax.Array:
        x = jax.nn.relu(self.stem_norm(self.stem(x.astype(self.dtype))))
        for block in self.blocks:
            x = block(x)
        return x


class _DecoderLayer(nnx.Module):
    """``q + cross_attn(LN(q), memory)``, then a pre-norm self-attention + MLP block."""

    def __init__(self, c: ACTNetConfig, *, dtype, rngs: nnx.Rngs):
        self.norm = nnx.LayerNorm(c.width, dtype=dtype, rngs=rngs)
        self.cross = nnx.MultiHeadAttention(c.heads, c.width, dtype=dtype, decode=False,
                                            attention_fn=_attention_f32, keep_rngs=False,
                                            rngs=rngs)  # fmt: skip
        self.block = TransformerBlock(c.width, c.heads, c.mlp_ratio, dtype=dtype, rngs=rngs)

    def __call__(self, q: jax.Array, memory: jax.Array) -> jax.Array:
        return self.block(q + self.cross(self.norm(q), memory, memory))


class ACTNet(nnx.Module):
    """Backbone + CVAE encoder + transformer encoder/decoder (see the module docstring)."""

    def __init__(self, config: ACTNetConfig, *, rngs: nnx.Rngs):
        self.config = c = config
        dt = jnp.dtype(c.dtype)
        kw, d = {"dtype": dt, "rngs": rngs}, c.width
        enc = DPNetConfig(frame_channels=c.frame_channels, encoder_widths=c.encoder_widths,
                          encoder_blocks=c.encoder_blocks, stem_stride=c.stem_stride,
                          keypoints=1, feature_dim=1, dtype=c.dtype)  # fmt: skip
        self.backbone = _Backbone(enc, rngs=rngs)
        self.proj = nnx.Linear(c.encoder_widths[-1], d, **kw)
        self.frame_embed = nnx.Param(_EMBED(rngs.params(), (c.obs_horizon, d)))
        self.latent_in = nnx.Linear(c.latent_dim, d, **kw)
        self.pusher_in = (nnx.data(nnx.Linear(2 * c.obs_horizon, d, **kw)) if c.pusher_obs
                          else None)  # fmt: skip
        self.encoder = Transformer(d, c.encoder_layers, c.heads, c.mlp_ratio, dtype=dt, rngs=rngs)
        self.queries = nnx.Param(_TOKEN(rngs.params(), (c.chunk, d)))
        self.decoder = nnx.List([_DecoderLayer(c, **kw) for _ in range(c.decoder_layers)])
        self.decoder_norm = nnx.LayerNorm(d, **kw)
        self.head = nnx.Linear(d, c.action_dim, **kw)
        # CVAE encoder q(z | a)
        self.action_in = nnx.Linear(c.action_dim, d, **kw)
        self.cls = nnx.Param(_TOKEN(rngs.params(), (1, d)))
        self.cvae_pos = nnx.Param(_EMBED(rngs.params(), (1 + c.chunk, d)))  # CLS first
        self.cvae = Transformer(d, c.cvae_layers, c.heads, c.mlp_ratio, dtype=dt, rngs=rngs)
        self.latent_out = nnx.Linear(d, 2 * c.latent_dim, kernel_init=_ZERO, **kw)  # q = prior

    def frame_tokens(self, frames: jax.Array) -> jax.Array:
        """Tokens ``[B, n, D]`` (``n = h·w`` map cells) of frames in [−1, 1] ``[B, H, W, C]``."""
        x = self.backbone(frames)  # [B, h, w, C_last]
        b, h, w, _ = x.shape
        pos = sine_positions(h, w, self.config.width).astype(x.dtype)
        return self.proj(x).reshape(b, h * w, -1) + pos

    def decode(self, tokens: jax.Array, z: jax.Array, pusher: jax.Array | None = None
               ) -> jax.Array:  # fmt: skip
        """Chunks ``[B, k, A]`` (units of the limit, float32) from the frames' tokens ``[B, T_o,
        n, D]``, latents ``z`` ``[B, L]`` and, with ``pusher_obs``, the pusher centres ``[B,
        T_o, 2]`` (m) at the frames."""
        b, t, n, d = tokens.shape
        c = self.config
        mem = (tokens + self.frame_embed[None, :, None].astype(tokens.dtype)).reshape(b, t * n, d)
        first = [self.latent_in(z)[:, None]]
        if c.pusher_obs:
            p = scaled_pusher(pusher, b, t, c.pusher_scale).astype(mem.dtype)
            first.append(self.pusher_in(p)[:, None])
        mem = self.encoder(jnp.concatenate([*first, mem], axis=1))
        q = jnp.broadcast_to(self.queries[None].astype(mem.dtype), (b, *self.queries.shape))
        for layer in self.decoder:
            q = layer(q, mem)
        return self.head(self.decoder_norm(q)).astype(jnp.float32)

    def posterior(self, actions: jax.Array) -> tuple[jax.Array, jax.Array]:
        """``(μ, log σ²)`` ``[B, L]`` (float32) of chunks ``[B, k, A]`` in units of the limit."""
        x = self.action_in(actions)  # [B, k, D]
        cls = jnp.broadcast_to(self.cls[None].astype(x.dtype), (x.shape[0], 1, x.shape[-1]))
        x = jnp.concatenate([cls, x], axis=1) + self.cvae_pos[None].astype(x.dtype)
        stats = self.latent_out(self.cvae(x)[:, 0]).astype(jnp.float32)
        return jnp.split(stats, 2, axis=-1)


# --------------------------------------------------------------------------- the policy


@dataclasses.dataclass(frozen=True, eq=False)
class ACT(StaticModel):
    """Static half of the policy; pair it with ``params`` from :meth:`create` or :func:`load`.

    Attributes:
        config: sizes, loss weight, augmentation and execution settings.
        graphdef: NNX graph definition of the :class:`ACTNet`.
        buffers: its non-trainable state (none today; kept for :func:`nnx.merge`).
    """

    config: ACTConfig

    @classmethod
    def create(cls, config: ACTConfig, key: jax.Array) -> tuple[ACT, nnx.State]:
        """Initialise a network; returns ``(act, params)``."""
        return cls.from_module(config, ACTNet(config.net, rngs=nnx.Rngs(params=key)))

    @property
    def ensemble_history(self) -> int:
        """Frames a temporal-ensembling observation holds: ``obs_horizon + ensemble_window − 1``."""
        return self.config.net.obs_horizon + self.config.ensemble_window - 1

    def _check_frames(self, frames: jax.Array, need: int, what: str) -> None:
        c = self.config.net
        if frames.ndim != 4 or frames.dtype != jnp.uint8 or frames.shape[0] < need or (
                frames.shape[-1] != c.frame_channels):  # fmt: skip
            raise ValueError(f"{what} must be uint8 [>= {need}, H, W, {c.frame_channels}] (vmap "
                             f"for batches), got {frames.dtype} {frames.shape}")  # fmt: skip

    def _obs_pusher(self, obs: WorldModelState) -> jax.Array | None:
        """``obs.pusher`` with ``pusher_obs`` (None without; :func:`obs_pusher`)."""
        return obs_pusher(obs, "ACT") if self.config.net.pusher_obs else None

    def chunks(self, params: nnx.State, frames: jax.Array, z: jax.Array,
               pusher: jax.Array | None = None) -> jax.Array:  # fmt: skip
        """Chunks ``[num, k, A]`` (m/s, within the limit) of the newest ``obs_horizon`` of
        ``frames`` (uint8 ``[>= T_o, H, W, C]``) and, with ``pusher_obs``, of ``pusher``
        (``[>= T_o, 2]``, the same frames'), one per latent of ``z`` ``[num, L]``."""
        c = self.config
        t_o = c.net.obs_horizon
        self._check_frames(frames, t_o, "frames")
        net = self.network(params)
        tokens = net.frame_tokens(frames_to_float(frames[-t_o:]))  # once
        tokens = jnp.broadcast_to(tokens[None], (z.shape[0], *tokens.shape))
        if pusher is not None:
            pusher = jnp.broadcast_to(pusher[-t_o:][None], (z.shape[0], t_o, 2))
        out = net.decode(tokens, z, pusher)
        return jnp.clip(out * c.action_limit, -c.action_limit, c.action_limit)

    def sample(self, params: nnx.State, state: WorldModelState, key: jax.Array, num: int, *,
               temperature: float = 1.0) -> jax.Array:  # fmt: skip
        """The action prior's interface: ``num`` chunks ``[num, k, A]`` of the actions from the
        state's last frame on (m/s, within the limit).

        Args:
            params: network parameters.
            state: one history; its last ``obs_horizon`` frames are used (``vmap`` for batches).
            key: PRNG key of the latents ``z_i ~ N(0, temperature² I)``.
            num: number of chunks (static).
            temperature: scale of the latents; 0 gives ``num`` copies of the ``z = 0`` chunk.
        """
        self._check_frames(state.frames, self.config.net.obs_horizon, "state.frames")
        pusher = self._obs_pusher(state)
        z = temperature * jax.random.normal(key, (num, self.config.net.latent_dim))
        return self.chunks(params, state.frames, z, pusher)

    def act(self, params: nnx.State, obs: WorldModelState, key: jax.Array) -> jax.Array:
        """Chunked execution (:mod:`wpjax.baselines.rollout`): the ``z = 0`` chunk ``[k, A]``."""
        del key
        z = jnp.zeros((1, self.config.net.latent_dim))
        return self.chunks(params, obs.frames, z, self._obs_pusher(obs))[0]

    def act_ensemble(self, params: nnx.State, obs: WorldModelState, key: jax.Array) -> jax.Array:
        """Temporal ensembling (module docstring): the action for now, ``[1, A]``, from an
        observation of :attr:`ensemble_history` frames and actions."""
        del key
        c, m, t_o = self.config, self.config.ensemble_window, self.config.net.obs_horizon
        hist = self.ensemble_history
        self._check_frames(obs.frames, hist, "obs.frames")
        frames, actions = obs.frames[-hist:], obs.actions[-hist:]
        net = self.network(params)
        tokens = net.frame_tokens(frames_to_float(frames))  # [hist, n, D], each frame once
        ages = jnp.arange(m)
        index = (hist - t_o - ages)[:, None] + jnp.arange(t_o)  # [m, T_o]: each age's frames
        windows = tokens[index]  # [m, T_o, n, D]
        pusher = self._obs_pusher(obs)
        pusher = None if pusher is None else pusher[-hist:][index]  # [m, T_o, 2]
        own = net.decode(windows, jnp.zeros((m, c.net.latent_dim)), pusher)[ages, ages]  # [m, A]
        # slot i (< hist - 1) is padding if frame i == frame i + 1 and action i + 1 == 0
        same = jnp.all(frames[:-1] == frames[1:], axis=(1, 2, 3))
        pad = (same & jnp.all(actions[1:] == 0, axis=-1))[::-1][: m - 1]  # ages 1 … m - 1
        valid = jnp.concatenate([jnp.ones(1), jnp.cumprod(1.0 - pad)])  # [m]
        w = valid * jnp.exp(c.ensemble_decay * (ages - (m - 1)))
        a = jnp.sum(own * w[:, None], 0) / jnp.sum(w) * c.action_limit
        return jnp.clip(a, -c.action_limit, c.action_limit)[None]

    def example_terms(self, params: nnx.State, frames: jax.Array, actions: jax.Array,
                      key: jax.Array, pusher: jax.Array | None = None
                      ) -> tuple[jax.Array, jax.Array]:  # fmt: skip
        """``(L1, KL)`` of one window: frames uint8 ``[T_o, H, W, C]``, the chunk ``[k, A]``
        (m/s) from the newest frame on (and with ``pusher_obs`` the pusher centres ``[T_o,
        2]``); z drawn from the posterior."""
        net, c = self.network(params), self.config
        k_shift, k_z = jax.random.split(key)
        x = random_shift(k_shift, frames_to_float(frames), c.shift_pixels)
        a = jnp.asarray(actions, jnp.float32)[None] / c.action_limit  # [1, k, A]
        mu, logvar = net.posterior(a)
        z = mu + jnp.exp(0.5 * logvar) * jax.random.normal(k_z, mu.shape)
        pred = net.decode(net.frame_tokens(x)[None], z, None if pusher is None else pusher[None])
        return jnp.mean(jnp.abs(pred - a)), kl_divergence(mu, logvar)[0]

    def loss_terms(self, params: nnx.State, batch: Mapping[str, jax.Array],
                   key: jax.Array) -> dict[str, jax.Array]:  # fmt: skip
        """``{"loss", "l1", "kl"}``, batch means, of ``{"frames": uint8 [B, T_o, H, W, C],
        "actions": [B, k, A]}`` (and ``"pusher": [B, T_o, 2]`` with ``pusher_obs``); ``loss =
        l1 + kl_weight · kl``."""
        frames = jnp.asarray(batch["frames"])
        actions = jnp.asarray(batch["actions"], jnp.float32)
        c = self.config.net
        if frames.ndim != 5 or frames.dtype != jnp.uint8 or frames.shape[1] != c.obs_horizon or (
                frames.shape[-1] != c.frame_channels):  # fmt: skip
            raise ValueError(f"batch['frames'] must be uint8 [B, {c.obs_horizon}, H, W, "
                             f"{c.frame_channels}], got {frames.dtype} {frames.shape}")  # fmt: skip
        if actions.shape != (frames.shape[0], c.chunk, c.action_dim):
            raise ValueError(f"batch['actions'] must be [{frames.shape[0]}, {c.chunk}, "
                             f"{c.action_dim}], got {actions.shape}")  # fmt: skip
        keys = jax.random.split(key, frames.shape[0])
        pusher = batch_pusher(batch, frames.shape[0], c.obs_horizon) if c.pusher_obs else None
        l1, kl = jax.vmap(self.example_terms, in_axes=(None, 0, 0, 0, 0))(
            params, frames, actions, keys, pusher)
        l1, kl = jnp.mean(l1), jnp.mean(kl)
        return {"loss": l1 + self.config.kl_weight * kl, "l1": l1, "kl": kl}

    def loss(self, params: nnx.State, batch: Mapping[str, jax.Array], key: jax.Array) -> jax.Array:
        """The training loss ``L1 + kl_weight · KL`` (see :meth:`loss_terms`)."""
        return self.loss_terms(params, batch, key)["loss"]


# --------------------------------------------------------------------------- loading


def load(path: str | os.PathLike) -> tuple[ACT, nnx.State, dict]:
    """``(act, params, info)`` from an inference checkpoint of ``train/act.py`` (``<run>/params``
    or the run directory itself); ``info`` is its ``config.json``."""
    from wpjax import config as config_lib
    from wpjax.checkpoint import CheckpointError

    path = Path(path)
    if (path / PARAMS_DIR / "config.json").is_file():  # a run directory
        path = path / PARAMS_DIR
    info = read_params_config(path)
    if "act" not in info:
        raise CheckpointError(f"{path / 'config.json'}: no 'act' entry; not an ACT checkpoint")
    cfg = config_lib.from_dict(ACTConfig, info["act"])
    # Unsafe RBG: initialising only to get the structure (threefry compiles slowly on the CPU).
    model, like = ACT.create(cfg, jax.random.key(0, impl="unsafe_rbg"))
    return model, load_params(path, like), info


def _policy(path: str | os.PathLike | None, ensemble: bool):
    name = "act_ensemble" if ensemble else "act"
    if path is None:
        raise ValueError(f"{name} needs a checkpoint: --policy {name}=<run>")
    model, params, saved = load(path)
    return as_policy(model, params, int(saved["resolution"]), ensemble,
                     {"checkpoint": portable_path(path), "step": saved.get("step")})  # fmt: skip


def as_policy(model: ACT, params, resolution: int, ensemble: bool = False,
              info: dict | None = None):  # fmt: skip
    """``model`` with ``params`` as a closed-loop policy (:mod:`wpjax.baselines.rollout`):
    chunked execution, or temporal ensembling with ``ensemble``."""
    from wpjax.baselines.rollout import Policy

    name = "act_ensemble" if ensemble else "act"
    c, res = model.config, resolution
    info = {**(info or {}), "chunk": c.net.chunk, "latent": "prior mean (z = 0)",
            "temporal_ensemble": ensemble, "pusher_obs": c.net.pusher_obs}  # fmt: skip
    if ensemble:
        info.update(ensemble_window=c.ensemble_window, ensemble_decay=c.ensemble_decay)
        return Policy(name, model.act_ensemble, params, history=model.ensemble_history,
                      exec_steps=1, resolution=res, info=info)  # fmt: skip
    return Policy(name, model.act, params, history=c.net.obs_horizon, exec_steps=c.exec_horizon,
                  resolution=res, info=info)  # fmt: skip


def load_policy(path: str | os.PathLike | None):
    """Chunked execution of a trained run (the contract of :mod:`wpjax.baselines.rollout`)."""
    return _policy(path, ensemble=False)


def load_ensemble_policy(path: str | os.PathLike | None):
    """Temporal ensembling of a trained run: re-queried every step (module docstring)."""
    return _policy(path, ensemble=True)


__all__ = [
    "ACT",
    "ACTConfig",
    "ACTNet",
    "ACTNetConfig",
    "ACTTrainConfig",
    "as_policy",
    "kl_divergence",
    "load",
    "load_ensemble_policy",
    "load_policy",
    "sine_positions",
]
