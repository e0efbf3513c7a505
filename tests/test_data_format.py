"""Tests of the on-disk dataset format: round trips, atomic writes and every reader error."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from wpjax.data import (
    FORMAT_VERSION,
    Dataset,
    DatasetError,
    DatasetWriter,
    load_dataset,
    write_dataset,
)

LENGTHS = (5, 3, 7)
METADATA = {
    "scene": "push_t",
    "config": {"n_views": 1, "substeps": 10},
    "dt": 0.1,
    "resolution": [4, 6],
    "seed": 3,
    "created": "2024-01-01T00:00:00Z",
}


def make_episodes(lengths=LENGTHS, seed=0, full=True) -> list[dict[str, np.ndarray]]:
    """Tiny episodes with every kind of field: uint8 frames, float32/64, poses, bool extra."""
    rng = np.random.default_rng(seed)
    episodes = []
    for t in lengths:
        ep = {
            "frames": rng.integers(0, 256, size=(t, 4, 6, 3), dtype=np.uint8),  # [T, H, W, C]
            "actions": rng.normal(size=(t, 2)).astype(np.float32),  # [T, A]
        }
        if full:
            ep["qpos"] = rng.normal(size=(t, 5))  # float64 [T, nq]
            ep["qvel"] = rng.normal(size=(t, 4)).astype(np.float32)  # [T, nv]
            ep["poses"] = rng.normal(size=(t, 2, 3)).astype(np.float32)  # [T, n_bodies, 3]
            ep["contact"] = rng.random(size=(t, 2)) > 0.5  # bool [T, n_objects]
        episodes.append(ep)
    return episodes


def specs(episodes) -> dict:
    return {k: (v.shape[1:], v.dtype) for k, v in episodes[0].items()}


def leftovers(parent: Path) -> list[str]:
    """Hidden temp / old directories a writer may have left next to its target."""
    return sorted(p.name for p in parent.iterdir() if p.name.startswith("."))


@pytest.fixture
def saved(tmp_path):
    episodes = make_episodes()
    path = write_dataset(tmp_path / "ds", episodes, METADATA)
    return path, episodes


def edit_meta(path: Path, fn) -> None:
    meta = json.loads((path / "meta.json").read_text())
    fn(meta)
    (path / "meta.json").write_text(json.dumps(meta))


# --- round trips ---------------------------------------------------------------------------


def test_round_trip_all_field_kinds(saved):
    path, episodes = saved
    ds = load_dataset(path)
    assert isinstance(ds, Dataset)
    assert ds.fields == ("frames", "actions", "qpos", "qvel", "poses", "contact")
    assert ds.num_episodes == 3 and ds.num_steps == sum(LENGTHS)
    np.testing.assert_array_equal(ds.episode_lengths, LENGTHS)
    assert ds.episode_starts.dtype == np.int64
    np.testing.assert_array_equal(ds.episode_starts, [0, 5, 8])
    assert ds.metadata == METADATA
    assert ds.meta["format_version"] == FORMAT_VERSION
    assert ds.meta["fields"]["qpos"]["shape"] == [5]
    assert len(ds.meta["fields"]["frames"]["sha256"]) == 64
    for e, ep in enumerate(episodes):
        got = ds.episode(e)
        assert set(got) == set(ep)
        for name, want in ep.items():
            assert got[name].dtype == want.dtype, name
            np.testing.assert_array_equal(got[name], want, err_msg=name)
    assert ds["qpos"].dtype == np.float64 and ds["contact"].dtype == np.bool_
    assert ds.step_index(2, 4) == 12
    np.testing.assert_array_equal(ds["actions"][ds.step_index(1, 2)], episodes[1]["actions"][2])
    np.testing.assert_array_equal(ds.episode(-1)["frames"], episodes[-1]["frames"])
    with pytest.raises(IndexError):
        ds.step_index(1, 3)
    with pytest.raises(IndexError):
        ds.episode(3)


def test_optional_fields_absent_not_faked(tmp_path):
    path = write_dataset(tmp_path / "imported", make_episodes(full=False), {"source": "x"})
    ds = load_dataset(path)
    assert ds.fields == ("frames", "actions")
    assert ds.has("frames") and not ds.has("qpos") and "poses" not in ds
    assert not (path / "qpos.npy").exists()
    with pytest.raises(KeyError, match="qpos"):
        ds["qpos"]


def test_chunked_writes_equal_whole_writes(tmp_path):
    episodes = make_episodes()
    whole = write_dataset(tmp_path / "whole", episodes, METADATA)
    with DatasetWriter(tmp_path / "chunked", specs(episodes), LENGTHS, METADATA) as w:
        for e in reversed(range(len(episodes))):  # any order, any subset of fields per call
            ep = episodes[e]
            for t0 in range(0, LENGTHS[e], 2):
                sl = slice(t0, t0 + 2)
                w.write(e, t0, frames=ep["frames"][sl], actions=ep["actions"][sl])
                w.write(e, t0, qpos=ep["qpos"][sl], poses=ep["poses"][sl])
        for name in ("qvel", "contact"):
            w.write_all(name, np.concatenate([ep[name] for ep in episodes]))
    meta_whole = json.loads((whole / "meta.json").read_text())
    meta_chunked = json.loads((tmp_path / "chunked" / "meta.json").read_text())
    assert meta_whole == meta_chunked  # same shapes, dtypes and sha256 of every file
    for name in meta_whole["fields"]:
        assert (whole / f"{name}.npy").read_bytes() == (
            tmp_path / "chunked" / f"{name}.npy"
        ).read_bytes()


def test_lazy_loading_returns_read_only_memmaps(saved):
    ds = load_dataset(saved[0])
    for name in ds.fields:
        assert isinstance(ds[name], np.memmap), name
    assert isinstance(ds.episode(1)["frames"], np.memmap)
    with pytest.raises(ValueError):
        ds["actions"][0, 0] = 1.0


def test_safe_casts_are_accepted(tmp_path):
    episodes = make_episodes(full=False)
    for ep in episodes:
        ep["actions"] = ep["actions"].astype(np.float64)  # narrowed to float32
        ep["frames"] = ep["frames"].astype(np.int64)  # narrowed to uint8: values fit
    ds = load_dataset(write_dataset(tmp_path / "ds", episodes, {}))
    assert ds["actions"].dtype == np.float32 and ds["frames"].dtype == np.uint8
    np.testing.assert_array_equal(ds.episode(0)["frames"], episodes[0]["frames"])


# --- reader errors ---------------------------------------------------------------------------


def test_missing_directory(tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        load_dataset(tmp_path / "nope")
    (tmp_path / "file").write_text("x")
    with pytest.raises(DatasetError, match="found a file"):
        load_dataset(tmp_path / "file")


def test_missing_meta(saved):
    (saved[0] / "meta.json").unlink()
    with pytest.raises(DatasetError, match=r"meta\.json: missing"):
        load_dataset(saved[0])


def test_corrupt_meta_json(saved):
    (saved[0] / "meta.json").write_text('{"format_version": 1, "episode_')
    with pytest.raises(DatasetError, match="not valid JSON") as info:
        load_dataset(saved[0])
    assert str(saved[0] / "meta.json") in str(info.value)


def test_version_mismatch_names_both_versions(saved):
    edit_meta(saved[0], lambda m: m.update(format_version=FORMAT_VERSION + 1))
    with pytest.raises(DatasetError, match=rf"is {FORMAT_VERSION + 1}.*reads.*{FORMAT_VERSION}"):
        load_dataset(saved[0])


def test_required_field_missing_from_meta(saved):
    edit_meta(saved[0], lambda m: m["fields"].pop("actions"))
    with pytest.raises(DatasetError, match="required field 'actions'"):
        load_dataset(saved[0])


def test_unsafe_field_name_in_meta(saved):
    edit_meta(saved[0], lambda m: m["fields"].update({"../x": m["fields"]["qpos"]}))
    with pytest.raises(DatasetError, match="field name"):
        load_dataset(saved[0])


def test_missing_field_file(saved):
    (saved[0] / "poses.npy").unlink()
    with pytest.raises(DatasetError, match=r"poses\.npy: missing file for field 'poses'"):
        load_dataset(saved[0], verify=False)


def test_overwritten_bytes_fail_checksum(saved):
    path = saved[0]
    raw = bytearray((path / "frames.npy").read_bytes())
    raw[-10:] = bytes(255 - b for b in raw[-10:])  # flip the last pixels, header intact
    (path / "frames.npy").write_bytes(bytes(raw))
    with pytest.raises(DatasetError, match="frames.npy: field 'frames': sha256 mismatch"):
        load_dataset(path)
    load_dataset(path, verify=False)  # structure is fine; only the checksum can tell


def test_truncated_file_fails_without_verify(saved):
    path = saved[0]
    raw = (path / "qpos.npy").read_bytes()
    (path / "qpos.npy").write_bytes(raw[:-8])
    with pytest.raises(DatasetError, match=r"qpos\.npy: field 'qpos'.*truncated"):
        load_dataset(path, verify=False)
    (path / "qpos.npy").write_bytes(raw[:20])  # not even a whole header
    with pytest.raises(DatasetError, match=r"qpos\.npy: field 'qpos': unreadable \.npy header"):
        load_dataset(path, verify=False)


def test_wrong_shape_or_dtype_on_disk(saved):
    path = saved[0]
    np.save(path / "actions.npy", np.zeros((sum(LENGTHS) - 1, 2), np.float32))
    with pytest.raises(DatasetError, match=r"expected float32 \[15, 2\], found float32 \[14, 2\]"):
        load_dataset(path, verify=False)
    np.save(path / "actions.npy", np.zeros((sum(LENGTHS), 2), np.float64))
    with pytest.raises(DatasetError, match=r"expected float32 \[15, 2\], found float64"):
        load_dataset(path, verify=False)


def test_nan_on_disk_found_by_verify(saved):
    path = saved[0]
    arr = np.load(path / "actions.npy", mmap_mode="r+")
    arr[9, 1] = np.nan  # episode 2, step 1
    arr.flush()
    del arr
    from wpjax.data.format import sha256_file

    digest = sha256_file(path / "actions.npy")
    edit_meta(path, lambda m: m["fields"]["actions"].update(sha256=digest))
    with pytest.raises(DatasetError, match="'actions': non-finite value at episode 2, step 1"):
        load_dataset(path)


# --- writer errors and atomicity -------------------------------------------------------------


def open_writer(tmp_path, **kw) -> DatasetWriter:
    return DatasetWriter(tmp_path / "ds", specs(make_episodes(full=False)), LENGTHS, {}, **kw)


def test_wrong_shape_on_write(tmp_path):
    with pytest.raises(DatasetError) as info, open_writer(tmp_path) as w:
        w.write(0, 0, actions=np.zeros((5, 3), np.float32))
    assert "field 'actions', episode 0" in str(info.value) and "[T, 2]" in str(info.value)
    assert not (tmp_path / "ds").exists() and leftovers(tmp_path) == []


def test_unsafe_cast_and_range_rejected(tmp_path):
    w = open_writer(tmp_path)
    with pytest.raises(DatasetError, match="cannot safely cast float64 to uint8"):
        w.write(0, 0, frames=np.zeros((5, 4, 6, 3)))
    with pytest.raises(DatasetError, match="do not fit uint8"):
        w.write(0, 0, frames=np.full((5, 4, 6, 3), 256))
    with pytest.raises(DatasetError, match="fall outside"):
        w.write(1, 2, actions=np.zeros((2, 2), np.float32))
    with pytest.raises(DatasetError, match="episode 3 out of range"):
        w.write(3, 0, actions=np.zeros((1, 2), np.float32))
    with pytest.raises(DatasetError, match="unknown field 'qpos'"):
        w.write(0, 0, qpos=np.zeros((1, 3)))
    w.abort()
    assert leftovers(tmp_path) == []


@pytest.mark.parametrize("bad", [np.nan, np.inf, 1e300])
def test_non_finite_action_on_write(tmp_path, bad):
    w = open_writer(tmp_path)
    actions = np.zeros((3, 2))
    actions[2, 1] = bad  # 1e300 overflows float32 to inf
    frames = np.zeros((3, 4, 6, 3), np.uint8)
    with pytest.raises(DatasetError, match="field 'actions'.*episode 1, step 2"):
        w.write(1, 0, frames=frames, actions=actions)
    # The rejected call wrote nothing, not even its valid frames.
    assert not w._written["frames"].any()
    w.abort()


def test_unwritten_steps_at_close(tmp_path):
    episodes = make_episodes(full=False)
    with pytest.raises(
        DatasetError, match="field 'actions': 3 of 15 steps never written.*episode 1"
    ):
        with open_writer(tmp_path) as w:
            w.write_all("frames", np.concatenate([ep["frames"] for ep in episodes]))
            for e in (0, 2):
                w.write(e, 0, actions=episodes[e]["actions"])
    assert not (tmp_path / "ds").exists() and leftovers(tmp_path) == []


def test_close_error_leaves_writer_open_to_finish(tmp_path):
    episodes = make_episodes(full=False)
    w = open_writer(tmp_path)
    for e, ep in enumerate(episodes):
        w.write(e, 0, frames=ep["frames"])
    with pytest.raises(DatasetError, match="'actions'"):
        w.close()
    for e, ep in enumerate(episodes):
        w.write(e, 0, actions=ep["actions"])
    w.close()
    np.testing.assert_array_equal(
        load_dataset(tmp_path / "ds").episode(1)["actions"], episodes[1]["actions"]
    )


def test_exception_in_with_block_leaves_nothing(tmp_path):
    episodes = make_episodes(full=False)
    with pytest.raises(RuntimeError, match="boom"):
        with open_writer(tmp_path) as w:
            assert w.tmp.is_dir() and w.tmp.parent == tmp_path
            w.write(0, 0, **episodes[0])
            raise RuntimeError("boom")
    assert not (tmp_path / "ds").exists()
    assert list(tmp_path.iterdir()) == []


def test_existing_path_without_overwrite(saved):
    path, episodes = saved
    before = (path / "meta.json").read_text()
    with pytest.raises(FileExistsError, match="overwrite=True"):
        write_dataset(path, make_episodes(seed=1), METADATA)
    assert (path / "meta.json").read_text() == before
    assert leftovers(path.parent) == []


def test_overwrite_replaces_atomically(saved):
    path, _ = saved
    new = make_episodes(lengths=(2, 4), seed=5, full=False)
    write_dataset(path, new, {"run": 2}, overwrite=True)
    ds = load_dataset(path)
    assert ds.metadata == {"run": 2} and ds.fields == ("frames", "actions")
    np.testing.assert_array_equal(ds.episode(1)["frames"], new[1]["frames"])
    assert not (path / "qpos.npy").exists()  # old files do not linger
    assert leftovers(path.parent) == []
    # A failed overwrite keeps the old dataset untouched.
    with pytest.raises(DatasetError):
        write_dataset(
            path,
            [{"frames": new[0]["frames"], "actions": new[0]["actions"] * np.nan}],
            {},
            overwrite=True,
        )
    assert load_dataset(path).metadata == {"run": 2} and leftovers(path.parent) == []


def test_overwrite_refuses_non_dataset_directory(tmp_path):
    (tmp_path / "ds").mkdir()
    (tmp_path / "ds" / "precious.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="not a dataset directory"):
        write_dataset(tmp_path / "ds", make_episodes(full=False), {}, overwrite=True)
    assert (tmp_path / "ds" / "precious.txt").read_text() == "keep me"


@pytest.mark.parametrize(
    "metadata, match",
    [
        ({"seed": np.int64(3)}, r"metadata\['seed'\] has type int64"),
        ({"cfg": {"f": object()}}, r"metadata\['cfg'\]\['f'\] has type object"),
        ({"dt": float("nan")}, "JSON cannot represent"),
        ({1: "x"}, "non-str key"),
        ([1, 2], "must be a dict"),
    ],
)
def test_non_json_metadata(tmp_path, metadata, match):
    with pytest.raises(DatasetError, match=match):
        write_dataset(tmp_path / "ds", make_episodes(full=False), metadata)
    assert list(tmp_path.iterdir()) == []


def test_bad_field_specs(tmp_path):
    base = specs(make_episodes(full=False))
    with pytest.raises(DatasetError, match="required field 'frames'"):
        DatasetWriter(tmp_path / "ds", {"actions": base["actions"]}, LENGTHS, {})
    with pytest.raises(DatasetError, match="'actions': expected dtype float32, found float64"):
        DatasetWriter(tmp_path / "ds", {**base, "actions": ((2,), np.float64)}, LENGTHS, {})
    with pytest.raises(DatasetError, match=r"'poses': expected per-step shape \[n_bodies, 3\]"):
        DatasetWriter(tmp_path / "ds", {**base, "poses": ((2, 2), np.float32)}, LENGTHS, {})
    with pytest.raises(DatasetError, match="episode_lengths"):
        DatasetWriter(tmp_path / "ds", base, [3, 0], {})
    assert list(tmp_path.iterdir()) == []
