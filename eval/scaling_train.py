r"""Data-parallel world-model training on 1 to N devices of one host: speed and loss (issue 9).

    python eval/scaling_train.py --data data/push_t_play --devices 1 2 4 8
    python eval/scaling_train.py --data data/push_t_play16 --config configs/world_model_tiny.py \
        --devices 1 2 --per-device-batch 2 --steps 12 --out runs/scaling_tiny.json   # CPU check

Each run is ``train/world_model.py`` itself, unchanged, in its own process that sees only the
first N devices (``CUDA_VISIBLE_DEVICES`` on GPUs; on the CPU, N virtual devices from
``--xla_force_host_platform_device_count``), with checkpoints, samples and held-out
evaluations off so that only training steps are timed. Rows:

- ``scaling``: ``--steps`` steps at ``--per-device-batch`` windows per device (global batch
  N × that), logged every ``--log-every`` steps; ``steps_per_s`` is the median of the logged
  rates after the first ``--warmup`` steps (compilation excluded), ``windows_per_s`` =
  steps/s × global batch, ``scaling_efficiency`` = windows/s ÷ (N × the one-device run's).
  Batches are sampled on the host, as in real training, so the input pipeline is included.
- ``loss_match``: ``--match-steps`` steps at one global batch (the largest N's) on one device
  and on each N > 1, logged every step; ``max_rel_loss_diff`` and ``max_rel_grad_norm_diff``
  over the steps (the same seed gives the same batches and noise, so the curves should agree
  up to the order of floating-point reductions). The curves themselves are in the JSON's
  ``loss_match_curves`` (by device count).

Output: JSON (DESIGN §5 shape, default ``eval/results/scaling_train.json``) and a markdown
table; the run directories go under ``--work`` (a temporary folder unless given).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from wpjax.results import write_results  # noqa: E402

QUIET = ["train.eval_every=0", "train.sample_every=0", "train.checkpoint_every=0",
         "train.progress=false"]  # fmt: skip


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python eval/scaling_train.py",
                                description=__doc__.split("\n\n")[0])  # fmt: skip
    p.add_argument("--data", type=Path, required=True, help="play dataset")
    p.add_argument("--config", default="configs/world_model_push_t.py")
    p.add_argument("--devices", type=int, nargs="+", default=[1, 2, 4, 8])
    p.add_argument("--per-device-batch", type=int, default=32)
    p.add_argument("--steps", type=int, default=200, help="steps of each scaling run")
    p.add_argument("--warmup", type=int, default=20, help="steps not timed (compilation)")
    p.add_argument("--log-every", type=int, default=10)
    p.add_argument("--match-steps", type=int, default=20, help="steps of each loss_match run")
    p.add_argument("--backend", choices=["gpu", "cpu"], default=None,
                   help="default: gpu if nvidia-smi is on the PATH")
    p.add_argument("--work", type=Path, default=None, help="run directories (default: temp)")
    p.add_argument("--out", type=Path, default=ROOT / "eval" / "results" / "scaling_train.json")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="more config overrides")
    args = p.parse_args(argv)
    args.devices = sorted(set(args.devices))
    if args.devices[0] < 1 or min(args.per_device_batch, args.steps, args.match_steps) < 1:
        p.error("--devices, --per-device-batch, --steps and --match-steps must be >= 1")
    if args.warmup >= args.steps:
        p.error(f"--warmup {args.warmup} must be below --steps {args.steps}")
    if 1 not in args.devices:
        args.devices = [1, *args.devices]  # the reference of every ratio
    args.backend = args.backend or ("gpu" if shutil.which("nvidia-smi") else "cpu")
    if args.backend == "gpu":
        listed = subprocess.run(["nvidia-smi", "-L"], capture_output=True, text=True).stdout
        n_gpus = sum(line.startswith("GPU ") for line in listed.splitlines())
        if args.devices[-1] > n_gpus:
            p.error(f"--devices {args.devices}: this host has {n_gpus} GPU(s)")
    return args


def device_env(n: int, backend: str) -> dict[str, str]:
    """The environment of a process that sees the first ``n`` devices."""
    path = os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])
    env = dict(os.environ, PYTHONPATH=path)
    flags = [f for f in env.get("XLA_FLAGS", "").split() if "device_count" not in f]
    if backend == "gpu":
        env["CUDA_VISIBLE_DEVICES"] = ",".join(str(i) for i in range(n))
    else:
        env["JAX_PLATFORMS"] = "cpu"
        flags.append(f"--xla_force_host_platform_device_count={n}")
    env["XLA_FLAGS"] = " ".join(flags)
    return env


def train(args, out: Path, n: int, batch: int, steps: int, log_every: int) -> list[dict]:
    """Runs the trainer on ``n`` devices; returns its metrics records."""
    cmd = [sys.executable, str(ROOT / "train" / "world_model.py"), "--config", args.config,
           "--data", str(args.data), "--out", str(out), f"train.batch_size={batch}",
           f"train.steps={steps}", f"train.log_every={log_every}", *QUIET,
           *args.overrides]  # fmt: skip
    print(f"  {n} device(s), batch {batch}, {steps} steps: {out}", flush=True)
    proc = subprocess.run(cmd, env=device_env(n, args.backend), capture_output=True, text=True)
    if proc.returncode:
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    records = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    return [r for r in records if "loss" in r]


def relative_gap(a: list[float], b: list[float]) -> float:
    return max(abs(x - y) / max(abs(x), 1e-12) for x, y in zip(a, b, strict=True))


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    work = args.work or Path(tempfile.mkdtemp(prefix="scaling_train_"))
    rows, base, curves = [], None, {}
    print(f"scaling_train: {args.backend}, devices {args.devices}", flush=True)
    for n in args.devices:
        batch = args.per_device_batch * n
        recs = train(args, work / f"scaling_{n}", n, batch, args.steps, args.log_every)
        timed = [r["steps_per_s"] for r in recs if r["step"] > args.warmup]
        if not timed:
            raise RuntimeError(f"no logged step after --warmup {args.warmup}")
        sps = statistics.median(timed)
        base = base or sps * batch
        rows.append(dict(what="scaling", devices=n, per_device_batch=args.per_device_batch,
                         global_batch=batch, steps=args.steps, steps_per_s=sps,
                         windows_per_s=sps * batch,
                         scaling_efficiency=sps * batch / (n * base),
                         final_loss=recs[-1]["loss"]))  # fmt: skip
    big = args.per_device_batch * args.devices[-1]
    if len(args.devices) > 1:
        ref = train(args, work / "match_1", 1, big, args.match_steps, 1)
        curves["1"] = [r["loss"] for r in ref]
        for n in args.devices[1:]:
            recs = train(args, work / f"match_{n}", n, big, args.match_steps, 1)
            rows.append(dict(what="loss_match", devices=n, global_batch=big,
                             steps=args.match_steps,
                             max_rel_loss_diff=relative_gap([r["loss"] for r in ref],
                                                            [r["loss"] for r in recs]),
                             max_rel_grad_norm_diff=relative_gap(
                                 [r["grad_norm"] for r in ref], [r["grad_norm"] for r in recs]),
                             final_loss=recs[-1]["loss"],
                             final_loss_one_device=ref[-1]["loss"]))  # fmt: skip
            curves[str(n)] = [r["loss"] for r in recs]
    write_results(args.out, rows, extra=dict(config=args.config, data=str(args.data),
                                             backend=args.backend, overrides=args.overrides,
                                             loss_match_curves=curves))
    return 0


if __name__ == "__main__":
    sys.exit(main())
