r"""Push-cubes: two tasks from the same models, differing only in the reward's mask.

    python eval/push_cubes.py --data data/push_cubes_play --world-model runs/wm_push_cubes/params \
        --prior runs/prior_push_cubes/params --encoder runs/encoder_push_cubes/params   # GPU
    python eval/push_cubes.py --tiny --data runs/push_cubes_tiny --world-model … --prior … \
        --encoder pixel --out runs/push_cubes_tiny.json                            # a CPU check

The agent (:mod:`wpjax.agent`: MCTS over prior chunks in the world model, CEM-MPC tracking,
execution on the MJX scene, re-planning on image drift) plans on the masked latent distance
to a goal image (:func:`wpjax.rewards.latent_reward` with ``masked=True``; ``--encoder`` is an
encoder run of ``train/encoder.py``, or ``pixel`` for the raw-pixel baseline that needs no
training). The masks come from the scene's object colours
(:func:`wpjax.rewards.scene_segmenter`), so the task is chosen by which objects are kept:

- ``all``: all three cubes to their configuration in the goal image (mask: every cube);
- ``one``: move one chosen cube (problem ``i`` chooses cube ``i mod 3``) to its goal and ignore
  the others (mask: that cube only; the goal image shows the others where they start).

The choice of cubes is part of each problem's goal (:class:`wpjax.rewards.ObjectGoal`), not
of the reward, so every problem of every task runs in one batch under one compiled agent.

Problems (``--num-problems`` per task, 50; fixed, documented, never tuned on): starts are
held-out play states (:func:`wpjax.agent.tasks.held_out_starts`, ``--start-seed`` 11); goal
poses come from the scene's own start sampler with key ``fold_in(PRNGKey(--goal-seed), i)``
(seed 12): for ``all`` all three cubes, for ``one`` only the chosen cube's position (its goal
must lie ≥ 5 cm from where it starts and clear of the other cubes; up to 64 draws). The goal
image is :func:`wpjax.agent.tasks.goal_image` of those poses.

Measured on the simulator's ground truth after the closed loop: the final position error of
the cube(s) of interest (the worst of them), success when it is below 3 cm (at the end, and
at any step), for ``one`` how far the other cubes moved, and whether the planner uses
cube-cube contacts: the fraction of steps in which a cube of interest moved by more than
1 mm while the pusher was not touching it, and the fraction of problems in which that
happened at all; ``wall_s`` is the task's share (by problems) of the batch's run time.
Output (``--out``, default ``eval/results/push_cubes.json``): ``rows`` one summary per task,
``per_problem`` records, and a figure per task (``figures/<out stem>_<task>.png``: the first
plan's world-model frames over the simulator's open-loop replay). The tasks run as one batch;
``--tasks one --merge`` runs a task alone and keeps the other task's rows already in
``--out`` (same settings), for a machine whose time limit one batch of both would exceed
(each task's planner keys then differ from those of the joint batch).

Slices: ``--batch B`` runs the problems (every task's, in task order) ``B`` at a time, one
compiled program for all slices; slice ``s`` plans with key ``fold_in(PRNGKey(--plan-seed),
s)`` (a single slice with ``PRNGKey(--plan-seed)``, as the unsliced run). The results are
written after every slice (a task's row says how many of its problems are done:
``problems``, ``complete``), and ``--merge`` skips the slices whose problems are all in
``--out`` already (same settings, models included by content), so a run cut off by a time
limit continues where it stopped. ``--time-limit S`` starts no slice that would end more than
S seconds after the script started (the slowest slice so far, plus the compile time until
the program is compiled, plus 5%; :func:`push_t_table.slice_time_short`). On an H100 a
problem takes about 10 s at the agent's budgets (200 s a slice of 20), so the 100 problems
of both tasks take about 17 minutes.

Models still training: ``--wait-for-models S`` builds the world model, the prior and a
trained encoder from their runs' ``config.json`` (written when a trainer starts, in the folder
above each checkpoint; :func:`agent_common.models_ahead`), compiles the agent for the first
slice with their initial parameters, then waits for the checkpoints (each appears complete,
renamed into place), checks that they hold the configs it compiled for, and runs them
(:func:`agent_common.wait_for_models`); S counts from the script's start. The compile
(100-145 s on one GPU) then overlaps the training instead of following it: what
``scripts/gpu_jobs.sh``'s ``modelseval`` step does. The results record it as
``compiled_ahead`` (compile and wait seconds); each slice's ``compile_s`` is then 0.

Problem file: ``--data D --save-starts FILE.npz`` draws the starts (``--num-problems``, seed
``--start-seed``, histories as long as ``--world-model``'s if given, else 4 frames) and
writes them with the dataset's record
(:func:`wpjax.agent.tasks.save_drawn_starts`); ``--starts FILE`` then runs from that file
instead of ``--data``, so the problems are the same states on every machine (MJX play data
regenerated elsewhere holds other states at the same episodes and steps). The committed
``eval/starts/push_cubes_seed11.npz`` holds the 50 evaluation starts, drawn on the CPU from
``python -m wpjax.data.generate --scene push_cubes --hours 4 --resolution 64 --seed 0``.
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
from wpjax import agent as ag  # noqa: E402
from wpjax.agent import tasks  # noqa: E402
from wpjax.results import write_results  # noqa: E402
from wpjax.sim import make_scene  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
TASKS = ("all", "one")
SUCCESS_M = 0.03
MOVE_M = 0.001  # a step moved a cube if it went further than this
MIN_GOAL_SHIFT_M = 0.05


_SAMPLERS: dict = {}


def _sampler(scene):
    """The scene's start sampler (key -> poses), jitted once per scene: compiled again for
    each of 100 problems, it added about 70 s to the evaluation's start on an H100 host."""
    if id(scene) not in _SAMPLERS:
        _SAMPLERS[id(scene)] = (scene, jax.jit(lambda k: scene.poses(scene.reset(k))))
    return _SAMPLERS[id(scene)][1]


def goal_poses(scene, start_poses: np.ndarray, task: str, index: int, seed: int):
    """The goal cube poses ``[3, 3]`` of problem ``index`` and its cubes of interest."""
    key = jax.random.fold_in(jax.random.PRNGKey(seed), index)
    sample = _sampler(scene)  # the scene's own start sampler
    if task == "all":
        return np.asarray(sample(key)), [0, 1, 2]
    c = index % 3
    h = scene.config.cube_half
    clear = 2.0 * np.sqrt(2.0) * h + 0.005
    others = [j for j in range(3) if j != c]
    goal = np.array(start_poses, copy=True)
    for k in jax.random.split(key, 64):
        xy = np.asarray(sample(k))[c, :2]
        if (np.linalg.norm(xy - start_poses[c, :2]) >= MIN_GOAL_SHIFT_M
                and min(np.linalg.norm(xy - start_poses[j, :2]) for j in others) > clear):
            goal[c, :2] = xy
            return goal, [c]
    raise RuntimeError(f"problem {index}: no clear goal for cube {c} in 64 draws")


def contact_moves(scene, sim0, actions, num_steps):
    """Per step: did each cube move more than ``MOVE_M`` while the pusher did not touch it
    (bool ``[S, 3]``; steps past ``num_steps`` are False)."""

    def step(state, a):
        new = scene.step(state, a)
        moved = jnp.linalg.norm(scene.poses(new)[:, :2] - scene.poses(state)[:, :2], axis=-1)
        touch = scene.contacts(state) | scene.contacts(new)
        return new, (moved > MOVE_M) & ~touch

    _, free = jax.lax.scan(step, sim0, actions)
    return free & (jnp.arange(actions.shape[0]) < num_steps)[:, None]


def reward_method(args, scene, encoder=None) -> tasks.RewardMethod:
    """The masked latent distance over the cubes; each problem's goal
    (:class:`~wpjax.rewards.ObjectGoal`) selects its cubes of interest, so both tasks and
    every chosen cube share one reward (and one compiled agent per batch shape). ``encoder``:
    ``(encode, params)``, by default ``--encoder``'s."""
    from wpjax.rewards import LatentRewardConfig, ObjectGoal, latent_reward, scene_segmenter

    encode, params = encoder or agent_common.encoder(args.encoder)
    reward = latent_reward(encode, LatentRewardConfig(masked=True),
                           scene_segmenter(scene.object_names))  # fmt: skip

    def goal_fn(p, start, goal_frame, goal_poses, select):
        return ObjectGoal(reward.embed(p, goal_frame[None], select)[0], select)

    return tasks.RewardMethod("latent_masked", ag.state_value(reward, 2), params, goal_fn)


def run_task(args, scene, wm, wm_params, prior, prior_params, starts, goals, cubes, key,
             compiled: dict | None = None, encoder=None, compile_only: bool = False):
    """Problems in one batch: problem ``b`` is about the cubes ``cubes[b]`` (its reward's
    mask selects them). ``compiled`` (a dict kept across the slices of a run) holds the
    compiled agent, so that a later batch of the same size does not compile it again;
    ``compile_only`` compiles it and returns its compile time (``encoder``, the models and
    their parameters may then be those of :func:`agent_common.models_ahead`).

    Returns:
        ``(episode, free, compile_s, wall_s, chunk)``: ``free`` of :func:`contact_moves`,
        ``compile_s`` 0 when the program was compiled already, ``wall_s`` without
        compilation, ``chunk`` the prior's T_chunk (for the figure).
    """
    select = np.zeros((len(cubes), len(scene.object_names)), np.float32)
    for b, c in enumerate(cubes):
        select[b, c] = 1.0
    method = reward_method(args, scene, encoder)
    ep, compile_s, wall = tasks.run_method(
        scene, wm, wm_params, prior, prior_params, method, starts, goals, None, args.budgets,
        key, min_plan_return=args.min_plan_return, goal_extra=select, mesh=args.mesh,
        compiled=compiled, compile_only=compile_only)  # fmt: skip
    if compile_only:
        return compile_s
    print(f"  compiled in {compile_s:.1f} s, ran in {wall:.1f} s", flush=True)
    free = np.asarray(jax.jit(jax.vmap(lambda s, a, n: contact_moves(scene, s, a, n)))(
        jax.tree.map(jnp.asarray, starts.sim), jnp.asarray(ep.log.actions),
        jnp.asarray(ep.log.num_steps)))  # fmt: skip
    return ep, free, compile_s, wall, prior.chunk


def problem_records(task, cubes_of, goals, starts, ep, free) -> list[dict]:
    """Per-problem records; ``cubes_of[b]``: problem ``b``'s cubes of interest."""
    out = []
    for b, cubes in enumerate(cubes_of):
        n = int(ep.log.num_steps[b])
        err = np.linalg.norm(ep.poses[b][:, cubes, :2] - goals[b][None, cubes, :2], axis=-1)
        worst = err.max(-1)  # [S] over the cubes of interest
        start_err = np.linalg.norm(ep.initial_poses[b][cubes, :2] - goals[b][cubes, :2], axis=-1)
        others = [j for j in range(3) if j not in cubes]
        moved_others = (np.linalg.norm(ep.poses[b][-1, others, :2]
                                       - ep.initial_poses[b][others, :2], axis=-1).max()
                        if others else 0.0)  # fmt: skip
        free_steps = free[b, :n][:, cubes].any(-1)
        out.append(dict(task=task, problem=b, cubes=[int(j) for j in cubes],
                        episode=int(starts.episode[b]), step=int(starts.step[b]),
                        start_err_cm=float(start_err.max() * 100),
                        final_err_cm=float(worst[-1] * 100), min_err_cm=float(worst.min() * 100),
                        success_final=bool(worst[-1] < SUCCESS_M),
                        success_any=bool(worst.min() < SUCCESS_M),
                        others_moved_cm=float(moved_others * 100),
                        untouched_move_steps=int(free_steps.sum()), steps=n,
                        plans=int(ep.log.num_plans[b])))  # fmt: skip
    return out


def summary(task: str, records: list[dict], num_problems: int) -> dict:
    """The row of ``task`` over its problems done so far (``records``); ``wall_s`` sums each
    problem's share of its slice's run time."""
    r = records
    steps = sum(x["steps"] for x in r)
    wall = float(sum(x["wall_s"] for x in r))
    return dict(scene="push_cubes", task=task, problems=len(r),
                complete=len(r) == num_problems,
                success_final=float(np.mean([x["success_final"] for x in r])),
                success_any=float(np.mean([x["success_any"] for x in r])),
                final_err_cm_median=float(np.median([x["final_err_cm"] for x in r])),
                start_err_cm_median=float(np.median([x["start_err_cm"] for x in r])),
                others_moved_cm_median=float(np.median([x["others_moved_cm"] for x in r])),
                untouched_move_step_frac=sum(x["untouched_move_steps"] for x in r) / max(steps, 1),
                untouched_move_problem_frac=float(np.mean([x["untouched_move_steps"] > 0
                                                           for x in r])),
                steps_mean=steps / len(r), plans_mean=float(np.mean([x["plans"] for x in r])),
                wall_s=wall, wall_s_per_problem=wall / len(r))  # fmt: skip


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python eval/push_cubes.py",
                                description=__doc__.split("\n\n")[0])  # fmt: skip
    agent_common.add_model_flags(p, "push-cubes")
    p.add_argument("--tasks", nargs="*", default=list(TASKS), choices=TASKS)
    p.add_argument("--num-problems", type=int, default=None, help="per task (50; --tiny 3)")
    p.add_argument("--start-seed", type=int, default=11)
    p.add_argument("--goal-seed", type=int, default=12)
    p.add_argument("--plan-seed", type=int, default=1)
    p.add_argument("--figures", type=int, default=4, help="problems in each task's figure")
    agent_common.add_slice_flags(p)
    agent_common.add_wait_flag(p)
    p.add_argument("--out", type=Path, default=ROOT / "eval" / "results" / "push_cubes.json")
    args = p.parse_args(argv)
    args.num_problems = args.num_problems or (3 if args.tiny else 50)
    if args.num_problems < 1:
        p.error(f"--num-problems must be >= 1, got {args.num_problems}")
    agent_common.check_slice_flags(p, args)
    agent_common.check_model_flags(p, args)
    return args


def main(argv=None) -> int:
    from push_t_table import plan_figure  # the push-T table's

    args = parse_args(argv)
    n = args.num_problems
    if args.save_starts is not None:
        ds = agent_common.load_dataset_arg(args, "push_cubes", verify=True)
        starts = tasks.held_out_starts(ds, n, args.start_seed,
                                       agent_common.saved_history(args),
                                       args.held_out_fraction, args.split_seed)  # fmt: skip
        return agent_common.save_problems(args, starts, ds, "push-cubes starts")
    total = n * len(args.tasks)
    batch = total if args.batch is None else min(args.batch, total)
    config = dict(num_problems=n, start_seed=args.start_seed, goal_seed=args.goal_seed,
                  plan_seed=args.plan_seed, encoder=str(args.encoder),
                  budgets=dataclasses.asdict(args.budgets), success_m=SUCCESS_M, move_m=MOVE_M,
                  min_goal_shift_m=MIN_GOAL_SHIFT_M)  # fmt: skip
    if args.batch is not None:  # as given: a part of other tasks may merge with the same flag
        config["batch"] = args.batch
    if args.held_out_fraction != 0.1 or args.split_seed != 0:
        config |= dict(held_out_fraction=args.held_out_fraction, split_seed=args.split_seed)
    if args.starts is not None:
        config["starts_file"] = agent_common.problems_record(args)
    compiled: dict = {}
    if args.wait_for_models is None:
        config["models"] = agent_common.models_record(args)
        old = agent_common.merge_base(args, config)  # before any work
        ds, wm, wm_params, prior, prior_params = agent_common.load_models(args, "push_cubes")
    else:  # the models as their runs' configs build them, until the trained ones are there
        deadline = T0 + args.wait_for_models
        ahead = agent_common.models_ahead(args, deadline)
        ds = agent_common.load_dataset_arg(args, "push_cubes")
        (wm, wm_params, _), (prior, prior_params, _) = ahead["world_model"], ahead["prior"]
    if ds is None:  # --starts
        starts, _ = agent_common.load_problems(args, "push_cubes", args.start_seed, n,
                                               wm.history)  # fmt: skip
        starts = starts.take(np.arange(n))
    else:
        starts = tasks.held_out_starts(ds, n, args.start_seed, wm.history,
                                       args.held_out_fraction, args.split_seed)  # fmt: skip
    scene = make_scene("push_cubes", resolution=int(starts.frames.shape[2]))
    poses0 = np.asarray(jax.jit(jax.vmap(scene.poses))(jax.tree.map(jnp.asarray, starts.sim)))
    made = [(task, i) + goal_poses(scene, poses0[i], task, i, args.goal_seed)
            for task in args.tasks for i in range(n)]  # every task's problems, in task order
    goals = np.stack([g for _, _, g, _ in made])
    cubes = [c for _, _, _, c in made]
    both = starts.take(np.tile(np.arange(n), len(args.tasks)))
    early = None
    if args.wait_for_models is not None:  # compile for the first slice, wait, load
        first = np.arange(batch)
        encoder = ahead["encoder"][:2] if "encoder" in ahead else None
        print("agent: compiling for the models' configs while they train", flush=True)
        c_s = run_task(args, scene, wm, wm_params, prior, prior_params, both.take(first),
                       goals[first], [cubes[i] for i in first], jax.random.PRNGKey(0),
                       compiled, encoder=encoder, compile_only=True)  # fmt: skip
        print(f"agent: compiled in {c_s:.1f} s", flush=True)
        waited = agent_common.wait_for_models(args, ahead, deadline)
        print(f"models: there after {waited:.0f} s more", flush=True)
        early = dict(compile_s=c_s, waited_s=waited)
        wm, wm_params, prior, prior_params = agent_common.load_trained(args)
        config["models"] = agent_common.models_record(args)
        old = agent_common.merge_base(args, config)
    # --merge: the problems of this run already in --out (same settings) are kept, and a slice
    # whose problems are all there is not run again
    kept = {(r["task"], r["problem"]): r for r in (old or {}).get("per_problem", [])}
    figures = set((old or {}).get("figures", []))
    rel = lambda f: str(f.relative_to(ROOT) if f.is_relative_to(ROOT) else f)  # noqa: E731
    slices = (old or {}).get("slices", [])
    if isinstance(slices, dict):  # as the first sliced runs wrote them (index -> entry)
        slices = [dict(index=int(k), **slices[k]) for k in sorted(slices, key=int)]
    slices = list(slices)
    print(f"tasks {args.tasks}: {total} problems in slices of {batch}", flush=True)

    def write():
        records = sorted(kept.values(), key=lambda r: (TASKS.index(r["task"]), r["problem"]))
        rows = [summary(task, [r for r in records if r["task"] == task], n)
                for task in TASKS if any(r["task"] == task for r in records)]  # fmt: skip
        extra = dict(per_problem=records, figures=sorted(figures), config=config,
                     slices=slices)  # fmt: skip
        if old is not None:
            extra["merged"] = agent_common.merged_provenance(old)
        if early is not None:  # --wait-for-models: the compile ahead and the wait after it
            extra["compiled_ahead"] = early
        write_results(args.out, rows, extra=extra)

    def run(s, idx, padded, key):
        ep, free, compile_s, wall, chunk = run_task(
            args, scene, wm, wm_params, prior, prior_params, both.take(padded), goals[padded],
            [cubes[i] for i in padded], key, compiled)  # fmt: skip
        for task in args.tasks:
            sel = [k for k, i in enumerate(idx) if made[i][0] == task]
            if not sel:
                continue
            part = jax.tree.map(lambda x, sel=sel: np.asarray(x)[sel], ep)
            for k, rec in zip(sel, problem_records(
                    task, [cubes[idx[k]] for k in sel], goals[idx[sel]],
                    both.take(idx[sel]), part, free[sel]), strict=True):  # fmt: skip
                rec["problem"] = int(made[idx[k]][1])
                rec["slice"], rec["wall_s"] = s, wall / len(idx)
                kept[(task, rec["problem"])] = rec
            if args.figures > 0 and made[idx[sel[0]]][1] == 0:  # the task's first problems
                path = args.out.parent / "figures" / f"{args.out.stem}_{task}.png"
                plan_figure(path, scene, part, chunk, args.figures)
                figures.add(rel(path))
        return wall, compile_s

    ran = agent_common.run_slices(
        total, batch, args.plan_seed, slices,
        done=lambda idx: all((made[i][0], made[i][1]) in kept for i in idx), run=run,
        write=write, label=lambda i: f"{made[i][0]} {made[i][1]}",
        time_limit=args.time_limit, start=T0)  # fmt: skip
    if ran == 0:
        print(f"nothing run: {len(kept)} problems kept in {args.out}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
