r"""LeRobot datasets in and out: import one into the wpjax format, export a wpjax dataset to it.

The LeRobot on-disk format read and written here is ``codebase_version`` "v3.0" (LeRobot
>= 0.4)::

    meta/info.json          fps, features {key: {dtype, shape, names}}, path templates
    meta/tasks.parquet      task strings (the pandas index) -> task_index
    meta/episodes/chunk-CCC/file-FFF.parquet   a row per episode: length, tasks, its data rows
                            [dataset_from_index, dataset_to_index), per camera its video file and
                            [from_timestamp, to_timestamp), stats/<key>/<stat>
    meta/stats.json         per feature min/max/mean/std/count/q01..q99
    data/chunk-CCC/file-FFF.parquet   a row per step: action, observation.state, ..., image
                            cameras (PNG bytes), timestamp, frame_index, episode_index, index
    videos/<camera>/chunk-CCC/file-FFF.mp4   many episodes a file; frame t of an episode is
                            shown at from_timestamp + t / fps

Neither direction needs the ``lerobot`` package or torch: tables go through ``pyarrow``, videos
through PyAV (``pip install 'wpjax[lerobot]'``).

**Import** (:func:`import_lerobot`): the chosen cameras (``video`` or ``image`` features) become
the views of ``frames``, stacked channel-wise, each resized to ``resolution`` x ``resolution``.
LeRobot's row ``t`` (an observation, then the action taken) is wpjax step ``t`` (frame ``t``,
before action ``t``); episodes are kept. The action feature becomes ``actions``:

- ``actions="velocity"``: stored as they are, times ``action_scale``;
- ``actions="position"``: the dataset stores target positions (gym-pusht, most arms), turned
  into velocities by :class:`PositionToVelocity`, ``v_t = action_scale * (target_t - p_t) /
  dt``, with ``p_t`` the first ``A`` entries of ``state_key`` (the current position), or with
  ``state_key=None`` the previous target (``p_t = target_{t-1}``, so ``v_0 = 0``).

No ground-truth state is made up: ``qpos``, ``qvel`` and ``poses`` are absent, and other numeric
features are copied only when named in ``keep`` (``observation.state`` becomes the field
``observation_state``). A dataset that wpjax exported (it carries ``meta/wpjax.json``) comes back
with its own fields and metadata (scene, dt, qpos, ...) unless cameras or actions are chosen.

**Export** (:func:`export_lerobot`): view ``i`` becomes the camera ``observation.images.view<i>``
(one MP4 per camera, by default AV1 with LeRobot's own encoder settings), ``actions`` becomes
``action``, ``qpos`` ``observation.state``, ``qvel`` ``observation.velocity``, ``poses``
(flattened) ``observation.environment_state``, any other field ``observation.<name>`` (bool as
float32 0/1); ``fps = 1 / dt``; one task for every episode.

Command line::

    python -m wpjax.data.lerobot import SRC --out DST --resolution 64 \
        [--cameras observation.images.top ...] [--actions position --dt 0.1 \
        --state-key observation.state --action-scale 0.001] [--keep observation.state]
    python -m wpjax.data.lerobot export SRC --out DST [--vcodec libsvtav1 --crf 30]
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import io
import json
import os
import shutil
import sys
import tempfile
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image
from tqdm import tqdm

from wpjax.data.format import DatasetError, load_dataset
from wpjax.data.writer import DatasetWriter

CODEBASE_VERSION = "v3.0"
WPJAX_META = "meta/wpjax.json"
_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + _FILE + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + _FILE + ".mp4"
EPISODES_PATH = "meta/episodes/" + _FILE + ".parquet"
INDEX_FEATURES = {"timestamp": "float32", "frame_index": "int64", "episode_index": "int64",
                  "index": "int64", "task_index": "int64"}
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
EXPORT_NAMES = {"actions": "action", "qpos": "observation.state", "qvel": "observation.velocity",
                "poses": "observation.environment_state"}


def _deps():
    """(pyarrow, pyarrow.parquet, av), or an ImportError saying what to install."""
    try:
        import av
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as e:
        raise ImportError(f"LeRobot import/export needs pyarrow and PyAV ({e}); "
                          "pip install 'wpjax[lerobot]'") from e
    return pa, pq, av


@dataclasses.dataclass(frozen=True)
class PositionToVelocity:
    """Target-position actions to wpjax velocity actions and back.

    ``velocity = scale * (target - position) / dt``, ``target = position + velocity * dt /
    scale``: the velocity that takes the end effector from ``position`` to ``target`` in one
    control period ``dt`` (s), in wpjax units (``scale`` converts the dataset's length unit,
    e.g. 0.001 for millimetres to metres).
    """

    dt: float
    scale: float = 1.0

    def __post_init__(self):
        if not (self.dt > 0 and self.scale != 0 and np.isfinite(self.dt * self.scale)):
            raise ValueError(f"PositionToVelocity needs dt > 0 and a finite scale != 0: {self}")

    def to_velocity(self, target, position) -> np.ndarray:
        """``[..., A]`` targets and current positions -> ``[..., A]`` velocities."""
        return self.scale * (np.asarray(target) - np.asarray(position)) / self.dt

    def to_target(self, velocity, position) -> np.ndarray:
        """The target to send for ``velocity`` from ``position`` (inverse of to_velocity)."""
        return np.asarray(position) + np.asarray(velocity) * self.dt / self.scale


# ------------------------------------------------------------------------------------ reading
class LeRobotSource:
    """A LeRobot v3.0 dataset directory, read without LeRobot.

    Attributes:
        root: the directory. info: ``meta/info.json``. features: ``info["features"]``.
        fps: frames per second. cameras: keys of the video and image features, in order.
        episodes: a dict per episode (the ``meta/episodes`` columns but stats), in order.
        wpjax: ``meta/wpjax.json`` when wpjax wrote the dataset, else None.
    """

    def __init__(self, root: str | os.PathLike):
        pa, pq, _ = _deps()
        self.root = Path(root)
        self.info_path = self.root / "meta" / "info.json"
        if not self.info_path.is_file():
            raise DatasetError(f"{self.info_path}: missing; {self.root} is not a LeRobot dataset")
        self.info = json.loads(self.info_path.read_text())
        version = str(self.info.get("codebase_version", "?"))
        if not version.startswith("v3"):
            raise DatasetError(
                f"{self.info_path}: codebase_version {version!r}; this reader reads LeRobot v3.x "
                "(convert older datasets with LeRobot's convert_dataset_v21_to_v30 first)")
        self.features: dict[str, dict] = self.info["features"]
        self.fps = float(self.info["fps"])
        self.cameras = [k for k, f in self.features.items() if f["dtype"] in ("video", "image")]
        files = sorted((self.root / "meta" / "episodes").glob("*/*.parquet"))
        if not files:
            raise DatasetError(f"{self.root / 'meta' / 'episodes'}: no episode parquet files")
        table = pa.concat_tables([pq.read_table(f) for f in files])
        table = table.select([c for c in table.column_names if not c.startswith("stats/")])
        self.episodes = sorted(table.to_pylist(), key=lambda e: e["episode_index"])
        meta = self.root / WPJAX_META
        self.wpjax = json.loads(meta.read_text()) if meta.is_file() else None

    def feature(self, key: str, camera: bool | None = None) -> dict:
        """``info["features"][key]``; a DatasetError if absent, or if ``camera`` is True and it
        is not a video/image feature, or False and it is not numeric."""
        if key not in self.features:
            raise DatasetError(f"{self.info_path}: no feature {key!r}; features are "
                               f"{list(self.features)}")
        ft = self.features[key]
        is_camera = ft["dtype"] in ("video", "image")
        if camera is not None and (is_camera != camera or ft["dtype"] == "string"):
            raise DatasetError(f"{self.info_path}: feature {key!r} has dtype {ft['dtype']!r}; "
                               f"expected {'video or image' if camera else 'a numeric dtype'}")
        return ft

    def video_file(self, episode: dict, camera: str) -> Path:
        """The MP4 holding ``camera`` for ``episode`` (a row of :attr:`episodes`)."""
        return self.root / self.info["video_path"].format(
            video_key=camera, chunk_index=episode[f"videos/{camera}/chunk_index"],
            file_index=episode[f"videos/{camera}/file_index"])

    def table(self, columns: list[str]) -> dict[str, Any]:
        """Columns of every data file, rows in ``index`` order: numeric ones as arrays
        ``[N]`` or ``[N, D]``, image cameras as lists of ``{"bytes", "path"}`` cells."""
        pa, pq, _ = _deps()
        files = sorted((self.root / "data").glob("*/*.parquet"))
        if not files:
            raise DatasetError(f"{self.root / 'data'}: no data parquet files")
        cols = list(dict.fromkeys([*columns, "index", "episode_index", "frame_index"]))
        t = pa.concat_tables([pq.read_table(f, columns=cols) for f in files])
        order = np.argsort(np.asarray(t.column("index")), kind="stable")
        out: dict[str, Any] = {}
        for c in cols:
            col = t.column(c).combine_chunks()
            if self.features.get(c, {}).get("dtype") == "image":
                cells = col.to_pylist()
                out[c] = [cells[i] for i in order]
                continue
            while pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type) or (
                    pa.types.is_large_list(col.type)):
                col = col.flatten()
            x = np.asarray(col.to_numpy(zero_copy_only=False))
            out[c] = (x if x.size == len(t) else x.reshape(len(t), -1))[order]
        return out

    def episode_rows(self, table: dict[str, Any], episodes: list[dict]) -> list[np.ndarray]:
        """Per episode, the indices into ``table`` of its steps 0..T-1 (checked complete)."""
        rows = []
        for ep in episodes:
            sel = np.flatnonzero(table["episode_index"] == ep["episode_index"])
            sel = sel[np.argsort(table["frame_index"][sel], kind="stable")]
            if not np.array_equal(table["frame_index"][sel], np.arange(ep["length"])):
                raise DatasetError(f"{self.root / 'data'}: episode {ep['episode_index']} has "
                                   f"{len(sel)} rows, not frame_index 0..{ep['length'] - 1}")
            rows.append(sel)
        return rows


class _VideoReader:
    """Sequential decoding of one MP4, frames addressed by ``round(time * fps)``."""

    def __init__(self, path: Path, fps: float):
        self.path, self.fps = path, fps
        self._open()

    def _open(self):
        _, _, av = _deps()
        self.container = av.open(str(self.path))
        stream = self.container.streams.video[0]
        stream.thread_type = "AUTO"
        self._frames = self.container.decode(stream)
        self._next = 0  # index of the next frame the decoder yields, at the earliest
        self._next_k = 0  # index of the next decoded frame, for frames without a timestamp

    def read(self, start: int, n: int) -> np.ndarray:
        """Frames ``start .. start + n - 1`` as uint8 ``[n, H, W, 3]``."""
        if start < self._next:
            self.container.close()
            self._open()
        out = []
        while len(out) < n:
            frame = next(self._frames, None)
            if frame is None:
                raise DatasetError(f"{self.path}: ends before frame {start + len(out)} (frames "
                                   f"[{start}, {start + n}) wanted at {self.fps:g} fps)")
            k = self._next_k if frame.time is None else round(float(frame.time) * self.fps)
            self._next_k = k + 1
            if k > start + len(out):
                raise DatasetError(f"{self.path}: frame {start + len(out)} missing (the next "
                                   f"decoded one is frame {k} at {self.fps:g} fps)")
            if k == start + len(out):
                out.append(frame.to_ndarray(format="rgb24"))
        self._next = start + n
        return np.stack(out)

    def close(self):
        self.container.close()


class _VideoWriter:
    """One camera's MP4: frames with ``pts = index``, time base ``1 / fps`` (yuv420p)."""

    def __init__(self, path: Path, fps: float, size: tuple[int, int], vcodec: str, crf: int,
                 gop: int):
        _, _, self._av = _deps()
        path.parent.mkdir(parents=True, exist_ok=True)
        self.rate = Fraction(fps).limit_denominator(10_000)
        opts = {"g": str(gop), "crf": str(crf)} | ({"preset": "12"} if vcodec == "libsvtav1"
                                                  else {})  # LeRobot's defaults
        self.container = self._av.open(str(path), "w")
        self.stream = self.container.add_stream(vcodec, rate=self.rate, options=opts)
        self.stream.height, self.stream.width = size
        self.stream.pix_fmt = "yuv420p"
        self.count = 0

    def write(self, frames: np.ndarray) -> None:
        """Appends uint8 ``[T, H, W, 3]`` frames."""
        for f in frames:
            vf = self._av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")
            vf.pts, vf.time_base = self.count, 1 / self.rate
            self.container.mux(self.stream.encode(vf))
            self.count += 1

    def close(self) -> None:
        if self.container is not None:
            self.container.mux(self.stream.encode())
            self.container.close()
            self.container = None


def _fit(frames: np.ndarray, resolution: int | None, fit: str) -> np.ndarray:
    """uint8 ``[T, h, w, 3]`` -> ``[T, r, r, 3]``: centre-cropped to a square first if ``fit``
    is "crop", then resized (bilinear, antialiased); as is when already that size."""
    _, h, w, _ = frames.shape
    if fit == "crop" and h != w:
        s = min(h, w)
        frames = frames[:, (h - s) // 2:(h - s) // 2 + s, (w - s) // 2:(w - s) // 2 + s]
    if resolution is None or frames.shape[1:3] == (resolution, resolution):
        return frames
    size = (resolution, resolution)
    return np.stack([np.asarray(Image.fromarray(f).resize(size, Image.Resampling.BILINEAR))
                     for f in frames])


def _decode_images(source: LeRobotSource, cells: list[dict]) -> np.ndarray:
    """Image-camera cells ``{"bytes", "path"}`` -> uint8 ``[T, H, W, 3]``."""
    out = []
    for c in cells:
        img = Image.open(io.BytesIO(c["bytes"])) if c.get("bytes") else Image.open(
            source.root / c["path"])
        out.append(np.asarray(img.convert("RGB")))
    return np.stack(out)


def import_lerobot(src: str | os.PathLike, out: str | os.PathLike, *,
                   cameras: list[str] | None = None, resolution: int | None = None,
                   fit: str = "stretch", action_key: str = "action", actions: str = "velocity",
                   dt: float | None = None, state_key: str | None = "observation.state",
                   action_scale: float = 1.0, action_limit: float | None = None,
                   keep: list[str] | None = None, episodes: list[int] | None = None,
                   overwrite: bool = False, progress: bool = True) -> Path:
    """Imports the LeRobot v3.0 dataset ``src`` as a wpjax dataset at ``out`` (atomically).

    Args:
        src: the LeRobot dataset directory (holding ``meta/info.json``).
        out: the wpjax dataset directory to create.
        cameras: camera keys, stacked channel-wise in this order; default all of them.
        resolution: output image size (square); None keeps the cameras' size (all must agree).
        fit: "stretch" (resize as is) or "crop" (centre square crop, then resize).
        action_key: the feature holding the actions, shape [A].
        actions: "velocity" (as stored) or "position" (targets; see the module docstring).
        dt: control period in seconds; default ``1 / fps``.
        state_key: for ``actions="position"``, the feature whose first ``A`` entries are the
            current position; None: the previous target.
        action_scale: multiplies the (converted) actions, e.g. a change of unit.
        action_limit: if given, actions are clipped to ``[-limit, limit]`` and the limit is
            recorded in the metadata (what the action prior checks).
        keep: numeric features to copy as extra fields (``.`` in a name becomes ``_``).
        episodes: original episode indices to import (default all, in order).
        overwrite: replace an existing wpjax dataset at ``out``.
        progress: show a progress bar.

    Returns:
        The dataset directory ``out``.

    Raises:
        DatasetError: the source does not fit (naming the file and feature).
    """
    if fit not in ("stretch", "crop") or actions not in ("velocity", "position"):
        raise ValueError(f"fit must be stretch|crop and actions velocity|position, got {fit!r}, "
                         f"{actions!r}")
    source = LeRobotSource(src)
    restore = source.wpjax if (cameras is None and actions == "velocity" and action_scale == 1
                               and keep is None) else None
    cameras = list(cameras or source.cameras)
    if not cameras:
        raise DatasetError(f"{source.info_path}: no video or image features to use as views")
    sizes = set()
    for c in cameras:
        h, w, ch = source.feature(c, camera=True)["shape"]
        if ch != 3:
            raise DatasetError(f"{source.info_path}: camera {c!r} has {ch} channels, not 3")
        sizes.add((min(h, w),) * 2 if fit == "crop" else (h, w))
    if resolution is None and len(sizes) > 1:
        raise DatasetError(f"{source.info_path}: cameras {cameras} have different sizes "
                           f"{sorted(sizes)}; pass a resolution")
    height, width = (resolution, resolution) if resolution else next(iter(sizes))
    action_ft = source.feature(action_key, camera=False)
    if len(action_ft["shape"]) != 1:
        raise DatasetError(f"{source.info_path}: {action_key!r} has shape {action_ft['shape']}, "
                           "expected [A]")
    a_dim, dt = int(action_ft["shape"][0]), float(dt or 1.0 / source.fps)
    converter = PositionToVelocity(dt, action_scale) if actions == "position" else None
    reference = state_key if converter is not None else None
    # Extra fields: LeRobot key -> (wpjax name, per-step shape, dtype).
    for k in [*(keep or []), *([reference] if reference else [])]:
        source.feature(k, camera=False)
    extra = {k: (k.replace(".", "_"), tuple(source.features[k]["shape"]),
                 np.dtype(source.features[k]["dtype"])) for k in keep or []}
    if restore:
        extra = {k: (f["field"], tuple(f["shape"]), np.dtype(f["dtype"]))
                 for k, f in restore["fields"].items() if k in source.features}
    chosen = source.episodes
    if episodes is not None:
        have = {e["episode_index"]: e for e in source.episodes}
        if missing := sorted(set(episodes) - set(have)):
            raise DatasetError(f"{source.root}: no episodes {missing} (it has {len(have)})")
        chosen = [have[i] for i in episodes]
    images = [c for c in cameras if source.features[c]["dtype"] == "image"]
    table = source.table(list(dict.fromkeys([action_key, *extra, *filter(None, [reference]),
                                             *images])))
    rows = source.episode_rows(table, chosen)

    def episode_actions(sel: np.ndarray) -> np.ndarray:  # [T, A] float32
        a = table[action_key][sel].reshape(len(sel), a_dim).astype(np.float64)
        if converter is None:
            a = a * action_scale
        elif reference is not None:
            a = converter.to_velocity(a, table[reference][sel].reshape(len(sel), -1)[:, :a_dim])
        else:
            a = converter.to_velocity(a, np.concatenate([a[:1], a[:-1]]))
        return (a if action_limit is None else np.clip(a, -action_limit, action_limit)).astype(
            np.float32)

    fields = {"frames": ((height, width, 3 * len(cameras)), np.uint8),
              "actions": ((a_dim,), np.float32),
              **{name: (shape, dtype) for name, shape, dtype in extra.values()}}
    metadata = {
        "kind": "imported",
        "source": {"format": "lerobot", "codebase_version": source.info.get("codebase_version"),
                   "path": str(source.root.absolute()), "robot_type": source.info.get("robot_type"),
                   "fps": source.fps, "episode_index": [e["episode_index"] for e in chosen],
                   "tasks": [e.get("tasks") for e in chosen]},
        "cameras": cameras, "n_views": len(cameras), "fit": fit, "dt": dt,
        "resolution": height if height == width else [height, width],
        "action_key": action_key, "action_names": action_ft.get("names"), "actions": actions,
        "action_scale": action_scale, "action_converter": None if converter is None else {
            "kind": "position_to_velocity", "formula": "v = scale * (target - p) / dt",
            "p": reference or "previous target", "dt": dt, "scale": action_scale},
        "extra_fields": {k: name for k, (name, _, _) in extra.items()},
        "frame_convention": "frame t is LeRobot row t's observation, taken before action t",
        "generator": "wpjax.data.lerobot",
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    }
    if action_limit is not None:
        metadata["action_limit"] = float(action_limit)
    if restore:
        metadata = {**restore["metadata"], "resolution": metadata["resolution"],
                    "imported_from": metadata}
    readers: dict[Path, _VideoReader] = {}
    bar = tqdm(total=int(sum(len(r) for r in rows)), unit="step", desc="import",
               disable=not progress, file=sys.stderr)
    try:
        lengths = [len(r) for r in rows]
        with DatasetWriter(out, fields, lengths, metadata, overwrite=overwrite) as writer:
            for e, (ep, sel) in enumerate(zip(chosen, rows, strict=True)):
                views = []
                for c in cameras:
                    if c in images:
                        raw = _decode_images(source, [table[c][i] for i in sel])
                    else:
                        path = source.video_file(ep, c)
                        if path not in readers:
                            readers[path] = _VideoReader(path, source.fps)
                        start = round(ep[f"videos/{c}/from_timestamp"] * source.fps)
                        raw = readers[path].read(start, len(sel))
                    views.append(_fit(raw, resolution, fit))
                arrays = {"frames": np.concatenate(views, -1), "actions": episode_actions(sel)}
                for k, (name, shape, dtype) in extra.items():
                    x = table[k][sel].reshape(len(sel), *shape)
                    arrays[name] = (x != 0) if dtype == np.bool_ else x.astype(dtype)
                writer.write(e, 0, **arrays)
                bar.update(len(sel))
    finally:
        bar.close()
        for r in readers.values():
            r.close()
    return Path(out)


# ------------------------------------------------------------------------------------ writing
def _stats(x: np.ndarray, image: bool) -> dict[str, np.ndarray]:
    """LeRobot's per-episode stats of ``x``: numbers [T, D], or uint8 images [T, H, W, 3] per
    channel in [0, 1], shaped [3, 1, 1]; ``count`` is [T]."""
    count = np.array([len(x)], np.int64)
    x = x.reshape(-1, 3) / 255.0 if image else x.reshape(len(x), -1).astype(np.float64)
    shape = (3, 1, 1) if image else x.shape[1:]
    q = np.quantile(x, QUANTILES, axis=0)
    out = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0),
           **{f"q{round(p * 100):02d}": q[i] for i, p in enumerate(QUANTILES)}}
    return {**{k: v.reshape(shape) for k, v in out.items()}, "count": count}


def _aggregate(stats: list[dict[str, np.ndarray]]) -> dict[str, list]:
    """LeRobot's aggregation of per-episode stats: count-weighted mean, pooled std, min, max;
    quantiles count-weighted averages."""
    counts = np.array([s["count"][0] for s in stats], np.float64)
    w = (counts / counts.sum()).reshape(-1, *[1] * stats[0]["mean"].ndim)
    means = np.stack([s["mean"] for s in stats])
    mean = (w * means).sum(0)
    var = (w * (np.stack([s["std"] for s in stats]) ** 2 + (means - mean) ** 2)).sum(0)
    out = {"min": np.min([s["min"] for s in stats], 0), "max": np.max([s["max"] for s in stats], 0),
           "mean": mean, "std": np.sqrt(var), "count": np.array([int(counts.sum())]),
           **{k: (w * np.stack([s[k] for s in stats])).sum(0) for k in stats[0] if k[0] == "q"}}
    return {k: v.tolist() for k, v in out.items()}


def _sample(n: int) -> np.ndarray:
    """The frames LeRobot computes image stats on (``compute_stats.sample_indices``)."""
    k = n if n < 100 else max(100, min(int(n ** 0.75), 10_000))
    return np.round(np.linspace(0, n - 1, k)).astype(int)


def _export_features(ds) -> tuple[dict[str, np.ndarray], dict[str, dict], dict[str, dict]]:
    """The numeric LeRobot columns ``{key: [N, D]}``, their features, and the map back."""
    arrays, features, back = {}, {}, {}
    for name in ds.fields:
        if name == "frames":
            continue
        key = EXPORT_NAMES.get(name, f"observation.{name}")
        x = np.asarray(ds[name]).reshape(ds.num_steps, -1)
        # Floats as they are, bool as float32 0/1, integers as int64.
        arrays[key] = x = x.astype({"b": np.float32, "u": np.int64, "i": np.int64}.get(
            x.dtype.kind, x.dtype))
        names = ["vx", "vy"] if name == "actions" and x.shape[1] == 2 else None
        features[key] = {"dtype": x.dtype.name, "shape": [x.shape[1]], "names": names}
        back[key] = {"field": name, "shape": list(ds[name].shape[1:]), "dtype": ds[name].dtype.name}
    del back["action"]
    return arrays, features, back


def export_lerobot(src: str | os.PathLike, out: str | os.PathLike, *, vcodec: str = "libsvtav1",
                   crf: int = 30, gop: int = 2, fps: float | None = None, task: str | None = None,
                   robot_type: str | None = None, overwrite: bool = False,
                   progress: bool = True) -> Path:
    """Exports the wpjax dataset ``src`` as a LeRobot v3.0 dataset at ``out`` (atomically).

    Args:
        src: a wpjax dataset directory.
        out: the LeRobot dataset directory to create.
        vcodec, crf, gop: video encoder, quality, keyframe interval; the defaults are LeRobot's
            (SVT-AV1, crf 30, a keyframe every 2 frames, yuv420p); "libx264" also works.
        fps: frames per second; default ``1 / metadata["dt"]`` (an int when it is one).
        task: the task string of every episode; default "<kind> in wpjax <scene>".
        robot_type: ``info.json``'s robot_type; default ``wpjax_<scene>``.
        overwrite: replace an existing LeRobot dataset at ``out``.
        progress: show a progress bar.

    Returns:
        The LeRobot dataset directory ``out``.
    """
    pa, pq, _ = _deps()
    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its whole configuration otherwise
    ds, out = load_dataset(src), Path(out)
    md = ds.metadata
    if fps is None and not md.get("dt"):
        raise DatasetError(f"{ds.path}: metadata has no 'dt'; pass fps")
    fps = fps or (round(1 / md["dt"]) if abs(1 / md["dt"] - round(1 / md["dt"])) < 1e-6
                  else 1 / md["dt"])
    scene = md.get("scene", "dataset")
    task = task or f"{md.get('kind', 'play')} in wpjax {scene}"
    n, (h, w, c) = ds.num_steps, ds["frames"].shape[1:]
    if c % 3:
        raise DatasetError(f"{ds.path}: frames have {c} channels, not 3 per view")
    cams = [f"observation.images.view{i}" for i in range(c // 3)]
    arrays, features, back = _export_features(ds)
    if out.exists() and not (overwrite and (out / "meta" / "info.json").is_file()):
        raise FileExistsError(f"{out}: already exists" + (
            "; pass overwrite=True to replace it" if not overwrite else
            " and is not a LeRobot dataset (no meta/info.json); not replacing it"))
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    writers = []
    try:
        writers = [_VideoWriter(tmp / VIDEO_PATH.format(video_key=k, chunk_index=0, file_index=0),
                                fps, (h, w), vcodec, crf, gop) for k in cams]
        starts = np.repeat(ds.episode_starts, ds.episode_lengths)  # [N]
        index = {"timestamp": ((np.arange(n) - starts) / fps).astype(np.float32),
                 "frame_index": np.arange(n) - starts,
                 "episode_index": np.repeat(np.arange(ds.num_episodes), ds.episode_lengths),
                 "index": np.arange(n), "task_index": np.zeros(n, np.int64)}
        rows, stats = [], []
        for e in tqdm(range(ds.num_episodes), unit="episode", desc="export",
                      disable=not progress, file=sys.stderr):
            s0, t = int(ds.episode_starts[e]), int(ds.episode_lengths[e])
            frames = np.asarray(ds["frames"][s0:s0 + t])
            st = {}
            for v, (key, writer) in enumerate(zip(cams, writers, strict=True)):
                writer.write(frames[..., 3 * v:3 * v + 3])
                st[key] = _stats(frames[_sample(t), ..., 3 * v:3 * v + 3], image=True)
            st |= {k: _stats(x[s0:s0 + t], image=False) for k, x in (arrays | index).items()}
            stats.append(st)
            row = {"episode_index": e, "tasks": [task], "length": t, "data/chunk_index": 0,
                   "data/file_index": 0, "dataset_from_index": s0, "dataset_to_index": s0 + t}
            for key in cams:
                row |= {f"videos/{key}/chunk_index": 0, f"videos/{key}/file_index": 0,
                        f"videos/{key}/from_timestamp": s0 / fps,
                        f"videos/{key}/to_timestamp": (s0 + t) / fps}
            row |= {f"stats/{k}/{s}": v.tolist() for k, d in st.items() for s, v in d.items()}
            rows.append(row | {"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
        for writer in writers:
            writer.close()
        # Vectors as fixed-size lists, shape-[1] features as scalars (as LeRobot reads them).
        cols = {k: pa.array(x[:, 0]) if x.shape[1] == 1 else pa.FixedSizeListArray.from_arrays(
            pa.array(x.reshape(-1)), x.shape[1]) for k, x in arrays.items()}
        _write_parquet(pq, pa.table(cols | {k: pa.array(x) for k, x in index.items()}),
                       tmp / DATA_PATH.format(chunk_index=0, file_index=0))
        _write_parquet(pq, pa.Table.from_pylist(rows),
                       tmp / EPISODES_PATH.format(chunk_index=0, file_index=0))
        _write_tasks(pa, pq, [task], tmp / "meta" / "tasks.parquet")
        codec = {"libsvtav1": "av1", "libx264": "h264", "libx265": "hevc"}.get(vcodec, vcodec)
        video = {k: {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width",
                                                                    "channels"],
                     "info": {"video.height": h, "video.width": w, "video.codec": codec,
                              "video.pix_fmt": "yuv420p", "video.is_depth_map": False,
                              "video.fps": fps, "video.channels": 3, "has_audio": False}}
                 for k in cams}
        index_ft = {k: {"dtype": d, "shape": [1], "names": None} for k, d in INDEX_FEATURES.items()}
        info = {"codebase_version": CODEBASE_VERSION, "robot_type": robot_type or f"wpjax_{scene}",
                "total_episodes": ds.num_episodes, "total_frames": n, "total_tasks": 1,
                "chunks_size": 1000, "data_files_size_in_mb": 100, "video_files_size_in_mb": 200,
                "fps": fps, "splits": {"train": f"0:{ds.num_episodes}"}, "data_path": DATA_PATH,
                "video_path": VIDEO_PATH, "features": video | features | index_ft}
        _write_json(tmp / "meta" / "info.json", info)
        _write_json(tmp / "meta" / "stats.json",
                    {k: _aggregate([s[k] for s in stats]) for k in stats[0]})
        _write_json(tmp / WPJAX_META, {"fields": back, "metadata": md, "source": str(ds.path)})
        if out.exists():
            shutil.rmtree(out)
        os.rename(tmp, out)
    except BaseException:
        for writer in writers:
            if writer.container is not None:
                writer.container.close()
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def _write_parquet(pq, table, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path, compression="snappy")


def _write_tasks(pa, pq, tasks: list[str], path: Path) -> None:
    """``meta/tasks.parquet`` as pandas writes it: the task strings are the index."""
    columns = [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                "numpy_type": "int64", "metadata": None},
               {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode",
                "numpy_type": "object", "metadata": None}]
    pandas = {"index_columns": ["__index_level_0__"], "column_indexes": [], "columns": columns,
              "attributes": {}, "creator": {"library": "pyarrow", "version": pa.__version__},
              "pandas_version": "2.2.0"}
    table = pa.table({"task_index": pa.array(np.arange(len(tasks), dtype=np.int64)),
                      "__index_level_0__": pa.array(tasks, pa.string())})
    _write_parquet(pq, table.replace_schema_metadata({"pandas": json.dumps(pandas)}), path)


def _write_json(path: Path, obj: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=4) + "\n")


# ------------------------------------------------------------------------------- command line
def _names(values: list[str] | None) -> list[str] | None:
    return [v for value in values for v in value.split(",") if v] if values else None


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m wpjax.data.lerobot", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    i = sub.add_parser("import", help="LeRobot v3.0 directory -> wpjax dataset")
    i.add_argument("src")
    i.add_argument("--out", required=True, help="wpjax dataset directory to create")
    i.add_argument("--cameras", nargs="+", help="camera keys, stacked in order (default: all)")
    i.add_argument("--resolution", type=int, help="square image size (default: the cameras')")
    i.add_argument("--fit", choices=["stretch", "crop"], default="stretch")
    i.add_argument("--action-key", default="action")
    i.add_argument("--actions", choices=["velocity", "position"], default="velocity",
                   help="what the action feature stores")
    i.add_argument("--dt", type=float, help="control period in s (default 1 / fps)")
    i.add_argument("--state-key", default="observation.state",
                   help="current position for --actions position ('none': previous target)")
    i.add_argument("--action-scale", type=float, default=1.0, help="e.g. 0.001 for mm -> m")
    i.add_argument("--action-limit", type=float, help="clip actions and record the limit")
    i.add_argument("--keep", nargs="+", help="numeric features to copy as extra fields")
    i.add_argument("--episodes", nargs="+", type=int, help="original episode indices")
    i.add_argument("--overwrite", action="store_true")
    e = sub.add_parser("export", help="wpjax dataset -> LeRobot v3.0 directory")
    e.add_argument("src")
    e.add_argument("--out", required=True, help="LeRobot dataset directory to create")
    e.add_argument("--vcodec", default="libsvtav1", help="libsvtav1 (AV1) or libx264 (H.264)")
    e.add_argument("--crf", type=int, default=30)
    e.add_argument("--gop", type=int, default=2, help="keyframe interval")
    e.add_argument("--fps", type=float, help="default 1 / dt")
    e.add_argument("--task", help="task string of every episode")
    e.add_argument("--robot-type")
    e.add_argument("--overwrite", action="store_true")
    args = p.parse_args(argv)
    if args.command == "import":
        state = None if args.state_key.lower() == "none" else args.state_key
        path = import_lerobot(args.src, args.out, cameras=_names(args.cameras),
                              resolution=args.resolution, fit=args.fit, action_key=args.action_key,
                              actions=args.actions, dt=args.dt, state_key=state,
                              action_scale=args.action_scale, action_limit=args.action_limit,
                              keep=_names(args.keep), episodes=args.episodes,
                              overwrite=args.overwrite)
        print(load_dataset(path))
    else:
        path = export_lerobot(args.src, args.out, vcodec=args.vcodec, crf=args.crf, gop=args.gop,
                              fps=args.fps, task=args.task, robot_type=args.robot_type,
                              overwrite=args.overwrite)
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
