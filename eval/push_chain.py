r"""Push-chain: reach a deformable chain's shape in a goal image taken from play data.

    python eval/push_chain.py --data data/push_chain_play --world-model runs/wm_push_chain/params \
        --prior runs/prior_push_chain/params --encoder runs/encoder_push_chain/params   # GPU
    python eval/push_chain.py --tiny --data runs/push_chain_tiny --world-model … --prior … \
        --out runs/push_chain_tiny.json                                           # a CPU check

Problems (fixed, documented, never tuned on): for each length ``L`` of ``--lengths`` (8 16 32
64 steps), ``--per-length`` (20) chunks of held-out play episodes (the world model's episode
split, ``--held-out-fraction`` 0.1, ``--split-seed`` 0) drawn with ``--seed`` (13) + ``L``: the
chunk's first state is the start (with its ``h``-frame history), its last frame the goal image
and its last state the goal. The agent (MCTS + CEM-MPC in the world model, execution on the MJX
scene, re-planning on image drift) plans on the masked latent distance to the goal image (the
chain's colour mask; ``--encoder`` an encoder run of ``train/encoder.py`` or ``pixel``).

Measured on the simulator's ground truth, at the last executed step: the IoU of the chain's
mask with the goal's, and its coverage (the fraction of the final chain lying on the goal
chain), both from amodal masks at ``--metric-resolution`` (128) px; the same for the start,
as the do-nothing reference. Per length: mean and median of both, the best and the worst
problem, and how many problems the agent left ``idle`` (it executed no step: no plan had a
positive predicted return), ``raised`` or ``lowered`` (the IoU changed by more than 0.02),
and how many were ``matched_at_start`` (start IoU at least 0.95: the chain hardly moved in the
chunk, so doing nothing nearly solves it). Multi-modality: the problems of
``--multimodal-length`` (32) run again with another planner key; the report gives the mean
distance between the two runs' pusher paths and the IoU between their final chains (1 and
0 cm: the same strategy), the pairs in which neither run executed a step (``idle_pairs``) and
the mean path distance over the others.

The runs (every problem, then the repeats) share one compiled agent. ``--batch B`` runs them
``B`` at a time (default: all in one batch, with key ``PRNGKey(--plan-seed)``; slice ``s`` of
several plans with ``fold_in`` of that key and ``s``) and writes the results after every
slice: ``per_problem`` and ``repeats`` records (with each run's final chain and, at the
multi-modality length, its pusher path, so that the measures over all runs can be redrawn
from the file), ``slices`` (their times and provenance), and rows that say how many of each
length's problems are done (``problems``, ``complete``). ``--time-limit S`` starts no slice
that would end more than S seconds after the script started (as in ``eval/push_cubes.py``).
``--merge`` keeps the runs already in ``--out`` (made with the same settings, the models
compared by content) and skips the slices whose runs are all there, so a run cut off by a
time limit continues where it stopped; it can also add other lengths: ``--lengths 32 64
--merge`` keeps the rows of the lengths already there. The IoU figure is redrawn over all
lengths, and with ``--merge`` the cases figure of this run's lengths is
``<out stem>_cases_L<lengths>.png``.

Problem file: ``--data D --save-starts FILE.npz`` draws the problems of every length
(histories as long as ``--world-model``'s if given, else 4 frames) and writes them, each
with its goal state, goal frame and length, and the dataset's record
(:func:`wpjax.agent.tasks.save_drawn_starts`); ``--starts FILE`` runs from that file instead
of ``--data`` (the first ``--per-length`` problems of each length of ``--lengths``), so the
problems are the same states on every machine. The committed
``eval/starts/push_chain_seed13.npz`` holds 20 problems of each of the lengths 8, 16, 32 and
64, drawn on the CPU from ``python -m wpjax.data.generate --scene push_chain --hours 4
--resolution 64 --seed 0``.

Output (``--out``, default ``eval/results/push_chain.json``): ``rows`` one per length,
``per_problem`` and ``repeats`` records, ``multimodality``, ``slices``,
``figures/<out stem>_iou.png`` (IoU and
coverage against length, medians) and ``figures/<out stem>_cases.png`` (the best and the worst
problem of each length: goal chain green, final chain red, overlap yellow, start blue).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

T0 = time.monotonic()  # --time-limit counts from here, before JAX is imported

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))  # eval/agent_common.py

import agent_common  # noqa: E402

import wpjax  # noqa: E402,F401  (XLA flags before JAX starts)
from wpjax.agent import tasks  # noqa: E402
from wpjax.data import train_test_split_episodes  # noqa: E402
from wpjax.results import write_results  # noqa: E402
from wpjax.sim import SimState, make_scene  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CHANGE = 0.02  # a row's raised / lowered: the final IoU differs from the start's by more
MATCHED = 0.95  # a row's matched_at_start: the start's IoU with the goal is at least this


def chunk_problems(ds, length: int, num: int, seed: int, history: int,
                   held_out_fraction: float, split_seed: int):
    """``num`` chunks of ``length`` steps from held-out episodes: the start set and the goal
    ``(qpos, qvel, frame)`` of each."""
    _, test = train_test_split_episodes(ds.num_episodes, held_out_fraction, split_seed)
    lengths = ds.episode_lengths[test]
    eligible = np.maximum(lengths - length - history, 0)  # starts t in [h, L - 1 - length]
    if eligible.sum() < num:
        raise ValueError(f"{ds.path}: {eligible.sum()} held-out chunks of {length} steps for "
                         f"{num} problems")  # fmt: skip
    rng = np.random.default_rng(seed)
    chosen: set[tuple[int, int]] = set()
    while len(chosen) < num:
        e = int(rng.integers(len(test)))
        if eligible[e] > 0:
            chosen.add((e, int(rng.integers(history, lengths[e] - length))))
    pairs = sorted(chosen)
    episode = np.array([test[e] for e, _ in pairs], np.int64)
    step = np.array([t for _, t in pairs], np.int64)
    g = ds.episode_starts[episode] + step
    frames = np.stack([ds["frames"][i - history + 1 : i + 1] for i in g])
    actions = np.stack([ds["actions"][i - history : i] for i in g]).astype(np.float32)
    starts = tasks.StartSet(
        sim=SimState(qpos=np.asarray(ds["qpos"][g], np.float32),
                     qvel=np.asarray(ds["qvel"][g], np.float32)),
        frames=frames, actions=actions, episode=episode, step=step, seed=seed)  # fmt: skip
    goal = SimState(qpos=np.asarray(ds["qpos"][g + length], np.float32),
                    qvel=np.asarray(ds["qvel"][g + length], np.float32))  # fmt: skip
    return starts, goal, np.asarray(ds["frames"][g + length])


def all_problems(ds, args: argparse.Namespace, history: int):
    """The problems of every length of ``--lengths`` drawn from ``ds`` (:func:`chunk_problems`,
    seed ``--seed`` + length), concatenated in that order: ``(starts, goal, goal_frames)``."""
    parts = [chunk_problems(ds, length, args.per_length, args.seed + length, history,
                            args.held_out_fraction, args.split_seed)
             for length in args.lengths]  # fmt: skip
    starts = tasks.StartSet(
        sim=SimState(qpos=np.concatenate([p[0].sim.qpos for p in parts]),
                     qvel=np.concatenate([p[0].sim.qvel for p in parts])),
        frames=np.concatenate([p[0].frames for p in parts]),
        actions=np.concatenate([p[0].actions for p in parts]),
        episode=np.concatenate([p[0].episode for p in parts]),
        step=np.concatenate([p[0].step for p in parts]), seed=args.seed)  # fmt: skip
    goal = SimState(qpos=np.concatenate([p[1].qpos for p in parts]),
                    qvel=np.concatenate([p[1].qvel for p in parts]))  # fmt: skip
    return starts, goal, np.concatenate([p[2] for p in parts])


def file_problems(args: argparse.Namespace, history: int):
    """``(starts, goal, goal_frames)`` of the problem file ``--starts``, as
    :func:`all_problems` orders them: the first ``--per-length`` problems of each length of
    ``--lengths`` in the file (anything missing exits with a message naming the file)."""
    starts, meta = agent_common.load_problems(args, "push_chain", args.seed, 0, history)
    extra = meta["extra"]
    need = ("goal_qpos", "goal_qvel", "goal_frames", "length")
    if any(k not in extra for k in need):
        raise SystemExit(f"--starts: {args.starts} lacks the goals of a push-chain problem "
                         f"file ({', '.join(need)}; it holds {sorted(extra)})")  # fmt: skip
    if extra["goal_frames"].shape[1:] != starts.frames.shape[2:] or \
            extra["goal_frames"].dtype != np.uint8:
        raise SystemExit(f"--starts: {args.starts}: goal frames {extra['goal_frames'].dtype} "
                         f"{extra['goal_frames'].shape} against start frames uint8 "
                         f"{starts.frames.shape}")  # fmt: skip
    rows = []
    for length in args.lengths:
        have = np.flatnonzero(extra["length"] == length)
        if len(have) < args.per_length:
            raise SystemExit(f"--starts: {args.starts} holds {len(have)} problems of length "
                             f"{length}, not --per-length {args.per_length}")  # fmt: skip
        rows.append(have[: args.per_length])
    rows = np.concatenate(rows)
    goal = SimState(qpos=extra["goal_qpos"][rows].astype(np.float32),
                    qvel=extra["goal_qvel"][rows].astype(np.float32))  # fmt: skip
    return starts.take(rows), goal, extra["goal_frames"][rows]


def chain_masks(scene, poses, pusher) -> np.ndarray:
    """Amodal chain masks ``bool [B, H, W]`` of poses ``[B, n_links, 3]``."""
    m = jax.jit(jax.vmap(lambda p, q: scene.renderer.masks(p, q, amodal=True)))(
        jnp.asarray(poses), jnp.asarray(pusher))  # fmt: skip
    return np.asarray(m)[:, 0] > 0.5


def overlap(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """IoU of masks ``a`` and ``b`` and the coverage of ``a`` by ``b`` (``[B]`` each)."""
    inter = (a & b).sum((1, 2))
    union = (a | b).sum((1, 2))
    return inter / np.maximum(union, 1), inter / np.maximum(a.sum((1, 2)), 1)


def overlay(goal: np.ndarray, final: np.ndarray, start: np.ndarray) -> np.ndarray:
    """uint8 ``[H, W, 3]`` picture of three masks: the goal chain green, the final chain red
    (yellow where they overlap), the start chain a dim blue outline underneath."""
    img = np.full((*goal.shape, 3), 24, np.uint8)
    img[start] = (40, 60, 150)
    img[goal] = (40, 200, 60)
    img[final] = (220, 50, 40)
    img[goal & final] = (240, 220, 40)
    return img


def cases_figure(path: Path, cases: list[tuple[str, np.ndarray]], cols: int = 2) -> None:
    """A grid of labelled pictures (``cases``: (label, uint8 [H, W, 3])), ``cols`` a row."""
    from PIL import Image, ImageDraw

    h, w = cases[0][1].shape[:2]
    pad = 14
    rows = -(-len(cases) // cols)
    sheet = Image.new("RGB", (cols * (w + 4), rows * (h + pad + 4)), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    for i, (label, img) in enumerate(cases):
        x, y = (i % cols) * (w + 4), (i // cols) * (h + pad + 4)
        draw.text((x + 2, y), label, fill=(0, 0, 0))
        sheet.paste(Image.fromarray(img), (x, y + pad))
    path.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(path)


def reward_method(args, scene) -> tasks.RewardMethod:
    """The masked latent distance of the chain."""
    encode, params = agent_common.encoder(args.encoder)
    return tasks.latent_masked_method(encode, params, scene)


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python eval/push_chain.py",
                                description=__doc__.split("\n\n")[0])  # fmt: skip
    agent_common.add_model_flags(p, "push-chain")
    p.add_argument("--lengths", type=int, nargs="*", default=None, help="(8 16 32 64; tiny 4 8)")
    p.add_argument("--per-length", type=int, default=None, help="problems per length (20; 2)")
    p.add_argument("--seed", type=int, default=13)
    p.add_argument("--plan-seed", type=int, default=1)
    p.add_argument("--multimodal-length", type=int, default=None, help="(32; tiny 8; 0: none)")
    p.add_argument("--metric-resolution", type=int, default=128)
    agent_common.add_slice_flags(p)
    p.add_argument("--out", type=Path, default=ROOT / "eval" / "results" / "push_chain.json")
    args = p.parse_args(argv)
    args.lengths = args.lengths or ([4, 8] if args.tiny else [8, 16, 32, 64])
    args.per_length = args.per_length or (2 if args.tiny else 20)
    if args.multimodal_length is None:
        args.multimodal_length = 8 if args.tiny else 32
    if min(args.lengths) < 1 or args.per_length < 1:
        p.error("--lengths and --per-length must be >= 1")
    if args.save_starts is None and args.multimodal_length and \
            args.multimodal_length not in args.lengths:
        p.error(f"--multimodal-length {args.multimodal_length} is not one of --lengths")
    agent_common.check_slice_flags(p, args)
    agent_common.check_model_flags(p, args)
    return args


def main(argv=None) -> int:
    from world_model_fidelity import plot_errors  # the PIL line plot of the fidelity eval

    args = parse_args(argv)
    if args.save_starts is not None:
        ds = agent_common.load_dataset_arg(args, "push_chain", verify=True)
        starts, goal, goal_frames = all_problems(ds, args, agent_common.saved_history(args))
        return agent_common.save_problems(
            args, starts, ds, "push-chain problems",
            extra=dict(goal_qpos=goal.qpos, goal_qvel=goal.qvel, goal_frames=goal_frames,
                       length=np.repeat(args.lengths, args.per_length)),
            lengths=args.lengths, per_length=args.per_length)  # fmt: skip
    config = dict(lengths=args.lengths, per_length=args.per_length, seed=args.seed,
                  plan_seed=args.plan_seed, encoder=str(args.encoder),
                  metric_resolution=args.metric_resolution,
                  budgets=dataclasses.asdict(args.budgets),
                  models=agent_common.models_record(args))  # fmt: skip
    if args.held_out_fraction != 0.1 or args.split_seed != 0:
        config |= dict(held_out_fraction=args.held_out_fraction, split_seed=args.split_seed)
    if args.starts is not None:
        config["starts_file"] = agent_common.problems_record(args)
    if args.batch is not None:
        config["batch"] = args.batch
    old = agent_common.merge_base(args, config, ignore=("lengths",))  # before any work
    ds, wm, wm_params, prior, prior_params = agent_common.load_models(args, "push_chain")
    if ds is None:
        starts, goal, goal_frames = file_problems(args, wm.history)
    else:
        starts, goal, goal_frames = all_problems(ds, args, wm.history)
    scene = make_scene("push_chain", resolution=int(starts.frames.shape[2]))
    metric = make_scene("push_chain", resolution=args.metric_resolution)
    method = reward_method(args, scene)
    poses_of = jax.jit(jax.vmap(scene.poses))
    pusher_of = jax.jit(jax.vmap(scene.pusher))
    g_sim = jax.tree.map(jnp.asarray, goal)
    length_of = np.repeat(args.lengths, args.per_length)
    g_poses = np.asarray(poses_of(g_sim))
    g_pusher = np.asarray(pusher_of(g_sim))
    s_pusher = np.asarray(pusher_of(jax.tree.map(jnp.asarray, starts.sim)))
    num = len(length_of)
    # the runs: every problem, then the multi-modality repeats (the problems of one length
    # again, each with its own planner key: each row of a slice gets its own split of the key)
    mm = np.flatnonzero(length_of == args.multimodal_length) if args.multimodal_length else []
    rows_run = np.concatenate([np.arange(num), mm]).astype(np.int64)
    kinds = ["problem"] * num + ["repeat"] * len(mm)
    name = lambda b: (int(length_of[b]), int(b % args.per_length))  # noqa: E731
    total = len(rows_run)
    batch = total if args.batch is None else min(args.batch, total)
    # --merge: the runs already in --out (same settings) are kept, and a slice whose runs are
    # all there is not run again; a problem's key is (length, index within its length)
    kept = {"problem": {(r["length"], r["problem"]): r for r in (old or {}).get("per_problem", [])},
            "repeat": {(r["length"], r["problem"]): r for r in (old or {}).get("repeats", [])}}
    slices = list((old or {}).get("slices", []))
    compiled: dict = {}
    masks = lambda poses, pusher: chain_masks(metric, np.asarray(poses, np.float32),  # noqa: E731
                                              np.asarray(pusher, np.float32))  # fmt: skip
    print(f"{total} runs ({num} problems + {len(mm)} again) in slices of {batch}", flush=True)

    def run(s, idx, padded, key):
        sel = rows_run[padded]
        ep, compile_s, wall = tasks.run_method(
            scene, wm, wm_params, prior, prior_params, method, starts.take(sel), g_poses[sel],
            goal_frames[sel], args.budgets, key, min_plan_return=args.min_plan_return,
            mesh=args.mesh, compiled=compiled)  # fmt: skip
        print(f"  compiled in {compile_s:.1f} s, ran in {wall:.1f} s", flush=True)
        ep = jax.tree.map(lambda x: np.asarray(x)[: len(idx)], ep)
        b_of = rows_run[idx]
        iou, cov = overlap(masks(ep.poses[:, -1], ep.pusher[:, -1]),
                           masks(g_poses[b_of], g_pusher[b_of]))  # fmt: skip
        iou0, cov0 = overlap(masks(ep.initial_poses, s_pusher[b_of]),
                             masks(g_poses[b_of], g_pusher[b_of]))  # fmt: skip
        for k, (i, b) in enumerate(zip(idx, b_of, strict=True)):
            length, problem = name(b)
            n = int(ep.log.num_steps[k])
            rec = dict(length=length, problem=problem, episode=int(starts.episode[b]),
                       step=int(starts.step[b]), iou=float(iou[k]), coverage=float(cov[k]),
                       start_iou=float(iou0[k]), start_coverage=float(cov0[k]), steps=n,
                       plans=int(ep.log.num_plans[k]), slice=s, wall_s=wall / len(idx),
                       final_poses=np.round(ep.poses[k, -1], 5).tolist(),
                       final_pusher=np.round(ep.pusher[k, -1], 5).tolist())  # fmt: skip
            if length == args.multimodal_length:  # its path, for the multi-modality measure
                rec["pusher_path"] = np.round(ep.pusher[k, : max(n, 1)], 4).tolist()
            kept[kinds[i]][(length, problem)] = rec
        return wall, compile_s

    def write():
        records = sorted(kept["problem"].values(), key=lambda r: (r["length"], r["problem"]))
        rows = []
        for length in sorted({r["length"] for r in records}):
            rs = [r for r in records if r["length"] == length]
            i = np.array([r["iou"] for r in rs])
            c = np.array([r["coverage"] for r in rs])
            i0 = np.array([r["start_iou"] for r in rs])
            wall = float(sum(r["wall_s"] for r in rs))
            rows.append(dict(scene="push_chain", length=length, problems=len(rs),
                             complete=len(rs) == args.per_length,
                             iou_mean=float(i.mean()), iou_median=float(np.median(i)),
                             coverage_mean=float(c.mean()), coverage_median=float(np.median(c)),
                             start_iou_median=float(np.median([r["start_iou"] for r in rs])),
                             start_coverage_median=float(np.median([r["start_coverage"]
                                                                    for r in rs])),
                             idle=sum(r["steps"] == 0 for r in rs),
                             raised=int(np.sum(i - i0 > CHANGE)),
                             lowered=int(np.sum(i0 - i > CHANGE)),
                             matched_at_start=int(np.sum(i0 >= MATCHED)),
                             best_problem=rs[int(np.argmax(i))]["problem"],
                             worst_problem=rs[int(np.argmin(i))]["problem"],
                             wall_s=wall, wall_s_per_problem=wall / len(rs)))  # fmt: skip
        extra = dict(per_problem=records,
                     repeats=sorted(kept["repeat"].values(),
                                    key=lambda r: (r["length"], r["problem"])),
                     multimodality=multimodality(kept), slices=slices,
                     config=dict(config, lengths=[r["length"] for r in rows]))  # fmt: skip
        # this run's lengths' best and worst problems (a run in parts, --merge: each part's
        # cases under its own name)
        part = "_L" + "-".join(map(str, args.lengths)) if args.merge else ""
        cases_fig = args.out.parent / "figures" / f"{args.out.stem}_cases{part}.png"
        cases = []
        for r in rows:
            if r["length"] not in args.lengths:
                continue
            for which in ("best", "worst"):
                rec = kept["problem"][(r["length"], r[f"{which}_problem"])]
                b = int(np.flatnonzero(length_of == r["length"])[rec["problem"]])
                goal_m, start_m = (masks(p[b:b + 1], q[b:b + 1]) for p, q in
                                   ((g_poses, g_pusher), (starts_poses, s_pusher)))  # fmt: skip
                final_m = masks([rec["final_poses"]], [rec["final_pusher"]])
                cases.append((f"L={r['length']} {which}: IoU {rec['iou']:.2f}",
                              overlay(goal_m[0], final_m[0], start_m[0])))  # fmt: skip
        fig = args.out.parent / "figures" / f"{args.out.stem}_iou.png"
        rel = lambda f: str(f.relative_to(ROOT) if f.is_relative_to(ROOT) else f)  # noqa: E731
        figures = set((old or {}).get("figures", [])) | {rel(fig)}
        if cases:
            cases_figure(cases_fig, cases)
            figures.add(rel(cases_fig))
        extra["figures"] = sorted(figures)
        if old is not None:
            extra["merged"] = agent_common.merged_provenance(old)
        med = lambda k: np.array([r[f"{k}_median"] for r in rows])  # noqa: E731
        plot_errors(fig, np.array([r["length"] for r in rows]),
                    [("chain IoU with the goal", med("iou"), med("start_iou")),
                     ("coverage of the goal chain", med("coverage"), med("start_coverage"))],
                    xlabel="problem length (steps)",
                    labels=("after the episode", "at the start"))  # fmt: skip
        write_results(args.out, rows, extra=extra)

    def multimodality(kept):
        """The two runs of each problem that has both (the multi-modality length's):
        the mean distance between their pusher paths (over the steps both ran) and the IoU
        of their final chains; None without any."""
        pairs = sorted(k for k in kept["repeat"] if k in kept["problem"]
                       and "pusher_path" in kept["problem"][k])  # fmt: skip
        if not pairs:
            return None
        length = pairs[0][0]
        pairs = [k for k in pairs if k[0] == length]
        gap, iou12, idle = [], [], []
        for k in pairs:
            idle.append(all(kept[w][k]["steps"] == 0 for w in ("problem", "repeat")))
            a, b = (np.asarray(kept[w][k]["pusher_path"]) for w in ("problem", "repeat"))
            m = max(min(len(a), len(b)), 1)
            gap.append(float(np.linalg.norm(a[:m] - b[:m], axis=-1).mean() * 100))
            fa, fb = (masks([kept[w][k]["final_poses"]], [kept[w][k]["final_pusher"]])
                      for w in ("problem", "repeat"))  # fmt: skip
            iou12.append(float(overlap(fa, fb)[0][0]))
        moved = [g for g, still in zip(gap, idle, strict=True) if not still]
        return dict(length=length, problems=len(pairs),
                    complete=len(pairs) == args.per_length,
                    pusher_path_gap_cm_mean=float(np.mean(gap)), pusher_path_gap_cm=gap,
                    final_chain_iou_between_runs=iou12, idle_pairs=int(sum(idle)),
                    pusher_path_gap_cm_mean_moved=float(np.mean(moved)) if moved else None)

    starts_poses = np.asarray(poses_of(jax.tree.map(jnp.asarray, starts.sim)))
    done = lambda idx: all(name(rows_run[i]) in kept[kinds[i]] for i in idx)  # noqa: E731
    ran = agent_common.run_slices(
        total, batch, args.plan_seed, slices, done=done, run=run, write=write,
        label=lambda i: f"{kinds[i]} L={name(rows_run[i])[0]} #{name(rows_run[i])[1]}",
        time_limit=args.time_limit, start=T0)  # fmt: skip
    if ran == 0:
        print(f"nothing run: {sum(map(len, kept.values()))} runs kept in {args.out}",
              flush=True)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
