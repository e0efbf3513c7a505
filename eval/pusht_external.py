r"""WorldPlanner in another package's environment: gym-pusht (pymunk Push-T, LeRobot's benchmark).

Everything happens in gym-pusht: play data is collected there, the world model and the prior
train on it with the usual commands, and the agent (MCTS + CEM-MPC in the world model,
re-planning on image drift) acts there through :class:`wpjax.envs.External`; success is the
environment's own ``info["is_success"]`` (T coverage of the goal zone above 95%, at any step).

    pip install gym-pusht "pymunk<7"
    python eval/pusht_external.py collect --out data/gym_pusht_play --episodes 300
    python train/world_model.py --config configs/world_model_push_t.py \
        --data data/gym_pusht_play --out runs/wm_gym_pusht
    python train/prior.py --config configs/prior_gym_pusht.py --data data/gym_pusht_play \
        --out runs/prior_gym_pusht
    python eval/pusht_external.py evaluate --world-model runs/wm_gym_pusht/params \
        --prior runs/prior_gym_pusht/params --episodes 50 --out eval/results/gym_pusht.json

(``configs/prior_gym_pusht.py`` is push-T's prior with the colours of gym-pusht's agent and T,
which push-T's colour keys miss.) A CPU check of the same steps: ``collect --tiny`` (16
episodes of 100 steps at 16 px), the ``*_tiny.py`` configs, ``evaluate --tiny`` (4 episodes,
tiny budgets).

Conventions. gym-pusht's action is the agent's target position on a 512-unit board at 10 Hz;
wpjax actions are velocities, converted with :class:`wpjax.data.lerobot.PositionToVelocity`
(``dt`` 0.1 s, 1 unit = 1 mm, so the board is 0.512 m and the 0.2 m/s action limit is 20 units
per step). Observations are the environment's 96 px ``pixels`` resized to ``--resolution``.
Play: smooth random velocities (:func:`wpjax.envs.collect_play`), episode ``e`` reset with seed
``--seed + e`` and its noise drawn from its own stream; ``--workers N`` plays N episodes at
once in as many processes (gym-pusht holds one core; the same dataset whatever N). The
committed CPU run (``eval/results/gym_pusht_cpu.json``) was collected before the episodes had
streams of their own (one stream for all), so the same command now draws other actions.

Reward: gym-pusht has no pose tracker here (no ground-truth state is used), so the agent plans
on the raw-pixel latent distance (:func:`wpjax.rewards.pixel_encoder`, 16 × 16) to a goal
image: the environment reset to the T at its goal pose ``(256, 256, π/4)`` with the agent at
``--goal-agent`` (a corner, away from the T). The pixel distance also counts the agent's
disc and is a weak reward; it is the baseline that needs no training.

Evaluation episodes reset with seeds ``--seed`` (1000, fixed, never tuned on) ``+ i``; each
starts from its first frame repeated ``h`` times with zero actions and runs until gym-pusht's
300-step limit or success. Output (``--out``): ``rows`` one summary row (success rate, mean
best coverage, steps, plans, wall time; the first episode of each process includes its
compilation, ``first_in_process``), ``per_episode`` records and ``config`` (seed, resolution,
goal, budgets, the models by content). The file is rewritten after every episode, so a run
cut off keeps its finished episodes. ``--time-limit S`` starts no episode that would end more
than S seconds after the script started (at the slowest episode of this process so far, +5%;
before its first, the slowest first episode on record, which includes a compile), and
``--merge`` continues the run in ``--out`` from its first missing episode (same config, or
it refuses): a GPU machine's calls of 10 minutes run the 50 episodes in turns.

``--batch N`` runs N episodes at once, in N gym-pusht environments under one vmapped, jitted
loop (:class:`wpjax.envs.ExternalBatch`, :func:`wpjax.agent.external_episodes`): each episode
keeps its seed and key, the file is written after each batch, ``--time-limit`` goes by whole
batches (a record's ``batch_wall_s``; ``wall_s`` is its share), and a short last batch fills its
spare environments with its last episode again. One at a time, an episode's hundreds of MPC
updates and its plans are calls of batch one, which leave a GPU mostly idle; a batch makes them
calls of batch N (how much faster that is on a GPU has not been measured yet).
``tests/test_agent.py`` checks that a batch of external environments runs the episodes the
simulator runs one by one in a batch, and each environment executes exactly its logged steps.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import sys
import time
from pathlib import Path

import numpy as np

T0 = time.monotonic()  # --time-limit counts from here
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import wpjax  # noqa: E402,F401  (XLA flags before JAX starts)

ENV_ID = "gym_pusht/PushT-v0"
DT, SCALE, ACTION_LIMIT = 0.1, 0.001, 0.2
GOAL_POSE = (256.0, 256.0, np.pi / 4)


def make_external(resolution: int):
    """gym-pusht as an :class:`~wpjax.envs.External` (pixels resized, velocity actions)."""
    try:
        import gym_pusht  # noqa: F401
        import gymnasium as gym
    except ImportError as e:
        msg = f"pusht_external.py needs gym-pusht ({e}): pip install gym-pusht 'pymunk<7'"
        raise SystemExit(msg) from e
    from PIL import Image

    from wpjax.data.lerobot import PositionToVelocity
    from wpjax.envs import External, position_actions

    env = gym.make(ENV_ID, obs_type="pixels_agent_pos", render_mode="rgb_array")

    def pixels(env, last):
        frame = Image.fromarray(np.asarray(last[0]["pixels"], np.uint8))
        return np.asarray(frame.resize((resolution, resolution), Image.Resampling.BILINEAR))

    to_env = PositionToVelocity(dt=DT, scale=SCALE)
    action = position_actions(to_env, lambda env, last: np.asarray(last[0]["agent_pos"]))
    return External(env, observe=pixels, action=action, action_dim=2)


def collect(args) -> None:
    from wpjax.envs import collect_play

    ext = make_external(args.resolution)
    out = collect_play(ext, args.out, episodes=args.episodes, steps=args.steps,
                       action_limit=ACTION_LIMIT, dt=DT, seed=args.seed,
                       metadata={"env_id": ENV_ID, "action_convention": "velocity m/s, "
                                 "PositionToVelocity(dt=0.1, scale=0.001)"},
                       overwrite=args.overwrite, workers=args.workers,
                       make_external=functools.partial(make_external, args.resolution))  # fmt: skip
    print(f"wrote {out}")


def goal_image(ext, agent_xy) -> np.ndarray:
    """The frame of the T exactly on gym-pusht's goal zone (coverage checked) with the agent
    at ``agent_xy``. gym-pusht's ``reset_to_state`` sets the block's position before its angle,
    which turns it about its centre of mass and leaves it off the zone (30% coverage), so the
    angle is set first here."""
    ext.reset(options={"reset_to_state": [*agent_xy, *GOAL_POSE]})
    u = ext.env.unwrapped
    u.block.angle = GOAL_POSE[2]
    u.block.position = list(GOAL_POSE[:2])
    u.space.step(u.dt)
    cov = float(u._get_coverage())
    if cov < u.success_threshold:
        raise RuntimeError(f"goal image: the T covers only {cov:.0%} of the goal zone")
    ext.last = (u.get_obs(), ext.last[1])
    return ext.observation()


def episode_time_short(limit: float | None, records: list[dict], ran_here: int, now: float,
                       start: float) -> str | None:
    """Why the next call (one episode, or one batch of them) would not end within ``limit`` s
    of ``start``, or None if it would (or none is timed yet, or there is no limit).
    ``records[-ran_here:]`` ran in this process, the first call's (``first_in_process``) with
    its compile. A record's call took ``batch_wall_s`` (``wall_s`` for one episode a call).
    The estimate, plus 5%, is the slowest of this process's later calls; while it has run only
    its first, the slowest call on record that was not a process's first (that first itself if
    there is none); before it has run any, the slowest first call on record (a compile
    included)."""
    if limit is None:
        return None
    wall = lambda r: r.get("batch_wall_s", r["wall_s"])  # noqa: E731
    mine = records[len(records) - ran_here:] if ran_here else []
    later = [wall(r) for r in records if not r.get("first_in_process")]
    if any(not r.get("first_in_process") for r in mine):
        walls = [wall(r) for r in mine if not r.get("first_in_process")]
    elif mine:
        walls = later or [wall(r) for r in mine]
    else:
        walls = [wall(r) for r in records if r.get("first_in_process")]
    if not walls:
        return None
    need, left = 1.05 * max(walls), limit - (now - start)
    if need <= left:
        return None
    return (f"it needs about {need:.0f} s (the slowest call"
            f"{'' if mine else ' with a compile'} on record, +5%), {max(left, 0.0):.0f} s are "
            f"left of --time-limit {limit:g}")


def run_episodes(num: int, records: list[dict], run, write, time_limit: float | None,
                 start: float, now=time.monotonic, batch: int = 1) -> int:
    """Episodes ``0 .. num - 1`` that ``records`` (each with its ``episode``) lacks, in order,
    ``batch`` per call: ``run([i, ...])`` returns those episodes' records, which are marked
    ``first_in_process`` (those of this process's first call) or not, added to ``records``
    (kept in episode order) and written (``write()``), until a call would not end in time
    (:func:`episode_time_short`). Returns how many ran."""
    have = {r["episode"] for r in records}
    todo = [i for i in range(num) if i not in have]
    ran = 0
    for c in range(0, len(todo), batch):
        idx = todo[c:c + batch]
        short = episode_time_short(time_limit, records, ran, now(), start)
        if short:
            print(f"stopping before episode {idx[0]}: {short}; the same command with --merge "
                  f"runs the rest", flush=True)  # fmt: skip
            break
        recs = run(idx)
        records.extend(dict(episode=i, **r, first_in_process=ran == 0)
                       for i, r in zip(idx, recs, strict=True))  # fmt: skip
        ran += len(idx)
        write()
    records.sort(key=lambda r: r["episode"])
    return ran


def json_number(x: float | None):
    """``x`` as JSON stores it (an infinite bound as its text, e.g. ``"-inf"``)."""
    return x if x is None or np.isfinite(x) else str(x)


def evaluate(args) -> None:
    import jax
    import jax.numpy as jnp
    from agent_common import merge_base, merged_provenance

    from wpjax import agent as ag
    from wpjax import prior as prior_lib
    from wpjax import world_model as wm_lib
    from wpjax.agent import tasks
    from wpjax.envs import ExternalBatch
    from wpjax.planning.oracle_settings import budgets_from_args, planner_configs
    from wpjax.results import files_digest, write_results
    from wpjax.rewards import latent_reward, pixel_encoder

    budgets = budgets_from_args(args, args.tiny, tasks.AGENT_BUDGETS, tasks.TINY_AGENT_BUDGETS)
    config = dict(env=ENV_ID, seed=args.seed, resolution=args.resolution,
                  goal=dict(pose=list(GOAL_POSE), agent=list(args.goal_agent)),
                  budgets=dataclasses.asdict(budgets),
                  min_plan_return=json_number(args.min_plan_return),
                  **(dict(batch=args.batch) if args.batch > 1 else {}),
                  models={k: files_digest(getattr(args, k), content=True)
                          for k in ("world_model", "prior")})  # fmt: skip
    old = merge_base(args, config)  # before any work
    records = [dict(r) for r in old["per_episode"]] if old else []
    records = [r for r in records if r["episode"] < args.episodes]
    wm, wm_params = wm_lib.load(args.world_model)
    prior, prior_params = prior_lib.load(args.prior)
    encode, enc_params = pixel_encoder(16)
    agent = ag.Agent(wm, prior, ag.state_value(latent_reward(encode), 2),
                     ag.AgentConfig(action_limit=ACTION_LIMIT))  # fmt: skip
    params = ag.AgentParams(world_model=wm_params, prior=prior_params, reward=enc_params)
    mcts, runner = planner_configs(budgets, ACTION_LIMIT)
    ext = make_external(args.resolution)
    goal = jnp.asarray(goal_image(ext, args.goal_agent))
    h, n = agent.history, args.batch
    # --batch N: N environments at once under one vmapped loop (ExternalBatch)
    batch = ExternalBatch([ext] + [make_external(args.resolution) for _ in range(n - 1)]
                          ) if n > 1 else None  # fmt: skip

    def check(first):
        if first.shape[-3:] != tuple(goal.shape):
            raise SystemExit(f"frames {first.shape[-3:]} do not match the world model's input "
                             f"{tuple(goal.shape)}")  # fmt: skip

    def record(i, e, log, wall, batch_wall):
        seed = args.seed + i
        cov = [float(info.get("coverage", 0.0)) for info in e.infos]
        print(f"episode {i} (seed {seed}): success {e.success}, best coverage "
              f"{max(cov):.2f}, {int(log.num_steps)} steps, {int(log.num_plans)} plans, "
              f"{wall:.1f} s" + (f" (a batch of {n}: {batch_wall:.1f} s)" if n > 1 else ""),
              flush=True)  # fmt: skip
        rec = dict(seed=seed, success=e.success, best_coverage=max(cov),
                   final_coverage=cov[-1], steps=int(log.num_steps), env_steps=e.steps,
                   plans=int(log.num_plans), wall_s=wall)  # fmt: skip
        return rec | (dict(batch_wall_s=batch_wall) if n > 1 else {})

    def run_one(idx):
        (i,) = idx
        seed = args.seed + i
        ext.reset(seed=seed)
        first = ext.observation()
        check(first)
        frames = jnp.asarray(np.stack([first] * h))
        t0 = time.perf_counter()
        log = jax.device_get(ag.external_episode(
            agent, ext, params, frames, jnp.zeros((h, 2)), goal, mcts, runner,
            jax.random.PRNGKey(seed), min_plan_return=args.min_plan_return))  # fmt: skip
        wall = time.perf_counter() - t0
        return [record(i, ext, log, wall, wall)]

    def run_batch(idx):
        # a short last batch fills its spare environments with its last episode again
        # (the same program; their records are dropped)
        pad = list(idx) + [idx[-1]] * (n - len(idx))
        seeds = [args.seed + i for i in pad]
        batch.reset(seeds=seeds)
        first = batch.observations()
        check(first)
        frames = jnp.asarray(np.repeat(first[:, None], h, axis=1))
        keys = jnp.stack([jax.random.PRNGKey(s) for s in seeds])
        goals = jnp.broadcast_to(goal, (n, *goal.shape))
        t0 = time.perf_counter()
        log = jax.device_get(ag.external_episodes(
            agent, batch, params, frames, jnp.zeros((n, h, 2)), goals, mcts, runner, keys,
            min_plan_return=args.min_plan_return))  # fmt: skip
        wall = time.perf_counter() - t0
        return [record(i, batch.externals[b], jax.tree.map(lambda x, b=b: x[b], log),
                       wall / len(idx), wall) for b, i in enumerate(idx)]  # fmt: skip

    def write():
        done = sorted(records, key=lambda r: r["episode"])
        succ = np.array([r["success"] for r in done], float)
        row = dict(env=ENV_ID, method="mcts_pixel_distance", episodes=len(done),
                   complete=len(done) == args.episodes, seed=args.seed,
                   success_rate=float(succ.mean()),
                   best_coverage_mean=float(np.mean([r["best_coverage"] for r in done])),
                   steps_mean=float(np.mean([r["steps"] for r in done])),
                   plans_mean=float(np.mean([r["plans"] for r in done])),
                   wall_s_per_episode=float(np.mean([r["wall_s"] for r in done])))  # fmt: skip
        extra = dict(per_episode=done, config=config,
                     checkpoints=dict(world_model=str(args.world_model),
                                      prior=str(args.prior)))  # fmt: skip
        if old:
            extra["merged"] = merged_provenance(old)
        write_results(args.out, [row], extra=extra)

    ran = run_episodes(args.episodes, records, run_one if batch is None else run_batch, write,
                       args.time_limit, T0, batch=n)  # fmt: skip
    complete = len(records) == args.episodes
    if not ran and old is not None and old["rows"][0].get("complete") != complete:
        write()  # none ran, but the row says how many of --episodes are there
    if not ran and complete:
        print(f"{args.out}: all {len(records)} episodes are there already")


def parse_args(argv=None) -> argparse.Namespace:
    from wpjax.agent import tasks
    from wpjax.planning.oracle_settings import add_budget_flags

    p = argparse.ArgumentParser(prog="python eval/pusht_external.py",
                                description=__doc__.split("\n\n")[0])  # fmt: skip
    sub = p.add_subparsers(dest="command", required=True)
    c = sub.add_parser("collect", help="play data in gym-pusht, as a wpjax dataset")
    c.add_argument("--out", type=Path, required=True)
    c.add_argument("--episodes", type=int, default=None, help="episodes (300; --tiny 16)")
    c.add_argument("--steps", type=int, default=None, help="steps per episode (300; tiny 100)")
    c.add_argument("--resolution", type=int, default=None, help="frame size (64; tiny 16)")
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--workers", type=int, default=1,
                   help="processes playing episodes at once, each with its own gym-pusht (the "
                   "same dataset whatever the number)")
    c.add_argument("--overwrite", action="store_true")
    c.add_argument("--tiny", action="store_true")
    e = sub.add_parser("evaluate", help="the agent in gym-pusht, its own success signal")
    e.add_argument("--world-model", type=Path, required=True)
    e.add_argument("--prior", type=Path, required=True)
    e.add_argument("--episodes", type=int, default=None, help="episodes (50; --tiny 4)")
    e.add_argument("--seed", type=int, default=1000, help="first reset seed (fixed)")
    e.add_argument("--resolution", type=int, default=None,
                   help="frame size, the training data's (64; --tiny 16)")
    e.add_argument("--goal-agent", type=float, nargs=2, default=(60.0, 60.0),
                   help="agent position in the goal image (board units)")
    e.add_argument("--min-plan-return", type=float, default=0.0,
                   help="execute a plan only if its predicted return exceeds this (--tiny: "
                   "every plan, so the untrained check still acts)")
    e.add_argument("--out", type=Path, default=Path("eval/results/gym_pusht.json"))
    e.add_argument("--time-limit", type=float, default=None, metavar="S",
                   help="start no episode that would end more than S seconds after the script "
                   "started (from the episodes so far); --merge continues")
    e.add_argument("--batch", type=int, default=1, metavar="N",
                   help="episodes at once: N environments under one vmapped, jitted loop "
                   "(wpjax.envs.ExternalBatch), written after each batch; the batch is part of "
                   "the config (a batch's numerics differ slightly from one episode's)")
    e.add_argument("--merge", action="store_true",
                   help="continue the run in --out (same config): its episodes are kept and "
                   "only the missing ones run")
    e.add_argument("--tiny", action="store_true")
    add_budget_flags(e, tasks.AGENT_BUDGETS, tasks.TINY_AGENT_BUDGETS)
    args = p.parse_args(argv)
    tiny = args.tiny
    if args.command == "collect":
        args.episodes = args.episodes or (16 if tiny else 300)
        args.steps = args.steps or (100 if tiny else 300)
        args.resolution = args.resolution or (16 if tiny else 64)
    else:
        args.episodes = args.episodes or (4 if tiny else 50)
        args.resolution = args.resolution or (16 if tiny else 64)
        if tiny:
            args.min_plan_return = None
        for name in ("world_model", "prior"):
            if not getattr(args, name).exists():
                p.error(f"--{name.replace('_', '-')}: {getattr(args, name)} does not exist")
        if args.time_limit is not None and not args.time_limit > 0:
            p.error(f"--time-limit must be > 0 seconds, got {args.time_limit}")
    for name in ("episodes", "steps", "resolution", "workers", "batch"):
        v = getattr(args, name, None)
        if v is not None and v < 1:
            p.error(f"--{name} must be >= 1, got {v}")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.command == "collect":
        collect(args)
    else:
        evaluate(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
