"""Finished slices of a long batched evaluation kept on disk, so an interrupted run resumes.

A table of 100 closed-loop episodes runs as slices of problems (one jitted call each). With a
:class:`SliceCache`, every finished slice's outputs (a pytree of arrays) are written to
``<root>/<name>-<fingerprint>/slice_<i>.npz`` as soon as the slice ends, and the next run with
the same settings loads them instead of recomputing: a job cut off by a time limit loses at most
the slice in flight. The fingerprint is a hash of the settings the caller passes (checkpoints,
budgets, seeds, slice layout), so a run with other settings never reads stale slices; the
settings are also written beside the slices as ``settings.json`` for a person to read.

Loading checks every array against the expected structure (``jax.eval_shape`` of the slice's
program) and names the first mismatch; an unreadable file is an error that says to delete it.
"""

from __future__ import annotations

import hashlib
import json
import os
import zipfile
from pathlib import Path
from typing import Any

import jax
import numpy as np

from wpjax.fileio import atomic_path


class SliceCacheError(ValueError):
    """A cached slice that cannot be used (unreadable, or of another structure)."""


def fingerprint(settings: dict[str, Any]) -> str:
    """12 hex digits identifying ``settings`` (JSON-serialised with sorted keys)."""
    text = json.dumps(settings, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


class SliceCache:
    """Slices of one evaluation under ``root``; see the module docstring.

    Args:
        root: the cache folder (created on the first save).
        name: a readable prefix of the slices' folder (e.g. the method).
        settings: everything the slices' contents depend on (JSON-serialisable, ``str`` used
            for anything else).
    """

    def __init__(self, root: str | os.PathLike, name: str, settings: dict[str, Any]):
        self.settings = settings
        self.dir = Path(root) / f"{name}-{fingerprint(settings)}"

    def path(self, index: int) -> Path:
        return self.dir / f"slice_{index:04d}.npz"

    def load(self, index: int, like: Any) -> tuple[Any, dict[str, Any]] | None:
        """Slice ``index`` as a pytree of numpy arrays shaped like ``like`` (a pytree of
        ``jax.ShapeDtypeStruct`` or arrays) and its metadata, or ``None`` if it is not cached."""
        path = self.path(index)
        if not path.is_file():
            return None
        leaves_like, treedef = jax.tree.flatten(like)
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                count = int(z["num_leaves"])
                leaves = [z[f"leaf_{j}"] for j in range(count)]
        except (OSError, ValueError, KeyError, zipfile.BadZipFile, json.JSONDecodeError) as e:
            raise SliceCacheError(f"{path}: unreadable cached slice ({e}); delete it to "
                                  "recompute that slice") from e  # fmt: skip
        if count != len(leaves_like):
            raise SliceCacheError(f"{path}: {count} arrays, expected {len(leaves_like)}; "
                                  "delete the folder to recompute")  # fmt: skip
        for j, (got, want) in enumerate(zip(leaves, leaves_like, strict=True)):
            if tuple(got.shape) != tuple(want.shape) or got.dtype != np.dtype(want.dtype):
                raise SliceCacheError(
                    f"{path}: array {j} is {got.dtype}{list(got.shape)}, expected "
                    f"{np.dtype(want.dtype)}{list(want.shape)}; delete the folder to recompute")
        return jax.tree.unflatten(treedef, leaves), meta

    def save(self, index: int, tree: Any, meta: dict[str, Any] | None = None) -> Path:
        """Write slice ``index`` (a pytree of arrays) and ``meta`` atomically."""
        self.dir.mkdir(parents=True, exist_ok=True)
        settings = self.dir / "settings.json"
        if not settings.is_file():
            with atomic_path(settings) as tmp:
                tmp.write_text(json.dumps(self.settings, indent=2, sort_keys=True, default=str))
        leaves = [np.asarray(x) for x in jax.tree.leaves(jax.device_get(tree))]
        arrays = {f"leaf_{j}": x for j, x in enumerate(leaves)}
        path = self.path(index)
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, meta=np.asarray(json.dumps(meta or {})),
                         num_leaves=np.asarray(len(leaves)), **arrays)  # fmt: skip
        return path


__all__ = ["SliceCache", "SliceCacheError", "fingerprint"]
