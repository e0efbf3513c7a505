"""Small timing helpers for the ``eval/bench_*.py`` benchmarks.

Compile ahead of time (so compile time is measured apart from run time), warm up once, then take
the best wall-clock time of a few repeats, blocking on the result with ``jax.block_until_ready``.
Also XLA's FLOP count of a compiled program and the card's measured bf16 matmul rate, the
denominator of model FLOP utilisation.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp


def compile_timed(
    fn: Callable, *args: Any, compiler_options: dict | None = None, **jit_kwargs: Any
) -> tuple[Any, float]:
    """``jax.jit(fn, **jit_kwargs)`` lowered and compiled for ``args``.

    ``compiler_options`` go to XLA (e.g. ``{"xla_backend_optimization_level": 0}`` compiles
    several times faster on a CPU, for code-path checks whose speed does not matter).

    Returns:
        ``(compiled, seconds)``: the compiled callable (call it with arrays shaped like
        ``args``) and the trace + lower + compile time.
    """
    t0 = time.perf_counter()
    lowered = jax.jit(fn, **jit_kwargs).lower(*args)
    compiled = lowered.compile(compiler_options=compiler_options)
    return compiled, time.perf_counter() - t0


def best_time(run: Callable[[int], Any], repeats: int, warmup: int = 1) -> float:
    """Best wall-clock seconds of ``run(r)`` over ``repeats`` calls, after ``warmup`` calls.

    Args:
        run: does the work of repeat ``r`` and returns arrays to wait for (asynchronous
            dispatch is fine: the clock stops once they are ready). Timed repeats get
            ``r = 0 .. repeats − 1``, the warm-up calls ``r = repeats .. repeats + warmup − 1``.
        repeats: timed calls (at least 1).
        warmup: untimed calls first.
    """
    repeats = max(1, repeats)
    for r in range(warmup):
        jax.block_until_ready(run(repeats + r))
    best = float("inf")
    for r in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(run(r))
        best = min(best, time.perf_counter() - t0)
    return best


def xla_flops(compiled: Any) -> float | None:
    """XLA's cost-analysis FLOP count of a compiled program, or ``None`` if unavailable.

    Caveats: loops (``lax.scan``) are counted once, not per trip; XLA's GPU analysis does not
    count cuDNN convolutions (REFERENCE.md). Use it for loop-free programs and compare with an
    analytic count (:func:`wpjax.nn.flops.count_flops`).
    """
    try:
        cost = compiled.cost_analysis()
    except Exception:  # noqa: BLE001  (not every backend implements it)
        return None
    if isinstance(cost, list | tuple):  # older JAX: one dict per computation
        cost = cost[0] if cost else None
    if not cost or "flops" not in cost:
        return None
    return float(cost["flops"])


def matmul_peak(size: int, iters: int = 10, repeats: int = 5, dtype: Any = jnp.bfloat16) -> dict:
    """Measured dense matmul rate: ``iters`` chained ``[size, size] @ [size, size]`` products.

    The chain ``x ← x @ w`` (with ``w`` scaled by ``1/√size`` so values stay O(1)) runs in one
    ``fori_loop``, so dispatch overhead is paid once. 2·size³ FLOPs per product.

    Returns:
        ``{"peak_tflop_per_s", "best_s", "compile_s", "matmul_size", "matmul_iters"}``.
    """
    kx, kw = jax.random.split(jax.random.PRNGKey(0))
    x = jax.random.normal(kx, (size, size), jnp.float32).astype(dtype)
    w = (jax.random.normal(kw, (size, size), jnp.float32) / size**0.5).astype(dtype)

    def chain(x, w):
        return jax.lax.fori_loop(0, iters, lambda _, y: y @ w, x)

    compiled, compile_s = compile_timed(chain, x, w)
    best = best_time(lambda _: compiled(x, w), repeats)
    return {
        "peak_tflop_per_s": 2.0 * size**3 * iters / best / 1e12,
        "best_s": best,
        "compile_s": compile_s,
        "matmul_size": size,
        "matmul_iters": iters,
    }
