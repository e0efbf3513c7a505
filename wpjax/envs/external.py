r"""Any environment with reset / step / render as the closed-loop runner's environment.

:func:`wpjax.planning.run_episode` runs a whole episode as one jitted ``lax.while_loop`` over
pure functions. An environment that lives outside JAX (a Gymnasium env of another package, a
robot) joins it through :class:`External`: its runner-side state is only a counter of committed
actions and the last action (:class:`ExternalState`); ``step_fn`` is pure (it commits the
action), and the observation callbacks (ordered ``jax.experimental.io_callback``), on seeing a
newly committed action, execute it on the real environment exactly once, in order. Steps the
runner computes but does not take (past the end of a plan) never reach the environment.

    ext = External(env, observe=..., action=..., model_state=...)
    state = ext.reset(seed=0)
    episode = run_episode(ext.environment(), tracker, plan_fn, None, state, config, key)
    ext.success  # the environment's own success signal (info["is_success"]) at any step

:func:`collect_play` drives an :class:`External` with smooth random velocities (play-like
exploration) and writes a wpjax dataset of its frames and actions, so that the world model,
prior and rewards train on another package's environment with the usual commands.

Recipe for gym-pusht (``pip install gym-pusht``, which needs ``pymunk<7``; its action is the
agent's target position in a 512-unit board, 10 Hz)::

    import gymnasium as gym, gym_pusht, numpy as np
    from PIL import Image
    from wpjax.data.lerobot import PositionToVelocity
    from wpjax.envs.external import External, collect_play, position_actions

    env = gym.make("gym_pusht/PushT-v0", obs_type="pixels_agent_pos", render_mode="rgb_array")
    to_env = PositionToVelocity(dt=0.1, scale=0.001)      # units -> "metres", m/s actions
    pixels = lambda env, last: np.asarray(Image.fromarray(last[0]["pixels"]).resize((64, 64)))
    ext = External(env, observe=pixels, action=position_actions(
        to_env, lambda env, last: last[0]["agent_pos"]))
    collect_play(ext, "data/gym_pusht_play", episodes=200, steps=300, action_limit=0.2,
                 dt=0.1)
    # then: python train/world_model.py --config ... --data data/gym_pusht_play --out ...
    # (or import LeRobot's recorded lerobot/pusht with python -m wpjax.data.lerobot import
    #  ... --actions position --action-scale 0.001 --state-key observation.state)

Planning there takes a ``plan_fn`` and a ``tracker`` built on the trained world model (its
state kept by ``model_state``) and runs ``run_episode`` on ``ext.environment()``.
"""

from __future__ import annotations

import dataclasses
import datetime
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import io_callback
from PIL import Image
from tqdm import tqdm

from wpjax.data.lerobot import PositionToVelocity
from wpjax.data.writer import DatasetWriter
from wpjax.planning.runner import Environment, rms_distance


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ExternalState:
    """The runner-side state of an external environment.

    Attributes:
        t: ``[] int32`` actions committed so far (the environment has executed them all once
            an observation of this state was taken).
        action: ``[A] float32`` the last committed action.
        env: ``[] int32`` which environment of an :class:`ExternalBatch` (0 for an
            :class:`External`).
    """

    t: jax.Array
    action: jax.Array
    env: jax.Array = dataclasses.field(default_factory=lambda: jnp.int32(0))


def render_frames(resolution: int | None = None) -> Callable[[Any, tuple], np.ndarray]:
    """``observe(env, last)``: ``env.render()`` as uint8 ``[r, r, 3]`` (resized if given)."""

    def observe(env, last) -> np.ndarray:
        frame = np.asarray(env.render(), np.uint8)
        if resolution is not None and frame.shape[:2] != (resolution, resolution):
            frame = np.asarray(Image.fromarray(frame).resize((resolution, resolution),
                                                             Image.Resampling.BILINEAR))
        return frame

    return observe


def position_actions(converter: PositionToVelocity,
                     position: Callable[[Any, tuple], np.ndarray]) -> Callable:
    """``action(env, last, velocity)`` for an environment commanded by target positions: the
    target ``converter.to_target(velocity, position(env, last))`` (``last`` = the latest
    ``reset``/``step`` return)."""

    def action(env, last, velocity):
        return converter.to_target(velocity, position(env, last)).astype(np.float32)

    return action


def _as_is(env, last, velocity):
    return np.asarray(velocity, np.float32)


class External:
    """A Python environment (Gymnasium API: ``reset(seed=, options=) -> (obs, info)``,
    ``step(a) -> (obs, reward, terminated, truncated, info)``, ``render()``) for the runner.

    Attributes:
        env: the environment.
        infos, rewards: what the environment returned at reset and after each executed step.
        steps: actions executed so far.
        done: the environment reported ``terminated`` or ``truncated`` (later actions are
            ignored; observations stay the last ones).
    """

    def __init__(self, env, observe: Callable[[Any, tuple], Any] | None = None,
                 action: Callable[[Any, tuple, np.ndarray], Any] | None = None,
                 model_state: Callable[[Any, tuple], Any] | None = None,
                 action_dim: int | None = None):
        """Args:
            env: the environment.
            observe: ``observe(env, last) -> observation`` (a pytree of arrays of fixed shapes,
                e.g. a frame; it must match one frame of the plans); default the rendered frame.
            action: ``action(env, last, velocity [A]) -> env action``; default as is.
            model_state: ``model_state(env, last) -> state`` the planner and MPC roll out from
                (e.g. the world model's history); default the observation.
            action_dim: ``A``; default ``env.action_space.shape[0]``.
        """
        self.env = env
        self._observe = observe or render_frames()
        self._action = action or _as_is
        self._model_state = model_state or self._observe
        self.action_dim = action_dim or int(env.action_space.shape[0])
        self._specs: tuple | None = None

    # ---------------------------------------------------------------- host side
    def reset(self, seed: int | None = None, options: dict | None = None) -> ExternalState:
        """Resets the environment; returns the runner's start state."""
        self.last = self.env.reset(seed=seed, options=options)
        self.infos, self.rewards, self.steps, self.done = [self.last[1]], [], 0, False
        spec = lambda x: jax.ShapeDtypeStruct(np.shape(x), np.asarray(x).dtype)  # noqa: E731
        self._specs = (jax.tree.map(spec, self._observe(self.env, self.last)),
                       jax.tree.map(spec, self._model_state(self.env, self.last)))
        return ExternalState(t=jnp.int32(0), action=jnp.zeros(self.action_dim, jnp.float32))

    def observation(self):
        """The current observation (``observe`` of the latest ``reset``/``step`` return)."""
        return self._observe(self.env, self.last)

    def execute(self, velocity) -> None:
        """Executes one wpjax action on the environment (nothing once it is done)."""
        if not self.done:
            self.last = self.env.step(self._action(self.env, self.last, np.asarray(velocity)))
            _, reward, terminated, truncated, info = self.last
            self.rewards.append(float(reward))
            self.infos.append(info)
            self.done = bool(terminated or truncated)
        self.steps += 1

    def _sync(self, t, action) -> None:
        t = int(t)
        if t == self.steps + 1:
            self.execute(action)
        elif t != self.steps:
            raise RuntimeError(f"External: the runner observed step {t}, but the environment "
                               f"has executed {self.steps}; one External per episode, in order")

    def _observe_cb(self, t, action):
        self._sync(t, action)
        return jax.tree.map(np.asarray, self._observe(self.env, self.last))

    def _model_state_cb(self, t, action):
        self._sync(t, action)
        return jax.tree.map(np.asarray, self._model_state(self.env, self.last))

    @property
    def success(self) -> bool:
        """The environment's own ``info["is_success"]`` at any step so far."""
        return any(bool(i.get("is_success", False)) for i in self.infos)

    # ---------------------------------------------------------------- runner side
    def _check_reset(self, what: str) -> None:
        if self._specs is None:
            raise RuntimeError(f"External.{what}: call reset() first")

    def step(self, state: ExternalState, action) -> ExternalState:
        """Pure: commits ``action`` (the environment executes it when the next observation of
        the returned state is taken); a world's ``step(state, action)``."""
        return ExternalState(t=state.t + 1, action=jnp.asarray(action, jnp.float32))

    def render(self, state: ExternalState):
        """The observation of ``state`` (``observe``'s output, an ordered ``io_callback``); a
        world's ``render(state)``. Call :meth:`reset` first."""
        self._check_reset("render()")
        return io_callback(self._observe_cb, self._specs[0], state.t, state.action, ordered=True)

    def environment(self, drift_fn: Callable | None = None) -> Environment:
        """The runner's :class:`~wpjax.planning.Environment` (call :meth:`reset` first)."""
        self._check_reset("environment()")
        model_spec = self._specs[1]

        def step_fn(params, state: ExternalState, action) -> ExternalState:
            del params
            return self.step(state, action)

        def observe_fn(params, state: ExternalState):
            del params
            return self.render(state)

        def model_state_fn(params, state: ExternalState):
            del params
            return io_callback(self._model_state_cb, model_spec, state.t, state.action,
                               ordered=True)

        return Environment(step_fn=step_fn, observe_fn=observe_fn,
                           model_state_fn=model_state_fn, drift_fn=drift_fn or rms_distance)


class ExternalBatch:
    """Several :class:`External` environments stepped as one batch: the world of a ``vmap``-ped
    closed loop (:func:`wpjax.agent.external_episodes`), problem ``b`` in ``externals[b]``.

    An ``External``'s callbacks are ordered host effects, which JAX cannot ``vmap`` inside the
    runner's loops. Here they are ``jax.pure_callback`` calls (one host call for the whole
    batch per step); nothing about them needs ordering or uniqueness, since a call only
    executes an action once the state it sees has committed it (a repeated call of the same
    state executes nothing), and a problem's state commits an action only where the step is
    taken: the agent, whose step renders, steps it through :meth:`step_if`
    (:attr:`wpjax.planning.Environment.step_if_fn`). Each environment then executes exactly
    the steps its problem's log holds, in order, as an ``External`` alone does.

        batch = ExternalBatch([External(make_env(), observe=...) for _ in range(8)])
        states = batch.reset(seeds=[0, 1, ..., 7])
        episodes = external_episodes(agent, batch, params, frames, actions, goals, ...)
        [ext.success for ext in batch.externals]
    """

    def __init__(self, externals):
        self.externals = list(externals)
        if not self.externals:
            raise ValueError("ExternalBatch needs at least one External")
        dims = {e.action_dim for e in self.externals}
        if len(dims) != 1:
            raise ValueError(f"ExternalBatch: the environments' action sizes differ: {dims}")
        self.action_dim = dims.pop()
        self._spec = None

    def __len__(self) -> int:
        return len(self.externals)

    def reset(self, seeds=None, options=None) -> ExternalState:
        """Resets every environment (``seeds[b]``, ``options[b]``: one per environment, or
        None); returns the batch's start states (``[B]`` leaves, ``env = arange(B)``)."""
        n = len(self.externals)
        for name, v in (("seeds", seeds), ("options", options)):
            if v is not None and len(v) != n:
                raise ValueError(f"ExternalBatch.reset: {len(v)} {name} for {n} environments")
        for b, ext in enumerate(self.externals):
            ext.reset(seed=None if seeds is None else int(seeds[b]),
                      options=None if options is None else options[b])  # fmt: skip
        specs = [ext._specs[0] for ext in self.externals]
        if any(sp != specs[0] for sp in specs[1:]):
            raise ValueError("ExternalBatch: the environments' observations differ in shape "
                             f"or type: {specs}")
        self._spec = specs[0]
        return ExternalState(t=jnp.asarray([e.steps for e in self.externals], jnp.int32),
                             action=jnp.zeros((n, self.action_dim), jnp.float32),
                             env=jnp.arange(n, dtype=jnp.int32))  # fmt: skip

    def observations(self):
        """Every environment's current observation, stacked (``[B, ...]``)."""
        return jax.tree.map(lambda *x: np.stack(x), *[e.observation() for e in self.externals])

    @property
    def success(self) -> list[bool]:
        """Each environment's own success signal (:attr:`External.success`)."""
        return [e.success for e in self.externals]

    # ---------------------------------------------------------------- runner side
    def step(self, state: ExternalState, action) -> ExternalState:
        """Pure: commits ``action`` (as :meth:`External.step`)."""
        return dataclasses.replace(state, t=state.t + 1,
                                   action=jnp.asarray(action, jnp.float32))  # fmt: skip

    def step_if(self, state: ExternalState, action, on) -> ExternalState:
        """Pure: commits ``action`` where ``on``; elsewhere the state is unchanged."""
        action = jnp.asarray(action, jnp.float32)
        return dataclasses.replace(state, t=state.t + jnp.asarray(on, jnp.int32),
                                   action=jnp.where(on, action, state.action))  # fmt: skip

    def _observe_cb(self, env, t, action):
        env, t = np.broadcast_arrays(np.asarray(env), np.asarray(t))
        action = np.asarray(action)
        if env.ndim == 0:  # not batched
            return self._observe_one(int(env), t, action)
        action = np.broadcast_to(action, env.shape + action.shape[-1:])
        flat = [self._observe_one(int(e), tt, a) for e, tt, a in
                zip(env.reshape(-1), t.reshape(-1), action.reshape(-1, action.shape[-1]),
                    strict=True)]  # fmt: skip
        return jax.tree.map(lambda *x: np.stack(x).reshape(env.shape + x[0].shape), *flat)

    def _observe_one(self, env: int, t, action):
        if not 0 <= env < len(self.externals):
            raise RuntimeError(f"ExternalBatch: a state of environment {env}, the batch has "
                               f"{len(self.externals)}")
        return self.externals[env]._observe_cb(t, action)

    def render(self, state: ExternalState):
        """The observation of ``state`` (``observe``'s output; a host call that first executes
        the action ``state`` committed, if its environment has not). Call :meth:`reset`
        first."""
        if self._spec is None:
            raise RuntimeError("ExternalBatch.render(): call reset() first")
        return jax.pure_callback(self._observe_cb, self._spec, state.env, state.t,
                                 state.action, vmap_method="expand_dims")  # fmt: skip

    def environment(self, drift_fn: Callable | None = None) -> Environment:
        """The runner's :class:`~wpjax.planning.Environment` for one problem of the batch
        (``vmap`` the runner over the states of :meth:`reset`); the observation is the model
        state. Its step only commits, so the runner's ``lax.cond`` around it may become a
        select under ``vmap``: the observation that executes the step sees the state
        selected."""
        if self._spec is None:
            raise RuntimeError("ExternalBatch.environment(): call reset() first")

        def step_fn(params, state, action):
            del params
            return self.step(state, action)

        def observe_fn(params, state):
            del params
            return self.render(state)

        return Environment(step_fn=step_fn, observe_fn=observe_fn, model_state_fn=observe_fn,
                           drift_fn=drift_fn or rms_distance)


def _play_episode(external: External, e: int, steps: int, action_limit: float, seed: int,
                  smoothing: float) -> dict[str, np.ndarray]:
    """Episode ``e`` of :func:`collect_play`: its own random stream (``seed``, ``e``), so that
    an episode is the same whichever process plays it."""
    rng = np.random.default_rng([seed, e])
    external.reset(seed=seed + e)
    frames, actions, success = [], [], []
    v = np.zeros(external.action_dim)
    for _ in range(steps):
        frames.append(external.observation())
        success.append(bool(external.infos[-1].get("is_success", False)))
        noise = rng.normal(0.0, (1 - smoothing) * action_limit * 1.5, external.action_dim)
        v = np.clip(smoothing * v + noise, -action_limit, action_limit)
        actions.append(v.astype(np.float32))
        external.execute(v)
        if external.done:
            break
    return {"frames": np.stack(frames), "actions": np.stack(actions),
            "success": np.asarray(success)}


_WORKER: External | None = None  # the External of a collect_play worker process


def _worker_start(make_external: Callable[[], External]) -> None:
    global _WORKER
    # before anything touches JAX in this process: a worker on a GPU machine would otherwise
    # take its share of the GPU's memory for the few scalars External keeps
    jax.config.update("jax_platforms", "cpu")
    _WORKER = make_external()


def _worker_episode(args: tuple) -> dict[str, np.ndarray]:
    return _play_episode(_WORKER, *args)


def collect_play(external: External, out: str | Path, episodes: int, steps: int,
                 action_limit: float, dt: float, seed: int = 0, smoothing: float = 0.8,
                 metadata: dict | None = None, overwrite: bool = False,
                 progress: bool = True, workers: int = 1,
                 make_external: Callable[[], External] | None = None) -> Path:
    """Play data in an external environment, written as a wpjax dataset (atomically).

    Each episode resets the environment (``seed + e``) and runs ``steps`` smooth random
    velocities ``v_t = smoothing * v_{t-1} + noise``, clipped to ``action_limit``, the noise
    from the episode's own stream (``numpy.random.default_rng([seed, e])``); step ``t``
    stores the observation (``external``'s ``observe``, which must be a uint8 frame) before
    action ``t``, the action, and the environment's ``is_success`` (bool field ``success``).
    An episode ends early when the environment is done.

    ``workers > 1`` plays the episodes in that many processes (spawned), each with its own
    environment from ``make_external()`` (a picklable callable, e.g. a module-level function
    or a ``functools.partial`` of one), and gives the same dataset as one process: an
    environment of another package is a Python program that holds one core.
    """
    if workers < 1:
        raise ValueError(f"collect_play: workers must be >= 1, got {workers}")
    if workers > 1 and make_external is None:
        raise ValueError("collect_play: workers > 1 needs make_external, the environment's "
                         "factory for each worker process")
    jobs = [(e, steps, action_limit, seed, smoothing) for e in range(episodes)]
    bar = dict(total=episodes, unit="episode", desc="play", disable=not progress)
    if workers == 1:
        records = [_play_episode(external, *j) for j in tqdm(jobs, **bar)]
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                                 initializer=_worker_start,
                                 initargs=(make_external,)) as pool:  # fmt: skip
            records = list(tqdm(pool.map(_worker_episode, jobs), **bar))
    first = records[0]
    fields = {"frames": (first["frames"].shape[1:], np.uint8),
              "actions": ((external.action_dim,), np.float32), "success": ((), np.bool_)}
    md = {"kind": "play", "source": {"format": "external", "env": repr(external.env)},
          "dt": dt, "action_limit": action_limit, "n_views": first["frames"].shape[-1] // 3,
          "resolution": first["frames"].shape[1], "seed": seed, "play": {
              "policy": "smooth random velocity", "smoothing": smoothing,
              "noise": "numpy.random.default_rng([seed, episode])"},
          "frame_convention": "frame t is observed before action t",
          "generator": "wpjax.envs.external.collect_play",
          "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
          **(metadata or {})}
    with DatasetWriter(out, fields, [len(r["actions"]) for r in records], md,
                       overwrite=overwrite) as writer:
        for e, r in enumerate(records):
            writer.write(e, 0, **r)
    return Path(out)
