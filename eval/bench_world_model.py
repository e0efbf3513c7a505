"""World-model speed: generated frames/s, denoiser calls/s, training steps/s and MFU (issue 3).

Run on one GPU (defaults: DIAMOND-sized denoiser, 64x64, 3 channels, 2-D actions, h = 4,
batches 64/256/1024 and 32/256, float32 and bfloat16; a few minutes on an H100)::

    python eval/bench_world_model.py                  # writes eval/results/bench_world_model.json
    python eval/bench_world_model.py --tiny --batches 2 --train-batches 2 --out runs/bwm_tiny.json

Parameters are float32 in every row; ``dtype`` is the compute dtype of the denoiser
(``DenoiserConfig.dtype``: activations, matmuls and convolutions in that dtype, output cast back
to float32), so ``bfloat16`` is the mixed-precision setting the trainer would use. Inputs are
random (uint8 histories, uniform actions in [-1, 1]); the speed does not depend on them.

Rows (``what``):

- ``matmul_peak``: the card's measured dense bf16 rate, ``--matmul-iters`` chained
  ``N x N @ N x N`` products (``--matmul-size``); the denominator of every ``mfu_frac``.
- ``denoiser``: the bare U-Net, one call on a batch of ``batch`` frames (no sampler arithmetic),
  ``--denoiser-calls`` calls dispatched back to back per timed repeat. ``calls_per_s`` counts
  single-frame calls (``batch`` per batched call).
- ``generate``: ``jit(vmap(WorldModel.rollout))`` of ``--frames`` T frames from random
  histories (a ``lax.scan`` over steps; each frame is ``num_steps`` Euler steps = 3 denoiser
  calls, then clamping and 8-bit quantisation). ``frames_per_s`` = batch·T / time;
  ``ms_per_frame_batch`` = time for one world-model step of the whole batch.
- ``train``: one optimiser step = ``WorldModel.loss`` on a batch of ``batch`` windows of
  ``window_frames`` frames (default h + 2: one prediction plus the self-fed one, so
  ``predictions_per_window`` = 2), its gradient, global-norm clipping and AdamW. The same batch is
  fed every step (no data loading). ``--train-steps`` steps per timed repeat.

``--profile DIR`` runs one more rollout of every ``generate`` row under ``jax.profiler``
(Perfetto traces under DIR) and adds ``profiles`` to the JSON, one per profiled row: device
events (kernels) in all and per denoiser call, busy time against the span, and the kernels
that took the most time (:func:`wpjax.bench.kernel_summary`).

FLOPs (``gflop_*``, 1 GFLOP = 1e9):

- ``gflop_per_call``: analytic, 2 FLOPs per multiply-add of every convolution, dense layer and
  attention product of one single-frame denoiser call, from the jaxpr
  (``wpjax.nn.flops.count_flops``); element-wise work excluded. This is the count used for
  ``mfu_frac``.
- ``gflop_per_call_xla``: XLA's cost analysis of the compiled batched call on this backend, per
  frame (``denoiser`` rows; copied onto ``generate`` rows). On GPUs it misses cuDNN
  convolutions (REFERENCE.md), so it is far too low there; ``mfu_frac_xla`` uses it.
  ``gflop_per_call_xla_cpu``: the same analysis compiled for the CPU, which does count them.
- Training convention: ``gflop_per_step`` = 3 x forward = 3 · batch · predictions_per_window ·
  gflop_per_call (backward ≈ 2 x forward). ``gflop_per_step_jaxpr`` counts the step's actual
  jaxpr (forward + backward) the same analytic way; ``gflop_per_step_xla`` is XLA's count.
- ``mfu_frac`` = achieved analytic FLOP/s / ``peak_tflop_per_s`` (so it is relative to the
  *measured* matmul rate, not the datasheet's).

``compile_s`` is trace + lower + compile (ahead of time), not included in any rate; timings are
the best of ``--repeats`` after one warm-up run. The issue's target (>= 15,000 frames/s,
DIAMOND-sized, 64x64, batch 1024, bf16, one H100) is checked on that ``generate`` row
(``target_frames_per_s``, ``meets_target``). A measurement that fails at run time (e.g. out of
memory) becomes a row with an ``error`` field and the others still run. ``--tiny`` on a CPU
compiles with XLA's backend optimisation off (``--fast-compile``; rows say ``fast_compile``):
a code-path check whose numbers mean nothing.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import math
import signal
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import optax  # noqa: E402

import wpjax  # noqa: E402, F401  (XLA flags, set before JAX initialises a backend)
from wpjax import diffusion  # noqa: E402
from wpjax.bench import best_time, compile_timed, matmul_peak, profile_run, xla_flops  # noqa: E402
from wpjax.checkpoint import portable_path  # noqa: E402
from wpjax.nn import DenoiserConfig  # noqa: E402
from wpjax.nn.flops import count_flops  # noqa: E402
from wpjax.results import format_table, write_results  # noqa: E402
from wpjax.world_model import WorldModel, WorldModelConfig, WorldModelState  # noqa: E402

TARGET = {"what": "generate", "batch": 1024, "dtype": "bfloat16", "frames_per_s": 15000.0}
SUMMARY_COLUMNS = (
    "what", "batch", "dtype", "frames_per_s", "calls_per_s", "steps_per_s", "ms_per_frame_batch",
    "ms_per_step", "gflop_per_call", "gflop_per_call_xla", "tflop_per_s", "mfu_frac",
    "peak_tflop_per_s", "compile_s", "meets_target",
)  # fmt: skip
FAST_COMPILE = {"xla_backend_optimization_level": 0}

T0 = time.perf_counter()


def log(msg: str) -> None:
    print(f"[{time.perf_counter() - T0:7.1f}s] {msg}", flush=True)


@dataclasses.dataclass(frozen=True)
class Settings:
    """Sizes shared by the measurements (from the command line)."""

    size: int  # frame height = width
    frames: int  # T frames per timed rollout
    denoiser_calls: int  # batched calls per timed repeat
    train_window: int  # frames per training window
    train_steps: int  # optimiser steps per timed repeat
    repeats: int  # timed repeats, best taken
    compiler_options: dict | None = None  # XLA options (fast compile for CPU checks)
    profile: str | None = None  # profile one rollout of each generate row into this folder


def make_config(args: argparse.Namespace, dtype: str) -> WorldModelConfig:
    """DIAMOND defaults (``DenoiserConfig()``) or a tiny U-Net, with compute ``dtype``."""
    sizes = {
        "frame_channels": 3 * args.views,
        "action_dim": args.action_dim,
        "history": args.history,
        "dtype": dtype,
        "fast_variance": args.fast_variance,
    }
    if args.tiny:
        sizes.update(levels=(8, 8), res_blocks=1, cond_dim=4 * args.history, head_dim=8)
    return WorldModelConfig(denoiser=DenoiserConfig(**sizes))


def random_states(key: jax.Array, batch: int, size: int, c: DenoiserConfig) -> WorldModelState:
    """Batched random histories: uint8 frames ``[B, h, H, W, C]``, actions ``[B, h, A]``."""
    kf, ka = jax.random.split(key)
    frames = jax.random.bits(kf, (batch, c.history, size, size, c.frame_channels), jnp.uint8)
    actions = jax.random.uniform(ka, (batch, c.history, c.action_dim), minval=-1.0, maxval=1.0)
    return WorldModelState(frames=frames, actions=actions)


@functools.partial(jax.jit, static_argnums=(1, 2, 3))
def denoiser_args(key: jax.Array, batch: int, size: int, c: DenoiserConfig) -> tuple:
    """Arguments of ``Denoiser.__call__``: noisy frame, c_noise, past frames, past actions."""
    k1, k2, k3, k4 = jax.random.split(key, 4)
    shape = (batch, size, size, c.frame_channels)
    return (
        jax.random.normal(k1, shape),  # [B, H, W, C]
        jax.random.uniform(k2, (batch,), minval=-2.0, maxval=1.0),  # [B]
        jax.random.normal(k3, (batch, c.history, *shape[1:])),  # [B, h, H, W, C]
        jax.random.uniform(k4, (batch, c.history, c.action_dim), minval=-1.0, maxval=1.0),
    )


def abstract(tree: Any, device: jax.Device | None = None) -> Any:
    """``jax.ShapeDtypeStruct`` twins of a pytree's arrays (optionally placed on ``device``)."""
    sharding = None if device is None else jax.sharding.SingleDeviceSharding(device)
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), tree)


def per_gflop(flops: float | None, n: int) -> float | None:
    return None if flops is None else flops / n / 1e9


def flop_counts(wm: WorldModel, params: Any, s: Settings, xla_cpu: bool = True) -> dict:
    """GFLOPs of one single-frame denoiser call: analytic (by kind) and XLA's CPU count.

    The XLA count (``xla_cpu``) compiles the call for the CPU, also on a GPU host, since the CPU
    cost analysis does count convolutions.
    """

    def call(p, *xs):
        return wm.network(p)(*xs)

    xs = denoiser_args(jax.random.PRNGKey(0), 1, s.size, wm.config.denoiser)
    analytic = count_flops(call, abstract(params), *abstract(xs))
    out = {f"{k}_gflop_per_call": analytic[k] / 1e9 for k in ("conv", "dense", "attention")}
    out["gflop_per_call"] = analytic["total"] / 1e9
    if not xla_cpu:
        return out
    cpu = jax.devices("cpu")[0]
    try:
        lowered = jax.jit(call).lower(abstract(params, cpu), *abstract(xs, cpu))
        flops = xla_flops(lowered.compile(compiler_options=s.compiler_options))
    except Exception as e:  # noqa: BLE001  (a missing CPU backend must not stop the benchmark)
        log(f"  XLA CPU cost analysis failed: {e!r}")
        flops = None
    out["gflop_per_call_xla_cpu"] = per_gflop(flops, 1)
    return out


def attempt(rows: list[dict], head: dict, fn: Any, *args: Any) -> dict | None:
    """``fn(*args)``; on a JAX runtime error (e.g. out of memory) or a non-finite loss, log it, add
    ``{**head, "error": ...}`` to ``rows`` and return ``None`` so the other rows still run."""
    try:
        return fn(*args)
    except (jax.errors.JaxRuntimeError, FloatingPointError) as e:
        msg = (str(e).strip().splitlines() or [type(e).__name__])[0][:300]
        log(f"  {head['what']} batch {head['batch']} {head['dtype']} FAILED: {msg}")
        rows.append({**head, "error": msg})
        return None


def bench_denoiser(wm: WorldModel, params: Any, batch: int, key: jax.Array, s: Settings) -> dict:
    """The bare U-Net on ``batch`` frames, ``s.denoiser_calls`` calls dispatched back to back."""

    def call(p, *xs):
        return wm.network(p)(*xs)

    xs = denoiser_args(key, batch, s.size, wm.config.denoiser)
    compiled, compile_s = compile_timed(call, params, *xs, compiler_options=s.compiler_options)
    best = best_time(lambda _: [compiled(params, *xs) for _ in range(s.denoiser_calls)], s.repeats)
    return {
        "calls_per_s": s.denoiser_calls * batch / best,
        "ms_per_call_batch": best / s.denoiser_calls * 1e3,
        "gflop_per_call_xla": per_gflop(xla_flops(compiled), batch),
        "denoiser_calls": s.denoiser_calls,
        "best_s": best,
        "compile_s": compile_s,
    }


def bench_generate(wm: WorldModel, params: Any, batch: int, key: jax.Array, s: Settings) -> dict:
    """``jit(vmap(rollout))`` of ``s.frames`` frames from random histories and actions."""
    c = wm.config.denoiser
    ks, ka, kr = jax.random.split(key, 3)
    states = random_states(ks, batch, s.size, c)
    actions = jax.random.uniform(ka, (batch, s.frames, c.action_dim), minval=-1.0, maxval=1.0)

    def generate(p, states, actions, key):  # -> uint8 [B, T, H, W, C]
        keys = jax.random.split(key, actions.shape[0])
        return jax.vmap(wm.rollout, in_axes=(None, 0, 0, 0))(p, states, actions, keys)[1]

    compiled, compile_s = compile_timed(
        generate, params, states, actions, kr, compiler_options=s.compiler_options
    )
    keys = list(jax.random.split(kr, s.repeats + 1))  # one per timed repeat and the warm-up
    best = best_time(lambda r: compiled(params, states, actions, keys[r]), s.repeats)
    n = batch * s.frames
    calls = diffusion.num_network_calls(wm.config.edm)
    extra = {}
    if s.profile:  # where one rollout's device time goes (kernel counts per denoiser call)
        where = f"{s.profile}/generate_{wm.config.denoiser.dtype}_{batch}"
        prof = profile_run(lambda: compiled(params, states, actions, keys[0]), where)
        extra["profile"] = dict(prof, trace=portable_path(prof["trace"]),
                                kernels_per_call=prof["kernels"] / (s.frames * calls))  # fmt: skip
    return {
        **extra,
        "frames_per_s": n / best,
        "calls_per_s": n * calls / best,
        "ms_per_frame_batch": best / s.frames * 1e3,
        "frames_per_call": s.frames,
        "calls_per_frame": calls,
        "best_s": best,
        "compile_s": compile_s,
    }


def bench_train(
    wm: WorldModel,
    params: Any,
    batch: int,
    opt: optax.GradientTransformation,
    key: jax.Array,
    s: Settings,
) -> dict:
    """Optimiser steps on a fixed batch of random windows (the same batch every step)."""
    c = wm.config.denoiser
    kf, ka, kr = jax.random.split(key, 3)
    shape = (batch, s.train_window, s.size, s.size, c.frame_channels)
    data = {
        "frames": jax.random.bits(kf, shape, jnp.uint8),  # [B, T, H, W, C]
        "actions": jax.random.uniform(  # [B, T - 1, A]
            ka, (batch, s.train_window - 1, c.action_dim), minval=-1.0, maxval=1.0
        ),
    }

    def train_step(p, opt_state, data, key):
        loss, grads = jax.value_and_grad(wm.loss)(p, data, key)
        updates, opt_state = opt.update(grads, opt_state, p)
        return optax.apply_updates(p, updates), opt_state, loss

    params = jax.tree.map(jnp.copy, params)  # donated below
    opt_state = opt.init(params)
    jaxpr = count_flops(train_step, abstract(params), abstract(opt_state), abstract(data), kr)
    donate = () if jax.default_backend() == "cpu" else (0, 1)  # the CPU can't donate (warns)
    compiled, compile_s = compile_timed(
        train_step,
        params,
        opt_state,
        data,
        kr,
        compiler_options=s.compiler_options,
        donate_argnums=donate,
    )
    state = {"p": params, "o": opt_state, "loss": None}
    keys = list(jax.random.split(kr, (s.repeats + 1) * s.train_steps))  # per step, with warm-up

    def run(r):
        for i in range(s.train_steps):
            k = keys[r * s.train_steps + i]
            state["p"], state["o"], state["loss"] = compiled(state["p"], state["o"], data, k)
        return state["p"], state["loss"]

    best = best_time(run, s.repeats)
    loss = float(state["loss"])
    if not math.isfinite(loss):
        raise FloatingPointError(f"train batch {batch}: non-finite loss {loss}")
    return {
        "steps_per_s": s.train_steps / best,
        "windows_per_s": s.train_steps * batch / best,
        "ms_per_step": best / s.train_steps * 1e3,
        "window_frames": s.train_window,
        "predictions_per_window": s.train_window - c.history,
        "self_fed": s.train_window > c.history + 1,
        "train_steps": s.train_steps,
        "gflop_per_step_jaxpr": jaxpr["total"] / 1e9,
        "gflop_per_step_xla": per_gflop(xla_flops(compiled), 1),
        "loss": loss,
        "best_s": best,
        "compile_s": compile_s,
    }


def with_mfu(row: dict, rate: float, gflop: float, xla_gflop: float | None, peak: float) -> dict:
    """Add achieved TFLOP/s and MFU for ``rate`` units/s of ``gflop`` (analytic) each."""
    row["tflop_per_s"] = rate * gflop / 1e3
    row["mfu_frac"] = row["tflop_per_s"] / peak
    if xla_gflop is not None:
        row["mfu_frac_xla"] = rate * xla_gflop / 1e3 / peak
    row["peak_tflop_per_s"] = peak
    return row


def check_target(row: dict, diamond: bool) -> None:
    """Add the issue's target to the DIAMOND-sized batch-1024 bf16 generate row."""
    if diamond and all(row.get(k) == TARGET[k] for k in ("what", "batch", "dtype")):
        row["target_frames_per_s"] = TARGET["frames_per_s"]
        row["meets_target"] = bool(row["frames_per_s"] >= TARGET["frames_per_s"])


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add = p.add_argument
    add("--tiny", action="store_true", help="tiny U-Net and 16x16 frames, for CPU checks")
    add("--size", type=int, default=None, help="frame height = width (64; tiny 16)")
    add("--views", type=int, default=1, help="camera views (3 channels each)")
    add("--action-dim", type=int, default=2)
    add("--history", type=int, default=4, help="h past frames and actions")
    add("--dtypes", default="float32,bfloat16", help="compute dtypes")
    add("--what", default="denoiser,generate,train", help="which rows (matmul_peak always)")
    add("--batches", default="64,256,1024", help="generate and denoiser batches")
    add("--frames", type=int, default=4, help="T frames per timed rollout")
    add("--denoiser-calls", type=int, default=12, help="batched calls per timed repeat")
    add("--train-batches", default="32,256")
    add("--train-window", type=int, default=None, help="frames per window (default h + 2)")
    add("--train-steps", type=int, default=5, help="optimiser steps per timed repeat")
    add("--lr", type=float, default=1e-4)
    add("--weight-decay", type=float, default=1e-2)
    add("--clip", type=float, default=1.0, help="global gradient-norm clip")
    add("--repeats", type=int, default=3, help="timed repeats after one warm-up (best taken)")
    add("--matmul-size", type=int, default=None, help="peak matmul N (8192; tiny 512)")
    add("--matmul-iters", type=int, default=10, help="chained matmuls per timed repeat")
    add("--matmul-repeats", type=int, default=5)
    add(
        "--fast-compile",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="XLA backend optimisation level 0: compiles faster, runs slower; for code-path "
        "checks only (default: on with --tiny on a CPU)",
    )
    add("--fast-variance", action="store_true", help="one-pass group-norm statistics "
        "(DenoiserConfig.fast_variance): the same network up to rounding, less memory traffic")
    add("--seed", type=int, default=0)
    add("--profile", default=None, help="profile one rollout of every generate row into this "
        "folder (jax.profiler, Perfetto traces); the rows get where the device time went")
    add("--out", default="eval/results/bench_world_model.json")
    args = p.parse_args(argv)
    what = {w.strip() for w in args.what.split(",") if w.strip()}
    if what - {"denoiser", "generate", "train"}:
        p.error(f"--what: unknown {sorted(what - {'denoiser', 'generate', 'train'})}")
    args.what = what
    args.dtypes = [d.strip() for d in args.dtypes.split(",") if d.strip()]
    if set(args.dtypes) - {"float32", "bfloat16"}:
        p.error(f"--dtypes must be float32 and/or bfloat16, got {args.dtypes}")
    args.batches = [int(b) for b in args.batches.split(",") if b.strip()]
    args.train_batches = [int(b) for b in args.train_batches.split(",") if b.strip()]
    args.size = args.size or (16 if args.tiny else 64)
    args.train_window = args.train_window or args.history + 2
    if args.train_window < args.history + 1:
        p.error(f"--train-window must be >= h + 1 = {args.history + 1}, got {args.train_window}")
    args.matmul_size = args.matmul_size or (512 if args.tiny else 8192)
    if args.fast_compile is None:
        args.fast_compile = args.tiny and jax.default_backend() == "cpu"
    return args


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    s = Settings(
        size=args.size,
        frames=args.frames,
        denoiser_calls=args.denoiser_calls,
        train_window=args.train_window,
        train_steps=args.train_steps,
        repeats=args.repeats,
        compiler_options=FAST_COMPILE if args.fast_compile else None,
        profile=args.profile,
    )
    log(f"{jax.devices()[0].device_kind} ({jax.default_backend()}), jax {jax.__version__}")
    peak = matmul_peak(args.matmul_size, args.matmul_iters, args.matmul_repeats)
    pk = peak["peak_tflop_per_s"]
    log(f"bf16 matmul {args.matmul_size}^3: {pk:.4g} TFLOP/s")
    rows: list[dict] = [{"what": "matmul_peak", "dtype": "bfloat16", **peak}]

    opt = optax.chain(
        optax.clip_by_global_norm(args.clip), optax.adamw(args.lr, weight_decay=args.weight_decay)
    )
    # DIAMOND's sizes, whichever way the group norms take their statistics
    sizes = dataclasses.replace(make_config(args, "float32").denoiser, fast_variance=False)
    diamond = sizes == DenoiserConfig() and s.size == 64
    common = {
        "config": "tiny" if args.tiny else "diamond" if diamond else "custom",
        "frame_size": s.size,
        "param_dtype": "float32",
        "fast_variance": args.fast_variance,
    }
    if args.fast_compile:
        common["fast_compile"] = True
    key = jax.random.PRNGKey(args.seed)
    gflop_by_dtype, cpu_count = {}, {}
    # A time limit (SIGTERM) or Ctrl-C stops the measurements, but what was measured is still
    # written, marked as interrupted.
    # (restored afterwards: a caller in the same process, e.g. the tests, keeps its own)
    old_handler = signal.signal(signal.SIGTERM, _interrupt)
    interrupted = False
    try:
        for dtype in args.dtypes:
            # Same key for every dtype: identical float32 parameters; only compute dtype differs.
            wm, params = WorldModel.create(make_config(args, dtype), jax.random.PRNGKey(args.seed))
            fl = flop_counts(wm, params, s, xla_cpu=not cpu_count)  # XLA CPU: first dtype only
            cpu_count = cpu_count or {"gflop_per_call_xla_cpu": fl.get("gflop_per_call_xla_cpu")}
            fl = {**fl, **cpu_count}
            g = gflop_by_dtype[dtype] = fl["gflop_per_call"]
            log(f"{dtype}: {g:.4g} GFLOP per call analytic, {fl['gflop_per_call_xla_cpu']} XLA CPU")
            for b in args.batches:
                xla = None
                if "denoiser" in args.what:
                    head = {"what": "denoiser", "batch": b, "dtype": dtype, **common}
                    key, k = jax.random.split(key)
                    r = attempt(rows, head, bench_denoiser, wm, params, b, k, s)
                    if r is not None:
                        xla = r["gflop_per_call_xla"]
                        row = with_mfu({**head, **r, **fl}, r["calls_per_s"], g, xla, pk)
                        rows.append(row)
                        log(
                            f"  denoiser batch {b}: {r['calls_per_s']:.4g} calls/s, "
                            f"mfu {row['mfu_frac']:.3g}, compile {r['compile_s']:.1f}s"
                        )
                if "generate" in args.what:
                    head = {"what": "generate", "batch": b, "dtype": dtype, **common}
                    key, k = jax.random.split(key)
                    r = attempt(rows, head, bench_generate, wm, params, b, k, s)
                    if r is not None:
                        row = {**head, **r, **fl, "gflop_per_call_xla": xla}
                        rows.append(with_mfu(row, r["calls_per_s"], g, xla, pk))
                        check_target(row, diamond)
                        log(
                            f"  generate batch {b}: {r['frames_per_s']:.4g} frames/s, "
                            f"mfu {row['mfu_frac']:.3g}, compile {r['compile_s']:.1f}s"
                        )
            for b in args.train_batches if "train" in args.what else ():
                head = {"what": "train", "batch": b, "dtype": dtype, **common}
                key, k = jax.random.split(key)
                r = attempt(rows, head, bench_train, wm, params, b, opt, k, s)
                if r is not None:
                    gstep = 3.0 * b * r["predictions_per_window"] * g  # 3 x forward convention
                    row = {**head, **r, "gflop_per_call": g, "gflop_per_step": gstep}
                    rows.append(with_mfu(row, r["steps_per_s"], gstep, r["gflop_per_step_xla"], pk))
                    log(
                        f"  train batch {b}: {r['steps_per_s']:.4g} steps/s, "
                        f"mfu {row['mfu_frac']:.3g}, compile {r['compile_s']:.1f}s"
                    )
    except KeyboardInterrupt:
        interrupted = True
        log("interrupted: writing the rows measured so far")
    finally:
        signal.signal(signal.SIGTERM, old_handler)

    calls_per_frame = diffusion.num_network_calls(WorldModelConfig().edm)
    g_target = gflop_by_dtype.get("bfloat16", next(iter(gflop_by_dtype.values()), None))
    target_mfu = None  # MFU that the target rate would mean (DIAMOND-sized runs only)
    if diamond and g_target is not None:
        target_mfu = TARGET["frames_per_s"] * calls_per_frame * g_target / 1e3 / pk
    extra = {
        "config": {
            "denoiser": {
                **dataclasses.asdict(make_config(args, "float32").denoiser),
                "dtype": "see rows",
            },
            "edm": dataclasses.asdict(WorldModelConfig().edm),
            "frame_size": s.size,
            "train_window_frames": s.train_window,
            "optimizer": f"clip_by_global_norm({args.clip}) + adamw(lr={args.lr}, "
            f"weight_decay={args.weight_decay})",
            "compiler_options": s.compiler_options,
        },
        "errors": sum("error" in r for r in rows),
        "interrupted": interrupted,
        "target": {
            **TARGET,
            "where": "DIAMOND-sized denoiser, 64x64, one H100 (issue 3)",
            "applies_to_this_run": diamond,
            "mfu_frac_at_target": target_mfu,
        },
        "notes": [
            "dtype = compute dtype (DenoiserConfig.dtype); parameters, gradients and optimiser "
            "state are float32 in every row.",
            "mfu_frac = analytic FLOPs (wpjax.nn.flops) x rate / the bf16 matmul peak measured "
            "in this run; mfu_frac_xla uses XLA's count on this backend instead, which on GPUs "
            "misses cuDNN convolutions.",
            "train: gflop_per_step = 3 x forward FLOPs (batch x predictions_per_window calls); "
            "gflop_per_step_jaxpr counts the step's forward + backward jaxpr analytically.",
            "gflop_per_call_xla_cpu is XLA's CPU cost analysis of the first dtype's call at "
            "batch 1 (bf16 programs add converts to XLA's count, not to the model's work).",
            "compile_s (trace + lower + compile) is excluded from every rate; rates are the "
            "best of --repeats after one warm-up run.",
        ],
    }
    # the profiles (nested) go beside the rows, keyed by the row they profiled
    extra["profiles"] = [dict(what=r["what"], batch=r["batch"], dtype=r["dtype"],
                              **r.pop("profile")) for r in rows if "profile" in r]  # fmt: skip
    write_results(args.out, rows, extra=extra)
    print()
    print(format_table(rows, [c for c in SUMMARY_COLUMNS if any(c in r for r in rows)]))
    log("done")


if __name__ == "__main__":
    main()
