"""Diffusion Policy (image-conditioned) on the shared EDM core: a behaviour-cloning baseline.

Chi et al.'s CNN Diffusion Policy, with :mod:`wpjax.diffusion` in place of DDPM:

- **Horizons**: observation ``T_o = 2`` frames, prediction ``T_p = 16`` actions, action
  horizon ``T_a = 8``. The predicted sequence starts at the first observed frame's step, so
  its entries ``T_o − 1 … T_o − 2 + T_a`` are the ``T_a`` actions from *now* on: those are
  executed (and returned by :meth:`DiffusionPolicy.sample`), then the policy is queried again.
- **Observation encoder** (:class:`ImageEncoder`), trained from scratch, shared by the
  ``T_o`` frames: a ResNet-18 layout (4 stages × 2 basic blocks, widths 64-128-256-512) with
  group norm instead of batch norm, a 3×3 stride-2 stem without max-pool (at 64×64 the last
  stage is 4×4; ResNet's 7×7 stem and pool would leave 2×2), and spatial-softmax keypoints
  (32) instead of global average pooling, as Diffusion Policy / robomimic do. Training
  augments by a random shift of up to ``shift_pixels`` (4 px of 64, the same for both frames)
  in place of 84-of-96 random crops. With ``pusher_obs`` the observation vector also holds
  the pusher centre at the ``T_o`` frames (Diffusion Policy's push-T ``agent_pos``; in units
  of ``pusher_scale``); off by default, so the policy sees images only.
- **Denoiser** (:class:`DPNet`): a 1-D temporal U-Net over the ``T_p × A`` action sequence
  (levels of stride-2 down-sampling, two res blocks per level, skip concatenation on the way
  up, kernel 5), each res block conditioned by FiLM — adaptive group norm
  (:class:`wpjax.nn.AdaGroupNorm`, ``GN(x)·(1 + scale) + shift``) from one condition vector
  ``MLP(fourier(c_noise) + Linear(features of the T_o frames))``. The frames are encoded once
  per query, whatever the number of samples.
- **Diffusion**: EDM from :mod:`wpjax.diffusion` (:data:`DP_EDM`): EDM's training noise
  (ln σ ~ N(−1.2, 1.2²)), no offset noise, **Heun with 6 steps = 11 denoiser calls** from
  σ_max·N(0, I) (σ_max 5; Diffusion Policy uses DDIM with 10 steps on hardware), estimates
  clamped to [−1, 1]. Actions are diffused in units of the action limit (so in [−1, 1]; that
  clamp is how samples respect the limit).
- **Training** (``train/diffusion_policy.py``): AdamW, an exponential moving average of the
  weights (:func:`ema_tracker`, kept in the optimiser state so checkpoints and resumes carry
  it; the exported parameters are the average), windows padded at episode ends as Diffusion
  Policy's sequence sampler does (:func:`padded_window_index`).

Interfaces: :meth:`DiffusionPolicy.sample` is the action prior's ``sample(params, state, key,
num) -> actions [num, T_a, A]`` on a :class:`~wpjax.world_model.WorldModelState` (the last
``T_o`` of its frames are used; past actions are not), so the planners can use it as a prior;
:meth:`DiffusionPolicy.act` and :func:`load_policy` are the closed-loop policy contract of
:mod:`wpjax.baselines.rollout`.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from wpjax import diffusion
from wpjax.checkpoint import PARAMS_DIR, load_params, portable_path, read_params_config
from wpjax.diffusion import EDMConfig
from wpjax.nn import (
    AdaGroupNorm,
    FourierFeatures,
    GroupNorm,
    StaticModel,
    conv3x3,
    random_shift,
)
from wpjax.train_loop import LoopConfig, OptimConfig
from wpjax.world_model import WorldModelState, frames_to_float

DP_EDM = EDMConfig(p_mean=-1.2, p_std=1.2, offset_noise=0.0, sigma_max=5.0, num_steps=6,
                   sampler="heun", init_noise="sigma_max")  # fmt: skip
"""EDM settings of Diffusion Policy: Heun 6 steps (11 network calls) from σ_max·N(0, I)."""

_ZERO = nnx.initializers.zeros_init()


@dataclasses.dataclass(frozen=True)
class DPNetConfig:
    """Sizes of :class:`DPNet`.

    Attributes:
        frame_channels: channels C of one frame (``3 × n_views``).
        action_dim: size A of one action.
        obs_horizon: ``T_o``, frames conditioned on.
        pred_horizon: ``T_p``, actions predicted (divisible by ``2^(len(unet_widths) − 1)``).
        action_horizon: ``T_a``, actions executed per query (``T_o − 1 + T_a ≤ T_p``).
        encoder_widths: channels of the encoder stages (the first after the stem).
        encoder_blocks: basic res blocks per stage (ResNet-18: 2).
        stem_stride: stride of the 3×3 stem convolution.
        keypoints: spatial-softmax keypoints of the last stage.
        feature_dim: features per frame.
        unet_widths: channels of the temporal U-Net levels.
        kernel: temporal kernel size.
        cond_dim: width of the condition vector (even).
        pusher_obs: also condition on the pusher centre ``[T_o, 2]`` at the observed frames
            (proprioception; the policy then needs a :class:`~wpjax.baselines.rollout.PolicyObs`
            and cannot serve as a prior on world-model states).
        pusher_scale: metres per unit of the pusher input (about the board's half-width).
        fourier_seed: seed of the fixed Fourier-feature frequencies.
        dtype: compute dtype, ``"float32"`` or ``"bfloat16"`` (parameters stay float32).
    """

    frame_channels: int = 3
    action_dim: int = 2
    obs_horizon: int = 2
    pred_horizon: int = 16
    action_horizon: int = 8
    encoder_widths: tuple[int, ...] = (64, 128, 256, 512)
    encoder_blocks: int = 2
    stem_stride: int = 2
    keypoints: int = 32
    feature_dim: int = 64
    unet_widths: tuple[int, ...] = (128, 256, 512)
    kernel: int = 5
    cond_dim: int = 256
    pusher_obs: bool = False
    pusher_scale: float = 0.25
    fourier_seed: int = 0
    dtype: str = "float32"

    def __post_init__(self) -> None:
        for name in ("encoder_widths", "unet_widths"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        if not self.pusher_scale > 0:
            raise ValueError(f"DPNetConfig.pusher_scale must be > 0, got {self.pusher_scale}")
        for name in ("frame_channels", "action_dim", "obs_horizon", "pred_horizon",
                     "action_horizon", "encoder_blocks", "stem_stride", "keypoints",
                     "feature_dim", "kernel", "cond_dim"):  # fmt: skip
            if getattr(self, name) < 1:
                raise ValueError(f"DPNetConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("encoder_widths", "unet_widths"):
            if not getattr(self, name) or min(getattr(self, name)) < 1:
                raise ValueError(f"DPNetConfig.{name} must be non-empty positive: "
                                 f"{getattr(self, name)}")  # fmt: skip
        if self.obs_horizon - 1 + self.action_horizon > self.pred_horizon:
            raise ValueError(
                f"DPNetConfig: obs_horizon - 1 + action_horizon = "
                f"{self.obs_horizon - 1 + self.action_horizon} exceeds pred_horizon "
                f"{self.pred_horizon}"
            )
        if self.pred_horizon % 2 ** (len(self.unet_widths) - 1):
            raise ValueError(f"DPNetConfig.pred_horizon={self.pred_horizon} must be divisible by "
                             f"2^(levels - 1) = {2 ** (len(self.unet_widths) - 1)}")  # fmt: skip
        if self.cond_dim % 2:
            raise ValueError(f"DPNetConfig.cond_dim must be even, got {self.cond_dim}")
        if self.dtype not in ("float32", "bfloat16"):
            raise ValueError(f"DPNetConfig.dtype must be float32 or bfloat16: {self.dtype}")


@dataclasses.dataclass(frozen=True)
class DPConfig:
    """The network, the EDM settings, the action limit (m/s) and the training augmentation."""

    net: DPNetConfig = DPNetConfig()
    edm: EDMConfig = DP_EDM
    action_limit: float = 0.2
    shift_pixels: int = 4

    def __post_init__(self) -> None:
        if self.action_limit <= 0 or self.shift_pixels < 0:
            raise ValueError(f"DPConfig needs action_limit > 0 and shift_pixels >= 0: {self}")


@dataclasses.dataclass(frozen=True)
class DPDataConfig:
    """How ``train/diffusion_policy.py`` reads its demonstrations.

    Attributes:
        resolution: frame height and width (checked against the data).
        held_out_fraction: fraction of whole episodes never trained on.
        split_seed: seed of the train / held-out episode split.
        verify: check the dataset's checksums when opening it.
    """

    resolution: int = 64
    held_out_fraction: float = 0.1
    split_seed: int = 0
    verify: bool = False


@dataclasses.dataclass(frozen=True)
class ClosedLoopValConfig:
    """Closed-loop validation while training (Diffusion Policy and ACT): at every evaluation the
    exported parameters run ``starts`` push-T episodes of ``steps`` steps on the true simulator,
    one run each, from ``scene.reset(split(PRNGKey(seed), starts)[i])``. The default seed 300
    draws neither the evaluation's starts (seed 100) nor the demonstrations' (200). The metrics
    join the evaluation record as ``val_success_<d>cm``, ``val_min_err_cm`` and
    ``val_failure`` (1 − the mean success over the four thresholds, lower is better), so
    ``train.keep_best=val_failure`` exports the step that did best in closed loop instead of
    the one with the lowest loss. ``starts`` 0: off.
    """

    starts: int = 0
    steps: int = 300
    seed: int = 300
    scene: str = "push_t"

    def __post_init__(self) -> None:
        if self.starts < 0 or self.steps < 1:
            raise ValueError(f"val.starts must be >= 0 and val.steps >= 1, got {self.starts}, "
                             f"{self.steps}")  # fmt: skip


@dataclasses.dataclass(frozen=True)
class DPTrainConfig:
    """Everything ``train/diffusion_policy.py`` needs besides the dataset and output paths.

    ``ema_decay``: the largest decay of the weight average (0: none; the exported parameters
    are then the trained ones). ``val``: closed-loop validation (off by default).
    """

    model: DPConfig = DPConfig()
    data: DPDataConfig = DPDataConfig()
    optim: OptimConfig = OptimConfig()
    train: LoopConfig = LoopConfig()
    ema_decay: float = 0.999
    val: ClosedLoopValConfig = ClosedLoopValConfig()

    def __post_init__(self) -> None:
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"DPTrainConfig.ema_decay must lie in [0, 1), got {self.ema_decay}")


# --------------------------------------------------------------------------- networks


class _BasicBlock(nnx.Module):
    """ResNet basic block with group norm: ``relu(GN(conv(relu(GN(conv(x))))) + shortcut)``."""

    def __init__(self, c_in: int, c_out: int, stride: int, *, dtype, rngs: nnx.Rngs):
        kw = {"dtype": dtype, "rngs": rngs}
        self.conv1 = conv3x3(c_in, c_out, stride=stride, **kw)
        self.norm1 = GroupNorm(c_out, **kw)
        self.conv2 = conv3x3(c_out, c_out, **kw)
        self.norm2 = GroupNorm(c_out, **kw)
        self.short = self.short_norm = None
        if stride != 1 or c_in != c_out:
            self.short = nnx.data(nnx.Conv(c_in, c_out, (1, 1), strides=stride, **kw))
            self.short_norm = nnx.data(GroupNorm(c_out, **kw))

    def __call__(self, x: jax.Array) -> jax.Array:
        r = x if self.short is None else self.short_norm(self.short(x))
        y = jax.nn.relu(self.norm1(self.conv1(x)))
        return jax.nn.relu(self.norm2(self.conv2(y)) + r)


class ImageEncoder(nnx.Module):
    """ResNet-style encoder with group norm and spatial-softmax keypoints: one frame → features.

    ``[B, H, W, C]`` in [−1, 1] → ``[B, feature_dim]``.
    """

    def __init__(self, c: DPNetConfig, *, rngs: nnx.Rngs):
        dt = jnp.dtype(c.dtype)
        kw = {"dtype": dt, "rngs": rngs}
        w0 = c.encoder_widths[0]
        self.stem = conv3x3(c.frame_channels, w0, stride=c.stem_stride, **kw)
        self.stem_norm = GroupNorm(w0, **kw)
        blocks, ch = [], w0
        for i, width in enumerate(c.encoder_widths):
            for j in range(c.encoder_blocks):
                stride = 2 if (i > 0 and j == 0) else 1
                blocks.append(_BasicBlock(ch, width, stride, **kw))
                ch = width
        self.blocks = nnx.List(blocks)
        self.keypoints = nnx.Conv(ch, c.keypoints, (1, 1), **kw)
        self.out = nnx.Linear(2 * c.keypoints, c.feature_dim, **kw)
        self.dtype = dt

    def __call__(self, x: jax.Array) -> jax.Array:
        x = jax.nn.relu(self.stem_norm(self.stem(x.astype(self.dtype))))
        for block in self.blocks:
            x = block(x)
        b, h, w, _ = x.shape
        logits = self.keypoints(x).reshape(b, h * w, -1).astype(jnp.float32)  # [B, h·w, K]
        ys, xs = jnp.meshgrid(jnp.linspace(-1, 1, h), jnp.linspace(-1, 1, w), indexing="ij")
        grid = jnp.stack([xs.ravel(), ys.ravel()], -1)  # [h·w, 2]
        kp = jnp.einsum("bnk,nd->bkd", jax.nn.softmax(logits, axis=1), grid)  # [B, K, 2]
        return self.out(kp.reshape(b, -1).astype(self.dtype))


def scaled_pusher(pusher: jax.Array | None, b: int, t: int, scale: float) -> jax.Array:
    """The network input of ``pusher_obs``: pusher centres ``[b, t, 2]`` (m) over ``scale``,
    flattened to float32 ``[b, 2t]``; a ValueError when they are missing or mis-shaped."""
    if pusher is None or pusher.shape != (b, t, 2):
        got = None if pusher is None else pusher.shape
        raise ValueError(f"pusher_obs: the pusher centres must be [{b}, {t}, 2], got {got}")
    return (jnp.asarray(pusher, jnp.float32) / scale).reshape(b, 2 * t)


class _TemporalResBlock(nnx.Module):
    """1-D res block with FiLM: ``AdaGN → SiLU → conv → AdaGN → SiLU → conv (zero-init)`` plus
    the input (through a 1-wide conv when the width changes), on ``[B, T, C]``."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel: int, *, dtype,
                 rngs: nnx.Rngs):  # fmt: skip
        kw = {"dtype": dtype, "rngs": rngs}
        self.norm1 = AdaGroupNorm(c_in, cond_dim, **kw)
        self.conv1 = nnx.Conv(c_in, c_out, (kernel,), padding="SAME", **kw)
        self.norm2 = AdaGroupNorm(c_out, cond_dim, **kw)
        self.conv2 = nnx.Conv(c_out, c_out, (kernel,), padding="SAME", kernel_init=_ZERO, **kw)
        self.skip = nnx.Conv(c_in, c_out, (1,), **kw) if c_in != c_out else None

    def __call__(self, x: jax.Array, cond: jax.Array) -> jax.Array:
        r = x if self.skip is None else self.skip(x)
        h = self.conv1(jax.nn.silu(self.norm1(x, cond)))
        return r + self.conv2(jax.nn.silu(self.norm2(h, cond)))


class DPNet(nnx.Module):
    """Observation encoder + conditional temporal U-Net F (see the module docstring)."""

    def __init__(self, config: DPNetConfig, *, rngs: nnx.Rngs):
        self.config = c = config
        dt = jnp.dtype(c.dtype)
        kw = {"dtype": dt, "rngs": rngs}
        self.encoder = ImageEncoder(c, rngs=rngs)
        obs_dim = c.obs_horizon * (c.feature_dim + (2 if c.pusher_obs else 0))
        self.obs_out = nnx.Linear(obs_dim, c.cond_dim, **kw)
        self.noise_embed = FourierFeatures(c.cond_dim, seed=c.fourier_seed)
        self.cond_mlp1 = nnx.Linear(c.cond_dim, c.cond_dim, **kw)
        self.cond_mlp2 = nnx.Linear(c.cond_dim, c.cond_dim, **kw)
        ws, k, d = c.unet_widths, c.kernel, c.cond_dim
        self.conv_in = nnx.Conv(c.action_dim, ws[0], (k,), padding="SAME", **kw)
        down, downsamples, ch = [], [], ws[0]
        for i, w in enumerate(ws):
            down.append(nnx.List([_TemporalResBlock(ch, w, d, k, **kw),
                                  _TemporalResBlock(w, w, d, k, **kw)]))  # fmt: skip
            ch = w
            if i < len(ws) - 1:
                downsamples.append(nnx.Conv(w, w, (3,), strides=2, padding=((1, 1),), **kw))
        self.down, self.downsamples = nnx.List(down), nnx.List(downsamples)
        self.mid = nnx.List([_TemporalResBlock(ch, ch, d, k, **kw) for _ in range(2)])
        up, upsamples = [], []
        for i in reversed(range(len(ws) - 1)):  # levels len - 2 … 0
            upsamples.append(nnx.Conv(ws[i + 1], ws[i + 1], (3,), padding="SAME", **kw))
            up.append(nnx.List([_TemporalResBlock(ws[i + 1] + ws[i], ws[i], d, k, **kw),
                                _TemporalResBlock(ws[i], ws[i], d, k, **kw)]))  # fmt: skip
        self.up, self.upsamples = nnx.List(up), nnx.List(upsamples)
        self.norm_out = GroupNorm(ws[0], **kw)
        self.conv_out = nnx.Conv(ws[0], c.action_dim, (1,), kernel_init=_ZERO, **kw)

    def encode(self, frames: jax.Array, pusher: jax.Array | None = None) -> jax.Array:
        """Observation vector ``[B, D]`` of frames in [−1, 1] ``[B, T_o, H, W, C]`` (and, with
        ``pusher_obs``, the pusher centres ``[B, T_o, 2]`` in metres)."""
        c = self.config
        b, n, h, w, ch = frames.shape
        if (n, ch) != (c.obs_horizon, c.frame_channels):
            raise ValueError(f"frames must be [B, {c.obs_horizon}, H, W, {c.frame_channels}], "
                             f"got {frames.shape}")  # fmt: skip
        feats = self.encoder(frames.reshape(b * n, h, w, ch)).reshape(b, n * c.feature_dim)
        if c.pusher_obs:
            p = scaled_pusher(pusher, b, n, c.pusher_scale).astype(feats.dtype)
            feats = jnp.concatenate([feats, p], axis=-1)
        return self.obs_out(feats)

    def __call__(self, x: jax.Array, c_noise: jax.Array, obs: jax.Array) -> jax.Array:
        """Raw output F ``[B, T_p, A]`` (float32) of noisy sequences ``x`` ``[B, T_p, A]``
        (scaled by c_in), ``c_noise`` ``[B]`` or ``[1]`` and ``obs`` ``[B, D]`` or ``[1, D]``."""
        c, dt = self.config, jnp.dtype(self.config.dtype)
        b = x.shape[0]
        if x.shape[1:] != (c.pred_horizon, c.action_dim):
            raise ValueError(f"sequences must be [B, {c.pred_horizon}, {c.action_dim}], got "
                             f"{x.shape}")  # fmt: skip
        cond = self.noise_embed(c_noise).astype(dt) + obs.astype(dt)  # [B or 1, D]
        cond = self.cond_mlp2(jax.nn.silu(self.cond_mlp1(cond)))
        cond = jnp.broadcast_to(cond, (b, cond.shape[-1]))
        h = self.conv_in(x.astype(dt))  # [B, T, W0]
        skips = []
        for i, blocks in enumerate(self.down):
            for block in blocks:
                h = block(h, cond)
            if i < len(self.downsamples):  # the lowest level's output goes on, not across
                skips.append(h)
                h = self.downsamples[i](h)
        for block in self.mid:
            h = block(h, cond)
        for upsample, blocks in zip(self.upsamples, self.up, strict=True):
            h = upsample(jnp.repeat(h, 2, axis=1))  # nearest ×2, then a conv
            h = jnp.concatenate([h, skips.pop()], axis=-1)
            for block in blocks:
                h = block(h, cond)
        return self.conv_out(jax.nn.silu(self.norm_out(h))).astype(jnp.float32)


# --------------------------------------------------------------------------- the policy


def obs_pusher(state: WorldModelState, who: str) -> jax.Array:
    """``state.pusher`` (a :class:`~wpjax.baselines.rollout.PolicyObs`'s) for a policy ``who``
    with ``pusher_obs``; a ValueError saying why when the state has none (a world-model state:
    such a policy cannot serve as a prior)."""
    pusher = getattr(state, "pusher", None)
    if pusher is None:
        raise ValueError(f"this {who} observes the pusher (pusher_obs) but the state has no "
                         f"pusher position: it needs the runner's PolicyObs "
                         f"(wpjax.baselines.rollout) and cannot sample from world-model states "
                         f"as a prior")  # fmt: skip
    return pusher


def batch_pusher(batch: Mapping[str, jax.Array], b: int, obs_horizon: int) -> jax.Array:
    """``batch["pusher"]`` as float32 ``[b, T_o, 2]`` for a policy with ``pusher_obs``; a
    ValueError naming the key or the shape otherwise."""
    if "pusher" not in batch:
        raise ValueError("pusher_obs: the batch needs 'pusher' [B, T_o, 2] (pusher centres at "
                         "the frames)")  # fmt: skip
    pusher = jnp.asarray(batch["pusher"], jnp.float32)
    if pusher.shape != (b, obs_horizon, 2):
        raise ValueError(f"batch['pusher'] must be [{b}, {obs_horizon}, 2], got {pusher.shape}")
    return pusher


@dataclasses.dataclass(frozen=True, eq=False)
class DiffusionPolicy(StaticModel):
    """Static half of the policy; pair it with ``params`` from :meth:`create` or :func:`load`.

    Attributes:
        config: sizes, EDM settings, action limit and augmentation.
        graphdef: NNX graph definition of the :class:`DPNet`.
        buffers: its fixed non-trainable arrays (Fourier frequencies, set by the config).
    """

    config: DPConfig

    @classmethod
    def create(cls, config: DPConfig, key: jax.Array) -> tuple[DiffusionPolicy, nnx.State]:
        """Initialise a network; returns ``(policy, params)``."""
        return cls.from_module(config, DPNet(config.net, rngs=nnx.Rngs(params=key)))

    @property
    def obs_horizon(self) -> int:
        return self.config.net.obs_horizon

    @property
    def action_horizon(self) -> int:
        return self.config.net.action_horizon

    @property
    def pred_horizon(self) -> int:
        return self.config.net.pred_horizon

    def _check_state(self, state: WorldModelState) -> None:
        c = self.config.net
        f = state.frames
        if f.ndim != 4 or f.dtype != jnp.uint8 or f.shape[0] < c.obs_horizon or (
                f.shape[-1] != c.frame_channels):  # fmt: skip
            raise ValueError(
                f"state.frames must be uint8 [>= {c.obs_horizon}, H, W, {c.frame_channels}] "
                f"(vmap for batches), got {f.dtype} {f.shape}"
            )

    def _state_pusher(self, state: WorldModelState) -> jax.Array | None:
        """The last ``T_o`` pusher centres of ``state`` with ``pusher_obs`` (None without)."""
        c = self.config.net
        pusher = obs_pusher(state, "Diffusion Policy") if c.pusher_obs else None
        return None if pusher is None else pusher[-c.obs_horizon :]

    def predict(self, params: nnx.State, state: WorldModelState, key: jax.Array,
                num: int) -> jax.Array:  # fmt: skip
        """``num`` whole predicted sequences ``[num, T_p, A]`` (m/s, within the limit); entry
        ``T_o − 1`` is the action after the state's last frame."""
        self._check_state(state)
        net, c = self.network(params), self.config
        frames = frames_to_float(state.frames[-c.net.obs_horizon :])
        pusher = self._state_pusher(state)
        obs = net.encode(frames[None], None if pusher is None else pusher[None])  # [1, D], once

        def net_fn(x_in, c_noise, obs):  # x_in [num, T_p, A], one σ for all
            return net(x_in, c_noise[None], obs)

        shape = (num, c.net.pred_horizon, c.net.action_dim)
        x = diffusion.sample(net_fn, key, shape, obs, c.edm)
        return jnp.clip(x * c.action_limit, -c.action_limit, c.action_limit)

    def sample(self, params: nnx.State, state: WorldModelState, key: jax.Array,
               num: int) -> jax.Array:  # fmt: skip
        """The action prior's interface: ``num`` chunks ``[num, T_a, A]`` of the actions to
        execute from the state's last frame on (m/s, each component within the limit).

        Args:
            params: network parameters.
            state: one history; its last ``T_o`` frames are used (``vmap`` for batches).
            key: PRNG key of the sampler's starting noise.
            num: number of chunks (static).
        """
        s = self.config.net.obs_horizon - 1
        return self.predict(params, state, key, num)[:, s : s + self.config.net.action_horizon]

    def act(self, params: nnx.State, obs: WorldModelState, key: jax.Array) -> jax.Array:
        """The closed-loop policy (:mod:`wpjax.baselines.rollout`): ``[T_a, A]`` actions."""
        return self.sample(params, obs, key, 1)[0]

    def example_loss(self, params: nnx.State, frames: jax.Array, actions: jax.Array,
                     key: jax.Array, pusher: jax.Array | None = None) -> jax.Array:  # fmt: skip
        """EDM loss of one window: frames uint8 ``[T_o, H, W, C]``, actions ``[T_p, A]`` (the
        sequence starting at the first frame's step) and, with ``pusher_obs``, the pusher
        centres ``[T_o, 2]`` at the frames."""
        net, c = self.network(params), self.config
        k_shift, k_loss = jax.random.split(key)
        x = random_shift(k_shift, frames_to_float(frames), c.shift_pixels)
        obs = net.encode(x[None], None if pusher is None else pusher[None])
        x0 = jnp.asarray(actions, jnp.float32) / c.action_limit  # [T_p, A]

        def net_fn(x_in, c_noise, obs):
            return net(x_in[None], c_noise[None], obs)[0]

        return diffusion.loss(net_fn, k_loss, x0, obs, c.edm)

    def loss(self, params: nnx.State, batch: Mapping[str, jax.Array], key: jax.Array) -> jax.Array:
        """Mean EDM loss of ``{"frames": uint8 [B, T_o, H, W, C], "actions": [B, T_p, A]}``
        (and ``"pusher": [B, T_o, 2]`` with ``pusher_obs``)."""
        frames = jnp.asarray(batch["frames"])
        actions = jnp.asarray(batch["actions"], jnp.float32)
        c = self.config.net
        if frames.ndim != 5 or frames.dtype != jnp.uint8 or frames.shape[1] != c.obs_horizon or (
                frames.shape[-1] != c.frame_channels):  # fmt: skip
            raise ValueError(f"batch['frames'] must be uint8 [B, {c.obs_horizon}, H, W, "
                             f"{c.frame_channels}], got {frames.dtype} {frames.shape}")  # fmt: skip
        if actions.shape != (frames.shape[0], c.pred_horizon, c.action_dim):
            raise ValueError(f"batch['actions'] must be [{frames.shape[0]}, {c.pred_horizon}, "
                             f"{c.action_dim}], got {actions.shape}")  # fmt: skip
        keys = jax.random.split(key, frames.shape[0])
        pusher = batch_pusher(batch, frames.shape[0], c.obs_horizon) if c.pusher_obs else None
        losses = jax.vmap(self.example_loss, in_axes=(None, 0, 0, 0, 0))(
            params, frames, actions, keys, pusher)
        return jnp.mean(losses)


# --------------------------------------------------------------------------- training helpers


class EmaState(NamedTuple):
    """Optimiser state of :func:`ema_tracker`: update count and the averaged parameters."""

    count: jax.Array
    ema: Any


def ema_tracker(decay: float) -> optax.GradientTransformation:
    """An optax transformation that leaves updates alone and tracks an exponential moving average
    of the *updated* parameters in its state; chain it last. The decay warms up as
    ``min(decay, (1 + n) / (10 + n))`` after ``n`` updates."""

    def init(params):
        # A copy: the average must not share buffers with the parameters (both are donated).
        return EmaState(count=jnp.zeros((), jnp.int32), ema=jax.tree.map(jnp.copy, params))

    def update(updates, state, params=None):
        if params is None:
            raise ValueError("ema_tracker needs the parameters (optimizer.update(g, s, params))")
        count = state.count + 1
        n = count.astype(jnp.float32)
        d = jnp.minimum(decay, (1.0 + n) / (10.0 + n))
        new = optax.apply_updates(params, updates)
        ema = jax.tree.map(lambda e, p: d * e + (1.0 - d) * p, state.ema, new)
        return updates, EmaState(count=count, ema=ema)

    return optax.GradientTransformation(init, update)


def padded_window_index(lengths: np.ndarray, episodes: np.ndarray, obs_horizon: int,
                        pred_horizon: int, action_horizon: int) -> np.ndarray:  # fmt: skip
    """Every training window of the chosen episodes, padded as Diffusion Policy's sampler is.

    A window starting at step ``t`` of an episode of ``L`` steps reads frames ``t … t + T_o − 1``
    and actions ``t … t + T_p − 1``, indices clamped to ``[0, L − 1]`` (the first frame and
    action repeat before the start, the last after the end); ``t`` runs from ``−(T_o − 1)`` to
    ``L − T_p + T_a − 1`` (pad before ``T_o − 1``, after ``T_a − 1``).

    Returns:
        int64 ``[M, 3]``: (episode's global first step, episode length, ``t``).

    Raises:
        ValueError: no window (every episode shorter than ``T_p − T_a − T_o + 2`` steps).
    """
    lengths = np.asarray(lengths, np.int64)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    rows = []
    for e in np.asarray(episodes, np.int64):
        ts = np.arange(-(obs_horizon - 1), lengths[e] - pred_horizon + action_horizon)
        rows.append(np.stack([np.full_like(ts, starts[e]), np.full_like(ts, lengths[e]), ts], -1))
    table = np.concatenate(rows) if rows else np.zeros((0, 3), np.int64)
    if not len(table):
        need = pred_horizon - action_horizon - obs_horizon + 2
        raise ValueError(f"no window: every selected episode is shorter than {need} steps")
    return table


def sample_padded_windows(
    ds: Any, table: np.ndarray, rng: np.random.Generator, batch: int, obs_horizon: int,
    pred_horizon: int, pusher: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Gather ``batch`` windows drawn uniformly from ``table`` (:func:`padded_window_index`):
    ``{"frames": uint8 [B, T_o, H, W, C], "actions": float32 [B, T_p, A]}``, and with
    ``pusher`` (``[N, 2]`` per dataset step, :func:`dataset_pusher`) ``"pusher": float32
    [B, T_o, 2]`` at the frames (clamped alike)."""
    rows = table[rng.integers(0, len(table), size=batch)]  # [B, 3]
    first, length, t = rows[:, :1], rows[:, 1:2], rows[:, 2:]

    def gather(name: str, n: int) -> np.ndarray:
        index = first + np.clip(t + np.arange(n), 0, length - 1)  # [B, n]
        unique, inverse = np.unique(index, return_inverse=True)
        return np.take(ds[name], unique, axis=0)[inverse.reshape(index.shape)]

    out = {"frames": gather("frames", obs_horizon),
           "actions": gather("actions", pred_horizon).astype(np.float32)}  # fmt: skip
    if pusher is not None:
        out["pusher"] = pusher[first + np.clip(t + np.arange(obs_horizon), 0, length - 1)]
    return out


def dataset_pusher(ds: Any) -> np.ndarray:
    """The pusher centre ``[N, 2]`` (float32, m) at every step of a dataset with ``qpos``,
    through its scene's :meth:`~wpjax.sim.Scene.pusher` (frame ``t`` is rendered from
    ``qpos_t``, so entry ``t`` is the pusher in frame ``t``).

    Raises:
        ValueError: the dataset has no ``qpos`` field or names no known scene.
    """
    from wpjax.sim import SimState, make_scene

    meta = ds.meta.get("metadata", {})
    if not ds.has("qpos") or "scene" not in meta:
        raise ValueError(f"{ds.path}: pusher_obs needs the simulator states (field 'qpos' and "
                         f"the metadata's 'scene'), which this dataset lacks")  # fmt: skip
    scene = make_scene(meta["scene"])
    qpos = jnp.asarray(ds["qpos"])
    pusher = jax.jit(jax.vmap(scene.pusher))(SimState(qpos=qpos, qvel=jnp.zeros_like(qpos)))
    return np.asarray(pusher, np.float32)


# --------------------------------------------------------------------------- loading


def load(path: str | os.PathLike) -> tuple[DiffusionPolicy, nnx.State, dict]:
    """``(policy, params, info)`` from an inference checkpoint of ``train/diffusion_policy.py``
    (``<run>/params``, or the run directory itself); ``info`` is its ``config.json``."""
    from wpjax import config as config_lib

    path = Path(path)
    if (path / PARAMS_DIR / "config.json").is_file():  # a run directory
        path = path / PARAMS_DIR
    info = read_params_config(path)
    cfg = config_lib.from_dict(DPConfig, info["diffusion_policy"])
    # Unsafe RBG: initialising only to get the structure (threefry compiles slowly on the CPU).
    dp, like = DiffusionPolicy.create(cfg, jax.random.key(0, impl="unsafe_rbg"))
    return dp, load_params(path, like), info


def load_policy(path: str | os.PathLike):
    """The closed-loop policy of a trained run (the contract of :mod:`wpjax.baselines.rollout`)."""
    if path is None:
        raise ValueError("diffusion_policy needs a checkpoint: --policy diffusion_policy=<run>")
    dp, params, info = load(path)
    return as_policy(dp, params, int(info["resolution"]),
                     {"checkpoint": portable_path(path), "step": info.get("step")})  # fmt: skip


def as_policy(dp: DiffusionPolicy, params: Any, resolution: int, info: dict | None = None):
    """``dp`` with ``params`` as a closed-loop policy (:mod:`wpjax.baselines.rollout`)."""
    from wpjax.baselines.rollout import Policy

    c = dp.config.net
    info = {**(info or {}), "denoiser_calls": diffusion.num_network_calls(dp.config.edm),
            "pusher_obs": c.pusher_obs}  # fmt: skip
    return Policy("diffusion_policy", dp.act, params, history=c.obs_horizon,
                  exec_steps=c.action_horizon, resolution=resolution, info=info)  # fmt: skip


__all__ = [
    "DP_EDM",
    "ClosedLoopValConfig",
    "DPConfig",
    "DPDataConfig",
    "DPNet",
    "DPNetConfig",
    "DPTrainConfig",
    "DiffusionPolicy",
    "EmaState",
    "ImageEncoder",
    "as_policy",
    "batch_pusher",
    "dataset_pusher",
    "ema_tracker",
    "load",
    "load_policy",
    "obs_pusher",
    "padded_window_index",
    "sample_padded_windows",
    "scaled_pusher",
]
