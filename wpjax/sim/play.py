"""A play policy that imitates a person exploring a scene with a teleoperated pusher.

The "operator" repeats: pick an object (for a chain, a link) and a place on the board to move
it towards; pick a point inside the object; approach the point from behind along the push
direction; push through it for a while at a steady speed; then either plan the next push or,
now and then, wander freely for a few steps. Commands are smoothed by a first-order filter and
carry small jitter, so actions are smooth, contact is frequent and purposeful, and there are
no resets. It reads the true state (the operator sees the scene); everything is jit-able and
batched with ``vmap``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from wpjax.sim.geometry import object_sdf, rot2, shape_world_poses
from wpjax.sim.scene import Scene, SimState

FREE, APPROACH, PUSH = 0, 1, 2


@dataclasses.dataclass(frozen=True)
class PlayConfig:
    """Play-policy settings (speeds in m/s, durations in control steps).

    Attributes:
        approach_speed: pusher speed while moving to a pre-push point.
        push_speed: range of pushing speeds.
        push_steps: bounds of a push's duration (otherwise set by the distance to the target).
        free_prob: probability of a free-motion episode after a push.
        free_steps: range of free-motion durations.
        approach_steps: give up approaching after this many steps.
        goal_margin: object targets are drawn this far inside the walls.
        direction_noise: std of the angle added to the object-to-target direction (rad).
        rotate_prob: probability that a push aims to turn the object instead: the push runs
            perpendicular to the lever arm from the object's centre to the contact point.
        smoothing: weight of the new command in the first-order filter (1 = no filter).
        jitter: std of the velocity jitter (m/s).
        standoff: clearance of the pre-push point from the object's surface (m).
    """

    approach_speed: float = 0.2
    push_speed: tuple[float, float] = (0.05, 0.16)
    push_steps: tuple[int, int] = (6, 24)
    free_prob: float = 0.12
    free_steps: tuple[int, int] = (2, 8)
    approach_steps: int = 25
    goal_margin: float = 0.09
    direction_noise: float = 0.5
    rotate_prob: float = 0.3
    smoothing: float = 0.6
    jitter: float = 0.01
    standoff: float = 0.008


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PlayState:
    mode: jax.Array  # [] int32: FREE, APPROACH or PUSH
    target: jax.Array  # [2] waypoint (free) or pre-push point (approach)
    direction: jax.Array  # [2] unit push direction
    speed: jax.Array  # [] push or free speed
    timer: jax.Array  # [] int32 steps left in the current mode
    velocity: jax.Array  # [2] last command
    body: jax.Array  # [] int32 body being approached / pushed


def init_play_state(scene: Scene) -> PlayState:
    del scene
    return PlayState(jnp.int32(FREE), jnp.zeros(2), jnp.array([1.0, 0.0]), jnp.float32(0.1),
                     jnp.int32(0), jnp.zeros(2), jnp.int32(0))


def _clip_norm(v, m):
    n = jnp.linalg.norm(v)
    return v * jnp.minimum(1.0, m / (n + 1e-9))


def _plan_push(scene: Scene, cfg: PlayConfig, sim: SimState, key):
    """Choose an object point, push direction and pre-push point."""
    k_shape, k_uv, k_goal, k_dir, k_rot, k_sign = jax.random.split(key, 6)
    table = scene.table
    obj_shapes = np.nonzero(table.obj >= 0)[0]
    # Shapes are drawn uniformly, then objects are fair because each object's shapes are equal
    # in number (1 per cube, 2 for the T, n_links for the single chain object).
    s = jnp.asarray(obj_shapes)[jax.random.randint(k_shape, (), 0, len(obj_shapes))]
    poses = scene.poses(sim)
    pusher = scene.pusher(sim)
    centres, yaws = shape_world_poses(table, poses, pusher)
    uv = jax.random.uniform(k_uv, (2,), minval=-0.7, maxval=0.7)
    half = jnp.asarray(table.half)[s]
    point = centres[s] + rot2(yaws[s]) @ (uv * half)
    obj = jnp.asarray(table.obj)[s]
    lim = scene.config.board_half - cfg.goal_margin
    goal = jax.random.uniform(k_goal, (2,), minval=-lim, maxval=lim)
    body = jnp.asarray(table.body)[s]
    d = goal - poses[body, :2]
    ang = jnp.arctan2(d[1], d[0]) + cfg.direction_noise * jax.random.normal(k_dir)
    direction = jnp.stack([jnp.cos(ang), jnp.sin(ang)])
    # A turning push: perpendicular to the lever arm, contact point far from the centre.
    uv_far = uv.at[0].set(jnp.where(uv[0] >= 0, 0.85, -0.85))
    point_far = centres[s] + rot2(yaws[s]) @ (uv_far * half)
    arm = point_far - poses[body, :2]
    sign = jnp.where(jax.random.uniform(k_sign) < 0.5, -1.0, 1.0)
    perp = sign * jnp.stack([-arm[1], arm[0]]) / (jnp.linalg.norm(arm) + 1e-6)
    rotate = jax.random.uniform(k_rot) < cfg.rotate_prob
    direction = jnp.where(rotate, perp, direction)
    point = jnp.where(rotate, point_far, point)
    # March back from the point against the push direction until clear of the object.
    ts = jnp.linspace(0.0, 0.3, 61)
    pts = point[None] - ts[:, None] * direction[None]
    d_obj, _ = object_sdf(table, scene.n_objects, pts, poses, pusher)
    clear = d_obj[obj] > scene.config.pusher_radius + cfg.standoff
    pre = pts[jnp.argmax(clear)]
    wall = scene.config.board_half - scene.config.pusher_radius - 0.002
    # A turning push lasts about as long as moving the contact point a lever arm's length.
    dist = jnp.where(rotate, jnp.linalg.norm(arm), jnp.linalg.norm(d))
    feasible = jnp.all(jnp.abs(pre) <= wall) & jnp.any(clear)
    return jnp.clip(pre, -wall, wall), direction, dist, feasible, body


def _plan_feasible_push(scene: Scene, cfg: PlayConfig, sim: SimState, key, tries: int = 8):
    """Draw candidate pushes and keep the first whose pre-push point the pusher can reach
    (an object against a wall cannot be pushed from the wall's side)."""
    pre, direction, dist, ok, body = jax.vmap(lambda k: _plan_push(scene, cfg, sim, k))(
        jax.random.split(key, tries))
    i = jnp.argmax(ok)
    return pre[i], direction[i], dist[i], body[i]


def _bounding_radii(scene: Scene) -> np.ndarray:
    """Per body, the radius around its frame origin that contains its shapes, ``[n_bodies]``."""
    t = scene.table
    r = np.zeros(scene.n_bodies, np.float32)
    for i in range(len(t)):
        if t.body[i] >= 0:
            reach = np.linalg.norm(t.pos[i]) + np.linalg.norm(t.half[i]) + t.radius[i]
            r[t.body[i]] = max(r[t.body[i]], reach)
    return r


def _detour(scene: Scene, sim: SimState, pos, target, body, clearance: float):
    """Where to head for on the way to ``target``: straight there if the path is clear of
    every object, else around the body being approached, along a circle that clears it,
    turning at most 0.8 rad around it per step (the operator moves around objects)."""
    poses = scene.poses(sim)
    s = jnp.linspace(0.0, 1.0, 9)[1:]
    path = pos[None] + s[:, None] * (target - pos)[None]
    d_obj, _ = object_sdf(scene.table, scene.n_objects, path, poses, pos)
    blocked = jnp.min(d_obj) - scene.config.pusher_radius < 0.5 * clearance
    c = poses[body, :2]
    radius = jnp.asarray(_bounding_radii(scene))[body] + scene.config.pusher_radius + clearance
    a_p = jnp.arctan2(pos[1] - c[1], pos[0] - c[0])
    a_t = jnp.arctan2(target[1] - c[1], target[0] - c[0])
    da = jnp.clip((a_t - a_p + jnp.pi) % (2 * jnp.pi) - jnp.pi, -0.8, 0.8)
    rr = jnp.maximum(jnp.linalg.norm(pos - c), radius)
    waypoint = c + rr * jnp.stack([jnp.cos(a_p + da), jnp.sin(a_p + da)])
    return jnp.where(blocked, waypoint, target)


def play_step(scene: Scene, cfg: PlayConfig, ps: PlayState, sim: SimState, key):
    """One operator decision.

    Returns:
        ``(action [2], new_play_state)``.
    """
    k_plan, k_speed, k_steps, k_free, k_wp, k_fs, k_jit = jax.random.split(key, 7)
    pos = scene.pusher(sim)
    lim = scene.config.board_half - scene.config.pusher_radius - 0.005

    # Transitions (computed for every case, selected with where).
    approach_done = (ps.mode == APPROACH) & (
        (jnp.linalg.norm(ps.target - pos) < 0.006) | (ps.timer <= 0))
    free_done = (ps.mode == FREE) & (
        (jnp.linalg.norm(ps.target - pos) < 0.01) | (ps.timer <= 0))
    push_done = (ps.mode == PUSH) & (ps.timer <= 0)
    go_free = push_done & (jax.random.uniform(k_free) < cfg.free_prob)
    new_plan = free_done | (push_done & ~go_free)

    pre, direction, dist, new_body = _plan_feasible_push(scene, cfg, sim, k_plan)
    push_speed = jax.random.uniform(k_speed, (), minval=cfg.push_speed[0], maxval=cfg.push_speed[1])
    # Push for about as long as it takes to bring the object to its target, with slack.
    scale = jax.random.uniform(k_steps, (), minval=0.6, maxval=1.2)
    push_steps = jnp.clip(jnp.round(scale * dist / (push_speed * scene.dt)),
                          cfg.push_steps[0], cfg.push_steps[1]).astype(jnp.int32)
    waypoint = jax.random.uniform(k_wp, (2,), minval=-lim, maxval=lim)
    free_steps = jax.random.randint(k_fs, (), cfg.free_steps[0], cfg.free_steps[1] + 1)

    mode = jnp.where(new_plan, APPROACH, jnp.where(go_free, FREE,
                     jnp.where(approach_done, PUSH, ps.mode)))
    target = jnp.where(new_plan, pre, jnp.where(go_free, waypoint, ps.target))
    dirn = jnp.where(new_plan, direction, ps.direction)
    body = jnp.where(new_plan, new_body, ps.body).astype(jnp.int32)
    speed = jnp.where(new_plan, push_speed,
                      jnp.where(go_free, push_speed, ps.speed))
    timer = jnp.where(new_plan, cfg.approach_steps,
                      jnp.where(go_free, free_steps,
                                jnp.where(approach_done, push_steps, ps.timer - 1)))

    # Commands per mode.
    heading = jnp.where(mode == APPROACH,
                        _detour(scene, sim, pos, target, body, cfg.standoff), target)
    v_goto = _clip_norm((heading - pos) / (2.0 * scene.dt),
                        jnp.where(mode == FREE, speed, cfg.approach_speed))
    v_push = dirn * speed
    v_target = jnp.where(mode == PUSH, v_push, v_goto)
    v = ps.velocity + cfg.smoothing * (v_target - ps.velocity)
    v = v + cfg.jitter * jax.random.normal(k_jit, (2,))
    v = jnp.clip(v, -scene.action_limit, scene.action_limit)
    return v, PlayState(mode.astype(jnp.int32), target, dirn, speed, timer.astype(jnp.int32), v,
                        body)
