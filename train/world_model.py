r"""Train the diffusion world model on a play dataset (config in, checkpoints out).

    python train/world_model.py --config configs/world_model_push_t.py \
        --data data/push_t_play --out runs/wm_push_t [key=value ...]

Overrides such as ``train.steps=2000`` or ``model.denoiser.dtype=float32`` change any field of
the config (:class:`wpjax.train_loop.WorldModelTrainConfig`). Whole episodes are split into
train and held-out sets (held-out episodes are never trained on); training windows hold
``h + 1 + self_fed_steps`` frames. The run directory ``--out`` receives::

    config.json        the resolved config
    split.json         the dataset and its train / held-out episodes
    metrics.jsonl      step, loss, grad_norm, lr, steps_per_s, elapsed_s, held_out_loss
    samples/step_<N>.png  held-out rollout: top row ground truth, bottom row generated
    checkpoints/<N>/   Orbax training checkpoints (the newest few)
    params/            inference-only parameters + config.json (wpjax.checkpoint.load_params)

If ``--out`` already holds a checkpoint the run resumes from it (bit-identically on the same
devices); ``--resume`` insists on one. ``train.max_minutes`` stops cleanly within a budget.
"""

from __future__ import annotations

import argparse
import functools
import time
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from PIL import Image

from wpjax import config as config_lib
from wpjax import train_loop as tl
from wpjax.checkpoint import CheckpointError, portable_path, save_params
from wpjax.data import (
    Dataset,
    DatasetError,
    load_dataset,
    sample_windows,
)
from wpjax.fileio import atomic_path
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
from wpjax.world_model import WorldModel, WorldModelConfig, init_state

FIELDS = ("frames", "actions")


def check_dataset(ds: Dataset, cfg: tl.WorldModelTrainConfig) -> None:
    """Raises DatasetError if the frames or actions do not fit the model of ``cfg``."""
    d = cfg.model.denoiser
    _, h, w, c = ds["frames"].shape
    res = cfg.data.resolution
    if (h, w) != (res, res):
        raise DatasetError(
            f"{ds.path}: frames are {h}x{w} pixels but the config expects data.resolution={res}; "
            f"use a dataset generated with --resolution {res} or override data.resolution"
        )
    if c != d.frame_channels:
        raise DatasetError(
            f"{ds.path}: frames have {c} channels but the config expects "
            f"model.denoiser.frame_channels={d.frame_channels}"
        )
    if ds["actions"].shape[1] != d.action_dim:
        raise DatasetError(
            f"{ds.path}: actions have {ds['actions'].shape[1]} dimensions but the config expects "
            f"model.denoiser.action_dim={d.action_dim}"
        )
    if res % 2 ** (len(d.levels) - 1):
        raise config_lib.ConfigError(
            f"data.resolution={res} must be divisible by 2^(levels - 1) = "
            f"{2 ** (len(d.levels) - 1)} for model.denoiser.levels={list(d.levels)}"
        )


def save_strip(path: Path, rows: list[np.ndarray]) -> None:
    """PNG of frame rows ``[T, H, W, C]`` (views stacked vertically), written atomically."""

    def tile(frames):  # [T, H, W, 3·V] -> [V·H, T·(W + 1), 3]
        t, h, w, c = frames.shape
        views = frames.reshape(t, h, w, c // 3, 3).transpose(0, 3, 1, 2, 4)  # [T, V, H, W, 3]
        views = views.reshape(t, -1, w, 3)
        gap = np.full((t, views.shape[1], 1, 3), 255, np.uint8)
        return (
            np.concatenate([views, gap], axis=2).transpose(1, 0, 2, 3).reshape(-1, t * (w + 1), 3)
        )

    tiles = [tile(np.asarray(r)) for r in rows]
    gap = np.full((2, tiles[0].shape[1], 3), 255, np.uint8)
    image = np.concatenate([x for t in tiles for x in (t, gap)][:-1])
    scale = max(1, 64 // rows[0].shape[1])
    image = image.repeat(scale, axis=0).repeat(scale, axis=1)
    with atomic_path(path) as tmp:
        Image.fromarray(image).save(tmp, format="PNG")


class Programs(NamedTuple):
    """The model and its jitted functions for one (model, optimiser, devices) setting."""

    wm: WorldModel
    params: Any  # freshly initialised parameters (copy before use: train steps donate them)
    optimizer: Any
    mesh: Any
    train_step: Any
    eval_step: Any
    rollout: Any


def distillation(wm: WorldModel, teacher_path: str, mesh: Any) -> tuple[Any, Any]:
    """``(loss_fn, params)`` to distil the checkpoint at ``teacher_path`` into ``wm``: the
    sampler-distillation loss with the teacher (replicated over ``mesh``) bound in, and the
    teacher's parameters as the student's start (``wm.check_teacher`` ensures the same
    network sizes)."""
    from wpjax import world_model as wm_lib

    try:
        teacher, t_params = wm_lib.load(Path(teacher_path))
    except CheckpointError as e:
        raise CheckpointError(f"teacher={teacher_path}: {e}") from e
    try:
        wm.check_teacher(teacher)
    except ValueError as e:
        raise config_lib.ConfigError(f"teacher={teacher_path}: {e}") from e
    t_params = tl.replicate(t_params, mesh)
    loss = functools.partial(wm.distill_loss, teacher=teacher, teacher_params=t_params)
    return loss, t_params


@functools.lru_cache(maxsize=2)
def build(
    model: WorldModelConfig, optim: tl.OptimConfig, steps: int, seed: int, devices: tuple,
    teacher: str = "",
) -> Programs:
    """Creates the model and jits its functions, cached so that repeated ``main`` calls in one
    process (a resume, a sweep, the tests) reuse the compiled programs. With a ``teacher``
    checkpoint the loss is the sampler-distillation loss and the parameters start as the
    teacher's."""
    # Unsafe RBG for initialisation only: threefry's initialisers compile slowly on the CPU.
    wm, params = WorldModel.create(model, jax.random.key(seed, impl="unsafe_rbg"))
    optimizer, schedule = tl.make_optimizer(optim, steps)
    mesh = tl.data_mesh(list(devices))
    loss = wm.loss
    if teacher:
        loss, params = distillation(wm, teacher, mesh)
    train_step = tl.make_train_step(loss, optimizer, schedule, mesh, seed)
    eval_step = tl.make_eval_step(loss, mesh)
    return Programs(wm, params, optimizer, mesh, train_step, eval_step, jax.jit(wm.rollout))


def make_sampler(prog: Programs, ds: Dataset, start: int, steps: int, out: Path, seed: int):
    """``sample(params, step)``: roll the model out ``steps`` steps from a held-out window."""
    h = prog.wm.history
    frames = np.asarray(ds["frames"][start : start + h + steps])  # [h + T, H, W, C]
    actions = np.asarray(ds["actions"][start : start + h + steps - 1])  # [h + T - 1, A]
    # state.actions[i] led to frames[i]; the first (before the window) is unused: zeros.
    state = init_state(frames[:h], np.concatenate([np.zeros_like(actions[:1]), actions[: h - 1]]))
    rollout, key = prog.rollout, jax.random.key(seed + 2)

    def sample(params, step):
        _, generated = rollout(params, state, jnp.asarray(actions[h - 1 :]), key)  # [T, H, W, C]
        model_row = np.concatenate([frames[:h], np.asarray(generated)])
        save_strip(out / "samples" / f"step_{step:07d}.png", [frames, model_row])

    return sample


def make_evaluator(prog: Programs, ds, starts, cfg: tl.WorldModelTrainConfig, window: int):
    """``evaluate(params) -> {"held_out_loss"}`` on fixed held-out batches and fixed noise."""
    rng = np.random.default_rng([cfg.train.seed, 1])
    batch = cfg.train.batch_size // jax.process_count()
    batches = [
        tl.shard_batch(sample_windows(ds, starts, rng, batch, window, FIELDS), prog.mesh)
        for _ in range(cfg.train.eval_batches)
    ]
    eval_step = prog.eval_step
    keys = [jax.random.key(cfg.train.seed + 1 + i) for i in range(len(batches))]

    def evaluate(params):
        losses = [eval_step(params, b, k) for b, k in zip(batches, keys, strict=True)]
        return {"held_out_loss": float(np.mean(jax.device_get(losses)))}

    return evaluate


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    return parse_train_args(
        argv, "python train/world_model.py", __doc__, data="play dataset directory"
    )


def main(argv: list[str] | None = None) -> int:
    """Runs training; returns 0. Raises ConfigError / DatasetError / CheckpointError."""
    start_time = time.monotonic()
    args = parse_args(argv)
    cfg = load_train_config(args, tl.WorldModelTrainConfig)
    out = Path(args.out)
    checkpointer, resume = open_checkpoints(out, cfg.train.keep_checkpoints, args.resume)

    ds = load_dataset(args.data, verify=args.verify or cfg.data.verify)
    check_dataset(ds, cfg)
    out.mkdir(parents=True, exist_ok=True)
    train_eps, held_out_eps = record_split(out, ds, cfg, resume)
    h = cfg.model.denoiser.history
    window = h + 1 + cfg.data.self_fed_steps
    train_starts = windows(ds, window, train_eps, "training (h + 1 + data.self_fed_steps)")
    c = cfg.train
    check_batch_size(c.batch_size)
    prog = build(cfg.model, cfg.optim, schedule_steps(cfg), c.seed, tuple(jax.local_devices()),
                 cfg.teacher)  # fmt: skip
    state, log = start_state(out, cfg, prog.params, prog.optimizer, prog.mesh, checkpointer,
                             resume)  # fmt: skip

    evaluate = sample = None
    if held_out_eps.size:
        starts = windows(ds, window, held_out_eps, "held-out")
        evaluate = make_evaluator(prog, ds, starts, cfg, window)
        long = windows(
            ds, h + cfg.data.sample_steps, held_out_eps, "held-out sample (h + data.sample_steps)"
        )
        sample = make_sampler(prog, ds, int(long[0]), cfg.data.sample_steps, out, c.seed)
    local_batch = c.batch_size // jax.process_count()

    def next_batch(rng):
        batch = sample_windows(ds, train_starts, rng, local_batch, window, FIELDS)
        return tl.shard_batch(batch, prog.mesh)

    state, reason = tl.fit(
        c, state, prog.train_step, next_batch, checkpointer, log,
        run_config=config_lib.to_dict(cfg), evaluate=evaluate, sample=sample,
        start_time=start_time, desc="world model",
    )  # fmt: skip
    checkpointer.close()
    info = {"model": config_lib.to_dict(cfg.model), "step": state.step, "run": portable_path(out)}
    if cfg.teacher:
        info["teacher"] = cfg.teacher
    save_params(out / "params", state.params, info, overwrite=True)
    last = last_record(log)
    held = f", held-out loss {last['held_out_loss']:.4f}" if last else ""
    what = "world model (distilled)" if cfg.teacher else "world model"
    print(f"{what}: {reason} at step {state.step}/{c.steps}{held}; run dir {out}")
    return 0


if __name__ == "__main__":
    cli(main)
