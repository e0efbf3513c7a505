"""Splines and CEM-MPC: interpolation properties, predictive sampling, the LQR optimum."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wpjax.planning import (
    CEMConfig,
    TrackingProblem,
    fit_knots,
    interpolate,
    knot_times,
    predictive_sampling_config,
    spline_basis,
    squared_distance,
    track,
)

# --- splines ------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["zero", "linear", "cubic"])
@pytest.mark.parametrize("n, w", [(1, 4), (2, 4), (3, 7), (5, 9)])
def test_basis_rows_sum_to_one_and_hit_knots(kind, n, w):
    b = spline_basis(n, w, kind)
    assert b.shape == (w, n)
    np.testing.assert_allclose(b.sum(1), 1.0, atol=1e-6)
    at_knots = spline_basis(n, w, kind, times=knot_times(n, w))
    np.testing.assert_allclose(at_knots, np.eye(n), atol=1e-9)
    knots = jax.random.normal(jax.random.key(n), (n, 3))
    np.testing.assert_allclose(fit_knots(interpolate(knots, w, kind), n, kind), knots, atol=1e-4)


def test_linear_and_cubic_reproduce_lines_cubic_reproduces_interior_quadratics():
    n, w = 5, 13
    tk = knot_times(n, w)
    fine = np.linspace(0, w - 1, 97)
    for kind in ("linear", "cubic"):
        line = 0.3 + 0.7 * tk
        np.testing.assert_allclose(
            spline_basis(n, w, kind, fine) @ line, 0.3 + 0.7 * fine, atol=1e-9
        )
    quad = (tk - 2.0) ** 2
    inner = (fine >= tk[1]) & (fine <= tk[-2])  # segments between interior knots
    got = spline_basis(n, w, "cubic", fine) @ quad
    np.testing.assert_allclose(got[inner], (fine[inner] - 2.0) ** 2, atol=1e-9)
    # two knots: cubic Hermite with one-sided slopes is the straight line
    np.testing.assert_allclose(spline_basis(2, 4, "cubic"), spline_basis(2, 4, "linear"), atol=1e-7)


def test_cubic_is_c1_and_zero_order_holds():
    n, w, eps = 4, 10, 1e-5
    knots = np.array([0.0, 2.0, -1.0, 0.5])
    for t in knot_times(n, w)[1:-1]:
        left = spline_basis(n, w, "cubic", np.array([t - 2 * eps, t - eps])) @ knots
        right = spline_basis(n, w, "cubic", np.array([t + eps, t + 2 * eps])) @ knots
        np.testing.assert_allclose(
            (left[1] - left[0]) / eps, (right[1] - right[0]) / eps, atol=1e-3
        )
    held = spline_basis(n, w, "zero") @ knots  # knots at t = 0, 3, 6, 9
    np.testing.assert_allclose(held, [0, 0, 0, 2, 2, 2, -1, -1, -1, 0.5])
    with pytest.raises(ValueError, match="exceeds"):
        spline_basis(5, 4)
    with pytest.raises(ValueError, match="kind"):
        spline_basis(2, 4, "quintic")


# --- CEM ----------------------------------------------------------------------------------

A_DYN = np.array([[1.0, 0.2], [0.0, 1.0]])  # double integrator, dt 0.2
B_DYN = np.array([[0.02], [0.2]])


def _lin_step(noise, x, u, key):
    x = jnp.asarray(A_DYN, jnp.float32) @ x + jnp.asarray(B_DYN, jnp.float32) @ u
    x = x + noise * jax.random.normal(key, x.shape)
    return x, x


def _lqr_optimum(x0, ref, n_knots, kind, lam):
    """argmin_k Σ_t mean((x_{t+1} − ref_t)²) + λ Σ_t ‖u_t‖², u = B_spline k (least squares)."""
    w, nx, nu = ref.shape[0], 2, 1
    free = np.stack([np.linalg.matrix_power(A_DYN, t + 1) @ x0 for t in range(w)])  # [W, nx]
    g = np.zeros((w * nx, w * nu))
    for t in range(w):
        for s in range(t + 1):
            g[t * nx : (t + 1) * nx, s * nu : (s + 1) * nu] = (
                np.linalg.matrix_power(A_DYN, t - s) @ B_DYN
            )
    m = np.kron(spline_basis(n_knots, w, kind).astype(np.float64), np.eye(nu))  # u = m @ k
    lhs = np.vstack([g @ m / np.sqrt(nx), np.sqrt(lam) * m])
    rhs = np.concatenate([(ref - free).ravel() / np.sqrt(nx), np.zeros(w * nu)])
    k = np.linalg.lstsq(lhs, rhs, rcond=None)[0]
    cost = lambda k: np.sum((lhs @ k - rhs) ** 2)  # noqa: E731
    return k.reshape(n_knots, nu), (m @ k).reshape(w, nu), cost


@pytest.mark.parametrize("n_knots, kind", [(4, "linear"), (2, "linear"), (3, "cubic")])
def test_cem_matches_lqr_least_squares_optimum(n_knots, kind):
    w, lam = 4, 0.05
    x0 = np.array([1.0, -0.5])
    ref = np.stack([np.array([0.8 - 0.2 * t, 0.3]) for t in range(w)])  # [W, 2]
    config = CEMConfig(
        window=w,
        num_knots=n_knots,
        kind=kind,
        num_samples=64,
        num_elites=8,
        num_iterations=40,
        sigma_init=2.0,
        sigma_min=1e-4,
        action_weight=lam,
    )
    problem = TrackingProblem(step_fn=_lin_step, model_params=jnp.float32(0.0))
    res = track(
        problem,
        jnp.asarray(x0, jnp.float32),
        jnp.zeros((w, 1)),
        jnp.asarray(ref, jnp.float32),
        config,
        jax.random.key(0),
    )
    k_opt, u_opt, cost = _lqr_optimum(x0, ref, n_knots, kind, lam)
    np.testing.assert_allclose(res.knots, k_opt, atol=5e-3)
    np.testing.assert_allclose(res.actions, u_opt, atol=5e-3)
    # the returned value is the (negated) quadratic cost of the returned knots
    np.testing.assert_allclose(
        -res.best_return, cost(np.asarray(res.knots, np.float64).ravel()), rtol=1e-4
    )
    assert cost(np.asarray(res.knots, np.float64).ravel()) <= cost(k_opt.ravel()) * (1 + 1e-3)
    assert float(res.best_return) == float(res.returns[-1])


def _direct_predictive_sampling(problem, x0, nominal, ref, n_knots, k, sigma, iters, key):
    """Predictive sampling written out: nominal + K Gaussian knot perturbations, keep the best."""
    knots = fit_knots(nominal, n_knots)

    @jax.jit
    def ret(knots, k_dyn):
        u = interpolate(knots, nominal.shape[0])
        x, total = x0, 0.0
        for t in range(nominal.shape[0]):
            x, _ = problem.step_fn(problem.model_params, x, u[t], jax.random.split(k_dyn, 4)[t])
            total = total + jnp.mean((x - ref[t]) ** 2)
        return -total

    for i in range(iters):
        k_s, _, k_dyn = jax.random.split(jax.random.fold_in(key, i), 3)
        cands = [knots] + list(knots + sigma * jax.random.normal(k_s, (k, *knots.shape)))
        scores = [float(ret(c, k_dyn)) for c in cands]
        knots = cands[int(np.argmax(scores))]
    return knots


def test_k_elite_one_fixed_sigma_is_predictive_sampling():
    problem = TrackingProblem(step_fn=_lin_step, model_params=jnp.float32(0.05))  # noisy model
    x0 = jnp.array([0.5, 0.2])
    nominal = jnp.array([[0.3], [0.1], [-0.2], [0.4]])
    ref = jnp.stack([jnp.array([0.4, 0.0])] * 4)
    config = predictive_sampling_config(
        window=4, num_knots=2, num_samples=9, sigma=0.3, num_iterations=5
    )
    key = jax.random.key(4)
    res = track(problem, x0, nominal, ref, config, key)
    direct = _direct_predictive_sampling(problem, x0, nominal, ref, 2, 9, 0.3, 5, key)
    np.testing.assert_allclose(res.knots, direct, atol=1e-6)
    np.testing.assert_allclose(res.mean, direct, atol=1e-6)
    np.testing.assert_allclose(res.std, 0.3)  # never updated


def test_zero_mean_samples_rescue_a_bad_plan_and_limits_hold():
    """Reference: stay at the start. The plan's actions push hard; with a tiny σ only the K'
    zero-mean samples (around u = 0) can find the still solution."""
    problem = TrackingProblem(step_fn=_lin_step, model_params=jnp.float32(0.0))
    x0 = jnp.array([0.0, 0.0])
    nominal = jnp.full((4, 1), 3.0)
    ref = jnp.zeros((4, 2))
    base = CEMConfig(
        window=4,
        num_knots=2,
        num_samples=8,
        num_elites=2,
        num_iterations=3,
        sigma_init=0.05,
        sigma_min=1e-3,
    )
    without = track(problem, x0, nominal, ref, base, jax.random.key(0))
    with_zero = track(
        problem, x0, nominal, ref, dataclasses.replace(base, num_zero_mean=8), jax.random.key(0)
    )
    assert float(jnp.abs(without.actions).min()) > 2.5
    assert float(jnp.abs(with_zero.actions).max()) < 0.3
    limited = track(
        problem, x0, nominal, ref, dataclasses.replace(base, action_limit=1.0), jax.random.key(0)
    )
    assert float(jnp.abs(limited.actions).max()) <= 1.0


def test_squared_distance_on_pytrees_and_vmap():
    f = {"img": jnp.ones((3, 4, 4), jnp.uint8), "v": jnp.zeros((3, 2))}
    r = {"img": jnp.zeros((3, 4, 4), jnp.uint8), "v": jnp.ones((3, 2))}
    np.testing.assert_allclose(squared_distance(None, f, r), [2.0, 2.0, 2.0])
    problem = TrackingProblem(step_fn=_lin_step, model_params=jnp.float32(0.0))
    config = CEMConfig(num_samples=8, num_elites=2, num_iterations=2)
    x0s = jnp.array([[0.0, 0.0], [1.0, 0.0]])
    batched = jax.vmap(track, in_axes=(None, 0, None, None, None, None))(
        problem, x0s, jnp.zeros((4, 1)), jnp.zeros((4, 2)), config, jax.random.key(0)
    )
    one = track(problem, x0s[1], jnp.zeros((4, 1)), jnp.zeros((4, 2)), config, jax.random.key(0))
    np.testing.assert_allclose(batched.actions[1], one.actions, atol=1e-6)
    with pytest.raises(ValueError, match="num_elites"):
        CEMConfig(num_samples=2, num_elites=5)
