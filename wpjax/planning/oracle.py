"""The oracle demonstrator: MCTS and CEM-MPC with the MJX scene itself as the world model.

A composition of :mod:`wpjax.planning` and :mod:`wpjax.sim` (DESIGN §1): the builders here turn
a :class:`~wpjax.sim.Scene` into the pure functions the planners take, and
:func:`wpjax.planning.oracle_loop.run_oracle` plans with MCTS on the true simulator and
executes with CEM-MPC and re-planning on it, closed loop, for a batch of start states. It is
the upper bound the learned models are compared with.

Choices (each one documented where it is made):

- **Model state and frames.** The model state is the :class:`~wpjax.sim.SimState` itself
  (``qpos``/``qvel``, complete and tiny). A frame is a :class:`Frame` of *poses*, not a
  rendered image: the ground-truth reward and the plan-following distance are defined on poses,
  so an image would only be rendered to be ignored (and the tree stores every edge's frames:
  ``[1 + E·K, T_chunk, 64, 64, 3]`` uint8 per problem buys nothing here). A frame also carries
  the poses *before* its step (so a progress reward needs no state outside its window) and the
  sim state after it (so the closed loop can resume from a logged observation exactly).
- **Reward** (:func:`pose_reward`): a progress reward ``r_t = φ(s_t) − φ(s_{t−1}) − c_a‖a_t /
  a_max‖²`` on the potential ``φ = −(e_pos/5 cm + e_yaw/0.3 rad) − w_c·relu(gap − 8 cm)/5 cm``
  (:func:`potential`). Sums telescope, so MCTS's score (path return plus the best truncated
  rollout return) is ``φ(best state reached through the node) − φ(root)``, minus action costs:
  comparable across depths and maximal for the plan that gets closest to the goal. The scales
  are the success thresholds (5 cm, 0.3 rad), so ``φ > −1`` implies success at 5 cm/0.3 rad.
  The yaw error is the chord ``|e^{iΔ} − 1| = 2|sin(Δ/2)|`` (≈ ``|Δ|`` near 0, smooth and
  periodic) and norms are softened by ``ε = 1 mm`` so ``jax.grad`` is finite everywhere,
  including at the goal. The small contact term pulls the pusher to within 8 cm of the T's
  centre of mass (the T reaches 79 mm from it) when nothing else changes, so a tree whose
  chunks touch nothing still has a gradient toward the T. No success bonus: it is not
  differentiable and the potential already peaks at the goal.
- **Prior** (:func:`chunk_prior`): smooth random chunks, play-like: a cubic spline through
  ``n`` velocity knots at a constant speed drawn in ``[0.25, 1]·a_max``, heading turning by a
  Gaussian random walk from knot to knot; with probability ``toward_prob`` the initial heading
  aims at a random point within 6 cm of an object's centre (play approaches and pushes
  objects), else it is uniform. The first knot blends in the pusher's current velocity
  (``carry``) so consecutive chunks join smoothly. The prior sees the state, never the goal.
- **Plan following** (:func:`follow_distance`) and **drift** (:func:`pose_drift`): squared
  (resp. plain) distance between object positions, yaw chords converted to metres with
  ``5 cm / 0.3 rad``, and the pusher position; the MPC's distance is in ``cm²``.
- **Closed loop**: :mod:`wpjax.planning.oracle_loop` (:func:`run_oracle`).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp

from wpjax.planning.cem import TrackingProblem
from wpjax.planning.runner import Environment
from wpjax.planning.splines import interpolate
from wpjax.planning.tree import Array, PlanningProblem, PyTree, rollout

if TYPE_CHECKING:  # annotations only: the scene is passed in (settings import no MuJoCo)
    from wpjax.sim import Scene, SimState


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Frame:
    """What the oracle model "sees" after one step (one frame of a plan).

    Attributes:
        poses: ``[n_bodies, 3]`` object poses after the step (x, y in m, yaw in rad).
        pusher: ``[2]`` pusher centre after the step (m).
        prev_poses: ``[n_bodies, 3]`` object poses before the step.
        prev_pusher: ``[2]`` pusher centre before the step.
        state: the :class:`~wpjax.sim.SimState` after the step.
    """

    poses: Array
    pusher: Array
    prev_poses: Array
    prev_pusher: Array
    state: SimState


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class RewardParams:
    """Scales of the ground-truth pose reward (see :func:`potential`, :func:`pose_reward`).

    Attributes:
        pos_scale: metres per unit of position error (the 5 cm success threshold).
        yaw_scale: radians per unit of yaw error (the 0.3 rad threshold).
        contact_weight: weight of the pusher-to-object term, per ``pos_scale`` of gap.
        contact_radius: distance from the nearest object centre within which that term is 0.
        action_weight: per-step cost of ``‖a / action_limit‖²`` (at most 2 per step).
        action_limit: m/s; the problem builders set it to the scene's limit.
        eps: softening length of the norms (m, and rad for the chord).
    """

    pos_scale: float = 0.05
    yaw_scale: float = 0.3
    contact_weight: float = 0.2
    contact_radius: float = 0.08
    action_weight: float = 0.01
    action_limit: float = 0.2
    eps: float = 1e-3


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class DistanceParams:
    """Scales of the plan-following distance and the drift.

    Attributes:
        length: the MPC's distance unit (m): ``follow_distance`` is in ``length²`` (cm²).
        yaw_length: metres one radian of yaw chord counts as (5 cm / 0.3 rad).
        pusher_weight: weight of the pusher-position term relative to object positions.
    """

    length: float = 0.01
    yaw_length: float = 0.05 / 0.3
    pusher_weight: float = 1.0


@dataclasses.dataclass(frozen=True)
class OracleConfig:
    """Static settings of the oracle's prior, reward, distances and closed loop.

    Attributes:
        chunk_steps: ``T_chunk``, control steps per prior chunk (8 = 1.44 s).
        prior_knots: velocity knots per chunk (cubic spline through them).
        toward_prob: probability that a chunk starts heading at an object.
        aim_radius: such a chunk aims at a uniform point within this radius (m) of the centre.
        speed_range: chunk speed range as fractions of the action limit.
        turn_std: std of the heading change from one knot to the next (rad).
        carry: weight of the pusher's current velocity in the first knot.
        reward: :class:`RewardParams`.
        distance: :class:`DistanceParams`.
        stop_pos_m: end the episode once the T is within this position error (and
            ``stop_yaw_rad``) after a plan segment; ``None``: use the whole step budget.
        stop_yaw_rad: the yaw bound of that stop.
        min_plan_return: execute a plan only if its ground-truth return (the reward summed
            along it) exceeds this; else the segment executes nothing and the next one plans
            again from the same state with a fresh key (no plan better than resting was found,
            so the T rests). ``None``: execute every plan.
    """

    chunk_steps: int = 8
    prior_knots: int = 3
    toward_prob: float = 0.6
    aim_radius: float = 0.06
    speed_range: tuple[float, float] = (0.25, 1.0)
    turn_std: float = 0.5
    carry: float = 0.5
    reward: RewardParams = dataclasses.field(default_factory=RewardParams)
    distance: DistanceParams = dataclasses.field(default_factory=DistanceParams)
    stop_pos_m: float | None = None
    stop_yaw_rad: float = 0.3
    min_plan_return: float | None = 0.0

    def __post_init__(self) -> None:
        if self.chunk_steps < 1 or not 1 <= self.prior_knots <= self.chunk_steps:
            raise ValueError(
                f"OracleConfig needs chunk_steps >= 1 and 1 <= prior_knots <= chunk_steps, "
                f"got {self.chunk_steps}, {self.prior_knots}"
            )
        lo, hi = self.speed_range
        if not 0.0 <= lo <= hi <= 1.0:
            raise ValueError(
                f"OracleConfig.speed_range must satisfy 0 <= lo <= hi <= 1, got {self.speed_range}"
            )
        if not 0.0 <= self.toward_prob <= 1.0 or not 0.0 <= self.carry <= 1.0:
            raise ValueError("OracleConfig.toward_prob and carry must lie in [0, 1]")


# --------------------------------------------------------------------------- reward, distance


def _soft_norm(v: Array, eps: float) -> Array:
    """``sqrt(‖v‖² + ε²) − ε`` over the last axis: 0 at 0, ≈ ``‖v‖`` beyond ``ε``, smooth."""
    return jnp.sqrt(jnp.sum(v * v, axis=-1) + eps * eps) - eps


def _yaw_chord(dyaw: Array) -> Array:
    """``|e^{iΔ} − 1| = 2|sin(Δ/2)|``: ≈ ``|Δ|`` for small ``Δ``, periodic, 2 at ``π``."""
    return jnp.stack([jnp.cos(dyaw) - 1.0, jnp.sin(dyaw)], axis=-1)


def pose_error_units(params: RewardParams, poses: Array, goal: Array) -> Array:
    """``Σ_bodies e_pos/pos_scale + e_yaw/yaw_scale`` (softened), ``[...]`` from ``[..., n, 3]``."""
    e_pos = _soft_norm(poses[..., :2] - goal[..., :2], params.eps)
    e_yaw = _soft_norm(_yaw_chord(poses[..., 2] - goal[..., 2]), params.eps)
    return jnp.sum(e_pos / params.pos_scale + e_yaw / params.yaw_scale, axis=-1)


def potential(params: RewardParams, poses: Array, pusher: Array, goal: Array) -> Array:
    """The potential ``φ ≤ 0`` of a configuration; ``0`` exactly at the goal.

    ``φ = −Σ_bodies (e_pos/pos_scale + e_yaw/yaw_scale) − w_c·relu(gap − r_c)/pos_scale`` with
    ``gap`` the (softened) distance from the pusher to the nearest object centre.

    Args:
        params: scales.
        poses: ``[..., n_bodies, 3]`` object poses.
        pusher: ``[..., 2]`` pusher centre.
        goal: ``[n_bodies, 3]`` goal poses.

    Returns:
        ``[...]``.
    """
    err = pose_error_units(params, poses, goal)
    gap = jnp.min(_soft_norm(pusher[..., None, :] - poses[..., :2], params.eps), axis=-1)
    contact = params.contact_weight * jax.nn.relu(gap - params.contact_radius) / params.pos_scale
    return -(err + contact)


def pose_reward(params: RewardParams, frames: Frame, actions: Array, goal: Array) -> Array:
    """Ground-truth progress reward ``r_t = φ(s_t) − φ(s_{t−1}) − c_a‖a_t/a_max‖²``.

    The ``reward_fn`` of the oracle planners (DESIGN §3 signature): pure and differentiable in
    the frames and actions.

    Args:
        params: :class:`RewardParams`.
        frames: :class:`Frame` ``[T]``.
        actions: ``[T, A]``.
        goal: ``[n_bodies, 3]`` goal poses (``scene.goal``).

    Returns:
        ``[T]`` float32.
    """
    now = potential(params, frames.poses, frames.pusher, goal)
    before = potential(params, frames.prev_poses, frames.prev_pusher, goal)
    a = actions.astype(jnp.float32) / params.action_limit
    return (now - before - params.action_weight * jnp.sum(a * a, axis=-1)).astype(jnp.float32)


def _frame_sq_distance(params: DistanceParams, a: Frame, b: Frame) -> Array:
    """Squared configuration distance in m², ``[...]``."""
    d_pos = jnp.sum((a.poses[..., :2] - b.poses[..., :2]) ** 2, axis=(-1, -2))
    chord = _yaw_chord(a.poses[..., 2] - b.poses[..., 2])
    d_yaw = params.yaw_length**2 * jnp.sum(chord**2, axis=(-1, -2))
    d_push = params.pusher_weight * jnp.sum((a.pusher - b.pusher) ** 2, axis=-1)
    return d_pos + d_yaw + d_push


def follow_distance(params: DistanceParams, frames: Frame, reference: Frame) -> Array:
    """The MPC's plan-following distance per step, in ``length²`` (cm² by default).

    ``Σ_bodies ‖Δxy‖² + (yaw_length·chord(Δyaw))² + pusher_weight·‖Δpusher‖²``, scaled.

    Args:
        params: :class:`DistanceParams`.
        frames: :class:`Frame` ``[W]`` predicted by a candidate.
        reference: :class:`Frame` ``[W]`` of the plan.

    Returns:
        ``[W]`` float32.
    """
    return (_frame_sq_distance(params, frames, reference) / params.length**2).astype(jnp.float32)


def pose_drift(params: DistanceParams, obs: Frame, expected: Frame) -> Array:
    """The runner's drift: ``sqrt`` of the configuration distance, in metres."""
    return jnp.sqrt(_frame_sq_distance(params, obs, expected)).astype(jnp.float32)


# --------------------------------------------------------------------------- model, prior


def observe(scene: Scene, state: SimState) -> Frame:
    """The :class:`Frame` of a state at rest in time (``prev_*`` = the current poses)."""
    poses, pusher = scene.poses(state), scene.pusher(state)
    return Frame(poses=poses, pusher=pusher, prev_poses=poses, prev_pusher=pusher, state=state)


def pusher_velocity(state: SimState) -> Array:
    """``[2]`` pusher velocity: ``qvel[:2]`` (the pusher's slide joints come first, see
    :class:`~wpjax.sim.SimState`)."""
    return state.qvel[..., :2]


@functools.lru_cache(maxsize=32)
def _functions(scene: Scene, config: OracleConfig) -> dict[str, Callable]:
    """The oracle's pure functions for ``(scene, config)``, built once so that the same
    function objects (static fields of the problems) hit the jit caches."""
    if scene.action_dim != 2:
        raise ValueError(f"the oracle prior expects a 2-D pusher action, got {scene.action_dim}")
    limit = float(scene.action_limit)
    t_chunk, n_knots = config.chunk_steps, config.prior_knots

    def step_fn(params: PyTree, state: SimState, action: Array, key: Array):
        del params, key  # the true sim: deterministic, no parameters
        new = scene.step(state, action)
        frame = Frame(
            poses=scene.poses(new),
            pusher=scene.pusher(new),
            prev_poses=scene.poses(state),
            prev_pusher=scene.pusher(state),
            state=new,
        )
        return new, frame

    def prior_fn(params: PyTree, state: SimState, key: Array, num: int) -> Array:
        del params
        k_mode, k_body, k_r, k_phi, k_free, k_turn, k_speed = jax.random.split(key, 7)
        pusher, poses = scene.pusher(state), scene.poses(state)
        body = jax.random.randint(k_body, (num,), 0, poses.shape[0])
        r = config.aim_radius * jnp.sqrt(jax.random.uniform(k_r, (num,)))
        phi = jax.random.uniform(k_phi, (num,), maxval=2 * jnp.pi)
        aim = poses[body, :2] + r[:, None] * jnp.stack([jnp.cos(phi), jnp.sin(phi)], -1)
        d = aim - pusher  # [num, 2]
        toward = jnp.arctan2(d[:, 1], d[:, 0])
        free = jax.random.uniform(k_free, (num,), maxval=2 * jnp.pi)
        heading = jnp.where(jax.random.uniform(k_mode, (num,)) < config.toward_prob, toward, free)
        turns = config.turn_std * jax.random.normal(k_turn, (num, n_knots))
        headings = heading[:, None] + jnp.cumsum(turns.at[:, 0].set(0.0), axis=1)  # [num, n]
        lo, hi = config.speed_range
        speed = limit * jax.random.uniform(k_speed, (num, 1), minval=lo, maxval=hi)
        knots = speed[..., None] * jnp.stack([jnp.cos(headings), jnp.sin(headings)], -1)
        v_now = jnp.clip(pusher_velocity(state), -limit, limit)
        knots = knots.at[:, 0].set(config.carry * v_now + (1.0 - config.carry) * knots[:, 0])
        kind = "cubic" if n_knots > 2 else "linear"
        actions = interpolate(knots, t_chunk, kind)  # [num, T, 2]
        return jnp.clip(actions, -limit, limit).astype(jnp.float32)

    def observe_fn(params: PyTree, state: SimState) -> Frame:
        del params
        return observe(scene, state)

    def env_step(params: PyTree, state: SimState, action: Array) -> SimState:
        del params
        return scene.step(state, action)

    def drift_fn(obs: Frame, expected: Frame) -> Array:
        return pose_drift(config.distance, obs, expected)

    return dict(
        step_fn=step_fn,
        prior_fn=prior_fn,
        observe_fn=observe_fn,
        env_step=env_step,
        drift_fn=drift_fn,
    )


def sim_step_fn(scene: Scene, config: OracleConfig = OracleConfig()) -> Callable:
    """``step_fn(params, state, action, key) -> (state, Frame)``: one true sim step (params and
    key unused)."""
    return _functions(scene, config)["step_fn"]


def chunk_prior(scene: Scene, config: OracleConfig = OracleConfig()) -> Callable:
    """``prior_fn(params, state, key, num) -> actions [num, T_chunk, 2]`` (params unused): the
    smooth, play-like random chunk sampler of the module docstring; actions within the limit."""
    return _functions(scene, config)["prior_fn"]


def _reward_params(scene: Scene, config: OracleConfig) -> RewardParams:
    return dataclasses.replace(config.reward, action_limit=float(scene.action_limit))


def planning_problem(
    scene: Scene, root_state: SimState, config: OracleConfig = OracleConfig()
) -> PlanningProblem:
    """MCTS's problem: the true sim, the random chunk prior, the pose reward, ``scene.goal``."""
    fns = _functions(scene, config)
    return PlanningProblem(
        step_fn=fns["step_fn"],
        prior_fn=fns["prior_fn"],
        reward_fn=pose_reward,
        reward_params=_reward_params(scene, config),
        goal=scene.goal,
        root_state=root_state,
    )


def tracking_problem(scene: Scene, config: OracleConfig = OracleConfig()) -> TrackingProblem:
    """The MPC's problem: the true sim, :func:`follow_distance`, the pose reward (used only with
    ``CEMConfig.reward_weight > 0``)."""
    return TrackingProblem(
        step_fn=_functions(scene, config)["step_fn"],
        distance_fn=follow_distance,
        reward_fn=pose_reward,
        distance_params=config.distance,
        reward_params=_reward_params(scene, config),
        goal=scene.goal,
    )


def environment(scene: Scene, config: OracleConfig = OracleConfig()) -> Environment:
    """The runner's environment: the true sim, observed as a :class:`Frame`, drift in metres."""
    fns = _functions(scene, config)
    return Environment(
        step_fn=fns["env_step"], observe_fn=fns["observe_fn"], drift_fn=fns["drift_fn"]
    )


def replay(scene: Scene, state: SimState, actions: Array) -> tuple[SimState, Frame]:
    """Execute ``actions [T, 2]`` on the sim from ``state`` (``lax.scan``): ``(final, frames)``."""
    return rollout(sim_step_fn(scene), None, state, actions, jax.random.key(0))


# --------------------------------------------------------------------------- closed loop


__all__ = [
    "DistanceParams",
    "Frame",
    "OracleConfig",
    "RewardParams",
    "chunk_prior",
    "environment",
    "follow_distance",
    "observe",
    "planning_problem",
    "pose_drift",
    "pose_error_units",
    "pose_reward",
    "potential",
    "replay",
    "sim_step_fn",
    "tracking_problem",
]
