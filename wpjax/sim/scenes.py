"""Scene definitions: push-T, push-cubes and push-chain as planar MuJoCo models.

Each scene is a square board with four walls, a spherical pusher (the robot's end effector) on
two slide joints driven by velocity actuators, and the objects. Objects move in the plane on
planar joints (slide x, slide y, hinge z) with no gravity and no floor contact; table friction
is modelled by joint ``frictionloss`` (dry friction) plus ``damping``, so an object is
quasi-static: it moves while pushed and stops within a few millimetres when released. Walls are
inward-facing planes. Only collision pairs MJX implements are used (plane-box, plane-capsule,
plane-sphere, sphere-box, sphere-capsule, box-box, capsule-capsule).

Body frames sit at each body's centre of mass (the T's is 40.7 mm from the outer edge of its
crossbar, on the stem's axis); a body's pose is that frame's (x, y, yaw).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from wpjax.sim.geometry import Shape

# Colours (RGB in [0, 1]); distinct hues so objects can be segmented by colour.
BACKGROUND = (0.92, 0.92, 0.89)
WALL = (0.35, 0.35, 0.38)
PUSHER = (0.20, 0.42, 0.92)
OBJECT_COLOURS = {
    "t": (0.88, 0.32, 0.22),
    "cube_red": (0.86, 0.18, 0.20),
    "cube_green": (0.20, 0.68, 0.30),
    "cube_yellow": (0.95, 0.76, 0.12),
    "chain": (0.58, 0.30, 0.72),
}

# Push-T geometry (standard benchmark, 1 unit = 1 mm): crossbar 120x30 at y in [0, 30],
# stem 30x90 at y in [30, 120], body origin at the crossbar's outer edge.
_T_AREAS = (120 * 30, 30 * 90)
T_COM_FROM_EDGE = (_T_AREAS[0] * 15 + _T_AREAS[1] * 75) / sum(_T_AREAS) / 1000.0  # 0.04071 m
T_AREA = sum(_T_AREAS) / 1e6  # 0.0063 m²


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """Every scene's tunable settings; ``make_scene(name, **overrides)`` replaces fields.

    Attributes:
        board_half: half-width of the board's interior (between the walls), metres.
        view_half: half-width of the area the default camera sees, metres.
        resolution: image height and width in pixels.
        n_views: 1 (top-down) or 2 (adds a second top-down camera, rotated 180 deg and zoomed
            to the central 0.4 m), stacked channel-wise.
        timestep: physics step, seconds.
        substeps: physics steps per control step (control period = timestep * substeps).
        action_limit: each velocity component is clipped to [-action_limit, action_limit] m/s.
        pusher_radius: metres.
        pusher_kv: velocity-actuator gain, N/(m/s).
        pusher_force: actuator force limit per axis, N (a firm human push; it bounds how hard
            objects are pressed into walls).
        slide_friction: dry friction on the objects' slide joints, N.
        slide_damping: viscous damping on the slide joints, N/(m/s).
        hinge_friction: dry friction on the objects' yaw hinges, N m.
        hinge_damping: viscous damping on the yaw hinges, N m/(rad/s).
        solver_iterations, ls_iterations: Newton solver settings.
        n_links, link_length, link_radius: push-chain geometry.
        bend_friction, bend_damping: push-chain inter-link hinge friction and damping.
        cube_half: push-cubes half side, metres.
    """

    board_half: float = 0.25
    view_half: float = 0.256
    resolution: int = 64
    n_views: int = 1
    timestep: float = 0.01
    substeps: int = 18
    action_limit: float = 0.2
    pusher_radius: float = 0.015
    pusher_kv: float = 200.0
    pusher_force: float = 10.0
    slide_friction: float = 0.6
    slide_damping: float = 1.0
    hinge_friction: float = 0.02
    hinge_damping: float = 0.02
    solver_iterations: int = 6
    ls_iterations: int = 8
    n_links: int = 8
    link_length: float = 0.035
    link_radius: float = 0.008
    bend_friction: float = 0.004
    bend_damping: float = 0.004
    cube_half: float = 0.02

    @property
    def dt(self) -> float:
        return self.timestep * self.substeps


@dataclasses.dataclass(frozen=True)
class BodySpec:
    """An object body. ``parent = -1``: planar joints to the world; else a yaw hinge to the
    parent, at ``joint`` (child frame), with the child's frame at ``anchor`` in the parent's
    frame offset by the joint (chain links)."""

    name: str
    parent: int = -1
    anchor: tuple[float, float] = (0.0, 0.0)  # joint location in the parent frame
    joint: tuple[float, float] = (0.0, 0.0)  # joint location in this body's frame
    mass: float = 0.1
    hinge_range: float | None = None


@dataclasses.dataclass(frozen=True)
class SceneSpec:
    """What a scene contains, independent of MuJoCo."""

    name: str
    bodies: tuple[BodySpec, ...]
    shapes: tuple[Shape, ...]  # pusher shape last
    object_names: tuple[str, ...]
    goal: np.ndarray  # [n_bodies, 3] default goal poses


def _t_shapes(body: int, obj: int) -> list[Shape]:
    c = T_COM_FROM_EDGE
    # The stem reaches 15 mm into the crossbar so the union has no internal seam (same area).
    return [
        Shape.box(body, obj, 0.060, 0.015, (0.0, 0.015 - c)),
        Shape.box(body, obj, 0.015, 0.0525, (0.0, 0.0675 - c)),
    ]


def push_t_spec(cfg: SceneConfig) -> SceneSpec:
    """Push-T: the standard T (crossbar 120x30 mm, stem 30x90 mm). Goal: COM at the centre,
    yaw pi/4."""
    shapes = _t_shapes(0, 0) + [Shape.sphere(-1, -1, cfg.pusher_radius)]
    goal = np.array([[0.0, 0.0, math.pi / 4]], np.float32)
    return SceneSpec("push_t", (BodySpec("t", mass=0.126),), tuple(shapes), ("t",), goal)


def push_cubes_spec(cfg: SceneConfig) -> SceneSpec:
    """Push-cubes: three cubes (red, green, yellow). Goal: a row along x at the centre."""
    h = cfg.cube_half
    bodies = tuple(BodySpec(f"cube{i}", mass=0.032) for i in range(3))
    shapes = [Shape.box(i, i, h, h) for i in range(3)] + [Shape.sphere(-1, -1, cfg.pusher_radius)]
    gap = 3.0 * h
    goal = np.array([[-gap, 0.0, 0.0], [0.0, 0.0, 0.0], [gap, 0.0, 0.0]], np.float32)
    names = ("cube_red", "cube_green", "cube_yellow")
    return SceneSpec("push_cubes", bodies, tuple(shapes), names, goal)


def push_chain_spec(cfg: SceneConfig) -> SceneSpec:
    """Push-chain: ``n_links`` capsules joined end to end by yaw hinges (one object). Body
    frames at link centres. Goal: straight along x, centred."""
    n, L, r = cfg.n_links, cfg.link_length, cfg.link_radius
    bodies = [BodySpec("link0", mass=0.02)]
    for i in range(1, n):
        bodies.append(BodySpec(f"link{i}", parent=i - 1, anchor=(L / 2, 0.0), joint=(-L / 2, 0.0),
                               mass=0.02, hinge_range=1.3))
    shapes = [Shape.capsule(i, 0, L / 2, r) for i in range(n)]
    shapes.append(Shape.sphere(-1, -1, cfg.pusher_radius))
    xs = (np.arange(n) - (n - 1) / 2) * L
    goal = np.stack([xs, np.zeros(n), np.zeros(n)], -1).astype(np.float32)
    return SceneSpec("push_chain", tuple(bodies), tuple(shapes), ("chain",), goal)


# Per-scene departures from the SceneConfig defaults (a cube is small and light, so it turns
# more easily than the T).
SCENE_DEFAULTS = {
    "push_cubes": {"slide_friction": 0.3, "hinge_friction": 0.004, "hinge_damping": 0.004},
}

SCENE_SPECS = {"push_t": push_t_spec, "push_cubes": push_cubes_spec, "push_chain": push_chain_spec}


def build_mjcf(spec: SceneSpec, cfg: SceneConfig) -> str:
    """The MuJoCo XML of a scene. qpos layout: pusher (x, y), then per body: planar roots
    (x, y, yaw), children (yaw)."""
    z = 0.01  # every geom's centre height; the board itself has no geometry
    hz = 0.01
    b = cfg.board_half
    lines = [
        f'<mujoco model="{spec.name}">',
        '  <compiler angle="radian" autolimits="true"/>',
        f'  <option timestep="{cfg.timestep}" gravity="0 0 0" integrator="implicitfast" '
        f'solver="Newton" iterations="{cfg.solver_iterations}" '
        f'ls_iterations="{cfg.ls_iterations}" cone="pyramidal">',
        '    <flag warmstart="disable"/>',
        "  </option>",
        "  <default>",
        '    <geom condim="3" friction="0.4 0.005 0.0001" solref="0.01 1"/>',
        "  </default>",
        "  <worldbody>",
    ]
    for name, pos, axis in (("wall_w", (-b, 0), (1, 0)), ("wall_e", (b, 0), (-1, 0)),
                            ("wall_s", (0, -b), (0, 1)), ("wall_n", (0, b), (0, -1))):
        lines.append(f'    <geom name="{name}" type="plane" pos="{pos[0]} {pos[1]} {z}" '
                     f'zaxis="{axis[0]} {axis[1]} 0" size="1 1 0.1" friction="0.1 0.005 0.0001"/>')
    # Pusher.
    lines += [
        f'    <body name="pusher" pos="0 0 {z}">',
        '      <joint name="pusher_x" type="slide" axis="1 0 0"/>',
        '      <joint name="pusher_y" type="slide" axis="0 1 0"/>',
        f'      <geom name="pusher" type="sphere" size="{cfg.pusher_radius}" mass="0.5"/>',
        "    </body>",
    ]
    shapes_of = {i: [s for s in spec.shapes if s.body == i] for i in range(len(spec.bodies))}

    def geoms(i: int, indent: str) -> list[str]:
        out = []
        for k, s in enumerate(shapes_of[i]):
            pos = f'{s.pos[0]} {s.pos[1]} 0'
            euler = f'0 0 {s.yaw}'
            if s.kind == "box":
                size = f"{s.half[0]} {s.half[1]} {hz}"
                out.append(f'{indent}<geom name="{spec.bodies[i].name}_g{k}" type="box" '
                           f'size="{size}" pos="{pos}" euler="{euler}"/>')
            elif s.kind == "capsule":
                dx, dy = s.half[0] * math.cos(s.yaw), s.half[0] * math.sin(s.yaw)
                ft = (f"{s.pos[0] - dx} {s.pos[1] - dy} 0 {s.pos[0] + dx} {s.pos[1] + dy} 0")
                out.append(f'{indent}<geom name="{spec.bodies[i].name}_g{k}" type="capsule" '
                           f'size="{s.radius}" fromto="{ft}"/>')
            else:
                raise ValueError(f"unsupported object shape kind {s.kind!r}")
        return out

    children = {i: [j for j, bj in enumerate(spec.bodies) if bj.parent == i]
                for i in range(len(spec.bodies))}

    def body(i: int, depth: int) -> list[str]:
        bs = spec.bodies[i]
        ind = "    " + "  " * depth
        out = []
        if bs.parent < 0:
            out.append(f'{ind}<body name="{bs.name}" pos="0 0 {z}">')
            out += [
                f'{ind}  <joint name="{bs.name}_x" type="slide" axis="1 0 0" '
                f'frictionloss="{cfg.slide_friction}" damping="{cfg.slide_damping}"/>',
                f'{ind}  <joint name="{bs.name}_y" type="slide" axis="0 1 0" '
                f'frictionloss="{cfg.slide_friction}" damping="{cfg.slide_damping}"/>',
                f'{ind}  <joint name="{bs.name}_yaw" type="hinge" axis="0 0 1" '
                f'frictionloss="{cfg.hinge_friction}" damping="{cfg.hinge_damping}" '
                f'armature="1e-4"/>',
            ]
        else:
            px = bs.anchor[0] - bs.joint[0]
            py = bs.anchor[1] - bs.joint[1]
            rng = f' range="{-bs.hinge_range} {bs.hinge_range}"' if bs.hinge_range else ""
            out.append(f'{ind}<body name="{bs.name}" pos="{px} {py} 0">')
            out.append(f'{ind}  <joint name="{bs.name}_bend" type="hinge" axis="0 0 1" '
                       f'pos="{bs.joint[0]} {bs.joint[1]} 0"{rng} '
                       f'frictionloss="{cfg.bend_friction}" damping="{cfg.bend_damping}" '
                       f'armature="1e-5"/>')
        # Mass on the body frame origin (the COM by construction), inertia of a thin plate.
        inertia = max(bs.mass * 1e-3, 1e-6)
        out.append(f'{ind}  <inertial pos="0 0 0" mass="{bs.mass}" '
                   f'diaginertia="{inertia} {inertia} {inertia}"/>')
        out += geoms(i, ind + "  ")
        for j in children[i]:
            out += body(j, depth + 1)
        out.append(f"{ind}</body>")
        return out

    for i, bs in enumerate(spec.bodies):
        if bs.parent < 0:
            lines += body(i, 0)
    lines += [
        "  </worldbody>",
        "  <actuator>",
        f'    <velocity name="vx" joint="pusher_x" kv="{cfg.pusher_kv}" '
        f'ctrlrange="{-cfg.action_limit} {cfg.action_limit}" '
        f'forcerange="{-cfg.pusher_force} {cfg.pusher_force}"/>',
        f'    <velocity name="vy" joint="pusher_y" kv="{cfg.pusher_kv}" '
        f'ctrlrange="{-cfg.action_limit} {cfg.action_limit}" '
        f'forcerange="{-cfg.pusher_force} {cfg.pusher_force}"/>',
        "  </actuator>",
        "</mujoco>",
    ]
    return "\n".join(lines)
