r"""Train the play action prior on a play dataset (config in, checkpoints out).

    python train/prior.py --config configs/prior_push_t.py \
        --data data/push_t_play --out runs/prior_push_t [key=value ...]

Overrides such as ``train.steps=2000`` or ``model.net.width=128`` change any field of the config
(:class:`wpjax.prior.PriorTrainConfig`). Whole episodes are split into train and held-out sets
(held-out episodes are never trained on). A training window holds ``context`` frames (the
prior's ``max(history, action_history + 1)``) and the actions from the first of them to the
end of the ``T_chunk`` chunk that follows the last: ``context − 1 + T_chunk`` steps (frames
past the context are not read). The run directory ``--out`` receives::

    config.json        the resolved config
    split.json         the dataset and its train / held-out episodes
    metrics.jsonl      step, loss, grad_norm, lr, steps_per_s, elapsed_s, and at every
                       evaluation held_out_loss (fixed batches and noise) and the mean speed of
                       one sampled chunk per held-out window vs the data's (m/s)
    checkpoints/<N>/   Orbax training checkpoints (the newest few)
    params/            inference-only parameters + config.json (wpjax.prior.load)
    best_params/       with train.keep_best=METRIC: the parameters at the evaluation with the
                       lowest METRIC (e.g. held_out_loss); they are what params/ then holds
                       (its config.json says "best": {metric, value, step}), and the last
                       step's parameters go to params_last/

If ``--out`` already holds a checkpoint the run resumes from it (bit-identically on the same
devices); ``--resume`` insists on one. ``train.max_minutes`` stops cleanly within a budget.
"""

from __future__ import annotations

import argparse
import functools
import sys
import time
from pathlib import Path
from typing import Any, NamedTuple

if __package__ in (None, ""):  # run as a file: make the checkout's `train` package importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import wpjax  # noqa: F401,I001  (sets XLA flags before JAX starts)
import jax
import jax.numpy as jnp
import numpy as np

from wpjax import config as config_lib
from wpjax import train_loop as tl
from wpjax.runs import (
    best_tracker,
    check_action_dataset,
    check_batch_size,
    cli,
    export_params,
    last_record,
    load_train_config,
    open_checkpoints,
    parse_train_args,
    record_split,
    schedule_steps,
    start_state,
    windows,
)
from wpjax.checkpoint import portable_path
from wpjax.data import Dataset, load_dataset, sample_windows
from wpjax.prior import ActionPrior, PriorConfig, PriorTrainConfig
from wpjax.world_model import WorldModelState

FIELDS = ("frames", "actions")


def check_dataset(ds: Dataset, cfg: PriorTrainConfig) -> None:
    """Raises DatasetError if the frames or actions do not fit the prior of ``cfg``."""
    net = cfg.model.net
    check_action_dataset(ds, cfg.data.resolution, net.frame_channels, net.action_dim,
                         cfg.model.action_limit)


class Programs(NamedTuple):
    """The prior and its jitted functions for one (model, optimiser, devices) setting."""

    prior: ActionPrior
    params: Any  # freshly initialised parameters (copy before use: train steps donate them)
    optimizer: Any
    mesh: Any
    train_step: Any
    eval_step: Any
    sample: Any  # jit(vmap(prior.sample)) over states, one chunk each


@functools.lru_cache(maxsize=2)
def build(model: PriorConfig, optim: tl.OptimConfig, steps: int, seed: int, devices: tuple):
    """Creates the prior and jits its functions (cached across ``main`` calls in one process)."""
    # Unsafe RBG for initialisation only: threefry's initialisers compile slowly on the CPU.
    prior, params = ActionPrior.create(model, jax.random.key(seed, impl="unsafe_rbg"))
    optimizer, schedule = tl.make_optimizer(optim, steps)
    mesh = tl.data_mesh(list(devices))
    train_step = tl.make_train_step(prior.loss, optimizer, schedule, mesh, seed)
    eval_step = tl.make_eval_step(prior.loss, mesh)
    sample = jax.jit(jax.vmap(lambda p, s, k: prior.sample(p, s, k, 1)[0], in_axes=(None, 0, 0)))
    return Programs(prior, params, optimizer, mesh, train_step, eval_step, sample)


def make_evaluator(prog: Programs, ds: Dataset, starts, cfg: PriorTrainConfig, window: int):
    """``evaluate(params)``: held-out loss on fixed batches and noise, and the mean speed of one
    sampled chunk per window of the first batch against the recorded chunk's."""
    rng = np.random.default_rng([cfg.train.seed, 1])
    n, t = prog.prior.context, prog.prior.chunk
    batch = cfg.train.batch_size // jax.process_count()
    raw = [sample_windows(ds, starts, rng, batch, window, FIELDS, {"frames": n})
           for _ in range(cfg.train.eval_batches)]  # fmt: skip
    batches = [tl.shard_batch(b, prog.mesh) for b in raw]
    keys = [jax.random.key(cfg.train.seed + 1 + i) for i in range(len(batches))]
    frames, actions = raw[0]["frames"], raw[0]["actions"]  # [B, n, H, W, C], [B, n - 1 + T, A]
    prev = np.concatenate([np.zeros_like(actions[:, :1]), actions[:, : n - 1]], axis=1)
    states = WorldModelState(frames=jnp.asarray(frames), actions=jnp.asarray(prev))
    data_speed = float(np.linalg.norm(actions[:, n - 1 : n - 1 + t], axis=-1).mean())
    sample_keys = jax.random.split(jax.random.key(cfg.train.seed + 2), len(frames))

    def evaluate(params):
        losses = [prog.eval_step(params, b, k) for b, k in zip(batches, keys, strict=True)]
        chunks = np.asarray(prog.sample(params, states, sample_keys))  # [B, T, A]
        return {
            "held_out_loss": float(np.mean(jax.device_get(losses))),
            "held_out_sample_speed_m_per_s": float(np.linalg.norm(chunks, axis=-1).mean()),
            "held_out_data_speed_m_per_s": data_speed,
        }

    return evaluate


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    return parse_train_args(argv, "python train/prior.py", __doc__, data="play dataset directory")


def main(argv: list[str] | None = None) -> int:
    """Runs training; returns 0. Raises ConfigError / DatasetError / CheckpointError."""
    start_time = time.monotonic()
    args = parse_args(argv)
    cfg = load_train_config(args, PriorTrainConfig)
    out = Path(args.out)
    checkpointer, resume = open_checkpoints(out, cfg.train.keep_checkpoints, args.resume)

    ds = load_dataset(args.data, verify=args.verify or cfg.data.verify)
    check_dataset(ds, cfg)
    out.mkdir(parents=True, exist_ok=True)
    train_eps, held_out_eps = record_split(out, ds, cfg, resume)
    n, t = cfg.model.net.context, cfg.model.net.chunk
    window = n - 1 + t  # context frames, then the chunk after the last of them
    lengths = {"frames": n}
    what = "training (context - 1 + model.net.chunk)"
    train_starts = windows(ds, window, train_eps, what)
    c = cfg.train
    check_batch_size(c.batch_size)
    prog = build(cfg.model, cfg.optim, schedule_steps(cfg), c.seed, tuple(jax.local_devices()))
    state, log = start_state(out, cfg, prog.params, prog.optimizer, prog.mesh, checkpointer,
                             resume)  # fmt: skip

    evaluate = None
    if held_out_eps.size:
        starts = windows(ds, window, held_out_eps, "held-out")
        evaluate = make_evaluator(prog, ds, starts, cfg, window)
    info = {"prior": config_lib.to_dict(cfg.model), "run": portable_path(out)}
    best = best_tracker(out, cfg, info, evaluate, state, resume)
    local_batch = c.batch_size // jax.process_count()

    def next_batch(rng):
        batch = sample_windows(ds, train_starts, rng, local_batch, window, FIELDS, lengths)
        return tl.shard_batch(batch, prog.mesh)

    state, reason = tl.fit(
        c, state, prog.train_step, next_batch, checkpointer, log,
        run_config=config_lib.to_dict(cfg), evaluate=evaluate, start_time=start_time,
        desc="prior", best=best,
    )  # fmt: skip
    checkpointer.close()
    last = last_record(log)
    held = f", held-out loss {last['held_out_loss']:.4f}" if last else ""
    held += export_params(out, state.params, info, state.step, best)
    print(f"prior: {reason} at step {state.step}/{c.steps}{held}; run dir {out}")
    return 0


if __name__ == "__main__":
    cli(main)
