"""Simulator throughput: rendered control steps per second, per scene and batch size.

One control step = the pusher command, ``substeps`` MJX physics steps and one JAX render of
every camera. Each measurement runs ``--steps`` control steps of a batch of scenes inside one
jitted ``lax.scan`` (after a compile-and-warm-up call) and takes the best of ``--repeats``.
Also reports physics alone and rendering alone.

    python eval/bench_sim.py --out eval/results/bench_sim_gpu.json            # on a GPU
    python eval/bench_sim.py --batches 1,64 --out eval/results/bench_sim_cpu.json  # on a CPU
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp

import wpjax  # noqa: F401  (XLA flags before JAX starts)
from wpjax.results import write_results
from wpjax.sim import make_scene


def make_runner(scene, steps: int, what: str):
    def one(state, key):
        a = jax.random.uniform(key, (2,), minval=-1.0, maxval=1.0) * scene.action_limit
        if what in ("step+render", "step"):
            state = scene.step(state, a)
        frame = scene.render(state) if what in ("step+render", "render") else None
        checksum = jnp.sum(state.qpos) if frame is None else jnp.sum(frame, dtype=jnp.int32)
        return state, checksum

    def body(states, keys):
        return jax.vmap(one)(states, keys)

    @jax.jit
    def run(states, key):
        keys = jax.random.split(key, steps * states.qpos.shape[0]).reshape(
            steps, states.qpos.shape[0], -1)
        states, sums = jax.lax.scan(body, states, keys)
        return states, sums.sum()

    return run


def measure(scene, batch: int, steps: int, repeats: int, what: str) -> dict:
    states = jax.jit(jax.vmap(scene.reset))(jax.random.split(jax.random.PRNGKey(0), batch))
    run = make_runner(scene, steps, what)
    t = time.perf_counter()
    jax.block_until_ready(run(states, jax.random.PRNGKey(1)))
    compile_s = time.perf_counter() - t
    best = float("inf")
    for r in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(run(states, jax.random.PRNGKey(2 + r)))
        best = min(best, time.perf_counter() - t)
    n = batch * steps
    return {
        "scene": scene.name, "what": what, "batch": batch,
        "resolution": scene.config.resolution, "views": len(scene.cameras),
        "substeps": scene.config.substeps, "control_steps": n,
        "steps_per_s": n / best, "substeps_per_s": n * scene.config.substeps / best,
        "play_hours_per_s": n * scene.dt / 3600.0 / best,
        "wall_s": best, "compile_s": compile_s,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenes", default="push_t,push_cubes,push_chain")
    p.add_argument("--batches", default="1,256,1024,4096,16384")
    p.add_argument("--steps", type=int, default=50, help="control steps per timed call")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--resolution", type=int, default=64)
    p.add_argument("--what", default="step+render,step,render")
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    rows = []
    for name in args.scenes.split(","):
        scene = make_scene(name, resolution=args.resolution)
        for what in args.what.split(","):
            for b in (int(x) for x in args.batches.split(",")):
                r = measure(scene, b, args.steps, args.repeats, what)
                print(f"{name:11s} {what:12s} batch {b:6d}: {r['steps_per_s']:12.0f} steps/s",
                      flush=True)
                rows.append(r)
    write_results(args.out, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
