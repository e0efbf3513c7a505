r"""Train ACT on a demonstration dataset (config in, checkpoints out).

    python train/act.py --config configs/act_push_t.py --data data/push_t_demos \
        --out runs/act_push_t [key=value ...]

Overrides such as ``train.steps=2000`` or ``model.net.width=512`` change any field of the config
(:class:`wpjax.baselines.act.ACTTrainConfig`). Whole episodes are split into train and held-out
sets (held-out episodes are never trained on), as ``train/diffusion_policy.py`` does, and the
dataset is checked by the same code. A training window is the ``obs_horizon`` newest frames and
the ``chunk`` actions from the newest of them on; every step of an episode is a newest frame,
and windows are padded at the episode ends (the first frame and the last action repeat;
:func:`~wpjax.baselines.diffusion_policy.padded_window_index`). The run directory ``--out``
receives::

    config.json        the resolved config
    split.json         the dataset and its train / held-out episodes
    metrics.jsonl      step, loss (L1 + kl_weight · KL), grad_norm, lr, steps_per_s, elapsed_s,
                       and at every evaluation, on fixed held-out batches and noise:
                       held_out_loss, held_out_l1, held_out_kl (posterior z), and
                       held_out_action_err_m_per_s: the mean distance between the executed
                       part (exec_horizon actions) of the z = 0 chunk and the recorded actions
    checkpoints/<N>/   Orbax training checkpoints (the newest few)
    params/            inference-only parameters (the weight average when ema_decay > 0) +
                       config.json (wpjax.baselines.act.load / load_policy)

If ``--out`` already holds a checkpoint the run resumes from it (bit-identically on the same
devices); ``--resume`` insists on one. ``train.max_minutes`` stops cleanly within a budget.
Evaluate with ``eval/baselines_push_t.py --policy act=<out>`` (chunks of ``exec_horizon``) and
``--policy act_ensemble=<out>`` (temporal ensembling, re-queried every step).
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
import numpy as np
import optax

from train.diffusion_policy import (
    check_dataset,
    eval_observations,
    exported_params,
    training_pusher,
    validation_note,
)
from wpjax import config as config_lib
from wpjax import train_loop as tl
from wpjax.runs import (
    best_tracker,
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
from wpjax.baselines.act import ACT, ACTConfig, ACTTrainConfig, as_policy
from wpjax.baselines.diffusion_policy import (
    ema_tracker,
    padded_window_index,
    sample_padded_windows,
)
from wpjax.baselines.rollout import with_validation
from wpjax.checkpoint import portable_path
from wpjax.data import Dataset, load_dataset


def window_table(ds: Dataset, episodes: np.ndarray, cfg: ACTTrainConfig) -> np.ndarray:
    """Every window of ``episodes``: one per step as the newest frame (``[M, 3]``)."""
    n = cfg.model.net
    return padded_window_index(ds.episode_lengths, episodes, n.obs_horizon,
                               n.obs_horizon - 1 + n.chunk, n.chunk)  # fmt: skip


def sample_windows(ds: Any, table: np.ndarray, rng: np.random.Generator, batch: int,
                   cfg: ACTTrainConfig, pusher: np.ndarray | None = None
                   ) -> dict[str, np.ndarray]:  # fmt: skip
    """``{"frames": uint8 [B, T_o, H, W, C], "actions": [B, k, A]}`` drawn from ``table`` (and
    ``"pusher": [B, T_o, 2]`` from ``pusher``, the dataset's, when given)."""
    n = cfg.model.net
    out = sample_padded_windows(ds, table, rng, batch, n.obs_horizon, n.obs_horizon - 1 + n.chunk,
                                pusher)  # fmt: skip
    out["actions"] = out["actions"][:, n.obs_horizon - 1 :]
    return out


class Programs(NamedTuple):
    """The policy and its jitted functions for one (model, optimiser, devices) setting."""

    model: ACT
    params: Any  # freshly initialised parameters (copy before use: train steps donate them)
    optimizer: Any
    mesh: Any
    train_step: Any
    eval_terms: Any  # (params, batch, key) -> {"loss", "l1", "kl"}
    act: Any  # jit(vmap(model.act)) over observations


@functools.lru_cache(maxsize=2)
def build(model: ACTConfig, optim: tl.OptimConfig, ema_decay: float, steps: int, seed: int,
          devices: tuple) -> Programs:  # fmt: skip
    """Creates the policy and jits its functions (cached across ``main`` calls in one process)."""
    # Unsafe RBG for initialisation only: threefry's initialisers compile slowly on the CPU.
    act, params = ACT.create(model, jax.random.key(seed, impl="unsafe_rbg"))
    optimizer, schedule = tl.make_optimizer(optim, steps)
    if ema_decay > 0:
        optimizer = optax.chain(optimizer, ema_tracker(ema_decay))
    mesh = tl.data_mesh(list(devices))
    train_step = tl.make_train_step(act.loss, optimizer, schedule, mesh, seed)
    eval_terms = tl.make_eval_step(act.loss_terms, mesh)
    chunk = jax.jit(jax.vmap(act.act, in_axes=(None, 0, 0)))
    return Programs(act, params, optimizer, mesh, train_step, eval_terms, chunk)


def make_evaluator(prog: Programs, ds: Dataset, table: np.ndarray, cfg: ACTTrainConfig,
                   pusher: np.ndarray | None = None):  # fmt: skip
    """``evaluate(params)``: held-out loss terms on fixed batches and noise, and the error of
    the executed part of the ``z = 0`` chunk of every window of the first batch."""
    rng = np.random.default_rng([cfg.train.seed, 1])
    batch = cfg.train.batch_size // jax.process_count()
    raw = [sample_windows(ds, table, rng, batch, cfg, pusher)
           for _ in range(cfg.train.eval_batches)]  # fmt: skip
    batches = [tl.shard_batch(b, prog.mesh) for b in raw]
    keys = [jax.random.key(cfg.train.seed + 1 + i) for i in range(len(batches))]
    frames, e = raw[0]["frames"], cfg.model.exec_horizon
    obs = eval_observations(raw[0], cfg.model.net.action_dim)
    want = raw[0]["actions"][:, :e]  # [B, T_a, A]
    act_keys = jax.random.split(jax.random.key(cfg.train.seed + 2), len(frames))  # z = 0: unused

    def evaluate(params):
        terms = jax.device_get(
            [prog.eval_terms(params, b, k) for b, k in zip(batches, keys, strict=True)]
        )
        chunks = np.asarray(prog.act(params, obs, act_keys))[:, :e]  # [B, T_a, A]
        out = {f"held_out_{k}": float(np.mean([t[k] for t in terms])) for k in terms[0]}
        out["held_out_action_err_m_per_s"] = float(np.linalg.norm(chunks - want, axis=-1).mean())
        return out

    return evaluate


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    return parse_train_args(
        argv, "python train/act.py", __doc__, data="demonstration dataset directory"
    )


def main(argv: list[str] | None = None) -> int:
    """Runs training; returns 0. Raises ConfigError / DatasetError / CheckpointError."""
    start_time = time.monotonic()
    args = parse_args(argv)
    cfg = load_train_config(args, ACTTrainConfig)
    out = Path(args.out)
    checkpointer, resume = open_checkpoints(out, cfg.train.keep_checkpoints, args.resume)

    ds = load_dataset(args.data, verify=args.verify or cfg.data.verify)
    check_dataset(ds, cfg)
    out.mkdir(parents=True, exist_ok=True)
    train_eps, held_out_eps = record_split(out, ds, cfg, resume)
    train_table = window_table(ds, train_eps, cfg)
    pusher = training_pusher(ds, cfg.model.net.pusher_obs)
    c = cfg.train
    check_batch_size(c.batch_size)
    prog = build(cfg.model, cfg.optim, cfg.ema_decay, schedule_steps(cfg), c.seed,
                 tuple(jax.local_devices()))  # fmt: skip
    state, log = start_state(out, cfg, prog.params, prog.optimizer, prog.mesh, checkpointer,
                             resume)  # fmt: skip

    evaluate = None
    if held_out_eps.size:
        evaluate = make_evaluator(prog, ds, window_table(ds, held_out_eps, cfg), cfg, pusher)
    evaluate = with_validation(evaluate, as_policy(prog.model, None, cfg.data.resolution),
                               cfg.val)  # fmt: skip
    info = {"act": config_lib.to_dict(cfg.model), "resolution": cfg.data.resolution,
            "ema": cfg.ema_decay > 0, "run": portable_path(out)}  # fmt: skip
    best = best_tracker(out, cfg, info, evaluate, state, resume)
    local_batch = c.batch_size // jax.process_count()
    n_params = sum(x.size for x in jax.tree.leaves(prog.params))
    print(f"act: {ds.num_episodes} episodes ({len(train_eps)} trained on), {len(train_table)} "
          f"training windows, {n_params / 1e6:.1f}M parameters, {jax.device_count()} "
          f"device(s)", flush=True)  # fmt: skip

    def next_batch(rng):
        batch = sample_windows(ds, train_table, rng, local_batch, cfg, pusher)
        return tl.shard_batch(batch, prog.mesh)

    state, reason = tl.fit(
        c, state, prog.train_step, next_batch, checkpointer, log,
        run_config=config_lib.to_dict(cfg), evaluate=evaluate, start_time=start_time,
        desc="act", best=best,
        eval_params=lambda params, opt_state: exported_params(params, opt_state, cfg.ema_decay),
    )  # fmt: skip
    checkpointer.close()
    exported = exported_params(state.params, state.opt_state, cfg.ema_decay)
    last = last_record(log)
    held = (f", held-out loss {last['held_out_loss']:.4f} (L1 {last['held_out_l1']:.4f}, KL "
            f"{last['held_out_kl']:.4f}), action error "
            f"{last['held_out_action_err_m_per_s']:.4f} m/s" if last else "")  # fmt: skip
    held += validation_note(log)
    held += export_params(out, exported, info, state.step, best)
    print(f"act: {reason} at step {state.step}/{c.steps}{held}; run dir {out}")
    return 0


if __name__ == "__main__":
    cli(main)
