r"""Plan one push-T problem with the shipped checkpoints, execute it on the simulator, and show
both (the README's main job).

    python -m wpjax.agent.plan                       # a CPU-sized search, a few minutes
    python -m wpjax.agent.plan --budget gpu          # the table's search budget (on a GPU)
    python -m wpjax.agent.plan --seed 3 --out runs/plan_3

The problem: a random push-T start (``scene.reset(PRNGKey(--seed))``), then ``--warmup`` steps
of the play policy so the world model starts from a real history of moving frames (it was
trained on play, where the pusher is rarely at rest); the goal is the T at the board centre.
The agent (:mod:`wpjax.agent`) searches with MCTS over chunks of the shipped play prior in the
shipped world model, scored by the shipped pose tracker's geometric reward (``--reward
progress``: the shipped video reward instead, trained on the demonstrations, which compares
every generated frame with the start frame and a rendered goal frame; ``--reward
latent_masked``: the masked latent distance to the goal frame with the shipped encoder, or with
``--encoder checkpoints/encoder_push_t_turns_any``, the one fine-tuned with turned frames), and
the plan's actions
are executed open loop on the MJX scene. ``--closed-loop`` instead tracks the plan with
CEM-MPC in the world model and re-plans on drift (:func:`wpjax.agent.run_agent`; much slower
on a CPU).

Prints the plan (length, predicted return, where the tracker sees the T at its end in the
world model) and the ground truth (the T's position and yaw error after execution, the best
along the way, success at 2.5/5/7.5/10 cm and 0.3 rad). Writes ``<out>/plan.gif`` (world
model | simulator, side by side, one frame per step) and ``<out>/plan.json``.

Use your own start and goal: ``--start-qpos`` (a ``.npy`` of the scene's ``qpos``) and
``--goal-pose x y yaw`` (metres, radians).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from wpjax.agent.core import Agent, AgentConfig, AgentParams
from wpjax.agent.episode import _replay, run_agent
from wpjax.agent.tasks import AGENT_BUDGETS, geometric_method, goal_image, load_method
from wpjax.planning.mcts import plan as mcts_plan
from wpjax.planning.oracle_settings import PlannerBudgets, planner_configs
from wpjax.sim import make_scene
from wpjax.sim.metrics import THRESHOLDS_M, YAW_THRESHOLD, pose_errors, success_at_any_time

ROOT = Path(__file__).resolve().parents[2]
CKPT = ROOT / "checkpoints"
CPU_BUDGETS = PlannerBudgets(
    children=4, expansions=6, sim_rollouts=1, sim_horizon=1, max_depth=6, mpc_samples=8,
    mpc_zero_mean=2, mpc_elites=2, mpc_iterations=2, max_steps=48, max_replans=1,
    replan_threshold=0.08,
)  # fmt: skip
"""A search a laptop-class CPU finishes in a few minutes: 6 expansions of 4 chunks."""


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m wpjax.agent.plan",
                                description=__doc__.split("\n\n")[0])  # fmt: skip
    p.add_argument("--seed", type=int, default=1, help="start seed (scene.reset)")
    p.add_argument("--warmup", type=int, default=8, help="play steps before planning (>= 4)")
    p.add_argument("--plan-seed", type=int, default=0, help="planner key seed")
    p.add_argument("--budget", choices=("cpu", "gpu"), default="cpu")
    p.add_argument("--closed-loop", action="store_true", help="track with MPC, re-plan")
    p.add_argument("--world-model", type=Path, default=CKPT / "world_model_push_t")
    p.add_argument("--prior", type=Path, default=CKPT / "prior_push_t")
    p.add_argument("--tracker", type=Path, default=CKPT / "tracker_push_t")
    p.add_argument("--reward", choices=("geometric", "progress", "latent_masked"),
                   default="geometric", help="the search's reward: the tracker's pose cost, "
                   "the video reward or the masked latent distance")
    p.add_argument("--progress", type=Path, default=CKPT / "progress_push_t",
                   help="progress (video) reward params, for --reward progress")
    p.add_argument("--encoder", type=Path, default=CKPT / "encoder_push_t",
                   help="latent encoder params, for --reward latent_masked")
    p.add_argument("--start-qpos", type=Path, help=".npy of the start's qpos (default: --seed)")
    p.add_argument("--goal-pose", type=float, nargs=3, metavar=("X", "Y", "YAW"))
    p.add_argument("--out", type=Path, default=Path("runs/plan"))
    args = p.parse_args(argv)
    if args.warmup < 4:
        p.error(f"--warmup must be >= 4 (the world model's history), got {args.warmup}")
    own = {"progress": ("progress",), "latent_masked": ("encoder",)}.get(args.reward, ())
    for name in ("world_model", "prior", "tracker", *own):
        if not (getattr(args, name) / "config.json").is_file():
            p.error(f"--{name.replace('_', '-')}: {getattr(args, name)} is not a checkpoint "
                    f"(no config.json)")  # fmt: skip
    return args


def warm_start(scene, sim, steps: int, key, history: int):
    """``steps`` of the play policy from ``sim``: ``(state, frames [h], actions [h])``."""
    from wpjax.sim.play import PlayConfig, init_play_state, play_step

    cfg = PlayConfig()

    def body(carry, k):
        ps, s = carry
        a, ps = play_step(scene, cfg, ps, s, k)
        s = scene.step(s, a)
        return (ps, s), (scene.render(s), a)

    (_, sim), (frames, actions) = jax.lax.scan(
        body, (init_play_state(scene), sim), jax.random.split(key, steps))
    return sim, frames[-history:], actions[-history:].astype(jnp.float32)


def write_gif(path: Path, left: np.ndarray, right: np.ndarray, dt: float) -> None:
    """Side-by-side GIF of two frame sequences ``[T, H, W, 3]`` (enlarged ×3)."""
    from PIL import Image

    gap = np.full((left.shape[1], 2, 3), 255, np.uint8)
    frames = [np.concatenate([a, gap, b], axis=1).repeat(3, 0).repeat(3, 1)
              for a, b in zip(left, right, strict=True)]  # fmt: skip
    imgs = [Image.fromarray(f) for f in frames]
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.gif")
    imgs[0].save(tmp, save_all=True, append_images=imgs[1:], duration=int(1000 * dt), loop=0)
    tmp.replace(path)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    from wpjax import prior as prior_lib
    from wpjax import world_model as wm_lib
    from wpjax.rewards import GeometricRewardConfig, load_tracker

    t_start = time.perf_counter()
    wm, wm_params = wm_lib.load(args.world_model)
    prior, prior_params = prior_lib.load(args.prior)
    tracker, t_params = load_tracker(args.tracker)
    res = int(tracker.image_shape[0])
    scene = make_scene("push_t", resolution=res)
    goal = scene.goal if args.goal_pose is None else jnp.asarray([args.goal_pose], jnp.float32)
    key = jax.random.PRNGKey(args.seed)
    if args.start_qpos is not None:
        start = scene.set_state(None, np.load(args.start_qpos))
    else:
        start = scene.reset(key)
    sim, frames, actions = jax.jit(warm_start, static_argnums=(0, 2, 4))(
        scene, start, args.warmup, jax.random.fold_in(key, 1), wm.history)

    limit = float(scene.action_limit)
    if args.reward == "geometric":  # the tracker loaded above
        method = geometric_method(tracker, t_params, GeometricRewardConfig(action_limit=limit))
    else:
        checkpoint = {"progress": args.progress, "latent_masked": args.encoder}[args.reward]
        method = load_method(args.reward, checkpoint, scene)
    agent = Agent(wm, prior, method.value_fn, AgentConfig(action_limit=limit))
    params = AgentParams(world_model=wm_params, prior=prior_params, reward=method.params)
    goal_arg = method.goal_fn(method.params, frames[-1], goal_image(scene, sim, goal), goal)
    budgets = CPU_BUDGETS if args.budget == "cpu" else AGENT_BUDGETS
    mcts, runner = planner_configs(budgets, limit)
    env = agent.env_state(scene, params, sim, frames, actions, goal_arg)
    print(f"push-T from seed {args.seed} (+{args.warmup} play steps), {jax.devices()[0].platform}; "
          f"{mcts.num_expansions} expansions of {mcts.num_children} chunks, {method.name} "
          f"reward", flush=True)

    t0 = time.perf_counter()
    k_plan = jax.random.PRNGKey(args.plan_seed)
    if args.closed_loop:
        batch = jax.tree.map(lambda x: x[None], env)
        ep = jax.tree.map(lambda x: np.asarray(x)[0], run_agent(
            agent, scene, params, batch, mcts, None, runner, k_plan))  # fmt: skip
        pl = ep.first_plan
        n = int(ep.log.num_steps)
        executed, true_poses = ep.log.actions[:n], ep.poses[:n]
        sim_frames = ep.log.observations.image[:n]
    else:
        problem = agent.planning_problem(params, env.agent)
        pl = jax.tree.map(np.asarray, jax.jit(mcts_plan, static_argnums=1)(problem, mcts, k_plan))
        n = int(pl.length)
        executed = pl.actions[:n]
        true_poses, pusher = (np.asarray(x) for x in jax.jit(_replay, static_argnums=0)(
            scene, sim, jnp.asarray(executed)))  # fmt: skip
        sim_frames = np.asarray(jax.jit(jax.vmap(scene.renderer.render))(
            jnp.asarray(true_poses), jnp.asarray(pusher)))  # fmt: skip
    plan_s = time.perf_counter() - t0
    if n == 0:
        print("the search found no plan with a positive predicted return; nothing executed")
    wm_frames = np.asarray(pl.observations.image[: int(pl.length)])
    wm_end = np.asarray(tracker.poses(t_params, jnp.asarray(wm_frames[-1:])))[0] if len(
        wm_frames) else None  # fmt: skip

    pos0, yaw0 = (float(x) for x in pose_errors(scene.poses(sim)[0], goal[0]))
    summary = dict(seed=args.seed, warmup=args.warmup, budget=args.budget, reward=method.name,
                   closed_loop=args.closed_loop, plan_steps=int(pl.length),
                   executed_steps=n, predicted_return=float(np.sum(pl.rewards)),
                   start_err_cm=100 * pos0, start_yaw_err_rad=yaw0,
                   plan_s=plan_s, total_s=time.perf_counter() - t_start,
                   mcts=dataclasses.asdict(mcts))  # fmt: skip
    if wm_end is not None:
        e_pos, e_yaw = (float(x) for x in pose_errors(jnp.asarray(wm_end[0]), goal[0]))
        summary.update(world_model_end_err_cm=100 * e_pos, world_model_end_yaw_err_rad=e_yaw)
    if n > 0:
        pos, yaw = pose_errors(jnp.asarray(true_poses[None, :, 0]), goal[0])
        succ = np.asarray(success_at_any_time(pos, yaw))[0]
        pos, yaw = np.asarray(pos)[0], np.asarray(yaw)[0]
        summary.update(final_err_cm=float(100 * pos[-1]), final_yaw_err_rad=float(yaw[-1]),
                       best_err_cm=float(100 * pos.min()))  # fmt: skip
        for th, s in zip(THRESHOLDS_M, succ, strict=True):
            summary[f"success_{th * 100:g}cm"] = bool(s)
        m = min(len(wm_frames), len(sim_frames))
        if m:
            write_gif(args.out / "plan.gif", wm_frames[:m], sim_frames[:m], float(scene.dt))
            summary["gif"] = str(args.out / "plan.gif")
    args.out.mkdir(parents=True, exist_ok=True)
    tmp = args.out / "plan.json.tmp"
    tmp.write_text(json.dumps(summary, indent=2) + "\n")
    tmp.replace(args.out / "plan.json")

    print(f"plan: {summary['plan_steps']} steps ({summary['plan_steps'] * scene.dt:.1f} s), "
          f"predicted return {summary['predicted_return']:.3f}, searched in {plan_s:.0f} s")
    print(f"start: T {summary['start_err_cm']:.1f} cm and {yaw0:.2f} rad from the goal")
    if wm_end is not None:
        print(f"world model's view of the plan's end: {summary['world_model_end_err_cm']:.1f} cm,"
              f" {summary['world_model_end_yaw_err_rad']:.2f} rad")
    if n > 0:
        ok = ", ".join(f"{th * 100:g} cm: {'yes' if summary[f'success_{th * 100:g}cm'] else 'no'}"
                       for th in THRESHOLDS_M)  # fmt: skip
        print(f"simulator after execution: {summary['final_err_cm']:.1f} cm, "
              f"{summary['final_yaw_err_rad']:.2f} rad (best {summary['best_err_cm']:.1f} cm); "
              f"success (yaw < {YAW_THRESHOLD} rad) {ok}")
        if "gif" in summary:
            print(f"wrote {summary['gif']} (world model | simulator)")
    print(f"wrote {args.out / 'plan.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
