r"""Latent-distance reward monotonicity (issue 6): does the distance to the goal's embedding fall
steadily as a pushed object approaches its goal pose? ::

    python eval/latent_reward.py --encoder runs/encoder_push_t/params \
        --out eval/results/latent_reward_push_t.json

Sequences: ``--sequences`` random starts (``scene.reset``); in each the objects' poses are
interpolated linearly from the start to the scene's goal (``scene.goal``; yaw along the shorter
way, modulo each body's symmetry period) in ``--steps`` steps, and every step is rendered by the
scene. Pusher ``away``: out of view in every frame and in the goal image; ``fixed``: at one
random spot for the whole sequence and at another in the goal image (a goal photographed with
the pusher elsewhere). The goal image is the goal poses rendered the same way.

Per sequence, the reward of :mod:`wpjax.rewards.latent` (α = 1, no action term, so
``d = −r``) is computed for every frame, with masks ``none``; ``renderer`` (frames and goal
pre-masked with the renderer's object masks, ``scene.masks``); ``colour`` (the reward's own
colour-key segmenter, as used on generated frames). Statistics over sequences:
``spearman_pose`` = Spearman rank correlation between ``d`` and the true pose distance to the
goal (:func:`wpjax.rewards.encoders.state_distance`, 5 cm / 0.5 rad units, pusher excluded),
``spearman_step`` = between ``d`` and the steps left (the same ranks here, since poses move
linearly), median / min / mean; ``spearman_pooled`` = one correlation over all frames of all
sequences (are distances comparable across starts?); ``monotone_frac`` = fraction of steps at
which ``d`` decreases; ``d_end_over_start`` = ``d`` at the goal pose over ``d`` at the start
(0 when the image reaches the goal image exactly). Encoders: the trained one (``--encoder``)
and, unless ``--no-baselines``, raw pixels at 16×16 and the same network untrained.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import wpjax  # noqa: F401  (sets XLA flags before JAX starts)
from wpjax import config as config_lib
from wpjax.checkpoint import CheckpointError, portable_path, read_params_config
from wpjax.results import write_results
from wpjax.rewards.encoders import (
    EncoderConfig,
    ObjectiveConfig,
    conv_encoder,
    load_encoder,
    pixel_encoder,
    state_distance,
    yaw_periods,
)
from wpjax.rewards.latent import (
    LatentRewardConfig,
    latent_reward,
    mask_frames,
    scene_segmenter,
    spearman,
)
from wpjax.sim import make_scene

DEFAULT_OUT = Path(__file__).parent / "results" / "latent_reward_push_t.json"
AWAY = (1.0, 1.0)  # a pusher position far out of view


def make_sequences(scene, key, n_seq: int, n_steps: int, pusher: str):
    """Interpolated sequences (module docstring).

    Returns:
        ``frames`` uint8 ``[S, K, H, W, C]``, ``masks`` ``[S, K, n_objects, H, W]``, ``goal``
        uint8 ``[S, H, W, C]``, ``goal_masks`` ``[S, n_objects, H, W]``, ``true`` pose distance
        to the goal ``[S, K]``.
    """
    return jax.jit(lambda k: _sequences(scene, k, n_seq, n_steps, pusher))(key)


def _sequences(scene, key, n_seq: int, n_steps: int, pusher: str):
    k_start, k_goal = jax.random.split(key)
    starts = jax.vmap(scene.reset)(jax.random.split(k_start, n_seq))
    poses0 = jax.vmap(scene.poses)(starts)  # [S, n, 3]
    goal = jnp.asarray(scene.goal, jnp.float32)  # [n, 3]
    periods = jnp.asarray(yaw_periods(scene.name, scene.n_bodies), jnp.float32)
    delta = goal - poses0
    delta = delta.at[..., 2].set((delta[..., 2] + 0.5 * periods) % periods - 0.5 * periods)
    lam = jnp.linspace(0.0, 1.0, n_steps)
    poses = poses0[:, None] + lam[None, :, None, None] * delta[:, None]  # [S, K, n, 3]
    if pusher == "away":
        p_seq = jnp.broadcast_to(jnp.asarray(AWAY), (n_seq, 2))
        p_goal = p_seq
    else:
        p_seq = jax.vmap(scene.pusher)(starts)
        others = jax.vmap(scene.reset)(jax.random.split(k_goal, n_seq))
        p_goal = jax.vmap(scene.pusher)(others)

    def look(body_poses, p):
        state = scene.state_from_poses(body_poses, p)
        return scene.render(state), scene.masks(state)

    frames, masks = jax.vmap(lambda ps, p: jax.vmap(lambda q: look(q, p))(ps))(poses, p_seq)
    goal_img, goal_masks = jax.vmap(lambda p: look(goal, p))(p_goal)
    true = state_distance(poses, goal, periods, ObjectiveConfig())  # [S, K]
    return frames, masks, goal_img, goal_masks, true


def sequence_stats(d: np.ndarray, true: np.ndarray) -> dict[str, float]:
    """Statistics of distances ``d`` ``[S, K]`` against the true distances ``[S, K]``."""
    steps_left = np.arange(d.shape[1])[::-1]
    pose = np.array([spearman(a, b) for a, b in zip(d, true, strict=True)])
    step = np.array([spearman(a, steps_left) for a in d])
    mono = np.mean(np.diff(d, axis=1) < 0, axis=1)
    return {
        "spearman_pose_median": float(np.median(pose)),
        "spearman_pose_min": float(np.min(pose)),
        "spearman_pose_mean": float(np.mean(pose)),
        "spearman_step_median": float(np.median(step)),
        "spearman_pooled": spearman(d, true),
        "monotone_frac_median": float(np.median(mono)),
        "d_end_over_start_median": float(np.median(d[:, -1] / np.maximum(d[:, 0], 1e-12))),
    }


def distances(encode, params, seq, distance: str, mask: str, segmenter) -> np.ndarray:
    """``d`` ``[S, K]`` of every frame to its sequence's goal image."""
    frames, masks, goal, goal_masks, _ = seq
    cfg = LatentRewardConfig(alpha=1.0, distance=distance, masked=mask == "colour")
    reward = latent_reward(encode, cfg, segmenter if mask == "colour" else None)
    if mask == "renderer":
        frames = jax.vmap(mask_frames)(frames, masks)
        goal = mask_frames(goal, goal_masks)
    actions = jnp.zeros((frames.shape[1], 2))
    r = jax.jit(jax.vmap(reward, in_axes=(None, 0, None, 0)))(params, frames, actions, goal)
    return -np.asarray(r)


def parse_args(argv):
    p = argparse.ArgumentParser(prog="python eval/latent_reward.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--encoder", type=Path, default=Path("runs/encoder_push_t/params"),
                   help="encoder params (the params/ directory of a train/encoder.py run)")
    p.add_argument("--scene", help="scene (default: the encoder's)")
    p.add_argument("--sequences", type=int, default=32)
    p.add_argument("--steps", type=int, default=32, help="frames per sequence")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-baselines", action="store_true", help="trained encoder only")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = p.parse_args(argv)
    if args.sequences < 1 or args.steps < 3:
        p.error("--sequences must be >= 1 and --steps >= 3")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    info = read_params_config(args.encoder)
    encode, params = load_encoder(args.encoder)
    model = config_lib.from_dict(EncoderConfig, info["model"])
    scene_name = args.scene or info.get("scene")
    if not scene_name or scene_name == "unknown":
        raise config_lib.ConfigError(f"{args.encoder}: the encoder names no scene; pass --scene")
    scene = make_scene(scene_name, resolution=model.resolution,
                       n_views=model.in_channels // 3)
    segmenter = scene_segmenter(scene.object_names)
    encoders = [("trained", encode, params)]
    if not args.no_baselines:
        encoders.append(("pixels16", *pixel_encoder(16)))
        encoders.append(("untrained", *conv_encoder(model, jax.random.key(args.seed + 1))))
    rows = []
    key = jax.random.key(args.seed)
    for pusher in ("away", "fixed"):
        seq = make_sequences(scene, key, args.sequences, args.steps, pusher)
        true = np.asarray(seq[-1])
        for name, enc, par in encoders:
            for distance in ("l2", "cosine"):
                for mask in ("none", "renderer", "colour"):
                    d = distances(enc, par, seq, distance, mask, segmenter)
                    rows.append({"scene": scene_name, "encoder": name, "distance": distance,
                                 "mask": mask, "pusher": pusher, "sequences": args.sequences,
                                 "steps": args.steps, **sequence_stats(d, true)})
    extra = {"encoder": portable_path(args.encoder), "encoder_info": info,
             "resolution": model.resolution, "seed": args.seed}
    write_results(args.out, rows, extra=extra)
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except (config_lib.ConfigError, CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
