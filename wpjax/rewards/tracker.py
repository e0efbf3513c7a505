"""The pose tracker: a compact CNN from a frame to every object's position and yaw.

Architecture (:class:`TrackerNet`, NHWC; level ``i`` at ``resolution / (patch · 2^i)``):

- input: the frame as float in [-1, 1] (uint8 frames are converted as the world model does;
  float frames are taken as already in [-1, 1], so a world model's float output can be
  differentiated through) with two CoordConv channels, the world (x, y) of each pixel centre of
  the first camera divided by its half-width, folded ``patch × patch`` into channels
  (space-to-depth: lossless, and every conv runs at a lower resolution — on a CPU the
  backward pass of full-resolution convs dominates the cost);
- encoder: a 3x3 conv, then per level a stride-2 3x3 conv and ``blocks[i]`` residual blocks
  (GroupNorm → SiLU → conv, twice, the second conv zero-initialised);
- decoder up to ``heatmap_level``: nearest ×2, 3x3 conv, plus the encoder's features there;
- keypoints: coordinates are appended again (CoordConv), a 3x3 conv and a 1x1 conv give
  ``keypoints`` heatmaps per body at the frame's full resolution (each pixel of the level
  predicts a block of logits, depth-to-space); a spatial softmax over each heatmap and the
  expectation of the pixel-centre coordinates (soft-argmax) give keypoints in metres, so
  positions are translation-equivariant and continuous below a pixel;
- head: an MLP on each body's keypoints relative to their mean (scaled by 5 cm) and the
  globally pooled deepest features outputs, per body, a position offset (times
  ``offset_scale``, added to the keypoints' mean) and a 2-vector ``(c, s)`` for the yaw.

Labels and decoding (:func:`encode_poses` / :func:`decode_outputs`): a body of yaw period
``P`` (:data:`~wpjax.rewards.tracker_data.YAW_PERIODS`: 2π for the T, π/2 for a cube) has
target ``(x, y, cos(2π·yaw/P), sin(2π·yaw/P))``; yaw is decoded as ``atan2(s, c)·P/(2π)``, in
``[-P/2, P/2)``. Errors (:func:`pose_errors`) are the position distance (m) and the yaw
difference wrapped to ``[-P/2, P/2)``, absolute (rad).

Loss (:class:`TrackerLossConfig`): per body, ``ρ(‖Δxy‖ / pos_unit) + ρ(‖Δ(c, s)‖ / yaw_unit)``
with the Charbonnier ``ρ(u) = sqrt(u² + ε²) − ε`` (quadratic below ``ε`` units, then linear: it
aims at the median error rather than the mean).

Parameters follow the NNX split discipline of :mod:`wpjax.world_model`: :meth:`Tracker.create`
returns a static holder and ``params`` (``nnx.Param`` state); every method is a pure function
of ``(params, inputs)``.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from wpjax import config as config_lib
from wpjax.checkpoint import load_params, read_params_config
from wpjax.nn import GroupNorm, conv3x3
from wpjax.rewards.tracker_data import YAW_PERIODS, TrackerDataConfig, tracker_scene
from wpjax.sim.metrics import wrap_angle
from wpjax.train_loop import LoopConfig, OptimConfig
from wpjax.world_model import frames_to_float


@dataclasses.dataclass(frozen=True)
class TrackerConfig:
    """What the tracker reads and its sizes.

    Attributes:
        scene: ``"push_t"`` or ``"push_cubes"`` (which bodies, shapes and yaw periods).
        resolution: frame height and width.
        n_views: views stacked channel-wise in a frame (positions use the first camera).
        patch: the frame is folded into channels by ``patch × patch`` space-to-depth before
            the first conv (lossless; every conv then runs at ``resolution / patch`` or less).
        channels: width of each level; level ``i`` runs at ``resolution / (patch · 2^i)``.
        blocks: residual blocks at each level (one entry per level).
        heatmap_level: the level the keypoint heatmaps are predicted from; each of its
            pixels predicts a ``heatmap_stride²`` block of logits (depth-to-space), so the
            heatmaps have the frame's full resolution.
        keypoints: soft-argmax keypoints per body.
        head_width: hidden width of the head MLP.
        offset_scale: metres per unit of the head's position offset.
    """

    scene: str = "push_t"
    resolution: int = 64
    n_views: int = 1
    patch: int = 2
    channels: tuple[int, ...] = (16, 32, 64)
    blocks: tuple[int, ...] = (1, 1, 1)
    heatmap_level: int = 0
    keypoints: int = 8
    head_width: int = 64
    offset_scale: float = 0.05

    def __post_init__(self) -> None:
        if self.scene not in YAW_PERIODS:
            raise ValueError(f"TrackerConfig.scene must be one of {sorted(YAW_PERIODS)}, "
                             f"got {self.scene!r}")
        if len(self.blocks) != len(self.channels) or not self.channels:
            raise ValueError(f"TrackerConfig.blocks {self.blocks} needs one entry per level of "
                             f"channels {self.channels}")
        if not 0 <= self.heatmap_level < len(self.channels):
            raise ValueError(f"heatmap_level must index a level of {self.channels}, "
                             f"got {self.heatmap_level}")
        if self.patch < 1 or self.resolution % (self.patch * 2 ** (len(self.channels) - 1)):
            raise ValueError(f"resolution {self.resolution} must be divisible by "
                             f"patch · 2^(levels - 1) = "
                             f"{self.patch * 2 ** (len(self.channels) - 1)}")
        if self.keypoints < 1 or self.head_width < 1:
            raise ValueError("keypoints and head_width must be >= 1")

    @property
    def heatmap_stride(self) -> int:
        """Frame pixels per heatmap-level pixel along each axis."""
        return self.patch * 2**self.heatmap_level


@dataclasses.dataclass(frozen=True)
class TrackerLossConfig:
    """Units of the training loss (module docstring).

    Attributes:
        pos_unit: metres per unit of position error.
        yaw_unit: unit of the ``(cos, sin)`` error (≈ radians of yaw for a 2π period).
        eps: Charbonnier ε, in units.
    """

    pos_unit: float = 0.01
    yaw_unit: float = 0.1
    eps: float = 0.1


@dataclasses.dataclass(frozen=True)
class TrackerTrainConfig:
    """Everything ``train/tracker.py`` needs besides the output path.

    Attributes:
        held_out: size of the fixed held-out set of fresh random poses evaluated during
            training (rounded down to a multiple of the batch size).
    """

    model: TrackerConfig = TrackerConfig()
    data: TrackerDataConfig = TrackerDataConfig()
    loss: TrackerLossConfig = TrackerLossConfig()
    optim: OptimConfig = OptimConfig(lr=2e-3, weight_decay=1e-4, warmup_steps=100,
                                     schedule="cosine", final_lr_fraction=0.01)
    train: LoopConfig = LoopConfig()
    held_out: int = 512


# --------------------------------------------------------------------------- labels, errors


def _periods(scene: str) -> jax.Array:
    return jnp.asarray(YAW_PERIODS[scene], jnp.float32)  # [n_bodies]


def wrap_period(a, period):
    """Angles wrapped to ``[-period/2, period/2)``."""
    k = 2 * jnp.pi / period
    return wrap_angle(a * k) / k


def encode_poses(poses, periods):
    """Targets ``[..., n, 4]`` = (x, y, cos, sin of 2π·yaw/P) of poses ``[..., n, 3]``."""
    a = poses[..., 2] * (2 * jnp.pi / periods)
    return jnp.concatenate([poses[..., :2], jnp.stack([jnp.cos(a), jnp.sin(a)], -1)], -1)


def decode_outputs(out, periods):
    """Poses ``[..., n, 3]`` from outputs ``[..., n, 4]``; yaw in ``[-P/2, P/2)``."""
    yaw = jnp.arctan2(out[..., 3], out[..., 2]) * (periods / (2 * jnp.pi))
    return jnp.concatenate([out[..., :2], wrap_period(yaw, periods)[..., None]], -1)


def pose_errors(pred, true, periods):
    """Position error (m) and absolute yaw error (rad, modulo the period), each ``[..., n]``."""
    pos = jnp.linalg.norm(pred[..., :2] - true[..., :2], axis=-1)
    return pos, jnp.abs(wrap_period(pred[..., 2] - true[..., 2], periods))


def error_stats(pos_err_m, yaw_err_rad) -> dict[str, float | None]:
    """Median and 90th percentile (nearest sample) of errors ``[N]``: position in cm, yaw in
    rad; a non-finite statistic (e.g. from infinite errors of a failed measurement) and every
    statistic of no errors at all (an empty subset) is None."""

    def stat(x, q):
        x = np.asarray(x, np.float64)
        if x.size == 0:
            return None
        v = float(np.percentile(x, q, method="nearest"))
        return v if np.isfinite(v) else None

    pos = 100.0 * np.asarray(pos_err_m, np.float64)
    return {"pos_err_cm_median": stat(pos, 50), "pos_err_cm_p90": stat(pos, 90),
            "yaw_err_rad_median": stat(yaw_err_rad, 50), "yaw_err_rad_p90": stat(yaw_err_rad, 90)}


def frames_to_input(frames: jax.Array) -> jax.Array:
    """uint8 frames → float32 in [-1, 1]; float frames are passed through (already in [-1, 1])."""
    frames = jnp.asarray(frames)
    return frames_to_float(frames) if frames.dtype == jnp.uint8 else frames


# --------------------------------------------------------------------------- network


class _ResBlock(nnx.Module):
    def __init__(self, c: int, *, rngs: nnx.Rngs):
        self.norm1 = GroupNorm(c, rngs=rngs)
        self.conv1 = conv3x3(c, c, rngs=rngs)
        self.norm2 = GroupNorm(c, rngs=rngs)
        self.conv2 = conv3x3(c, c, zero_init=True, rngs=rngs)

    def __call__(self, x):
        h = self.conv1(nnx.silu(self.norm1(x)))
        return x + self.conv2(nnx.silu(self.norm2(h)))


def _upsample2(x):
    b, h, w, c = x.shape
    return jax.image.resize(x, (b, 2 * h, 2 * w, c), "nearest")


def space_to_depth(x, s: int):
    """``[B, H, W, C]`` → ``[B, H/s, W/s, s·s·C]`` (each s×s patch into channels, lossless)."""
    b, h, w, c = x.shape
    x = x.reshape(b, h // s, s, w // s, s, c).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(b, h // s, w // s, s * s * c)


def depth_to_space(x, s: int):
    """Inverse of :func:`space_to_depth`."""
    b, h, w, c = x.shape
    x = x.reshape(b, h, w, s, s, c // (s * s)).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(b, h * s, w * s, c // (s * s))


class TrackerNet(nnx.Module):
    """The CNN of the module docstring: ``(frames [B, H, W, C], grid) -> [B, n_bodies, 4]``.

    Args:
        config: sizes.
        in_channels: frame channels C.
        n_bodies: bodies tracked.
        rngs: parameter initialisation.
    """

    def __init__(self, config: TrackerConfig, in_channels: int, n_bodies: int, *,
                 rngs: nnx.Rngs):
        ch, hl, k = config.channels, config.heatmap_level, config.keypoints
        self.config, self.n_bodies = config, n_bodies
        self.stem = conv3x3((in_channels + 2) * config.patch**2, ch[0], rngs=rngs)
        self.downs = nnx.List([conv3x3(ch[i - 1], ch[i], stride=2, rngs=rngs)
                               for i in range(1, len(ch))])
        self.blocks = nnx.List([nnx.List([_ResBlock(c, rngs=rngs) for _ in range(n)])
                                for c, n in zip(ch, config.blocks, strict=True)])
        self.ups = nnx.List([conv3x3(ch[i + 1], ch[i], rngs=rngs)
                             for i in range(hl, len(ch) - 1)])  # ups[i - hl]: level i+1 → i
        self.kp_conv = conv3x3(ch[hl] + 2, ch[hl], rngs=rngs)
        self.kp_out = nnx.Conv(ch[hl], n_bodies * k * config.heatmap_stride**2, (1, 1),
                               rngs=rngs)
        self.head1 = nnx.Linear(n_bodies * k * 2 + ch[-1], config.head_width, rngs=rngs)
        self.head2 = nnx.Linear(config.head_width, config.head_width, rngs=rngs)
        self.head_out = nnx.Linear(config.head_width, n_bodies * 4, rngs=rngs)

    def __call__(self, x, grid, half):
        """Outputs ``[B, n_bodies, 4]``: position (m) and the yaw 2-vector.

        Args:
            x: frames ``[B, H, W, C]`` in [-1, 1].
            grid: world (x, y) of the pixel centres ``[H, W, 2]`` (m).
            half: the camera's half-width (m), the coordinate channels' scale.
        """
        b, c = x.shape[0], self.config
        coords = jnp.broadcast_to(grid / half, (b, *grid.shape)).astype(x.dtype)
        x = self.stem(space_to_depth(jnp.concatenate([x, coords], -1), c.patch))
        feats = []
        for i, blocks in enumerate(self.blocks):
            if i > 0:
                x = self.downs[i - 1](nnx.silu(x))
            for block in blocks:
                x = block(x)
            feats.append(x)
        pooled = jnp.mean(nnx.silu(x), axis=(1, 2))  # [B, C_last]
        for i in range(len(c.channels) - 2, c.heatmap_level - 1, -1):
            x = self.ups[i - c.heatmap_level](nnx.silu(_upsample2(x))) + feats[i]
        s = c.heatmap_stride
        h, w = grid.shape[0] // s, grid.shape[1] // s
        coarse = grid.reshape(h, s, w, s, 2).mean((1, 3))  # pixel centres at this level
        coords = jnp.broadcast_to(coarse / half, (b, h, w, 2)).astype(x.dtype)
        hk = self.kp_conv(nnx.silu(jnp.concatenate([x, coords], -1)))
        logits = depth_to_space(self.kp_out(nnx.silu(hk)), s)  # [B, H, W, n·K] full res
        probs = jax.nn.softmax(logits.reshape(b, -1, logits.shape[-1]), axis=1)  # [B, HW, n·K]
        kp = jnp.einsum("bpk,pd->bkd", probs, grid.reshape(-1, 2).astype(x.dtype))
        kp = kp.reshape(b, self.n_bodies, c.keypoints, 2)  # [B, n, K, 2] metres
        centre = jnp.mean(kp, axis=2)  # [B, n, 2]
        rel = ((kp - centre[:, :, None]) / 0.05).reshape(b, -1)
        z = nnx.silu(self.head1(jnp.concatenate([rel, pooled], -1)))
        z = self.head_out(nnx.silu(self.head2(z))).reshape(b, self.n_bodies, 4)
        return jnp.concatenate([centre + c.offset_scale * z[..., :2], z[..., 2:]], -1)


# --------------------------------------------------------------------------- the tracker


@dataclasses.dataclass(frozen=True, eq=False)
class Tracker:
    """Static half of the tracker; pair it with ``params`` from :meth:`create`.

    Attributes:
        config: what it reads and its sizes.
        graphdef: NNX graph definition of the :class:`TrackerNet`.
        grid: world (x, y) of the first camera's pixel centres ``[H, W, 2]`` (numpy).
        half: that camera's half-width (m).
    """

    config: TrackerConfig
    graphdef: nnx.GraphDef
    grid: np.ndarray
    half: float

    @classmethod
    def create(cls, config: TrackerConfig, key: jax.Array) -> tuple[Tracker, nnx.State]:
        """Initialise a tracker for ``config``; returns ``(tracker, params)``."""
        scene = tracker_scene(config.scene, config.resolution, config.n_views)
        cam = scene.cameras[0]
        r = config.resolution
        grid = cam.pixel_points(r).reshape(r, r, 2)
        net = TrackerNet(config, scene.image_shape[-1], scene.n_bodies,
                         rngs=nnx.Rngs(params=key))
        graphdef, params = nnx.split(net, nnx.Param)
        return cls(config, graphdef, grid, float(cam.half)), params

    @property
    def periods(self) -> jax.Array:
        """Yaw period of each body ``[n_bodies]`` (rad)."""
        return _periods(self.config.scene)

    @property
    def image_shape(self) -> tuple[int, int, int]:
        r = self.config.resolution
        return (r, r, 3 * self.config.n_views)

    def outputs(self, params: nnx.State, frames: jax.Array) -> jax.Array:
        """Raw outputs ``[B, n_bodies, 4]`` of frames ``[B, H, W, C]`` (uint8, or float in
        [-1, 1])."""
        if tuple(frames.shape[1:]) != self.image_shape:
            raise ValueError(f"tracker expects frames [B, {', '.join(map(str, self.image_shape))}]"
                             f", got {tuple(frames.shape)}")
        net = nnx.merge(self.graphdef, params)
        return net(frames_to_input(frames), jnp.asarray(self.grid), self.half)

    def poses(self, params: nnx.State, frames: jax.Array) -> jax.Array:
        """Tracked poses ``[..., n_bodies, 3]`` (x, y in m, yaw in rad) of frames
        ``[..., H, W, C]``, any number of leading axes (at least one frame)."""
        frames = jnp.asarray(frames)
        lead = frames.shape[:-3]
        flat = frames.reshape((-1, *frames.shape[-3:]))
        return decode_outputs(self.outputs(params, flat), self.periods).reshape(
            (*lead, -1, 3))

    def loss(self, params: nnx.State, batch: Mapping[str, jax.Array], key: jax.Array,
             config: TrackerLossConfig = TrackerLossConfig()) -> jax.Array:
        """Mean loss (module docstring) of ``{"frames": [B, H, W, C], "poses": [B, n, 3]}``."""
        del key
        out = self.outputs(params, batch["frames"])
        target = encode_poses(jnp.asarray(batch["poses"], jnp.float32), self.periods)

        def rho(v, unit):
            u2 = jnp.sum(jnp.square(v / unit), -1)
            return jnp.sqrt(u2 + config.eps**2) - config.eps

        d = out - target
        return jnp.mean(rho(d[..., :2], config.pos_unit) + rho(d[..., 2:], config.yaw_unit))

    def errors(self, params: nnx.State, batch: Mapping[str, jax.Array]):
        """``(pos_err_m, yaw_err_rad)``, each ``[B, n_bodies]``, on a labelled batch."""
        return pose_errors(self.poses(params, batch["frames"]), batch["poses"], self.periods)


# --------------------------------------------------------------------------- checkpoints


def checkpoint_info(tracker: Tracker, **extra) -> dict:
    """The ``config.json`` dict of :func:`wpjax.checkpoint.save_params` for a tracker."""
    return {"kind": "pose_tracker", "model": config_lib.to_dict(tracker.config), **extra}


@functools.lru_cache(maxsize=8)
def _build(config: TrackerConfig) -> tuple[Tracker, nnx.State]:
    # Unsafe RBG: only the structure is needed (threefry initialisers compile slowly on CPU).
    return Tracker.create(config, jax.random.key(0, impl="unsafe_rbg"))


def load_tracker(path: str | os.PathLike) -> tuple[Tracker, nnx.State]:
    """``(tracker, params)`` from an inference checkpoint written with :func:`checkpoint_info`."""
    info = read_params_config(path)
    config = config_lib.from_dict(TrackerConfig, info["model"])
    tracker, like = _build(config)
    return tracker, load_params(path, like)


__all__ = [
    "Tracker",
    "TrackerConfig",
    "TrackerLossConfig",
    "TrackerNet",
    "TrackerTrainConfig",
    "checkpoint_info",
    "decode_outputs",
    "encode_poses",
    "error_stats",
    "frames_to_input",
    "load_tracker",
    "pose_errors",
    "wrap_period",
]
