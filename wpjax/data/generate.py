"""Generate a play dataset: the play policy drives a scene, frames are rendered, all is stored.

Command line (one documented command; ``--help`` lists every option)::

    python -m wpjax.data.generate --scene push_t --hours 4 --resolution 64 --seed 0 \
        --out data/push_t_play

``--envs`` play episodes run in parallel (one batched, jitted ``lax.scan`` per chunk of
steps); each is one long episode with no resets, together lasting ``--hours`` of simulated
time. Step ``t`` of an episode stores the frame rendered *before* action ``t`` and the state
``(qpos, qvel)`` it was rendered from, so ``scene.step(state_t, action_t)`` reproduces state
``t + 1`` and its frame. Randomness depends only on ``--seed`` (not on ``--chunk``).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from wpjax.data.writer import DatasetWriter
from wpjax.sim import make_scene
from wpjax.sim.play import PlayConfig, init_play_state, play_step
from wpjax.sim.scene import Scene


def make_play_chunk(scene: Scene, play_cfg: PlayConfig, chunk: int):
    """A jitted function running ``chunk`` play steps for a batch of episodes.

    Returns ``f(sim, ps, step_keys [chunk, B, 2]) -> ((sim, ps), records)`` where records hold
    ``frames [chunk, B, H, W, C]``, ``actions [chunk, B, 2]``, ``qpos``, ``qvel``,
    ``poses [chunk, B, n_bodies, 3]`` and ``contact [chunk, B, n_objects]``.
    """

    def one(sim, ps, key):
        frame = scene.render(sim)
        action, ps2 = play_step(scene, play_cfg, ps, sim, key)
        rec = dict(frames=frame, actions=action, qpos=sim.qpos, qvel=sim.qvel,
                   poses=scene.poses(sim), contact=scene.contacts(sim))
        return scene.step(sim, action), ps2, rec

    batched = jax.vmap(one)

    def body(carry, keys):
        sim, ps = carry
        sim, ps, rec = batched(sim, ps, keys)
        return (sim, ps), rec

    @jax.jit
    def run(sim, ps, keys):
        return jax.lax.scan(body, (sim, ps), keys)

    return run


def step_keys(seed: int, t0: int, n: int, n_envs: int):
    """Per-step, per-episode keys ``[n, n_envs, 2]`` for global steps ``t0 .. t0 + n - 1``."""
    base = jax.random.fold_in(jax.random.PRNGKey(seed), 1)
    ts = jnp.arange(t0, t0 + n)
    return jax.vmap(lambda t: jax.random.split(jax.random.fold_in(base, t), n_envs))(ts)


def generate_play(scene_name: str, out: str | Path, hours: float = 4.0, seed: int = 0,
                  envs: int = 64, chunk: int = 250, overwrite: bool = False,
                  scene_overrides: dict | None = None, play_config: PlayConfig | None = None,
                  progress: bool = True) -> Path:
    """Write a play dataset to ``out`` (atomically) and return its path.

    Args:
        scene_name: ``push_t``, ``push_cubes`` or ``push_chain``.
        out: dataset directory to create.
        hours: total simulated time over all episodes.
        seed: the only source of randomness.
        envs: episodes simulated in parallel (each ``hours / envs`` long).
        chunk: steps per jitted call (memory vs. call overhead).
        overwrite: replace an existing dataset at ``out``.
        scene_overrides: ``SceneConfig`` fields (e.g. ``resolution``).
        play_config: play-policy settings.
        progress: show a progress bar.
    """
    if hours <= 0 or envs <= 0 or chunk <= 0:
        raise ValueError(f"hours, envs and chunk must be positive (got {hours}, {envs}, {chunk})")
    scene = make_scene(scene_name, **(scene_overrides or {}))
    play_cfg = play_config or PlayConfig()
    steps = max(1, math.ceil(hours * 3600.0 / scene.dt / envs - 1e-6))
    chunk = min(chunk, steps)
    fields = {
        "frames": (scene.image_shape, np.uint8),
        "actions": ((2,), np.float32),
        "qpos": ((scene.nq,), np.float32),
        "qvel": ((scene.nv,), np.float32),
        "poses": ((scene.n_bodies, 3), np.float32),
        "contact": ((scene.n_objects,), np.bool_),
    }
    metadata = {
        "kind": "play",
        "scene": scene_name,
        "scene_config": dataclasses.asdict(scene.config),
        "play_config": dataclasses.asdict(play_cfg),
        "object_names": list(scene.object_names),
        "dt": scene.dt,
        "action_limit": scene.action_limit,
        "resolution": scene.config.resolution,
        "n_views": len(scene.cameras),
        "seed": seed,
        "hours": hours,
        "envs": envs,
        "frame_convention": "frame t is rendered from (qpos_t, qvel_t), before action t",
        "generator": "wpjax.data.generate",
        "jax_version": jax.__version__,
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    }
    run = make_play_chunk(scene, play_cfg, chunk)
    sim = jax.vmap(scene.reset)(jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), 0),
                                                 envs))
    ps = jax.vmap(lambda _: init_play_state(scene))(jnp.arange(envs))
    bar = tqdm(total=steps * envs, unit="step", desc=f"play {scene_name}", disable=not progress,
               unit_scale=True, file=sys.stderr)
    with DatasetWriter(out, fields, [steps] * envs, metadata, overwrite=overwrite) as writer:
        t0 = 0
        while t0 < steps:
            n = min(chunk, steps - t0)
            keys = step_keys(seed, t0, chunk, envs)
            (sim2, ps2), rec = run(sim, ps, keys)
            rec = jax.device_get(rec)
            if n < chunk:  # the last chunk is run at full size (one compile) and truncated
                rec = {k: v[:n] for k, v in rec.items()}
            else:
                sim, ps = sim2, ps2
            for e in range(envs):
                writer.write(e, t0, **{k: v[:, e] for k, v in rec.items()})
            t0 += n
            bar.update(n * envs)
        bar.close()
    return Path(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m wpjax.data.generate", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scene", default="push_t", choices=["push_t", "push_cubes", "push_chain"])
    p.add_argument("--hours", type=float, default=4.0, help="simulated hours in total")
    p.add_argument("--resolution", type=int, default=64, help="image size in pixels")
    p.add_argument("--views", type=int, default=1, choices=[1, 2], help="cameras")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--envs", type=int, default=64, help="parallel episodes")
    p.add_argument("--chunk", type=int, default=250, help="steps per jitted call")
    p.add_argument("--out", required=True, help="dataset directory to create")
    p.add_argument("--overwrite", action="store_true")
    args = p.parse_args(argv)
    t = time.time()
    path = generate_play(args.scene, args.out, args.hours, args.seed, args.envs, args.chunk,
                         args.overwrite, {"resolution": args.resolution, "n_views": args.views})
    print(f"wrote {path} in {time.time() - t:.1f}s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
