"""Run directories of the ``train/`` entry points: the recorded episode split and resume checks.

Every trainer writes ``config.json``, ``split.json`` (which episodes are held out) and
checkpoints into its ``--out`` directory and resumes from it; these are the shared pieces, and
so are the steps of a trainer's ``main`` that do not depend on the model: the command line,
the batch-size check, the initial (or restored) training state with its metrics log, the last
held-out record, and the error handling of the ``__main__`` block.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from collections.abc import Callable, Collection
from pathlib import Path
from typing import Any, NoReturn

import jax
import jax.numpy as jnp
import numpy as np

from wpjax import config as config_lib
from wpjax import train_loop as tl
from wpjax.checkpoint import Checkpointer, CheckpointError
from wpjax.data import Dataset, DatasetError, train_test_split_episodes, valid_window_starts
from wpjax.fileio import atomic_path
from wpjax.train_loop import LoopConfig

RESUMABLE = frozenset(
    {"data.verify", "data.sample_steps", "val.starts", "val.steps", "val.seed", "val.scene"}
    | {
        f"train.{f.name}"
        for f in dataclasses.fields(LoopConfig)
        if f.name not in ("batch_size", "seed")
    }
)
"""Config keys that may change when a run resumes (the loop's budgets and logging, not its batch
size or seed, data settings that do not change what is trained on, and the closed-loop
validation of the BC trainers); any other difference is an error."""


def write_json(path: Path, obj: dict) -> None:
    """Writes ``obj`` to ``path`` atomically (indented, trailing newline)."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2) + "\n")


def windows(ds: Dataset, length: int, episodes: np.ndarray, what: str) -> np.ndarray:
    """Start indices of every ``length``-step window inside ``episodes``; a clear error if none."""
    try:
        return valid_window_starts(ds.episode_lengths, length, episodes)
    except ValueError as e:
        raise DatasetError(f"{ds.path}: no {what} window of {length} steps ({e})") from e


def record_split(out: Path, ds: Dataset, cfg: Any, resume: bool) -> tuple[np.ndarray, np.ndarray]:
    """Splits the episodes of ``ds`` (deterministically), records the split, checks it on resume.

    Args:
        out: the run directory; ``out/split.json`` is written.
        ds: the dataset.
        cfg: a train config whose ``data`` has ``held_out_fraction`` and ``split_seed``.
        resume: whether the run resumes; then an existing ``split.json`` must match (all but the
            dataset's path, which may move).

    Returns:
        ``(train_episodes, held_out_episodes)`` index arrays.

    Raises:
        DatasetError: the run was trained on a different dataset or split.
    """
    train, held_out = train_test_split_episodes(
        ds.num_episodes, cfg.data.held_out_fraction, cfg.data.split_seed
    )
    split = {
        # relative to the run directory, so a checkout moved with its data/ and runs/ still
        # finds it (read back with read_split)
        "dataset": os.path.relpath(Path(ds.path).absolute(), Path(out).absolute()),
        "episode_lengths": ds.episode_lengths.tolist(),
        "held_out_fraction": cfg.data.held_out_fraction,
        "split_seed": cfg.data.split_seed,
        "train_episodes": train.tolist(),
        "held_out_episodes": held_out.tolist(),
    }
    path = out / "split.json"

    def content(d: dict) -> dict:  # the episodes themselves; the dataset's path may move
        return {k: d[k] for k in ("episode_lengths", "train_episodes", "held_out_episodes")}

    if resume and path.is_file():
        old = json.loads(path.read_text())
        if content(old) != content(split):
            raise DatasetError(
                f"{path}: the run was trained on a different dataset or split "
                f"({old['dataset']}) than {ds.path}; use a new --out"
            )
    write_json(path, split)
    return train, held_out


def read_split(path: Path) -> tuple[dict, Path]:
    """A run's ``split.json`` and the dataset it names (a relative name is relative to the
    file's directory; older runs recorded an absolute one)."""
    try:
        split = json.loads(Path(path).read_text())
        name = Path(split["dataset"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise DatasetError(f"{path}: not a readable split.json ({e})") from e
    return split, name if name.is_absolute() else Path(path).parent / name


def check_resumable(
    saved: dict | None, cfg: Any, where: Path, resumable: Collection[str] = RESUMABLE
) -> None:
    """Raises ConfigError if ``cfg`` differs from the saved config in a non-resumable key.

    Args:
        saved: the config dict the run was started with (``None``: a new run).
        cfg: the config of this invocation.
        where: named in the error (the checkpoint or config file).
        resumable: keys that may differ.
    """
    if saved is None:
        return
    changed = set(config_lib.diff(config_lib.from_dict(type(cfg), saved), cfg)) - set(resumable)
    if changed:
        raise config_lib.ConfigError(
            f"{where}: cannot resume with a different {', '.join(sorted(changed))} "
            "(only the train.* loop settings may change); use a new --out"
        )


def parse_train_args(
    argv: list[str] | None, prog: str, description: str | None, data: str | None
) -> argparse.Namespace:
    """The command line every trainer shares.

    ``--config`` (a path or a name in ``configs/``), ``--out`` (the run directory), ``--resume``
    (insist on a checkpoint in ``--out``), ``key=value`` overrides, and, when ``data`` (its help
    text) is given, ``--data`` (the dataset directory) and ``--verify`` (check its checksums).
    """
    p = argparse.ArgumentParser(
        prog=prog, description=description, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--config", required=True, help="config file (path or name in configs/)")
    if data is not None:
        p.add_argument("--data", required=True, help=data)
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--resume", action="store_true", help="require a checkpoint in --out")
    if data is not None:
        p.add_argument("--verify", action="store_true", help="verify dataset checksums")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides")
    return p.parse_args(argv)


def load_train_config(args: argparse.Namespace, config_type: type) -> Any:
    """The config of ``--config`` with the ``key=value`` overrides applied.

    Raises:
        ConfigError: unknown keys, bad values, or a config that is not a ``config_type``.
    """
    cfg = config_lib.apply_overrides(config_lib.load_config(args.config), args.overrides)
    if not isinstance(cfg, config_type):
        raise config_lib.ConfigError(f"{args.config}: CONFIG is not a {config_type.__name__}")
    return cfg


def open_checkpoints(out: Path, keep: int, require: bool) -> tuple[Checkpointer, bool]:
    """``(checkpointer, resume)`` for ``out/checkpoints``; ``resume`` if it holds one.

    Raises:
        CheckpointError: ``require`` (``--resume``) but there is no checkpoint.
    """
    checkpointer = Checkpointer(out / "checkpoints", keep=keep)
    resume = checkpointer.latest_step() is not None
    if require and not resume:
        raise CheckpointError(f"{out / 'checkpoints'}: --resume given but no checkpoint found")
    return checkpointer, resume


def check_action_dataset(
    ds: Dataset, resolution: int, frame_channels: int, action_dim: int, action_limit: float
) -> None:
    """Raises DatasetError unless the frames and actions of ``ds`` fit a policy's config.

    Checks the frame size (``data.resolution``), channels (``model.net.frame_channels``), action
    dimension (``model.net.action_dim``), the scene's action limit recorded in ``meta.json``
    against ``model.action_limit``, and that no stored action exceeds it.
    """
    _, h, w, c = ds["frames"].shape
    if (h, w) != (resolution, resolution):
        raise DatasetError(
            f"{ds.path}: frames are {h}x{w} pixels but the config expects "
            f"data.resolution={resolution}; use a dataset made with --resolution {resolution} "
            "or override data.resolution"
        )
    if c != frame_channels:
        raise DatasetError(f"{ds.path}: frames have {c} channels but the config expects "
                           f"model.net.frame_channels={frame_channels}")  # fmt: skip
    if ds["actions"].shape[1] != action_dim:
        raise DatasetError(
            f"{ds.path}: actions have {ds['actions'].shape[1]} dimensions but the config expects "
            f"model.net.action_dim={action_dim}"
        )
    meta_limit = ds.metadata.get("action_limit")
    if meta_limit is not None and not np.isclose(float(meta_limit), action_limit):
        raise DatasetError(
            f"{ds.path}: the scene's action limit is {meta_limit} m/s (meta.json) but the config "
            f"has model.action_limit={action_limit}; override model.action_limit={meta_limit}"
        )
    peak = float(np.abs(ds["actions"]).max())
    if peak > action_limit * (1 + 1e-5):
        raise DatasetError(f"{ds.path}: field 'actions' reaches {peak:.4g} m/s, beyond "
                           f"model.action_limit={action_limit}")  # fmt: skip


def check_batch_size(batch_size: int) -> None:
    """Raises ConfigError unless ``train.batch_size`` splits evenly over the devices."""
    if batch_size % jax.device_count():
        raise config_lib.ConfigError(
            f"train.batch_size={batch_size} must be a multiple of the number of devices, "
            f"{jax.device_count()}"
        )


def schedule_steps(cfg: Any) -> int:
    """The learning-rate schedule's length: ``train.steps`` for a cosine schedule, else 0 (a
    constant schedule needs none, and 0 keeps the jitted programs independent of the budget)."""
    return cfg.train.steps if cfg.optim.schedule == "cosine" else 0


def start_state(
    out: Path, cfg: Any, params: Any, optimizer: Any, mesh: Any, checkpointer: Checkpointer,
    resume: bool,
) -> tuple[Any, tl.MetricsLog]:  # fmt: skip
    """The training state to start from and the run's metrics log.

    A fresh state from a copy of ``params`` (the train steps donate their inputs, and a cached
    build's parameters must survive), replaced by the newest checkpoint when resuming (whose
    saved config must agree with ``cfg`` outside :data:`RESUMABLE`); then ``out/config.json``
    is written and ``out/metrics.jsonl`` opened (records of steps after the restored
    checkpoint dropped).

    Raises:
        ConfigError: the checkpoint was made with a non-resumable difference in the config.
        CheckpointError: the checkpoint cannot be restored.
    """
    state = tl.init_state(jax.tree.map(jnp.copy, params), optimizer, mesh, cfg.train.seed)
    if resume:
        state, saved = checkpointer.restore(state)
        check_resumable(saved, cfg, checkpointer.directory)
    out.mkdir(parents=True, exist_ok=True)
    config_lib.save_json(cfg, out / "config.json")
    log = tl.MetricsLog(out / "metrics.jsonl", resume_step=state.step if resume else None)
    return state, log


def best_tracker(out: Path, cfg: Any, info: dict, evaluate: Any, state: Any,
                 resume: bool, select: Callable[[Any], Any] | None = None,
                 ) -> tl.BestParams | None:  # fmt: skip
    """With ``train.keep_best`` set, the :class:`~wpjax.train_loop.BestParams` keeping the best
    evaluation's parameters (mapped by ``select``, as :func:`export_params` exports them) in
    ``out/best_params``; else None.

    Raises:
        ConfigError: ``keep_best`` without any evaluation (no held-out episodes, no validation).
    """
    metric = cfg.train.keep_best
    if not metric:
        return None
    if evaluate is None:
        raise config_lib.ConfigError(
            f"train.keep_best={metric!r} needs an evaluation: held-out episodes "
            "(data.held_out_fraction > 0) or closed-loop validation (val.starts > 0, BC trainers)"
        )
    return tl.BestParams(out / "best_params", metric, info,
                         resume_step=state.step if resume else None, select=select)  # fmt: skip


def export_params(out: Path, params: Any, info: dict, step: int,
                  best: tl.BestParams | None,
                  select: Callable[[Any], Any] | None = None) -> str:  # fmt: skip
    """Writes the inference parameters ``out/params``: those of the best evaluation when
    ``best`` kept any (the last ones then go to ``out/params_last``; ``config.json`` records
    ``best`` {metric, value, step} and ``last_step``), else ``params`` of ``step``. ``select``
    maps the trained parameters to the exported ones (e.g. the encoder without its
    training-only decoder), the same as ``best``'s; by default all of them are exported.
    Returns a note for the trainer's summary line ("" or "; exported step N (metric value)")."""
    from wpjax.checkpoint import load_params, save_params

    select = select or (lambda p: p)
    if best is None or best.step is None:
        save_params(out / "params", select(params), {**info, "step": step}, overwrite=True)
        return ""
    save_params(out / "params_last", select(params), {**info, "step": step}, overwrite=True)
    kept = load_params(best.path, select(params))
    chosen = {"metric": best.metric, "value": best.value, "step": best.step}
    save_params(out / "params", kept, {**info, "step": best.step, "best": chosen,
                                       "last_step": step}, overwrite=True)  # fmt: skip
    return f"; exported step {best.step} ({best.metric} {best.value:.4f})"


def last_record(log: tl.MetricsLog, key: str = "held_out_loss") -> dict:
    """The newest record of ``log`` that has ``key`` (an evaluation's), or ``{}``."""
    return next((r for r in reversed(log.read()) if key in r), {})


def cli(main: Callable[[], int], errors: tuple[type[Exception], ...] = (
        config_lib.ConfigError, DatasetError, CheckpointError)) -> NoReturn:  # fmt: skip
    """Runs a trainer's ``main`` as a command: exit status 0, or 2 with ``error: <message>`` on
    standard error for the expected errors (bad config, dataset or checkpoint)."""
    try:
        sys.exit(main())
    except errors as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
