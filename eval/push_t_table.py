r"""The push-T table: MCTS in the learned world model with three rewards, and the BC baselines,
on the same fixed starts, judged three ways.

    python eval/push_t_table.py --data data/push_t_play --prior runs/prior_push_t/params \
        --progress runs/progress_push_t/params --encoder runs/encoder_push_t/params \
        --policy diffusion_policy=runs/dp_push_t --policy act=runs/act_push_t   # the table (GPU)
    python eval/push_t_table.py --tiny --data runs/push_t_play --prior runs/prior_tiny/params \
        --world-model runs/wm_tiny/params --out runs/push_t_table_tiny.json        # a CPU check

Methods (each one only when its checkpoint is given; the world model and the pose tracker
default to the shipped ``checkpoints/world_model_push_t`` and ``checkpoints/tracker_push_t``):
``mcts_geometric`` (pose tracker → pose cost), ``mcts_progress`` (the progress reward, start and
goal frames), ``mcts_latent_masked`` (latent distance of object-masked frames, in-project
encoder), and every ``--policy`` (Diffusion Policy, ACT, through the registry of
:mod:`wpjax.baselines.rollout`). The MCTS methods run :func:`wpjax.agent.run_agent`: MCTS over
prior chunks in the world model, CEM-MPC tracking in the world model, execution on the MJX
scene, re-planning on drift (budgets: the flags, defaults :data:`wpjax.agent.tasks.AGENT_BUDGETS`).

Starts: ``--num-starts`` (100) states of held-out play episodes
(:func:`wpjax.agent.tasks.held_out_starts`: the world model's episode split,
``--held-out-fraction`` 0.1, ``--split-seed`` 0) drawn with ``--start-seed`` (7; fixed,
documented, never tuned on; any other seed draws another set). Goal: the T at the board centre
(``scene.goal``); the image rewards compare with :func:`wpjax.agent.tasks.goal_image`. The BC
policies start from the same simulator states (their first observation is the start frame
repeated, as in their own evaluation) and run ``--runs`` (5) times per start for as many steps
as the longest MCTS episode (``--bc-steps`` overrides).

Protocols for each MCTS method (success at some time: T within {2.5, 5, 7.5, 10} cm and 0.3
rad; and ≥95% coverage):

1. ``world_model``: the first plan's generated frames judged by the pose tracker (the paper's
   protocol; only as good as the world model's honesty);
2. ``open_loop``: the first plan's actions replayed on the simulator from the start;
3. ``closed_loop``: the episode on the simulator (MPC tracking, re-planning).

Output (``--out``, default ``eval/results/push_t_table.json``): ``rows`` one per method ×
protocol × criterion (:func:`wpjax.baselines.rollout.summary_rows`; ``source`` names the
method, ``--merge`` keeps the other methods' results of an earlier run on the same starts, so
the table can be filled one method per run); ``per_start`` per method,
protocol and start; ``timing`` compile and wall time per method (per problem: the batch's time
divided by its size); ``reference`` the published numbers (REFERENCE.md). Figures beside it
(``figures/push_t_table_<method>.png``, ``--figures`` starts): the first plan's world-model
frames above the simulator's frames of its open-loop replay, every ``T_chunk`` steps. A
markdown table (methods × thresholds) is printed.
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
from wpjax import agent as ag  # noqa: E402
from wpjax.agent import tasks  # noqa: E402
from wpjax.baselines import rollout as ro  # noqa: E402
from wpjax.checkpoint import CheckpointError  # noqa: E402
from wpjax.config import ConfigError  # noqa: E402
from wpjax.data import DatasetError, load_dataset  # noqa: E402
from wpjax.planning.oracle_settings import (  # noqa: E402
    Progress,
    add_budget_flags,
    budgets_from_args,
    planner_configs,
)
from wpjax.results import merge_methods, write_results  # noqa: E402
from wpjax.sim import SimState, make_scene  # noqa: E402
from wpjax.sim.metrics import THRESHOLDS_M  # noqa: E402
from wpjax.slice_cache import SliceCache, SliceCacheError  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "eval" / "results" / "push_t_table.json"
START_SEED = 7
REFERENCE = {  # REFERENCE.md, push-T, success at 2.5 / 5 / 7.5 / 10 cm and 0.3 rad
    "WorldPlanner MCTS + video reward": [0.69, 0.92, 0.95, 0.97],
    "Diffusion Policy": [0.49, 0.70, 0.83, 0.88],
    "ACT": [0.32, 0.54, 0.57, 0.60],
}
MCTS_METHODS = ("mcts_geometric", "mcts_progress", "mcts_latent_masked")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python eval/push_t_table.py",
                                description=__doc__.split("\n\n")[0])  # fmt: skip
    p.add_argument("--data", type=Path, required=True, help="push-T play dataset")
    p.add_argument("--world-model", type=Path, default=ROOT / "checkpoints/world_model_push_t")
    p.add_argument("--prior", type=Path, help="action prior params (train/prior.py)")
    p.add_argument("--tracker", type=Path, default=ROOT / "checkpoints/tracker_push_t")
    p.add_argument("--progress", type=Path, help="progress reward params (train/progress.py)")
    p.add_argument("--encoder", type=Path, help="latent encoder params (train/encoder.py)")
    p.add_argument("--policy", action="append", default=[], metavar="METHOD=PATH",
                   help=f"a BC baseline and its run directory; methods: {sorted(ro.LOADERS)}")
    p.add_argument("--methods", nargs="*", default=None,
                   help=f"subset of {list(MCTS_METHODS)} (default: all with checkpoints)")
    p.add_argument("--tiny", action="store_true", help="CPU-check sizes (2 starts, tiny budgets)")
    p.add_argument("--num-starts", type=int, default=None, help="starts (default 100)")
    p.add_argument("--start-seed", type=int, default=START_SEED, help="seed of the start draw")
    p.add_argument("--held-out-fraction", type=float, default=0.1)
    p.add_argument("--split-seed", type=int, default=0)
    p.add_argument("--plan-seed", type=int, default=1, help="planner key seed")
    p.add_argument("--policy-seed", type=int, default=0, help="BC policy key seed")
    p.add_argument("--runs", type=int, default=None, help="BC runs per start (default 5)")
    p.add_argument("--bc-steps", type=int, default=None, help="BC episode steps")
    p.add_argument("--batch", type=int, default=None, help="MCTS problems per call (all)")
    p.add_argument("--figures", type=int, default=4, help="starts in each method's figure")
    p.add_argument("--resume", type=Path, default=None, metavar="DIR",
                   help="keep each finished slice of --batch problems in DIR and reuse it on the "
                   "next run with the same settings (a run cut off by a time limit resumes)")
    p.add_argument("--merge", action="store_true",
                   help="keep the other methods' results already in --out (fill the table "
                   "method by method)")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT)
    add_budget_flags(p, tasks.AGENT_BUDGETS, tasks.TINY_AGENT_BUDGETS)
    args = p.parse_args(argv)
    if args.num_starts is None:
        args.num_starts = 2 if args.tiny else 100
    if args.runs is None:
        args.runs = 2 if args.tiny else ro.NUM_RUNS
    for name in ("num_starts", "runs", "batch", "bc_steps"):
        v = getattr(args, name)
        if v is not None and v < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {v}")
    args.budgets = budgets_from_args(args, args.tiny, tasks.AGENT_BUDGETS,
                                     tasks.TINY_AGENT_BUDGETS)  # fmt: skip
    have = {"mcts_geometric": args.tracker, "mcts_progress": args.progress,
            "mcts_latent_masked": args.encoder}  # fmt: skip
    if args.methods is None:
        args.methods = [m for m in MCTS_METHODS if have[m] is not None] if args.prior else []
    for m in args.methods:
        if m not in MCTS_METHODS:
            p.error(f"--methods: unknown {m!r}; known: {list(MCTS_METHODS)}")
        if have[m] is None:
            p.error(f"--methods {m} needs its checkpoint (--{m.split('_', 1)[1].split('_')[0]})")
    if args.methods and args.prior is None:
        p.error("the MCTS methods need --prior")
    specs = []
    for spec in args.policy:
        method, _, path = spec.partition("=")
        if method not in ro.LOADERS:
            p.error(f"--policy {spec}: unknown method {method!r}; known: {sorted(ro.LOADERS)}")
        specs.append((method, path or None))
    args.specs = specs
    if not args.methods and not specs:
        p.error("nothing to evaluate: give --prior with a reward checkpoint, or --policy")
    for name in ("data", "world_model", "prior", "tracker", "progress", "encoder"):
        path = getattr(args, name)
        if path is not None and not path.exists():
            p.error(f"--{name.replace('_', '-')}: {path} does not exist")
    return args


def reward_method(name: str, args, scene) -> tasks.RewardMethod:
    if name == "mcts_geometric":
        from wpjax.rewards import GeometricRewardConfig, load_tracker

        tracker, params = load_tracker(args.tracker)
        cfg = GeometricRewardConfig(action_limit=float(scene.action_limit))
        return tasks.geometric_method(tracker, params, cfg)
    if name == "mcts_progress":
        from wpjax.rewards import load_progress

        reward, params, _ = load_progress(args.progress)
        return tasks.progress_method(reward, params)
    from wpjax.rewards import load_encoder

    encode, params = load_encoder(args.encoder)
    return tasks.latent_masked_method(encode, params, scene)


def tracked_plan_poses(tracker, params, plans) -> np.ndarray:
    """The pose tracker on every plan's world-model frames, ``[B, L, n, 3]``; past a plan's
    length its last pose is held (a plan of length 0 holds nothing: the start's pose is not
    known to the tracker here, so the first frame's pose stands in)."""
    images = jnp.asarray(plans.observations.image)  # [B, L, H, W, C]
    poses = np.asarray(jax.jit(jax.vmap(lambda f: tracker.poses(params, f)))(images))
    length = np.asarray(plans.length)
    out = poses.copy()
    for b, n in enumerate(length):
        if 0 < n < poses.shape[1]:
            out[b, n:] = poses[b, n - 1]
    return out


def per_start_rows(method: str, protocol: str, metrics: dict, starts: tasks.StartSet) -> list:
    rows = []
    for b in range(len(starts)):
        row = dict(method=method, source=method, protocol=protocol, start=b,
                   episode=int(starts.episode[b]), step=int(starts.step[b]))  # fmt: skip
        for j, th in enumerate(THRESHOLDS_M):
            row[f"success_{th * 100:g}cm"] = float(np.mean(metrics["success"][:, b, j]))
        row["coverage95"] = float(np.mean(metrics["coverage95"][:, b]))
        row["min_err_cm"] = float(np.mean(metrics["min_err_cm"][:, b]))
        rows.append(row)
    return rows


def files_digest(path: Path, content: bool) -> str:
    """A hash of the files under ``path``: their names and sizes, and with ``content`` their
    bytes."""
    import hashlib

    h = hashlib.sha256()
    files = sorted(q for q in path.rglob("*") if q.is_file()) if path.is_dir() else [path]
    for q in files:
        h.update(f"{q.relative_to(path) if path.is_dir() else q.name}:{q.stat().st_size};".encode())
        if content:
            h.update(q.read_bytes())
    return h.hexdigest()[:16]


def cache_settings(name: str, args, n: int, batch: int) -> dict:
    """What a method's episodes depend on, for :class:`wpjax.slice_cache.SliceCache`."""
    stamp = {}
    for k in ("data", "world_model", "prior", "tracker", "progress", "encoder"):
        p = getattr(args, k)
        if p is not None:  # checkpoints by content; the (large) dataset by file names and sizes
            stamp[k] = [Path(p).name, files_digest(Path(p), content=k != "data")]
    return dict(method=name, checkpoints=stamp, num_starts=n, batch=batch,
                start_seed=args.start_seed, held_out_fraction=args.held_out_fraction,
                split_seed=args.split_seed, plan_seed=args.plan_seed,
                budgets=dataclasses.asdict(args.budgets))  # fmt: skip


def run_mcts(name: str, args, scene, wm, prior_params, prior, starts, wm_params) -> dict:
    method = reward_method(name, args, scene)
    agent = ag.Agent(wm, prior, method.value_fn,
                     ag.AgentConfig(action_limit=float(scene.action_limit)))  # fmt: skip
    params = ag.AgentParams(world_model=wm_params, prior=prior_params, reward=method.params)
    mcts, runner = planner_configs(args.budgets, float(scene.action_limit))

    def env_start(sim, frames, actions):
        g_img = tasks.goal_image(scene, sim)
        goal = method.goal_fn(method.params, frames[-1], g_img, scene.goal)
        return agent.env_state(scene, params, sim, frames, actions, goal)

    n = len(starts)
    batch = n if args.batch is None else min(args.batch, n)
    progress = Progress()
    key = jax.random.PRNGKey(args.plan_seed)
    keys = jax.random.split(key, n)
    build = jax.jit(jax.vmap(env_start))
    cache = None
    if args.resume is not None:
        cache = SliceCache(args.resume, name, cache_settings(name, args, n, batch))
    compiled, like, compile_s, wall_s, parts, reused = None, None, 0.0, 0.0, [], 0
    print(f"{name}: {n} problems in slices of {batch}", flush=True)
    for i in range(0, n, batch):
        idx = np.minimum(np.arange(i, i + batch), n - 1)  # pad the last slice
        part = starts.take(idx)
        env = build(jax.tree.map(jnp.asarray, part.sim), jnp.asarray(part.frames),
                    jnp.asarray(part.actions))  # fmt: skip
        k = keys[i]
        keep = min(batch, n - i)
        if cache is not None:
            if like is None:
                like = jax.eval_shape(
                    lambda p, e, k: ag.run_agent(agent, scene, p, e, mcts, None, runner, k),
                    params, env, k)  # fmt: skip
            hit = cache.load(i // batch, like)
            if hit is not None:
                tree, meta = hit
                wall_s += float(meta["wall_s"])
                reused += 1
                parts.append(jax.tree.map(lambda x, keep=keep: x[:keep], tree))
                print(f"  slice {i // batch}: reused {cache.path(i // batch)}", flush=True)
                continue
        if compiled is None:
            t0 = time.perf_counter()
            compiled = ag.run_agent.lower(agent, scene, params, env, mcts, None, runner, k,
                                          progress_fn=progress).compile()  # fmt: skip
            compile_s = time.perf_counter() - t0
            print(f"  compiled in {compile_s:.1f} s", flush=True)
        progress.start(batch * runner.max_steps)
        t0 = time.perf_counter()
        ep = jax.device_get(jax.block_until_ready(compiled(params, env, k)))
        took = time.perf_counter() - t0
        wall_s += took
        if cache is not None:
            cache.save(i // batch, ep, dict(wall_s=took, compile_s=compile_s))
        parts.append(jax.tree.map(lambda x, keep=keep: np.asarray(x)[:keep], ep))
    ep = jax.tree.map(lambda *x: np.concatenate(x), *parts)
    print(f"  ran in {wall_s:.1f} s ({wall_s / n:.2f} s per problem)", flush=True)

    from wpjax.rewards import load_tracker

    tracker, t_params = load_tracker(args.tracker)
    judged = {
        "world_model": tracked_plan_poses(tracker, t_params, ep.first_plan),
        "open_loop": ep.open_loop_poses,
        "closed_loop": ep.poses,
    }
    metrics = {k: {m: v[None] for m, v in ro.episode_metrics(scene, p).items()}
               for k, p in judged.items()}  # fmt: skip
    timing = dict(method=name, source=name, problems=n, batch=batch, compile_s=compile_s,
                  slices_reused=reused, wall_s=wall_s, wall_s_per_problem=wall_s / n,
                  steps_mean=float(ep.log.num_steps.mean()),
                  plans_mean=float(ep.log.num_plans.mean()),
                  plan_length_mean=float(ep.first_plan.length.mean()))  # fmt: skip
    return dict(metrics=metrics, episode=ep, timing=timing, chunk=agent.chunk)


def plan_figure(path: Path, scene, ep, chunk: int, count: int) -> None:
    """World-model frames of the first plan (top) over the simulator's open-loop frames
    (bottom), every ``chunk`` steps, one pair of rows per start."""
    from PIL import Image

    render = jax.jit(jax.vmap(scene.renderer.render))
    count = min(count, ep.open_loop_poses.shape[0])
    rows = []
    for b in range(count):
        n = max(int(ep.first_plan.length[b]), 1)
        ts = list(range(chunk - 1, n, chunk)) or [n - 1]
        wm = np.asarray(ep.first_plan.observations.image[b, ts])
        sim = np.asarray(render(jnp.asarray(ep.open_loop_poses[b, ts]),
                                jnp.asarray(ep.open_loop_pusher[b, ts])))  # fmt: skip
        rows.append(np.concatenate(list(wm), axis=1))
        rows.append(np.concatenate(list(sim), axis=1))
    w = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 2), (0, w - r.shape[1]), (0, 0)), constant_values=255) for r in rows]
    img = np.concatenate(rows, axis=0)[..., :3]
    scale = max(1, 96 // int(ep.first_plan.observations.image.shape[2]))  # small frames: enlarge
    img = img.repeat(scale, axis=0).repeat(scale, axis=1)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.png")
    Image.fromarray(img).save(tmp)
    tmp.replace(path)
    print(f"wrote {path}")


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        ds = load_dataset(args.data, verify=False)
    except DatasetError as e:
        raise SystemExit(f"--data: {e}") from e
    res = int(ds["frames"].shape[1])
    scene = make_scene("push_t", resolution=res)
    rows, per_start, timing, results = [], [], [], {}
    starts = None
    try:
        if args.methods:
            from wpjax import prior as prior_lib
            from wpjax import world_model as wm_lib

            wm, wm_params = wm_lib.load(args.world_model)
            prior, prior_params = prior_lib.load(args.prior)
            starts = tasks.held_out_starts(ds, args.num_starts, args.start_seed, wm.history,
                                           args.held_out_fraction, args.split_seed)  # fmt: skip
            for name in args.methods:
                out = run_mcts(name, args, scene, wm, prior_params, prior, starts, wm_params)
                results[name] = out
                timing.append(out["timing"])
                for protocol, m in out["metrics"].items():
                    label = f"{name} ({protocol})"
                    rows += [dict(r, protocol=protocol, reward=name.split("_", 1)[1],
                                  source=name) for r in ro.summary_rows(label, m)]  # fmt: skip
                    per_start += per_start_rows(name, protocol, m, starts)
        if starts is None:
            starts = tasks.held_out_starts(ds, args.num_starts, args.start_seed, 4,
                                           args.held_out_fraction, args.split_seed)  # fmt: skip
        longest = max((int(r["episode"].log.num_steps.max()) for r in results.values()),
                      default=args.budgets.max_steps)  # fmt: skip
        bc_steps = args.bc_steps or longest
        sims = SimState(qpos=jnp.asarray(starts.sim.qpos), qvel=jnp.asarray(starts.sim.qvel))
        for method, path in args.specs:
            policy = ro.load_policy(method, path)
            t0 = time.perf_counter()
            m, _ = ro.evaluate_policy(scene, policy, num_starts=len(starts), runs=args.runs,
                                      max_steps=bc_steps, policy_seed=args.policy_seed,
                                      starts=sims)  # fmt: skip
            wall = time.perf_counter() - t0
            rows += [dict(r, protocol="closed_loop", source=method)
                     for r in ro.summary_rows(method, m)]  # fmt: skip
            per_start += per_start_rows(method, "closed_loop", m, starts)
            timing.append(dict(method=method, source=method, problems=len(starts), runs=args.runs,
                               steps=bc_steps, wall_s=wall))  # fmt: skip
    except (CheckpointError, ConfigError, SliceCacheError, ValueError) as e:
        raise SystemExit(f"push_t_table: {e}") from e

    fig_dir = args.out.parent / "figures"
    figures = []
    for name, r in results.items():
        if args.figures > 0:
            path = fig_dir / f"{args.out.stem}_{name}.png"
            plan_figure(path, scene, r["episode"], r["chunk"], args.figures)
            figures.append(str(path.relative_to(ROOT) if path.is_relative_to(ROOT) else path))
    extra = dict(
        per_start=per_start,
        timing=timing,
        figures=figures,
        config=dict(
            num_starts=len(starts), start_seed=args.start_seed,
            held_out_fraction=args.held_out_fraction, split_seed=args.split_seed,
            plan_seed=args.plan_seed, policy_seed=args.policy_seed, runs=args.runs,
            budgets=dataclasses.asdict(args.budgets),
            goal="scene.goal (T at the board centre)",
        ),  # fmt: skip
        reference=REFERENCE,
    )
    if args.merge and args.out.is_file():
        import json

        old = json.loads(args.out.read_text())
        if old.get("config", {}).get("start_seed") != args.start_seed or old.get(
                "config", {}).get("num_starts") != len(starts):  # fmt: skip
            raise SystemExit(f"--merge: {args.out} holds other starts (seed "
                             f"{old.get('config', {}).get('start_seed')}, "
                             f"{old.get('config', {}).get('num_starts')} starts)")
        rows, extra = merge_methods(old, rows, extra, ("per_start", "timing"), field="source")
        extra["figures"] = sorted(set(old.get("figures", [])) | set(figures))
    write_results(args.out, rows, extra=extra)
    print(ro.summary_table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
