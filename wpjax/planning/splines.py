"""Action splines: a window of ``W`` control steps parameterised by ``n`` knot points.

Knots sit at evenly spaced times ``t_j = j·(W − 1)/(n − 1)`` over the steps ``0 … W − 1`` (a
single knot is a constant). Three interpolations, all linear in the knots, so every spline is
``actions [W, A] = B [W, n] @ knots [n, A]`` with a constant basis ``B`` built once in numpy:

- ``"zero"``: zero-order hold, knot ``j`` on ``[t_j, t_{j+1})``.
- ``"linear"``: piecewise linear.
- ``"cubic"``: cubic Hermite with finite-difference slopes (central inside, one-sided at the
  ends); C¹, reproduces linear functions, and quadratics between interior knots. With two knots
  it equals ``"linear"``.

The CEM default (WorldPlanner) is 2 knots over a 4-step window.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

KINDS = ("zero", "linear", "cubic")


def knot_times(num_knots: int, num_steps: int) -> np.ndarray:
    """``[n]`` knot times in steps, evenly spaced over ``0 … W − 1``."""
    if num_knots < 1 or num_steps < 1:
        raise ValueError(f"need num_knots >= 1 and num_steps >= 1, got {num_knots}, {num_steps}")
    if num_knots > num_steps:
        raise ValueError(f"num_knots={num_knots} exceeds the window of num_steps={num_steps}")
    if num_knots == 1:
        return np.zeros(1)
    return np.linspace(0.0, num_steps - 1.0, num_knots)


def _basis_at(num_knots: int, num_steps: int, times: np.ndarray, kind: str) -> np.ndarray:
    if kind not in KINDS:
        raise ValueError(f"spline kind must be one of {KINDS}, got {kind!r}")
    tk = knot_times(num_knots, num_steps)
    times = np.clip(np.asarray(times, np.float64), tk[0], tk[-1])
    out = np.zeros((times.shape[0], num_knots))
    if num_knots == 1:
        out[:, 0] = 1.0
        return out
    h = tk[1] - tk[0]
    seg = np.clip(np.floor((times - tk[0]) / h + 1e-9).astype(int), 0, num_knots - 2)
    s = (times - tk[seg]) / h  # [S] in [0, 1]
    rows = np.arange(times.shape[0])
    if kind == "zero":
        out[rows, np.where(s >= 1.0 - 1e-9, seg + 1, seg)] = 1.0
        return out
    if kind == "linear":
        out[rows, seg] += 1.0 - s
        out[rows, seg + 1] += s
        return out
    # cubic Hermite: p(s) = h00 k_j + h10 h m_j + h01 k_{j+1} + h11 h m_{j+1}
    h00, h10 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s
    h01, h11 = -2 * s**3 + 3 * s**2, s**3 - s**2
    slope = np.zeros((num_knots, num_knots))  # h·m = slope @ knots
    for j in range(num_knots):
        lo, hi = max(j - 1, 0), min(j + 1, num_knots - 1)
        slope[j, hi] += 1.0 / (hi - lo)
        slope[j, lo] -= 1.0 / (hi - lo)
    out[rows, seg] += h00
    out[rows, seg + 1] += h01
    out += h10[:, None] * slope[seg] + h11[:, None] * slope[seg + 1]
    return out


@functools.lru_cache(maxsize=64)
def _basis_cached(num_knots: int, num_steps: int, kind: str) -> np.ndarray:
    b = _basis_at(num_knots, num_steps, np.arange(num_steps), kind).astype(np.float32)
    b.setflags(write=False)
    return b


def spline_basis(
    num_knots: int, num_steps: int, kind: str = "linear", times: np.ndarray | None = None
) -> np.ndarray:
    """The interpolation matrix ``[S, n]`` at ``times`` (default: the steps ``0 … W − 1``).

    Args:
        num_knots: ``n``.
        num_steps: ``W``, the window the knots span.
        kind: ``"zero"``, ``"linear"`` or ``"cubic"``.
        times: optional ``[S]`` times in steps (clipped to the window) for a finer evaluation.

    Returns:
        ``[S, n]`` float array; each row sums to 1.
    """
    if times is None:
        return _basis_cached(num_knots, num_steps, kind)
    return _basis_at(num_knots, num_steps, times, kind)


def interpolate(knots: jax.Array, num_steps: int, kind: str = "linear") -> jax.Array:
    """Actions from knots.

    Args:
        knots: ``[..., n, A]``.
        num_steps: ``W``.
        kind: interpolation kind.

    Returns:
        ``[..., W, A]``.
    """
    basis = jnp.asarray(spline_basis(knots.shape[-2], num_steps, kind), knots.dtype)  # [W, n]
    return jnp.einsum("wn,...na->...wa", basis, knots)


def fit_knots(actions: jax.Array, num_knots: int, kind: str = "linear") -> jax.Array:
    """Least-squares knots of a window of actions (exact for actions that are a spline).

    Args:
        actions: ``[..., W, A]``.
        num_knots: ``n``.
        kind: interpolation kind.

    Returns:
        ``[..., n, A]``.
    """
    basis = spline_basis(num_knots, actions.shape[-2], kind).astype(np.float64)
    pinv = jnp.asarray(np.linalg.pinv(basis), actions.dtype)  # [n, W]
    return jnp.einsum("nw,...wa->...na", pinv, actions)
