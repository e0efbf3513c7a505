"""WorldPlanner's agent: the learned world model, the play prior and an image reward, turned
into the pure functions the planners take.

A composition of models and :mod:`wpjax.planning` (DESIGN §1: the planners import no model;
this module hands them :class:`~wpjax.planning.PlanningProblem`,
:class:`~wpjax.planning.TrackingProblem` and :class:`~wpjax.planning.Environment`).

Choices (each one documented where it is made):

- **Rewards as potentials.** Every image reward of :mod:`wpjax.rewards` (geometric, latent
  distance, progress) scores a *state*: ``reward(params, frames, 0, goal)`` is a value ``φ`` of
  each frame (−pose cost, −latent distance, learned progress). Summed along a plan, a state
  score counts time spent near the goal and, with MCTS's ``max over truncation time`` of a
  cumulative sum of negative numbers, always prefers the first step. The agent therefore plans
  on the shaped reward ``r_t = φ(f_t) − φ(f_{t−1}) − w_a·‖a_t / a_max‖²`` (potential-based
  shaping, the same form as the oracle's ground-truth reward): sums telescope, so a node's MCTS
  score is ``φ(best frame reached through it) − φ(root)`` minus action costs, comparable across
  depths and largest for the plan that gets closest to the goal. The action term defaults to
  the geometric reward's (0.01 per ``‖a/a_max‖²``).
- **Where φ is computed.** ``φ`` of each generated frame is computed once, in the model step,
  and carried in the state (:class:`AgentState`) and the frame (:class:`AgentFrame`), so the
  reward needs no frame outside its window and every frame is scored exactly once. The goal the
  reward compares with (poses, an embedding, start and goal frames) lives in the state too:
  it is per problem, so it batches with the root state.
- **Frames.** An :class:`AgentFrame` is the generated uint8 image plus ``φ`` after and before
  the step. The plan stores them (the tree stores every edge's frames) and the MPC follows the
  images.
- **MPC distance** (:func:`image_distance`): per-step mean squared difference of the images in
  [0, 1] units. **Drift** (:func:`image_drift`): its square root (RMS pixel difference, [0, 1]
  units) between the camera image and the plan's expected frame.
- **Environment.** The real world (here the MJX scene) is stepped with the action, rendered at
  the world model's resolution, and the camera image and action are pushed into a history of
  ``h`` frames, the model state every search and MPC update starts from (:class:`EnvState`).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp

from wpjax.planning.cem import TrackingProblem
from wpjax.planning.runner import Environment
from wpjax.planning.tree import PlanningProblem
from wpjax.prior import ActionPrior
from wpjax.sim import is_scene
from wpjax.world_model import WorldModel, WorldModelState, init_state

if TYPE_CHECKING:  # the scene needs MuJoCo; the agent does not (external environments)
    from wpjax.sim import SimState

Array = jax.Array
PyTree = Any
World = Any
"""What the agent acts in: a :class:`~wpjax.sim.Scene` or an object with pure
``step(state, action)`` and ``render(state)`` (:class:`wpjax.envs.External`)."""

ValueFn = Callable[[PyTree, Array, PyTree], Array]
"""``value_fn(reward_params, frames uint8 [T, H, W, C], goal) -> φ [T]``."""


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class AgentState:
    """The model state the planners search from (a pytree; batch it with ``vmap``).

    Attributes:
        model: the world model's history (last ``h`` frames and actions).
        value: ``[]`` ``φ`` of the newest frame.
        goal: the reward's goal (a pytree: goal poses, an embedding, start and goal frames).
    """

    model: WorldModelState
    value: Array
    goal: PyTree


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class AgentFrame:
    """One frame of a plan (or one camera observation).

    Attributes:
        image: uint8 ``[H, W, C]``.
        value: ``[]`` ``φ`` of ``image``.
        prev_value: ``[]`` ``φ`` of the frame before it (an observation: ``value``).
    """

    image: Array
    value: Array
    prev_value: Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class EnvState:
    """The world and the agent's view of it.

    Attributes:
        sim: the world's state: the simulator's :class:`~wpjax.sim.SimState` (the ground
            truth), or an external environment's :class:`~wpjax.envs.ExternalState`.
        agent: the history of camera frames and executed actions, as an :class:`AgentState`.
    """

    sim: SimState | Any
    agent: AgentState


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class AgentParams:
    """Parameters of the agent's models (a pytree).

    Attributes:
        world_model: the denoiser's parameters.
        prior: the action prior's parameters.
        reward: the reward's parameters (tracker, encoder, progress network, or ``None``).
        tracking: the parameters of :attr:`Agent.tracking_model` when it is a network of its
            own (a smaller world model that only the MPC steps in); ``None``: the MPC takes
            ``world_model``'s.
    """

    world_model: PyTree
    prior: PyTree
    reward: PyTree
    tracking: PyTree = None


def state_value(reward_fn: Callable, action_dim: int) -> ValueFn:
    """``φ`` of a DESIGN §3 reward: its value at zero action, ``[T]`` for frames ``[T, ...]``."""

    def value_fn(params: PyTree, frames: Array, goal: PyTree) -> Array:
        zeros = jnp.zeros((frames.shape[0], action_dim), jnp.float32)
        return jnp.asarray(reward_fn(params, frames, zeros, goal), jnp.float32)

    return value_fn


def image_distance(params: PyTree, frames: AgentFrame, reference: AgentFrame) -> Array:
    """The MPC's distance: per-step mean squared image difference in [0, 1] units, ``[W]``."""
    del params
    d = (frames.image.astype(jnp.float32) - reference.image.astype(jnp.float32)) / 255.0
    return jnp.mean(d.reshape(d.shape[0], -1) ** 2, axis=1)


def image_drift(obs: AgentFrame, expected: AgentFrame) -> Array:
    """The runner's drift: RMS pixel difference in [0, 1] units, ``[]``."""
    d = (obs.image.astype(jnp.float32) - expected.image.astype(jnp.float32)) / 255.0
    return jnp.sqrt(jnp.mean(d * d))


@dataclasses.dataclass(frozen=True)
class AgentConfig:
    """Static settings of the shaped reward.

    Attributes:
        action_weight: ``w_a`` of ``w_a·‖a / a_max‖²`` per step.
        action_limit: ``a_max`` (m/s); the scene's limit.
    """

    action_weight: float = 0.01
    action_limit: float = 0.2

    def __post_init__(self) -> None:
        if self.action_weight < 0 or self.action_limit <= 0:
            raise ValueError(
                f"AgentConfig: action_weight >= 0 and action_limit > 0, got "
                f"{self.action_weight}, {self.action_limit}"
            )


@dataclasses.dataclass(frozen=True, eq=False)
class Agent:
    """The static half of the agent; pair it with :class:`AgentParams`.

    Identity-hashed (``eq=False``): its pure functions are built once per agent, so planners
    that take them as static arguments hit their jit caches.

    Attributes:
        world_model: the world model.
        prior: the play action prior (its chunks are the tree's edges).
        value_fn: ``φ`` (see :func:`state_value`).
        config: the shaped reward's settings.
        tracking_model: the world model the MPC tracks in (:meth:`tracking_problem`), to
            trade the MPC's fidelity over its short window for its latency while the search
            keeps its own model. Either ``world_model``'s network with another sampler (e.g.
            one Euler step, :func:`wpjax.world_model.with_sampler`) or group-norm statistics
            (:func:`wpjax.world_model.with_fast_variance`), which takes ``world_model``'s
            parameters unless :attr:`AgentParams.tracking` is given; or a network of its own
            (fewer levels or res blocks, trained on the same data) with the same history,
            frame channels and action size, which takes :attr:`AgentParams.tracking`.
            ``None``: ``world_model``.
    """

    world_model: WorldModel
    prior: ActionPrior
    value_fn: ValueFn
    config: AgentConfig = AgentConfig()
    tracking_model: WorldModel | None = None

    def __post_init__(self) -> None:
        if self.tracking_model is not None:
            mine, theirs = self.world_model.config.denoiser, self.tracking_model.config.denoiser
            keys = ("history", "frame_channels", "action_dim")
            if any(getattr(mine, k) != getattr(theirs, k) for k in keys):
                raise ValueError(
                    "tracking_model steps the world model's state, so its "
                    + ", ".join(keys) + " must be world_model's: "
                    + ", ".join(f"{k} {getattr(theirs, k)} against {getattr(mine, k)}"
                                for k in keys)
                )  # fmt: skip
        wm, pr = self.world_model.config.denoiser, self.prior.config.net
        if pr.context > wm.history:
            raise ValueError(
                f"the prior conditions on {pr.context} frames but the world model keeps only "
                f"{wm.history}"
            )
        if (pr.frame_channels, pr.action_dim) != (wm.frame_channels, wm.action_dim):
            raise ValueError(
                f"prior (channels {pr.frame_channels}, actions {pr.action_dim}) and world model "
                f"(channels {wm.frame_channels}, actions {wm.action_dim}) do not match"
            )

    @property
    def history(self) -> int:
        """``h``, frames of history in the model state."""
        return self.world_model.history

    @property
    def chunk(self) -> int:
        """``T_chunk``, steps per prior chunk (one tree edge)."""
        return self.prior.chunk

    @property
    def mpc_model(self) -> WorldModel:
        """The world model the MPC tracks in: :attr:`tracking_model`, else the world model."""
        return self.world_model if self.tracking_model is None else self.tracking_model

    @property
    def tracking_network_own(self) -> bool:
        """Whether :attr:`tracking_model` is another network than the world model's (it then
        needs :attr:`AgentParams.tracking`)."""
        if self.tracking_model is None:
            return False
        mine, theirs = self.world_model.config.denoiser, self.tracking_model.config.denoiser
        return dataclasses.replace(theirs, fast_variance=mine.fast_variance) != mine

    def _step_fn(self, wm: WorldModel, tracking: bool = False) -> Callable:
        """One agent step in world model ``wm``: the next frame and its value; ``tracking``:
        with :attr:`AgentParams.tracking` where it is given."""
        value_fn, own = self.value_fn, tracking and self.tracking_network_own

        def step_fn(params: AgentParams, state: AgentState, action: Array, key: Array):
            wm_params = params.world_model
            if tracking and params.tracking is not None:
                wm_params = params.tracking
            elif own:
                raise ValueError(
                    "the agent's tracking_model is a network of its own "
                    f"({wm.config.denoiser}); give its parameters as AgentParams.tracking"
                )
            model, image = wm.step(wm_params, state.model, action, key)
            value = value_fn(params.reward, image[None], state.goal)[0]
            frame = AgentFrame(image=image, value=value, prev_value=state.value)
            return AgentState(model=model, value=value, goal=state.goal), frame

        return step_fn

    @functools.cached_property
    def fns(self) -> dict[str, Callable]:
        """The agent's pure functions (built once); ``tracking_step_fn`` is ``step_fn`` in
        :attr:`tracking_model` (the same function without one)."""
        prior = self.prior
        w_a, a_max = self.config.action_weight, self.config.action_limit
        step_fn = self._step_fn(self.world_model)
        tracking_step_fn = (step_fn if self.tracking_model is None
                            else self._step_fn(self.mpc_model, tracking=True))  # fmt: skip

        def prior_fn(params: PyTree, state: AgentState, key: Array, num: int) -> Array:
            return prior.sample(params, state.model, key, num)

        def reward_fn(params: PyTree, frames: AgentFrame, actions: Array, goal: PyTree):
            del params, goal  # φ was computed in the step, against the state's goal
            a = jnp.asarray(actions, jnp.float32) / a_max
            return frames.value - frames.prev_value - w_a * jnp.sum(a * a, axis=-1)

        return dict(step_fn=step_fn, prior_fn=prior_fn, reward_fn=reward_fn,
                    tracking_step_fn=tracking_step_fn)

    def initial_state(
        self, params: AgentParams, frames: Array, actions: Array, goal: PyTree
    ) -> AgentState:
        """The state after ``frames [h, H, W, C]`` (uint8, oldest first) reached with
        ``actions [h, A]`` (``actions[i]`` led to ``frames[i]``), for ``goal``."""
        model = init_state(frames, actions)
        wm = self.world_model.config.denoiser
        if model.frames.shape[0] != wm.history or model.frames.shape[-1] != wm.frame_channels:
            raise ValueError(
                f"initial_state: frames must be uint8 [{wm.history}, H, W, {wm.frame_channels}], "
                f"got {model.frames.shape}"
            )
        value = self.value_fn(params.reward, model.frames[-1:], goal)[0]
        return AgentState(model=model, value=value, goal=goal)

    def planning_problem(self, params: AgentParams, root: AgentState) -> PlanningProblem:
        """MCTS's problem: world-model steps, prior chunks, the shaped reward."""
        f = self.fns
        return PlanningProblem(
            step_fn=f["step_fn"],
            prior_fn=f["prior_fn"],
            reward_fn=f["reward_fn"],
            model_params=params,
            prior_params=params.prior,
            root_state=root,
        )

    def tracking_problem(self, params: AgentParams) -> TrackingProblem:
        """The MPC's problem: steps in :attr:`tracking_model` (or the world model),
        :func:`image_distance`, the shaped reward."""
        f = self.fns
        return TrackingProblem(
            step_fn=f["tracking_step_fn"],
            distance_fn=image_distance,
            reward_fn=f["reward_fn"],
            model_params=params,
        )

    @functools.lru_cache(maxsize=8)  # noqa: B019 (the agent is identity-hashed and long-lived)
    def _env_fns(self, world: World) -> dict[str, Callable]:
        value_fn = self.value_fn

        def pushed(params: AgentParams, state: EnvState, sim, action: Array) -> EnvState:
            image = world.render(sim)
            a = state.agent
            model = WorldModelState(
                frames=jnp.concatenate([a.model.frames[1:], image[None]]),
                actions=jnp.concatenate([a.model.actions[1:], action[None].astype(jnp.float32)]),
            )
            value = value_fn(params.reward, image[None], a.goal)[0]
            return EnvState(sim=sim, agent=AgentState(model=model, value=value, goal=a.goal))

        def env_step(params: AgentParams, state: EnvState, action: Array) -> EnvState:
            return pushed(params, state, world.step(state.sim, action), action)

        def env_step_if(params: AgentParams, state: EnvState, action: Array,
                        on: Array) -> EnvState:
            # the world commits the step only where `on`, its render sees that (a batch of
            # external environments, which must not execute a step not taken)
            new = pushed(params, state, world.step_if(state.sim, action, on), action)
            return jax.tree.map(lambda n, o: jnp.where(on, n, o), new, state)

        def observe_fn(params: AgentParams, state: EnvState) -> AgentFrame:
            del params
            a = state.agent
            return AgentFrame(image=a.model.frames[-1], value=a.value, prev_value=a.value)

        def model_state_fn(params: AgentParams, state: EnvState) -> AgentState:
            del params
            return state.agent

        fns = dict(env_step=env_step, observe_fn=observe_fn, model_state_fn=model_state_fn)
        if hasattr(world, "step_if"):
            fns["env_step_if"] = env_step_if
        return fns

    def environment(self, world: World, params: AgentParams) -> Environment:
        """The runner's environment: ``world`` stepped, rendered and pushed into the history;
        the drift is :func:`image_drift`.

        ``world`` is a :class:`~wpjax.sim.Scene` (pure, batchable) or any object with pure
        ``step(state, action) -> state`` and ``render(state) -> uint8 [H, W, C]``, e.g. a
        :class:`wpjax.envs.External` around another package's environment (its ``render`` is
        an ordered host callback that executes the committed action). A world with
        ``step_if(state, action, on)`` (:class:`wpjax.envs.ExternalBatch`) is stepped through
        it (:attr:`~wpjax.planning.Environment.step_if_fn`), so that under ``vmap`` a problem
        commits only the steps it takes."""
        f = self._env_fns(world)
        return Environment(
            step_fn=f["env_step"],
            observe_fn=f["observe_fn"],
            model_state_fn=f["model_state_fn"],
            drift_fn=image_drift,
            params=params,
            step_if_fn=f.get("env_step_if"),
        )

    def env_state(
        self,
        world: World,
        params: AgentParams,
        sim: PyTree,
        frames: Array,
        actions: Array,
        goal: PyTree,
    ) -> EnvState:
        """The environment state of ``sim`` (the world's state) seen through the history
        ``frames``/``actions`` (:meth:`initial_state`); ``frames[-1]`` must be
        ``world.render(sim)``."""
        if is_scene(world):
            cfg = world.config
            shape = (cfg.resolution, cfg.resolution, 3 * cfg.n_views)
            if tuple(jnp.shape(frames)[1:]) != shape:
                raise ValueError(
                    f"env_state: {world.name} renders {list(shape)} frames, the history holds "
                    f"{list(jnp.shape(frames)[1:])}"
                )
        return EnvState(sim=sim, agent=self.initial_state(params, frames, actions, goal))


__all__ = [
    "Agent",
    "AgentConfig",
    "AgentFrame",
    "AgentParams",
    "AgentState",
    "EnvState",
    "ValueFn",
    "World",
    "image_distance",
    "image_drift",
    "state_value",
]
