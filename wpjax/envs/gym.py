r"""A Gymnasium view of each wpjax scene: one environment, NumPy in and out.

    import gymnasium as gym
    import wpjax.envs  # registers the ids below

    env = gym.make("wpjax/PushT-v0", render_mode="rgb_array")  # obs_type="pixels" by default
    obs, info = env.reset(seed=0)                 # uint8 [64, 64, 3]
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    frame = env.render()                          # uint8 [H, V * W, 3], views side by side

Registered ids (each with a ``TimeLimit`` of 300 steps, 54 s at dt 0.18 s):
``wpjax/PushT-v0``, ``wpjax/PushCubes-v0``, ``wpjax/PushChain-v0``. Keyword arguments of
``gym.make`` go to :class:`SceneEnv` (any ``SceneConfig`` field as well, e.g.
``resolution=96``).

- Action: the scene's action, the pusher's planar velocity in m/s, ``Box(-limit, limit, (2,))``
  (``limit`` = the scene's ``action_limit``; the scene clips too).
- Observation (``obs_type``): ``"pixels"`` the camera frame ``uint8 [H, W, 3 * n_views]``;
  ``"state"`` ``float32 [2 + 3 * n_bodies]``: the pusher's (x, y), then each body's (x, y, yaw)
  (metres, radians; bodies in ``Scene.poses`` order); ``"pixels_state"`` a ``Dict`` of both.
- Reward: ``-(mean position error + yaw_weight * mean yaw error)`` of the bodies against the
  goal (m, with ``yaw_weight`` 0.05 m/rad), so 0 is perfect.
- ``info``: ``pos_err_m`` and ``yaw_err_rad`` (the worst body), ``is_success`` (every body within
  ``success_threshold`` m and ``yaw_threshold`` rad: the project's success definition, 5 cm and
  0.3 rad by default), for push-T also ``coverage`` (the benchmark's area overlap with the
  goal). ``terminated`` when successful (``terminate_on_success``).
- ``reset(seed=..., options={"qpos": ..., "qvel": ...})`` starts from a given state (else a random
  start from the scene's own sampler, with a key drawn from the env's ``np_random``); the
  current :class:`~wpjax.sim.SimState` is ``env.unwrapped.state``.

The physics, rendering and metrics are wpjax's own functions, jitted once per scene config and
shared by every environment of that config.
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
import numpy as np

try:
    import gymnasium as gym
    from gymnasium import spaces
except ImportError as e:  # pragma: no cover - exercised only without the extra
    raise ImportError(f"wpjax.envs needs gymnasium ({e}); pip install 'wpjax[gym]'") from e

from wpjax.sim.metrics import coverage, pose_errors

if TYPE_CHECKING:  # imported with the first environment: registering needs no MuJoCo
    from wpjax.sim.scene import Scene, SimState

SCENE_IDS = {"push_t": "wpjax/PushT-v0", "push_cubes": "wpjax/PushCubes-v0",
             "push_chain": "wpjax/PushChain-v0"}
MAX_EPISODE_STEPS = 300
OBS_TYPES = ("pixels", "state", "pixels_state")


@functools.lru_cache(maxsize=8)
def _programs(name: str, overrides: tuple) -> tuple[Scene, Any, Any, Any]:
    """The scene and its jitted ``reset(key)``, ``step(state, action)`` and ``observe(state)``,
    each returning ``(state, frame, state_vector, pos_err [n_bodies], yaw_err [n_bodies],
    coverage)``."""
    from wpjax.sim import make_scene

    scene = make_scene(name, **dict(overrides))

    def observe(s: SimState):
        poses = scene.poses(s)  # [n_bodies, 3]
        vec = jnp.concatenate([scene.pusher(s), poses.reshape(-1)]).astype(jnp.float32)
        pos, yaw = pose_errors(poses, scene.goal)  # [n_bodies] each
        cov = coverage(scene.table, scene.n_objects, poses, scene.goal) if (
            name == "push_t") else jnp.float32(0.0)
        return s, scene.render(s), vec, pos, yaw, cov

    reset = jax.jit(lambda key: observe(scene.reset(key)))
    step = jax.jit(lambda s, a: observe(scene.step(s, a)))
    return scene, reset, step, jax.jit(observe)


class SceneEnv(gym.Env):
    """One wpjax scene as a ``gymnasium.Env`` (see the module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 1.0 / 0.18}

    def __init__(self, scene: str = "push_t", obs_type: str = "pixels",
                 render_mode: str | None = None, success_threshold: float = 0.05,
                 yaw_threshold: float = 0.3, yaw_weight: float = 0.05,
                 terminate_on_success: bool = True, **scene_overrides: Any):
        """Builds the scene (``make_scene(scene, **scene_overrides)``) and the spaces.

        Raises:
            ValueError: unknown scene, option, ``obs_type`` or ``render_mode``.
        """
        if obs_type not in OBS_TYPES:
            raise ValueError(f"obs_type must be one of {OBS_TYPES}, got {obs_type!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.scene, self._reset, self._step, self._observe = _programs(scene, tuple(sorted(
            scene_overrides.items())))
        self.obs_type, self.render_mode = obs_type, render_mode
        self.success_threshold, self.yaw_threshold = success_threshold, yaw_threshold
        self.yaw_weight, self.terminate_on_success = yaw_weight, terminate_on_success
        self.metadata = {**self.metadata, "render_fps": 1.0 / self.scene.dt}
        lim = float(self.scene.action_limit)
        self.action_space = spaces.Box(-lim, lim, (self.scene.action_dim,), np.float32)
        pixels = spaces.Box(0, 255, self.scene.image_shape, np.uint8)
        n = self.scene.n_bodies
        high = np.concatenate([[1.0, 1.0], np.tile([1.0, 1.0, np.pi], n)]).astype(np.float32)
        state = spaces.Box(-high, high, dtype=np.float32)  # metres, radians
        self.observation_space = {"pixels": pixels, "state": state,
                                  "pixels_state": spaces.Dict({"pixels": pixels, "state": state})
                                  }[obs_type]
        self.state: SimState | None = None
        self._frame: np.ndarray | None = None

    def _finish(self, out) -> tuple[Any, float, dict[str, Any]]:
        """(observation, reward, info) from a program's output; keeps the state and frame."""
        self.state = out[0]
        _, frame, vec, pos, yaw, cov = jax.device_get(out)
        self._frame, vec = np.asarray(frame), np.asarray(vec, np.float32)
        obs = {"pixels": self._frame, "state": vec,
               "pixels_state": {"pixels": self._frame, "state": vec}}[self.obs_type]
        success = bool(np.all(pos < self.success_threshold) and np.all(yaw < self.yaw_threshold))
        info = {"pos_err_m": float(np.max(pos)), "yaw_err_rad": float(np.max(yaw)),
                "is_success": success}
        if self.scene.name == "push_t":
            info["coverage"] = float(cov)
        return obs, -float(np.mean(pos) + self.yaw_weight * np.mean(yaw)), info

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """A random start (or ``options["qpos"]``/``["qvel"]``); returns ``(obs, info)``."""
        super().reset(seed=seed)
        options = options or {}
        if "qpos" in options:
            out = self._observe(self.scene.set_state(None, options["qpos"], options.get("qvel")))
        else:
            key = jax.random.PRNGKey(int(self.np_random.integers(0, 2**31 - 1)))
            out = self._reset(key)
        obs, _, info = self._finish(out)
        return obs, info

    def step(self, action):
        """One control step with ``action`` (m/s); returns the Gymnasium 5-tuple."""
        if self.state is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, np.float32).reshape(self.action_space.shape)
        obs, reward, info = self._finish(self._step(self.state, jnp.asarray(a)))
        return obs, reward, info["is_success"] and self.terminate_on_success, False, info

    def render(self):
        """The current frame, views side by side: ``uint8 [H, n_views * W, 3]``."""
        if self.render_mode is None:
            gym.logger.warn("render() called with render_mode None; pass render_mode='rgb_array'")
            return None
        if self._frame is None:
            return None
        f = self._frame
        return np.concatenate([f[..., 3 * i:3 * i + 3] for i in range(f.shape[-1] // 3)], axis=1)


def register_all() -> None:
    """Registers the three scenes' ids (idempotent)."""
    for scene, env_id in SCENE_IDS.items():
        if env_id not in gym.registry:
            gym.register(env_id, entry_point="wpjax.envs.gym:SceneEnv",
                         kwargs={"scene": scene}, max_episode_steps=MAX_EPISODE_STEPS)
