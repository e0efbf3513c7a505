"""Top-down camera in JAX: anti-aliased signed-distance rasterisation of the scene's shapes.

A pixel's coverage by a shape is ``clip(0.5 - d / p, 0, 1)`` with ``d`` the signed distance
from the pixel centre to the shape and ``p`` the pixel size: a one-pixel linear ramp across each
edge, exact in area for straight edges. Layers are composited back to front: board, walls,
objects (in object order), pusher. Everything is a pure function of body poses, so it runs
inside ``jit``/``vmap`` on the accelerator and is differentiable in the float output.

Image convention: ``[H, W, 3 * n_views]``; row 0 is the camera's top (largest y for the default
camera), column 0 its left (smallest x).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from wpjax.sim import scenes
from wpjax.sim.geometry import ShapeTable, object_sdf


@dataclasses.dataclass(frozen=True)
class Camera:
    """An orthographic top-down camera: the square of half-width ``half`` around ``centre``,
    rotated by ``yaw`` (the image's up direction is the camera frame's +y)."""

    centre: tuple[float, float] = (0.0, 0.0)
    half: float = 0.256
    yaw: float = 0.0

    def pixel_points(self, resolution: int) -> np.ndarray:
        """World coordinates of the pixel centres, ``[H * W, 2]`` in row-major order."""
        n = resolution
        u = (np.arange(n) + 0.5) / n * 2.0 - 1.0  # [-1, 1] left to right
        xs, ys = np.meshgrid(u * self.half, -u * self.half)  # row 0 = top
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        wx = self.centre[0] + c * xs - s * ys
        wy = self.centre[1] + s * xs + c * ys
        return np.stack([wx.ravel(), wy.ravel()], -1).astype(np.float32)

    def pixel_size(self, resolution: int) -> float:
        return 2.0 * self.half / resolution

    def to_pixels(self, xy, resolution: int):
        """Continuous image coordinates ``[..., 2]`` = (column, row) of world points
        ``[..., 2]``; pixel ``(i, j)`` spans ``[i, i + 1) x [j, j + 1)``."""
        xy = jnp.asarray(xy)
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        rx = xy[..., 0] - self.centre[0]
        ry = xy[..., 1] - self.centre[1]
        lx = c * rx + s * ry
        ly = -s * rx + c * ry
        col = (lx / self.half + 1.0) * 0.5 * resolution
        row = (1.0 - ly / self.half) * 0.5 * resolution
        return jnp.stack([col, row], -1)


def default_cameras(cfg: scenes.SceneConfig) -> tuple[Camera, ...]:
    cams = [Camera((0.0, 0.0), cfg.view_half, 0.0)]
    if cfg.n_views >= 2:
        cams.append(Camera((0.0, 0.0), 0.2, np.pi))
    if cfg.n_views > 2:
        raise ValueError(f"n_views must be 1 or 2, got {cfg.n_views}")
    return tuple(cams)


def coverage(d, pixel_size: float):
    """Anti-aliased coverage of a pixel whose centre is at signed distance ``d``."""
    return jnp.clip(0.5 - d / pixel_size, 0.0, 1.0)


@dataclasses.dataclass(frozen=True)
class Renderer:
    """Renders one scene's cameras from body poses (static; hashable by identity)."""

    table: ShapeTable
    n_objects: int
    object_colours: np.ndarray  # [n_objects, 3]
    board_half: float
    cameras: tuple[Camera, ...]
    resolution: int

    def layers(self, body_poses, pusher_xy, camera: Camera):
        """Per-pixel coverages for one camera.

        Returns:
            ``(objects [n_objects, P], pusher [P], walls [P])`` with ``P = H * W``.
        """
        pts = jnp.asarray(camera.pixel_points(self.resolution))
        ps = camera.pixel_size(self.resolution)
        d_obj, d_pusher = object_sdf(self.table, self.n_objects, pts, body_poses, pusher_xy)
        d_wall = self.board_half - jnp.max(jnp.abs(pts), axis=-1)
        return coverage(d_obj, ps), coverage(d_pusher, ps), coverage(d_wall, ps)

    def render_float(self, body_poses, pusher_xy):
        """Float image in [0, 1], ``[H, W, 3 * n_views]``; differentiable in the poses."""
        views = []
        bg = jnp.asarray(scenes.BACKGROUND, jnp.float32)
        for cam in self.cameras:
            a_obj, a_push, a_wall = self.layers(body_poses, pusher_xy, cam)
            img = bg[None, :] * (1.0 - a_wall[:, None]) + jnp.asarray(scenes.WALL) * a_wall[:, None]
            for o in range(self.n_objects):
                a = a_obj[o][:, None]
                img = img * (1.0 - a) + jnp.asarray(self.object_colours[o]) * a
            a = a_push[:, None]
            img = img * (1.0 - a) + jnp.asarray(scenes.PUSHER) * a
            views.append(img.reshape(self.resolution, self.resolution, 3))
        return jnp.concatenate(views, axis=-1)

    def render(self, body_poses, pusher_xy):
        """uint8 image ``[H, W, 3 * n_views]``."""
        img = self.render_float(body_poses, pusher_xy)
        return jnp.round(jnp.clip(img, 0.0, 1.0) * 255.0).astype(jnp.uint8)

    def masks(self, body_poses, pusher_xy, amodal: bool = False, view: int = 0):
        """Object coverages ``[n_objects, H, W]`` in [0, 1] for one camera; visible (occluded
        by the pusher) unless ``amodal``."""
        a_obj, a_push, _ = self.layers(body_poses, pusher_xy, self.cameras[view])
        if not amodal:
            a_obj = a_obj * (1.0 - a_push[None])
        return a_obj.reshape(self.n_objects, self.resolution, self.resolution)
