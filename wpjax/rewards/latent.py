"""Latent-distance reward: ``r_t = r_a(a_t) − α·d(f(s_t), f(goal))``, optionally on masked images.

``f`` is any image encoder with the interface of :mod:`wpjax.rewards.encoders`,
``encode(params, images [B, H, W, C]) -> [B, D]`` (the in-project :func:`conv_encoder
<wpjax.rewards.encoders.conv_encoder>`, :func:`wpjax.rewards.dinov2.encoder`, ...).

- ``d`` is ``"l2"`` (``sqrt(‖Δ‖² + ε²) − ε``: the Euclidean distance, 0 at the goal, smooth
  there, so gradients stay finite) or ``"cosine"`` (``1 − cos``, with the norms floored at ε).
- ``r_a(a) = −action_weight · ‖a‖²``: a smooth penalty on the commanded velocity (m/s).
- Masking (``masked=True``): every frame (and a goal image) is replaced by its objects alone,
  ``m·x + (1 − m)·fill`` with ``m`` the union of the object masks and ``fill`` the board's
  colour, so the pusher, the walls and anything else the segmenter does not call an object are
  invisible to the encoder. Masks come from a pluggable :data:`Segmenter` (``frames -> masks``):
  :func:`colour_segmenter` keys the scene's object colours (:func:`wpjax.segment.colour_mask`),
  which is exact for simulator frames and fine for generated ones. For simulator frames with a
  known state, the renderer's masks can be used instead: ``mask_frames(frames,
  vmap(scene.masks)(states))`` and an unmasked reward.
- Gradients: the masks are constants (``stop_gradient``): a colour key, hard or soft, is not a
  useful function to differentiate, and a learned segmenter may not be differentiable at all.
  Gradients with respect to frames flow through the kept pixels (zero through the filled ones)
  and are finite everywhere, the goal included.

Images are uint8 in [0, 255] or float in [0, 1] (the renderer's ``render_float``, DINOv2's
convention; a world model's uint8 frames can be passed as they are). The reward follows DESIGN
§3: ``reward(params, frames [T, H, W, C], actions [T, A], goal) -> [T]``, pure, jit/vmap-able.
Step ``t`` scores ``frames[t]`` with ``actions[t]``: pass the frames that the actions led to.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from wpjax.segment import colour_mask
from wpjax.sim import scenes

Segmenter = Callable[[jax.Array], jax.Array]
"""``segment(frames [T, H, W, 3·V]) -> masks``: ``[T, n_objects, H, W]`` in [0, 1] for one view,
``[T, V, n_objects, H, W]`` for V views (the layout :func:`mask_frames` reads)."""


def images_to_float(images: jax.Array) -> jax.Array:
    """uint8 images → float32 in [0, 1]; float images are cast (taken as already in [0, 1])."""
    images = jnp.asarray(images)
    if images.dtype == jnp.uint8:
        return images.astype(jnp.float32) / 255.0
    if not jnp.issubdtype(images.dtype, jnp.floating):
        raise ValueError(f"images must be uint8 or float in [0, 1], got dtype {images.dtype}")
    return images.astype(jnp.float32)


def colour_segmenter(colours: Sequence[Sequence[float]], tol: float = 0.25) -> Segmenter:
    """A segmenter that colour-keys each object (:func:`wpjax.segment.colour_mask`, soft, with
    the board's background) in every view.

    Args:
        colours: RGB in [0, 1] of each object, in the scene's object order.
        tol: the colour key's tolerance.
    """
    cols = [tuple(float(v) for v in c) for c in colours]
    if not cols or any(len(c) != 3 for c in cols):
        raise ValueError(f"colours must be a non-empty list of RGB triples, got {colours}")

    def segment(frames: jax.Array) -> jax.Array:
        frames = jnp.asarray(frames)
        if frames.ndim != 4 or frames.shape[-1] % 3:
            raise ValueError(f"segmenter frames must be [T, H, W, 3·V], got {frames.shape}")
        views = frames.shape[-1] // 3
        per_view = [jnp.stack([colour_mask(frames[..., 3 * v:3 * v + 3], c, tol) for c in cols],
                              axis=1) for v in range(views)]  # V × [T, n, H, W]
        return per_view[0] if views == 1 else jnp.stack(per_view, axis=1)

    return segment


def scene_segmenter(object_names: Sequence[str], tol: float = 0.25) -> Segmenter:
    """:func:`colour_segmenter` for a scene's objects (``scene.object_names``, e.g. ``("t",)``)."""
    unknown = [n for n in object_names if n not in scenes.OBJECT_COLOURS]
    if unknown:
        raise ValueError(f"no colour known for objects {unknown}; known: "
                         f"{sorted(scenes.OBJECT_COLOURS)}")
    return colour_segmenter([scenes.OBJECT_COLOURS[n] for n in object_names], tol)


def mask_frames(frames: jax.Array, masks: jax.Array, fill=scenes.BACKGROUND) -> jax.Array:
    """Frames showing only the masked objects: ``m·x + (1 − m)·fill``, float in [0, 1].

    Args:
        frames: ``[T, H, W, 3·V]``, uint8 or float in [0, 1].
        masks: ``[T, n_objects, H, W]`` (one view) or ``[T, V, n_objects, H, W]``, in [0, 1];
            ``m`` is their union (sum clipped to 1). Treated as constants (no gradient).
        fill: RGB in [0, 1] of the removed pixels (default: the board).

    Returns:
        float32 ``[T, H, W, 3·V]``.
    """
    x = images_to_float(frames)
    t, h, w, c = x.shape
    v = c // 3
    m = jax.lax.stop_gradient(jnp.asarray(masks, jnp.float32))
    if m.ndim == 4 and v == 1:
        m = m[:, None]
    if m.shape[:2] != (t, v) or m.shape[3:] != (h, w) or m.ndim != 5:
        raise ValueError(f"masks must be [T, n_objects, H, W] or [T, V, n_objects, H, W] for "
                         f"frames {tuple(x.shape)}, got {tuple(jnp.shape(masks))}")
    union = jnp.clip(jnp.sum(m, axis=2), 0.0, 1.0)  # [T, V, H, W]
    union = jnp.repeat(jnp.moveaxis(union, 1, -1), 3, axis=-1)  # [T, H, W, 3·V]
    f = jnp.tile(jnp.asarray(fill, jnp.float32), v)
    return union * x + (1.0 - union) * f


def l2_distance(a: jax.Array, b: jax.Array, eps: float = 1e-6) -> jax.Array:
    """``sqrt(‖a − b‖² + ε²) − ε`` over the last axis (0 when equal, smooth there)."""
    return jnp.sqrt(jnp.sum(jnp.square(a - b), axis=-1) + eps**2) - eps


def cosine_distance(a: jax.Array, b: jax.Array, eps: float = 1e-6) -> jax.Array:
    """``1 − a·b / (‖a‖‖b‖)`` over the last axis, norms floored at ε (in [0, 2])."""
    na = jnp.sqrt(jnp.sum(jnp.square(a), -1) + eps**2)
    nb = jnp.sqrt(jnp.sum(jnp.square(b), -1) + eps**2)
    return 1.0 - jnp.sum(a * b, axis=-1) / (na * nb)


DISTANCES = {"l2": l2_distance, "cosine": cosine_distance}


class ObjectGoal(NamedTuple):
    """A masked reward's goal together with the objects it is about.

    ``select`` ``[n_objects]`` (in [0, 1], the segmenter's object order) weights each object's
    mask before the union, so an object with weight 0 is filled like the background in the
    frames and in the goal image: which objects matter becomes data, not a new reward (one
    compiled planner serves every choice, e.g. push-cubes' "move this cube" problems in one
    batch). A one-hot ``select`` gives exactly the reward built with that object's segmenter
    alone. ``goal`` is what :class:`LatentReward` takes otherwise (image(s) or embeddings;
    embeddings must come from :meth:`LatentReward.embed` with the same ``select``).
    """

    goal: Any
    select: Any


@dataclasses.dataclass(frozen=True)
class LatentRewardConfig:
    """Settings of :func:`latent_reward`.

    Attributes:
        alpha: weight α of the latent distance.
        distance: ``"l2"`` or ``"cosine"``.
        action_weight: weight of ``r_a(a) = −action_weight·‖a‖²`` (actions in m/s).
        masked: encode object-masked images (needs a segmenter).
        eps: smoothing ε of the distances.
    """

    alpha: float = 1.0
    distance: str = "l2"
    action_weight: float = 0.0
    masked: bool = False
    eps: float = 1e-6

    def __post_init__(self) -> None:
        if self.distance not in DISTANCES:
            raise ValueError(f"distance must be one of {sorted(DISTANCES)}, got {self.distance!r}")
        if self.alpha < 0 or self.action_weight < 0 or self.eps <= 0:
            raise ValueError("alpha and action_weight must be >= 0 and eps > 0")


@dataclasses.dataclass(frozen=True, eq=False)
class LatentReward:
    """The reward of the module docstring; build it with :func:`latent_reward`.

    ``goal`` may be one image ``[H, W, C]``, one image per step ``[T, H, W, C]`` (e.g. the
    states of a plan to follow), or their embeddings from :meth:`embed`, ``[D]`` or ``[T, D]``
    (compute them once when the goal is fixed). A goal image is masked like the frames.
    Wrapped in an :class:`ObjectGoal`, the goal also chooses which objects the masks keep.
    """

    encode: Callable[[Any, jax.Array], jax.Array]
    config: LatentRewardConfig
    segmenter: Segmenter | None = None

    def embed(self, params: Any, frames: jax.Array, select: jax.Array | None = None) -> jax.Array:
        """Embeddings ``[T, D]`` of frames ``[T, H, W, C]`` (masked if ``config.masked``;
        ``select`` ``[n_objects]`` weights the objects' masks, see :class:`ObjectGoal`)."""
        frames = jnp.asarray(frames)
        if frames.ndim != 4:
            raise ValueError(f"frames must be [T, H, W, C], got {frames.shape}")
        x = images_to_float(frames)
        if self.config.masked:
            masks = self.segmenter(x)
            if select is not None:
                select = jnp.asarray(select, jnp.float32)
                n = masks.shape[-3]
                if select.shape != (n,):
                    raise ValueError(f"select must be [n_objects] = [{n}] (the segmenter's "
                                     f"objects), got shape {select.shape}")
                masks = masks * select[:, None, None]
            x = mask_frames(x, masks)
        elif select is not None:
            raise ValueError("select (an ObjectGoal) needs a masked reward (masked=True)")
        return self.encode(params, x)

    def distance(self, params: Any, frames: jax.Array, goal: jax.Array) -> jax.Array:
        """``d(f(frames[t]), f(goal))`` ``[T]`` (see the class docstring for ``goal``)."""
        select = None
        if isinstance(goal, ObjectGoal):
            goal, select = goal
        z = self.embed(params, frames, select)  # [T, D]
        goal = jnp.asarray(goal)
        if goal.ndim in (3, 4):
            zg = self.embed(params, goal if goal.ndim == 4 else goal[None], select)
        elif goal.ndim in (1, 2):
            zg = goal
        else:
            raise ValueError(f"goal must be an image [H, W, C], images [T, H, W, C] or "
                             f"embeddings [D] / [T, D], got shape {goal.shape}")
        if zg.shape[-1] != z.shape[-1] or (zg.ndim == 2 and zg.shape[0] not in (1, z.shape[0])):
            raise ValueError(f"goal embeddings {zg.shape} do not match frame embeddings {z.shape}")
        return DISTANCES[self.config.distance](z, zg.astype(z.dtype), self.config.eps)

    def __call__(self, params: Any, frames: jax.Array, actions: jax.Array,
                 goal: jax.Array) -> jax.Array:
        """Rewards ``[T]`` of frames ``[T, H, W, C]`` reached with actions ``[T, A]``."""
        actions = jnp.asarray(actions, jnp.float32)
        if actions.ndim != 2 or actions.shape[0] != jnp.shape(frames)[0]:
            raise ValueError(f"actions must be [T, A] with T = {jnp.shape(frames)[0]} frames, "
                             f"got {actions.shape}")
        c = self.config
        r_a = -c.action_weight * jnp.sum(jnp.square(actions), axis=-1)
        return r_a - c.alpha * self.distance(params, frames, goal)


def latent_reward(encode: Callable[[Any, jax.Array], jax.Array],
                  config: LatentRewardConfig = LatentRewardConfig(),
                  segmenter: Segmenter | None = None) -> LatentReward:
    """The latent-distance reward ``reward(params, frames, actions, goal) -> [T]``.

    Args:
        encode: ``encode(params, images [B, H, W, C]) -> [B, D]``; ``params`` of the reward
            are the encoder's.
        config: α, distance, action weight, masking.
        segmenter: ``frames -> masks`` (:data:`Segmenter`), required when ``config.masked``.
    """
    if config.masked and segmenter is None:
        raise ValueError("a masked latent reward needs a segmenter (e.g. "
                         "scene_segmenter(scene.object_names))")
    return LatentReward(encode, config, segmenter)


def spearman(x, y) -> float:
    """Spearman rank correlation of two 1-D sequences (ties get their average rank); NaN if
    either is constant."""
    x, y = np.asarray(x, np.float64).ravel(), np.asarray(y, np.float64).ravel()
    if x.shape != y.shape or x.size < 2:
        raise ValueError(f"spearman needs two sequences of equal length >= 2, got {x.shape}, "
                         f"{y.shape}")

    def ranks(v):
        r = np.empty(v.size)
        r[np.argsort(v, kind="stable")] = np.arange(v.size)
        _, inv, counts = np.unique(v, return_inverse=True, return_counts=True)
        return np.bincount(inv, r)[inv] / counts[inv]

    rx, ry = ranks(x) - (x.size - 1) / 2, ranks(y) - (y.size - 1) / 2
    den = np.sqrt(np.sum(rx * rx) * np.sum(ry * ry))
    return float(np.sum(rx * ry) / den) if den > 0 else float("nan")


__all__ = [
    "DISTANCES",
    "LatentReward",
    "LatentRewardConfig",
    "ObjectGoal",
    "Segmenter",
    "colour_segmenter",
    "cosine_distance",
    "images_to_float",
    "l2_distance",
    "latent_reward",
    "mask_frames",
    "scene_segmenter",
    "spearman",
]
