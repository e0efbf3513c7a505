r"""Speed of planning in the learned world model: a batch of MCTS plans, and one MPC update.

    python eval/bench_planning.py                               # the committed run (GPU)
    python eval/bench_planning.py --tiny --out runs/bench_planning_tiny.json   # a CPU check

Models: the shipped push-T world model, play prior and pose tracker (geometric reward;
``--world-model``, ``--prior``, ``--tracker``). Problems: ``--batch`` random push-T starts
(``scene.reset`` of ``split(PRNGKey(--seed), B)``) after 8 steps of the play policy, which fill
the world model's history. Rows:

- ``mcts``: one batched, jitted MCTS search per problem at the table's budget
  (:data:`wpjax.agent.tasks.AGENT_BUDGETS`, or the budget flags); ``wall_s`` for the whole
  batch and per problem. ``outside_world_model_frac`` is the share of that time spent outside
  world-model calls, measured by running the identical search with the world model's step
  replaced by a stand-in of the same shapes that does no work (it repeats the last frame):
  ``wall(stand-in) / wall(real)``. Target (issue 7): 100 plans in ≤ 5 minutes.
- ``mcts_split``: the same batch of searches split over ``--devices`` N of the local devices
  (:func:`wpjax.parallel.split_batch`: each device searches its own problems, no
  communication), for each N > 1 given; ``problems_per_s``, ``speedup`` over the one-device
  ``mcts`` row and ``scaling_efficiency`` = speedup / N (issue 9).
- ``mpc``: one CEM-MPC control update (``--mpc-samples`` 16 candidates × ``--mpc-iterations``
  10 here, a 4-step window; the other budgets are the table's) in the world model, for one
  problem and for the batch. Target: ≤ 50 ms for one.

``--wm-num-steps N`` makes the world model generate with N Euler steps instead of its
checkpoint's (3) in every row, a speed-for-fidelity trade (``wm_num_steps`` in each row; how
well the model then predicts is measured by ``eval/world_model_fidelity.py --num-steps N``).
``--fast-variance`` gives its group norms one-pass statistics (``fast_variance`` in each row):
the same parameters, half the reduction kernels of a denoiser call, equal up to rounding.

``--profile DIR`` also runs one more one-problem MPC update under ``jax.profiler`` (a Perfetto
trace under DIR) and adds ``profiles`` to the JSON: the device events (kernels) of the update
and per sequential denoiser call, their summed and busy time against the update's span (the
rest is the device waiting), and the kernels that took the most time
(:func:`wpjax.bench.kernel_summary`). A CPU run records no device events.

``--mpc-variants V ...`` (with ``--only mpc``) times the MPC rows once per variant of
:data:`MPC_VARIANTS` in one process, which sets up once for all of them (each row names its
``variant``; the search's model and the flags' settings are the base each changes). The
``lean*`` variants track in a leaner network than the search's (one res block a level, and
three levels for ``lean3``), built with random parameters: an update's time does not depend
on the weights, so they say which network is worth training for the MPC before any is.

``--mpc-world-model PATH`` makes the MPC track in a trained world model of its own (e.g.
``configs/world_model_push_t_lean.py``'s, :attr:`wpjax.agent.Agent.tracking_model` with
:attr:`wpjax.agent.AgentParams.tracking`) while the search keeps ``--world-model``. Every MPC
row says what it tracked in (``tracking_network``: the search's network, or its own with its
levels, res blocks, parameter count and weights).

Each timing is the best of ``--repeats`` runs (the MPC rows: at least 10) of the
ahead-of-time compiled computation; the compile is timed apart (``compile_s``), and so is
what comes before the rows (``setup_s``: loading the models, simulating the starts and
compiling that), which dominates a one-row run such as ``--only mpc --batch 1``.
Output: ``eval/results/bench_planning.json`` (DESIGN §5 shape) and a markdown table.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import wpjax  # noqa: E402,F401  (XLA flags before JAX starts)
from wpjax import agent as ag  # noqa: E402
from wpjax.agent.plan import CKPT, warm_start  # noqa: E402
from wpjax.agent.tasks import AGENT_BUDGETS, TINY_AGENT_BUDGETS, geometric_method  # noqa: E402
from wpjax.bench import profile_run  # noqa: E402
from wpjax.checkpoint import portable_path  # noqa: E402
from wpjax.parallel import data_mesh, split_batch  # noqa: E402
from wpjax.planning import CEMConfig, plan, track  # noqa: E402
from wpjax.planning.oracle_settings import (  # noqa: E402
    add_budget_flags,
    budgets_from_args,
    planner_configs,
)
from wpjax.results import write_results  # noqa: E402
from wpjax.sim import make_scene  # noqa: E402
from wpjax.world_model import WorldModelState  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
BENCH_BUDGETS = dataclasses.replace(AGENT_BUDGETS, mpc_samples=16, mpc_zero_mean=0,
                                    mpc_iterations=10)  # the MPC update: 16 × 10
# --mpc-variants: what each changes from the flags' settings, in the MPC's world model
# (wm_num_steps, fast_variance), its network (denoiser: DenoiserConfig fields of a leaner
# tracking model, timed with random parameters) or its budgets (mpc_*); the first eight are
# the mpcsweep variants of scripts/gpu_jobs.sh that need no XLA flags of their own
# (eval/mpc_sweep_summary.py CHANGES)
LEAN = dict(res_blocks=1)  # 1 res block down / 2 up a level: 2/3 of the convolutions
LEAN3 = dict(res_blocks=1, levels=(64, 64, 64))  # and 3 levels: 1/2 of them (CPU HLO count)
MPC_VARIANTS = {
    "base": {},
    "iters3": dict(mpc_iterations=3),
    "euler1": dict(wm_num_steps=1),
    "window2": dict(mpc_window=2),
    "fastvar": dict(fast_variance=True),
    "euler1_fastvar": dict(wm_num_steps=1, fast_variance=True),
    "euler1_window2": dict(wm_num_steps=1, mpc_window=2),
    "euler1_window2_fastvar": dict(wm_num_steps=1, mpc_window=2, fast_variance=True),
    "lean_euler1": dict(denoiser=LEAN, wm_num_steps=1),
    "lean3_euler1": dict(denoiser=LEAN3, wm_num_steps=1),
    "lean3_euler1_fastvar": dict(denoiser=LEAN3, wm_num_steps=1, fast_variance=True),
    "lean3": dict(denoiser=LEAN3),
}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python eval/bench_planning.py",
                                description=__doc__.split("\n\n")[0])  # fmt: skip
    p.add_argument("--world-model", type=Path, default=CKPT / "world_model_push_t")
    p.add_argument("--prior", type=Path, default=CKPT / "prior_push_t")
    p.add_argument("--tracker", type=Path, default=CKPT / "tracker_push_t")
    p.add_argument("--batch", type=int, default=None, help="problems (default 100, tiny 2)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repeats", type=int, default=None, help="timed runs (default 3, tiny 1)")
    p.add_argument("--tiny", action="store_true", help="CPU-check sizes")
    p.add_argument("--devices", type=int, nargs="*", default=None,
                   help="device counts for the split-batch rows (default: all local devices)")
    p.add_argument("--only", choices=("mcts", "mpc"), default=None,
                   help="run only the MCTS rows (mcts, mcts_split) or only the MPC rows")
    p.add_argument("--wm-num-steps", type=int, default=None,
                   help="the world model's sampler steps (default: its checkpoint's)")
    p.add_argument("--fast-variance", action="store_true",
                   help="the world model's group norms take one-pass statistics "
                        "(wpjax.world_model.with_fast_variance; same parameters)")
    p.add_argument("--profile", type=Path, default=None,
                   help="also profile one update of the one-problem MPC row into this folder "
                        "(jax.profiler, Perfetto trace) and add where its device time went to "
                        "the JSON (profiles)")
    p.add_argument("--mpc-world-model", type=Path, default=None, metavar="PATH",
                   help="the MPC tracks in this world model (a network of its own, e.g. "
                        "configs/world_model_push_t_lean.py's, trained on the same data; "
                        "--wm-num-steps and --fast-variance apply to it too), the search in "
                        "--world-model")
    p.add_argument("--mpc-variants", nargs="+", default=None, choices=list(MPC_VARIANTS),
                   metavar="VARIANT",
                   help="with --only mpc: the MPC rows once per variant, in one process "
                        "(one set-up for all; each row names its variant): "
                        + ", ".join(MPC_VARIANTS))
    p.add_argument("--out", type=Path, default=ROOT / "eval" / "results" / "bench_planning.json")
    add_budget_flags(p, BENCH_BUDGETS, TINY_AGENT_BUDGETS)
    args = p.parse_args(argv)
    if args.mpc_variants is not None:
        if args.only != "mpc":
            p.error("--mpc-variants needs --only mpc")
        if args.profile is not None:
            p.error("--mpc-variants: profile one variant at a time (without --mpc-variants)")
        if len(set(args.mpc_variants)) != len(args.mpc_variants):
            p.error(f"--mpc-variants: a variant is named twice in {args.mpc_variants}")
        lean = [v for v in args.mpc_variants if "denoiser" in MPC_VARIANTS[v]]
        if lean and args.mpc_world_model is not None:
            p.error(f"--mpc-variants {' '.join(lean)} time networks of their own; "
                    "--mpc-world-model gives one already")
    args.batch = args.batch or (2 if args.tiny else 100)
    args.repeats = args.repeats or (1 if args.tiny else 3)
    if min(args.batch, args.repeats) < 1:
        p.error("--batch and --repeats must be >= 1")
    args.budgets = budgets_from_args(args, args.tiny, BENCH_BUDGETS, TINY_AGENT_BUDGETS)
    n_local = jax.local_device_count()
    args.devices = sorted({n for n in (args.devices or [n_local]) if n > 1})
    if any(n > n_local for n in args.devices):
        p.error(f"--devices {args.devices}: only {n_local} local device(s)")
    return args


def timed(fn, *xs, repeats: int) -> tuple[float, float]:
    """``(compile s, best of repeats s)`` of the jitted ``fn``, compiled ahead of time so that
    every timed run is a run (one is enough: a GPU run of the batch takes minutes)."""
    t0 = time.perf_counter()
    compiled = fn.lower(*xs).compile()
    compile_s = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*xs))
        best = min(best, time.perf_counter() - t0)
    return compile_s, best


def stand_in(agent: ag.Agent) -> ag.Agent:
    """The same agent with a world model whose step does no work (repeats the last frame)."""
    wm = agent.world_model

    @dataclasses.dataclass(frozen=True, eq=False)
    class NullModel:
        config: object = wm.config

        @property
        def history(self) -> int:
            return wm.history

        def step(self, params, state, action, key):
            del params, key
            frame = state.frames[-1]
            actions = jnp.concatenate([state.actions[1:], action[None].astype(jnp.float32)])
            frames = jnp.concatenate([state.frames[1:], frame[None]])
            return WorldModelState(frames=frames, actions=actions), frame

    return ag.Agent(NullModel(), agent.prior, agent.value_fn, agent.config)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    t_start = time.perf_counter()
    from wpjax import prior as prior_lib
    from wpjax import world_model as wm_lib
    from wpjax.rewards import GeometricRewardConfig, load_tracker

    wm, wm_params = wm_lib.load(args.world_model)
    try:
        wm = wm_lib.with_sampler(wm, num_steps=args.wm_num_steps)
    except ValueError as e:
        raise SystemExit(f"--wm-num-steps: {e}") from e
    wm = wm_lib.with_fast_variance(wm, args.fast_variance)
    prior, prior_params = prior_lib.load(args.prior)
    tracker, t_params = load_tracker(args.tracker)
    scene = make_scene("push_t", resolution=int(tracker.image_shape[0]))
    limit = float(scene.action_limit)
    method = geometric_method(tracker, t_params, GeometricRewardConfig(action_limit=limit))
    tm, tm_params = None, None
    if args.mpc_world_model is not None:  # --wm-num-steps and --fast-variance apply to it too
        tm, tm_params = wm_lib.load(args.mpc_world_model)
        tm = wm_lib.with_sampler(tm, num_steps=args.wm_num_steps)
        tm = wm_lib.with_fast_variance(tm, args.fast_variance or tm.config.denoiser.fast_variance)
    agent = ag.Agent(wm, prior, method.value_fn, ag.AgentConfig(action_limit=limit),
                     tracking_model=tm)  # fmt: skip
    params = ag.AgentParams(world_model=wm_params, prior=prior_params, reward=t_params,
                            tracking=tm_params)  # fmt: skip
    mcts, _ = planner_configs(args.budgets, limit)
    b = args.batch
    print(f"bench_planning: {b} problems on {jax.devices()[0].platform}; {mcts}", flush=True)

    keys = jax.random.split(jax.random.PRNGKey(args.seed), b)
    warm = jax.jit(jax.vmap(lambda k: warm_start(scene, scene.reset(k), 8, k, wm.history)))
    sims, frames, actions = warm(keys)
    roots = jax.vmap(lambda f, a: agent.initial_state(params, f, a, scene.goal))(frames, actions)
    setup_s = time.perf_counter() - t_start  # models loaded, starts simulated (compiles too)
    print(f"  set up in {setup_s:.1f} s (models, {b} simulated starts)", flush=True)

    def search_fn(a: ag.Agent, mesh=None):
        def one(root, key):
            return plan(a.planning_problem(params, root), mcts, key).length
        return jax.jit(split_batch(jax.vmap(one), mesh, (True, True)))

    rows = []
    pkeys = jax.random.split(jax.random.PRNGKey(1), b)
    if args.only != "mpc":
        rows += mcts_rows(args, agent, search_fn, roots, pkeys, mcts)
    for r in rows:
        r["wm_num_steps"] = int(wm.config.edm.num_steps)
        r["fast_variance"] = bool(wm.config.denoiser.fast_variance)
    if args.only != "mcts" and args.mpc_variants is None:
        rows += mpc_rows(args, agent, params, roots, frames, pkeys, limit)
    for v in args.mpc_variants or []:
        spec = MPC_VARIANTS[v]
        src, p_v = agent.mpc_model, params
        if "denoiser" in spec:  # a leaner network; its time does not depend on its weights
            cfg = dataclasses.replace(wm.config, denoiser=dataclasses.replace(
                wm.config.denoiser, **spec["denoiser"]))  # fmt: skip
            src, own = wm_lib.WorldModel.create(cfg, jax.random.key(0))
            p_v = dataclasses.replace(params, tracking=own)
        v_tm = wm_lib.with_sampler(src, num_steps=spec.get("wm_num_steps"))
        fast = spec.get("fast_variance", v_tm.config.denoiser.fast_variance)
        v_tm = wm_lib.with_fast_variance(v_tm, fast)
        a_v = ag.Agent(wm, prior, method.value_fn, agent.config, tracking_model=v_tm)
        bu = dataclasses.replace(args.budgets, **{k: x for k, x in spec.items()
                                                  if k.startswith("mpc_")})  # fmt: skip
        print(f"  variant {v}", flush=True)
        rows += [dict(variant=v, **r)
                 for r in mpc_rows(args, a_v, p_v, roots, frames, pkeys, limit, bu)]
    profiles = [dict(what=r["what"], batch=r["batch"], **r.pop("profile"))
                for r in rows if "profile" in r]  # fmt: skip
    write_results(args.out, rows, extra=dict(
        budgets=dataclasses.asdict(args.budgets), only=args.only, setup_s=setup_s,
        xla_flags=os.environ.get("XLA_FLAGS", ""),
        **({"profiles": profiles} if profiles else {})))  # fmt: skip
    return 0


def mcts_rows(args, agent, search_fn, roots, pkeys, mcts) -> list[dict]:
    """The ``mcts`` row and, for each of ``--devices``, an ``mcts_split`` row."""
    b, rows = args.batch, []
    c_full, t_full = timed(search_fn(agent), roots, pkeys, repeats=args.repeats)
    c_null, t_null = timed(search_fn(stand_in(agent)), roots, pkeys, repeats=args.repeats)
    rows.append(dict(what="mcts", batch=b, devices=1, wall_s=t_full,
                     wall_s_per_problem=t_full / b, problems_per_s=b / t_full,
                     compile_s=c_full, stand_in_wall_s=t_null,
                     outside_world_model_frac=t_null / t_full,
                     expansions=mcts.num_expansions, children=mcts.num_children,
                     sim_rollouts=mcts.num_sim_rollouts, sim_horizon=mcts.sim_horizon,
                     chunk=agent.chunk, target_s_for_100=300.0,
                     meets_target=bool(t_full / b * 100 <= 300.0)))  # fmt: skip
    print(f"  mcts: {t_full:.2f} s for {b} ({t_full / b:.3f} s each), outside the world model "
          f"{100 * t_null / t_full:.0f}%", flush=True)
    for n in args.devices:
        fn = search_fn(agent, data_mesh(jax.local_devices()[:n]))
        c, t = timed(fn, roots, pkeys, repeats=args.repeats)
        rows.append(dict(what="mcts_split", batch=b, devices=n, wall_s=t,
                         wall_s_per_problem=t / b, problems_per_s=b / t, compile_s=c,
                         speedup=t_full / t, scaling_efficiency=t_full / t / n))  # fmt: skip
        print(f"  mcts on {n} devices: {t:.2f} s ({b / t:.2f} problems/s, "
              f"{t_full / t:.2f}x one device)", flush=True)
    return rows


def mpc_rows(args, agent, params, roots, frames, pkeys, limit, budgets=None) -> list[dict]:
    """One ``mpc`` row for one problem and, with ``--batch`` > 1, one for the batch, in the
    agent's tracking model, at ``budgets`` (default: the flags')."""
    b, bu, rows = args.batch, budgets or args.budgets, []
    tm = agent.mpc_model
    cem = CEMConfig(window=bu.mpc_window, num_knots=bu.mpc_knots, num_samples=bu.mpc_samples,
                    num_zero_mean=bu.mpc_zero_mean, num_elites=bu.mpc_elites,
                    num_iterations=bu.mpc_iterations, sigma_init=bu.mpc_sigma,
                    sigma_min=bu.mpc_sigma_min, action_limit=limit)  # fmt: skip
    tp = agent.tracking_problem(params)
    w = cem.window  # reference: the last frame repeated (what a resting plan would show)
    frame_spec = ag.AgentFrame(image=jnp.repeat(frames[:, -1:], w, axis=1),
                               value=jnp.zeros((b, w)), prev_value=jnp.zeros((b, w)))  # fmt: skip
    nominal = jnp.zeros((b, w, 2))

    def mpc(root, nom, ref, key):
        return track(tp, root, nom, ref, cem, key).actions

    for n in sorted({1, b}):
        sub = jax.tree.map(lambda x, n=n: x[:n], (roots, nominal, frame_spec, pkeys))
        fn = jax.jit(jax.vmap(mpc))
        c, t = timed(fn, *sub, repeats=max(args.repeats, 10))
        rows.append(dict(what="mpc", batch=n, wall_s=t, ms_per_update=1000 * t,
                         compile_s=c, samples=cem.num_samples + cem.num_zero_mean,
                         iterations=cem.num_iterations, window=cem.window, target_ms=50.0,
                         meets_target=bool(1000 * t <= 50.0) if n == 1 else None,
                         wm_num_steps=int(tm.config.edm.num_steps),
                         fast_variance=bool(tm.config.denoiser.fast_variance),
                         tracking_network=tracking_network(agent, params, args)))  # fmt: skip
        print(f"  mpc batch {n}: {1000 * t:.1f} ms per update", flush=True)
        if n == 1 and args.profile is not None:
            rows[-1]["profile"] = mpc_profile(fn, sub, args.profile, cem, agent)
    return rows


def tracking_network(agent: ag.Agent, params: ag.AgentParams, args) -> dict:
    """What the MPC row's model is: ``world_model`` (the search's network), or a network of
    its own with its levels, res blocks and parameter count, trained (``--mpc-world-model``)
    or random (a lean variant, timed only)."""
    if not agent.tracking_network_own:
        return {"network": "world_model"}
    d = agent.mpc_model.config.denoiser
    return {"network": "own", "levels": list(d.levels), "res_blocks": d.res_blocks,
            "params": int(sum(x.size for x in jax.tree.leaves(params.tracking))),
            "weights": (portable_path(args.mpc_world_model) if args.mpc_world_model
                        else "random (timing only)")}  # fmt: skip


def mpc_profile(fn, args, trace_dir: Path, cem: CEMConfig, agent: ag.Agent) -> dict:
    """One profiled MPC update (after a warm-up): :func:`wpjax.bench.profile_run`, with the
    device events per sequential denoiser call (iterations × window × sampler steps)."""
    jax.block_until_ready(fn(*args))
    prof = profile_run(lambda: fn(*args), str(trace_dir))
    tm = agent.mpc_model
    calls = cem.num_iterations * cem.window * int(tm.config.edm.num_steps)
    prof.update(denoiser_calls=calls, kernels_per_call=prof["kernels"] / calls,
                trace=portable_path(prof["trace"]))  # fmt: skip
    print(f"  mpc profile: {prof['kernels']} device events ({prof['kernels_per_call']:.0f} a "
          f"denoiser call), busy {prof['busy_us'] / 1e3:.1f} of {prof['span_us'] / 1e3:.1f} ms; "
          "top: " + ", ".join(f"{r['name'][:40]} {100 * r['frac']:.0f}%" for r in prof["top"][:5]),
          flush=True)  # fmt: skip
    return prof


if __name__ == "__main__":
    sys.exit(main())
