"""A reusable data-parallel training loop: optimiser, device mesh, jitted step, metrics, resume.

Every ``train/`` entry point (world model, action prior, pose tracker, …) is the same loop
around a different ``loss_fn(params, batch, key) -> scalar``::

    optimizer, schedule = make_optimizer(cfg.optim, cfg.train.steps)
    mesh = data_mesh()                                    # 1-D over all local devices
    state = init_state(params, optimizer, mesh, seed=cfg.train.seed)
    train_step = make_train_step(loss_fn, optimizer, schedule, mesh, seed=cfg.train.seed)
    state, reason = fit(cfg.train, state, train_step, next_batch, checkpointer, ...)

Data parallelism: parameters and optimiser state are replicated over a 1-D mesh of every
local device (axis ``"batch"``); each batch is split along its leading axis. XLA inserts the
gradient all-reduce, so the same code runs on one CPU, several virtual CPU devices or all the
GPUs of a host (and, with ``jax.distributed`` and per-process batches, several hosts).

Reproducibility: the loss noise of step ``s`` comes from ``fold_in(key(seed), s)`` and the
batches from a numpy generator saved in every checkpoint, so a resumed run is bit-identical to
an uninterrupted one on the same device setup.

Preemption: SIGTERM (what ``timeout``, a batch scheduler or a pipeline sends) during the
steps of :func:`fit` saves a checkpoint of the step reached and exits with status 143
(:class:`Terminated`), so the same command resumes from there rather than from the last
periodic checkpoint.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import jax
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from tqdm import tqdm

from wpjax.checkpoint import Checkpointer, TrainState
from wpjax.fileio import atomic_path
from wpjax.parallel import BATCH_AXIS, data_mesh  # noqa: F401  (re-exported)
from wpjax.world_model import WorldModelConfig

LossFn = Callable[[Any, dict[str, jax.Array], jax.Array], jax.Array]


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    """AdamW with gradient clipping and a linear warm-up (DIAMOND's numbers by default).

    Attributes:
        lr: peak learning rate.
        weight_decay: decoupled weight decay, applied to kernels (ndim ≥ 2) only, not to biases
            or norm parameters.
        b1: Adam β1.
        b2: Adam β2.
        eps: Adam ε.
        warmup_steps: linear warm-up from 0 to ``lr``.
        schedule: after warm-up, ``"constant"`` (DIAMOND) or ``"cosine"`` (decay to
            ``final_lr_fraction · lr`` at the last step).
        final_lr_fraction: end of the cosine decay, as a fraction of ``lr``.
        grad_clip: clip the global gradient norm to this (0 disables).
    """

    lr: float = 1e-4
    weight_decay: float = 1e-2
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8
    warmup_steps: int = 100
    schedule: str = "constant"
    final_lr_fraction: float = 0.0
    grad_clip: float = 1.0

    def __post_init__(self) -> None:
        if self.schedule not in ("constant", "cosine"):
            raise ValueError(f"schedule must be 'constant' or 'cosine', got {self.schedule!r}")
        if self.lr <= 0 or self.warmup_steps < 0 or self.grad_clip < 0:
            raise ValueError("lr must be > 0, warmup_steps and grad_clip >= 0")


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    """How long to train and how often to log, evaluate, sample and checkpoint.

    Attributes:
        steps: total optimiser updates.
        batch_size: global batch (split over all devices; must be divisible by their number).
        seed: seed of the parameters, the loss noise and the batch sampler.
        log_every: write a ``metrics.jsonl`` record every this many steps.
        eval_every: held-out loss every this many steps (0: only at the end).
        eval_batches: batches averaged for the held-out loss.
        sample_every: save sample images every this many steps (0: only at the end).
        checkpoint_every: checkpoint every this many steps (one is always saved at the end).
        keep_checkpoints: how many of the newest checkpoints to keep.
        max_minutes: wall-clock budget of the run (from the start of the script); training
            stops cleanly, evaluates and checkpoints once it is spent. None: no limit.
        progress: show the progress bar (on stderr).
        keep_best: an evaluation metric (lower is better, e.g. ``"held_out_loss"``): the
            parameters at the evaluation where it was lowest are kept (:class:`BestParams`) and
            exported instead of the last ones, by the trainers that support it; "": the last.
    """

    steps: int = 1000
    batch_size: int = 32
    seed: int = 0
    log_every: int = 50
    eval_every: int = 1000
    eval_batches: int = 4
    sample_every: int = 2000
    checkpoint_every: int = 2000
    keep_checkpoints: int = 3
    max_minutes: float | None = None
    progress: bool = True
    keep_best: str = ""

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "log_every", "eval_batches", "keep_checkpoints"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("eval_every", "sample_every", "checkpoint_every"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")


def make_optimizer(
    config: OptimConfig, steps: int
) -> tuple[optax.GradientTransformation, optax.Schedule]:
    """``(optimizer, schedule)``: clip → AdamW with the warm-up + constant/cosine schedule.

    ``steps`` (the run's total) is used by the cosine schedule only.
    """
    warmup = config.warmup_steps
    if config.schedule == "cosine":
        schedule = optax.warmup_cosine_decay_schedule(
            0.0, config.lr, warmup, max(steps, warmup + 1), config.lr * config.final_lr_fraction
        )
    else:
        ramp = optax.linear_schedule(0.0, config.lr, max(warmup, 1))
        schedule = optax.join_schedules([ramp, optax.constant_schedule(config.lr)], [warmup])

    def decay_mask(params):  # kernels only, as in DIAMOND (no decay of biases and norms)
        return jax.tree.map(lambda p: p.ndim >= 2, params)

    adamw = optax.adamw(
        schedule, config.b1, config.b2, config.eps, weight_decay=config.weight_decay,
        mask=decay_mask,
    )  # fmt: skip
    if config.grad_clip > 0:
        return optax.chain(optax.clip_by_global_norm(config.grad_clip), adamw), schedule
    return adamw, schedule


def replicate(tree: Any, mesh: Mesh) -> Any:
    """Puts every array of ``tree`` on all devices of ``mesh``."""
    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec()))


def shard_batch(batch: dict[str, np.ndarray], mesh: Mesh) -> dict[str, jax.Array]:
    """Splits each ``[B, ...]`` array of this process's batch along B over ``mesh``."""
    sharding = NamedSharding(mesh, PartitionSpec(BATCH_AXIS))
    n = mesh.devices.size
    for name, x in batch.items():
        if x.shape[0] % n:
            raise ValueError(
                f"batch[{name!r}] has {x.shape[0]} examples, not divisible by {n} devices; "
                "choose train.batch_size as a multiple of the device count"
            )
    return {k: jax.make_array_from_process_local_data(sharding, v) for k, v in batch.items()}


def init_state(params: Any, optimizer: optax.GradientTransformation, mesh: Mesh, seed: int):
    """A fresh :class:`TrainState` at step 0, replicated over ``mesh``; batches from ``seed``."""
    params = replicate(params, mesh)
    opt_state = replicate(optimizer.init(params), mesh)
    rng = np.random.default_rng([seed, jax.process_index()])
    return TrainState(step=0, params=params, opt_state=opt_state, rng=rng)


def make_train_step(
    loss_fn: LossFn,
    optimizer: optax.GradientTransformation,
    schedule: optax.Schedule,
    mesh: Mesh,
    seed: int,
) -> Callable[[Any, Any, dict[str, jax.Array], jax.Array], tuple[Any, Any, dict]]:
    """The jitted, data-parallel update ``(params, opt_state, batch, step) -> (params,
    opt_state, metrics)``; metrics are ``loss``, ``grad_norm`` (before clipping) and ``lr``.

    ``params`` and ``opt_state`` are donated; ``step`` is an int32 scalar array.
    """
    repl = NamedSharding(mesh, PartitionSpec())
    data = NamedSharding(mesh, PartitionSpec(BATCH_AXIS))

    def step_fn(params, opt_state, batch, step):
        key = jax.random.fold_in(jax.random.key(seed), step)
        loss, grads = jax.value_and_grad(loss_fn)(params, batch, key)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
        metrics = {"loss": loss, "grad_norm": optax.tree.norm(grads), "lr": schedule(step)}
        return params, opt_state, metrics

    return jax.jit(
        step_fn,
        in_shardings=(repl, repl, data, repl),
        out_shardings=(repl, repl, repl),
        donate_argnums=(0, 1),
    )


def make_eval_step(loss_fn: LossFn, mesh: Mesh) -> Callable[[Any, dict, jax.Array], jax.Array]:
    """The jitted, data-parallel ``(params, batch, key) -> loss``."""
    repl = NamedSharding(mesh, PartitionSpec())
    data = NamedSharding(mesh, PartitionSpec(BATCH_AXIS))
    return jax.jit(loss_fn, in_shardings=(repl, data, repl), out_shardings=repl)


class MetricsLog:
    """Appends JSON records (one a line) to ``path``.

    Args:
        path: the ``metrics.jsonl`` file.
        resume_step: when resuming from a checkpoint at this step, records of later steps (from
            the interrupted run, after its last checkpoint) are dropped; None starts afresh.
    """

    def __init__(self, path: str | os.PathLike, resume_step: int | None = None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        kept = []
        if resume_step is not None and self.path.is_file():
            for line in self.path.read_text().splitlines():
                if line.strip() and json.loads(line).get("step", 0) <= resume_step:
                    kept.append(line)
        with atomic_path(self.path) as tmp:
            tmp.write_text("".join(line + "\n" for line in kept))

    def write(self, record: dict[str, Any]) -> None:
        """Appends one record (floats rounded to 6 significant digits)."""
        clean = {k: float(f"{v:.6g}") if isinstance(v, float) else v for k, v in record.items()}
        with open(self.path, "a") as f:
            f.write(json.dumps(clean) + "\n")

    def read(self) -> list[dict[str, Any]]:
        """All records so far."""
        return [json.loads(x) for x in self.path.read_text().splitlines() if x.strip()]


class BestParams:
    """The parameters at the evaluation with the lowest ``metric``, kept on disk as an inference
    checkpoint (:func:`wpjax.checkpoint.save_params`) at ``path`` whose ``config.json`` holds
    ``info`` plus ``"best": {"metric", "value", "step"}``.

    Args:
        path: the checkpoint directory (rewritten at each improvement).
        metric: the evaluation record's key to minimise.
        info: the rest of the checkpoint's ``config.json``.
        resume_step: when resuming from a checkpoint at this step, a kept copy from a later step
            (of the interrupted run, whose records were dropped) is discarded; None starts
            afresh (an existing copy is replaced at the first evaluation).
        select: maps the trained parameters to those kept (e.g. an encoder without its
            training-only decoder); None keeps them all.
    """

    def __init__(self, path: str | os.PathLike, metric: str, info: dict[str, Any],
                 resume_step: int | None = None,
                 select: Callable[[Any], Any] | None = None):  # fmt: skip
        from wpjax.checkpoint import read_params_config

        self.path, self.metric, self.info = Path(path), metric, dict(info)
        self.select = select or (lambda p: p)
        self.value, self.step = math.inf, None
        if resume_step is not None and (self.path / "config.json").is_file():
            best = read_params_config(self.path).get("best", {})
            if best.get("metric") == metric and best.get("step", math.inf) <= resume_step:
                self.value, self.step = float(best["value"]), int(best["step"])

    def update(self, params: Any, step: int, record: dict[str, Any]) -> bool:
        """Keeps ``params`` if ``record[metric]`` is finite and below the best so far; returns
        whether it did. Raises KeyError when the record lacks the metric."""
        from wpjax.checkpoint import save_params

        if self.metric not in record:
            raise KeyError(f"keep_best={self.metric!r} is not among the evaluation's metrics "
                           f"{sorted(record)}")  # fmt: skip
        value = float(record[self.metric])
        if not (math.isfinite(value) and value < self.value):
            return False
        best = {"metric": self.metric, "value": value, "step": int(step)}
        save_params(self.path, jax.device_get(self.select(params)),
                    {**self.info, "best": best}, overwrite=True)  # fmt: skip
        self.value, self.step = value, int(step)
        return True


class Terminated(SystemExit):
    """SIGTERM stopped :func:`fit`: it saved a checkpoint of ``step``, and the process exits
    with status 143 (as a shell reports SIGTERM); the same command resumes the run."""

    def __init__(self, step: int):
        super().__init__(143)
        self.step = step


@contextlib.contextmanager
def _sigterm_caught() -> Iterator[list[int]]:
    """Within the block, a SIGTERM is recorded in the list it yields instead of ending the
    process: in the main thread, where SIGTERM has its default action (elsewhere, or under
    another handler, nothing changes and the list stays empty)."""
    received: list[int] = []
    catch = (threading.current_thread() is threading.main_thread()
             and signal.getsignal(signal.SIGTERM) is signal.SIG_DFL)  # fmt: skip
    if catch:
        signal.signal(signal.SIGTERM, lambda signum, frame: received.append(signum))
    try:
        yield received
    finally:
        if catch:
            signal.signal(signal.SIGTERM, signal.SIG_DFL)


def fit(
    config: LoopConfig,
    state: TrainState,
    train_step: Callable,
    next_batch: Callable[[np.random.Generator], dict[str, jax.Array]],
    checkpointer: Checkpointer,
    log: MetricsLog,
    run_config: dict[str, Any] | None = None,
    evaluate: Callable[[Any], dict[str, float]] | None = None,
    sample: Callable[[Any, int], None] | None = None,
    start_time: float | None = None,
    desc: str = "train",
    best: BestParams | None = None,
    eval_params: Callable[[Any, Any], Any] | None = None,
) -> tuple[TrainState, str]:
    """Trains from ``state`` to ``config.steps`` (or until ``config.max_minutes``).

    Args:
        config: the loop settings.
        state: where to start (fresh or restored).
        train_step: from :func:`make_train_step`.
        next_batch: draws the next (sharded) training batch from the generator it is given.
        checkpointer: where checkpoints go (every ``checkpoint_every`` steps and at the end).
        log: the metrics log.
        run_config: JSON dict saved with every checkpoint.
        evaluate: ``evaluate(params) -> {"held_out_loss": ...}``, run every ``eval_every``
            steps and at the end; its entries join that step's metrics record.
        sample: ``sample(params, step)`` writes sample images, every ``sample_every`` steps and
            at the end.
        start_time: ``time.monotonic()`` at the start of the run (for ``max_minutes``).
        desc: progress-bar label.
        best: offered the parameters after every evaluation (``config.keep_best``).
        eval_params: ``eval_params(params, opt_state)``: the parameters ``evaluate`` and
            ``best`` see (e.g. a weight average kept in the optimiser state); default: the
            trained ones.

    Returns:
        ``(state, reason)`` with reason ``"done"`` or ``"time_limit"``.

    Raises:
        Terminated: SIGTERM during the steps (in the main thread, where SIGTERM had its
            default action): the step running ends, a checkpoint of it is saved, and the
            process exits with status 143. The default action is back for the final
            evaluation, samples and checkpoint.
    """
    if config.keep_best and best is None:
        raise ValueError(f"train.keep_best={config.keep_best!r}: this trainer does not export "
                         "the best evaluation's parameters (train/prior.py, "
                         "diffusion_policy.py and act.py do); unset it")
    start_time = time.monotonic() if start_time is None else start_time
    budget = math.inf if config.max_minutes is None else 60.0 * config.max_minutes
    params, opt_state, rng, step = state.params, state.opt_state, state.rng, state.step
    bar = tqdm(total=config.steps, initial=step, desc=desc, unit="step", file=sys.stderr,
               disable=not config.progress, dynamic_ncols=True, mininterval=0.5)  # fmt: skip
    reason, last_time, last_step, last_eval, last_sample = "done", time.monotonic(), step, -1, -1

    def due(every: int) -> bool:
        return every > 0 and step % every == 0

    with _sigterm_caught() as received:
        while step < config.steps:
            if received:
                bar.close()
                checkpointer.save(TrainState(step=step, params=params, opt_state=opt_state,
                                             rng=rng), run_config)  # fmt: skip
                print(f"{desc}: SIGTERM at step {step}: checkpoint saved in "
                      f"{checkpointer.directory}; the same command resumes the run",
                      file=sys.stderr, flush=True)  # fmt: skip
                raise Terminated(step)
            if time.monotonic() - start_time >= budget:
                reason = "time_limit"
                break
            batch = next_batch(rng)
            params, opt_state, metrics = train_step(params, opt_state, batch, np.int32(step))
            step += 1
            record: dict[str, Any] = {}
            if step % config.log_every == 0 or step == config.steps:
                metrics = {k: float(v) for k, v in jax.device_get(metrics).items()}
                now = time.monotonic()
                record.update(metrics)
                record["steps_per_s"] = (step - last_step) / max(now - last_time, 1e-9)
                record["elapsed_s"] = now - start_time
                last_time, last_step = now, step
                bar.set_postfix(loss=f"{metrics['loss']:.4f}", refresh=False)
                if not math.isfinite(metrics["loss"]):
                    bar.close()
                    raise FloatingPointError(f"{desc}: loss is {metrics['loss']} at step {step}")
            paused = time.monotonic()  # evaluation, samples and checkpoints don't count in the rate
            if evaluate is not None and due(config.eval_every):
                shown = params if eval_params is None else eval_params(params, opt_state)
                evaluation = evaluate(shown)
                record.update(evaluation)
                if best is not None:
                    best.update(shown, step, evaluation)
                last_eval = step
            if sample is not None and due(config.sample_every):
                sample(params, step)
                last_sample = step
            if record:
                log.write({"step": step, **record})
            if due(config.checkpoint_every):
                state = TrainState(step=step, params=params, opt_state=opt_state, rng=rng)
                checkpointer.save(state, run_config)
            last_time += time.monotonic() - paused
            bar.update(1)
    bar.close()
    if evaluate is not None and last_eval != step:
        shown = params if eval_params is None else eval_params(params, opt_state)
        evaluation = evaluate(shown)
        if best is not None:
            best.update(shown, step, evaluation)
        log.write({"step": step, **evaluation, "elapsed_s": time.monotonic() - start_time})
    if sample is not None and last_sample != step:
        sample(params, step)
    state = TrainState(step=step, params=params, opt_state=opt_state, rng=rng)
    checkpointer.save(state, run_config)
    return state, reason


# Run configs of the entry points in train/ (the schema the files in configs/ fill in).


@dataclasses.dataclass(frozen=True)
class WindowDataConfig:
    """How a run reads its play dataset: frame size, held-out split and window lengths.

    Attributes:
        resolution: frame height and width the model is built for (checked against the data).
        held_out_fraction: fraction of whole episodes never trained on (held-out loss and
            sample rollouts come from them).
        split_seed: seed of the train / held-out episode split.
        self_fed_steps: extra self-fed prediction steps per training window (DIAMOND: 1), so
            windows hold ``h + 1 + self_fed_steps`` frames.
        sample_steps: length of the sample rollouts saved as images.
        verify: check the dataset's checksums when opening it (reads every byte once).
    """

    resolution: int = 64
    held_out_fraction: float = 0.1
    split_seed: int = 0
    self_fed_steps: int = 1
    sample_steps: int = 16
    verify: bool = False


@dataclasses.dataclass(frozen=True)
class WorldModelTrainConfig:
    """Everything ``train/world_model.py`` needs besides the dataset and output paths.

    ``teacher``: empty for ordinary training (the denoising loss); else a world-model
    checkpoint (``params`` directory, relative to the working directory) whose sampler is
    distilled into ``model``'s (:meth:`wpjax.world_model.WorldModel.distill_loss`): the model
    starts from the teacher's parameters and learns to produce, with its own sampler (e.g.
    ``model.edm.num_steps=1``), the teacher's frame from the same noise and history.
    """

    model: WorldModelConfig = WorldModelConfig()
    data: WindowDataConfig = WindowDataConfig()
    optim: OptimConfig = OptimConfig()
    train: LoopConfig = LoopConfig()
    teacher: str = ""
