"""Small timing helpers for the ``eval/bench_*.py`` benchmarks.

Compile ahead of time (so compile time is measured apart from run time), warm up once, then take
the best wall-clock time of a few repeats, blocking on the result with ``jax.block_until_ready``.
Also XLA's FLOP count of a compiled program and the card's measured bf16 matmul rate, the
denominator of model FLOP utilisation.
"""

from __future__ import annotations

import glob
import gzip
import json
import os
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


def _device_events(trace: dict | list) -> list[dict]:
    """The complete (``"ph": "X"``) events of a Perfetto trace that ran on a device (their
    process is named ``/device:...``, e.g. ``/device:GPU:0``; a CPU run has none)."""
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    procs = {e.get("pid"): e.get("args", {}).get("name", "") for e in events
             if e.get("ph") == "M" and e.get("name") == "process_name"}  # fmt: skip
    return [e for e in events if e.get("ph") == "X" and "dur" in e
            and str(procs.get(e.get("pid"), "")).startswith("/device:")]  # fmt: skip


# Kinds of device events, by the kernel names XLA and the libraries it calls give them on
# GPUs, first match wins: cuDNN's layout padding before a convolution (its name also holds
# ``cudnn``), cuDNN convolutions (``sm90_xmma_fprop_implicit_gemm...``), matrix products
# (cuBLAS / cuBLASLt ``nvjet...`` and ``gemm`` kernels),
# XLA's fusions by their root (``input_reduce_fusion_12``, ``loop_multiply_fusion``,
# ``input_concatenate_fusion``), converts, and copies.
KERNEL_KINDS = (
    ("padding", ("padding",)),
    ("convolution", ("xmma_fprop", "xmma_dgrad", "xmma_wgrad", "cudnn", "conv_kernel")),
    ("matmul", ("nvjet", "gemm", "cublas", "cutlass", "wrapped_dot", "_dot_")),
    ("reduce fusion", ("reduce",)),
    ("concatenate", ("concatenate",)),
    ("convert", ("convert",)),
    ("copy", ("copy", "memcpy", "memset", "transpose", "broadcast")),
    ("elementwise fusion", ("fusion",)),
)


def kernel_kind(name: str) -> str:
    """The kind of a device event by its name (:data:`KERNEL_KINDS`, matched without case),
    ``"other"`` if none matches."""
    low = name.lower()
    for kind, keys in KERNEL_KINDS:
        if any(k in low for k in keys):
            return kind
    return "other"


def kernel_summary(trace: dict | list, top: int = 25) -> dict:
    """Where the device time of a profiled run went, from its Perfetto trace (the JSON that
    ``jax.profiler.trace(..., create_perfetto_trace=True)`` writes).

    Returns:
        ``{"kernels", "kernel_us", "busy_us", "span_us", "busy_frac", "top", "kinds"}``: the
        number of device events, the sum of their durations, the time at least one was
        running (the union of their intervals), the span from the first start to the last
        end, busy / span (what is left is the device waiting: launches, host work,
        synchronisation), the ``top`` names by total time, each ``{"name", "count",
        "total_us", "mean_us", "frac"}``, and every :func:`kernel_kind` that occurs, by total
        time, each ``{"kind", "count", "total_us", "mean_us", "frac"}``.
        ``kernels == 0`` (and zeros) when the trace holds no device events (a CPU run).
    """
    ev = _device_events(trace)
    if not ev:
        return dict(kernels=0, kernel_us=0.0, busy_us=0.0, span_us=0.0, busy_frac=None, top=[],
                    kinds=[])  # fmt: skip
    spans = sorted((float(e["ts"]), float(e["ts"]) + float(e["dur"])) for e in ev)
    busy, end = 0.0, -float("inf")
    for a, b in spans:
        if b > end:
            busy += b - max(a, end)
            end = b
    span = max(b for _, b in spans) - spans[0][0]
    by: dict[str, list[float]] = {}
    for e in ev:
        by.setdefault(str(e.get("name", "?")), []).append(float(e["dur"]))
    total = sum(sum(v) for v in by.values())
    kinds: dict[str, list[float]] = {}
    for k, v in by.items():
        kinds.setdefault(kernel_kind(k), []).extend(v)

    def ranked(groups: dict[str, list[float]], key: str, n: int | None) -> list[dict]:
        rows = sorted(groups.items(), key=lambda kv: -sum(kv[1]))[:n]
        return [{key: k, "count": len(v), "total_us": sum(v), "mean_us": sum(v) / len(v),
                 "frac": sum(v) / total if total > 0 else 0.0} for k, v in rows]  # fmt: skip

    return dict(
        kernels=len(ev), kernel_us=total, busy_us=busy, span_us=span,
        busy_frac=busy / span if span > 0 else None,
        top=ranked(by, "name", top), kinds=ranked(kinds, "kind", None),
    )  # fmt: skip


def profile_run(run: Callable[[], Any], trace_dir: str, top: int = 25) -> dict:
    """Runs ``run()`` once under ``jax.profiler.trace`` into ``trace_dir`` and returns the
    :func:`kernel_summary` of it (plus ``"trace"``, the Perfetto file, and ``"wall_us"``).
    Warm ``run`` up first: a first call would profile its compilation."""
    def traces() -> set[str]:
        return set(glob.glob(os.path.join(trace_dir, "**", "perfetto_trace.json.gz"),
                             recursive=True))  # fmt: skip

    before = traces()
    with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
        t0 = time.perf_counter()
        jax.block_until_ready(run())
        wall = time.perf_counter() - t0
    new = sorted(traces() - before, key=os.path.getmtime)
    if not new:
        raise RuntimeError(f"jax.profiler wrote no perfetto_trace.json.gz under {trace_dir}")
    with gzip.open(new[-1], "rt") as f:
        summary = kernel_summary(json.load(f), top)
    return dict(summary, trace=new[-1], wall_us=1e6 * wall)
