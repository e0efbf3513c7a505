"""Checkpoints: the one module that talks to Orbax.

Two kinds:

- **Training checkpoints** (:class:`Checkpointer`): a directory of step sub-directories
  ``<dir>/<step>/``, each holding a :class:`TrainState` (parameters, optimiser state, step,
  the numpy data-sampler RNG state) and the run's config dict. Orbax writes each step under a
  temporary name and renames it when complete, so a crash never leaves a half-written step
  visible; only the last ``keep`` steps are kept. Restoring into freshly built objects
  reproduces the saved state exactly, so a resumed run continues bit for bit.
- **Inference checkpoints** (:func:`save_params` / :func:`load_params`): a small directory
  ``<path>/config.json`` + ``<path>/params/`` (parameters only, as a plain nested dict),
  meant to be committed under ``checkpoints/``; the loader checks every array's shape and
  dtype against the parameters the config builds and names any mismatch.

Every problem raises :class:`CheckpointError` naming the path.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp
from flax import nnx

from wpjax.fileio import umask

CONFIG_FILE = "config.json"
PARAMS_DIR = "params"


class CheckpointError(ValueError):
    """A checkpoint directory is missing, empty, corrupt or does not match what is expected."""


@dataclasses.dataclass(frozen=True)
class TrainState:
    """Everything a training run needs to continue exactly where it stopped.

    Attributes:
        step: number of optimiser updates done.
        params: the trainable parameters (e.g. an ``nnx.State``).
        opt_state: the optax optimiser state.
        rng: the numpy generator that samples training batches (saved by its exact state).
    """

    step: int
    params: Any
    opt_state: Any
    rng: np.random.Generator


def _abstract(tree: Any) -> Any:
    """ShapeDtypeStructs (with shardings) of a pytree of arrays, the target of a restore."""
    return jax.tree.map(ocp.utils.to_shape_dtype_struct, tree)


def _step_dirs(directory: Path) -> list[int]:
    if not directory.is_dir():
        return []
    return sorted(int(p.name) for p in directory.iterdir() if p.is_dir() and p.name.isdigit())


def latest_step(directory: str | os.PathLike) -> int | None:
    """The newest complete checkpoint step in ``directory``, or None (no directory or none)."""
    steps = _step_dirs(Path(directory))
    return steps[-1] if steps else None


class Checkpointer:
    """Saves and restores :class:`TrainState` s in one directory, keeping the last ``keep``.

    Args:
        directory: where the step sub-directories go (created on the first save).
        keep: how many of the newest checkpoints to keep (older ones are deleted).
    """

    def __init__(self, directory: str | os.PathLike, keep: int = 3):
        if keep < 1:
            raise ValueError(f"keep must be >= 1, got {keep}")
        self.directory = Path(directory).absolute()
        self.keep = keep
        self._manager: ocp.CheckpointManager | None = None

    def _get_manager(self, create: bool) -> ocp.CheckpointManager:
        if self._manager is None:
            if not create and not self.directory.is_dir():
                raise CheckpointError(f"{self.directory}: checkpoint directory does not exist")
            options = ocp.CheckpointManagerOptions(
                max_to_keep=self.keep, create=create, enable_async_checkpointing=False
            )
            handlers = {
                "state": ocp.StandardCheckpointHandler(),
                "meta": ocp.JsonCheckpointHandler(),
            }
            self._manager = ocp.CheckpointManager(
                self.directory, options=options, item_handlers=handlers
            )
        return self._manager

    def steps(self) -> list[int]:
        """All complete checkpoint steps, oldest first."""
        return _step_dirs(self.directory)

    def latest_step(self) -> int | None:
        """The newest complete checkpoint step, or None."""
        return latest_step(self.directory)

    def save(self, state: TrainState, config: dict[str, Any] | None = None) -> Path:
        """Saves ``state`` (and the JSON-able ``config``) as step ``state.step``, atomically.

        Saving a step that already exists is a no-op. Returns the step's directory.
        """
        step = int(state.step)
        path = self.directory / str(step)
        if step in self.steps():
            return path
        meta = {"step": step, "rng": state.rng.bit_generator.state, "config": config}
        tree = {"params": state.params, "opt_state": state.opt_state}
        manager = self._get_manager(create=True)
        manager.save(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(tree), meta=ocp.args.JsonSave(meta)
            ),
        )
        manager.wait_until_finished()
        return path

    def restore(self, like: TrainState, step: int | None = None) -> tuple[TrainState, dict | None]:
        """Restores a checkpoint into the structure, shapes, dtypes and shardings of ``like``.

        Args:
            like: a freshly built state (e.g. newly initialised parameters and optimiser state;
                its values are ignored, only their structure is used).
            step: which step to restore (default: the newest).

        Returns:
            ``(state, config)``: the saved state and the config dict saved with it.

        Raises:
            CheckpointError: no directory, no checkpoint, no such step, or a checkpoint that
                cannot be read or does not match ``like`` (naming the path and the cause).
        """
        manager = self._get_manager(create=False)
        steps = self.steps()
        if not steps:
            raise CheckpointError(
                f"{self.directory}: no checkpoints (expected step sub-directories written by "
                "wpjax.checkpoint.Checkpointer)"
            )
        step = steps[-1] if step is None else step
        path = self.directory / str(step)
        if step not in steps:
            raise CheckpointError(f"{path}: no checkpoint for step {step}; steps are {steps}")
        target = _abstract({"params": like.params, "opt_state": like.opt_state})
        try:
            manager.reload()
            stored = manager.item_metadata(step)["state"]
        except Exception as e:  # noqa: BLE001  (Orbax raises many kinds; name the path)
            raise CheckpointError(
                f"{path}: cannot restore checkpoint, it is corrupt or unreadable "
                f"({type(e).__name__}: {e})"
            ) from e
        want, got = _flat(target), _flat(stored)
        for part, what in (("params/", "model"), ("opt_state/", "optimiser")):
            w = {k: v for k, v in want.items() if k.startswith(part)}
            g = {k: v for k, v in got.items() if k.startswith(part)}
            if problems := _mismatches(w, g):
                raise CheckpointError(
                    f"{path}: cannot restore checkpoint, it does not match this {what}: {problems}"
                )
        try:
            restored = manager.restore(
                step,
                args=ocp.args.Composite(
                    state=ocp.args.StandardRestore(target), meta=ocp.args.JsonRestore()
                ),
            )
        except Exception as e:  # noqa: BLE001  (Orbax raises many kinds; name the path)
            raise CheckpointError(
                f"{path}: cannot restore checkpoint, it is corrupt or does not match this "
                f"model and optimiser ({type(e).__name__}: {e})"
            ) from e
        meta = restored.meta
        if not isinstance(meta, dict) or {"step", "rng"} - set(meta):
            raise CheckpointError(f"{path}: checkpoint metadata lacks 'step' or 'rng': {meta}")
        rng = np.random.Generator(getattr(np.random, meta["rng"]["bit_generator"])())
        rng.bit_generator.state = meta["rng"]
        state = TrainState(
            step=int(meta["step"]),
            params=restored.state["params"],
            opt_state=restored.state["opt_state"],
            rng=rng,
        )
        return state, meta.get("config")

    def close(self) -> None:
        """Releases Orbax's resources (the object can be used again afterwards)."""
        if self._manager is not None:
            self._manager.close()
            self._manager = None

    def __enter__(self) -> Checkpointer:
        return self

    def __exit__(self, *exc_info: object) -> None:
        """``with Checkpointer(d) as c:`` closes it on the way out, also after an error."""
        self.close()


def _pure(params: Any) -> Any:
    return nnx.to_pure_dict(params) if isinstance(params, nnx.State) else params


def _path_name(path: Any) -> str:
    """``"a/0/kernel"`` of a pytree key path (keys as strings: Orbax stores int keys so)."""
    return "/".join(str(getattr(k, "key", getattr(k, "idx", getattr(k, "name", k)))) for k in path)


def _flat(tree: Any) -> dict[str, Any]:
    """``{"a/0/kernel": leaf}``: leaves by path."""
    return {_path_name(p): leaf for p, leaf in jax.tree_util.tree_leaves_with_path(tree)}


def _mismatches(want: dict[str, Any], got: dict[str, Any]) -> str:
    """Missing / unexpected arrays and shape or dtype differences (first 10), or ``""``."""
    problems = [f"missing {k}" for k in want.keys() - got.keys()]
    problems += [f"unexpected {k}" for k in got.keys() - want.keys()]
    for k in want.keys() & got.keys():
        w, g = want[k], got[k]
        if tuple(w.shape) != tuple(g.shape) or np.dtype(w.dtype) != np.dtype(g.dtype):
            problems.append(
                f"{k}: expected {np.dtype(w.dtype)}{list(w.shape)}, "
                f"found {np.dtype(g.dtype)}{list(g.shape)}"
            )
    more = f" (and {len(problems) - 10} more)" if len(problems) > 10 else ""
    return "; ".join(sorted(problems)[:10]) + more if problems else ""


STORAGE_KEY = "storage_dtype"
"""``config.json`` key naming the dtype floating parameters are stored in (when not their own)."""


def save_params(
    path: str | os.PathLike,
    params: Any,
    config: dict[str, Any],
    overwrite: bool = False,
    storage_dtype: str | None = None,
) -> Path:
    """Writes an inference-only checkpoint: ``path/config.json`` and ``path/params/``.

    The directory is built under a temporary name beside ``path`` and renamed into place.

    Args:
        path: the checkpoint directory to create.
        params: parameters (an ``nnx.State`` is stored as its plain nested dict).
        config: JSON-able dict stored as ``config.json`` (what is needed to rebuild the model).
        overwrite: replace an existing ``path``.
        storage_dtype: store every floating array in this dtype (``"bfloat16"`` halves a
            float32 checkpoint; :func:`load_params` casts back to the model's dtypes), recorded
            in ``config.json`` under :data:`STORAGE_KEY`; ``None`` stores them as they are.
    """
    path = Path(path).absolute()
    if storage_dtype is not None:
        dt = np.dtype(jax.numpy.dtype(storage_dtype))
        if not jax.numpy.issubdtype(dt, jax.numpy.floating):
            raise CheckpointError(f"storage_dtype must be a floating dtype, got {storage_dtype}")
        config = {**config, STORAGE_KEY: str(dt)}
        params = jax.tree.map(
            lambda x: np.asarray(x).astype(dt) if np.issubdtype(np.asarray(x).dtype,
                                                                np.floating) else x,
            _pure(params),
        )  # fmt: skip
    if path.exists() and not overwrite:
        raise CheckpointError(f"{path}: already exists (pass overwrite=True to replace it)")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.tmp-", dir=path.parent))
    tmp.chmod(0o777 & ~umask())  # mkdtemp makes it private; make it like any new directory
    try:
        (tmp / CONFIG_FILE).write_text(json.dumps(config, indent=2) + "\n")
        arrays = jax.tree.map(np.asarray, _pure(params))
        with ocp.StandardCheckpointer() as ckpt:
            ckpt.save(tmp / PARAMS_DIR, arrays)
        # Orbax's marker for non-atomic file systems names the temporary directory's absolute
        # path; the rename below is what commits here, and a shipped checkpoint must not carry
        # machine paths.
        (tmp / PARAMS_DIR / "commit_success.txt").unlink(missing_ok=True)
        if path.exists():
            shutil.rmtree(path)
        os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


def portable_path(path: str | os.PathLike) -> str:
    """``path`` relative to the working directory when it lies under it; else a relative path
    as given, and an absolute one reduced to its last component (``/scratch/x/run`` → ``run``).

    For run metadata written into checkpoints (which may be committed and shipped: no machine's
    absolute paths in them).
    """
    p = Path(path)
    try:
        return str(p.absolute().relative_to(Path.cwd()))
    except ValueError:
        return p.name if p.is_absolute() else str(p)


def read_params_config(path: str | os.PathLike) -> dict[str, Any]:
    """The ``config.json`` dict of an inference checkpoint."""
    file = Path(path) / CONFIG_FILE
    if not file.is_file():
        raise CheckpointError(f"{file}: missing; {path} is not a wpjax params checkpoint")
    try:
        return json.loads(file.read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{file}: not valid JSON ({e})") from e


def load_params(path: str | os.PathLike, like: Any) -> Any:
    """Loads the parameters of an inference checkpoint, checked against ``like``.

    Args:
        path: directory written by :func:`save_params`.
        like: the parameters the model's config builds (an ``nnx.State`` or nested dict of
            arrays / ShapeDtypeStructs); only structure, shapes and dtypes are used.

    Returns:
        The parameters in the structure of ``like`` (an ``nnx.State`` if ``like`` is one).

    Raises:
        CheckpointError: missing or unreadable files, or any array whose key, shape or dtype
            differs from ``like`` (all mismatches are listed).
    """
    path = Path(path).absolute()
    info = read_params_config(path)
    params_dir = path / PARAMS_DIR
    if not params_dir.is_dir():
        raise CheckpointError(f"{params_dir}: missing parameters directory")
    try:
        with ocp.StandardCheckpointer() as ckpt:
            loaded = ckpt.restore(params_dir)
    except Exception as e:  # noqa: BLE001
        msg = f"{params_dir}: cannot read parameters ({type(e).__name__}: {e})"
        raise CheckpointError(msg) from e
    want = _flat(_pure(like))
    stored = info.get(STORAGE_KEY)
    if stored is not None:  # floats stored narrower (save_params(storage_dtype=...))
        dt = np.dtype(jax.numpy.dtype(stored))
        want = {k: jax.ShapeDtypeStruct(v.shape, dt)
                if jax.numpy.issubdtype(v.dtype, jax.numpy.floating) else v
                for k, v in want.items()}  # fmt: skip
    if problems := _mismatches(want, _flat(loaded)):
        raise CheckpointError(
            f"{params_dir}: parameters do not match the model built from the config: {problems}"
        )
    if stored is not None:  # back to the model's own dtypes
        dtypes = {k: v.dtype for k, v in _flat(_pure(like)).items()}
        loaded = jax.tree_util.tree_map_with_path(
            lambda p, x: np.asarray(x).astype(dtypes[_path_name(p)]), loaded)
    if isinstance(like, nnx.State):
        out = jax.tree.map(lambda x: x, like)  # a copy to fill in
        nnx.replace_by_pure_dict(out, jax.tree.map(jax.numpy.asarray, loaded))
        return out
    return jax.tree.map(jax.numpy.asarray, loaded)


def recast_params(
    src: str | os.PathLike, dst: str | os.PathLike, storage_dtype: str, overwrite: bool = False
) -> Path:
    """Copies the inference checkpoint ``src`` to ``dst`` with its floating parameters stored as
    ``storage_dtype`` (e.g. ``"bfloat16"``, to ship a float32 model in half the bytes).

    Raises:
        CheckpointError: a missing or unreadable ``src``, or ``src`` already stored narrower.
    """
    src = Path(src).absolute()
    info = read_params_config(src)
    if STORAGE_KEY in info:
        raise CheckpointError(f"{src}: already stored as {info[STORAGE_KEY]}")
    try:
        with ocp.StandardCheckpointer() as ckpt:
            arrays = ckpt.restore(src / PARAMS_DIR)
    except Exception as e:  # noqa: BLE001
        raise CheckpointError(f"{src / PARAMS_DIR}: cannot read parameters ({e})") from e
    return save_params(dst, arrays, info, overwrite=overwrite, storage_dtype=storage_dtype)


def _main(argv: list[str] | None = None) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="python -m wpjax.checkpoint",
                                description="Copy an inference checkpoint with its floating "
                                "parameters stored in a narrower dtype.")  # fmt: skip
    p.add_argument("src", help="checkpoint directory (config.json + params/)")
    p.add_argument("dst", help="directory to write")
    p.add_argument("--dtype", default="bfloat16", help="storage dtype (default bfloat16)")
    p.add_argument("--overwrite", action="store_true")
    args = p.parse_args(argv)
    try:
        out = recast_params(args.src, args.dst, args.dtype, args.overwrite)
    except CheckpointError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(_main())
