r"""How the push-T table's rewards value the T at the goal position as its yaw turns away from
the goal's: a diagnostic of spurious optima (a reward that also peaks at a wrong yaw leads a
short search to centre the T in the wrong orientation).

    python eval/reward_yaw_profile.py --starts-from eval/starts/push_t_seed7.npz   # CPU, ~1 min
    python eval/reward_yaw_profile.py --data data/push_t_play      # CPU, about 2 minutes
    python eval/reward_yaw_profile.py --data runs/push_t_play --num-starts 2 --offsets 13 \
        --out runs/reward_yaw_profile.json                            # a quick check

Starts: the table's (:func:`wpjax.agent.tasks.held_out_starts`, ``--start-seed`` 7, the first
``--num-starts``, default all 100; with ``--held-out-fraction`` and ``--split-seed`` as in
``eval/push_t_table.py``). ``--starts-from`` takes them from a start file
(``eval/starts/push_t_seed7.npz``, :func:`wpjax.agent.tasks.load_starts`) or from the
``starts`` record of a table JSON (each start's camera frame rendered from its recorded state)
instead of drawing them from ``--data``. Drawing them from play data regenerated on another
machine gives the same episodes and steps but, MJX being chaotic over a 1,250-step episode,
other states: 84 of the 100 starts recorded from an H100's play data lie more than 0.1 cm
(median 17 cm) from the CPU's, of which the start file was made.

For each start and each yaw offset δ of ``--offsets`` evenly spaced values in [−π, π], the
frame is :func:`wpjax.agent.tasks.goal_image` of the goal pose turned by δ (so the T sits at
the goal position and the pusher where the goal frame puts it), and each reward of
``--rewards`` (default: all three of the table, from the shipped checkpoints; also
``pixels_masked``, the masked latent distance on the raw frame with no encoder, which shows
what plain image similarity makes of a turned T) scores it against that start's goal exactly
as the table's MCTS does (``value_fn`` with the goal of ``goal_fn``; the progress reward's
start frame is the start's camera frame).

Rows, per reward: ``argmax_offset_median`` (rad, wrap-aware absolute) and
``argmax_within_0.3rad`` (share of starts whose best yaw is within 0.3 rad of the goal's); a
*spurious optimum* is a local maximum of a start's (circular) profile farther than ``--margin``
(0.5 rad) from the goal yaw: ``spurious_frac`` (share of starts with one),
``spurious_offset_median`` (rad, over those starts) and ``spurious_rel_median`` (over all starts,
0 where there is none) of the highest one's relative height (v(spurious) − v_min) /
(v(goal) − v_min), v_min the profile's lowest value: 1 means a wrong yaw scores as well as the
right one, 0 as badly as the worst. A local maximum can be a wiggle of a few thousandths or
the top of a second hill: ``trap_depth`` (per start, in the same relative units) is how far a
search must go down from a spurious optimum to reach higher ground, the easier way round, for
the deepest one (0 where there is none); the rows give its median and ``trap_frac_0.1``, the
share of starts with a trap 0.1 deep or deeper.

With ``--at start`` the T sits at the start's position instead (the goal yaw turned by each
offset, the pusher placed clear of it): the landscape a search sees before the T has been
moved, where a reward that knows the goal should still prefer the goal's yaw (a progress
reward need not: from far away a demonstration may pass through other yaws first). No
position sweep is taken then.

The position sweep asks whether a reward sees a miss in position as well as one in yaw: the
T at the goal yaw moved by each of ``--radii`` (cm, default 1, 2.5, 5, 7.5, 10) in
``--directions`` (8) evenly spaced directions. ``shift_drop_<r>cm_median`` is the goal's value
minus the mean over directions at that radius, in the yaw profile's units (per start, the goal
yaw's value minus the profile's lowest is 1), so 0 means the reward cannot tell a T
``r`` cm off from one on the goal; ``yaw_drop_0.3rad_median`` is the same for a turn of ±0.3
rad, the success threshold in yaw, for comparison. ``per_start``: those numbers for every start
and reward; ``profiles``: per reward, the median and the maximum over starts of the profiles,
each min-max scaled, which the figure (``figures/<stem>.png`` next to the JSON) plots.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from world_model_fidelity import plot_errors  # noqa: E402

import wpjax  # noqa: E402,F401  (XLA flags before JAX starts)
from wpjax.agent import tasks  # noqa: E402
from wpjax.checkpoint import portable_path  # noqa: E402
from wpjax.data import DatasetError, load_dataset  # noqa: E402
from wpjax.results import write_results  # noqa: E402
from wpjax.sim import make_scene  # noqa: E402
from wpjax.sim.metrics import wrap_angle  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CHECKPOINTS = {"geometric": ROOT / "checkpoints/tracker_push_t",
               "progress": ROOT / "checkpoints/progress_push_t",
               "latent_masked": ROOT / "checkpoints/encoder_push_t"}  # fmt: skip
DEFAULT_OUT = ROOT / "eval/results/reward_yaw_profile.json"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python eval/reward_yaw_profile.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--data", type=Path, help="push-T play dataset (the starts drawn from it)")
    src.add_argument("--starts-from", type=Path,
                     help="a start file (.npz) or a push-T table JSON that records its starts")
    p.add_argument("--rewards", nargs="+", default=list(tasks.REWARDS),
                   choices=(*tasks.REWARDS, PIXELS))
    for name, path in CHECKPOINTS.items():
        p.add_argument(f"--{name.replace('_', '-')}", type=Path, default=path,
                       help=f"checkpoint of the {name} reward (default: the shipped one)")
    p.add_argument("--num-starts", type=int, default=100, help="the first N of the table's starts")
    p.add_argument("--start-seed", type=int, default=7, help="the table's start seed")
    p.add_argument("--held-out-fraction", type=float, default=0.1)
    p.add_argument("--split-seed", type=int, default=0)
    p.add_argument("--offsets", type=int, default=73, help="yaw offsets in [-pi, pi]")
    p.add_argument("--margin", type=float, default=0.5, help="rad around the goal yaw")
    p.add_argument("--radii", type=float, nargs="*", default=[1.0, 2.5, 5.0, 7.5, 10.0],
                   help="cm: the position sweep's distances (none: no position sweep)")
    p.add_argument("--directions", type=int, default=8, help="position sweep directions")
    p.add_argument("--at", choices=("goal", "start"), default="goal",
                   help="where the T sits for the yaw profile: the goal position, or the "
                        "start's (no position sweep then)")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = p.parse_args(argv)
    if args.num_starts < 1 or args.offsets < 5 or not 0 < args.margin < np.pi:
        p.error("--num-starts must be >= 1, --offsets >= 5 and --margin in (0, pi)")
    if any(not 0 < r <= 15 for r in args.radii) or args.directions < 1:
        p.error("--radii must be in (0, 15] cm and --directions >= 1")
    return args


PIXELS = "pixels_masked"  # the untrained baseline: masked latent distance on the raw frame
TRAP = 0.1  # a spurious optimum this deep (relative units) or deeper is counted as a trap


def per_start_stats(offsets: np.ndarray, values: np.ndarray, margin: float) -> dict:
    """Per start of profiles ``values [S, K]`` over yaw ``offsets [K]``: the best yaw's
    distance from the goal's (``argmax_offset``, rad) and the highest spurious optimum, a local
    maximum of the circular profile farther than ``margin`` from the goal yaw
    (``spurious_offset``, rad, NaN where there is none; ``spurious_rel``, its relative height,
    0 where there is none). Arrays ``[S]``."""
    dist = np.abs(np.asarray(wrap_angle(offsets)))
    v = values[:, :-1] if np.isclose(offsets[-1] - offsets[0], 2 * np.pi) else values
    d = dist[: v.shape[1]]  # -pi and pi are one yaw: drop the repeat
    at_goal, low = v[:, np.argmin(d)], v.min(axis=1)
    local = (v > np.roll(v, 1, axis=1)) & (v >= np.roll(v, -1, axis=1)) & (d[None] > margin)
    cand = np.where(local, v, -np.inf)
    k = np.argmax(cand, axis=1)
    has = local.any(axis=1)
    rel = (cand[np.arange(len(k)), k] - low) / np.maximum(at_goal - low, 1e-12)
    depth = np.array([max((descent(row, j) for j in np.flatnonzero(is_max)), default=0.0)
                      for row, is_max in zip(v, local, strict=True)])  # fmt: skip
    return {"argmax_offset": d[np.argmax(v, axis=1)],
            "spurious_offset": np.where(has, d[k], np.nan),
            "spurious_rel": np.where(has, rel, 0.0),
            "trap_depth": depth / np.maximum(at_goal - low, 1e-12)}  # fmt: skip


def descent(v: np.ndarray, j: int) -> float:
    """How far one must go down from the local maximum ``j`` of the circular profile ``v`` to
    reach a higher value, the easier way round: for each direction, ``v[j]`` minus the lowest
    value passed before the first higher one, and the smaller of the two (0 for the global
    maximum, which has no higher ground)."""
    k = len(v)
    drops = []
    for step in (1, -1):
        path = v[(j + step * np.arange(1, k)) % k]
        above = np.flatnonzero(path > v[j])
        if above.size:
            drops.append(v[j] - path[: above[0]].min(initial=v[j]))
    return float(min(drops, default=0.0))


def profile_stats(offsets: np.ndarray, values: np.ndarray, margin: float) -> dict:
    """The rows' summary of :func:`per_start_stats` (see the module docstring)."""
    s = per_start_stats(offsets, values, margin)
    has = np.isfinite(s["spurious_offset"])
    return {"argmax_offset_median": float(np.median(s["argmax_offset"])),
            "argmax_within_0.3rad": float(np.mean(s["argmax_offset"] <= 0.3)),
            "spurious_frac": float(np.mean(has)),
            "spurious_offset_median": float(np.median(s["spurious_offset"][has]))
            if has.any() else None,
            "spurious_rel_median": float(np.median(s["spurious_rel"])),
            "trap_depth_median": float(np.median(s["trap_depth"])),
            f"trap_frac_{TRAP:g}": float(np.mean(s["trap_depth"] >= TRAP))}  # fmt: skip


YAW_STEP = 0.3  # rad: the success threshold, the yaw miss a position miss is compared with


def shift_moves(radii_cm, directions: int) -> np.ndarray:
    """The position sweep: ``[R * D, 3]`` moves ``(dx, dy, 0)`` in metres, radius-major."""
    ang = 2 * np.pi * np.arange(directions) / directions
    return np.array([(r / 100 * np.cos(a), r / 100 * np.sin(a), 0.0)
                     for r in radii_cm for a in ang])  # fmt: skip


def shift_stats(offsets: np.ndarray, values: np.ndarray, shifted: np.ndarray,
                radii_cm) -> dict:
    """What a position miss costs each start, next to a yaw miss, in the units of the yaw
    profile ``values [S, K]`` (its range from the goal yaw's value down to its lowest value is
    1). ``shifted [S, R, D]``: the values of the T at the goal yaw moved by each radius and
    direction. ``shift_drop_<r>cm``: the goal's value minus the mean over directions at that
    radius (0: the reward cannot see the miss; negative: it prefers the miss);
    ``yaw_drop_0.3rad``: the same for a turn of ±0.3 rad (interpolated). Arrays ``[S]``."""
    d = np.asarray(wrap_angle(offsets))
    at_goal = values[:, np.argmin(np.abs(d))]
    scale = np.maximum(at_goal - values.min(axis=1), 1e-12)
    yaw = np.array([np.mean(np.interp([-YAW_STEP, YAW_STEP], offsets, v)) for v in values])
    out = {f"yaw_drop_{YAW_STEP:g}rad": (at_goal - yaw) / scale}
    for j, r in enumerate(radii_cm):
        out[f"shift_drop_{r:g}cm"] = (at_goal - shifted[:, j].mean(axis=1)) / scale
    return out


def scaled(values: np.ndarray) -> np.ndarray:
    """Each profile min-max scaled to [0, 1]."""
    lo, hi = values.min(axis=1, keepdims=True), values.max(axis=1, keepdims=True)
    return (values - lo) / np.maximum(hi - lo, 1e-12)


def plot(path: Path, offsets: np.ndarray, profiles: dict[str, np.ndarray]) -> None:
    """One panel per reward: the median and the maximum over starts of each start's profile,
    min-max scaled, against the yaw offset (rad)."""
    panels = []
    for name, v in profiles.items():
        u = scaled(v)
        panels.append((f"{name}: value (min-max per start)", np.median(u, axis=0),
                       u.max(axis=0)))  # fmt: skip
    plot_errors(path, offsets, panels, xlabel="yaw offset (rad)", labels=("median", "max"))


def recorded_starts(args) -> tuple:
    """``(scene, starts)``: the first ``--num-starts`` of the starts of ``--starts-from``: a
    start file's with their camera histories, or a table's ``starts`` record
    (:func:`push_t_table.starts_from_record`) with each start's frame rendered from its state
    as the only frame of its history. Exits with a message naming what is wrong."""
    import json

    from push_t_table import starts_from_record

    path = args.starts_from
    if path.suffix == ".npz":
        try:
            starts, meta = tasks.load_starts(path)
        except ValueError as e:
            raise SystemExit(f"--starts-from: {e}") from e
        doc, res = dict(config=meta, starts=None), int(starts.frames.shape[2])
    else:
        try:
            doc = json.loads(path.read_text())
        except (OSError, ValueError) as e:
            raise SystemExit(f"--starts-from: {path} is not a readable results file ({e})") from e
        if not isinstance(doc, dict) or "starts" not in doc:
            raise SystemExit(f"--starts-from: {path} records no starts")
    cfg = doc.get("config", {})
    for key in ("held_out_fraction", "split_seed"):
        if key in cfg and cfg[key] != getattr(args, key):
            raise SystemExit(f"--{key.replace('_', '-')} {getattr(args, key)} differs from the "
                             f"{cfg[key]} of the starts recorded in {path}")  # fmt: skip
    if doc["starts"] is not None:
        try:
            starts, res = starts_from_record(doc["starts"], path)
        except ValueError as e:
            raise SystemExit(f"--starts-from: {e}") from e
    if starts.seed != args.start_seed:
        raise SystemExit(f"--starts-from: {path} records starts of seed {starts.seed}, not "
                         f"--start-seed {args.start_seed}")  # fmt: skip
    if len(starts) < args.num_starts:
        raise SystemExit(f"--starts-from: {path} records {len(starts)} starts, fewer than "
                         f"--num-starts {args.num_starts}")  # fmt: skip
    starts = starts.take(np.arange(args.num_starts))
    scene = make_scene("push_t", resolution=res)
    if doc["starts"] is None:  # a start file: the recorded camera frames
        return scene, starts
    frames = np.asarray(jax.jit(jax.vmap(scene.render))(
        jax.tree.map(jnp.asarray, starts.sim)))  # fmt: skip
    return scene, tasks.StartSet(sim=starts.sim, frames=frames[:, None],
                                 actions=np.zeros((len(starts), 1, 2), np.float32),
                                 episode=starts.episode, step=starts.step, seed=starts.seed)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.starts_from is not None:
        scene, starts = recorded_starts(args)
    else:
        try:
            ds = load_dataset(args.data, verify=False)
        except DatasetError as e:
            raise SystemExit(f"--data: {e}") from e
        if ds.metadata.get("scene") != "push_t":
            raise SystemExit(f"--data: a push_t dataset is needed, got "
                             f"{ds.metadata.get('scene')}")  # fmt: skip
        scene = make_scene("push_t", **ds.metadata["scene_config"])
        starts = tasks.held_out_starts(ds, args.num_starts, args.start_seed, 4,
                                       args.held_out_fraction, args.split_seed)  # fmt: skip
    offsets = np.linspace(-np.pi, np.pi, args.offsets)
    goal = jnp.asarray(scene.goal)

    @jax.jit
    def frames_of(sim):  # [K, H, W, C]: the goal frame with the T turned by each offset
        at = goal if args.at == "goal" else goal.at[0, :2].set(scene.poses(sim)[0, :2])
        return tasks.turned_goal_images(scene, sim, at, offsets)

    moves = shift_moves(args.radii, args.directions)
    shape = (len(args.radii), args.directions)

    @jax.jit
    def moved_of(sim):  # [R * D, H, W, C]: the goal frame with the T moved by each shift
        return tasks.moved_goal_images(scene, sim, goal, moves)

    sims = [jax.tree.map(lambda x, i=i: jnp.asarray(x)[i], starts.sim) for i in range(len(starts))]
    frames = [frames_of(sim) for sim in sims]
    sweep = bool(args.radii) and args.at == "goal"
    shift_frames = [moved_of(sim) for sim in sims] if sweep else None
    stats = {}
    profiles, rows = {}, []
    for name in args.rewards:
        if name == PIXELS:
            from wpjax.rewards.encoders import pixel_encoder

            method = tasks.latent_masked_method(*pixel_encoder(scene.config.resolution), scene)
        else:
            path = getattr(args, name)
            try:
                method = tasks.load_method(name, path, scene)
            except Exception as e:  # noqa: BLE001  (the loaders raise several kinds)
                raise SystemExit(f"--{name.replace('_', '-')} {path}: {e}") from e
        score = jax.jit(lambda f, g, m=method: m.value_fn(m.params, f, g))
        v, w = [], []
        for i, sim in enumerate(sims):
            g = method.goal_fn(method.params, jnp.asarray(starts.frames[i, -1]),
                               tasks.goal_image(scene, sim), goal)  # fmt: skip
            v.append(np.asarray(score(frames[i], g), np.float64))
            if shift_frames is not None:
                w.append(np.asarray(score(shift_frames[i], g), np.float64).reshape(shape))
        profiles[name] = np.stack(v)
        drops = shift_stats(offsets, profiles[name], np.stack(w), args.radii) if w else {}
        stats[name] = {**per_start_stats(offsets, profiles[name], args.margin), **drops}
        rows.append(dict(reward=name, starts=len(starts), offsets=args.offsets,
                         **profile_stats(offsets, profiles[name], args.margin),
                         **{f"{k}_median": float(np.median(x)) for k, x in drops.items()}))
        print(f"{name}: {rows[-1]}", flush=True)
    fig = args.out.parent / "figures" / f"{args.out.stem}.png"
    plot(fig, offsets, profiles)
    write_results(args.out, rows, extra=dict(
        starts=dict(seed=args.start_seed, count=len(starts),
                    source=portable_path(args.starts_from or args.data),
                    states="recorded" if args.starts_from else "drawn from the play data"),
        offsets=offsets.tolist(), margin=args.margin,
        at=args.at,
        shifts=dict(radii_cm=list(args.radii), directions=args.directions) if sweep else None,
        checkpoints={n: portable_path(getattr(args, n)) for n in args.rewards if n != PIXELS},
        profiles={n: {"median_scaled": np.round(np.median(scaled(v), axis=0), 4).tolist(),
                      "max_scaled": np.round(scaled(v).max(axis=0), 4).tolist()}
                  for n, v in profiles.items()},
        per_start=[dict(reward=n, start=i, episode=int(starts.episode[i]),
                        step=int(starts.step[i]),
                        **{k: (None if not np.isfinite(x[i]) else round(float(x[i]), 4))
                           for k, x in stats[n].items()})
                   for n in profiles for i in range(len(starts))],
        figures=[portable_path(fig)],
    ))  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
