r"""Progress reward (issue 6): does the learned energy rank the frames of held-out chunks by time?

    python eval/progress_reward.py --run runs/progress_push_t
    python eval/progress_reward.py --params DIR --data DATASET --split SPLIT --out runs/pr.json

For every length ``factor × L`` (``--factors``, default 0.5, 1, 2, 4 times the training chunk
length ``L`` recorded with the parameters; 71 steps = 12.8 s for push-T) up to ``--chunks``
windows lying inside one held-out episode are drawn without replacement by
``numpy.random.default_rng(--seed)``. Each window's first frame is the start, its last the goal,
and ``f(s_t | s_start, s_goal)`` is computed for every frame (``jit(vmap(values))``). Until
goal-directed demonstrations exist these are play-data chunks, as in training; on a
demonstration dataset (``metadata.kind == "demos"``) they are demonstration chunks.

Episodes: with ``--run`` (a run directory of ``train/progress.py``: ``params/`` and
``split.json``) only its held-out episodes are used; with ``--params`` every episode of ``--data``
is, unless ``--split`` names a ``split.json``. A length longer than every usable episode is an
error naming it.

Rows: ``what = "length"`` per factor: ``steps``, ``seconds``, ``chunks``, ``episodes`` (how many
distinct episodes those windows lie in), the Spearman rank
correlation of value with time over the chunks (:func:`wpjax.rewards.latent.spearman`, 0 for a
chunk where the value is constant; mean, median, 10th percentile, min, fraction >= 0.9) and the
mean value at the start and at the end; then ``what = "target"`` rows for the factors <= 1
(within the training length): ``spearman_mean >= 0.9`` and ``meets_target``.

Ground-truth references next to each length, where the dataset records ``poses`` (a wpjax
scene; absent, i.e. None, for an imported dataset), from the recorded states and
:func:`wpjax.rewards.encoders.state_distance` (default units 5 cm and 0.5 rad):
``reference_object_spearman_mean`` / ``_median`` rank time by the negative distance of each
frame's object poses to the goal frame's, i.e. what a perfect distance-to-goal reward would
score on the same chunks; ``reference_object_two_sided_*`` by the distance to the start frame
minus the distance to the goal frame, which also sees how far a frame has come;
``reference_state_*`` and ``reference_state_two_sided_*`` add the pusher (weight 0.25; None
without ``qpos``). Play chunks wander (objects are pushed away from where they end and back),
so these are well below 1: they say how much of a chunk's time course the states themselves
give away, and an energy that beats them has learned more than distances.

Figure next to the JSON: ``figures/<stem>.png``, one panel per length, value vs time (s) for
the first ``--plot-runs`` chunks (thin) and their mean (bold), as in the paper's figure.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import numpy as np
from PIL import Image, ImageDraw

import wpjax  # noqa: F401  (sets XLA flags before JAX starts)
from wpjax.checkpoint import portable_path
from wpjax.data import choose_window_starts, load_dataset
from wpjax.results import write_results
from wpjax.rewards import progress as progress_lib
from wpjax.rewards.encoders import ObjectiveConfig, scene_info, state_distance, yaw_periods
from wpjax.rewards.latent import spearman
from wpjax.runs import read_split

DEFAULT_OUT = Path(__file__).parent / "results" / "progress_reward.json"
REFERENCES = ("object", "state", "object_two_sided", "state_two_sided")
TARGET = 0.9  # mean Spearman correlation within the training chunk length
FRAMES_PER_CALL = 4096  # frames encoded per jitted call (chunks are grouped to about this)
COLOURS = ("#d0402a", "#3060d0", "#2a9d50", "#9040c0", "#d08020", "#20a0b0", "#b03060",
           "#607020", "#404040", "#c06090")  # fmt: skip


def plot_values(path: Path, panels: list[tuple[str, np.ndarray, np.ndarray]]) -> None:
    """One panel per ``(title, times [T], values [R, T])``: each run thin, their mean bold;
    PIL only (no matplotlib on the GPU machines), values of any sign."""
    w, h, m = 360, 260, 46
    img = Image.new("RGB", (w * len(panels), h), "white")
    draw = ImageDraw.Draw(img)
    for i, (title, times, values) in enumerate(panels):
        x0 = i * w
        lo, hi = float(values.min()), float(values.max())
        pad = 0.05 * (hi - lo) if hi > lo else 0.5
        lo, hi = lo - pad, hi + pad

        def px(t, v, x0=x0, lo=lo, hi=hi, times=times):
            u = (t - times[0]) / max(times[-1] - times[0], 1e-9)
            return x0 + m + u * (w - 1.5 * m), h - m - (v - lo) / (hi - lo) * (h - 1.6 * m)

        draw.rectangle([x0 + m, 0.6 * m, x0 + w - 0.5 * m, h - m], outline="black")
        draw.text((x0 + m, 6), title, fill="black")
        for frac in (0.0, 0.5, 1.0):
            v = lo + frac * (hi - lo)
            draw.text((x0 + 2, px(times[0], v)[1] - 5), f"{v:.3g}", fill="black")
        for t in (times[0], times[len(times) // 2], times[-1]):
            draw.text((px(t, lo)[0] - 8, h - m + 4), f"{t:.3g}", fill="black")
        draw.text((x0 + w // 2 - 20, h - 16), "time (s)", fill="black")
        for r, run in enumerate(values):
            draw.line([px(t, v) for t, v in zip(times, run, strict=True)],
                      fill=COLOURS[r % len(COLOURS)], width=1)  # fmt: skip
        draw.line([px(t, v) for t, v in zip(times, values.mean(0), strict=True)], fill="black",
                  width=3)  # fmt: skip
    path.parent.mkdir(parents=True, exist_ok=True)
    img.save(path)


def reference_spearman(poses: np.ndarray, pusher: np.ndarray | None, starts: np.ndarray, n: int,
                       periods) -> dict[str, np.ndarray | None]:  # fmt: skip
    """Per chunk ``[N]``, the Spearman correlation of time with ground-truth scores of each frame.

    ``"object"``: the negative distance of the object poses to the chunk's last frame's;
    ``"object_two_sided"``: the distance to the first frame's minus the distance to the last's
    (a frame far from the start and near the goal is late). ``"state"`` and
    ``"state_two_sided"`` add the pusher (None when ``pusher`` is None).

    Args:
        poses: recorded object poses ``[steps, n_bodies, 3]`` of the whole dataset.
        pusher: recorded pusher positions ``[steps, 2]``, or None.
        starts: first step of each chunk ``[N]``.
        n: chunk length.
        periods: yaw symmetry period of each body.
    """
    units = ObjectiveConfig()
    idx = np.asarray(starts)[:, None] + np.arange(n)  # [N, n]
    p = np.asarray(poses, np.float32)[idx]  # [N, n, bodies, 3]
    q = None if pusher is None else np.asarray(pusher, np.float32)[idx]  # [N, n, 2]

    def dist(e: slice):  # [N, n] distance of every frame to the frame ``e`` selects
        with_q = () if q is None else (q, q[:, e])
        return {"object": np.asarray(state_distance(p, p[:, e], periods, units)),
                "state": None if q is None else
                np.asarray(state_distance(p, p[:, e], periods, units, *with_q))}  # fmt: skip

    to_goal, from_start = dist(slice(-1, None)), dist(slice(0, 1))
    scores = {}
    for k in ("object", "state"):
        ok = to_goal[k] is not None
        scores[k] = -to_goal[k] if ok else None
        scores[f"{k}_two_sided"] = from_start[k] - to_goal[k] if ok else None
    t = np.arange(n)
    return {k: None if s is None else np.nan_to_num([spearman(x, t) for x in s], nan=0.0)
            for k, s in scores.items()}  # fmt: skip


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--run", type=Path, help="run directory of train/progress.py")
    src.add_argument("--params", type=Path, help="inference checkpoint (progress.save)")
    p.add_argument("--data", type=Path, help="dataset (default: the run's split.json dataset)")
    p.add_argument("--split", type=Path, help="split.json to take held-out episodes from")
    p.add_argument("--factors", default="0.5,1,2,4", help="lengths in training chunk lengths")
    p.add_argument("--chunks", type=int, default=100, help="chunks per length")
    p.add_argument("--plot-runs", type=int, default=10, help="chunks drawn per panel")
    p.add_argument("--seed", type=int, default=0, help="chunk choice")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT)
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    params_dir = args.run / "params" if args.run else args.params
    split_path = args.split or (args.run / "split.json" if args.run else None)
    split, split_data = read_split(split_path) if split_path else (None, None)
    data = args.data or split_data
    if data is None:
        raise SystemExit("--data is required with --params (and no --split)")
    try:
        factors = [float(f) for f in args.factors.split(",") if f.strip()]
    except ValueError:
        raise SystemExit(f"--factors must be comma-separated numbers: {args.factors!r}") from None
    if not factors or min(factors) <= 0 or args.chunks < 1 or args.plot_runs < 0:
        raise SystemExit("--factors must be positive, --chunks >= 1 and --plot-runs >= 0")
    ds = load_dataset(data, verify=False)
    reward, params, info = progress_lib.load(params_dir)
    chunk = int(info["chunk"])
    dt = float(info.get("dt") or ds.metadata.get("dt") or 1.0)
    res = ds["frames"].shape[1:]
    if res[-1] != reward.config.frame_channels:
        raise SystemExit(f"{data}: frames {list(res)} do not have the model's "
                         f"{reward.config.frame_channels} channels")  # fmt: skip
    if split is not None:
        if split["episode_lengths"] != ds.episode_lengths.tolist():
            raise SystemExit(f"{split_path}: its episode lengths do not match {data}")
        episodes, which = np.asarray(split["held_out_episodes"], np.int64), "held_out"
    else:
        episodes, which = np.arange(ds.num_episodes), "all"
    if episodes.size == 0:
        raise SystemExit(f"{split_path}: no held-out episodes to evaluate on")
    values_fn = jax.jit(jax.vmap(reward.chunk_values, in_axes=(None, 0)))
    if ds.has("poses"):
        scene, _, pusher = scene_info(ds)
        poses = np.asarray(ds["poses"], np.float32)
        periods = yaw_periods(scene, poses.shape[1])

    bounds = np.cumsum(ds.episode_lengths)

    def episode_of(steps: np.ndarray) -> np.ndarray:
        return np.searchsorted(bounds, steps, side="right")

    rows, targets, panels, chosen = [], [], [], {}
    for factor in factors:
        n = max(2, round(factor * chunk))
        try:
            starts = choose_window_starts(ds.episode_lengths, n, args.chunks, [args.seed, n],
                                          episodes)
        except ValueError as e:
            raise SystemExit(f"{data}: length {factor} x {chunk} = {n} steps does not fit the "
                             f"{which} episodes {episodes.tolist()} ({e})") from None  # fmt: skip
        group = min(len(starts), max(1, FRAMES_PER_CALL // n))
        values = []
        for g in range(0, len(starts), group):
            part = starts[g : g + group]
            part = np.concatenate([part, np.repeat(part[-1:], group - len(part))])  # one shape
            frames = np.stack([np.asarray(ds["frames"][s : s + n]) for s in part])
            values.append(np.asarray(values_fn(params, frames)))
        values = np.concatenate(values)[: len(starts)]  # [N, n]
        # [N]; a constant value ranks nothing: 0
        rho = np.nan_to_num([spearman(v, np.arange(n)) for v in values], nan=0.0)
        row = {
            "what": "length", "factor": factor, "steps": n, "seconds": n * dt,
            "chunks": len(starts), "episodes": int(np.unique(episode_of(starts)).size),
            "spearman_mean": float(rho.mean()),
            "spearman_median": float(np.median(rho)),
            "spearman_p10": float(np.percentile(rho, 10)), "spearman_min": float(rho.min()),
            "frac_spearman_ge_0_9": float((rho >= TARGET).mean()),
            "value_start_mean": float(values[:, 0].mean()),
            "value_end_mean": float(values[:, -1].mean()),
        }  # fmt: skip
        ref = (reference_spearman(poses, pusher, starts, n, periods) if ds.has("poses")
               else dict.fromkeys(REFERENCES))  # fmt: skip
        for k, r in ref.items():
            row[f"reference_{k}_spearman_mean"] = None if r is None else float(r.mean())
            row[f"reference_{k}_spearman_median"] = None if r is None else float(np.median(r))
        rows.append(row)
        chosen[str(n)] = starts.tolist()
        if factor <= 1:
            targets.append({"what": "target", "factor": factor, "steps": n,
                            "spearman_mean": row["spearman_mean"], "spearman_mean_target": TARGET,
                            "meets_target": row["spearman_mean"] >= TARGET})  # fmt: skip
        if args.plot_runs:
            title = f"{factor:g}x = {n} steps ({n * dt:.1f} s), Spearman {row['spearman_mean']:.3f}"
            panels.append((title, np.arange(n) * dt, values[: args.plot_runs]))

    figure = args.out.parent / "figures" / f"{args.out.stem}.png"
    if panels:
        plot_values(figure, panels)
    extra = {
        "params": portable_path(params_dir),
        "dataset": portable_path(data),
        "episodes_from": which,
        "train_chunk_steps": chunk,
        "train_min_chunk_steps": int(info.get("min_chunk", chunk)),
        "dt_s": dt,
        "seed": args.seed,
        "note": ("demonstration" if ds.metadata.get("kind") == "demos" else "play-data")
                + " chunks (start = first frame, goal = last frame); 'episodes' counts the "
                "episodes a length's chunks come from (overlapping windows of one episode are "
                "not independent)",
        "window_starts": chosen,
        "figures": [portable_path(figure)] if panels else [],
    }  # fmt: skip
    write_results(args.out, rows + targets, extra=extra)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
