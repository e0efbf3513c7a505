"""Labelled images for the pose tracker: random valid poses rendered by the scene, in JAX.

The tracker is trained on an *independent* simulated dataset, not on play data: every example
is a fresh random configuration (objects anywhere on the board at any yaw, the pusher free or
touching an object), turned into a :class:`~wpjax.sim.SimState` with
:meth:`~wpjax.sim.Scene.state_from_poses`, labelled with :meth:`~wpjax.sim.Scene.poses` and
drawn with :meth:`~wpjax.sim.Scene.render` — the same functions that label and draw the play
data. Nothing is stored: examples are generated on the fly inside the jitted training step
(``vmap`` over per-example keys; ≈10k frames/s at 64×64 on a 2-core CPU, a few per cent of
a training step), so the tracker never sees the same image twice. An example is a pure
function of its key (:func:`example_keys`: a stream number and a 32-bit seed), so the
held-out sets are fixed and reproducible.

Valid poses (:func:`poses_valid`):

- every object lies inside the board: the corners of each shape's bounding rectangle (rounded
  shapes inflated by their radius) are within ``board_half - wall_margin`` of the centre, so,
  unlike :meth:`~wpjax.sim.Scene.reset`, objects may touch the walls (play data pushes the T
  against them);
- no two objects overlap (separating-axis test on those rectangles; push-T has a single T, so
  this only matters for the cubes);
- the pusher is inside the board and its surface is at least ``contact_gap[0]`` from every
  object (a slightly negative bound admits the millimetre penetrations of real contacts).

Pusher (:func:`sample_pusher`): with probability ``contact_prob`` it touches a random object
(a random start point within 12 cm of the object's centre is projected onto the level set
``sdf = pusher_radius + gap``, ``gap ~ U(contact_gap)``, by Newton steps on the object's signed
distance), otherwise it is uniform over the free board. A contact placement that is invalid
(outside the board, inside another object) falls back to the free one.

Poses are drawn by rejection: ``tries`` candidates at once, the first valid one is kept.

Only push-T and push-cubes: a chain's links are indistinguishable end to end, so per-body poses
cannot be read from an image (:data:`YAW_PERIODS` lists the supported scenes).
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from wpjax.sim.geometry import object_sdf, shape_world_poses
from wpjax.world_model import frames_to_float

if TYPE_CHECKING:  # MuJoCo is needed to make training data, not to use a trained tracker
    from wpjax.sim import Scene

TRAIN_STREAM, HELD_OUT_STREAM, EVAL_STREAM = 0, 1, 2  # key streams (:func:`example_keys`)

# Yaw period (radians) of each body: the image of a body looks the same after this turn.
YAW_PERIODS: dict[str, tuple[float, ...]] = {
    "push_t": (2 * math.pi,),
    "push_cubes": (math.pi / 2,) * 3,
}


@dataclasses.dataclass(frozen=True)
class TrackerDataConfig:
    """How the synthetic training images are drawn.

    Attributes:
        contact_prob: probability that the pusher touches an object.
        contact_gap: range (m) of the gap between the pusher's surface and an object it
            touches; the lower end is also the closest the pusher may come to any object.
        wall_margin: objects stay this far (m) inside the walls (0: they may touch them).
        tries: rejection-sampling candidates per example (poses and free pusher).
        noise_std: std of Gaussian pixel noise added to the float frames in [-1, 1] during
            training (robustness to generated frames; 0 disables).
    """

    contact_prob: float = 0.5
    contact_gap: tuple[float, float] = (-0.002, 0.004)
    wall_margin: float = 0.0
    tries: int = 32
    noise_std: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.contact_prob <= 1.0:
            raise ValueError(f"contact_prob must lie in [0, 1], got {self.contact_prob}")
        if self.contact_gap[0] > self.contact_gap[1]:
            raise ValueError(f"contact_gap must be (low, high), got {self.contact_gap}")
        if self.tries < 1 or self.noise_std < 0 or self.wall_margin < 0:
            raise ValueError("tries must be >= 1, noise_std and wall_margin >= 0")


@functools.lru_cache(maxsize=8)
def tracker_scene(name: str, resolution: int, n_views: int = 1) -> Scene:
    """The scene whose renderer makes (and whose frames the tracker reads), cached."""
    if name not in YAW_PERIODS:
        raise ValueError(
            f"the pose tracker supports scenes {sorted(YAW_PERIODS)}, got {name!r} (a chain's "
            "links look alike end to end, so their poses cannot be read from an image)"
        )
    from wpjax.sim import make_scene

    return make_scene(name, resolution=resolution, n_views=n_views)


def example_keys(seeds: jax.Array, stream: int) -> jax.Array:
    """One key per example from ``uint32 [B]`` seeds; streams keep data sets apart
    (:data:`TRAIN_STREAM`, the run's :data:`HELD_OUT_STREAM`, ``eval/tracker.py``'s
    :data:`EVAL_STREAM`)."""
    base = jax.random.fold_in(jax.random.key(0), stream)
    return jax.vmap(lambda s: jax.random.fold_in(base, s))(jnp.asarray(seeds, jnp.uint32))


# --------------------------------------------------------------------------- validity


def _object_rects(scene: Scene, body_poses):
    """Centres ``[S, 2]``, yaws ``[S]`` and inflated half-extents ``[S, 2]`` of the object
    shapes (the pusher's excluded), and their object indices (numpy ``[S]``)."""
    t = scene.table
    centres, yaws = shape_world_poses(t, body_poses, jnp.zeros(2, body_poses.dtype))
    sel = np.asarray(t.obj) >= 0
    half = jnp.asarray(t.half[sel] + t.radius[sel, None])
    return centres[sel], yaws[sel], half, np.asarray(t.obj)[sel]


def _axes(yaw):
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.stack([jnp.stack([c, s], -1), jnp.stack([-s, c], -1)], -2)  # [..., 2, 2] rows


def objects_inside(scene: Scene, body_poses, margin: float = 0.0):
    """Whether every object shape lies within ``board_half - margin`` of the centre."""
    centres, yaws, half, _ = _object_rects(scene, body_poses)
    signs = jnp.asarray([[1, 1], [1, -1], [-1, 1], [-1, -1]], centres.dtype)
    ax = _axes(yaws)  # [S, 2, 2]
    corners = centres[:, None] + jnp.einsum("kd,sd,sdj->skj", signs, half, ax)  # [S, 4, 2]
    return jnp.all(jnp.abs(corners) <= scene.config.board_half - margin)


def objects_disjoint(scene: Scene, body_poses):
    """Whether no two shapes of different objects overlap (separating-axis test)."""
    centres, yaws, half, obj = _object_rects(scene, body_poses)
    pairs = [(i, j) for i, j in itertools.combinations(range(len(obj)), 2) if obj[i] != obj[j]]
    if not pairs:
        return jnp.bool_(True)
    i, j = (np.array(p) for p in zip(*pairs, strict=True))
    ax = _axes(yaws)  # [S, 2, 2]
    test = jnp.concatenate([ax[i], ax[j]], axis=1)  # [P, 4, 2] candidate separating axes

    def radius(k):  # projection half-length of rectangles k onto the test axes, [P, 4]
        return jnp.sum(half[k][:, None, :] * jnp.abs(jnp.einsum("pad,pkd->pak", test, ax[k])), -1)

    gap = jnp.abs(jnp.einsum("pad,pd->pa", test, centres[j] - centres[i]))
    return ~jnp.any(jnp.all(gap <= radius(i) + radius(j), axis=-1))


def pusher_clearance(scene: Scene, body_poses, pusher_xy):
    """Gap (m) between the pusher's surface and the nearest object (negative: overlap)."""
    d, _ = object_sdf(scene.table, scene.n_objects, pusher_xy[None], body_poses, pusher_xy)
    return jnp.min(d[:, 0]) - scene.config.pusher_radius


def pusher_inside(scene: Scene, pusher_xy):
    """Whether the pusher disc lies inside the walls."""
    return jnp.all(jnp.abs(pusher_xy) <= scene.config.board_half - scene.config.pusher_radius)


def poses_valid(scene: Scene, config: TrackerDataConfig, body_poses, pusher_xy):
    """Whether a configuration is one :func:`sample_example` may produce (module docstring)."""
    return (objects_inside(scene, body_poses, config.wall_margin)
            & objects_disjoint(scene, body_poses)
            & pusher_inside(scene, pusher_xy)
            & (pusher_clearance(scene, body_poses, pusher_xy) >= config.contact_gap[0] - 1e-5))


# --------------------------------------------------------------------------- sampling


def sample_body_poses(scene: Scene, config: TrackerDataConfig, key):
    """Random valid object poses ``[n_bodies, 3]``: positions uniform over the board, yaws
    uniform in [-pi, pi), the first of ``tries`` candidates that passes the checks."""
    k_xy, k_yaw = jax.random.split(key)
    n, b = scene.n_bodies, scene.config.board_half
    xy = jax.random.uniform(k_xy, (config.tries, n, 2), minval=-b, maxval=b)
    yaw = jax.random.uniform(k_yaw, (config.tries, n, 1), minval=-jnp.pi, maxval=jnp.pi)
    cand = jnp.concatenate([xy, yaw], -1)

    def ok(p):
        return objects_inside(scene, p, config.wall_margin) & objects_disjoint(scene, p)

    return cand[jnp.argmax(jax.vmap(ok)(cand))]


def _project_to_contact(scene: Scene, body_poses, obj, start, target, steps: int = 4):
    """Newton steps moving ``start [2]`` onto ``sdf_obj = target``."""

    def sdf(p):
        d, _ = object_sdf(scene.table, scene.n_objects, p[None], body_poses, p)
        return d[obj, 0]

    def step(_, p):
        d, g = jax.value_and_grad(sdf)(p)
        return p - (d - target) * g / jnp.maximum(jnp.sum(g * g), 1e-6)

    return jax.lax.fori_loop(0, steps, step, start)


def sample_pusher(scene: Scene, config: TrackerDataConfig, key, body_poses):
    """A pusher centre ``[2]`` for objects at ``body_poses`` (module docstring)."""
    k_free, k_mode, k_obj, k_dir, k_rad, k_gap = jax.random.split(key, 6)
    r, lo, hi = scene.config.pusher_radius, *config.contact_gap
    lim = scene.config.board_half - r
    cand = jax.random.uniform(k_free, (config.tries, 2), minval=-lim, maxval=lim)
    gaps = jax.vmap(lambda p: pusher_clearance(scene, body_poses, p))(cand)
    free = cand[jnp.argmax(gaps >= lo)]
    # Contact: project a point near a random object onto its offset surface.
    obj = jax.random.randint(k_obj, (), 0, scene.n_objects)
    t = scene.table
    first_body = np.asarray([t.body[np.flatnonzero(t.obj == o)[0]] for o in range(scene.n_objects)])
    centre = body_poses[jnp.asarray(first_body)[obj], :2]
    phi = jax.random.uniform(k_dir, (), maxval=2 * jnp.pi)
    start = centre + 0.12 * jnp.sqrt(jax.random.uniform(k_rad, ())) * jnp.stack(
        [jnp.cos(phi), jnp.sin(phi)])
    gap = jax.random.uniform(k_gap, (), minval=lo, maxval=hi)
    touch = _project_to_contact(scene, body_poses, obj, start, r + gap)
    ok = pusher_inside(scene, touch) & (pusher_clearance(scene, body_poses, touch) >= lo - 1e-4)
    use = (jax.random.uniform(k_mode, ()) < config.contact_prob) & ok
    return jnp.where(use, touch, free)


def sample_example(scene: Scene, config: TrackerDataConfig, key):
    """One labelled image.

    Returns:
        ``{"frames": uint8 [H, W, C], "poses": [n_bodies, 3], "pusher": [2]}``; poses as
        :meth:`~wpjax.sim.Scene.poses` reports them (yaw wrapped to [-pi, pi)).
    """
    k_pose, k_push = jax.random.split(key)
    body_poses = sample_body_poses(scene, config, k_pose)
    pusher = sample_pusher(scene, config, k_push, body_poses)
    state = scene.state_from_poses(body_poses, pusher)
    return {"frames": scene.render(state), "poses": scene.poses(state),
            "pusher": scene.pusher(state)}


def sample_batch(scene: Scene, config: TrackerDataConfig, keys):
    """:func:`sample_example` for each of ``keys [B]`` (``vmap``): arrays with a leading B."""
    return jax.vmap(lambda k: sample_example(scene, config, k))(keys)


def synthetic_batch(tracker, data: TrackerDataConfig, seeds: jax.Array,
                    stream: int = TRAIN_STREAM) -> dict[str, jax.Array]:
    """:func:`sample_batch` for a :class:`~wpjax.rewards.tracker.Tracker`'s scene from
    ``uint32 [B]`` seeds of a key stream."""
    c = tracker.config
    scene = tracker_scene(c.scene, c.resolution, c.n_views)
    return sample_batch(scene, data, example_keys(seeds, stream))


def synthetic_loss(tracker, data: TrackerDataConfig, loss):
    """``loss_fn(params, {"seed": uint32 [B]}, key)`` for :mod:`wpjax.train_loop`: the batch is
    rendered inside the step from its seeds (training stream) and scored by
    ``tracker.loss`` with a :class:`~wpjax.rewards.tracker.TrackerLossConfig` ``loss``; pixel
    noise of std ``data.noise_std`` is drawn from ``key``."""

    def loss_fn(params, batch, key):
        b = synthetic_batch(tracker, data, batch["seed"])
        frames = frames_to_float(b["frames"])
        if data.noise_std > 0:
            frames = frames + data.noise_std * jax.random.normal(key, frames.shape)
        return tracker.loss(params, {"frames": frames, "poses": b["poses"]}, key, loss)

    return loss_fn


__all__ = [
    "EVAL_STREAM",
    "HELD_OUT_STREAM",
    "TRAIN_STREAM",
    "YAW_PERIODS",
    "TrackerDataConfig",
    "example_keys",
    "objects_disjoint",
    "objects_inside",
    "poses_valid",
    "pusher_clearance",
    "sample_batch",
    "sample_body_poses",
    "sample_example",
    "sample_pusher",
    "synthetic_batch",
    "synthetic_loss",
    "tracker_scene",
]
