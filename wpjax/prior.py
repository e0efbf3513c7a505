"""The play action prior: a diffusion policy over action chunks, conditioned on the image history.

``sample(params, state, key, num) -> actions [num, T_chunk, A]`` (DESIGN §3) draws ``num``
chunks of ``T_chunk`` planar pusher velocities (m/s, each component within ``±action_limit``)
that continue the play seen in a :class:`~wpjax.world_model.WorldModelState`. It is the
``prior_fn`` of the planners: pure, jittable, ``vmap``-able over states (``num`` is static).

Conventions (one example; ``vmap`` for batches):

- The prior looks at the state's last ``history`` frames and at the ``action_history`` actions
  that led to its last ``action_history`` frames (never at ``state.actions[0]``, which
  :func:`~wpjax.world_model.init_state` may fill with zeros). A state therefore needs
  ``context = max(history, action_history + 1)`` frames; a world-model state (h = 4) has them.
- A chunk starts with the action taken after the state's last frame. From a dataset window
  starting at ``s`` (``frames[t]`` is observed before ``actions[t]``), context frames are
  ``s .. s + context − 1`` and the chunk is ``actions[s + context − 1 :][:T_chunk]``.
- Actions are diffused in units of ``action_limit`` (so in [−1, 1], the EDM clamp range, which
  is how samples respect the limit); frames are scaled to [−1, 1].

Network (:class:`PriorNet`): one observation vector per state, computed *once* per ``sample``
call whatever ``num``, the sum of (a) a conv encoder of the channel-stacked history (CoordConv
input, stride-2 levels with group norm, the last map pooled to a small grid and flattened, so
it keeps *where* things are), (b) colour-key moments read off each frame (area, centroid and
second moments of the pusher's and the T's pixels: the end-effector position and the object's
pose, precisely and without learning) and (c) a linear embedding of the past actions. The
denoiser is a 1-D temporal conv net over the chunk whose res blocks are driven by adaptive
group norm (FiLM) from ``MLP(fourier(c_noise) + obs)``. Training adds an auxiliary regression
of the chunk from the observation (weight ``aux_weight``): without it and without (b), the
encoder of a freshly initialised prior collapsed to a constant in the first thousand steps
(the denoiser suppressed its random features and then ignored the frames). EDM comes from
:mod:`wpjax.diffusion`; the default sampler is Heun with 5 steps (9 network calls) from
σ_max·N(0, I), with no offset noise (it would shrink a chunk's mean velocity).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping

import jax
import jax.numpy as jnp
from flax import nnx

from wpjax import diffusion
from wpjax.checkpoint import load_params, read_params_config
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

PRIOR_EDM = EDMConfig(p_mean=-1.2, p_std=1.2, offset_noise=0.0, sigma_min=0.05, sigma_max=2.0,
                      rho=3.0, num_steps=5, sampler="heun", init_noise="sigma_max")  # fmt: skip
"""EDM settings of the prior: EDM's training noise; Heun, 5 steps (9 calls) from σ_max·N(0, I)
on a short schedule (σ 2 → 0.05, ρ 3), which matched a 40-step sampler's speed and smoothness
(σ_max 5, ρ 7 left 20% excess speed at 5 steps)."""


@dataclasses.dataclass(frozen=True)
class PriorNetConfig:
    """Sizes of :class:`PriorNet`.

    Attributes:
        frame_channels: channels C of one frame (``3 × n_views``).
        action_dim: size A of one action.
        history: frames conditioned on (the state's last ones).
        action_history: past actions conditioned on (0: none).
        chunk: T_chunk, actions per sampled chunk.
        encoder_channels: width of each stride-2 encoder level.
        colour_keys: RGB triples in [0, 1], flattened: for each, per history frame, the area,
            centroid and second moments of the pixels of that colour (first view) join the
            observation, which reads the pusher's position (and an object's pose) off the
            frame precisely. Default: the pusher's and the T's colours (``wpjax.sim.scenes``);
            ``()`` turns it off.
        colour_tol: RGB distance at which a pixel stops counting as a key's colour.
        pool: the encoder's last feature map is average-pooled to ``pool × pool`` cells and
            flattened (its size must be a multiple of ``pool``: frames of
            ``pool · 2^levels`` pixels or a multiple of it).
        width: channels of the temporal denoiser.
        blocks: temporal res blocks.
        kernel: temporal kernel size.
        cond_dim: width of the condition vector (even).
        fourier_seed: seed of the fixed Fourier-feature frequencies.
        dtype: compute dtype, ``"float32"`` or ``"bfloat16"`` (parameters stay float32).
    """

    frame_channels: int = 3
    action_dim: int = 2
    history: int = 2
    action_history: int = 1
    chunk: int = 8
    encoder_channels: tuple[int, ...] = (32, 64, 128, 128)
    pool: int = 4
    colour_keys: tuple[float, ...] = (0.20, 0.42, 0.92, 0.88, 0.32, 0.22)
    colour_tol: float = 0.25
    width: int = 256
    blocks: int = 3
    kernel: int = 5
    cond_dim: int = 256
    fourier_seed: int = 0
    dtype: str = "float32"

    def __post_init__(self) -> None:
        object.__setattr__(self, "encoder_channels", tuple(self.encoder_channels))
        object.__setattr__(self, "colour_keys", tuple(self.colour_keys))
        if len(self.colour_keys) % 3 or self.colour_tol <= 0:
            raise ValueError("PriorNetConfig.colour_keys must be RGB triples and colour_tol > 0")
        for name in ("frame_channels", "action_dim", "history", "chunk", "width", "blocks",
                     "kernel", "cond_dim", "pool"):  # fmt: skip
            if getattr(self, name) < 1:
                raise ValueError(f"PriorNetConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.action_history < 0:
            raise ValueError(f"PriorNetConfig.action_history must be >= 0: {self.action_history}")
        if not self.encoder_channels or min(self.encoder_channels) < 1:
            raise ValueError(f"PriorNetConfig.encoder_channels: {self.encoder_channels}")
        if self.cond_dim % 2:
            raise ValueError(f"PriorNetConfig.cond_dim must be even, got {self.cond_dim}")
        if self.dtype not in ("float32", "bfloat16"):
            raise ValueError(f"PriorNetConfig.dtype must be float32 or bfloat16: {self.dtype}")

    @property
    def context(self) -> int:
        """Frames a state must hold: ``max(history, action_history + 1)``."""
        return max(self.history, self.action_history + 1)


@dataclasses.dataclass(frozen=True)
class PriorConfig:
    """The network, the EDM settings, the scene's action limit (m/s), the weight of the
    auxiliary loss (MSE of a linear prediction of the chunk, in units of the limit, from the
    observation vector; 0 disables it) and the training augmentation ``shift_pixels``: the
    context frames of each training window are shifted by one random offset of up to that many
    pixels per axis (edge padding, :func:`wpjax.nn.random_shift`, Diffusion Policy's random
    crop); 0: none. Sampling never shifts."""

    net: PriorNetConfig = PriorNetConfig()
    edm: EDMConfig = PRIOR_EDM
    action_limit: float = 0.2
    aux_weight: float = 1.0
    shift_pixels: int = 0

    def __post_init__(self) -> None:
        if self.action_limit <= 0 or self.aux_weight < 0 or self.shift_pixels < 0:
            raise ValueError("PriorConfig needs action_limit > 0, aux_weight >= 0 and "
                             f"shift_pixels >= 0, got {self.action_limit}, {self.aux_weight}, "
                             f"{self.shift_pixels}")  # fmt: skip


@dataclasses.dataclass(frozen=True)
class PriorDataConfig:
    """How ``train/prior.py`` reads its play dataset.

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
class PriorTrainConfig:
    """Everything ``train/prior.py`` needs besides the dataset and output paths."""

    model: PriorConfig = PriorConfig()
    data: PriorDataConfig = PriorDataConfig()
    optim: OptimConfig = OptimConfig()
    train: LoopConfig = LoopConfig()


def _colour_moments(frames: jax.Array, c: PriorNetConfig) -> jax.Array:
    """``[B, n, K, 6]``: per frame ``[B, n, H, W, C]`` in [−1, 1] and colour key, 4·sqrt(area
    fraction), centroid (x, y in [−1, 1], right and up) and 20 × (var x, var y, cov xy)."""
    h, w = frames.shape[2:4]
    rgb = (frames[..., :3].astype(jnp.float32) + 1.0) / 2.0  # first view, [0, 1]
    keys = jnp.asarray(c.colour_keys, jnp.float32).reshape(-1, 3)  # [K, 3]
    dist = jnp.linalg.norm(rgb[..., None, :] - keys, axis=-1)  # [B, n, H, W, K]
    m = jnp.clip(1.0 - dist / c.colour_tol, 0.0, 1.0)
    ys, xs = jnp.meshgrid(jnp.linspace(1, -1, h), jnp.linspace(-1, 1, w), indexing="ij")
    xs, ys = xs[..., None], ys[..., None]  # [H, W, 1]
    mass = m.sum((2, 3))  # [B, n, K]
    safe = jnp.maximum(mass, 1e-3)

    def mean(f):
        return (m * f).sum((2, 3)) / safe

    cx, cy = mean(xs), mean(ys)
    dx, dy = xs - cx[:, :, None, None], ys - cy[:, :, None, None]  # [B, n, H, W, K]
    area = 4.0 * jnp.sqrt(mass / (h * w))
    return jnp.stack([area, cx, cy, 20 * mean(dx * dx), 20 * mean(dy * dy), 20 * mean(dx * dy)], -1)


class _TemporalBlock(nnx.Module):
    """``AdaGN → SiLU → conv → AdaGN → SiLU → conv (zero-init)`` + the input, on ``[B, T, W]``."""

    def __init__(self, width: int, cond_dim: int, kernel: int, *, dtype, rngs: nnx.Rngs):
        kw = {"dtype": dtype, "rngs": rngs}
        self.norm1 = AdaGroupNorm(width, cond_dim, **kw)
        self.conv1 = nnx.Conv(width, width, (kernel,), padding="SAME", **kw)
        self.norm2 = AdaGroupNorm(width, cond_dim, **kw)
        self.conv2 = nnx.Conv(width, width, (kernel,), padding="SAME",
                              kernel_init=nnx.initializers.zeros_init(), **kw)  # fmt: skip

    def __call__(self, x: jax.Array, cond: jax.Array) -> jax.Array:
        h = self.conv1(jax.nn.silu(self.norm1(x, cond)))
        return x + self.conv2(jax.nn.silu(self.norm2(h, cond)))


class PriorNet(nnx.Module):
    """Image encoder + temporal denoiser F (see the module docstring)."""

    def __init__(self, config: PriorNetConfig, *, rngs: nnx.Rngs):
        self.config = c = config
        dt = jnp.dtype(c.dtype)
        kw = {"dtype": dt, "rngs": rngs}
        convs, norms, ch = [], [], c.history * c.frame_channels + 2  # + (x, y) coordinates
        for width in c.encoder_channels:
            convs += [conv3x3(ch, width, stride=2, **kw), conv3x3(width, width, **kw)]
            norms += [GroupNorm(width, **kw), GroupNorm(width, **kw)]
            ch = width
        self.convs, self.norms = nnx.List(convs), nnx.List(norms)
        self.obs_out = nnx.Linear(c.pool * c.pool * ch, c.cond_dim, **kw)
        self.aux_head = nnx.Linear(c.cond_dim, c.chunk * c.action_dim, **kw)
        n_keys = len(c.colour_keys) // 3
        self.colour_embed = (
            nnx.Linear(c.history * n_keys * 6, c.cond_dim, **kw) if n_keys else None
        )  # fmt: skip
        self.action_embed = (
            nnx.Linear(c.action_history * c.action_dim, c.cond_dim, **kw)
            if c.action_history else None
        )  # fmt: skip
        self.noise_embed = FourierFeatures(c.cond_dim, seed=c.fourier_seed)
        self.cond_mlp1 = nnx.Linear(c.cond_dim, c.cond_dim, **kw)
        self.cond_mlp2 = nnx.Linear(c.cond_dim, c.cond_dim, **kw)
        self.conv_in = nnx.Conv(c.action_dim, c.width, (c.kernel,), padding="SAME", **kw)
        self.pos = nnx.Param(0.02 * jax.random.normal(rngs.params(), (c.chunk, c.width)))
        self.blocks = nnx.List(
            [_TemporalBlock(c.width, c.cond_dim, c.kernel, **kw) for _ in range(c.blocks)]
        )
        self.norm_out = GroupNorm(c.width, **kw)
        self.conv_out = nnx.Conv(c.width, c.action_dim, (1,),
                                 kernel_init=nnx.initializers.zeros_init(), **kw)  # fmt: skip

    def encode(self, frames: jax.Array, past_actions: jax.Array) -> jax.Array:
        """Observation vector ``[B, D]`` of frames in [−1, 1] ``[B, history, H, W, C]`` and past
        actions in units of the action limit ``[B, action_history, A]``."""
        c, dt = self.config, jnp.dtype(self.config.dtype)
        b, n, h, w, ch = frames.shape
        if (n, ch) != (c.history, c.frame_channels):
            raise ValueError(f"frames must be [B, {c.history}, H, W, {c.frame_channels}], got "
                             f"{frames.shape}")  # fmt: skip
        x = jnp.moveaxis(frames, 1, 3).reshape(b, h, w, n * ch)  # [B, H, W, h·C], oldest first
        ys, xs = jnp.meshgrid(jnp.linspace(-1, 1, h), jnp.linspace(-1, 1, w), indexing="ij")
        coords = jnp.broadcast_to(jnp.stack([xs, ys], -1), (b, h, w, 2))
        x = jnp.concatenate([x, coords], -1).astype(dt)
        for conv, norm in zip(self.convs, self.norms, strict=True):
            x = jax.nn.silu(norm(conv(x)))  # [B, h', w', C']
        b, h, w, ch = x.shape
        p = c.pool
        if h % p or w % p:
            raise ValueError(f"the encoder's {h}x{w} feature map cannot be pooled to {p}x{p}: use "
                             f"frames whose size is a multiple of {p}·2^{len(c.encoder_channels)} "
                             "or change model.net.pool / encoder_channels")  # fmt: skip
        x = x.reshape(b, p, h // p, p, w // p, ch).mean((2, 4))  # [B, p, p, C']: where things are
        obs = self.obs_out(x.reshape(b, p * p * ch))
        if self.colour_embed is not None:
            obs = obs + self.colour_embed(_colour_moments(frames, c).reshape(b, -1).astype(dt))
        if self.action_embed is not None:
            obs = obs + self.action_embed(past_actions.reshape(b, -1).astype(dt))
        return obs  # [B, D]

    def __call__(self, x: jax.Array, c_noise: jax.Array, obs: jax.Array) -> jax.Array:
        """Raw output F ``[B, T, A]`` (float32) of noisy chunks ``x`` ``[B, T, A]`` (scaled by
        c_in), ``c_noise`` ``[B]`` or ``[1]`` and ``obs`` ``[B, D]`` or ``[1, D]`` (shared)."""
        c, dt = self.config, jnp.dtype(self.config.dtype)
        b = x.shape[0]
        if x.shape[1:] != (c.chunk, c.action_dim):
            raise ValueError(f"chunks must be [B, {c.chunk}, {c.action_dim}], got {x.shape}")
        cond = self.noise_embed(c_noise).astype(dt) + obs.astype(dt)  # [B or 1, D]
        cond = self.cond_mlp2(jax.nn.silu(self.cond_mlp1(cond)))
        cond = jnp.broadcast_to(cond, (b, cond.shape[-1]))
        h = self.conv_in(x.astype(dt)) + self.pos[...].astype(dt)  # [B, T, W]
        for block in self.blocks:
            h = block(h, cond)
        return self.conv_out(jax.nn.silu(self.norm_out(h))).astype(jnp.float32)


@dataclasses.dataclass(frozen=True, eq=False)
class ActionPrior(StaticModel):
    """Static half of the prior; pair it with ``params`` from :meth:`create` or :func:`load`.

    Attributes:
        config: sizes, EDM settings and the action limit.
        graphdef: NNX graph definition of the :class:`PriorNet`.
        buffers: its fixed non-trainable arrays (Fourier frequencies, set by the config).
    """

    config: PriorConfig

    @classmethod
    def create(cls, config: PriorConfig, key: jax.Array) -> tuple[ActionPrior, nnx.State]:
        """Initialise a network; returns ``(prior, params)``."""
        return cls.from_module(config, PriorNet(config.net, rngs=nnx.Rngs(params=key)))

    @property
    def chunk(self) -> int:
        """T_chunk."""
        return self.config.net.chunk

    @property
    def context(self) -> int:
        """Frames a state (or a training window's context) must hold."""
        return self.config.net.context

    def _observe(self, net: PriorNet, frames: jax.Array, actions: jax.Array) -> jax.Array:
        """Observation ``[1, D]`` from context frames uint8 ``[n, H, W, C]`` and the actions
        ``[n, A]`` that led to them (``n >= context``; only the last ones are used)."""
        c = self.config.net
        past = actions[actions.shape[0] - c.action_history :] / self.config.action_limit
        return net.encode(frames_to_float(frames[-c.history :])[None], past[None])

    def _check_state(self, state: WorldModelState) -> None:
        c = self.config.net
        f, a = state.frames, state.actions
        if f.ndim != 4 or f.dtype != jnp.uint8 or f.shape[0] < c.context or (
                f.shape[-1] != c.frame_channels):  # fmt: skip
            raise ValueError(
                f"state.frames must be uint8 [>= {c.context}, H, W, {c.frame_channels}] (vmap for "
                f"batches), got {f.dtype} {f.shape}"
            )
        if a.shape != (f.shape[0], c.action_dim):
            raise ValueError(f"state.actions must be [{f.shape[0]}, {c.action_dim}], got {a.shape}")

    def sample(
        self, params: nnx.State, state: WorldModelState, key: jax.Array, num: int
    ) -> jax.Array:
        """Draw ``num`` action chunks that continue the play seen in ``state``.

        Args:
            params: network parameters.
            state: one history (frames ``[h, H, W, C]``, actions ``[h, A]``; ``h >= context``).
            key: PRNG key of the sampler's starting noise.
            num: number of chunks (static).

        Returns:
            float32 ``[num, T_chunk, A]`` in m/s, each component within ``±action_limit``.
        """
        self._check_state(state)
        net, c = self.network(params), self.config
        obs = self._observe(net, state.frames, state.actions)  # [1, D], once for all chunks

        def net_fn(x_in, c_noise, obs):  # x_in [num, T, A], c_noise [] (one σ for all)
            return net(x_in, c_noise[None], obs)

        x = diffusion.sample(net_fn, key, (num, c.net.chunk, c.net.action_dim), obs, c.edm)
        return jnp.clip(x * c.action_limit, -c.action_limit, c.action_limit)

    def example_loss(
        self, params: nnx.State, frames: jax.Array, actions: jax.Array, key: jax.Array
    ) -> jax.Array:
        """EDM loss (plus ``aux_weight`` × the auxiliary MSE) of one window: frames uint8
        ``[>= context, H, W, C]`` (the first ``context`` are the context), actions
        ``[>= context − 1 + T_chunk, A]``."""
        net, c, n = self.network(params), self.config, self.context
        frames = frames[:n]
        if c.shift_pixels:  # (no extra split without it: unshifted runs keep their noise)
            key, k_shift = jax.random.split(key)
            frames = random_shift(k_shift, frames, c.shift_pixels)
        # In the state's convention (prev[i] led to frames[i]); the leading zero is never used.
        prev = jnp.concatenate([jnp.zeros_like(actions[:1]), actions[: n - 1]])  # [n, A]
        obs = self._observe(net, frames, prev)
        x0 = actions[n - 1 : n - 1 + c.net.chunk] / c.action_limit  # [T, A]

        def net_fn(x_in, c_noise, obs):
            return net(x_in[None], c_noise[None], obs)[0]

        loss = diffusion.loss(net_fn, key, x0, obs, c.edm)
        if c.aux_weight:
            mean = net.aux_head(obs).reshape(x0.shape).astype(jnp.float32)
            loss = loss + c.aux_weight * jnp.mean((mean - x0) ** 2)
        return loss

    def loss(self, params: nnx.State, batch: Mapping[str, jax.Array], key: jax.Array) -> jax.Array:
        """Mean EDM loss of a batch of windows.

        Args:
            params: network parameters.
            batch: ``{"frames": uint8 [B, >= context, H, W, C], "actions": [B, >= context − 1
                + T_chunk, A]}`` (windows of :func:`wpjax.data.sample_windows`).
            key: PRNG key (split per example into σ and noise).

        Returns:
            The scalar loss (MSE of F against the EDM target).
        """
        frames = jnp.asarray(batch["frames"])
        actions = jnp.asarray(batch["actions"], jnp.float32)
        c, n = self.config.net, self.context
        if frames.ndim != 5 or frames.dtype != jnp.uint8 or frames.shape[1] < n or (
                frames.shape[-1] != c.frame_channels):  # fmt: skip
            raise ValueError(f"batch['frames'] must be uint8 [B, >= {n}, H, W, "
                             f"{c.frame_channels}], got {frames.dtype} {frames.shape}")
        need = n - 1 + c.chunk
        if actions.shape[0] != frames.shape[0] or actions.shape[1] < need or (
                actions.shape[2:] != (c.action_dim,)):  # fmt: skip
            raise ValueError(f"batch['actions'] must be [{frames.shape[0]}, >= {need}, "
                             f"{c.action_dim}], got {actions.shape}")
        keys = jax.random.split(key, frames.shape[0])
        losses = jax.vmap(self.example_loss, in_axes=(None, 0, 0, 0))(params, frames, actions,
                                                                       keys)  # fmt: skip
        return jnp.mean(losses)


def load(path: str | os.PathLike) -> tuple[ActionPrior, nnx.State]:
    """``(prior, params)`` from an inference checkpoint written by ``train/prior.py``
    (``<run>/params``: its ``config.json`` holds the :class:`PriorConfig` under ``"prior"``)."""
    info = read_params_config(path)
    prior, like = from_config(info["prior"])
    return prior, load_params(path, like)


def from_config(prior: dict) -> tuple[ActionPrior, nnx.State]:
    """``(prior, initial params)`` of a :class:`PriorConfig` dict: a checkpoint's ``"prior"``,
    or the ``"model"`` of the ``config.json`` a training run writes when it starts (the
    structure, shapes and dtypes to load or to compile against, as
    :func:`wpjax.world_model.from_config`)."""
    from wpjax import config as config_lib

    cfg = config_lib.from_dict(PriorConfig, prior)
    # Unsafe RBG: initialising only to get the structure (threefry compiles slowly on the CPU).
    return ActionPrior.create(cfg, jax.random.key(0, impl="unsafe_rbg"))
