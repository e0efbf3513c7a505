"""World-model fidelity (issue 3): roll the model out with recorded actions and compare with the
ground-truth frames of held-out play episodes, by PSNR and by the T's pose measured without a
learned model (colour key + image moments, :mod:`wpjax.segment`)::

    python eval/world_model_fidelity.py --run runs/wm_push_t --data data/push_t
    python eval/world_model_fidelity.py --params DIR --data DATASET --steps 8 --episodes 2 \
        --out runs/fidelity.json

Episodes: with ``--run`` (a run directory of ``train/world_model.py``: ``params/`` and
``split.json``) only its held-out episodes are used; with ``--params`` alone (an inference
checkpoint of :func:`wpjax.checkpoint.save_params`) every episode of ``--data`` is, unless
``--split`` names a ``split.json``. ``--episodes N`` windows of ``h + steps`` frames lying inside
one episode are drawn without replacement by ``numpy.random.default_rng(--seed)`` from all valid
window starts (all of them if fewer); the model's sampler noise uses ``jax.random.key(--seed)``.

Held-out episodes without a ``split.json``: ``--held-out-fraction F --split-seed S`` take the
held-out episodes of that split (:func:`wpjax.data.train_test_split_episodes`, the split of
``train/world_model.py``; a shipped checkpoint records its own in ``config.json``).

**Fixed windows.** ``--save-windows FILE`` writes the drawn windows (their frames, actions,
recorded T poses, window starts and episodes, with the draw's settings, the scene config and
the dataset's path and field hashes) to a compressed ``.npz`` and stops; ``--windows FILE``
then evaluates on exactly those windows, without the dataset: the first ``--episodes`` windows
and the first ``--steps`` generated steps of the file, whose context length must be the
model's history; with ``--run``, windows from an episode its ``split.json`` trained on are
refused. Play data regenerated on another machine diverges from the original once
MJX's chaos has grown (same episodes, other states), so a committed window file is what makes
two runs, machines or models comparable. ``eval/windows/push_t_fidelity_seed0.npz`` is the
push-T one (32 windows of 4 + 64 frames from the held-out episodes of the 4-hour seed-0 play
data, split 0.1 / seed 0).

Each window starts the model from its first ``h`` ground-truth frames (and the actions that led
to them), then ``jit(vmap(WorldModel.rollout))`` generates ``--steps`` frames with the recorded
actions (with the checkpoint's sampler, or the one ``--sampler`` and ``--num-steps`` name; the
JSON's ``sampler`` records which; ``--fast-variance`` gives its group norms one-pass
statistics, recorded as ``fast_variance``). Step ``k`` (1-based) is the ``k``-th generated frame,
compared with the true frame at the same time. Per step: PSNR (dB, 8-bit frames, capped at 100
dB) and the T's position (cm) and wrap-aware yaw (rad) errors between
:func:`wpjax.segment.t_pose_from_frame` of the generated and of the true frame (first view);
medians and 90th percentiles over windows. A generated frame with no T pixels has an infinite
error (counted in ``t_missing_frac``; a non-finite statistic is written as null).
``meas_pos_err_cm_median`` / ``meas_yaw_err_rad_median``: the measurement's own error on the
true frames against the recorded poses (the floor of the comparison; the pusher can occlude the
T).
``--min-coverage 0.2`` leaves out pixels covered by the T's colour by 0.2 or less (the
default, 0, weighs every pixel by its coverage): a generated frame can carry a faint tint of
the T's colour that the full soft mask weighs in.

Rows: ``what = "step"`` for every step; ``what = "window"`` for every window (its errors at
step 16 and at the last step, and how far the true T moved: :func:`window_rows`) and two
``what = "by_motion"`` rows (median errors over the half of the windows whose true T moves
least, and over the other half); then ``what = "target"`` rows for steps
16 and 64 (those reached) with the issue's targets: median position error <= 1 cm at step 16
and <= 3 cm at step 64, median yaw error <= 0.1 rad at step 64, each with ``meets_target``.
Figures next to the JSON under ``figures/``: ``<stem>_error.png`` (error vs step) and
``<stem>.gif`` (true | generated for ``--gif-episodes`` windows, the context frames first).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from PIL import Image, ImageDraw

import wpjax  # noqa: F401  (sets XLA flags before JAX starts)
from wpjax.checkpoint import portable_path
from wpjax.data import (
    DatasetError,
    choose_window_starts,
    gather_windows,
    load_dataset,
    train_test_split_episodes,
)
from wpjax.results import files_digest, write_results
from wpjax.runs import read_split
from wpjax.segment import pose_errors, t_pose_from_frame
from wpjax.sim import make_scene
from wpjax.world_model import load as load_world_model
from wpjax.world_model import recorded_rollout, with_fast_variance, with_sampler

DEFAULT_OUT = Path(__file__).parent / "results" / "world_model_fidelity.json"
# step -> {statistic: maximum}: the targets.
TARGETS = {
    16: {"pos_err_cm_median": 1.0},
    64: {"pos_err_cm_median": 3.0, "yaw_err_rad_median": 0.1},
}


def recorded_windows(ds, name, history: int, steps: int, n: int, seed: int, episodes):
    """The evals' fixed windows of ``history + steps`` frames (:func:`choose_window_starts`)
    and what a recorded rollout needs: ``(starts [N], frames [N, h + T, ...], actions [N,
    h + T - 1, A])``; exits naming ``name`` when no window fits."""
    window = history + steps
    try:
        starts = choose_window_starts(ds.episode_lengths, window, n, seed, episodes)
    except ValueError as e:
        raise SystemExit(f"{name}: no window of {window} frames fits ({e})") from None
    w = gather_windows(ds, starts, window, ("frames", "actions"), {"actions": window - 1})
    return starts, w["frames"], w["actions"]


WINDOW_FILE_FORMAT = "wpjax fidelity windows v1"


def save_windows(path: Path, ds, starts: np.ndarray, frames: np.ndarray, actions: np.ndarray,
                 recorded: np.ndarray | None, **meta) -> None:
    """Write the windows (see the module docstring) to ``path`` atomically."""
    import json

    from wpjax.fileio import atomic_path
    from wpjax.results import provenance

    ends = np.cumsum(ds.episode_lengths)
    episode = np.searchsorted(ends, starts, side="right")
    doc = dict(format=WINDOW_FILE_FORMAT, num_windows=len(starts), **meta,
               dataset=dict(path=portable_path(ds.path), metadata=ds.metadata,
                            sha256={k: v["sha256"] for k, v in ds.meta["fields"].items()}),
               provenance=provenance())  # fmt: skip
    arrays = dict(frames=np.asarray(frames, np.uint8), actions=np.asarray(actions, np.float32),
                  window_starts=np.asarray(starts, np.int64),
                  episode=np.asarray(episode, np.int64))  # fmt: skip
    if recorded is not None:
        arrays["recorded_poses"] = np.asarray(recorded, np.float32)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez_compressed(f, meta=np.array(json.dumps(doc, sort_keys=True)), **arrays)


def load_windows(path: Path, history: int, steps: int, n: int) -> tuple[dict, dict]:
    """``(arrays, meta)`` of the window file ``path``: its first ``n`` windows cut to
    ``history + steps`` frames (``window_starts``, ``frames``, ``actions``, and
    ``recorded_poses`` when the file has them); exits naming the file and what is wrong."""
    import json
    import zipfile

    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            arrays = {k: z[k] for k in z.files if k != "meta"}
    except (OSError, KeyError, ValueError, zipfile.BadZipFile) as e:
        raise SystemExit(f"--windows: {path}: not a readable window file ({e})") from None
    if meta.get("format") != WINDOW_FILE_FORMAT:
        raise SystemExit(f"--windows: {path} is not a window file (format "
                         f"{meta.get('format')!r}; write one with --save-windows)")  # fmt: skip
    missing = [k for k in ("frames", "actions", "window_starts") if k not in arrays]
    if missing:
        raise SystemExit(f"--windows: {path} lacks {missing}")
    scene = (meta.get("dataset", {}).get("metadata") or {}).get("scene")
    if scene != "push_t":
        raise SystemExit(f"--windows: {path} holds {scene} windows; T pose errors need push_t")
    if meta["history"] != history:
        raise SystemExit(f"--windows: {path} holds windows with {meta['history']} context "
                         f"frames, the world model needs {history}")  # fmt: skip
    if steps > meta["steps"] or n > meta["num_windows"]:
        raise SystemExit(f"--windows: {path} holds {meta['num_windows']} windows of "
                         f"{meta['steps']} steps, not {n} of {steps} (lower --episodes or "
                         f"--steps)")  # fmt: skip
    f, a = arrays["frames"], arrays["actions"]
    window = meta["history"] + meta["steps"]
    if (f.dtype != np.uint8 or f.shape[:2] != (meta["num_windows"], window)
            or a.shape[:2] != (meta["num_windows"], window - 1)
            or not np.all(np.isfinite(a))):  # fmt: skip
        raise SystemExit(f"--windows: {path}: frames {f.dtype} {f.shape} and actions {a.shape} "
                         f"do not hold {meta['num_windows']} windows of {window} frames "
                         f"(uint8 frames, finite actions)")  # fmt: skip
    out = dict(window_starts=arrays["window_starts"][:n], frames=f[:n, : history + steps],
               actions=a[:n, : history + steps - 1])  # fmt: skip
    if "episode" in arrays:
        out["episode"] = arrays["episode"][:n]
    if "recorded_poses" in arrays:
        out["recorded_poses"] = arrays["recorded_poses"][:n, :steps]
    return out, meta


def psnr_db(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """PSNR of uint8 frames ``[..., H, W, C]`` (dB, capped at 100)."""
    d = (a.astype(np.float64) - b.astype(np.float64)) / 255.0
    mse = np.mean(d * d, axis=(-3, -2, -1))
    return np.minimum(10.0 * np.log10(1.0 / np.maximum(mse, 1e-10)), 100.0)


def stat(x: np.ndarray, q: float) -> float | None:
    v = float(np.percentile(x, q, method="nearest"))
    return v if np.isfinite(v) else None


def _finite(v: float) -> float | None:
    return float(v) if np.isfinite(v) else None


def window_rows(starts: np.ndarray, pos_err: np.ndarray, yaw_err: np.ndarray, psnr: np.ndarray,
                pose_context: np.ndarray, pose_true: np.ndarray) -> list[dict]:
    """Per-window errors and how far the true T moved, then the errors by that motion.

    Args:
        starts: window starts ``[N]``.
        pos_err, yaw_err, psnr: per window and step ``[N, T]`` (cm, rad, dB; inf: no T).
        pose_context: the T's measured pose on the last context frame ``[N, 1, 3]``.
        pose_true: its measured pose on the true frames of the steps ``[N, T, 3]``.

    Returns:
        ``what = "window"`` rows (errors at step 16, if reached, and at the last step; the true
        T's largest displacement ``t_moved_cm`` and turn ``t_turned_rad`` from the context over
        the window), then two ``what = "by_motion"`` rows: median errors over the windows whose
        true T moves less than the median window's ``t_moved_cm`` (``less``) and over the rest
        (``more``), each with the range of ``t_moved_cm`` it covers: does the error come with
        the pushes the model must predict?
    """
    n, t = pos_err.shape
    moved_cm = np.nanmax(np.linalg.norm(pose_true[..., :2] - pose_context[..., :2], axis=-1),
                         axis=1) * 100.0  # fmt: skip
    dyaw = pose_true[..., 2] - pose_context[..., 2]
    turned = np.nanmax(np.abs(np.arctan2(np.sin(dyaw), np.cos(dyaw))), axis=1)
    at = sorted({k for k in (16, t) if k <= t})
    rows = []
    for i in range(n):
        row = {"what": "window", "window": i, "start": int(starts[i])}
        for k in at:
            row[f"pos_err_cm_step{k}"] = _finite(pos_err[i, k - 1])
            row[f"yaw_err_rad_step{k}"] = _finite(yaw_err[i, k - 1])
            row[f"psnr_db_step{k}"] = _finite(psnr[i, k - 1])
        row["t_moved_cm"], row["t_turned_rad"] = _finite(moved_cm[i]), _finite(turned[i])
        rows.append(row)
    order = np.argsort(np.where(np.isfinite(moved_cm), moved_cm, np.inf), kind="stable")
    less = np.zeros(n, bool)
    less[order[: n // 2]] = True
    for name, sel in (("less", less), ("more", ~less)):
        if not sel.any():
            continue
        row = {"what": "by_motion", "motion": name, "windows": int(sel.sum()),
               "t_moved_cm_min": _finite(moved_cm[sel].min()),
               "t_moved_cm_max": _finite(moved_cm[sel].max())}  # fmt: skip
        for k in at:
            for key, x in ((f"pos_err_cm_step{k}", pos_err), (f"yaw_err_rad_step{k}", yaw_err)):
                row[f"{key}_median"] = stat(x[sel, k - 1], 50)
        rows.append(row)
    return rows


# ---------------------------------------------------------------------- figures (PIL only)
def plot_errors(path: Path, steps: np.ndarray, panels: list[tuple[str, np.ndarray, np.ndarray]],
                xlabel: str = "step", labels: tuple[str, str] = ("median", "p90")):
    """One panel per (title, median, p90) vs step (or ``xlabel``; the two series named by
    ``labels``); matplotlib-free."""
    w, h, m = 420, 260, 44
    img = Image.new("RGB", (w * len(panels), h), "white")
    draw = ImageDraw.Draw(img)
    for i, (title, med, p90) in enumerate(panels):
        x0 = i * w
        ys = np.concatenate([med, p90])
        ys = ys[np.isfinite(ys)]
        top = float(ys.max()) * 1.05 if ys.size and ys.max() > 0 else 1.0

        def px(s, v, x0=x0, top=top):
            u = (s - steps[0]) / max(steps[-1] - steps[0], 1)
            return x0 + m + u * (w - 1.5 * m), h - m - min(v, top) / top * (h - 1.6 * m)

        draw.rectangle([x0 + m, 0.6 * m, x0 + w - 0.5 * m, h - m], outline="black")
        draw.text((x0 + m, 6), title, fill="black")
        for frac in (0.0, 0.5, 1.0):
            _, y = px(steps[0], top * frac)
            draw.text((x0 + 2, y - 5), f"{top * frac:.3g}", fill="black")
        for s in (steps[0], steps[len(steps) // 2], steps[-1]):
            x, _ = px(s, 0.0)
            draw.text((x - 6, h - m + 4), str(int(s)), fill="black")
        draw.text((x0 + w // 2 - 10, h - 16), xlabel, fill="black")
        for series, colour, label, dy in (
            (med, "#d0402a", labels[0], 0),
            (p90, "#3060d0", labels[1], 12),
        ):
            pts = [px(s, v) for s, v in zip(steps, series, strict=True) if np.isfinite(v)]
            if len(pts) > 1:
                draw.line(pts, fill=colour, width=2)
            elif pts:
                draw.ellipse([pts[0][0] - 2, pts[0][1] - 2, pts[0][0] + 2, pts[0][1] + 2], colour)
            draw.text((x0 + w - 2.2 * m, 0.6 * m + 4 + dy), label, fill=colour)
    path.parent.mkdir(parents=True, exist_ok=True)
    img.save(path)


def views(frame: np.ndarray) -> np.ndarray:
    """``[H, W, 3V]`` -> ``[H, V*W, 3]``."""
    v = frame.shape[-1] // 3
    return np.concatenate([frame[..., 3 * i : 3 * i + 3] for i in range(v)], axis=1)


def save_gif(path: Path, true: np.ndarray, gen: np.ndarray, h: int, size: int = 128):
    """``true`` / ``gen``: ``[G, h + T, H, W, C]`` (the context frames identical in both)."""
    scale = max(1, size // true.shape[2])
    frames = []
    for t in range(true.shape[1]):
        rows = []
        for g in range(true.shape[0]):
            a, b = views(true[g, t]), views(gen[g, t])
            sep = np.full((a.shape[0], 2, 3), 255 if t < h else 0, np.uint8)
            rows.append(np.concatenate([a, sep, b], axis=1))
            rows.append(np.full((2, rows[-1].shape[1], 3), 255, np.uint8))
        tile = np.concatenate(rows[:-1], axis=0).repeat(scale, 0).repeat(scale, 1)
        frames.append(Image.fromarray(tile))
    path.parent.mkdir(parents=True, exist_ok=True)
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=120, loop=0)


# ---------------------------------------------------------------------- main
def parse_args(argv):
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--run", type=Path, help="run directory of train/world_model.py")
    src.add_argument("--params", type=Path, help="inference checkpoint (save_params)")
    p.add_argument("--data", type=Path, help="dataset (default: the run's split.json dataset)")
    p.add_argument("--split", type=Path, help="split.json to take held-out episodes from")
    p.add_argument("--held-out-fraction", type=float, default=None,
                   help="take the held-out episodes of this split (with --split-seed) instead "
                        "of a split.json")
    p.add_argument("--split-seed", type=int, default=0, help="with --held-out-fraction")
    p.add_argument("--windows", type=Path, default=None,
                   help="evaluate on the fixed windows of this file (no --data)")
    p.add_argument("--save-windows", type=Path, default=None,
                   help="write the drawn windows to this file and stop")
    p.add_argument("--episodes", type=int, default=32, help="windows to evaluate")
    p.add_argument("--steps", type=int, default=64, help="generated steps per window")
    p.add_argument("--seed", type=int, default=0, help="window choice and sampler noise")
    p.add_argument("--sampler", choices=("euler", "heun"), default=None,
                   help="override the checkpoint's sampler (default: its own)")
    p.add_argument("--num-steps", type=int, default=None,
                   help="override the checkpoint's number of sampler steps")
    p.add_argument("--init-noise", choices=("unit", "sigma_max"), default=None,
                   help="override the starting noise: 'unit' N(0, I) (DIAMOND) or "
                   "'sigma_max' σ_max·N(0, I) (EDM; default: the checkpoint's own)")
    p.add_argument("--sigma-min", type=float, default=None,
                   help="override the schedule's smallest non-zero σ (default: the checkpoint's)")
    p.add_argument("--fast-variance", action="store_true",
                   help="the group norms take one-pass statistics (DenoiserConfig."
                   "fast_variance; the same parameters, fewer reduction kernels on a GPU)")
    p.add_argument("--min-coverage", type=float, default=0.0,
                   help="leave pixels covered by the T's colour no more than this out of the "
                   "pose measurement (0: weigh every pixel by its coverage; 0.2 ignores a "
                   "faint tint of the T's colour in generated frames; see "
                   "wpjax.segment.t_pose_from_frame)")
    p.add_argument("--gif-episodes", type=int, default=4)
    p.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = p.parse_args(argv)
    if args.windows is not None:
        given = [f for f, v in (("--data", args.data), ("--split", args.split),
                                ("--held-out-fraction", args.held_out_fraction),
                                ("--save-windows", args.save_windows)) if v is not None]
        if given:
            p.error(f"--windows fixes the windows: drop {' '.join(given)}")
    if args.held_out_fraction is not None:
        if args.split is not None or args.run is not None:
            p.error("--held-out-fraction replaces a split.json: not with --split or --run")
        if not 0 < args.held_out_fraction < 1:
            p.error(f"--held-out-fraction must be in (0, 1), got {args.held_out_fraction}")
    if args.episodes < 1 or args.steps < 1:
        p.error("--episodes and --steps must be >= 1")
    if not 0 <= args.min_coverage < 1:
        p.error(f"--min-coverage must be in [0, 1), got {args.min_coverage}")
    return args


def _read_split(path: Path) -> tuple[dict, Path]:
    """:func:`wpjax.runs.read_split`, exiting with its message on a bad file."""
    try:
        return read_split(path)
    except DatasetError as e:
        raise SystemExit(str(e)) from e


def _episode_list(split: dict, path: Path, key: str) -> list[int]:
    """The episode list ``key`` of the ``split.json`` ``split`` read from ``path``, in its
    order; a file without it exits naming both."""
    try:
        return [int(e) for e in split[key]]
    except (KeyError, TypeError, ValueError) as e:
        raise SystemExit(f"{path}: not a readable split.json (no list {key!r}: {e})") from e


def main(argv=None) -> int:
    args = parse_args(argv)
    params_dir = args.run / "params" if args.run else args.params
    wm, params = load_world_model(params_dir)
    try:
        wm = with_sampler(wm, args.sampler, args.num_steps, args.init_noise, args.sigma_min)
    except ValueError as e:
        raise SystemExit(f"--sampler/--num-steps/--init-noise/--sigma-min: {e}") from e
    wm = with_fast_variance(wm, args.fast_variance)
    h, steps = wm.history, args.steps
    if args.windows is not None:
        w, wmeta = load_windows(args.windows, h, steps, args.episodes)
        starts, frames, actions = w["window_starts"], w["frames"], w["actions"]
        recorded = w.get("recorded_poses")
        scene_config = wmeta["dataset"]["metadata"]["scene_config"]
        data, which = wmeta["dataset"]["path"], wmeta["episodes_from"]
        if args.run is not None and (args.run / "split.json").is_file():
            run_split = args.run / "split.json"
            trained = set(_episode_list(_read_split(run_split)[0], run_split, "train_episodes"))
            seen = sorted(trained & set(w.get("episode", np.zeros(0, int)).tolist()))
            if seen:
                raise SystemExit(f"--windows: {args.windows} has windows from episodes {seen} "
                                 f"that {args.run} trained on (its split.json); draw windows "
                                 f"from its held-out episodes with --save-windows")  # fmt: skip
    else:
        split_path = args.split or (args.run / "split.json" if args.run else None)
        split, split_data = _read_split(split_path) if split_path else (None, None)
        data = args.data or split_data
        if data is None:
            raise SystemExit("--data is required with --params (and no --split)")
        ds = load_dataset(data, verify=False)
        if ds.metadata.get("scene") != "push_t":
            raise SystemExit(
                f"{data}: T pose errors need a push_t dataset, got {ds.metadata.get('scene')}"
            )
        scene_config = ds.metadata["scene_config"]
        if split is not None:
            if split.get("episode_lengths") != ds.episode_lengths.tolist():
                raise SystemExit(f"{split_path}: its episode lengths do not match {data}")
            episodes = np.asarray(_episode_list(split, split_path, "held_out_episodes"),
                                  np.int64)  # fmt: skip
            which = "held_out"
        elif args.held_out_fraction is not None:
            _, episodes = train_test_split_episodes(ds.num_episodes, args.held_out_fraction,
                                                    args.split_seed)  # fmt: skip
            which = f"held_out (fraction {args.held_out_fraction}, split seed {args.split_seed})"
        else:
            episodes, which = np.arange(ds.num_episodes), "all"
        starts, frames, actions = recorded_windows(ds, data, h, steps, args.episodes,
                                                   args.seed, episodes)  # fmt: skip
        recorded = None
        if ds.has("poses"):
            recorded = np.stack([np.asarray(ds["poses"][s + h : s + h + steps, 0])
                                 for s in starts])  # fmt: skip
        if args.save_windows is not None:
            save_windows(args.save_windows, ds, starts, frames, actions, recorded, history=h,
                         steps=steps, seed=args.seed, episodes_from=which)  # fmt: skip
            print(f"wrote {portable_path(args.save_windows)}: {len(starts)} windows of {h} + "
                  f"{steps} frames from {which} episodes of {portable_path(data)}")
            return 0
    scene = make_scene("push_t", **scene_config)
    t0 = time.perf_counter()
    gen = recorded_rollout(wm, params, frames, actions, jax.random.key(args.seed))
    gen = np.asarray(jax.block_until_ready(gen))  # [N, T, H, W, C]
    rollout_s = time.perf_counter() - t0
    true = frames[:, h:]

    cover = args.min_coverage
    measure = jax.jit(jax.vmap(jax.vmap(
        lambda f: t_pose_from_frame(scene, f, min_coverage=cover))))  # fmt: skip
    pose_gen, pose_true = measure(jnp.asarray(gen)), measure(jnp.asarray(true))
    pos_err, yaw_err = (np.asarray(e, np.float64) for e in pose_errors(pose_gen, pose_true))
    missing = ~np.isfinite(pos_err)
    pos_err = np.where(missing, np.inf, pos_err * 100.0)  # cm
    yaw_err = np.where(missing, np.inf, yaw_err)
    psnr = psnr_db(gen, true)  # [N, T]
    meas = None
    if recorded is not None:
        mp, my = (np.asarray(e, np.float64) for e in pose_errors(pose_true, jnp.asarray(recorded)))
        meas = (
            np.where(np.isfinite(mp), mp * 100.0, np.inf),
            np.where(np.isfinite(my), my, np.inf),
        )

    rows = []
    for k in range(steps):
        row = {"what": "step", "step": k + 1}
        for name, x in (("psnr_db", psnr), ("pos_err_cm", pos_err), ("yaw_err_rad", yaw_err)):
            row[f"{name}_median"] = stat(x[:, k], 50)
            row[f"{name}_p90"] = stat(x[:, k], 90)
        row["t_missing_frac"] = float(missing[:, k].mean())
        if meas is not None:
            row["meas_pos_err_cm_median"] = stat(meas[0][:, k], 50)
            row["meas_yaw_err_rad_median"] = stat(meas[1][:, k], 50)
        rows.append(row)
    rows += window_rows(starts, pos_err, yaw_err, psnr, np.asarray(measure(jnp.asarray(
        frames[:, h - 1 : h]))), np.asarray(pose_true))  # fmt: skip
    for step, targets in TARGETS.items():
        if step > steps:
            continue
        r = rows[step - 1]
        row = {"what": "target", "step": step}
        for key, limit in targets.items():
            row[key] = r[key]
            row[f"{key}_target"] = limit
            row[f"{key}_meets_target"] = r[key] is not None and r[key] <= limit
        row["meets_target"] = all(row[f"{k}_meets_target"] for k in targets)
        rows.append(row)

    fig_dir = args.out.parent / "figures"
    stem = args.out.stem
    step_ix = np.arange(1, steps + 1)

    def series(name, q):
        return np.array(
            [np.nan if r[f"{name}_{q}"] is None else r[f"{name}_{q}"] for r in rows[:steps]]
        )

    plot_errors(
        fig_dir / f"{stem}_error.png",
        step_ix,
        [
            ("PSNR (dB)", series("psnr_db", "median"), series("psnr_db", "p90")),
            ("T position error (cm)", series("pos_err_cm", "median"), series("pos_err_cm", "p90")),
            ("T yaw error (rad)", series("yaw_err_rad", "median"), series("yaw_err_rad", "p90")),
        ],
    )
    g = min(args.gif_episodes, len(starts))
    if g > 0:
        gen_full = np.concatenate([frames[:g, :h], gen[:g]], axis=1)
        save_gif(fig_dir / f"{stem}.gif", frames[:g], gen_full, h)

    extra = {
        "params": portable_path(params_dir),
        "dataset": portable_path(data),
        "episodes_from": which,
        "windows_file": None if args.windows is None else dict(
            path=portable_path(args.windows), digest=files_digest(args.windows, content=True)),
        "window_starts": starts.tolist(),
        "history": h,
        "steps": steps,
        "seed": args.seed,
        "sampler": {"sampler": wm.config.edm.sampler, "num_steps": wm.config.edm.num_steps,
                    "init_noise": wm.config.edm.init_noise,
                    "sigma_min": wm.config.edm.sigma_min},
        "fast_variance": bool(wm.config.denoiser.fast_variance),
        "min_coverage": args.min_coverage,
        "rollout_s": rollout_s,
        "figures": [str(fig_dir / f"{stem}_error.png")]
                   + ([str(fig_dir / f"{stem}.gif")] if g > 0 else []),  # written ones only
    }
    write_results(args.out, rows, extra=extra)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
