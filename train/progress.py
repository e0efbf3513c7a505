r"""Train the progress reward (an energy f(s | s_start, s_goal)) on video chunks of a dataset.

    python train/progress.py --config configs/progress_push_t.py \
        --data data/push_t_play --out runs/progress_push_t [key=value ...]

Overrides such as ``train.steps=2000`` or ``data.chunk=36`` change any field of the config
(:class:`wpjax.rewards.progress.ProgressTrainConfig`). Whole episodes are split into train and
held-out sets (held-out episodes are never trained on). A training example is a chunk of
``data.chunk`` consecutive frames inside one episode (71 steps = 12.8 s at dt 0.18 s), or with
``data.min_chunk`` set, of a length drawn uniformly from ``[data.min_chunk, data.chunk]``; its first
frame is the start, its last the goal, and the Bradley–Terry loss prefers the later of every pair
of ``model.queries`` frames drawn from it (:mod:`wpjax.rewards.progress`). On play data (until
goal-directed demonstrations exist) that is progress along each chunk's own path.

With ``model.turns=K`` (push-T datasets with ``qpos``) every training chunk also brings K frames
of its goal with the T turned about its centre of mass by yaw offsets δ (the first 0, the others
uniform in [−π, π)), rendered from the goal frame's recorded state with the pusher placed as
:func:`wpjax.agent.tasks.goal_image` places it, and the loss ranks them by ``|δ|``
(:func:`wpjax.agent.tasks.turned_goal_images`). With ``model.turn_at=any`` the turned frame is
drawn uniformly from the chunk instead, its T given the goal frame's yaw before it is turned.
The run directory ``--out`` receives::

    config.json        the resolved config
    split.json         the dataset and its train / held-out episodes
    metrics.jsonl      step, loss, grad_norm, lr, steps_per_s, elapsed_s, and at every
                       evaluation held_out_loss (fixed chunks and query draws) and
                       held_out_spearman (mean over one batch of held-out chunks of the rank
                       correlation of f with time over every frame of the chunk, 0 where f
                       is constant); with model.turns also held_out_turn_spearman
                       (the same correlation of f with −|δ| over 13 turned goals, δ evenly
                       spaced in [−π, π), of each of those chunks)
    checkpoints/<N>/   Orbax training checkpoints (the newest few)
    params/            inference-only parameters + config.json (wpjax.rewards.progress.load)

If ``--out`` already holds a checkpoint the run resumes from it (bit-identically on the same
devices); ``--resume`` insists on one. ``train.max_minutes`` stops cleanly within a budget.
"""

from __future__ import annotations

import argparse
import dataclasses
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

from wpjax import config as config_lib
from wpjax import train_loop as tl
from wpjax.runs import (
    check_batch_size,
    cli,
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
from wpjax.data import (
    Dataset,
    DatasetError,
    load_dataset,
    sample_variable_windows,
    sample_windows,
    train_test_split_episodes,
    window_table,
)
from wpjax.rewards import progress as progress_lib
from wpjax.rewards.latent import spearman
from wpjax.rewards.progress import (
    OBJECTIVE_FIELDS,
    ProgressConfig,
    ProgressReward,
    ProgressTrainConfig,
)

FIELDS = ("frames",)
EVAL_TURNS = 13
"""Turned goals per held-out chunk in the ``held_out_turn_spearman`` evaluation."""


def check_dataset(ds: Dataset, cfg: ProgressTrainConfig) -> None:
    """Raises DatasetError if the frames do not fit the model of ``cfg``."""
    _, h, w, c = ds["frames"].shape
    res = cfg.data.resolution
    if (h, w) != (res, res):
        raise DatasetError(
            f"{ds.path}: frames are {h}x{w} pixels but the config expects data.resolution={res}; "
            f"use a dataset generated with --resolution {res} or override data.resolution"
        )
    if c != cfg.model.frame_channels:
        raise DatasetError(f"{ds.path}: frames have {c} channels but the config expects "
                           f"model.frame_channels={cfg.model.frame_channels}")  # fmt: skip
    if res < 2 ** len(cfg.model.encoder_channels):
        raise config_lib.ConfigError(
            f"data.resolution={res} is too small for {len(cfg.model.encoder_channels)} stride-2 "
            f"encoder levels (model.encoder_channels={list(cfg.model.encoder_channels)})"
        )


def make_turner(ds: Dataset, cfg: ProgressTrainConfig):
    """``None`` without ``model.turns``, else :func:`wpjax.agent.tasks.dataset_turner`'s
    ``turn(qpos [B, nq], offsets [B, K], yaw_from=None) -> uint8 [B, K, H, W, C]``.

    Raises:
        DatasetError: the dataset lacks ``qpos`` or its scene is not push-T.
    """
    if not cfg.model.turns:
        return None
    from wpjax.agent.tasks import dataset_turner

    return dataset_turner(ds, f"model.turns={cfg.model.turns}")


def initial_params(cfg: ProgressTrainConfig, like: Any) -> Any:
    """The parameters of the checkpoint ``cfg.init``, checked against ``cfg.model``.

    Raises:
        ConfigError: its model has other sizes (fields outside ``OBJECTIVE_FIELDS``).
        CheckpointError: it cannot be read.
    """
    reward, params, _ = progress_lib.load(cfg.init)
    sizes = {f.name for f in dataclasses.fields(ProgressConfig)} - set(OBJECTIVE_FIELDS)
    differ = sorted(f for f in sizes if getattr(reward.config, f) != getattr(cfg.model, f))
    if differ:
        raise config_lib.ConfigError(
            f"init={cfg.init}: its model differs from this config's in "
            + ", ".join(f"{f} ({getattr(reward.config, f)} vs {getattr(cfg.model, f)})"
                        for f in differ)  # fmt: skip
        )
    if jax.tree.structure(params) != jax.tree.structure(like):
        raise config_lib.ConfigError(f"init={cfg.init}: its parameters do not fit this model")
    return params


def goal_qpos(batch: dict, length: int) -> np.ndarray:
    """``qpos [B, nq]`` of each chunk's goal frame (its last, or frame ``length - 1``)."""
    q = batch["qpos"]
    last = batch["length"] - 1 if "length" in batch else np.full(q.shape[0], length - 1)
    return q[np.arange(q.shape[0]), last]


class Programs(NamedTuple):
    """The model and its jitted functions for one (model, optimiser, devices) setting."""

    reward: ProgressReward
    params: Any  # freshly initialised parameters (copy before use: train steps donate them)
    optimizer: Any
    mesh: Any
    train_step: Any
    eval_step: Any
    values: Any  # jit(vmap): chunks [B, L, H, W, C] -> f of every frame [B, L]


@functools.lru_cache(maxsize=2)
def build(model: ProgressConfig, optim: tl.OptimConfig, steps: int, seed: int, devices: tuple):
    """Creates the model and jits its functions (cached across ``main`` calls in one process)."""
    # Unsafe RBG for initialisation only: threefry's initialisers compile slowly on the CPU.
    reward, params = ProgressReward.create(model, jax.random.key(seed, impl="unsafe_rbg"))
    optimizer, schedule = tl.make_optimizer(optim, steps)
    mesh = tl.data_mesh(list(devices))
    train_step = tl.make_train_step(reward.loss, optimizer, schedule, mesh, seed)
    eval_step = tl.make_eval_step(reward.loss, mesh)
    values = jax.jit(jax.vmap(reward.chunk_values, in_axes=(None, 0)))
    return Programs(reward, params, optimizer, mesh, train_step, eval_step, values)


def make_evaluator(prog: Programs, ds: Dataset, starts, cfg: ProgressTrainConfig, turner=None):
    """``evaluate(params)``: held-out loss on fixed chunks and query draws (the chunk term
    alone, comparable with or without ``model.turns``), the mean Spearman correlation of f
    with time over every frame of the first batch's chunks, and with ``turner``
    (:func:`make_turner`'s) that of f with −|δ| over :data:`EVAL_TURNS` evenly spaced turns of
    each of their goals."""
    rng = np.random.default_rng([cfg.train.seed, 1])
    batch, length = cfg.train.batch_size // jax.process_count(), cfg.data.chunk
    fields = FIELDS + (("qpos",) if turner else ())
    host = [sample_windows(ds, starts, rng, batch, length, fields)
            for _ in range(cfg.train.eval_batches)]  # fmt: skip
    if turner:
        even = np.linspace(-np.pi, np.pi, EVAL_TURNS, endpoint=False)
        offsets = np.broadcast_to(even, (batch, EVAL_TURNS))
        turned = turner(goal_qpos(host[0], length), offsets)  # [B, K, H, W, C]
        chunks = host[0]["frames"]
        turn_values = jax.jit(jax.vmap(prog.reward.values, in_axes=(None, 0, 0, 0)))
    batches = [tl.shard_batch({k: v for k, v in b.items() if k != "qpos"}, prog.mesh)
               for b in host]  # fmt: skip
    keys = [jax.random.key(cfg.train.seed + 1 + i) for i in range(len(batches))]
    times = np.arange(length)

    def evaluate(params):
        losses = [prog.eval_step(params, b, k) for b, k in zip(batches, keys, strict=True)]
        v = np.asarray(prog.values(params, batches[0]["frames"]))  # [B, L]
        out = {
            "held_out_loss": float(np.mean(jax.device_get(losses))),
            "held_out_spearman": float(np.mean(np.nan_to_num([spearman(x, times) for x in v]))),
        }
        if turner:
            tv = np.asarray(turn_values(params, turned, chunks[:, 0], chunks[:, -1]))  # [B, K]
            out["held_out_turn_spearman"] = float(np.mean(np.nan_to_num(
                [spearman(x, -np.abs(even)) for x in tv])))  # fmt: skip
        return out

    return evaluate


def turn_batch(turner, batch: dict, length: int, turns: int, rng: np.random.Generator,
               turn_at: str = "goal") -> dict:  # fmt: skip
    """``{"turned" uint8 [B, K, H, W, C], "turn" [B, K]}`` for ``batch`` (which holds
    ``qpos``): each goal turned by 0 and ``K − 1`` offsets uniform in [−π, π); with
    ``turn_at="any"`` a frame drawn uniformly from each chunk instead, its T given the goal's
    yaw first (``ProgressConfig.turn_at``)."""
    from wpjax.agent.tasks import random_turns

    b = batch["qpos"].shape[0]
    offsets = random_turns(rng, b, turns)
    goal = goal_qpos(batch, length)
    if turn_at == "goal":
        return {"turned": turner(goal, offsets), "turn": np.abs(offsets)}
    n = batch["length"] if "length" in batch else np.full(b, length)
    at = batch["qpos"][np.arange(b), rng.integers(0, n)]
    return {"turned": turner(at, offsets, yaw_from=goal), "turn": np.abs(offsets)}


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    return parse_train_args(
        argv, "python train/progress.py", __doc__, data="dataset directory (frames are read)"
    )


def main(argv: list[str] | None = None) -> int:
    """Runs training; returns 0. Raises ConfigError / DatasetError / CheckpointError."""
    start_time = time.monotonic()
    args = parse_args(argv)
    cfg = load_train_config(args, ProgressTrainConfig)
    out = Path(args.out)
    checkpointer, resume = open_checkpoints(out, cfg.train.keep_checkpoints, args.resume)

    ds = load_dataset(args.data, verify=args.verify or cfg.data.verify)
    check_dataset(ds, cfg)
    turner = make_turner(ds, cfg)  # before anything is written: it checks the dataset
    length = cfg.data.chunk
    # Checked before anything is written: chunks must fit inside the episodes of both sets
    # (record_split below draws the same split again and records it).
    train_eps, held_out_eps = train_test_split_episodes(
        ds.num_episodes, cfg.data.held_out_fraction, cfg.data.split_seed
    )
    train_starts = windows(ds, length, train_eps, "training (data.chunk)")
    held_starts = windows(ds, length, held_out_eps, "held-out (data.chunk)") if (
        held_out_eps.size) else None  # fmt: skip
    c = cfg.train
    check_batch_size(c.batch_size)
    prog = build(cfg.model, cfg.optim, schedule_steps(cfg), c.seed, tuple(jax.local_devices()))
    params = initial_params(cfg, prog.params) if cfg.init else prog.params
    out.mkdir(parents=True, exist_ok=True)
    record_split(out, ds, cfg, resume)
    state, log = start_state(out, cfg, params, prog.optimizer, prog.mesh, checkpointer,
                             resume)  # fmt: skip
    evaluate = make_evaluator(prog, ds, held_starts, cfg, turner) if (
        held_starts is not None) else None  # fmt: skip
    local_batch = c.batch_size // jax.process_count()
    table = window_table(ds.episode_lengths, cfg.data.min_chunk, length, train_eps) if (
        cfg.data.min_chunk) else None  # fmt: skip
    fields = FIELDS + (("qpos",) if turner else ())

    def next_batch(rng):
        if table is None:
            batch = sample_windows(ds, train_starts, rng, local_batch, length, fields)
        else:
            batch, lengths = sample_variable_windows(ds, table, rng, local_batch, fields)
            batch["length"] = lengths
        if turner:
            batch.update(turn_batch(turner, batch, length, cfg.model.turns, rng,
                                    cfg.model.turn_at))  # fmt: skip
            del batch["qpos"]
        return tl.shard_batch(batch, prog.mesh)

    state, reason = tl.fit(
        c, state, prog.train_step, next_batch, checkpointer, log,
        run_config=config_lib.to_dict(cfg), evaluate=evaluate, start_time=start_time,
        desc="progress",
    )  # fmt: skip
    checkpointer.close()
    dt = ds.metadata.get("dt")
    info = {"chunk": length, "min_chunk": cfg.data.min_chunk or length, "dt": dt,
            "chunk_s": None if dt is None else length * float(dt), "step": state.step,
            "run": portable_path(out)}  # fmt: skip
    progress_lib.save(out / "params", prog.reward, state.params, info)
    last = last_record(log)
    held = (f", held-out loss {last['held_out_loss']:.4f}, Spearman "
            f"{last['held_out_spearman']:.3f}") if last else ""  # fmt: skip
    print(f"progress: {reason} at step {state.step}/{c.steps}{held}; run dir {out}")
    return 0


if __name__ == "__main__":
    cli(main)
