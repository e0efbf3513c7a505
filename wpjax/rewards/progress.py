"""Progress reward from video (Rank2Reward-style): an energy ``f(s | s_start, s_goal)``.

Model: an image encoder maps every frame to a feature vector ``[D]``; a small transformer
(:class:`wpjax.nn.transformer.Transformer`) reads the tokens ``[start, goal, query]`` —
each feature LayerNorm'd, projected to ``width`` and given a learned position/type embedding —
and a linear head on the query token's output gives the scalar energy (``pool="cls"`` adds and
reads a CLS token instead, ``"mean"`` the mean of the tokens). The query readout is the default:
its attention to the start and goal is bilinear in the features from the first layer, while a
CLS readout starts as a nearly additive function of the three tokens; on synthetic videos both
learn, the query readout faster (one block: Spearman ≈ 0.9 after ~100 steps against ~200).

The encoder is the built-in :class:`ConvEncoder` (stride-2 convs, group norm,
spatial-softmax keypoints + mean features), trained jointly, unless
:meth:`ProgressReward.create` is given any encoder of the interface of
:mod:`wpjax.rewards.encoders`, ``encode(params, images [N, H, W, C]) -> [N, D]`` (its
:func:`~wpjax.rewards.encoders.conv_encoder`, :func:`~wpjax.rewards.encoders.load_encoder`,
:func:`wpjax.rewards.dinov2.encoder`, ...); it receives float32 images in [0, 1]. A pretrained
encoder is kept fixed in training by :func:`freeze_encoder`.

Training (Bradley–Terry): a chunk holds ``L`` consecutive frames (12.8 s = 71 steps at the
0.18 s step); start = its first frame, goal = its last. ``queries`` frames of the chunk are
drawn without replacement and for every pair at times ``t_i < t_j`` the later frame is
preferred: ``−log σ(f_j − f_i) = softplus(f_i − f_j)``, averaged over pairs and chunks. Until
goal-directed demonstrations exist, chunks come from play data, so "progress" means how far a
frame lies along the chunk's own path from its first frame to its last.

Reward (DESIGN §3): ``reward(params, frames [T, H, W, C], actions [T, A], goal) -> [T]`` with
``goal`` a :class:`ProgressGoal` (start and goal frames), ``r_t = f(frames[t] | start, goal) −
action_cost·‖actions[t]‖²``. Frames are uint8 in [0, 255] or float in [0, 1] (the convention
of the rewards package; map a world model's float output ``x`` in [−1, 1] by ``(x + 1) / 2``);
with float frames it is differentiable with respect to frames and actions; jit-, vmap- and
grad-able.

Parameters: ``{"encoder": ..., "net": ...}`` (``nnx.State`` s for the built-in parts), every
method a pure function of ``(params, inputs)``.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import nnx

from wpjax.checkpoint import load_params, read_params_config, save_params
from wpjax.nn import GroupNorm, conv3x3, random_shift
from wpjax.nn.transformer import Transformer
from wpjax.rewards.encoders import EncodeFn
from wpjax.rewards.latent import images_to_float
from wpjax.train_loop import LoopConfig, OptimConfig

KEYPOINT_SHARPNESS = 10.0
"""Initial (learned, per channel) scale of the keypoint logits: at 1 the spatial softmax starts
nearly flat, every keypoint sits at the centre and training stalled (synthetic-video test)."""


@dataclasses.dataclass(frozen=True)
class ProgressConfig:
    """Sizes of the progress model and its training objective.

    Attributes:
        frame_channels: channels C of a frame (``3 × n_views``).
        encoder_channels: widths of the built-in conv encoder's stride-2 levels.
        feature_dim: D, the encoder's output width (an external encoder's must match).
        width: token width of the transformer.
        depth: transformer blocks.
        heads: attention heads.
        mlp_ratio: MLP hidden width over ``width``.
        pool: the token read out: ``"query"`` (the query token's output), ``"cls"`` (a CLS
            token) or ``"mean"`` (mean of the start, goal and query tokens).
        queries: frames per training chunk entering the Bradley–Terry loss (0: all of them).
        shift: training augmentation: every frame of a chunk is shifted by the same random
            offset of up to ``shift`` pixels per axis (edge padding, DrQ-style); 0: none.
        action_cost: weight of ``‖a‖²`` (a in m/s) subtracted by :meth:`ProgressReward.reward`.
        turns: training objective, *turned goals* (0: off, else >= 2): ``turns`` frames of each
            chunk's goal with its object 0 (the T) turned about its centre by yaw offsets δ_k,
            conditioned on the same start and goal, are ranked by a second Bradley–Terry term
            that prefers the smaller ``|δ|``, so that the reward falls monotonically as the T
            turns away from the goal's yaw (the batch brings the frames; see :meth:`loss`).
        turn_weight: weight of that term.
        turn_at: which frame of a chunk is turned: ``"goal"`` (its goal frame, as above) or
            ``"any"`` (a frame drawn uniformly from the chunk, the T placed where it is in that
            frame but with the goal frame's yaw before it is turned, so that the ranking
            prefers the goal's yaw wherever the T is).
        dtype: compute dtype, ``"float32"`` or ``"bfloat16"`` (parameters stay float32).
    """

    frame_channels: int = 3
    encoder_channels: tuple[int, ...] = (32, 64, 128)
    feature_dim: int = 128
    width: int = 128
    depth: int = 2
    heads: int = 4
    mlp_ratio: int = 4
    pool: str = "query"
    queries: int = 16
    shift: int = 0
    action_cost: float = 0.0
    turns: int = 0
    turn_weight: float = 1.0
    turn_at: str = "goal"
    dtype: str = "float32"

    def __post_init__(self) -> None:
        object.__setattr__(self, "encoder_channels", tuple(self.encoder_channels))
        for name in ("frame_channels", "feature_dim", "width", "depth", "heads", "mlp_ratio"):
            if getattr(self, name) < 1:
                raise ValueError(f"ProgressConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not self.encoder_channels or min(self.encoder_channels) < 1:
            raise ValueError(f"ProgressConfig.encoder_channels: {self.encoder_channels}")
        if self.width % self.heads:
            raise ValueError(f"ProgressConfig.width {self.width} not divisible by heads "
                             f"{self.heads}")  # fmt: skip
        if self.pool not in ("query", "cls", "mean"):
            raise ValueError(f"ProgressConfig.pool must be query, cls or mean: {self.pool!r}")
        if self.queries == 1 or self.queries < 0:
            raise ValueError(f"ProgressConfig.queries must be 0 (all) or >= 2: {self.queries}")
        if self.shift < 0:
            raise ValueError(f"ProgressConfig.shift must be >= 0, got {self.shift}")
        if self.turns == 1 or self.turns < 0:
            raise ValueError(f"ProgressConfig.turns must be 0 (off) or >= 2: {self.turns}")
        if self.turn_weight < 0:
            raise ValueError(f"ProgressConfig.turn_weight must be >= 0: {self.turn_weight}")
        if self.turn_at not in ("goal", "any"):
            raise ValueError(f"ProgressConfig.turn_at must be goal or any: {self.turn_at!r}")
        if self.action_cost < 0:
            raise ValueError(f"ProgressConfig.action_cost must be >= 0: {self.action_cost}")
        if self.dtype not in ("float32", "bfloat16"):
            raise ValueError(f"ProgressConfig.dtype must be float32 or bfloat16: {self.dtype}")


@dataclasses.dataclass(frozen=True)
class ProgressDataConfig:
    """How ``train/progress.py`` reads its video dataset.

    Attributes:
        resolution: frame height and width (checked against the data).
        chunk: L, steps per training chunk (71 = 12.8 s at dt 0.18 s).
        min_chunk: 0 (every training chunk has ``chunk`` steps), or the shortest length of
            training chunks whose length is drawn uniformly from ``[min_chunk, chunk]`` (start
            = first frame, goal = last frame of each): a reward that must also rank the frames
            of shorter stretches of video. Needs ``model.queries`` in ``[2, min_chunk]``.
        held_out_fraction: fraction of whole episodes never trained on.
        split_seed: seed of the train / held-out episode split.
        verify: check the dataset's checksums when opening it.
    """

    resolution: int = 64
    chunk: int = 71
    min_chunk: int = 0
    held_out_fraction: float = 0.1
    split_seed: int = 0
    verify: bool = False

    def __post_init__(self) -> None:
        if self.chunk < 2:
            raise ValueError(f"ProgressDataConfig.chunk must be >= 2 steps, got {self.chunk}")
        if self.min_chunk and not 2 <= self.min_chunk <= self.chunk:
            raise ValueError(f"ProgressDataConfig.min_chunk must be 0 or in [2, chunk="
                             f"{self.chunk}], got {self.min_chunk}")  # fmt: skip


OBJECTIVE_FIELDS = ("queries", "shift", "action_cost", "turns", "turn_weight", "turn_at")
"""Fields of :class:`ProgressConfig` that shape training or the reward, not the parameters."""


@dataclasses.dataclass(frozen=True)
class ProgressTrainConfig:
    """Everything ``train/progress.py`` needs besides the dataset and output paths.

    ``init``: "" (a fresh model), or a progress checkpoint (:func:`save`'s directory) whose
    parameters training starts from (fine-tuning); its model must have the sizes of ``model``
    (the objective fields :data:`OBJECTIVE_FIELDS` may differ).
    """

    model: ProgressConfig = ProgressConfig()
    data: ProgressDataConfig = ProgressDataConfig()
    optim: OptimConfig = OptimConfig()
    train: LoopConfig = LoopConfig()
    init: str = ""

    def __post_init__(self) -> None:
        q, m = self.model.queries, self.data.min_chunk
        if m and not 2 <= q <= m:
            raise ValueError(f"data.min_chunk={m} (chunks of varied length) needs model.queries "
                             f"in [2, {m}], got {q}")  # fmt: skip


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ProgressGoal:
    """The ``goal`` of the progress reward: the chunk's first and last frames, ``[H, W, C]``
    each (uint8, or float in [0, 1])."""

    start: jax.Array
    goal: jax.Array


class ConvEncoder(nnx.Module):
    """Frames float ``[N, H, W, C]`` in [0, 1] → features float32 ``[N, D]``.

    CoordConv input, per level a stride-2 and a plain 3x3 conv (group norm, SiLU), then
    spatial-softmax keypoints (x, y per channel; logits times a learned per-channel sharpness,
    initially :data:`KEYPOINT_SHARPNESS`) and mean features, linearly mapped to D.
    """

    def __init__(self, config: ProgressConfig, *, rngs: nnx.Rngs):
        kw = {"dtype": jnp.dtype(config.dtype), "rngs": rngs}
        convs, norms, ch = [], [], config.frame_channels + 2
        for w in config.encoder_channels:
            convs += [conv3x3(ch, w, stride=2, **kw), conv3x3(w, w, **kw)]
            norms += [GroupNorm(w, **kw), GroupNorm(w, **kw)]
            ch = w
        self.convs, self.norms = nnx.List(convs), nnx.List(norms)
        self.keypoints = nnx.Conv(ch, ch, (1, 1), **kw)
        self.sharpness = nnx.Param(jnp.full((ch,), KEYPOINT_SHARPNESS, jnp.float32))
        self.out = nnx.Linear(3 * ch, config.feature_dim, **kw)
        self.dtype = kw["dtype"]

    def __call__(self, x: jax.Array) -> jax.Array:
        n, h, w, _ = x.shape
        ys, xs = jnp.meshgrid(jnp.linspace(-1, 1, h), jnp.linspace(-1, 1, w), indexing="ij")
        coords = jnp.broadcast_to(jnp.stack([xs, ys], -1), (n, h, w, 2))
        x = jnp.concatenate([2 * x - 1, coords], -1).astype(self.dtype)  # pixels in [−1, 1]
        for conv, norm in zip(self.convs, self.norms, strict=True):
            x = jax.nn.silu(norm(conv(x)))  # [N, h', w', C']
        n, h, w, ch = x.shape
        logits = self.keypoints(x).reshape(n, h * w, ch).astype(jnp.float32) * self.sharpness[...]
        ys, xs = jnp.meshgrid(jnp.linspace(-1, 1, h), jnp.linspace(-1, 1, w), indexing="ij")
        grid = jnp.stack([xs.ravel(), ys.ravel()], -1)  # [h'·w', 2]
        kp = jnp.einsum("nkc,kd->ncd", jax.nn.softmax(logits, axis=1), grid).reshape(n, 2 * ch)
        feats = jnp.concatenate([kp.astype(self.dtype), x.mean((1, 2))], -1)  # [N, 3·C']
        return self.out(feats).astype(jnp.float32)


class ProgressNet(nnx.Module):
    """The energy head: features of (start, goal, queries) → one scalar per query."""

    def __init__(self, config: ProgressConfig, *, rngs: nnx.Rngs):
        c, kw = config, {"dtype": jnp.dtype(config.dtype), "rngs": rngs}
        self.pool = c.pool
        self.in_norm = nnx.LayerNorm(c.feature_dim, **kw)
        self.proj = nnx.Linear(c.feature_dim, c.width, **kw)
        # Type embeddings of the start, goal and query tokens, as large as the projected
        # features, so that the token types are distinct from the first step.
        self.pos = nnx.Param(jax.random.normal(rngs.params(), (3, c.width)))
        self.cls = nnx.Param(jax.random.normal(rngs.params(), (c.width,))) if (
            c.pool == "cls") else None  # fmt: skip
        self.transformer = Transformer(c.width, c.depth, c.heads, c.mlp_ratio, **kw)
        self.head = nnx.Linear(c.width, 1, **kw)

    def __call__(self, start: jax.Array, goal: jax.Array, query: jax.Array) -> jax.Array:
        """``start``, ``goal`` ``[D]``, ``query`` ``[Q, D]`` → energies float32 ``[Q]``."""
        q = query.shape[0]
        feats = jnp.stack([jnp.broadcast_to(start, query.shape),
                           jnp.broadcast_to(goal, query.shape), query], axis=1)  # fmt: skip
        x = self.proj(self.in_norm(feats)) + self.pos[...].astype(self.proj.dtype)  # [Q, 3, W]
        if self.pool == "cls":
            cls = jnp.broadcast_to(self.cls[...].astype(x.dtype), (q, 1, x.shape[-1]))
            x = jnp.concatenate([cls, x], axis=1)  # [Q, 4, W]
        x = self.transformer(x)
        pooled = {"cls": x[:, 0], "query": x[:, -1], "mean": x.mean(axis=1)}[self.pool]
        return self.head(pooled)[:, 0].astype(jnp.float32)


def bradley_terry_loss(values: jax.Array, times: jax.Array) -> jax.Array:
    """Mean over the pairs ``times[i] < times[j]`` of ``−log σ(values[j] − values[i])``.

    Args:
        values: energies ``[K]``.
        times: their times ``[K]`` (any order; equal times form no pair).

    Returns:
        The scalar loss (0 if there is no pair).
    """
    later = times[None, :] > times[:, None]  # [K, K]: (i, j) with t_i < t_j
    nll = jax.nn.softplus(values[:, None] - values[None, :])  # −log σ(v_j − v_i)
    return jnp.sum(jnp.where(later, nll, 0.0)) / jnp.maximum(jnp.sum(later), 1)


def freeze_encoder(optimizer: optax.GradientTransformation) -> optax.GradientTransformation:
    """``optimizer`` for ``params["net"]``; ``params["encoder"]`` gets zero updates (and no
    weight decay), e.g. for a pretrained encoder passed to :meth:`ProgressReward.create`."""

    def labels(params):
        return {"encoder": jax.tree.map(lambda _: "frozen", params["encoder"]),
                "net": jax.tree.map(lambda _: "train", params["net"])}  # fmt: skip

    return optax.multi_transform({"train": optimizer, "frozen": optax.set_to_zero()}, labels)


@dataclasses.dataclass(frozen=True, eq=False)
class ProgressReward:
    """Static half of the progress model; pair it with ``params`` from :meth:`create`/:func:`load`.

    Attributes:
        config: sizes and objective.
        graphdef: NNX graph definition of the :class:`ProgressNet`.
        encoder: the encoder function (the built-in :class:`ConvEncoder`'s or an external one).
    """

    config: ProgressConfig
    graphdef: nnx.GraphDef
    encoder: EncodeFn

    @classmethod
    def create(cls, config: ProgressConfig, key: jax.Array, encoder: EncodeFn | None = None,
               encoder_params: Any = None) -> tuple[ProgressReward, dict[str, Any]]:  # fmt: skip
        """Initialise; returns ``(reward, params)``. Without ``encoder`` a fresh
        :class:`ConvEncoder` is built; with one, ``encoder_params`` are its parameters."""
        k_enc, k_net = jax.random.split(key)
        if encoder is None:
            enc_def, encoder_params = nnx.split(ConvEncoder(config, rngs=nnx.Rngs(params=k_enc)))

            def encoder(p, images):
                return nnx.merge(enc_def, p)(images)

        graphdef, net_params = nnx.split(ProgressNet(config, rngs=nnx.Rngs(params=k_net)))
        return cls(config, graphdef, encoder), {"encoder": encoder_params, "net": net_params}

    def features(self, params: Mapping[str, Any], images: jax.Array) -> jax.Array:
        """Encoder features ``[N, D]`` of frames ``[N, H, W, C]`` (uint8 or float in [0, 1])."""
        c = self.config
        if images.ndim != 4 or images.shape[-1] != c.frame_channels:
            raise ValueError(f"frames must be [N, H, W, {c.frame_channels}], got {images.shape}")
        feats = self.encoder(params["encoder"], images_to_float(images))
        if feats.shape != (images.shape[0], c.feature_dim):
            raise ValueError(f"the encoder returned {feats.shape}; expected "
                             f"[{images.shape[0]}, model.feature_dim={c.feature_dim}]")  # fmt: skip
        return feats

    def energy(self, params: Mapping[str, Any], start: jax.Array, goal: jax.Array,
               query: jax.Array) -> jax.Array:  # fmt: skip
        """Energies ``[Q]`` from features of start ``[D]``, goal ``[D]`` and queries ``[Q, D]``."""
        return nnx.merge(self.graphdef, params["net"])(start, goal, query)

    def values(self, params: Mapping[str, Any], frames: jax.Array, start: jax.Array,
               goal: jax.Array) -> jax.Array:  # fmt: skip
        """``f(frames[t] | start, goal)`` ``[T]`` for frames ``[T, H, W, C]`` and start and goal
        frames ``[H, W, C]`` (uint8 or float in [0, 1]; encoded in one call)."""
        if start.shape != frames.shape[1:] or goal.shape != frames.shape[1:]:
            raise ValueError(f"start {start.shape} and goal {goal.shape} must be frames of the "
                             f"shape {frames.shape[1:]}")  # fmt: skip
        images = jnp.concatenate([images_to_float(x) for x in (start[None], goal[None], frames)])
        f = self.features(params, images)  # [T + 2, D]
        return self.energy(params, f[0], f[1], f[2:])

    def chunk_values(self, params: Mapping[str, Any], chunk: jax.Array) -> jax.Array:
        """``f`` ``[L]`` of every frame of a chunk ``[L, H, W, C]``, from its first to its last."""
        return self.values(params, chunk, chunk[0], chunk[-1])

    def reward(self, params: Mapping[str, Any], frames: jax.Array, actions: jax.Array,
               goal: ProgressGoal) -> jax.Array:  # fmt: skip
        """The Reward interface: ``[T]`` progress of each frame towards ``goal.goal`` from
        ``goal.start``, minus ``action_cost·‖actions[t]‖²``.

        Args:
            params: ``{"encoder", "net"}`` parameters.
            frames: ``[T, H, W, C]``, uint8 or float in [0, 1].
            actions: ``[T, A]`` (m/s).
            goal: the start and goal frames.
        """
        if actions.ndim != 2 or actions.shape[0] != frames.shape[0]:
            raise ValueError(f"actions must be [T={frames.shape[0]}, A], got {actions.shape}")
        v = self.values(params, frames, goal.start, goal.goal)
        return v - self.config.action_cost * jnp.sum(jnp.square(actions), axis=-1)

    def example_loss(self, params: Mapping[str, Any], chunk: jax.Array, key: jax.Array,
                     length: jax.Array | None = None, turned: jax.Array | None = None,
                     turn: jax.Array | None = None) -> jax.Array:  # fmt: skip
        """Bradley–Terry loss of one chunk ``[L, H, W, C]`` (start = first, goal = last frame)
        over ``queries`` frames drawn without replacement by ``key`` (and the ``shift``).

        ``length`` (an int scalar, traced or not, in ``[2, L]``): only the first ``length``
        frames form the chunk (its goal is frame ``length - 1``; the frames after it are
        padding, e.g. from :func:`wpjax.data.sample_variable_windows`); it must be at least
        ``queries``, which must then be >= 2.

        ``turned`` ``[K, H, W, C]`` and ``turn`` ``[K]`` (both or neither): frames of the goal
        turned by yaw offsets of absolute value ``turn`` (rad); ``turn_weight`` times their
        Bradley–Terry loss, smaller ``turn`` preferred, is added (same start, goal and shift).
        """
        key_times, key_shift = jax.random.split(key)
        n = chunk.shape[0]
        k = n if self.config.queries == 0 else min(self.config.queries, n)
        if length is None:
            goal = chunk[-1:]
            times = jnp.arange(n) if k == n else jax.random.choice(key_times, n, (k,),
                                                                   replace=False)  # fmt: skip
        else:
            if self.config.queries == 0:
                raise ValueError("variable chunk lengths need ProgressConfig.queries >= 2")
            goal = jax.lax.dynamic_slice_in_dim(chunk, length - 1, 1)
            inside = (jnp.arange(n) < length).astype(jnp.float32)
            times = jax.random.choice(key_times, n, (k,), replace=False, p=inside / length)
        parts = [chunk[:1], goal, chunk[times]] + ([] if turned is None else [turned])
        images = images_to_float(jnp.concatenate(parts))
        images = random_shift(key_shift, images, self.config.shift)  # one offset per chunk
        f = self.features(params, images)
        v = self.energy(params, f[0], f[1], f[2:])
        loss = bradley_terry_loss(v[:k], times)
        if turned is None:
            return loss
        return loss + self.config.turn_weight * bradley_terry_loss(v[k:], -turn)

    def loss(self, params: Mapping[str, Any], batch: Mapping[str, jax.Array],
             key: jax.Array) -> jax.Array:  # fmt: skip
        """Mean Bradley–Terry loss of ``batch["frames"]`` uint8 ``[B, L, H, W, C]`` (chunks of
        :func:`wpjax.data.sample_windows`); ``key`` draws the query frames. An optional
        ``batch["length"]`` int ``[B]`` gives each chunk's own length (padded chunks of
        :func:`wpjax.data.sample_variable_windows`; see :meth:`example_loss`). Optional
        ``batch["turned"]`` uint8 ``[B, K, H, W, C]`` and ``batch["turn"]`` float ``[B, K]``
        (both or neither): each chunk's turned goals and their absolute yaw offsets (rad),
        the *turned goals* term of ``ProgressConfig.turns``."""
        frames = jnp.asarray(batch["frames"])
        c = self.config
        if frames.ndim != 5 or frames.shape[1] < 2 or frames.shape[-1] != c.frame_channels:
            raise ValueError(f"batch['frames'] must be [B, L >= 2, H, W, {c.frame_channels}], "
                             f"got {frames.dtype} {frames.shape}")  # fmt: skip
        b = frames.shape[0]
        extra = {}
        if "length" in batch:
            length = jnp.asarray(batch["length"])
            if length.shape != (b,) or not jnp.issubdtype(length.dtype, jnp.integer):
                raise ValueError(f"batch['length'] must be int [{b}], got "
                                 f"{length.dtype} {length.shape}")  # fmt: skip
            extra["length"] = length
        if ("turned" in batch) != ("turn" in batch):
            raise ValueError("batch['turned'] and batch['turn'] come together; got only "
                             f"{'turned' if 'turned' in batch else 'turn'}")  # fmt: skip
        if "turned" in batch:
            turned, turn = jnp.asarray(batch["turned"]), jnp.asarray(batch["turn"])
            if turned.ndim != 5 or turned.shape[0] != b or turned.shape[2:] != frames.shape[2:]:
                raise ValueError(f"batch['turned'] must be [{b}, K, *{frames.shape[2:]}], got "
                                 f"{turned.shape}")  # fmt: skip
            if turn.shape != turned.shape[:2]:
                raise ValueError(f"batch['turn'] must be {list(turned.shape[:2])}, got "
                                 f"{turn.shape}")  # fmt: skip
            extra.update(turned=turned, turn=turn)
        keys = jax.random.split(key, b)

        def one(chunk, k, kw):
            return self.example_loss(params, chunk, k, **kw)

        return jnp.mean(jax.vmap(one)(frames, keys, extra))


def _pure(params: Mapping[str, Any]) -> dict[str, Any]:
    return {k: nnx.to_pure_dict(v) if isinstance(v, nnx.State) else v for k, v in params.items()}


def save(path: str | os.PathLike, reward: ProgressReward, params: Mapping[str, Any],
         info: Mapping[str, Any] | None = None) -> None:  # fmt: skip
    """Inference checkpoint (``save_params``): the config under ``"progress"`` plus ``info``."""
    from wpjax import config as config_lib

    meta = {"progress": config_lib.to_dict(reward.config), **(info or {})}
    save_params(path, _pure(params), meta, overwrite=True)


def load(path: str | os.PathLike, encoder: EncodeFn | None = None,
         encoder_params: Any = None) -> tuple[ProgressReward, dict[str, Any], dict]:  # fmt: skip
    """``(reward, params, info)`` from :func:`save`'s directory (``<run>/params`` of
    ``train/progress.py``); an external encoder and params shaped like its own are passed again."""
    from wpjax import config as config_lib

    info = read_params_config(path)
    cfg = config_lib.from_dict(ProgressConfig, info["progress"])
    # Unsafe RBG: initialising only to get the structure (threefry compiles slowly on the CPU).
    reward, like = ProgressReward.create(cfg, jax.random.key(0, impl="unsafe_rbg"), encoder,
                                         encoder_params)  # fmt: skip
    loaded = load_params(path, _pure(like))
    params = {}
    for k, v in like.items():
        if isinstance(v, nnx.State):
            v = jax.tree.map(lambda x: x, v)
            nnx.replace_by_pure_dict(v, loaded[k])
            params[k] = v
        else:
            params[k] = loaded[k]
    return reward, params, info
