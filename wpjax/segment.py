"""Colour-key segmentation and image-moment poses: object poses measured from frames with no
learned model (pure JAX; ``jit``/``vmap``-able; frames uint8 ``[H, W, 3]``, first view).

- :func:`colour_mask` gives each pixel's coverage by an object of a known colour. With a
  ``background`` colour (the default: the board's), a pixel is un-mixed as
  ``bg + alpha * (colour - bg)`` (the renderer's anti-aliased edges are exactly such blends), so
  the mask is fractional at edges and its sum is the object's area in pixels; pixels far from
  that line (walls, the pusher, other objects, and their blends with the background) are
  rejected by a soft gate on the residual relative to ``alpha`` (``tol``).
  With ``background=None`` it is a hard mask of pixels within ``tol`` of the colour.
- :func:`moment_pose` turns a mask into ``(x, y, yaw, area)`` in world units (metres, radians,
  m²) through the camera: pixel ``(col, row)`` has its centre at ``(col + 0.5, row + 0.5)``;
  image row 0 is the camera's top (+y up for the default camera). The position is the mask's
  centroid (first moments), which is the pose position for bodies whose frame is their centre
  of mass (all of this package's bodies, the T included).
- Yaw follows :meth:`wpjax.sim.scene.Scene.poses` for push-T: yaw 0 has the stem pointing +y
  from the crossbar; yaw rotates the body counter-clockwise. The stem axis is the principal
  (major) axis of the second central moments (the T's variance along its stem, ~1214 mm², is
  larger than across it, ~718 mm²), which fixes yaw modulo pi; the third moment along that axis
  resolves the rest: the T's mass is concentrated near the crossbar with a long tail along the
  stem, so the skew is positive along the direction from the crossbar to the stem's end.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from wpjax.sim import scenes
from wpjax.sim.metrics import pose_errors, wrap_angle
from wpjax.sim.render import Camera

__all__ = ["colour_mask", "moment_pose", "pose_errors", "t_pose_from_frame"]


def colour_mask(
    frame: jax.Array,
    colour,
    tol: float = 0.25,
    background=scenes.BACKGROUND,
) -> jax.Array:
    """Coverage ``[H, W]`` in [0, 1] of pixels by an object of ``colour``.

    Args:
        frame: uint8 (or float in [0, 1]) ``[H, W, 3]``.
        colour: RGB in [0, 1].
        tol: with ``background``, the distance from the background–colour line, relative to
            the distance along it (``alpha * |colour - bg|``), at which the soft gate reaches 0
            (it is 1 below ``tol / 2``); without, the hard radius (RGB in [0, 1]) around
            ``colour``.
        background: RGB in [0, 1] that edge pixels blend with, or None for a hard mask.
    """
    x = jnp.asarray(frame)
    x = x.astype(jnp.float32) / 255.0 if x.dtype == jnp.uint8 else x.astype(jnp.float32)
    x = x[..., :3]
    c = jnp.asarray(colour, jnp.float32)
    if background is None:
        return (jnp.linalg.norm(x - c, axis=-1) < tol).astype(jnp.float32)
    bg = jnp.asarray(background, jnp.float32)
    d = c - bg
    alpha = jnp.clip(jnp.sum((x - bg) * d, -1) / jnp.sum(d * d), 0.0, 1.0)
    resid = jnp.linalg.norm(x - (bg + alpha[..., None] * d), axis=-1)
    # Residual relative to the distance moved along the line (less 8-bit rounding slack): a
    # blend of the background with another colour (a wall, the pusher) has a residual that
    # grows with its alpha, so it is rejected at any coverage.
    rel = jnp.maximum(resid - 2.0 / 255.0, 0.0) / (tol * alpha * jnp.linalg.norm(d) + 1e-6)
    gate = jnp.clip(2.0 - 2.0 * rel, 0.0, 1.0)  # 1 up to tol / 2, 0 from tol
    return alpha * gate


def moment_pose(mask: jax.Array, camera: Camera, resolution: int) -> jax.Array:
    """``(x, y, yaw, area)`` ``[4]`` of a mask ``[H, W]`` (``H = W = resolution``).

    ``x, y``: centroid in metres; ``yaw``: of the stem axis, push-T convention (see the module
    docstring; for other shapes it is the major principal axis' angle minus pi/2, its sign set
    by the third moment); ``area``: m². An empty mask gives NaN position and yaw, area 0.
    """
    pts = jnp.asarray(camera.pixel_points(resolution))  # [H*W, 2] world pixel centres
    w = jnp.asarray(mask, jnp.float32).reshape(-1)
    m0 = jnp.sum(w)
    safe = jnp.where(m0 > 0, m0, 1.0)
    c = jnp.sum(w[:, None] * pts, 0) / safe
    r = pts - c
    mu20 = jnp.sum(w * r[:, 0] ** 2) / safe
    mu02 = jnp.sum(w * r[:, 1] ** 2) / safe
    mu11 = jnp.sum(w * r[:, 0] * r[:, 1]) / safe
    phi = 0.5 * jnp.arctan2(2.0 * mu11, mu20 - mu02)  # major axis angle from +x, mod pi
    axis = jnp.stack([jnp.cos(phi), jnp.sin(phi)])
    skew = jnp.sum(w * (r @ axis) ** 3)
    phi = jnp.where(skew >= 0, phi, phi + jnp.pi)  # axis now points from crossbar to stem end
    yaw = wrap_angle(phi - 0.5 * jnp.pi)  # yaw 0: stem along +y
    ok = m0 > 0
    area = m0 * camera.pixel_size(resolution) ** 2
    pose = jnp.where(ok, jnp.stack([c[0], c[1], yaw]), jnp.nan)
    return jnp.concatenate([pose, area[None]])


def t_pose_from_frame(
    scene, frame: jax.Array, tol: float = 0.25, min_coverage: float = 0.0
) -> jax.Array:
    """The push-T T's ``(x, y, yaw, area)`` ``[4]`` measured in ``frame`` (``[H, W, 3·V]``,
    the first view, ``scene.cameras[0]``).

    ``min_coverage``: pixels that :func:`colour_mask` covers by no more than this are left out
    (the others keep their fractional coverage). On rendered frames 0.2 changes little (40
    random poses at 64 px: largest yaw error 0.023 rad instead of 0.013), but a generated
    frame can carry a faint tint of the T's colour over many pixels (the shipped world model
    sampled with one Euler step does), which the full soft mask weighs in; since the T's
    second moments differ by less than a factor of two (1214 against 718 mm²), a little
    weight far from the T can turn the measured axis or flip the sign of its third moment."""
    mask = colour_mask(jnp.asarray(frame)[..., :3], scenes.OBJECT_COLOURS["t"], tol)
    mask = jnp.where(mask > min_coverage, mask, 0.0)
    return moment_pose(mask, scene.cameras[0], scene.config.resolution)
