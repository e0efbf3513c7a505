"""The ``Scene`` object: an MJX pusher scene with a JAX camera, all of it jit- and vmap-able.

``make_scene(name, **overrides)`` builds one of ``"push_t"``, ``"push_cubes"``,
``"push_chain"``. The simulator state is a small pytree, ``SimState(qpos, qvel)``: MuJoCo's
solver warm start is disabled in every scene, so those two arrays define the state completely
and any stored state restores exactly.

Action: planar pusher velocity in m/s, each component clipped to ``[-action_limit,
action_limit]``, tracked by velocity actuators over ``substeps`` physics steps (one control step
lasts ``dt = timestep * substeps`` seconds, 0.18 s by default).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from wpjax.sim import scenes
from wpjax.sim.geometry import ShapeTable, object_sdf
from wpjax.sim.render import Renderer, default_cameras


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SimState:
    """Complete simulator state (one scene, or a batch with leading axes)."""

    qpos: jax.Array  # [nq]: pusher (x, y), then objects
    qvel: jax.Array  # [nv]


def _wrap(a):
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


class Scene:
    """A pusher scene. See the module docstring; every method is pure and batchable."""

    def __init__(self, name: str, config: scenes.SceneConfig):
        if name not in scenes.SCENE_SPECS:
            raise ValueError(f"unknown scene {name!r}; choose one of {sorted(scenes.SCENE_SPECS)}")
        if config.resolution < 8:
            raise ValueError(f"resolution must be at least 8 pixels, got {config.resolution}")
        self.name = name
        self.config = config
        self.spec = scenes.SCENE_SPECS[name](config)
        self.xml = scenes.build_mjcf(self.spec, config)
        self.mj_model = mujoco.MjModel.from_xml_string(self.xml)
        self.mjx_model = mjx.put_model(self.mj_model)
        self._data0 = mjx.make_data(self.mjx_model)
        self.table = ShapeTable.from_shapes(list(self.spec.shapes))
        self.n_bodies = len(self.spec.bodies)
        self.n_objects = len(self.spec.object_names)
        self.object_names = self.spec.object_names
        self.nq, self.nv = self.mj_model.nq, self.mj_model.nv
        self.action_dim = 2
        self.dt = config.dt
        self.action_limit = config.action_limit
        self.goal = jnp.asarray(self.spec.goal)  # [n_bodies, 3]
        self.cameras = default_cameras(config)
        self.renderer = Renderer(
            self.table, self.n_objects,
            np.array([scenes.OBJECT_COLOURS[n] for n in self.spec.object_names], np.float32),
            config.board_half, self.cameras, config.resolution)
        self.image_shape = (config.resolution, config.resolution, 3 * len(self.cameras))
        self._layout()

    def _layout(self):
        m = self.mj_model
        def adr(jn):
            return int(m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, jn)])
        self._pusher_adr = (adr("pusher_x"), adr("pusher_y"))
        self._body_adr = []
        for b in self.spec.bodies:
            if b.parent < 0:
                self._body_adr.append(
                    (adr(f"{b.name}_x"), adr(f"{b.name}_y"), adr(f"{b.name}_yaw")))
            else:
                self._body_adr.append((adr(f"{b.name}_bend"),))

    def __repr__(self) -> str:
        c = self.config
        return (f"Scene({self.name!r}, bodies={self.n_bodies}, objects={self.n_objects}, "
                f"dt={self.dt:.3f}s, action_limit={c.action_limit} m/s, "
                f"image={self.image_shape})")

    # ------------------------------------------------------------------ state <-> poses
    def pusher(self, state: SimState):
        """Pusher centre ``[2]`` (m)."""
        return state.qpos[jnp.array(self._pusher_adr)]

    def poses(self, state: SimState):
        """Body poses ``[n_bodies, 3]``: (x, y) of each body's centre of mass in metres and
        yaw in radians (wrapped to [-pi, pi)); bodies: the T; each cube; each chain link."""
        q = state.qpos
        out = []
        for b, adr in zip(self.spec.bodies, self._body_adr, strict=True):
            if b.parent < 0:
                out.append(jnp.stack([q[adr[0]], q[adr[1]], q[adr[2]]]))
            else:
                px, py, pyaw = out[b.parent][0], out[b.parent][1], out[b.parent][2]
                yaw = pyaw + q[adr[0]]
                jx = px + jnp.cos(pyaw) * b.anchor[0] - jnp.sin(pyaw) * b.anchor[1]
                jy = py + jnp.sin(pyaw) * b.anchor[0] + jnp.cos(pyaw) * b.anchor[1]
                cx = jx - (jnp.cos(yaw) * b.joint[0] - jnp.sin(yaw) * b.joint[1])
                cy = jy - (jnp.sin(yaw) * b.joint[0] + jnp.cos(yaw) * b.joint[1])
                out.append(jnp.stack([cx, cy, yaw]))
        poses = jnp.stack(out)
        return poses.at[:, 2].set(_wrap(poses[:, 2]))

    def set_state(self, state: SimState | None, qpos, qvel=None) -> SimState:
        """A state with the given ``qpos [nq]`` and ``qvel [nv]`` (zeros if omitted)."""
        del state  # the state is fully defined by qpos and qvel
        qpos = jnp.asarray(qpos, jnp.float32)
        if qpos.shape[-1] != self.nq:
            raise ValueError(f"qpos must have {self.nq} entries for {self.name}, got {qpos.shape}")
        qvel = jnp.zeros(qpos.shape[:-1] + (self.nv,), jnp.float32) if qvel is None else (
            jnp.asarray(qvel, jnp.float32))
        if qvel.shape[-1] != self.nv:
            raise ValueError(f"qvel must have {self.nv} entries for {self.name}, got {qvel.shape}")
        return SimState(qpos=qpos, qvel=qvel)

    def state_from_poses(self, body_poses, pusher_xy) -> SimState:
        """A resting state with objects at ``body_poses [n_bodies, 3]`` and the pusher at
        ``pusher_xy [2]``. For a chain, link 0's pose and every link's yaw are used (the other
        links' positions follow from the joints)."""
        body_poses = jnp.asarray(body_poses, jnp.float32)
        if body_poses.shape != (self.n_bodies, 3):
            raise ValueError(f"body_poses must be [{self.n_bodies}, 3], got {body_poses.shape}")
        q = jnp.zeros((self.nq,), jnp.float32)
        q = q.at[jnp.array(self._pusher_adr)].set(jnp.asarray(pusher_xy, jnp.float32))
        for i, (b, adr) in enumerate(zip(self.spec.bodies, self._body_adr, strict=True)):
            if b.parent < 0:
                q = q.at[jnp.array(adr)].set(body_poses[i])
            else:
                q = q.at[adr[0]].set(_wrap(body_poses[i, 2] - body_poses[b.parent, 2]))
        return self.set_state(None, q)

    # ------------------------------------------------------------------ dynamics
    def step(self, state: SimState, action) -> SimState:
        """One control step: clip ``action [2]`` (m/s) and integrate ``substeps`` physics
        steps."""
        a = jnp.clip(jnp.asarray(action, jnp.float32), -self.action_limit, self.action_limit)
        d = self._data0.replace(qpos=state.qpos, qvel=state.qvel, ctrl=a)
        d = jax.lax.fori_loop(0, self.config.substeps,
                              lambda _, d: mjx.step(self.mjx_model, d), d)
        return SimState(qpos=d.qpos, qvel=d.qvel)

    def reset(self, key) -> SimState:
        """A random resting start: objects placed without overlap inside the board, the pusher
        clear of them."""
        k_obj, k_push = jax.random.split(key)
        poses = _SAMPLERS[self.name](self, k_obj)
        return self.state_from_poses(poses, self._sample_pusher(k_push, poses))

    def _sample_pusher(self, key, poses, tries: int = 32):
        lim = self.config.board_half - self.config.pusher_radius - 0.005
        cand = jax.random.uniform(key, (tries, 2), minval=-lim, maxval=lim)
        d_obj, _ = object_sdf(self.table, self.n_objects, cand, poses, jnp.zeros(2))
        ok = jnp.min(d_obj, axis=0) > self.config.pusher_radius + 0.01
        return cand[jnp.argmax(ok)]

    # ------------------------------------------------------------------ observation
    def render(self, state: SimState):
        """uint8 image ``[H, W, 3 * n_views]``."""
        return self.renderer.render(self.poses(state), self.pusher(state))

    def render_float(self, state: SimState):
        """Float image in [0, 1], differentiable in the state's positions."""
        return self.renderer.render_float(self.poses(state), self.pusher(state))

    def masks(self, state: SimState, amodal: bool = False, view: int = 0):
        """Per-object coverage ``[n_objects, H, W]`` in [0, 1]; objects in the order of
        ``object_names`` (the T; each cube; the whole chain). Visible parts only unless
        ``amodal``."""
        return self.renderer.masks(self.poses(state), self.pusher(state), amodal, view)

    def object_distances(self, state: SimState):
        """Gap between the pusher's surface and each object, ``[n_objects]`` (m)."""
        p = self.pusher(state)
        d_obj, _ = object_sdf(self.table, self.n_objects, p[None], self.poses(state), p)
        return d_obj[:, 0] - self.config.pusher_radius

    def contacts(self, state: SimState, tol: float = 0.002):
        """Whether the pusher touches each object (gap below ``tol``), ``bool [n_objects]``."""
        return self.object_distances(state) < tol


def _sample_push_t(scene: Scene, key):
    k1, k2 = jax.random.split(key)
    lim = scene.config.board_half - 0.085  # the T reaches 79 mm from its COM
    xy = jax.random.uniform(k1, (2,), minval=-lim, maxval=lim)
    yaw = jax.random.uniform(k2, (), minval=-jnp.pi, maxval=jnp.pi)
    return jnp.concatenate([xy, yaw[None]])[None]


def _sample_push_cubes(scene: Scene, key, tries: int = 64):
    h = scene.config.cube_half
    lim = scene.config.board_half - 1.5 * h
    k1, k2 = jax.random.split(key)
    xy = jax.random.uniform(k1, (tries, 3, 2), minval=-lim, maxval=lim)
    yaw = jax.random.uniform(k2, (tries, 3, 1), minval=-jnp.pi, maxval=jnp.pi)
    dist = jnp.linalg.norm(xy[:, :, None] - xy[:, None, :], axis=-1) + 1e3 * jnp.eye(3)
    ok = jnp.min(dist, axis=(1, 2)) > 2.0 * np.sqrt(2.0) * h + 0.005
    return jnp.concatenate([xy, yaw], -1)[jnp.argmax(ok)]


def _sample_push_chain(scene: Scene, key):
    c = scene.config
    k1, k2, k3 = jax.random.split(key, 3)
    yaw0 = jax.random.uniform(k1, (), minval=-jnp.pi, maxval=jnp.pi)
    bends = jax.random.uniform(k2, (c.n_links - 1,), minval=-0.35, maxval=0.35)
    yaws = yaw0 + jnp.concatenate([jnp.zeros(1), jnp.cumsum(bends)])
    # Link centres relative to link 0's centre.
    step = 0.5 * c.link_length * jnp.stack([jnp.cos(yaws), jnp.sin(yaws)], -1)  # [n, 2]
    centres = jnp.concatenate([jnp.zeros((1, 2)), jnp.cumsum(step[:-1] + step[1:], 0)])
    ends = jnp.concatenate([centres - step, centres + step])
    lo, hi = ends.min(0), ends.max(0)
    m = c.board_half - c.link_radius - 0.01
    off = jax.random.uniform(k3, (2,), minval=-m - lo, maxval=m - hi)
    return jnp.concatenate([centres + off, yaws[:, None]], -1)


_SAMPLERS = {"push_t": _sample_push_t, "push_cubes": _sample_push_cubes,
             "push_chain": _sample_push_chain}


def make_scene(name: str, **overrides) -> Scene:
    """Build a scene by name, replacing any ``SceneConfig`` fields given as keywords.

    Raises:
        ValueError: unknown scene name or unknown override key.
    """
    fields = {f.name for f in dataclasses.fields(scenes.SceneConfig)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(f"unknown scene option(s) {unknown}; valid options: {sorted(fields)}")
    base = dataclasses.replace(scenes.SceneConfig(), **scenes.SCENE_DEFAULTS.get(name, {}))
    return Scene(name, dataclasses.replace(base, **overrides))
