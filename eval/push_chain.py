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
problem. Multi-modality: the problems of ``--multimodal-length`` (32) run again with another
planner key; the report gives the mean distance between the two runs' pusher paths and the
IoU between their final chains (1 and 0 cm: the same strategy). Every run, the repeats
included, is one row of a single batch (one compilation; ``wall_s_batch`` is its run time).

A long evaluation can run in parts: ``--lengths 32 64 --merge`` keeps the rows of the other
lengths already in ``--out`` (made with the same settings), and its multi-modality runs if this
part has none; the IoU figure is redrawn over all lengths, and each part's cases figure is
``<out stem>_cases_L<lengths>.png``. Each part is its own batch, with its own planner keys.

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
``per_problem`` records, ``multimodality``, ``figures/<out stem>_iou.png`` (IoU and
coverage against length, medians) and ``figures/<out stem>_cases.png`` (the best and the worst
problem of each length: goal chain green, final chain red, overlap yellow, start blue).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))  # eval/agent_common.py

import agent_common  # noqa: E402

import wpjax  # noqa: E402,F401  (XLA flags before JAX starts)
from wpjax.agent import tasks  # noqa: E402
from wpjax.data import train_test_split_episodes  # noqa: E402
from wpjax.results import write_results  # noqa: E402
from wpjax.sim import SimState, make_scene  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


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
                  budgets=dataclasses.asdict(args.budgets))  # fmt: skip
    if args.held_out_fraction != 0.1 or args.split_seed != 0:
        config |= dict(held_out_fraction=args.held_out_fraction, split_seed=args.split_seed)
    if args.starts is not None:
        config["starts_file"] = agent_common.problems_record(args)
    old = agent_common.merge_base(args, config, ignore=("lengths",))  # before any work
    ds, wm, wm_params, prior, prior_params = agent_common.load_models(args, "push_chain")
    # every length in one batch (one compilation); problem b of length L is row offset[L] + b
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
    num = len(length_of)
    # the multi-modality runs (the problems of one length again, each with its own planner key:
    # the batch's key is split per row) join the same batch, so one compilation serves all
    mm = np.flatnonzero(length_of == args.multimodal_length) if args.multimodal_length else []
    rows_run = np.concatenate([np.arange(num), mm]).astype(np.int64)
    key = jax.random.PRNGKey(args.plan_seed)
    ep_all, compile_s, wall = tasks.run_method(
        scene, wm, wm_params, prior, prior_params, method, starts.take(rows_run),
        g_poses[rows_run], goal_frames[rows_run], args.budgets, key,
        min_plan_return=args.min_plan_return, mesh=args.mesh)  # fmt: skip
    print(f"{len(rows_run)} runs ({num} problems + {len(mm)} again): compiled in "
          f"{compile_s:.1f} s, ran in {wall:.1f} s", flush=True)  # fmt: skip
    ep = jax.tree.map(lambda x: x[:num], ep_all)
    goal_m = chain_masks(metric, g_poses, pusher_of(g_sim))
    final_m = chain_masks(metric, ep.poses[:, -1], ep.pusher[:, -1])
    start_m = chain_masks(metric, ep.initial_poses,
                          pusher_of(jax.tree.map(jnp.asarray, starts.sim)))  # fmt: skip
    iou, cov = overlap(final_m, goal_m)
    iou0, cov0 = overlap(start_m, goal_m)
    records = [dict(length=int(length_of[b]), problem=b % args.per_length,
                    episode=int(starts.episode[b]), step=int(starts.step[b]), iou=float(iou[b]),
                    coverage=float(cov[b]), start_iou=float(iou0[b]),
                    start_coverage=float(cov0[b]), steps=int(ep.log.num_steps[b]),
                    plans=int(ep.log.num_plans[b]))
               for b in range(len(iou))]  # fmt: skip
    rows = []
    for length in args.lengths:
        sel = length_of == length
        i, c = iou[sel], cov[sel]
        rows.append(dict(scene="push_chain", length=length, problems=int(sel.sum()),
                         iou_mean=float(i.mean()), iou_median=float(np.median(i)),
                         coverage_mean=float(c.mean()), coverage_median=float(np.median(c)),
                         start_iou_median=float(np.median(iou0[sel])),
                         start_coverage_median=float(np.median(cov0[sel])),
                         best_problem=int(np.argmax(i)), worst_problem=int(np.argmin(i)),
                         compile_s=compile_s, wall_s_batch=wall,
                         runs_in_batch=len(rows_run)))  # fmt: skip
    multi = None
    if args.multimodal_length:
        ep2 = jax.tree.map(lambda x: x[num:], ep_all)
        n = np.minimum(ep.log.num_steps[mm], ep2.log.num_steps)
        gap = [float(np.linalg.norm(ep.pusher[b, : max(m, 1)] - ep2.pusher[j, : max(m, 1)],
                                    axis=-1).mean() * 100)
               for j, (b, m) in enumerate(zip(mm, n, strict=True))]  # fmt: skip
        iou12, _ = overlap(final_m[mm], chain_masks(metric, ep2.poses[:, -1], ep2.pusher[:, -1]))
        multi = dict(length=args.multimodal_length, problems=len(mm),
                     pusher_path_gap_cm_mean=float(np.mean(gap)), pusher_path_gap_cm=gap,
                     final_chain_iou_between_runs=iou12.tolist())  # fmt: skip
    cases = []
    for r in rows:
        sel = np.flatnonzero(length_of == r["length"])
        for which in ("best", "worst"):
            b = sel[r[f"{which}_problem"]]
            cases.append((f"L={r['length']} {which}: IoU {iou[b]:.2f}",
                          overlay(goal_m[b], final_m[b], start_m[b])))  # fmt: skip
    # a run in parts (--merge) keeps each part's cases under its own name
    part = "_L" + "-".join(map(str, args.lengths)) if args.merge else ""
    cases_fig = args.out.parent / "figures" / f"{args.out.stem}_cases{part}.png"
    cases_figure(cases_fig, cases)
    fig = args.out.parent / "figures" / f"{args.out.stem}_iou.png"
    rel = lambda f: str(f.relative_to(ROOT) if f.is_relative_to(ROOT) else f)  # noqa: E731
    extra = dict(per_problem=records, multimodality=multi, figures=[rel(fig), rel(cases_fig)],
                 config=config)
    rows, extra = agent_common.merge_earlier(old, rows, extra, "length")
    rows.sort(key=lambda r: r["length"])
    extra["config"] = dict(config, lengths=[r["length"] for r in rows])
    old_multi = (old or {}).get("multimodality")
    if multi is None and old_multi and old_multi["length"] in extra["config"]["lengths"]:
        extra["multimodality"] = old_multi  # made by an earlier part
    med = lambda k: np.array([r[f"{k}_median"] for r in rows])  # noqa: E731
    plot_errors(fig, np.array([r["length"] for r in rows]),
                [("chain IoU with the goal", med("iou"), med("start_iou")),
                 ("coverage of the goal chain", med("coverage"), med("start_coverage"))],
                xlabel="problem length (steps)", labels=("after the episode", "at the start"))
    write_results(args.out, rows, extra=extra)
    return 0


if __name__ == "__main__":
    sys.exit(main())
