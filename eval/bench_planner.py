"""Tree-search overhead of ``wpjax.planning.mcts`` next to ``mctx``, with a trivial model.

Run (GPU or CPU; the defaults are the GPU sizes)::

    python eval/bench_planner.py                                   # batch 1 … 1024
    python eval/bench_planner.py --batch 1 8 --iterations 16 --repeats 2   # a CPU smoke run

The model is trivial (state ``[2]``, ``s ← s + a``, reward ``−‖s‖²``, a Gaussian chunk prior
with ``T_chunk = 1``), so the time is the search's own bookkeeping. Rows:

- ``wpjax``: default MCTS, one simulation per iteration, ``sim_horizon`` 0 (score = path return,
  no rollouts); about one expansion of ``K`` children every ``K`` iterations.
- ``wpjax-fast``: ``simulate_all_children``; every iteration expands ``K`` children and scores
  all of them, so iteration = expansion.
- ``mctx``: ``mctx.muzero_policy`` with ``K`` actions, one recurrent call per simulation.

Figures: ``wall_ms`` (one batched search, median of ``repeats``), ``sims_per_s`` (batch ×
simulations / s), ``expansions_per_s`` and ``us_per_expansion`` (per batched call: the issue's
target is ours per expansion ≤ mctx's per simulation at equal batch; an mctx simulation expands
one node). Results go to ``eval/results/bench_planner.json`` (``--out``) in the DESIGN §5 shape.

``--oracle-batch`` adds rows ``oracle-plan``: the wall time of one MCTS plan per problem for a
batch of push-T problems with the true MJX scene as the model (the budgets of the committed
oracle evaluation, :data:`wpjax.planning.oracle_settings.DEFAULT_BUDGETS`: 48 expansions of 8
children, 2 rollouts of 2 chunks of 8 steps; starts ``scene.reset`` of
``split(PRNGKey(0), batch)``), with the sim steps per second that implies. The tree search's
own share is the trivial-model rows' time at the same batch and expansions.
"""

from __future__ import annotations

import argparse
import functools
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from wpjax.planning import MCTSConfig, PlanningProblem, problem_in_axes, search  # noqa: E402
from wpjax.results import write_results  # noqa: E402


def _step(_, s, a, key):
    s = s + a
    return s, s


def _prior(_, s, key, num):
    return jax.random.normal(key, (num, 1, 2))


def _reward(_, frames, actions, goal):
    return -jnp.sum((frames - goal) ** 2, axis=-1)


def _time(fn, *args, repeats: int) -> tuple[float, float]:
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), first


def bench_wpjax(batch: int, iters: int, k: int, fast: bool, repeats: int) -> dict:
    config = MCTSConfig(
        num_children=k,
        num_expansions=iters,
        max_iterations=iters,
        num_sim_rollouts=1,
        sim_horizon=0,
        simulate_all_children=fast,
    )
    problem = PlanningProblem(
        step_fn=_step,
        prior_fn=_prior,
        reward_fn=_reward,
        goal=jnp.zeros((batch, 2)),
        root_state=jnp.ones((batch, 2)),
    )
    keys = jax.random.split(jax.random.key(0), batch)

    @jax.jit
    def run(problem, keys):
        tree, info = jax.vmap(search, in_axes=(problem_in_axes(problem), None, 0))(
            problem, config, keys
        )
        return tree.num_expansions, tree.num_sims.sum(-1), info.iterations

    wall, first = _time(run, problem, keys, repeats=repeats)
    expansions, sims, _ = jax.device_get(run(problem, keys))
    return dict(
        method="wpjax-fast" if fast else "wpjax",
        batch=batch,
        iterations=iters,
        num_children=k,
        wall_ms=wall * 1e3,
        compile_s=first - wall,
        sims_per_s=float(sims.sum()) / wall,
        expansions_per_s=float(expansions.sum()) / wall,
        us_per_expansion=wall * 1e6 / float(expansions.mean()),
        us_per_sim=wall * 1e6 / float(sims.mean()),
    )


def bench_mctx(batch: int, iters: int, k: int, repeats: int) -> dict:
    import mctx

    table = jax.random.normal(jax.random.key(1), (k, 2))

    def recurrent_fn(params, key, action, emb):
        emb = emb + table[action]
        out = mctx.RecurrentFnOutput(
            reward=-jnp.sum(emb**2, -1),
            discount=jnp.ones(emb.shape[0]),
            prior_logits=jnp.zeros((emb.shape[0], k)),
            value=jnp.zeros(emb.shape[0]),
        )
        return out, emb

    @jax.jit
    def run(emb, key):
        root = mctx.RootFnOutput(
            prior_logits=jnp.zeros((batch, k)), value=jnp.zeros(batch), embedding=emb
        )
        out = mctx.muzero_policy(
            params=None, rng_key=key, root=root, recurrent_fn=recurrent_fn, num_simulations=iters
        )
        return out.search_tree.node_visits[:, 0]

    args = (jnp.ones((batch, 2)), jax.random.key(0))
    wall, first = _time(run, *args, repeats=repeats)
    return dict(
        method="mctx",
        batch=batch,
        iterations=iters,
        num_children=k,
        wall_ms=wall * 1e3,
        compile_s=first - wall,
        sims_per_s=batch * iters / wall,
        expansions_per_s=batch * iters / wall,
        us_per_expansion=wall * 1e6 / iters,
        us_per_sim=wall * 1e6 / iters,
    )


def bench_oracle(batch: int, repeats: int, budgets=None) -> dict:
    """One MCTS plan per problem for ``batch`` push-T problems on the true sim (``budgets``:
    an :class:`~wpjax.planning.oracle_settings.OracleBudgets`, default the committed
    oracle evaluation's)."""
    from wpjax.planning import plan
    from wpjax.planning.oracle import planning_problem
    from wpjax.planning.oracle_settings import DEFAULT_BUDGETS, oracle_configs
    from wpjax.sim import make_scene

    b = DEFAULT_BUDGETS if budgets is None else budgets
    scene = make_scene("push_t")
    mcts, _, oracle = oracle_configs(b, float(scene.action_limit))
    starts = jax.jit(jax.vmap(scene.reset))(jax.random.split(jax.random.PRNGKey(0), batch))
    keys = jax.random.split(jax.random.PRNGKey(1), batch)

    @jax.jit
    def run(starts, keys):
        plans = jax.vmap(lambda s, k: plan(planning_problem(scene, s, oracle), mcts, k))(
            starts, keys
        )
        return plans.length, jnp.sum(plans.rewards, -1)

    wall, first = _time(run, starts, keys, repeats=repeats)
    length, ret = jax.device_get(run(starts, keys))
    # sequential sim steps of one plan: every iteration samples one chunk per child and rolls
    # out M_sim rollouts of H_sim chunks (fast variant: all children at once)
    steps_per_iter = b.chunk_steps * (1 + b.sim_horizon)
    sim_steps = mcts.max_iterations * batch * mcts.num_children * (
        b.chunk_steps + b.sim_rollouts * b.sim_horizon * b.chunk_steps
    )
    return dict(
        method="oracle-plan",
        batch=batch,
        iterations=mcts.max_iterations,
        num_children=mcts.num_children,
        wall_ms=wall * 1e3,
        compile_s=first - wall,
        s_per_plan=wall / batch,
        sequential_sim_steps=mcts.max_iterations * steps_per_iter,
        ms_per_sequential_step=wall * 1e3 / (mcts.max_iterations * steps_per_iter),
        sim_steps_per_s=sim_steps / wall,
        plan_length_mean=float(np.mean(length)),
        plan_return_mean=float(np.mean(ret)),
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--batch", type=int, nargs="+", default=[1, 8, 64, 256, 1024])
    parser.add_argument("--iterations", type=int, default=64)
    parser.add_argument("--children", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--no-mctx", action="store_true", help="skip the mctx rows")
    parser.add_argument("--oracle-batch", type=int, nargs="*", default=[],
                        help="batches of the push-T oracle plan rows (GPU: 1 20 100)")
    parser.add_argument("--oracle-repeats", type=int, default=2,
                        help="timed plans per oracle batch (each takes seconds)")  # fmt: skip
    parser.add_argument("--out", default="eval/results/bench_planner.json")
    args = parser.parse_args(argv)
    device = jax.devices()[0]
    print(f"device: {device.platform} {device.device_kind}  jax {jax.__version__}", flush=True)
    header = (
        f"{'method':<11}{'batch':>6}{'iters':>6}{'wall_ms':>10}{'sims/s':>12}"
        f"{'exp/s':>12}{'us/exp':>10}{'us/sim':>10}{'compile_s':>10}"
    )
    print(header, flush=True)
    rows = []
    for b in args.batch:
        runs = [
            functools.partial(bench_wpjax, b, args.iterations, args.children, False, args.repeats),
            functools.partial(bench_wpjax, b, args.iterations, args.children, True, args.repeats),
        ]
        if not args.no_mctx:
            runs.append(
                functools.partial(bench_mctx, b, args.iterations, args.children, args.repeats)
            )
        for run in runs:
            r = run()
            rows.append(r)
            print(
                f"{r['method']:<11}{r['batch']:>6}{r['iterations']:>6}{r['wall_ms']:>10.2f}"
                f"{r['sims_per_s']:>12.3g}{r['expansions_per_s']:>12.3g}"
                f"{r['us_per_expansion']:>10.1f}{r['us_per_sim']:>10.1f}{r['compile_s']:>10.2f}",
                flush=True,
            )
    for b in args.oracle_batch:
        # the rows so far are on disk before each oracle batch (each takes minutes)
        write_results(args.out, rows, extra={"complete": False}, echo=False)
        r = bench_oracle(b, args.oracle_repeats)
        rows.append(r)
        print(f"oracle-plan batch {b}: {r['wall_ms'] / 1e3:.2f} s per batched plan "
              f"({r['s_per_plan']:.3f} s per problem), {r['ms_per_sequential_step']:.2f} ms per "
              f"sequential sim step, {r['sim_steps_per_s']:.3g} sim steps/s, compile "
              f"{r['compile_s']:.1f} s", flush=True)  # fmt: skip
    write_results(args.out, rows, extra={"complete": True})


if __name__ == "__main__":
    main()
