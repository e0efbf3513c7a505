"""Pose-tracker accuracy (issue 6): held-out fresh random poses, and optionally dataset frames::

    python eval/tracker.py --params checkpoints/tracker_push_t --data data/push_t_play_4h_seed0
    python eval/tracker.py --run runs/tracker_push_t --n 1024 --out runs/tracker_eval.json

Synthetic rows (``source = "random_poses"``): ``--n`` frames of fresh random valid poses drawn
exactly like the training data (:mod:`wpjax.rewards.tracker_data`, the data settings saved in
the checkpoint) from key stream 2 (training uses 0, the run's held-out set 1) with seeds from
``numpy.random.default_rng(--seed)``, so they are never trained on and the same for every
tracker. ``subset = "all"`` and ``"contact"`` (frames whose pusher is within 5 mm of the T,
where it occludes it most).

Dataset rows (``--data``, ``source = "dataset:<name>"``): ``--n`` frames drawn without
replacement by ``default_rng(--seed)`` from a dataset directory with ``poses`` (play data, or
world-model frames stored with the true poses), compared with the recorded poses.

Each row: per object, median and 90th percentile of the position error (cm) and of the yaw error
(rad, modulo the object's symmetry period). For push-T the image-moment pose of the colour-keyed
T (:func:`wpjax.segment.t_pose_from_frame`, no learning) is measured on the same frames as a
reference (``method = "image_moments"``); a frame with no T pixels counts as an infinite error
(a non-finite statistic is written as null). ``meets_target``: the issue's bar at 64×64 on
push-T, median position error <= 0.5 cm and median yaw error <= 0.05 rad (tracker rows only).
``frames_per_s``: tracker inference rate at batch ``--batch`` on this device.

World-model rows (``--world-model DIR``, with ``--data``; ``source = "world_model:step<k>"`` for
each ``k`` of ``--wm-steps``): ``--wm-windows`` windows of the first ``--data`` dataset, drawn by
:func:`wpjax.data.choose_window_starts` (``--seed``) from the world model's held-out episodes
when its checkpoint records the split (``provenance.split_seed`` / ``held_out_fraction``, which
assumes ``--data`` is the dataset it was trained on, e.g. regenerated with the recorded data
seed) and from every episode otherwise. Each window's first ``h`` true frames start the model,
which rolls out with the recorded actions (:func:`wpjax.world_model.recorded_rollout`, key
``--seed``); the ``k``-th generated frame is tracked. ``reference = "true_pose"``: against the
recorded pose of the frame it stands for (at step 1 the world model is nearly exact, so this is
the tracker's accuracy on generated frames; later steps add the model's own drift, so no target
applies); ``reference = "image_moments"`` (``subset = "t_visible"``, frames whose colour-keyed T
is found): the tracker against the image-moment pose of the same generated frame, i.e. whether it
reads what the model drew.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import wpjax  # noqa: F401  (sets XLA flags before JAX starts)
from wpjax import config as config_lib
from wpjax.checkpoint import portable_path, read_params_config
from wpjax.data import load_dataset, train_test_split_episodes
from wpjax.results import write_results
from wpjax.rewards.tracker import error_stats, load_tracker, pose_errors
from wpjax.rewards.tracker_data import (
    EVAL_STREAM,
    TrackerDataConfig,
    pusher_clearance,
    synthetic_batch,
    tracker_scene,
)
from wpjax.segment import t_pose_from_frame
from wpjax.world_model import load as load_world_model
from wpjax.world_model import recorded_rollout

ROOT = Path(__file__).resolve().parent.parent
TARGET = {"pos_err_cm_median": 0.5, "yaw_err_rad_median": 0.05}  # push-T at 64×64
CONTACT_GAP_M = 0.005


def in_batches(fn, arrays: dict, batch: int) -> dict:
    """``fn`` on consecutive slices of ``batch`` (last one padded), results concatenated."""
    n = len(next(iter(arrays.values())))
    outs = []
    for i in range(0, n, batch):
        part = {k: np.asarray(v[i:i + batch]) for k, v in arrays.items()}
        m = len(next(iter(part.values())))
        if m < batch:
            part = {k: np.concatenate([v, np.repeat(v[-1:], batch - m, 0)]) for k, v in
                    part.items()}
        outs.append({k: np.asarray(v)[:m] for k, v in fn(part).items()})
    return {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}


def inference_rate(tracker, params, frames: np.ndarray, batch: int, repeats: int = 5) -> float:
    """Frames per second of ``jit(tracker.poses)`` at ``batch`` (after a warm-up call)."""
    frames = jnp.asarray(np.resize(frames, (batch, *frames.shape[1:])))
    fn = jax.jit(tracker.poses)
    jax.block_until_ready(fn(params, frames))
    t0 = time.perf_counter()
    for _ in range(repeats):
        jax.block_until_ready(fn(params, frames))
    return repeats * batch / (time.perf_counter() - t0)


def world_model_rows(args, rows_for, tracker, scene) -> tuple[list[dict], dict]:
    """The ``world_model:step<k>`` rows (module docstring) and what was rolled out."""
    sys.path.insert(0, str(ROOT / "eval"))
    from world_model_fidelity import recorded_windows  # the fidelity eval's windows

    wm, wm_params = load_world_model(args.world_model)
    ds = load_dataset(args.data[0], verify=False)
    if tuple(ds["frames"].shape[1:]) != tracker.image_shape:
        raise SystemExit(f"{args.data[0]}: frames are {ds['frames'].shape[1:]}, the tracker "
                         f"reads {tracker.image_shape}")
    prov = read_params_config(args.world_model).get("provenance", {})
    if "split_seed" in prov and "held_out_fraction" in prov:
        episodes = train_test_split_episodes(ds.num_episodes, prov["held_out_fraction"],
                                             prov["split_seed"])[1]
        which = "held_out"
    else:
        episodes, which = None, "all"
    h, steps = wm.history, max(args.wm_steps)
    starts, frames, actions = recorded_windows(ds, args.data[0], h, steps, args.wm_windows,
                                               args.seed, episodes)  # fmt: skip
    gen = np.asarray(recorded_rollout(wm, wm_params, frames, actions, jax.random.key(args.seed)))
    moments = jax.jit(jax.vmap(lambda f: t_pose_from_frame(scene, f)[:3]))
    rows = []
    for k in sorted(set(args.wm_steps)):
        g = gen[:, k - 1]  # stands for dataset step s + h + k - 1
        true = np.asarray(ds["poses"][starts + h + k - 1])
        tag = {"wm_step": k, "episodes": which}
        rows += rows_for(f"world_model:step{k}", g, true, {"all": np.ones(len(g), bool)},
                         {**tag, "reference": "true_pose"}, target=k == 1)
        if tracker.config.scene == "push_t":
            m = np.asarray(moments(jnp.asarray(g)))[:, None, :]  # [N, 1, 3]
            seen = np.isfinite(m).all(axis=(1, 2))
            m = np.where(seen[:, None, None], m, true)  # unseen frames are left out below
            rows += rows_for(f"world_model:step{k}", g, m, {"t_visible": seen},
                             {**tag, "reference": "image_moments"}, moments=False, target=False)
    info = {"params": portable_path(args.world_model), "windows": len(starts), "episodes": which,
            "steps": sorted(set(args.wm_steps)), "data": portable_path(args.data[0])}
    return rows, info


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python eval/tracker.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    src = p.add_mutually_exclusive_group()
    src.add_argument("--params", help="inference checkpoint (default checkpoints/tracker_push_t)")
    src.add_argument("--run", help="run directory of train/tracker.py (uses RUN/params)")
    p.add_argument("--data", action="append", default=[],
                   help="dataset directory with poses (repeatable)")
    p.add_argument("--n", type=int, default=4096, help="frames per source")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--world-model", help="world-model checkpoint: also track its generated "
                   "frames (needs --data)")
    p.add_argument("--wm-steps", type=int, nargs="+", default=[1, 16],
                   help="generated steps to track")
    p.add_argument("--wm-windows", type=int, default=256, help="windows rolled out")
    p.add_argument("--out", help="results JSON (default eval/results/tracker_<scene>.json)")
    args = p.parse_args(argv)
    if args.world_model and not args.data:
        p.error("--world-model needs --data (the play dataset its windows come from)")
    if min(args.wm_steps) < 1:
        p.error(f"--wm-steps must be >= 1, got {args.wm_steps}")

    params_dir = Path(args.run) / "params" if args.run else Path(
        args.params or ROOT / "checkpoints" / "tracker_push_t")
    tracker, params = load_tracker(params_dir)
    info = read_params_config(params_dir)
    data_cfg = config_lib.from_dict(TrackerDataConfig, info.get("data", {}))
    c = tracker.config
    scene = tracker_scene(c.scene, c.resolution, c.n_views)
    names = scene.object_names
    base = {"scene": c.scene, "resolution": c.resolution}

    @jax.jit
    def track(batch):
        pos, yaw = pose_errors(tracker.poses(params, batch["frames"]), batch["poses"],
                               tracker.periods)
        out = {"pos": pos, "yaw": yaw}
        if c.scene == "push_t":
            m = jax.vmap(lambda f: t_pose_from_frame(scene, f))(batch["frames"])[:, None, :3]
            mp, my = pose_errors(m, batch["poses"], tracker.periods)
            out |= {"m_pos": jnp.where(jnp.isfinite(mp), mp, jnp.inf),
                    "m_yaw": jnp.where(jnp.isfinite(my), my, jnp.inf)}
        return out

    def rows_for(source: str, frames, poses, subsets: dict[str, np.ndarray],
                 extra: dict | None = None, moments: bool = True,
                 target: bool = True) -> list[dict]:
        res = in_batches(track, {"frames": frames, "poses": poses}, args.batch)
        rows = []
        for subset, sel in subsets.items():
            for o, name in enumerate(names):
                for method, (kp, ky) in (("cnn_tracker", ("pos", "yaw")),
                                         ("image_moments", ("m_pos", "m_yaw"))):
                    if kp not in res or (method == "image_moments" and not moments):
                        continue
                    row = {**base, "source": source, **(extra or {}), "subset": subset,
                           "object": name, "method": method, "frames": int(sel.sum()),
                           **error_stats(res[kp][sel, o], res[ky][sel, o])}
                    if method == "cnn_tracker":
                        if target and c.scene == "push_t" and c.resolution == 64:
                            row["meets_target"] = all(
                                row[k] is not None and row[k] <= v for k, v in TARGET.items())
                        row["frames_per_s"] = rate
                    rows.append(row)
        return rows

    # Fresh random poses (the training distribution, a stream never trained on).
    seeds = np.random.default_rng(args.seed).integers(0, 2**32, args.n, dtype=np.uint32)
    gen = jax.jit(lambda s: synthetic_batch(tracker, data_cfg, s, EVAL_STREAM))
    synth = in_batches(lambda b: gen(b["seed"]), {"seed": seeds}, args.batch)
    rate = inference_rate(tracker, params, synth["frames"][:args.batch], args.batch)
    gap = np.asarray(jax.vmap(lambda q, u: pusher_clearance(scene, q, u))(
        jnp.asarray(synth["poses"]), jnp.asarray(synth["pusher"])))
    rows = rows_for("random_poses", synth["frames"], synth["poses"],
                    {"all": np.ones(args.n, bool), "contact": gap < CONTACT_GAP_M})

    for d in args.data:
        ds = load_dataset(d, verify=False)
        if "poses" not in ds:
            raise SystemExit(f"{d}: dataset has no 'poses' field to compare with")
        if tuple(ds["frames"].shape[1:]) != tracker.image_shape:
            raise SystemExit(f"{d}: frames are {ds['frames'].shape[1:]}, the tracker reads "
                             f"{tracker.image_shape}")
        n_all = ds["frames"].shape[0]
        idx = np.sort(np.random.default_rng(args.seed).choice(n_all, min(args.n, n_all),
                                                              replace=False))
        frames, poses = np.asarray(ds["frames"][idx]), np.asarray(ds["poses"][idx])
        rows += rows_for(f"dataset:{Path(d).name}", frames, poses, {"all": np.ones(len(idx),
                                                                                   bool)})

    extra = {"params": portable_path(params_dir), "step": info.get("step")}
    if args.world_model:
        wm_rows, wm_info = world_model_rows(args, rows_for, tracker, scene)
        rows += wm_rows
        extra["world_model"] = wm_info
    out = Path(args.out) if args.out else ROOT / "eval" / "results" / f"tracker_{c.scene}.json"
    write_results(out, rows, extra=extra)
    return 0


if __name__ == "__main__":
    sys.exit(main())
