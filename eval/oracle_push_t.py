"""Oracle proof on the ground truth: MCTS + CEM-MPC with the push-T sim itself as the model.

Plans with MCTS on the true MJX push-T scene (the oracle of :mod:`wpjax.planning.oracle`:
state = sim state, frames = poses, ground-truth progress reward on poses, a smooth play-like
random chunk prior), executes with CEM-MPC and re-planning on the same sim in closed loop, and
measures on the ground truth (:mod:`wpjax.sim.metrics`): success at any time within
{2.5, 5, 7.5, 10} cm and 0.3 rad, >= 95% coverage, final errors. Also the open-loop replay of
the first MCTS plan. Issue 4's target: >= 80% of the 20 starts reach 5 cm / 0.3 rad with
MCTS + MPC. This is the upper bound the learned world models are compared with.

    python eval/oracle_push_t.py                                  # the committed run (GPU)
    python eval/oracle_push_t.py --tiny --out runs/oracle_tiny.json   # a CPU check

Starts: ``scene.reset`` of ``jax.random.split(PRNGKey(--seed), --num-starts)`` (seed 0, 20
starts; fixed, never tuned on); ``--starts 3 7`` keeps a subset by index. Planner keys:
``PRNGKey(--plan-seed)`` split one per start. All starts run as one batch (one jitted,
``vmap``-ped call); the wall time per problem is the batch's time divided by its size.

Default budgets (every one is a flag) and why:

- MCTS, the fast variant (``simulate_all_children``: every iteration expands ``K = 8``
  children and scores all of them, so an iteration's sequential chain is one chunk plus one
  rollout whatever ``K`` is; MJX on a GPU is latency-bound at these batch sizes, 7.5 ms per
  control step at batch 1 and 32 ms at batch 1024 on an H100, ``bench_sim_gpu.json``):
  48 expansions (385 nodes), ``M_sim = 2`` rollouts of ``H_sim = 2`` chunks, ``T_chunk = 8``
  steps (1.44 s), depth <= 12 chunks (17 s), UCB ``c = 0.5`` on normalised values, answer by
  path return with ``n_min = 0`` (the model is deterministic, so a node's path return is
  exactly what executing its plan yields). A plan with no positive return is not executed.
- MPC: 2 linear knots over 4 steps, 16 + 4 zero-mean samples, 4 elites, 3 iterations,
  ``σ0 = 0.05`` m/s (the plan's own actions are feasible, so the search stays close), floor
  0.005; ``h_exec = 2``.
- Closed loop: 300 steps (54 s), re-plan at the end of a plan or when the drift exceeds 3 cm
  (T position, yaw at 5 cm / 0.3 rad, pusher), at most 10 plans.

Expected cost on one H100 for the 20 starts batched (an estimate, not a measurement): a plan is
48 iterations of 8 + 16 sequential control steps at batch 160 and 320 (~11 and ~15 ms each),
about 15-20 s; at most 10 plans; the MPC adds ~7 sequential steps per executed step at batch 420
(~30 s for 300 steps): 3-4 minutes after a compile of one to two minutes. A CPU (2 cores) takes
about 100 s per problem for 100 steps with 16 expansions: use ``--tiny`` there.

Output (``--out``, default ``eval/results/oracle_push_t.json``): ``rows`` holds one summary row
per method (``mcts+mpc``; ``mcts_open_loop``, the first plan's actions replayed on the sim) with
the success fractions and errors of :func:`wpjax.sim.metrics.push_t_summary` and the wall
times; ``per_start`` one record per start and method (success per threshold, errors, steps,
plans); ``config`` the resolved settings.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import wpjax  # noqa: E402,F401  (XLA flags before JAX starts)
from wpjax.parallel import add_devices_flag, mesh_from_args  # noqa: E402
from wpjax.planning.oracle_loop import run_oracle  # noqa: E402
from wpjax.planning.oracle_settings import (  # noqa: E402
    Progress,
    add_budget_flags,
    budgets_from_args,
    oracle_configs,
)
from wpjax.results import format_table, write_results  # noqa: E402
from wpjax.sim import make_scene  # noqa: E402
from wpjax.sim.metrics import (  # noqa: E402
    THRESHOLDS_M,
    coverage,
    pose_errors,
    push_t_summary,
    success_at_any_time,
)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tiny", action="store_true", help="CPU-check sizes for every budget")
    p.add_argument("--num-starts", type=int, default=None, help="starts drawn from --seed (20)")
    p.add_argument("--seed", type=int, default=0, help="start seed (fixed; never tuned on)")
    p.add_argument("--plan-seed", type=int, default=1, help="planner key seed")
    p.add_argument("--starts", type=int, nargs="*", default=None, help="keep these start indices")
    p.add_argument(
        "--stop-at-success-cm",
        type=float,
        default=None,
        help="end an episode once the T is this close (and within 0.3 rad)",
    )
    p.add_argument("--out", default="eval/results/oracle_push_t.json")
    add_devices_flag(p)
    add_budget_flags(p)
    args = p.parse_args(argv)
    args.mesh = mesh_from_args(p, args)
    if args.num_starts is None:
        args.num_starts = 2 if args.tiny else 20
    args.budgets = budgets_from_args(args, tiny=args.tiny)
    return args


def per_start_rows(scene, method: str, poses, starts_idx, extra: dict) -> list[dict]:
    """Per-start ground-truth figures of ``poses [B, T, n_bodies, 3]``."""
    goal = scene.goal
    pos, yaw = pose_errors(poses[..., 0, :], goal[0])  # [B, T]
    succ = np.asarray(success_at_any_time(pos, yaw))  # [B, n]
    cov_fn = jax.jit(
        lambda p: jax.lax.map(
            lambda q: jax.vmap(lambda x: coverage(scene.table, scene.n_objects, x, goal))(q), p
        )
    )
    cov = np.asarray(cov_fn(poses)).max(-1)  # [B]
    pos, yaw = np.asarray(pos), np.asarray(yaw)
    rows = []
    for b, i in enumerate(starts_idx):
        row = {"scene": scene.name, "method": method, "kind": "start", "start": int(i)}
        for j, th in enumerate(THRESHOLDS_M):
            row[f"success_{th * 100:g}cm"] = bool(succ[b, j])
        row["best_coverage"] = float(cov[b])
        row["min_err_cm"] = float(pos[b].min() * 100)
        row["final_err_cm"] = float(pos[b, -1] * 100)
        row["final_yaw_err_rad"] = float(yaw[b, -1])
        row.update({k: v[b] for k, v in extra.items()})
        rows.append(row)
    return rows


def _jsonable(x):
    """Non-finite floats as strings (the results file is strict JSON)."""
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, float) and not np.isfinite(x):
        return str(x)
    return x


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    scene = make_scene("push_t")
    stop = None if args.stop_at_success_cm is None else args.stop_at_success_cm / 100.0
    try:
        mcts, runner, oracle = oracle_configs(args.budgets, float(scene.action_limit), stop)
    except ValueError as e:
        raise SystemExit(f"bad budgets: {e}") from e
    keys = jax.random.split(jax.random.PRNGKey(args.seed), args.num_starts)
    idx = np.arange(args.num_starts) if args.starts is None else np.asarray(args.starts)
    if idx.size == 0 or idx.min() < 0 or idx.max() >= args.num_starts:
        raise SystemExit(f"--starts must be indices in [0, {args.num_starts}), got {args.starts}")
    starts = jax.jit(jax.vmap(scene.reset))(keys[idx])
    b = int(idx.size)
    print(f"oracle push-T: {b} starts (seed {args.seed}), {jax.devices()[0].platform}")
    print(f"  MCTS {mcts}\n  runner {runner}\n  oracle {oracle}", flush=True)

    progress = Progress()
    plan_key = jax.random.PRNGKey(args.plan_seed)
    t0 = time.perf_counter()
    compiled = run_oracle.lower(
        scene, starts, mcts, None, runner, plan_key, oracle, progress_fn=progress, mesh=args.mesh
    ).compile()
    compile_s = time.perf_counter() - t0
    print(
        f"  compiled in {compile_s:.1f} s; running {b} episodes of {runner.max_steps} steps",
        flush=True,
    )
    progress.start(b * runner.max_steps)
    t0 = time.perf_counter()
    ep = jax.block_until_ready(compiled(starts, plan_key))
    run_s = time.perf_counter() - t0
    ep = jax.device_get(ep)
    print(f"  ran in {run_s:.1f} s ({run_s / b:.2f} s per problem, batched)", flush=True)

    pos0, yaw0 = pose_errors(jnp.asarray(ep.initial_poses[:, 0]), scene.goal[0])
    common = dict(
        scene="push_t",
        num_starts=b,
        seed=args.seed,
        plan_seed=args.plan_seed,
        episode_steps=runner.max_steps,
        episode_s=runner.max_steps * scene.dt,
    )
    devices = 1 if args.mesh is None else int(args.mesh.devices.size)
    wall = dict(compile_s=compile_s, wall_s=run_s, wall_s_per_problem=run_s / b, devices=devices)
    rows, start_rows = [], []
    methods = {
        "mcts+mpc": (
            ep.poses,
            dict(
                steps=ep.num_steps.tolist(),
                plans=ep.num_plans.tolist(),
                drift_stops=ep.num_drift_stops.tolist(),
            ),
        ),
        "mcts_open_loop": (
            ep.open_loop_poses,
            dict(
                steps=ep.plans.length[:, 0].tolist(),
                replay_gap_mm=(ep.open_loop_gap_m * 1000).tolist(),
            ),
        ),
    }
    for method, (poses, extra) in methods.items():
        summary = push_t_summary(scene, poses)
        row = dict(common, method=method, kind="summary", **summary)
        row["steps_mean"] = float(np.mean(extra["steps"]))
        if method == "mcts+mpc":
            row["plans_mean"] = float(ep.num_plans.mean())
            row["drift_stops_mean"] = float(ep.num_drift_stops.mean())
        else:
            row["replay_gap_mm_max"] = float(np.max(extra["replay_gap_mm"]))
        row.update(wall)
        rows.append(row)
        extra = dict(
            extra,
            start_err_cm=(np.asarray(pos0) * 100).tolist(),
            start_yaw_err_rad=np.asarray(yaw0).tolist(),
        )
        start_rows += per_start_rows(scene, method, jnp.asarray(poses), idx, extra)
    config = _jsonable(
        {
            "mcts": dataclasses.asdict(mcts),
            "runner": dataclasses.asdict(runner),
            "oracle": dataclasses.asdict(oracle),
            "budgets": dataclasses.asdict(args.budgets),
            "tiny": args.tiny,
        }
    )
    print(format_table(start_rows))
    write_results(args.out, rows, extra={"per_start": start_rows, "config": config})


if __name__ == "__main__":
    main()
