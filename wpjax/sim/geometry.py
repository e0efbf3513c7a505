"""Planar shape descriptions shared by the MuJoCo model builder, the renderer and the metrics.

Every shape in a wpjax scene is a *rounded box* in the plane of the board: a rectangle of
half-extents ``(hx, hy)`` inflated by ``radius``. A box has ``radius = 0``, a capsule lying
along its local x axis has ``hy = 0`` and half-length ``hx``, and a sphere (seen from above, a
disc) has ``hx = hy = 0``. One signed-distance formula then serves all shapes, which keeps the
renderer a single vectorised expression.

Coordinates: metres, board centred at the origin, x to the right and y up (image row 0 is the
largest y). Yaw is counter-clockwise from +x, in radians.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class Shape:
    """One rigid planar shape attached to a body.

    Attributes:
        kind: ``"box"``, ``"capsule"`` or ``"sphere"`` (the MuJoCo geom type it becomes).
        body: index of the body in the scene's object-body list, or -1 for the pusher.
        obj: index of the object it belongs to (for masks and contacts), -1 for the pusher.
        half: ``(hx, hy)`` half-extents of the core rectangle in metres.
        radius: rounding radius in metres.
        pos: ``(x, y)`` centre in the body frame.
        yaw: orientation in the body frame.
    """

    kind: str
    body: int
    obj: int
    half: tuple[float, float]
    radius: float
    pos: tuple[float, float] = (0.0, 0.0)
    yaw: float = 0.0

    @staticmethod
    def box(body: int, obj: int, hx: float, hy: float, pos=(0.0, 0.0), yaw=0.0) -> Shape:
        return Shape("box", body, obj, (hx, hy), 0.0, tuple(pos), yaw)

    @staticmethod
    def capsule(body: int, obj: int, half_length: float, radius: float, pos=(0.0, 0.0),
                yaw=0.0) -> Shape:
        return Shape("capsule", body, obj, (half_length, 0.0), radius, tuple(pos), yaw)

    @staticmethod
    def sphere(body: int, obj: int, radius: float, pos=(0.0, 0.0)) -> Shape:
        return Shape("sphere", body, obj, (0.0, 0.0), radius, tuple(pos), 0.0)

    def area(self) -> float:
        """Exact area of the rounded box in m²."""
        hx, hy = self.half
        r = self.radius
        return 4 * hx * hy + 4 * r * (hx + hy) + np.pi * r * r


@dataclasses.dataclass(frozen=True)
class ShapeTable:
    """Static per-shape arrays (NumPy, so they become jit constants)."""

    body: np.ndarray  # [S] int, -1 = pusher
    obj: np.ndarray  # [S] int, -1 = pusher
    half: np.ndarray  # [S, 2]
    radius: np.ndarray  # [S]
    pos: np.ndarray  # [S, 2] in the body frame
    yaw: np.ndarray  # [S]

    @staticmethod
    def from_shapes(shapes: list[Shape]) -> ShapeTable:
        return ShapeTable(
            body=np.array([s.body for s in shapes], np.int32),
            obj=np.array([s.obj for s in shapes], np.int32),
            half=np.array([s.half for s in shapes], np.float32).reshape(-1, 2),
            radius=np.array([s.radius for s in shapes], np.float32),
            pos=np.array([s.pos for s in shapes], np.float32).reshape(-1, 2),
            yaw=np.array([s.yaw for s in shapes], np.float32),
        )

    def __len__(self) -> int:
        return int(self.body.shape[0])


def rot2(yaw):
    """Rotation matrices for angles of any shape: ``[..., 2, 2]``."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.stack([jnp.stack([c, -s], -1), jnp.stack([s, c], -1)], -2)


def shape_world_poses(table: ShapeTable, body_poses, pusher_xy):
    """World poses of every shape.

    Args:
        table: the scene's shapes.
        body_poses: ``[n_bodies, 3]`` (x, y, yaw) of the object bodies.
        pusher_xy: ``[2]`` pusher centre.

    Returns:
        centres ``[S, 2]`` and yaws ``[S]``.
    """
    pusher_pose = jnp.concatenate([pusher_xy, jnp.zeros((1,), pusher_xy.dtype)])
    all_poses = jnp.concatenate([body_poses, pusher_pose[None]], axis=0)  # [n_bodies + 1, 3]
    idx = np.where(table.body < 0, all_poses.shape[0] - 1, table.body)
    bp = all_poses[idx]  # [S, 3]
    centres = bp[:, :2] + jnp.einsum("sij,sj->si", rot2(bp[:, 2]), jnp.asarray(table.pos))
    return centres, bp[:, 2] + jnp.asarray(table.yaw)


def rounded_box_sdf(points, centres, yaws, half, radius):
    """Signed distance from points to rounded boxes (negative inside).

    Args:
        points: ``[P, 2]`` query points in the world frame.
        centres: ``[S, 2]``; yaws: ``[S]``; half: ``[S, 2]``; radius: ``[S]``.

    Returns:
        ``[S, P]`` signed distances in metres.
    """
    rel = points[None, :, :] - centres[:, None, :]  # [S, P, 2]
    c, s = jnp.cos(yaws)[:, None], jnp.sin(yaws)[:, None]
    lx = c * rel[..., 0] + s * rel[..., 1]  # rotate into the shape frame (R^T p)
    ly = -s * rel[..., 0] + c * rel[..., 1]
    qx = jnp.abs(lx) - half[:, None, 0]
    qy = jnp.abs(ly) - half[:, None, 1]
    outside = jnp.sqrt(jnp.maximum(qx, 0.0) ** 2 + jnp.maximum(qy, 0.0) ** 2 + 1e-12) - 1e-6
    inside = jnp.minimum(jnp.maximum(qx, qy), 0.0)
    return outside + inside - radius[:, None]


def object_sdf(table: ShapeTable, n_objects: int, points, body_poses, pusher_xy):
    """Signed distance of points to each object (union of its shapes) and to the pusher.

    Returns:
        ``(d_obj [n_objects, P], d_pusher [P])``.
    """
    centres, yaws = shape_world_poses(table, body_poses, pusher_xy)
    d = rounded_box_sdf(points, centres, yaws, jnp.asarray(table.half),
                        jnp.asarray(table.radius))  # [S, P]
    big = jnp.float32(1e3)
    rows = []
    for o in range(n_objects):
        sel = np.asarray(table.obj == o)
        rows.append(jnp.min(jnp.where(sel[:, None], d, big), axis=0))
    d_pusher = jnp.min(jnp.where(np.asarray(table.obj < 0)[:, None], d, big), axis=0)
    return jnp.stack(rows), d_pusher
