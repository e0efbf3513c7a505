r"""Train Diffusion Policy on a demonstration dataset (config in, checkpoints out).

    python train/diffusion_policy.py --config configs/diffusion_policy_push_t.py \
        --data data/push_t_demos --out runs/dp_push_t [key=value ...]

Overrides such as ``train.steps=2000`` or ``model.net.dtype=bfloat16`` change any field of the
config (:class:`wpjax.baselines.diffusion_policy.DPTrainConfig`). Whole episodes are split
into train and held-out sets (held-out episodes are never trained on). A training window is
``T_o`` frames and the ``T_p`` actions from the first of them on, padded at the episode ends as
Diffusion Policy's sampler does (:func:`~wpjax.baselines.diffusion_policy.padded_window_index`).
The run directory ``--out`` receives::

    config.json        the resolved config
    split.json         the dataset and its train / held-out episodes
    metrics.jsonl      step, loss, grad_norm, lr, steps_per_s, elapsed_s, and at every
                       evaluation held_out_loss (fixed batches and noise) and
                       held_out_action_err_m_per_s: the mean distance between one sampled
                       executed chunk (T_a actions) per held-out window and the recorded one
    checkpoints/<N>/   Orbax training checkpoints (the newest few; the weight average rides
                       in the optimiser state)
    params/            inference-only parameters (the weight average when ema_decay > 0) +
                       config.json (wpjax.baselines.diffusion_policy.load / load_policy)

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
import optax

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
)
from wpjax.baselines.diffusion_policy import (
    DiffusionPolicy,
    DPConfig,
    DPTrainConfig,
    as_policy,
    dataset_pusher,
    ema_tracker,
    padded_window_index,
    sample_padded_windows,
)
from wpjax.baselines.rollout import PolicyObs, with_validation
from wpjax.checkpoint import portable_path
from wpjax.data import Dataset, DatasetError, load_dataset
from wpjax.world_model import WorldModelState


def check_dataset(ds: Dataset, cfg: DPTrainConfig) -> None:
    """Raises DatasetError if the frames or actions do not fit the policy of ``cfg``."""
    net = cfg.model.net
    check_action_dataset(ds, cfg.data.resolution, net.frame_channels, net.action_dim,
                         cfg.model.action_limit)


def training_pusher(ds: Dataset, pusher_obs: bool) -> np.ndarray | None:
    """The pusher centre at every dataset step for a policy with ``pusher_obs`` (None
    without); a DatasetError when the dataset lacks the simulator states."""
    if not pusher_obs:
        return None
    try:
        return dataset_pusher(ds)
    except ValueError as e:
        raise DatasetError(str(e)) from e


def eval_observations(raw: dict, action_dim: int) -> WorldModelState:
    """The observations of a sampled batch ``raw`` for the held-out action error: its frames
    with zero past actions, and its ``pusher`` (a PolicyObs) when the batch has one."""
    frames = jnp.asarray(raw["frames"])
    actions = jnp.zeros((*frames.shape[:2], action_dim))
    if "pusher" not in raw:
        return WorldModelState(frames=frames, actions=actions)
    return PolicyObs(frames=frames, actions=actions, pusher=jnp.asarray(raw["pusher"]))


def window_table(ds: Dataset, episodes: np.ndarray, cfg: DPTrainConfig, what: str) -> np.ndarray:
    """The padded windows of ``episodes``; a DatasetError naming the file if there are none."""
    n = cfg.model.net
    try:
        return padded_window_index(ds.episode_lengths, episodes, n.obs_horizon, n.pred_horizon,
                                   n.action_horizon)  # fmt: skip
    except ValueError as e:
        raise DatasetError(f"{ds.path}: no {what} window ({e})") from e


class Programs(NamedTuple):
    """The policy and its jitted functions for one (model, optimiser, devices) setting."""

    dp: DiffusionPolicy
    params: Any  # freshly initialised parameters (copy before use: train steps donate them)
    optimizer: Any
    mesh: Any
    train_step: Any
    eval_step: Any
    sample: Any  # jit(vmap(dp.act)) over states


@functools.lru_cache(maxsize=2)
def build(model: DPConfig, optim: tl.OptimConfig, ema_decay: float, steps: int, seed: int,
          devices: tuple) -> Programs:  # fmt: skip
    """Creates the policy and jits its functions (cached across ``main`` calls in one process)."""
    # Unsafe RBG for initialisation only: threefry's initialisers compile slowly on the CPU.
    dp, params = DiffusionPolicy.create(model, jax.random.key(seed, impl="unsafe_rbg"))
    optimizer, schedule = tl.make_optimizer(optim, steps)
    if ema_decay > 0:
        optimizer = optax.chain(optimizer, ema_tracker(ema_decay))
    mesh = tl.data_mesh(list(devices))
    train_step = tl.make_train_step(dp.loss, optimizer, schedule, mesh, seed)
    eval_step = tl.make_eval_step(dp.loss, mesh)
    sample = jax.jit(jax.vmap(dp.act, in_axes=(None, 0, 0)))
    return Programs(dp, params, optimizer, mesh, train_step, eval_step, sample)


def exported_params(params: Any, opt_state: Any, ema_decay: float) -> Any:
    """The parameters to export (and to evaluate): the weight average (in the optimiser state)
    or the trained ones."""
    return opt_state[-1].ema if ema_decay > 0 else params


def validation_note(log: tl.MetricsLog) -> str:
    """The newest closed-loop validation for the trainer's summary line ("" without one)."""
    v = last_record(log, "val_failure")
    return (f", closed-loop validation {v['val_success_5cm']:.0%} at 5 cm "
            f"(val_failure {v['val_failure']:.3f})" if v else "")  # fmt: skip


def make_evaluator(prog: Programs, ds: Dataset, table: np.ndarray, cfg: DPTrainConfig,
                   pusher: np.ndarray | None = None):  # fmt: skip
    """``evaluate(params)``: held-out loss on fixed batches and noise, and the error of one
    sampled executed chunk per window of the first batch against the recorded one."""
    rng = np.random.default_rng([cfg.train.seed, 1])
    n = cfg.model.net
    batch = cfg.train.batch_size // jax.process_count()
    raw = [sample_padded_windows(ds, table, rng, batch, n.obs_horizon, n.pred_horizon, pusher)
           for _ in range(cfg.train.eval_batches)]  # fmt: skip
    batches = [tl.shard_batch(b, prog.mesh) for b in raw]
    keys = [jax.random.key(cfg.train.seed + 1 + i) for i in range(len(batches))]
    frames, actions = raw[0]["frames"], raw[0]["actions"]  # [B, T_o, ...], [B, T_p, A]
    states = eval_observations(raw[0], n.action_dim)
    s = n.obs_horizon - 1
    want = actions[:, s : s + n.action_horizon]  # [B, T_a, A]
    sample_keys = jax.random.split(jax.random.key(cfg.train.seed + 2), len(frames))

    def evaluate(params):
        losses = [prog.eval_step(params, b, k) for b, k in zip(batches, keys, strict=True)]
        chunks = np.asarray(prog.sample(params, states, sample_keys))  # [B, T_a, A]
        return {
            "held_out_loss": float(np.mean(jax.device_get(losses))),
            "held_out_action_err_m_per_s": float(np.linalg.norm(chunks - want, axis=-1).mean()),
        }

    return evaluate


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    return parse_train_args(
        argv, "python train/diffusion_policy.py", __doc__, data="demonstration dataset directory"
    )


def main(argv: list[str] | None = None) -> int:
    """Runs training; returns 0. Raises ConfigError / DatasetError / CheckpointError."""
    start_time = time.monotonic()
    args = parse_args(argv)
    cfg = load_train_config(args, DPTrainConfig)
    out = Path(args.out)
    checkpointer, resume = open_checkpoints(out, cfg.train.keep_checkpoints, args.resume)

    ds = load_dataset(args.data, verify=args.verify or cfg.data.verify)
    check_dataset(ds, cfg)
    out.mkdir(parents=True, exist_ok=True)
    train_eps, held_out_eps = record_split(out, ds, cfg, resume)
    train_table = window_table(ds, train_eps, cfg, "training")
    c, n = cfg.train, cfg.model.net
    pusher = training_pusher(ds, n.pusher_obs)
    check_batch_size(c.batch_size)
    prog = build(cfg.model, cfg.optim, cfg.ema_decay, schedule_steps(cfg), c.seed,
                 tuple(jax.local_devices()))  # fmt: skip
    state, log = start_state(out, cfg, prog.params, prog.optimizer, prog.mesh, checkpointer,
                             resume)  # fmt: skip

    evaluate = None
    if held_out_eps.size:
        evaluate = make_evaluator(prog, ds, window_table(ds, held_out_eps, cfg, "held-out"), cfg,
                                  pusher)  # fmt: skip
    evaluate = with_validation(evaluate, as_policy(prog.dp, None, cfg.data.resolution), cfg.val)
    info = {"diffusion_policy": config_lib.to_dict(cfg.model), "resolution": cfg.data.resolution,
            "ema": cfg.ema_decay > 0, "run": portable_path(out)}  # fmt: skip
    best = best_tracker(out, cfg, info, evaluate, state, resume)
    local_batch = c.batch_size // jax.process_count()
    print(f"diffusion policy: {ds.num_episodes} episodes ({len(train_eps)} trained on), "
          f"{len(train_table)} training windows, {jax.device_count()} device(s)", flush=True)

    def next_batch(rng):
        batch = sample_padded_windows(ds, train_table, rng, local_batch, n.obs_horizon,
                                      n.pred_horizon, pusher)  # fmt: skip
        return tl.shard_batch(batch, prog.mesh)

    state, reason = tl.fit(
        c, state, prog.train_step, next_batch, checkpointer, log,
        run_config=config_lib.to_dict(cfg), evaluate=evaluate, start_time=start_time,
        desc="diffusion policy", best=best,
        eval_params=lambda params, opt_state: exported_params(params, opt_state, cfg.ema_decay),
    )  # fmt: skip
    checkpointer.close()
    exported = exported_params(state.params, state.opt_state, cfg.ema_decay)
    last = last_record(log)
    held = (f", held-out loss {last['held_out_loss']:.4f}, action error "
            f"{last['held_out_action_err_m_per_s']:.4f} m/s" if last else "")  # fmt: skip
    held += validation_note(log)
    held += export_params(out, exported, info, state.step, best)
    print(f"diffusion policy: {reason} at step {state.step}/{c.steps}{held}; run dir {out}")
    return 0


if __name__ == "__main__":
    cli(main)
