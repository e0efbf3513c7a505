"""The geometric reward: an explicit objective on object poses tracked from the frames.

``r_t = −Σ_bodies (e_pos / pos_scale + e_yaw / yaw_scale) − action_weight · ‖a_t / action_limit‖²``

with ``e_pos`` the distance (m) between a body's tracked position and its goal, and ``e_yaw``
its yaw error over the body's symmetry period ``P`` (2π for the T, π/2 for a cube), measured as
the scaled chord ``(P/π)·|sin(π·Δ/P)|``: ``≈ |Δ|`` for small errors, periodic, at most ``P/π``
(2 rad for the T, at Δ = π). Both are softened, ``sqrt(e² + ε²) − ε`` with ``ε = eps``, so the
reward is smooth everywhere, its maximum included (a plain norm has an infinite-slope cone at
the goal and a NaN gradient there).

Scales (:class:`GeometricRewardConfig`), the same as the oracle's ground-truth reward
(:mod:`wpjax.planning.oracle`) so rewards are comparable: ``pos_scale = 5 cm`` and
``yaw_scale = 0.3 rad`` are the success thresholds (a step with ``r > −1`` is within 5 cm and
0.3 rad), i.e. ``w_pos = 20 /m`` and ``w_yaw = 3.3 /rad``; the action term costs
``action_weight = 0.01`` per ``‖a / a_max‖²`` (at most 0.02 a step at full speed on both
axes, as much as 1 mm of position error), a mild preference for slow, short pushes.

The reward follows DESIGN §3: ``reward(params, frames [T, H, W, C], actions [T, A], goal) ->
[T]`` with ``params`` the tracker's parameters; ``goal`` is either goal poses
``[n_bodies, 3]`` (e.g. ``scene.goal``) or a goal frame ``[H, W, C]`` whose tracked poses are
used. Frames are uint8 or float in [-1, 1] (the world model's network scale); with float frames
it is differentiable in the frames and the actions (``jax.grad`` / ``vmap`` / ``jit`` apply).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp

from wpjax.rewards.tracker import Tracker

RewardFn = Callable[[object, jax.Array, jax.Array, jax.Array], jax.Array]


@dataclasses.dataclass(frozen=True)
class GeometricRewardConfig:
    """Scales of the geometric reward (module docstring).

    Attributes:
        pos_scale: metres of position error per unit of cost (``w_pos = 1 / pos_scale``).
        yaw_scale: radians of yaw error per unit of cost (``w_yaw = 1 / yaw_scale``).
        action_weight: cost of ``‖a / action_limit‖²`` per step.
        action_limit: the scene's action limit (m/s).
        eps: softening of both errors (m for the position, rad for the yaw).
    """

    pos_scale: float = 0.05
    yaw_scale: float = 0.3
    action_weight: float = 0.01
    action_limit: float = 0.2
    eps: float = 1e-3

    def __post_init__(self) -> None:
        if min(self.pos_scale, self.yaw_scale, self.action_limit, self.eps) <= 0:
            raise ValueError("pos_scale, yaw_scale, action_limit and eps must be > 0")
        if self.action_weight < 0:
            raise ValueError(f"action_weight must be >= 0, got {self.action_weight}")


def _soft(e2, eps: float):
    """``sqrt(e² + ε²) − ε`` from the squared error ``e²``."""
    return jnp.sqrt(e2 + eps * eps) - eps


def pose_errors_soft(poses, goal, periods, eps: float):
    """Softened position error (m) and yaw chord error (rad), each ``[..., n]``.

    Args:
        poses: ``[..., n, 3]``.
        goal: ``[n, 3]``.
        periods: yaw period of each body ``[n]``.
        eps: softening.
    """
    d = poses[..., :2] - goal[..., :2]
    e_pos = _soft(jnp.sum(d * d, -1), eps)
    chord = (periods / jnp.pi) * jnp.sin(jnp.pi * (poses[..., 2] - goal[..., 2]) / periods)
    return e_pos, _soft(chord * chord, eps)


def pose_cost(config: GeometricRewardConfig, poses, goal, periods):
    """``Σ_bodies e_pos / pos_scale + e_yaw / yaw_scale``, ``[...]`` from poses ``[..., n, 3]``;
    0 exactly at the goal."""
    e_pos, e_yaw = pose_errors_soft(poses, goal, periods, config.eps)
    return jnp.sum(e_pos / config.pos_scale + e_yaw / config.yaw_scale, -1)


def action_cost(config: GeometricRewardConfig, actions):
    """``action_weight · ‖a / action_limit‖²``, ``[...]`` from actions ``[..., A]``."""
    a = jnp.asarray(actions) / config.action_limit
    return config.action_weight * jnp.sum(a * a, -1)


def pose_reward(config: GeometricRewardConfig, poses, actions, goal, periods):
    """The reward on known poses ``[T, n, 3]`` (ground truth, or tracked): ``[T]``."""
    return -(pose_cost(config, poses, goal, periods) + action_cost(config, actions))


@functools.lru_cache(maxsize=32)
def geometric_reward(tracker: Tracker,
                     config: GeometricRewardConfig = GeometricRewardConfig()) -> RewardFn:
    """``reward(params, frames [T, H, W, C], actions [T, A], goal) -> [T]`` (module docstring)
    for a tracker; the same function object for the same ``(tracker, config)``, so planners
    that take it as a static argument hit their jit caches."""
    periods = tracker.periods

    def reward(params, frames, actions, goal):
        frames, goal = jnp.asarray(frames), jnp.asarray(goal)
        if frames.ndim != 4:
            raise ValueError(f"geometric reward: frames must be [T, H, W, C], got {frames.shape}")
        if goal.shape == tracker.image_shape:
            goal = tracker.poses(params, goal[None])[0]
        n = periods.shape[0]
        if goal.shape != (n, 3):
            raise ValueError(f"geometric reward: goal must be poses [{n}, 3] or a frame "
                             f"{list(tracker.image_shape)}, got {list(goal.shape)}")
        poses = tracker.poses(params, frames)  # [T, n, 3]
        r = pose_reward(config, poses, actions, goal.astype(poses.dtype), periods)
        return r.astype(poses.dtype)

    return reward


__all__ = [
    "GeometricRewardConfig",
    "RewardFn",
    "action_cost",
    "geometric_reward",
    "pose_cost",
    "pose_errors_soft",
    "pose_reward",
]
