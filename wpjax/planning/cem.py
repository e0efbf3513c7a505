"""CEM-MPC over spline knots that tracks a plan (WorldPlanner Alg. 2).

The decision variable is the knot array ``[n, A]`` of a spline over a window of ``W`` steps
(:mod:`wpjax.planning.splines`; 2 knots over 4 steps by default). The mean starts at the
least-squares knots of the planned actions in the window. Each of ``N_MPC`` iterations
(``lax.scan``) draws a population, rolls every candidate out in the model (one ``vmap``), keeps
the top ``K_elite`` and refits the Gaussian:

- **Population**: the current mean (``include_mean``; with one elite the answer then never
  gets worse from one iteration to the next),
  ``K`` samples ``μ + σ ⊙ ε`` and ``K'`` "zero-mean" samples ``c + σ0·ε`` with a fixed
  ``Σ0 = σ0² I``, where ``c = 0`` (``zero_mean_center="zero"``: actions around standing still, a
  fallback when the plan is off) or ``c`` = the planned knots (``"plan"``).
- **Return** of a candidate with actions ``a`` and predicted frames ``f``:
  ``−w_follow·Σ_t d(f_t, ref_t) − w_action·Σ_t ‖a_t‖² + w_reward·Σ_t r_t``; ``d`` is the
  pluggable plan-following distance (default :func:`squared_distance`), ``ref`` the plan's
  frames in the window, ``r`` an optional task reward. Actions are clipped to ``action_limit``
  after interpolation.
- **Weights**: the elite returns are normalised to ``z = (R − R_max)/(R_max − R_min)`` over the
  elites (``z ∈ [−1, 0]``, scale-free; all equal → uniform) and ``w = softmax(z/τ)``.
- **Update**: ``μ ← Σ w k``, ``σ ← max(sqrt(Σ w (k − μ)²), σ_min)`` (diagonal), or ``σ = σ0``
  fixed when ``update_sigma=False``.
- **Answer**: the best candidate of the last iteration (with one elite, the final mean). Not
  the best over all iterations: with a stochastic model that pick is biased by lucky noise.

With ``K_elite = 1``, fixed ``σ = σ0``, ``include_mean`` and ``K' = 0`` this is predictive
sampling (:func:`predictive_sampling_config`). Keys: iteration ``i`` uses ``fold_in(key, i)``
split into (samples, zero-mean samples, dynamics); all candidates of an iteration share the
dynamics key (common random numbers).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
from jax import lax

from wpjax.planning.splines import KINDS, fit_knots, interpolate
from wpjax.planning.tree import Array, PyTree, StepFn, rollout


def squared_distance(params: PyTree, frames: PyTree, reference: PyTree) -> Array:
    """Per-step mean squared difference summed over the leaves of a frame pytree.

    Args:
        params: unused (the slot for a learned distance's parameters).
        frames: pytree ``[W, ...]``.
        reference: pytree ``[W, ...]`` of the same structure.

    Returns:
        ``[W]`` float32.
    """
    del params

    def leaf(f: Array, r: Array) -> Array:
        d = (f.astype(jnp.float32) - r.astype(jnp.float32)) ** 2
        return d.reshape(d.shape[0], -1).mean(axis=1)

    return sum(jax.tree.leaves(jax.tree.map(leaf, frames, reference)))


def _static(**kwargs: object) -> object:
    return dataclasses.field(metadata={"static": True}, **kwargs)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class TrackingProblem:
    """The model and costs the MPC optimises through.

    Attributes:
        step_fn: ``step_fn(model_params, state, action [A], key) -> (state, frame)``.
        distance_fn: ``distance_fn(distance_params, frames [W, ...], reference [W, ...]) -> [W]``.
        reward_fn: optional ``reward_fn(reward_params, frames, actions [W, A], goal) -> [W]``,
            weighted by ``CEMConfig.reward_weight``.
        model_params: parameters of ``step_fn``.
        distance_params: parameters of ``distance_fn``.
        reward_params: parameters of ``reward_fn``.
        goal: goal handed to ``reward_fn``.
    """

    step_fn: StepFn = _static()
    distance_fn: Callable[[PyTree, PyTree, PyTree], Array] = _static(default=squared_distance)
    reward_fn: Callable[[PyTree, PyTree, Array, PyTree], Array] | None = _static(default=None)
    model_params: PyTree = None
    distance_params: PyTree = None
    reward_params: PyTree = None
    goal: PyTree = None


@dataclasses.dataclass(frozen=True)
class CEMConfig:
    """Static CEM settings (hashable).

    Attributes:
        window: ``W`` steps optimised.
        num_knots: ``n`` spline knots over the window.
        kind: spline interpolation, ``"zero"``, ``"linear"`` or ``"cubic"``.
        num_samples: ``K`` samples from the current Gaussian.
        num_zero_mean: ``K'`` samples with fixed ``Σ0`` around ``zero_mean_center``.
        num_elites: ``K_elite``.
        num_iterations: ``N_MPC``.
        sigma_init: ``σ0``: initial std of the Gaussian and std of the zero-mean samples.
        sigma_min: floor of the updated std.
        temperature: ``τ`` of the elite softmax (on normalised returns).
        update_sigma: refit the diagonal std (``False``: keep ``σ0``).
        include_mean: evaluate the current mean as a candidate.
        zero_mean_center: ``"zero"`` or ``"plan"``.
        follow_weight: weight of the plan-following distance.
        action_weight: weight of ``Σ‖a‖²``.
        reward_weight: weight of the task reward.
        action_limit: clip actions to ``[−limit, limit]``; ``None``: no clipping.
    """

    window: int = 4
    num_knots: int = 2
    kind: str = "linear"
    num_samples: int = 16
    num_zero_mean: int = 0
    num_elites: int = 4
    num_iterations: int = 10
    sigma_init: float = 0.1
    sigma_min: float = 0.01
    temperature: float = 1.0
    update_sigma: bool = True
    include_mean: bool = True
    zero_mean_center: str = "zero"
    follow_weight: float = 1.0
    action_weight: float = 0.0
    reward_weight: float = 0.0
    action_limit: float | None = None

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"CEMConfig.kind must be one of {KINDS}, got {self.kind!r}")
        if self.zero_mean_center not in ("zero", "plan"):
            raise ValueError(
                f"CEMConfig.zero_mean_center must be 'zero' or 'plan', "
                f"got {self.zero_mean_center!r}"
            )
        if not 1 <= self.num_knots <= self.window:
            raise ValueError(
                f"CEMConfig needs 1 <= num_knots <= window, got {self.num_knots}, {self.window}"
            )
        if self.num_samples < 0 or self.num_zero_mean < 0 or self.num_iterations < 1:
            raise ValueError("CEMConfig: num_samples, num_zero_mean >= 0, num_iterations >= 1")
        if not 1 <= self.num_elites <= self.population:
            raise ValueError(
                f"CEMConfig.num_elites must be in [1, {self.population}] "
                f"(the population), got {self.num_elites}"
            )

    @property
    def population(self) -> int:
        """Candidates per iteration."""
        return int(self.include_mean) + self.num_samples + self.num_zero_mean


def predictive_sampling_config(
    window: int = 4,
    num_knots: int = 2,
    num_samples: int = 9,
    sigma: float = 0.1,
    num_iterations: int = 1,
    **overrides: object,
) -> CEMConfig:
    """The CEM settings that are predictive sampling: nominal + ``K`` perturbations, keep best."""
    return CEMConfig(
        window=window,
        num_knots=num_knots,
        num_samples=num_samples,
        num_zero_mean=0,
        num_elites=1,
        num_iterations=num_iterations,
        sigma_init=sigma,
        update_sigma=False,
        include_mean=True,
        **overrides,
    )


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class CEMResult:
    """What the MPC returns.

    Attributes:
        actions: ``[W, A]`` actions of the answer (best candidate of the last iteration).
        knots: ``[n, A]`` its knots.
        best_return: ``[]`` its return.
        mean: ``[n, A]`` the final Gaussian mean (a warm start for the next update).
        std: ``[n, A]`` the final std.
        returns: ``[N_MPC]`` best return in each iteration (``best_return`` is the last).
    """

    actions: Array
    knots: Array
    best_return: Array
    mean: Array
    std: Array
    returns: Array


def _evaluate(
    problem: TrackingProblem,
    config: CEMConfig,
    state: PyTree,
    actions: Array,
    reference: PyTree,
    key: Array,
) -> Array:
    _, frames = rollout(problem.step_fn, problem.model_params, state, actions, key)  # [W, ...]
    ret = (
        -config.follow_weight
        * problem.distance_fn(problem.distance_params, frames, reference).sum()
    )
    if config.action_weight:
        ret = ret - config.action_weight * jnp.sum(actions.astype(jnp.float32) ** 2)
    if config.reward_weight:
        if problem.reward_fn is None:
            raise ValueError("CEMConfig.reward_weight > 0 needs TrackingProblem.reward_fn")
        r = problem.reward_fn(problem.reward_params, frames, actions, problem.goal)
        ret = ret + config.reward_weight * r.sum()
    return ret.astype(jnp.float32)


@functools.partial(jax.jit, static_argnames=("config",))
def track(
    problem: TrackingProblem,
    state: PyTree,
    nominal: Array,
    reference: PyTree,
    config: CEMConfig,
    key: Array,
    init_knots: Array | None = None,
) -> CEMResult:
    """Optimise the next ``W`` actions to follow ``reference`` from ``state``.

    Args:
        problem: model and costs.
        state: the current model state.
        nominal: ``[W, A]`` the planned actions in the window (the Gaussian's centre).
        reference: pytree ``[W, ...]`` the plan's frames after each of those actions.
        config: static settings.
        key: PRNG key.
        init_knots: optional ``[n, A]`` warm-start mean (default: knots fitted to ``nominal``).

    Returns:
        A :class:`CEMResult`.
    """
    if nominal.shape[0] != config.window:
        raise ValueError(f"track: nominal must be [window={config.window}, A], got {nominal.shape}")
    plan_knots = fit_knots(nominal.astype(jnp.float32), config.num_knots, config.kind)  # [n, A]
    mean0 = plan_knots if init_knots is None else init_knots.astype(jnp.float32)
    std0 = jnp.full_like(mean0, config.sigma_init)
    center = plan_knots if config.zero_mean_center == "plan" else jnp.zeros_like(plan_knots)

    def to_actions(knots: Array) -> Array:  # [..., n, A] -> [..., W, A]
        a = interpolate(knots, config.window, config.kind)
        if config.action_limit is not None:
            a = jnp.clip(a, -config.action_limit, config.action_limit)
        return a

    def body(carry: tuple, i: Array) -> tuple[tuple, Array]:
        mean, std, best_knots, best_ret = carry
        k_s, k_z, k_dyn = jax.random.split(jax.random.fold_in(key, i), 3)
        parts = [mean[None]] if config.include_mean else []
        eps = jax.random.normal(k_s, (config.num_samples, *mean.shape))
        parts.append(mean + std * eps)  # [K, n, A]
        if config.num_zero_mean:
            eps0 = jax.random.normal(k_z, (config.num_zero_mean, *mean.shape))
            parts.append(center + config.sigma_init * eps0)  # [K', n, A]
        knots = jnp.concatenate(parts)  # [P, n, A]
        returns = jax.vmap(lambda a: _evaluate(problem, config, state, a, reference, k_dyn))(
            to_actions(knots)
        )  # [P]
        elite_ret, idx = lax.top_k(returns, config.num_elites)  # [K_e]
        elites = knots[idx]  # [K_e, n, A]
        span = elite_ret[0] - elite_ret[-1]
        z = (elite_ret - elite_ret[0]) / jnp.where(span > 0, span, 1.0)
        w = jax.nn.softmax(z / config.temperature)  # [K_e]
        new_mean = jnp.einsum("e,ena->na", w, elites)
        if config.update_sigma:
            var = jnp.einsum("e,ena->na", w, (elites - new_mean) ** 2)
            new_std = jnp.maximum(jnp.sqrt(var), config.sigma_min)
        else:
            new_std = std
        return (new_mean, new_std, elites[0], elite_ret[0]), elite_ret[0]

    init = (mean0, std0, mean0, jnp.full((), -jnp.inf, jnp.float32))
    (mean, std, best_knots, best_ret), per_iter = lax.scan(
        body, init, jnp.arange(config.num_iterations)
    )
    return CEMResult(
        actions=to_actions(best_knots),
        knots=best_knots,
        best_return=best_ret,
        mean=mean,
        std=std,
        returns=per_iter,
    )
