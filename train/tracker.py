r"""Train the pose tracker on synthetic labelled frames (config in, checkpoints out).

    python train/tracker.py --config configs/tracker_push_t.py --out runs/tracker_push_t \
        [key=value ...]

Overrides such as ``train.steps=2000`` or ``model.channels=16,32,64`` change any field of the
config (:class:`wpjax.rewards.tracker.TrackerTrainConfig`). No dataset is read: every training
batch is rendered inside the jitted step from per-example seeds (random valid poses of the
scene, :mod:`wpjax.rewards.tracker_data`), so the tracker never sees the same frame twice; the
held-out set is ``held_out`` fixed frames of a separate key stream. The run directory ``--out``
receives::

    config.json        the resolved config
    metrics.jsonl      step, loss, grad_norm, lr, steps_per_s, elapsed_s, and every eval_every
                       steps held_out_loss, held_out_pos_err_cm_median/_p90,
                       held_out_yaw_err_rad_median/_p90 (all objects pooled)
    checkpoints/<N>/   Orbax training checkpoints (the newest few)
    params/            inference-only parameters + config.json
                       (:func:`wpjax.rewards.tracker.load_tracker`)

If ``--out`` already holds a checkpoint the run resumes from it (bit-identically on the same
devices); ``--resume`` insists on one. ``train.max_minutes`` stops cleanly within a budget.
"""

from __future__ import annotations

import argparse
import functools
import json
import time
from pathlib import Path

import jax
import numpy as np

import wpjax  # noqa: F401  (sets XLA flags before JAX starts)
from wpjax import config as config_lib
from wpjax import train_loop as tl
from wpjax.checkpoint import CheckpointError, portable_path, save_params
from wpjax.rewards.tracker import Tracker, TrackerTrainConfig, checkpoint_info, error_stats
from wpjax.rewards.tracker_data import HELD_OUT_STREAM, synthetic_batch, synthetic_loss
from wpjax.runs import (
    check_batch_size,
    check_resumable,
    cli,
    last_record,
    load_train_config,
    open_checkpoints,
    parse_train_args,
    schedule_steps,
    start_state,
)


@functools.lru_cache(maxsize=2)
def build(model, data, loss, optim, schedule_steps: int, seed: int, devices: tuple):
    """Tracker, fresh params, optimiser, mesh and jitted step / eval functions, cached so that
    repeated ``main`` calls in one process (a resume, the tests) reuse the compiled programs."""
    # Unsafe RBG for initialisation only: threefry's initialisers compile slowly on the CPU.
    tracker, params = Tracker.create(model, jax.random.key(seed, impl="unsafe_rbg"))
    optimizer, schedule = tl.make_optimizer(optim, schedule_steps)
    mesh = tl.data_mesh(list(devices))
    train_step = tl.make_train_step(synthetic_loss(tracker, data, loss), optimizer, schedule,
                                    mesh, seed)

    @jax.jit
    def eval_batch(params, seeds):
        batch = synthetic_batch(tracker, data, seeds, HELD_OUT_STREAM)
        pos, yaw = tracker.errors(params, batch)
        return tracker.loss(params, batch, jax.random.key(0), loss), pos, yaw

    return tracker, params, optimizer, mesh, train_step, eval_batch


def make_evaluator(eval_batch, cfg: TrackerTrainConfig):
    """``evaluate(params)``: loss and error statistics on the fixed held-out seeds."""
    b = cfg.train.batch_size
    n = max(b, cfg.held_out // b * b)
    seeds = np.arange(n, dtype=np.uint32).reshape(-1, b)

    def evaluate(params):
        out = [eval_batch(params, s) for s in seeds]
        loss = float(np.mean([float(o[0]) for o in out]))
        pos = np.concatenate([np.asarray(o[1]).ravel() for o in out])
        yaw = np.concatenate([np.asarray(o[2]).ravel() for o in out])
        return {"held_out_loss": loss,
                **{f"held_out_{k}": v for k, v in error_stats(pos, yaw).items()}}

    return evaluate


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    return parse_train_args(argv, "python train/tracker.py", __doc__, data=None)


def main(argv: list[str] | None = None) -> int:
    """Runs training; returns 0. Raises ConfigError / CheckpointError."""
    start_time = time.monotonic()
    args = parse_args(argv)
    cfg = load_train_config(args, TrackerTrainConfig)
    c = cfg.train
    check_batch_size(c.batch_size)
    out = Path(args.out)
    checkpointer, resume = open_checkpoints(out, c.keep_checkpoints, args.resume)

    if resume and (out / "config.json").is_file():  # a clear message before shapes mismatch
        check_resumable(json.loads((out / "config.json").read_text()), cfg, out / "config.json")
    tracker, params, optimizer, mesh, train_step, eval_batch = build(
        cfg.model, cfg.data, cfg.loss, cfg.optim, schedule_steps(cfg), c.seed,
        tuple(jax.local_devices()))
    state, log = start_state(out, cfg, params, optimizer, mesh, checkpointer, resume)
    local_batch = c.batch_size // jax.process_count()

    def next_batch(rng):
        seeds = rng.integers(0, 2**32, size=local_batch, dtype=np.uint32)
        return tl.shard_batch({"seed": seeds}, mesh)

    state, reason = tl.fit(
        c, state, train_step, next_batch, checkpointer, log,
        run_config=config_lib.to_dict(cfg), evaluate=make_evaluator(eval_batch, cfg),
        start_time=start_time, desc="tracker",
    )  # fmt: skip
    checkpointer.close()
    info = checkpoint_info(tracker, step=state.step, run=portable_path(out),
                           data=config_lib.to_dict(cfg.data))
    save_params(out / "params", state.params, info, overwrite=True)
    summary = ""
    if r := last_record(log, "held_out_pos_err_cm_median"):
        summary = (f", held-out median position error {r['held_out_pos_err_cm_median']} cm, "
                   f"yaw error {r['held_out_yaw_err_rad_median']} rad")
    minutes = (time.monotonic() - start_time) / 60
    print(f"tracker: {reason} at step {state.step}/{c.steps} after {minutes:.1f} min{summary}; "
          f"run dir {out}")
    return 0


if __name__ == "__main__":
    cli(main, (config_lib.ConfigError, CheckpointError))
