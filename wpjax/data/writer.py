"""Writing datasets atomically (see :mod:`wpjax.data.format` for the layout)."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import weakref
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from wpjax.data.format import (
    FORMAT_VERSION,
    META_FILE,
    REQUIRED_FIELDS,
    DatasetError,
    _episode_starts,
    _is_count,
    check_json,
    field_file,
    field_spec_problem,
    first_nonfinite,
    locate,
    sha256_file,
)
from wpjax.fileio import umask


class DatasetWriter:
    """Writes a dataset directory atomically: build under a temporary sibling, then rename.

    Every field is preallocated as a ``.npy`` memmap of shape [N, *shape] (N = total steps).
    Fill it with :meth:`write` (chunks of one episode, any subset of fields) or
    :meth:`write_all` (a whole field); :meth:`close` checks every step of every field was
    written, hashes the files, writes ``meta.json`` and renames the directory to ``path``. An
    exception inside ``with DatasetWriter(...)``, or :meth:`abort`, deletes the temporary
    directory, so nothing half-written ever appears at ``path``::

        with DatasetWriter(path, {"frames": ((H, W, C), np.uint8), "actions": ((A,), np.float32)},
                           episode_lengths, metadata) as w:
            w.write(e, t0, frames=frames, actions=actions)  # [T, H, W, C], [T, A]
    """

    def __init__(
        self,
        path: str | os.PathLike,
        fields: dict[str, tuple[tuple[int, ...], Any]],
        episode_lengths: Sequence[int],
        metadata: dict[str, Any],
        overwrite: bool = False,
    ):
        """Validates the layout and preallocates the fields in a temporary directory.

        Args:
            path: the dataset directory to create.
            fields: ``{name: (per-step shape, dtype)}``; must include frames and actions.
            episode_lengths: steps per episode, each >= 1.
            metadata: free-form JSON-serialisable dict (scene, config, dt, seed, ...).
            overwrite: replace an existing dataset at ``path`` when closing.

        Raises:
            DatasetError: bad fields, episode lengths or metadata.
            FileExistsError: ``path`` exists and ``overwrite`` is False.
        """
        self.path = Path(path)
        self.overwrite = overwrite
        if not isinstance(metadata, dict):
            raise DatasetError(f"metadata must be a dict, found {type(metadata).__name__}")
        check_json(metadata)
        self.metadata = json.loads(json.dumps(metadata))  # a snapshot
        lengths = list(episode_lengths)
        if not lengths or not all(_is_count(n) for n in lengths):
            raise DatasetError(f"episode_lengths must be a non-empty list of ints >= 1: {lengths}")
        self.episode_lengths = np.asarray(lengths, dtype=np.int64)  # [E]
        self.episode_starts = _episode_starts(self.episode_lengths)  # [E]
        self.num_steps = int(self.episode_lengths.sum())
        self.specs: dict[str, tuple[tuple[int, ...], np.dtype]] = {}
        for name, spec in fields.items():
            try:
                shape, dtype = tuple(int(d) for d in spec[0]), np.dtype(spec[1]).newbyteorder("=")
            except (TypeError, IndexError) as e:
                raise DatasetError(f"fields[{name!r}] must be (shape tuple, dtype): {e}") from e
            if problem := field_spec_problem(name, shape, dtype):
                raise DatasetError(problem)
            self.specs[name] = (shape, dtype)
        for name in REQUIRED_FIELDS:
            if name not in self.specs:
                raise DatasetError(f"required field {name!r} missing from fields")
        self._check_target()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.tmp-", dir=self.path.parent))
        os.chmod(self.tmp, 0o777 & ~umask())
        self._cleanup = weakref.finalize(self, shutil.rmtree, self.tmp, True)
        self._closed = False
        self._arrays: dict[str, np.memmap] = {}
        try:
            for name, (shape, dtype) in self.specs.items():
                file, full = field_file(self.tmp, name), (self.num_steps, *shape)
                self._arrays[name] = np.lib.format.open_memmap(file, "w+", dtype, full)
        except BaseException:
            self.abort()
            raise
        self._written = {name: np.zeros(self.num_steps, dtype=bool) for name in self.specs}  # [N]

    def _check_target(self) -> None:
        if not self.path.exists():
            return
        if not self.overwrite:
            raise FileExistsError(f"{self.path}: already exists; pass overwrite=True to replace it")
        if not self.path.is_dir() or not (
            (self.path / META_FILE).is_file() or not any(self.path.iterdir())
        ):
            raise FileExistsError(
                f"{self.path}: exists and is not a dataset directory (no {META_FILE}); "
                "refusing to replace it even with overwrite=True"
            )

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.abort()
            return
        try:
            self.close()
        except BaseException:
            self.abort()
            raise

    def _put(self, arrays: dict[str, Any], g0: int, where: str) -> None:
        """Validates every array, then writes them all at global steps [g0, g0 + T)."""
        if self._closed:
            raise DatasetError(f"{self.path}: writer is already closed or aborted")
        checked: dict[str, np.ndarray] = {}
        for name, value in arrays.items():
            if name not in self.specs:
                raise DatasetError(f"unknown field {name!r}; fields are {list(self.specs)}")
            shape, dtype = self.specs[name]
            x = np.asarray(value)
            if x.ndim == 0 or x.shape[1:] != shape:
                raise DatasetError(
                    f"field {name!r}, {where}: expected shape [T, {', '.join(map(str, shape))}], "
                    f"found {list(x.shape)}"
                )
            checked[name] = x = _safe_cast(x, dtype, name, where)
            if dtype.kind == "f" and (bad := first_nonfinite(x)) is not None:
                episode, t = locate(self.episode_starts, g0 + bad)
                raise DatasetError(
                    f"field {name!r}: non-finite value (NaN or Inf) at episode {episode}, step {t}"
                )
        lengths = {x.shape[0] for x in checked.values()}
        if len(lengths) > 1:
            raise DatasetError(f"{where}: arrays have different numbers of steps {sorted(lengths)}")
        for name, x in checked.items():
            self._arrays[name][g0 : g0 + len(x)] = x
            self._written[name][g0 : g0 + len(x)] = True

    def write(self, episode: int, t0: int, **arrays: Any) -> None:
        """Writes steps [t0, t0 + T) of one episode for any subset of fields.

        Args:
            episode: episode index in [0, E).
            t0: first step within the episode.
            **arrays: ``field=array`` of shape [T, *shape]; cast to the field's dtype when safe.

        Raises:
            DatasetError: unknown field, wrong shape, unsafe cast, NaN/Inf in a float field,
                or steps outside the episode. Nothing is written if any array is rejected.
        """
        if not 0 <= episode < len(self.episode_lengths):
            raise DatasetError(f"episode {episode} out of range [0, {len(self.episode_lengths)})")
        length = int(self.episode_lengths[episode])
        n = {np.shape(a)[0] if np.ndim(a) else 0 for a in arrays.values()}
        stop = t0 + max(n, default=0)
        if t0 < 0 or stop > length:
            raise DatasetError(
                f"episode {episode}: steps [{t0}, {stop}) fall outside the episode's {length} steps"
            )
        where = f"episode {episode}, steps [{t0}, {stop})"
        self._put(arrays, int(self.episode_starts[episode]) + t0, where)

    def write_all(self, field: str, array: Any) -> None:
        """Writes the whole field at once: ``array`` of shape [N, *shape], episodes concatenated."""
        if np.ndim(array) == 0 or np.shape(array)[0] != self.num_steps:
            raise DatasetError(
                f"field {field!r}: write_all expects {self.num_steps} steps, "
                f"found shape {list(np.shape(array))}"
            )
        self._put({field: array}, 0, "all steps")

    def abort(self) -> None:
        """Discards everything written: deletes the temporary directory. Safe to call twice."""
        self._closed = True
        self._arrays = {}
        self._cleanup()

    def close(self) -> Path:
        """Checks coverage, hashes the files, writes meta.json and renames into ``path``.

        Returns:
            The dataset directory ``path``.

        Raises:
            DatasetError: some step of some field was never written (the writer stays open,
                so the missing steps can still be written).
            FileExistsError: ``path`` appeared meanwhile and ``overwrite`` is False.
        """
        if self._closed:
            raise DatasetError(f"{self.path}: writer is already closed or aborted")
        for name, written in self._written.items():
            if not written.all():
                episode, t = locate(self.episode_starts, int(np.argmin(written)))
                raise DatasetError(
                    f"field {name!r}: {int((~written).sum())} of {self.num_steps} steps never "
                    f"written; the first is episode {episode}, step {t}"
                )
        for arr in self._arrays.values():
            arr.flush()
        self._arrays = {}
        fields = {}
        for name, (shape, dtype) in self.specs.items():
            digest = sha256_file(field_file(self.tmp, name))
            fields[name] = {"shape": list(shape), "dtype": dtype.name, "sha256": digest}
        lengths = self.episode_lengths.tolist()
        meta = {"format_version": FORMAT_VERSION, "episode_lengths": lengths, "fields": fields}
        meta["metadata"] = self.metadata
        staged = self.tmp / f"{META_FILE}.tmp"
        with open(staged, "w", encoding="utf-8") as f:
            json.dump(meta, f, indent=2)
            f.flush()
            os.fsync(f.fileno())
        os.replace(staged, self.tmp / META_FILE)
        self._check_target()
        if self.path.exists():  # overwrite: move the old one away, the new one in, drop the old
            old = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.old-", dir=self.path.parent))
            os.replace(self.path, old)
            try:
                os.rename(self.tmp, self.path)
            except BaseException:
                os.replace(old, self.path)
                raise
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(self.tmp, self.path)
        self._closed = True
        self._cleanup.detach()
        return self.path


def _safe_cast(x: np.ndarray, dtype: np.dtype, name: str, where: str) -> np.ndarray:
    """Casts ``x`` to ``dtype`` if no value can change: safe casts, float narrowing (overflow
    becomes Inf and is rejected by the caller), and integer narrowing when values fit."""
    if x.dtype == dtype or np.can_cast(x.dtype, dtype, "safe"):
        return x.astype(dtype, copy=False)
    if x.dtype.kind == "f" and dtype.kind == "f":
        with np.errstate(over="ignore"):
            return x.astype(dtype)
    if x.dtype.kind in "biu" and dtype.kind in "iu":
        info = np.iinfo(dtype)
        if x.size == 0 or (int(x.min()) >= info.min and int(x.max()) <= info.max):
            return x.astype(dtype)
        raise DatasetError(
            f"field {name!r}, {where}: values [{x.min()}, {x.max()}] do not fit {dtype} "
            f"[{info.min}, {info.max}]"
        )
    raise DatasetError(f"field {name!r}, {where}: cannot safely cast {x.dtype} to {dtype}")


def write_dataset(
    path: str | os.PathLike,
    episodes: Sequence[dict[str, Any]],
    metadata: dict[str, Any],
    overwrite: bool = False,
) -> Path:
    """Writes a list of per-episode dicts ``{field: array [T_e, ...]}`` as one dataset.

    Field shapes come from the first episode; dtypes too, except that frames, actions and poses
    are stored as uint8, float32 and float32 (inputs are cast when safe).

    Returns:
        The dataset directory ``path``.
    """
    if not episodes:
        raise DatasetError("write_dataset needs at least one episode")
    canonical = {"frames": np.uint8, "actions": np.float32, "poses": np.float32}
    first = {k: np.asarray(v) for k, v in episodes[0].items()}
    fields = {k: (v.shape[1:], canonical.get(k, v.dtype)) for k, v in first.items()}
    lengths = []
    for e, ep in enumerate(episodes):
        if set(ep) != set(fields):
            raise DatasetError(
                f"episode {e}: fields {sorted(ep)} differ from episode 0's {sorted(fields)}"
            )
        steps = {k: np.shape(v)[0] if np.ndim(v) else 0 for k, v in ep.items()}
        if len(set(steps.values())) != 1:
            raise DatasetError(f"episode {e}: fields have different numbers of steps {steps}")
        lengths.append(next(iter(steps.values()), 0))
    with DatasetWriter(path, fields, lengths, metadata, overwrite=overwrite) as writer:
        for e, ep in enumerate(episodes):
            writer.write(e, 0, **ep)
    return Path(path)

