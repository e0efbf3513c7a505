r"""Image encoders for the latent-distance reward, and the in-project encoder trained on play data.

**The interface.** An encoder is a pure function and its parameters,
``encode(params, images [B, H, W, C]) -> embeddings [B, D]``, with images uint8 in [0, 255] or
float in [0, 1] (the float path is differentiable). :func:`wpjax.rewards.dinov2.encoder`,
:func:`conv_encoder`, :func:`load_encoder` and :func:`pixel_encoder` all return such an
``(encode, params)`` pair; :mod:`wpjax.rewards.latent` takes any of them.

**The in-project encoder** (:class:`ConvEncoderNet`, NHWC): pixels to [-1, 1] plus two
CoordConv channels (the normalised column and row of each pixel) → a ``patch × patch``
stride-``patch`` conv → per level a stride-2 3x3 conv (from level 1) and residual blocks
(GroupNorm → SiLU → conv, twice, the second conv zero-initialised) → a 1x1 conv to
``head_channels`` → *flatten* (no pooling: where the object is must survive) → MLP → ``D``.

**Its objective** (:func:`pair_loss`), chosen because published DINOv2 weights are not available
offline and because a planner needs distances that *rank* states by how far they are from the
goal, over the whole range from "anywhere on the board" to "almost there":

- ``"reconstruction"`` (the default, self-supervised: no labels, so it trains on any play
  dataset, an imported one included): a denoising auto-encoder. The embedding of a (noisy,
  half the time object-masked) frame goes through one affine map
  (:func:`reconstruction_decoder`) to the clean frame downsampled to ``recon_resolution``
  (16 px), with a squared error. A linear decoder makes the embedding a
  linear code of the blurred image, so distances between embeddings follow distances between
  blurred images, which fall steadily as an object approaches its goal pose over the whole
  board (the ``pixels16`` baseline of ``eval/latent_reward.py`` ranks such approaches at
  Spearman ≈ 1, and so does a 16-component PCA of 16-px play frames); the encoder's
  nonlinearity and the noise make it a learned, compact (64-d) and differentiable version of
  that. The decoder is dropped after training. At 64 px on push-T, 35 CPU minutes (4,158 steps
  at batch 32) gave a median Spearman of 0.9998 with the pose distance on the interpolated
  approaches of ``eval/latent_reward.py``, where ``time_contrastive`` with the same budget
  gave 0.74, below the untrained network's 0.91.
- ``"time_contrastive"`` (self-supervised): InfoNCE between frames a few steps apart in the
  same episode against the rest of the batch (cosine similarity over
  ``temperature``). It needs no labels, so it trains on any play dataset, an imported one with
  no simulator state included (issue 10). It also learns the pusher, which moves far more than
  the objects in play data; the masked variant of the reward removes it. On a 32-px CPU check
  (1000 steps) it ranked interpolated approaches to the goal with median Spearman 0.93–0.98,
  77–85% of steps decreasing.
- ``"state_distance"`` (supervised by privileged simulator poses, for comparison): on pairs of
  play frames, the embedding distance ``‖f(a) − f(b)‖`` regresses the state distance
  ``sqrt(mean_bodies((‖Δxy‖/pos_unit)² + (Δyaw/yaw_unit)²) + (w·‖Δpusher‖/pos_unit)²)``
  (yaw differences wrapped to each body's symmetry period) with a squared error on
  ``log(1 + ·)``: absolute near the goal, relative far from it. Pairs are half near (same
  episode, up to ``max_offset`` steps apart) and half far (any two frames). The labels are the
  poses that :mod:`wpjax.data.generate` records; a real robot's play data has none, which is
  why this is not the default. Distance then tracks object pose by construction (same CPU
  check: median Spearman ≈1.00, 97% of steps decreasing): an upper bound for what an encoder
  can give the reward, not a self-supervised result.

Augmentation: with probability ``mask_prob`` both frames of a pair are object-masked with the
colour segmenter (so the encoder knows the masked images the reward may feed it), and Gaussian
pixel noise of std ``noise_std`` is added (generated frames are not pixel-exact).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import nnx

from wpjax import config as config_lib
from wpjax.checkpoint import load_params, read_params_config
from wpjax.nn import GroupNorm, conv3x3
from wpjax.rewards.latent import colour_segmenter, images_to_float, l2_distance, mask_frames
from wpjax.train_loop import LoopConfig, OptimConfig

EncodeFn = Callable[[Any, jax.Array], jax.Array]
"""``encode(params, images [B, H, W, C]) -> [B, D]`` (images uint8, or float in [0, 1])."""

OBJECTIVES = ("reconstruction", "state_distance", "time_contrastive")


@dataclasses.dataclass(frozen=True)
class EncoderConfig:
    """Sizes of :class:`ConvEncoderNet`.

    Attributes:
        resolution: image height and width.
        in_channels: image channels (3 per view).
        patch: side of the first (patchifying) conv's kernel and stride.
        channels: width of each level; level ``i`` runs at ``resolution / (patch · 2^i)``.
        blocks: residual blocks per level.
        head_channels: channels of the last feature map, which is flattened.
        hidden: width of the MLP's hidden layer.
        embed_dim: embedding size D.
    """

    resolution: int = 64
    in_channels: int = 3
    patch: int = 2
    channels: tuple[int, ...] = (32, 64, 128, 128)
    blocks: tuple[int, ...] = (1, 1, 1, 1)
    head_channels: int = 16
    hidden: int = 256
    embed_dim: int = 64

    def __post_init__(self) -> None:
        if not self.channels or len(self.blocks) != len(self.channels):
            raise ValueError(f"EncoderConfig.blocks {self.blocks} needs one entry per level of "
                             f"channels {self.channels}")
        if self.patch < 1 or self.resolution % self.feature_stride:
            raise ValueError(f"EncoderConfig.resolution {self.resolution} must be divisible by "
                             f"patch · 2^(levels − 1) = {self.feature_stride}")
        for name in ("in_channels", "head_channels", "hidden", "embed_dim"):
            if getattr(self, name) < 1:
                raise ValueError(f"EncoderConfig.{name} must be >= 1, got {getattr(self, name)}")

    @property
    def feature_stride(self) -> int:
        """Image pixels per pixel of the last feature map."""
        return self.patch * 2 ** (len(self.channels) - 1)


@dataclasses.dataclass(frozen=True)
class ObjectiveConfig:
    """The training objective (module docstring).

    Attributes:
        kind: ``"reconstruction"``, ``"state_distance"`` or ``"time_contrastive"``.
        pos_unit: metres per unit of state distance.
        yaw_unit: radians per unit of state distance.
        pusher_weight: weight ``w`` of the pusher's displacement (0: ignore the pusher).
        temperature: InfoNCE temperature (``time_contrastive``).
        mask_prob: probability that a pair is object-masked.
        noise_std: std of the pixel noise (images in [0, 1]).
        recon_resolution: side of the low-resolution image ``reconstruction`` decodes.
        turns: *turned frames* term (0: off, else >= 2), for any ``kind``: each pair brings
            ``turns`` frames with the T turned by yaw offsets δ (the first 0), and a
            Bradley–Terry loss on ``−log(d + turn_eps) / turn_temperature``, with ``d`` the
            embedding distance of each to the pair's first frame (the goal), prefers the
            smaller ``|δ|``. All these frames are object-masked (when the scene has colours)
            and noised, as the masked latent reward sees them (push-T datasets with ``qpos``;
            ``train/encoder.py`` renders them).
        turn_weight: weight of that term.
        turn_at: which T is turned: ``"goal"`` (the goal frame's, in place) or ``"any"`` (the
            pair's second frame's, first given the goal's yaw, so that the goal's yaw is
            preferred wherever the T is).
        turn_temperature: scale of the log distances in that term (0.1: distances 10% apart
            score a logit of 1).
        turn_eps: added to the distances before the log.
    """

    kind: str = "reconstruction"
    pos_unit: float = 0.05
    yaw_unit: float = 0.5
    pusher_weight: float = 0.25
    temperature: float = 0.1
    mask_prob: float = 0.5
    noise_std: float = 0.02
    recon_resolution: int = 16
    turns: int = 0
    turn_weight: float = 1.0
    turn_at: str = "any"
    turn_temperature: float = 0.1
    turn_eps: float = 1e-3

    def __post_init__(self) -> None:
        if self.turns == 1 or self.turns < 0:
            raise ValueError(f"ObjectiveConfig.turns must be 0 (off) or >= 2: {self.turns}")
        if self.turn_at not in ("goal", "any"):
            raise ValueError(f"ObjectiveConfig.turn_at must be goal or any: {self.turn_at!r}")
        if self.turn_weight < 0 or self.turn_temperature <= 0 or self.turn_eps <= 0:
            raise ValueError("ObjectiveConfig.turn_weight must be >= 0, turn_temperature and "
                             "turn_eps > 0")
        if self.kind not in OBJECTIVES:
            raise ValueError(f"ObjectiveConfig.kind must be one of {OBJECTIVES}, got {self.kind!r}")
        if min(self.pos_unit, self.yaw_unit, self.temperature) <= 0:
            raise ValueError("pos_unit, yaw_unit and temperature must be > 0")
        if not 0.0 <= self.mask_prob <= 1.0 or self.noise_std < 0 or self.pusher_weight < 0:
            raise ValueError("mask_prob must be in [0, 1], noise_std and pusher_weight >= 0")
        if self.recon_resolution < 1:
            raise ValueError(f"recon_resolution must be >= 1, got {self.recon_resolution}")


@dataclasses.dataclass(frozen=True)
class PairDataConfig:
    """How ``train/encoder.py`` draws frame pairs from a play dataset.

    Attributes:
        resolution: frame size the encoder is built for (checked against the data).
        held_out_fraction: fraction of whole episodes never trained on.
        split_seed: seed of the train / held-out episode split.
        max_offset: a near pair's frames are 1 to ``max_offset`` steps apart (log-uniform).
        far_fraction: fraction of pairs drawn from anywhere (``state_distance`` only; the
            other objectives use near pairs only).
        held_out_pairs: fixed held-out pairs evaluated during training.
        verify: check the dataset's checksums when opening it.
    """

    resolution: int = 64
    held_out_fraction: float = 0.1
    split_seed: int = 0
    max_offset: int = 100
    far_fraction: float = 0.5
    held_out_pairs: int = 512
    verify: bool = False

    def __post_init__(self) -> None:
        if self.max_offset < 1 or not 0.0 <= self.far_fraction <= 1.0 or self.held_out_pairs < 1:
            raise ValueError("max_offset and held_out_pairs must be >= 1, far_fraction in [0, 1]")


@dataclasses.dataclass(frozen=True)
class EncoderTrainConfig:
    """Everything ``train/encoder.py`` needs besides the dataset and output paths.

    ``init``: "" (a fresh encoder), or an encoder checkpoint (its ``params/`` directory, as
    :func:`load_encoder` reads) that training starts from (fine-tuning); its model must equal
    ``model``. A ``reconstruction`` objective's decoder, which checkpoints do not keep, then
    starts from the least-squares fit to that encoder's embeddings.
    """

    model: EncoderConfig = EncoderConfig()
    objective: ObjectiveConfig = ObjectiveConfig()
    data: PairDataConfig = PairDataConfig()
    optim: OptimConfig = OptimConfig(lr=1e-3, weight_decay=1e-4, warmup_steps=100,
                                     schedule="cosine", final_lr_fraction=0.05)
    train: LoopConfig = LoopConfig()
    init: str = ""


# --------------------------------------------------------------------------- network


class ResidualBlock(nnx.Module):
    """``x + conv(SiLU(GN(conv(SiLU(GN(x))))))``, the second conv zero-initialised."""

    def __init__(self, c: int, *, rngs: nnx.Rngs):
        self.norm1 = GroupNorm(c, rngs=rngs)
        self.conv1 = conv3x3(c, c, rngs=rngs)
        self.norm2 = GroupNorm(c, rngs=rngs)
        self.conv2 = conv3x3(c, c, zero_init=True, rngs=rngs)

    def __call__(self, x):
        h = self.conv1(nnx.silu(self.norm1(x)))
        return x + self.conv2(nnx.silu(self.norm2(h)))


class ConvEncoderNet(nnx.Module):
    """The CNN of the module docstring: float images ``[B, H, W, C]`` in [0, 1] → ``[B, D]``."""

    def __init__(self, config: EncoderConfig, *, rngs: nnx.Rngs):
        c, ch = config, config.channels
        self.config = config
        self.stem = (conv3x3(c.in_channels + 2, ch[0], rngs=rngs) if c.patch == 1 else
                     nnx.Conv(c.in_channels + 2, ch[0], (c.patch, c.patch), strides=c.patch,
                              padding="VALID", rngs=rngs))
        self.downs = nnx.List([conv3x3(ch[i - 1], ch[i], stride=2, rngs=rngs)
                               for i in range(1, len(ch))])
        self.blocks = nnx.List([nnx.List([ResidualBlock(w, rngs=rngs) for _ in range(n)])
                                for w, n in zip(ch, c.blocks, strict=True)])
        self.head = nnx.Conv(ch[-1], c.head_channels, (1, 1), rngs=rngs)
        side = c.resolution // c.feature_stride
        self.fc1 = nnx.Linear(side * side * c.head_channels, c.hidden, rngs=rngs)
        self.fc2 = nnx.Linear(c.hidden, c.embed_dim, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        b, h, w, _ = x.shape
        u = (jnp.arange(h, dtype=jnp.float32) + 0.5) / h * 2.0 - 1.0
        coords = jnp.stack(jnp.meshgrid(u, u, indexing="ij"), -1)  # [H, W, 2] (row, column)
        x = jnp.concatenate([2.0 * x - 1.0, jnp.broadcast_to(coords, (b, h, w, 2))], -1)
        x = self.stem(x)
        for i, blocks in enumerate(self.blocks):
            if i > 0:
                x = self.downs[i - 1](nnx.silu(x))
            for block in blocks:
                x = block(x)
        x = self.head(nnx.silu(x)).reshape(b, -1)
        return self.fc2(nnx.silu(self.fc1(x)))


def split_encoder(net: ConvEncoderNet) -> tuple[EncodeFn, nnx.State]:
    """Split ``net`` into a pure ``encode(params, images) -> [B, D]`` and its params (as
    :func:`wpjax.rewards.dinov2.encoder` does for DINOv2)."""
    graphdef, params = nnx.split(net, nnx.Param)
    c = net.config
    want = (c.resolution, c.resolution, c.in_channels)

    def encode(params: nnx.State, images: jax.Array) -> jax.Array:
        x = images_to_float(images)
        if x.ndim != 4 or tuple(x.shape[1:]) != want:
            raise ValueError(f"encoder expects images [B, {', '.join(map(str, want))}], "
                             f"got {tuple(x.shape)}")
        return nnx.merge(graphdef, params)(x)

    return encode, params


def conv_encoder(config: EncoderConfig, key: jax.Array) -> tuple[EncodeFn, nnx.State]:
    """A freshly initialised :class:`ConvEncoderNet` as ``(encode, params)``."""
    return split_encoder(ConvEncoderNet(config, rngs=nnx.Rngs(params=key)))


def downsample(images: jax.Array, size: int) -> jax.Array:
    """Images ``[B, H, W, C]`` (uint8, or float in [0, 1]) resized with antialiasing (area-like
    averaging) to float ``[B, size, size, C]``."""
    x = images_to_float(images)
    return jax.image.resize(x, (x.shape[0], size, size, x.shape[-1]), "linear", antialias=True)


def pixel_encoder(size: int = 16) -> tuple[EncodeFn, dict]:
    """The raw-pixel baseline: images resized (antialiased) to ``size × size``, flattened;
    ``params`` is an empty dict."""

    def encode(params: Any, images: jax.Array) -> jax.Array:
        del params
        x = downsample(images, size)
        return x.reshape(x.shape[0], -1)

    return encode, {}


DecodeFn = Callable[[Any, jax.Array], jax.Array]
"""``decode(params, embeddings [B, D]) -> images [B, r, r, C]`` (float, about [0, 1])."""


def reconstruction_decoder(config: EncoderConfig, size: int,
                           key: jax.Array) -> tuple[DecodeFn, nnx.State]:  # fmt: skip
    """The ``reconstruction`` objective's decoder as ``(decode, params)``: one affine map from
    the embedding to a ``size × size`` image with the encoder's channels. Being linear, it
    makes the embedding a linear code of the low-resolution image, so embedding distances
    follow image distances (a linear auto-encoder is PCA); the encoder in front of it is what
    is kept, the decoder is dropped after training."""
    out = size * size * config.in_channels
    graphdef, params = nnx.split(nnx.Linear(config.embed_dim, out, rngs=nnx.Rngs(params=key)),
                                 nnx.Param)  # fmt: skip

    def decode(params: nnx.State, z: jax.Array) -> jax.Array:
        x = nnx.merge(graphdef, params)(z) + 0.5
        return x.reshape(z.shape[0], size, size, config.in_channels)

    return decode, params


# --------------------------------------------------------------------------- objective


def state_distance(poses_a, poses_b, periods, config: ObjectiveConfig, pusher_a=None,
                   pusher_b=None) -> jax.Array:
    """State distance ``[...]`` in units (module docstring) between poses ``[..., n, 3]``.

    Args:
        poses_a, poses_b: body poses (x, y in m, yaw in rad).
        periods: yaw symmetry period of each body ``[n]`` (2π for the T, π/2 for a cube).
        config: the units and the pusher weight.
        pusher_a, pusher_b: pusher positions ``[..., 2]``, or None to leave the pusher out.
    """
    p = jnp.asarray(periods, jnp.float32)
    d = jnp.asarray(poses_a, jnp.float32) - jnp.asarray(poses_b, jnp.float32)
    dyaw = (d[..., 2] + 0.5 * p) % p - 0.5 * p
    sq = jnp.mean(jnp.sum(jnp.square(d[..., :2]), -1) / config.pos_unit**2
                  + jnp.square(dyaw / config.yaw_unit), axis=-1)
    if pusher_a is not None and config.pusher_weight > 0:
        dp = jnp.asarray(pusher_a, jnp.float32) - jnp.asarray(pusher_b, jnp.float32)
        sq = sq + config.pusher_weight**2 * jnp.sum(jnp.square(dp), -1) / config.pos_unit**2
    return jnp.sqrt(sq)


def pair_loss(encode: EncodeFn, config: ObjectiveConfig, periods: Sequence[float] = (),
              colours: Sequence[Sequence[float]] = (), decode: DecodeFn | None = None):
    """``loss_fn(params, batch, key) -> scalar`` for :mod:`wpjax.train_loop`.

    Args:
        encode: the encoder being trained.
        config: the objective.
        periods: yaw period of each body (``state_distance``).
        colours: object colours for the masking augmentation (none: no masking).
        decode: the decoder of :func:`reconstruction_decoder` (``reconstruction`` only; then
            ``params`` is ``{"encoder": ..., "decoder": ...}``).

    The batch holds ``frames`` uint8 ``[B, 2, H, W, C]`` and, for ``state_distance``,
    ``poses`` ``[B, 2, n, 3]`` and ``pusher`` ``[B, 2, 2]``; with ``config.turns``, also
    ``turned`` uint8 ``[B, K, H, W, C]`` and ``turn`` ``[B, K]`` (the absolute yaw offsets, rad).

    Raises:
        ValueError: ``decode`` given for another objective or missing for ``reconstruction``.
    """
    from wpjax.rewards.progress import bradley_terry_loss  # progress imports this module

    segment = colour_segmenter(colours) if colours else None
    c = config
    if (decode is not None) != (c.kind == "reconstruction"):
        raise ValueError(f"pair_loss: objective {c.kind!r} "
                         f"{'needs' if decode is None else 'takes no'} decoder")  # fmt: skip

    def loss_fn(params, batch: Mapping[str, jax.Array], key: jax.Array) -> jax.Array:
        loss = main_loss(params, batch, key)
        if not c.turns:
            return loss
        enc = params["encoder"] if c.kind == "reconstruction" else params
        return loss + c.turn_weight * turn_loss(enc, batch, jax.random.fold_in(key, 2))

    def turn_loss(params, batch, key):
        turned, turn = batch["turned"], batch["turn"]
        b, k = turned.shape[:2]
        x = images_to_float(jnp.concatenate([batch["frames"][:, :1], turned], 1)
                            .reshape(b * (k + 1), *turned.shape[2:]))  # fmt: skip
        if segment is not None:
            x = mask_frames(x, segment(x))
        if c.noise_std > 0:
            x = x + c.noise_std * jax.random.normal(key, x.shape)
        z = encode(params, x).reshape(b, k + 1, -1)
        d = l2_distance(z[:, 1:], z[:, :1])  # [B, K]
        values = -jnp.log(d + c.turn_eps) / c.turn_temperature
        return jnp.mean(jax.vmap(bradley_terry_loss)(values, -turn))

    def main_loss(params, batch, key):
        frames = batch["frames"]
        b, shape = frames.shape[0], frames.shape[2:]
        k_mask, k_noise = jax.random.split(key)
        x = images_to_float(frames.reshape(2 * b, *shape))
        masked = jnp.zeros((b,), bool)
        if segment is not None and c.mask_prob > 0:
            masked = jax.random.bernoulli(k_mask, c.mask_prob, (b,))
            sel = jnp.repeat(masked, 2)[:, None, None, None]
            x = jnp.where(sel, mask_frames(x, segment(x)), x)
        clean = x
        if c.noise_std > 0:
            x = x + c.noise_std * jax.random.normal(k_noise, x.shape)
        if c.kind == "reconstruction":  # denoising: the noisy frame in, its clean low-res out
            z = encode(params["encoder"], x)
            recon = decode(params["decoder"], z)
            return jnp.mean(jnp.square(recon - downsample(clean, c.recon_resolution)))
        z = encode(params, x).reshape(b, 2, -1)
        if c.kind == "state_distance":
            poses, pusher = batch["poses"], batch["pusher"]
            full = state_distance(poses[:, 0], poses[:, 1], periods, c, pusher[:, 0],
                                  pusher[:, 1])
            objects = state_distance(poses[:, 0], poses[:, 1], periods, c)
            target = jnp.where(masked, objects, full)
            e = l2_distance(z[:, 0], z[:, 1])
            return jnp.mean(jnp.square(jnp.log1p(e) - jnp.log1p(target)))
        u = z / jnp.sqrt(jnp.sum(jnp.square(z), -1, keepdims=True) + 1e-12)
        logits = u[:, 0] @ u[:, 1].T / c.temperature  # [B, B]
        labels = jnp.arange(b)
        return 0.5 * (optax.softmax_cross_entropy_with_integer_labels(logits, labels).mean()
                      + optax.softmax_cross_entropy_with_integer_labels(logits.T, labels).mean())

    return loss_fn


# --------------------------------------------------------------------------- checkpoints


def checkpoint_info(config: EncoderConfig, **extra) -> dict:
    """The ``config.json`` dict of :func:`wpjax.checkpoint.save_params` for an encoder
    (``extra``: e.g. the scene, object names, objective, step)."""
    return {"kind": "latent_encoder", "model": config_lib.to_dict(config), **extra}


@functools.lru_cache(maxsize=8)
def _build(config: EncoderConfig) -> tuple[EncodeFn, nnx.State]:
    # Unsafe RBG: only the structure is needed (threefry initialisers compile slowly on CPU).
    return conv_encoder(config, jax.random.key(0, impl="unsafe_rbg"))


def load_encoder(path: str | os.PathLike) -> tuple[EncodeFn, nnx.State]:
    """``(encode, params)`` from a checkpoint of ``train/encoder.py`` (its ``params/``
    directory); :func:`wpjax.checkpoint.read_params_config` gives the rest of its info."""
    info = read_params_config(path)
    if info.get("kind") != "latent_encoder":
        raise config_lib.ConfigError(f"{path}: not a latent-encoder checkpoint (kind "
                                     f"{info.get('kind')!r})")
    encode, like = encoder_from_config(info["model"])
    return encode, load_params(path, like)


def encoder_from_config(model: dict) -> tuple[EncodeFn, nnx.State]:
    """``(encode, initial params)`` of an :class:`EncoderConfig` dict: a checkpoint's
    ``"model"``, or that of the ``config.json`` a training run writes when it starts (the
    structure, shapes and dtypes to load or to compile against, as
    :func:`wpjax.world_model.from_config`)."""
    return _build(config_lib.from_dict(EncoderConfig, model))


def yaw_periods(scene: str, n_bodies: int) -> tuple[float, ...]:
    """Yaw symmetry period of each body of a scene: π/2 for cubes, π for chain links (a capsule
    looks the same turned end to end), 2π otherwise (the T)."""
    p = {"push_cubes": math.pi / 2, "push_chain": math.pi}.get(scene, 2 * math.pi)
    return (p,) * n_bodies


def scene_info(ds) -> tuple[str, list[str], Any]:
    """``(scene name, object names, pusher positions float32 [N, 2] or None)`` of a
    :class:`wpjax.data.Dataset`: the pusher is read off the recorded ``qpos`` of a wpjax scene
    (None for another scene or a dataset without ``qpos``, e.g. an imported one)."""
    import numpy as np

    from wpjax.sim import make_scene
    from wpjax.sim.scene import SimState

    meta = ds.metadata
    name, objects = meta.get("scene", "unknown"), list(meta.get("object_names", []))
    pusher = None
    if ds.has("qpos") and name in ("push_t", "push_cubes", "push_chain"):
        scene = make_scene(name, **meta.get("scene_config", {}))
        qpos = np.asarray(ds["qpos"], np.float32)
        state = SimState(qpos=jnp.asarray(qpos), qvel=jnp.zeros((len(qpos), scene.nv)))
        pusher = np.asarray(jax.jit(jax.vmap(scene.pusher))(state))
        objects = objects or list(scene.object_names)
    return name, objects, pusher


__all__ = [
    "OBJECTIVES",
    "ConvEncoderNet",
    "EncodeFn",
    "EncoderConfig",
    "EncoderTrainConfig",
    "ObjectiveConfig",
    "PairDataConfig",
    "ResidualBlock",
    "checkpoint_info",
    "conv_encoder",
    "load_encoder",
    "pair_loss",
    "pixel_encoder",
    "scene_info",
    "split_encoder",
    "state_distance",
    "yaw_periods",
]
