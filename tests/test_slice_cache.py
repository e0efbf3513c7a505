"""The slice cache of resumable batched evaluations (wpjax.slice_cache)."""

from __future__ import annotations

from typing import NamedTuple

import jax
import numpy as np
import pytest

from wpjax.slice_cache import SliceCache, SliceCacheError, fingerprint


class Out(NamedTuple):
    poses: np.ndarray
    steps: np.ndarray


def _out(seed: int) -> Out:
    rng = np.random.default_rng(seed)
    return Out(poses=rng.normal(size=(4, 3, 2)).astype(np.float32),
               steps=rng.integers(0, 9, size=(4,)).astype(np.int32))  # fmt: skip


def test_round_trip_and_miss(tmp_path):
    cache = SliceCache(tmp_path, "mcts", {"seed": 1, "batch": 4})
    like = jax.eval_shape(lambda: jax.tree.map(jax.numpy.asarray, _out(0)))
    assert cache.load(0, like) is None
    cache.save(0, _out(0), {"wall_s": 1.5})
    tree, meta = cache.load(0, like)
    assert isinstance(tree, Out) and meta == {"wall_s": 1.5}
    np.testing.assert_array_equal(tree.poses, _out(0).poses)
    np.testing.assert_array_equal(tree.steps, _out(0).steps)
    assert cache.load(1, like) is None
    assert (cache.dir / "settings.json").is_file()
    assert not [p for p in cache.dir.iterdir() if p.name.startswith(".")]  # no temp files left


def test_other_settings_other_folder(tmp_path):
    a = SliceCache(tmp_path, "m", {"seed": 1, "budgets": {"expansions": 32}})
    b = SliceCache(tmp_path, "m", {"seed": 1, "budgets": {"expansions": 16}})
    assert a.dir != b.dir
    assert fingerprint({"x": 1, "y": 2}) == fingerprint({"y": 2, "x": 1})
    a.save(0, _out(0))
    assert b.load(0, _out(0)) is None


def test_mismatch_and_corrupt_name_the_file(tmp_path):
    cache = SliceCache(tmp_path, "m", {})
    cache.save(0, _out(0))
    wrong = Out(poses=np.zeros((4, 3, 3), np.float32), steps=np.zeros((4,), np.int32))
    with pytest.raises(SliceCacheError, match=r"slice_0000\.npz: array 0 is float32\[4, 3, 2\]"):
        cache.load(0, wrong)
    with pytest.raises(SliceCacheError, match="2 arrays, expected 1"):
        cache.load(0, {"a": np.zeros(3)})
    cache.path(1).write_bytes(b"not a zip file")
    with pytest.raises(SliceCacheError, match="slice_0001.npz: unreadable"):
        cache.load(1, _out(0))
