"""The on-disk dataset format: one directory, ``meta.json`` plus one ``.npy`` file per field.

Layout of a dataset directory::

    meta.json        {"format_version": 1, "episode_lengths": [T_0, T_1, ...],
                      "fields": {name: {"shape": [...], "dtype": "float32", "sha256": hex}},
                      "metadata": {...whatever the writer's caller passed...}}
    frames.npy       uint8   [N, H, W, C]     N = sum(episode_lengths), episodes concatenated
    actions.npy      float32 [N, A]
    qpos.npy         float32|float64 [N, nq]  (optional; imported datasets may lack it)
    qvel.npy         float32|float64 [N, nv]  (optional)
    poses.npy        float32 [N, n_bodies, 3] (optional; x, y in metres, yaw in radians)
    <extra>.npy      any bool/int/float field, e.g. contact bool [N, n_objects]

Writing goes through :class:`DatasetWriter`, which builds the directory under a temporary name
and renames it into place, so nothing half-written is ever left at the dataset's path.
Reading is lazy (``np.load(mmap_mode="r")``) and validated: every problem raises
:class:`DatasetError` naming the file, the field, and what was expected versus found.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

FORMAT_VERSION = 1
META_FILE = "meta.json"
REQUIRED_FIELDS = ("frames", "actions")

# Conventions for the fields other parts of wpjax rely on: allowed dtypes, per-step ndim, and
# the size of the last per-step axis when it is fixed.
_KNOWN_FIELDS: dict[str, tuple[tuple[np.dtype, ...], int, int | None]] = {
    "frames": ((np.dtype(np.uint8),), 3, None),  # [H, W, C]
    "actions": ((np.dtype(np.float32),), 1, None),  # [A]
    "qpos": ((np.dtype(np.float32), np.dtype(np.float64)), 1, None),  # [nq]
    "qvel": ((np.dtype(np.float32), np.dtype(np.float64)), 1, None),  # [nv]
    "poses": ((np.dtype(np.float32),), 2, 3),  # [n_bodies, 3]
}
_FIELD_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_ALLOWED_KINDS = "biuf"  # bool, signed int, unsigned int, float
_CHUNK_BYTES = 1 << 22  # 4 MiB per read when hashing or scanning


class DatasetError(ValueError):
    """A dataset on disk, or data handed to the writer, does not match the format."""


def field_file(root: Path, name: str) -> Path:
    """Path of the ``.npy`` file holding field ``name`` in dataset directory ``root``."""
    return root / f"{name}.npy"


def field_spec_problem(name: str, shape: Sequence[int], dtype: np.dtype) -> str | None:
    """What is wrong with a field's name, per-step shape (no step axis) and dtype, or None."""
    if not isinstance(name, str) or not _FIELD_NAME.match(name):
        return f"field name {name!r} must match {_FIELD_NAME.pattern} (it becomes a file name)"
    if not all(_is_count(d) for d in shape):
        return f"field {name!r}: per-step shape {tuple(shape)} must be positive ints"
    if dtype.kind not in _ALLOWED_KINDS or dtype.fields is not None:
        return f"field {name!r}: dtype {dtype} is not a bool, integer or float dtype"
    if name in _KNOWN_FIELDS:
        dtypes, ndim, last = _KNOWN_FIELDS[name]
        if dtype not in dtypes:
            want = " or ".join(str(d) for d in dtypes)
            return f"field {name!r}: expected dtype {want}, found {dtype}"
        if len(shape) != ndim or (last is not None and shape[-1] != last):
            want = {"frames": "[H, W, C]", "poses": "[n_bodies, 3]"}.get(name, "[D]")
            return f"field {name!r}: expected per-step shape {want}, found {list(shape)}"
    return None


def check_json(obj: Any, where: str = "metadata") -> None:
    """Raises DatasetError, naming the offending entry, unless ``obj`` is plain JSON."""
    if obj is None or isinstance(obj, str | bool | int):
        return
    if isinstance(obj, float):
        if not math.isfinite(obj):
            raise DatasetError(f"{where} is {obj}, which JSON cannot represent")
        return
    if isinstance(obj, dict):
        for k, v in obj.items():
            if not isinstance(k, str):
                raise DatasetError(f"{where} has a non-str key {k!r}; JSON keys must be str")
            check_json(v, f"{where}[{k!r}]")
        return
    if isinstance(obj, list | tuple):
        for i, v in enumerate(obj):
            check_json(v, f"{where}[{i}]")
        return
    raise DatasetError(
        f"{where} has type {type(obj).__name__}, which is not JSON-serialisable; use str, "
        "int, float, bool, None, list or dict (convert numpy values with .item() / .tolist())"
    )


def sha256_file(path: Path, chunk_bytes: int = _CHUNK_BYTES) -> str:
    """Hex sha256 of a file, read in chunks of ``chunk_bytes`` (never the whole file at once)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk_bytes):
            h.update(block)
    return h.hexdigest()


def locate(starts: np.ndarray, index: int) -> tuple[int, int]:
    """(episode, step within the episode) of global step ``index``, given episode starts."""
    episode = int(np.searchsorted(starts, index, side="right")) - 1
    return episode, int(index - starts[episode])


def first_nonfinite(array: np.ndarray, chunk_bytes: int = _CHUNK_BYTES) -> int | None:
    """Index of the first step of ``array`` [N, ...] holding NaN/Inf, or None; chunked reads."""
    row_bytes = max(1, array[:1].nbytes)
    rows = max(1, chunk_bytes // row_bytes)
    for r0 in range(0, array.shape[0], rows):
        chunk = np.asarray(array[r0 : r0 + rows]).reshape(min(rows, array.shape[0] - r0), -1)
        bad = ~np.isfinite(chunk).all(axis=1)  # [rows]
        if bad.any():
            return r0 + int(np.argmax(bad))
    return None


def _is_count(n: Any) -> bool:
    return isinstance(n, int | np.integer) and not isinstance(n, bool) and n >= 1


def _episode_starts(lengths: np.ndarray) -> np.ndarray:
    return np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)  # [E]


class Dataset:
    """A dataset opened by :func:`load_dataset`; arrays are read-only memmaps.

    Attributes:
        path: the dataset directory.
        meta: the parsed ``meta.json``.
        metadata: the writer's free-form metadata (``meta["metadata"]``).
        fields: field names, in the order they were written.
        episode_lengths: int64 [E], steps per episode.
        episode_starts: int64 [E], global index of each episode's first step.
    """

    def __init__(self, path: Path, meta: dict[str, Any], arrays: dict[str, np.ndarray]):
        self.path = Path(path)
        self.meta = meta
        self.metadata: dict[str, Any] = meta["metadata"]
        self._arrays = arrays
        self.fields: tuple[str, ...] = tuple(arrays)
        self.episode_lengths = np.asarray(meta["episode_lengths"], dtype=np.int64)  # [E]
        self.episode_starts = _episode_starts(self.episode_lengths)  # [E]
        self.episode_lengths.flags.writeable = False
        self.episode_starts.flags.writeable = False

    @property
    def num_episodes(self) -> int:
        """Number of episodes E."""
        return len(self.episode_lengths)

    @property
    def num_steps(self) -> int:
        """Total number of steps N over all episodes."""
        return int(self.episode_lengths.sum())

    def has(self, field: str) -> bool:
        """Whether the dataset stores ``field`` (imported datasets may lack qpos/qvel/poses)."""
        return field in self._arrays

    def __contains__(self, field: object) -> bool:
        return field in self._arrays

    def __getitem__(self, field: str) -> np.ndarray:
        """The whole memmapped array of ``field``, shape [N, ...]."""
        if field not in self._arrays:
            raise KeyError(f"{self.path}: no field {field!r}; fields are {list(self.fields)}")
        return self._arrays[field]

    def _check_episode(self, episode: int) -> int:
        if not -self.num_episodes <= episode < self.num_episodes:
            raise IndexError(
                f"{self.path}: episode {episode} out of range [0, {self.num_episodes})"
            )
        return episode % self.num_episodes

    def episode(self, i: int) -> dict[str, np.ndarray]:
        """Memmapped slices of every field for episode ``i``, each of shape [T_i, ...]."""
        i = self._check_episode(i)
        s, e = int(self.episode_starts[i]), int(self.episode_starts[i] + self.episode_lengths[i])
        return {name: arr[s:e] for name, arr in self._arrays.items()}

    def step_index(self, episode: int, t: int) -> int:
        """Global index (into the [N, ...] arrays) of step ``t`` of ``episode``."""
        episode = self._check_episode(episode)
        length = int(self.episode_lengths[episode])
        if not 0 <= t < length:
            raise IndexError(
                f"{self.path}: step {t} out of range [0, {length}) of episode {episode}"
            )
        return int(self.episode_starts[episode]) + t

    def __repr__(self) -> str:
        shapes = ", ".join(
            f"{n}={self._arrays[n].dtype}{list(self._arrays[n].shape)}" for n in self.fields
        )
        return f"Dataset({str(self.path)!r}, episodes={self.num_episodes}, {shapes})"


def _read_npy_header(file: Path) -> tuple[tuple[int, ...], np.dtype, int]:
    """(shape, dtype, data offset) from a .npy header, without mapping the data."""
    with open(file, "rb") as f:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(f)
        elif version == (2, 0):
            shape, _, dtype = np.lib.format.read_array_header_2_0(f)
        else:
            raise ValueError(f"unsupported .npy format version {version}")
        return tuple(shape), dtype, f.tell()


def _parse_meta(root: Path) -> dict[str, Any]:
    meta_path = root / META_FILE
    if not root.exists():
        raise DatasetError(f"{root}: dataset directory does not exist")
    if not root.is_dir():
        raise DatasetError(f"{root}: expected a dataset directory, found a file")
    if not meta_path.is_file():
        raise DatasetError(f"{meta_path}: missing; {root} is not a wpjax dataset")
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"{meta_path}: not valid JSON ({e})") from e
    if not isinstance(meta, dict):
        raise DatasetError(f"{meta_path}: expected a JSON object, found {type(meta).__name__}")
    for key in ("format_version", "episode_lengths", "fields", "metadata"):
        if key not in meta:
            raise DatasetError(f"{meta_path}: missing key {key!r}")
    if meta["format_version"] != FORMAT_VERSION:
        raise DatasetError(
            f"{meta_path}: format_version is {meta['format_version']!r}, but this wpjax reads "
            f"format_version {FORMAT_VERSION}"
        )
    lengths = meta["episode_lengths"]
    if not isinstance(lengths, list) or not lengths or not all(_is_count(n) for n in lengths):
        raise DatasetError(f"{meta_path}: episode_lengths must be a non-empty list of ints >= 1")
    if not isinstance(meta["fields"], dict) or not isinstance(meta["metadata"], dict):
        raise DatasetError(f"{meta_path}: 'fields' and 'metadata' must be JSON objects")
    for name in REQUIRED_FIELDS:
        if name not in meta["fields"]:
            raise DatasetError(f"{meta_path}: required field {name!r} missing from 'fields'")
    return meta


def _field_entry(meta_path: Path, name: str, entry: Any) -> tuple[tuple[int, ...], np.dtype]:
    if not isinstance(entry, dict) or not {"shape", "dtype", "sha256"} <= set(entry):
        raise DatasetError(f"{meta_path}: field {name!r} needs 'shape', 'dtype' and 'sha256'")
    try:
        dtype = np.dtype(entry["dtype"])
        shape = tuple(entry["shape"])
    except TypeError as e:
        raise DatasetError(f"{meta_path}: field {name!r}: bad shape or dtype ({e})") from e
    if problem := field_spec_problem(name, shape, dtype):
        raise DatasetError(f"{meta_path}: {problem}")
    return shape, dtype


def load_dataset(path: str | os.PathLike, verify: bool = True) -> Dataset:
    """Opens a dataset directory lazily and checks it against the format.

    Always checked: the directory and ``meta.json`` exist and parse, ``format_version`` equals
    :data:`FORMAT_VERSION`, the required fields are present, and every field's file exists with
    a ``.npy`` header of shape ``[sum(episode_lengths), *shape]``, the dtype in ``meta.json`` and
    the matching file size. With ``verify`` also each file's sha256, and that float fields hold
    no NaN/Inf; both stream the files in chunks.

    Args:
        path: the dataset directory.
        verify: also check checksums and finiteness (reads every byte once).

    Returns:
        A :class:`Dataset` whose arrays are read-only ``np.memmap``s.

    Raises:
        DatasetError: naming the file, field and what was expected versus found.
    """
    root = Path(path)
    meta = _parse_meta(root)
    meta_path = root / META_FILE
    num_steps = sum(meta["episode_lengths"])
    starts = _episode_starts(np.asarray(meta["episode_lengths"]))
    arrays: dict[str, np.ndarray] = {}
    for name, entry in meta["fields"].items():
        shape, dtype = _field_entry(meta_path, name, entry)
        file = field_file(root, name)
        if not file.is_file():
            raise DatasetError(f"{file}: missing file for field {name!r} listed in {META_FILE}")
        try:
            found_shape, found_dtype, offset = _read_npy_header(file)
        except (ValueError, OSError, SyntaxError) as e:
            raise DatasetError(f"{file}: field {name!r}: unreadable .npy header ({e})") from e
        want_shape = (num_steps, *shape)
        if found_shape != want_shape or found_dtype != dtype:
            raise DatasetError(
                f"{file}: field {name!r}: expected {dtype} {list(want_shape)}, "
                f"found {found_dtype} {list(found_shape)}"
            )
        want_size, size = offset + math.prod(want_shape) * dtype.itemsize, file.stat().st_size
        if size != want_size:
            raise DatasetError(
                f"{file}: field {name!r}: expected {want_size} bytes, found {size} "
                f"({'truncated' if size < want_size else 'trailing data'})"
            )
        if verify:
            digest = sha256_file(file)
            if digest != entry["sha256"]:
                raise DatasetError(
                    f"{file}: field {name!r}: sha256 mismatch (expected {entry['sha256']}, "
                    f"found {digest}); the file is corrupt or was modified"
                )
        arrays[name] = np.load(file, mmap_mode="r")
        if verify and dtype.kind == "f" and (bad := first_nonfinite(arrays[name])) is not None:
            episode, t = locate(starts, bad)
            raise DatasetError(
                f"{file}: field {name!r}: non-finite value at episode {episode}, step {t} "
                f"(global step {bad}); expected finite floats"
            )
    return Dataset(root, meta, arrays)
