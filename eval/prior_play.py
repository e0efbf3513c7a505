"""Does the action prior model play? Execute its chunks in the simulator and compare with play.

    python eval/prior_play.py --run runs/prior_push_t --out eval/results/prior_push_t.json
    python eval/prior_play.py --run runs/prior_cpu --starts 32 --chunks 4 --out runs/p.json

``--run`` is a run directory of ``train/prior.py`` (``params/`` and ``split.json``); only its
held-out episodes are used. Trailing ``key=value`` overrides change the prior's sampler
(``edm.num_steps=10``, …) without retraining. ``--starts`` windows lying inside one held-out
episode are drawn without replacement by ``numpy.random.default_rng(--seed)``; each gives a
start step ``t`` (the last of the prior's ``context`` frames).

Closed loop in the simulator: the scene (rebuilt from the dataset's ``scene_config``) is
restored with ``scene.set_state`` to the recorded ``(qpos, qvel)`` of the context steps, whose
frames are rendered (and checked against the recorded ones); then ``--chunks`` times: sample
one chunk from the prior on the current history, execute its ``T_chunk`` actions with
``scene.step``, rendering every new frame into the history. Per executed step: contact (the
pusher touching an object, before the action, as the dataset records it), the commanded speed
``|a|`` (m/s), and whether the T moved more than 1 mm. The same statistics over the recorded
continuation of the same starts are the reference (``data_same_starts``; also over every
held-out step, ``data_held_out_all``). ``ratio`` rows: prior / data for contact rate, mean and
p90 speed, with ``within_20pct``; the run meets the issue's target if all three are within
20%. ``speed_w1_m_per_s``: the Wasserstein-1 distance between the two speed distributions.

Multimodality: from each of the first ``--modality-states`` starts the prior samples
``--samples`` chunks; a chunk's displacement is ``sum(a)·dt`` (where the pusher is sent). Per
state: ``endpoint_spread_cm`` = RMS distance of the displacements from their mean,
``direction_spread`` = 1 − |mean unit direction| over displacements longer than 1 cm (0: one
direction, 1: uniform), ``direction_sectors`` = how many of 8 direction sectors hold at least
10% of them, and ``min_endpoint_err_cm``: distance from the recorded chunk's displacement to
the nearest sampled one. The data reference (``data_neighbours``): the recorded next chunks of
the ``--neighbours`` dataset steps from *other* episodes nearest to the state (pusher position,
T position, T yaw as a 5 cm lever, last action × dt; all in metres), summarised the same way.
``sample_chunks_per_s``: the prior's sampling rate on the modality batch (states × samples).
A figure ``figures/<stem>_paths.png`` beside the JSON shows sampled pusher paths (colour) and
the recorded one (black) on the last context frame of a few states.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from PIL import Image, ImageDraw

import wpjax  # noqa: F401  (sets XLA flags before JAX starts)
from wpjax import config as config_lib
from wpjax import prior as prior_lib
from wpjax.checkpoint import portable_path
from wpjax.data import choose_window_starts, load_dataset, valid_window_starts
from wpjax.diffusion import num_network_calls
from wpjax.results import format_table, write_results
from wpjax.runs import read_split
from wpjax.sim import make_scene
from wpjax.world_model import WorldModelState

DEFAULT_OUT = Path(__file__).parent / "results" / "prior_push_t.json"
TOLERANCE = 0.2  # the target: within 20% of the data
MOVE_M = 1e-3  # the T "moves" in a step if its centre travels more than this


def play_stats(actions: np.ndarray, contact: np.ndarray, poses: np.ndarray) -> dict:
    """Statistics of ``[N, S, ...]`` runs (N runs of S steps): contact, speed, T motion."""
    speed = np.linalg.norm(actions, axis=-1).ravel()
    moved = np.linalg.norm(np.diff(poses[:, :, 0, :2], axis=1), axis=-1) > MOVE_M
    return {
        "steps": int(speed.size),
        "contact_frac": float(contact.any(-1).mean()),
        "speed_mean_m_per_s": float(speed.mean()),
        "speed_p50_m_per_s": float(np.quantile(speed, 0.5)),
        "speed_p90_m_per_s": float(np.quantile(speed, 0.9)),
        "object_moving_frac": float(moved.mean()),
    }, speed


def wasserstein1(a: np.ndarray, b: np.ndarray) -> float:
    u = (np.arange(1000) + 0.5) / 1000
    return float(np.mean(np.abs(np.quantile(a, u) - np.quantile(b, u))))


def spread(disp: np.ndarray) -> dict:
    """Multimodality of displacements ``[M, K, 2]`` (m): per-state measures, averaged."""
    centred = disp - disp.mean(1, keepdims=True)
    rms = np.sqrt((centred**2).sum(-1).mean(1))  # [M]
    length = np.linalg.norm(disp, axis=-1)  # [M, K]
    moving = length > 0.01
    unit = disp / np.maximum(length, 1e-9)[..., None]
    count = moving.sum(1)
    resultant = np.linalg.norm((unit * moving[..., None]).sum(1), axis=-1) / np.maximum(count, 1)
    sector = (np.floor((np.arctan2(disp[..., 1], disp[..., 0]) + np.pi) / (np.pi / 4)) % 8)
    hist = np.stack([((sector == i) & moving).sum(1) for i in range(8)], -1)  # [M, 8]
    sectors = (hist >= 0.1 * np.maximum(count, 1)[:, None]).sum(1) * (count > 0)
    ok = count >= 2
    return {
        "endpoint_spread_cm": float(100 * rms.mean()),
        "direction_spread": float((1 - resultant[ok]).mean()) if ok.any() else None,
        "direction_sectors": float(sectors[ok].mean()) if ok.any() else None,
        "moving_frac": float(moving.mean()),
    }


def neighbour_chunks(ds, scene, t0s, episodes_of, chunk, k):
    """Displacements ``[M, k, 2]`` of the recorded next chunks of the ``k`` dataset steps from
    other episodes nearest to each step in ``t0s`` (and the median neighbour distance, m)."""
    poses, actions = (np.asarray(ds[f], np.float64) for f in ("poses", "actions"))
    pusher = np.asarray(jax.vmap(scene.pusher)(scene.set_state(None, np.asarray(ds["qpos"]))))
    prev = np.concatenate([np.zeros_like(actions[:1]), actions[:-1]])
    feat = np.concatenate([pusher, poses[:, 0, :2], 0.05 * np.cos(poses[:, 0, 2:3]),
                           0.05 * np.sin(poses[:, 0, 2:3]), scene.dt * prev], -1)  # fmt: skip
    cand = valid_window_starts(ds.episode_lengths, chunk + 1) + 1  # the previous action exists
    csum = np.concatenate([np.zeros((1, 2)), np.cumsum(actions, 0)])
    disp = (csum[cand + chunk] - csum[cand]) * scene.dt  # [C, 2]
    episode = episodes_of(cand)
    out, dists = [], []
    for t in t0s:
        d = np.linalg.norm(feat[cand] - feat[t], axis=-1)
        d[episode == episodes_of(np.array([t]))[0]] = np.inf
        nearest = np.argpartition(d, k)[:k]
        out.append(disp[nearest])
        dists.append(np.median(d[nearest]))
    return np.stack(out), float(np.median(dists))


def draw_paths(path: Path, frames, pusher, sampled, recorded, scene, size: int = 192):
    """Last context frame of each state with sampled (colour) and recorded (black) paths."""
    cam, res = scene.cameras[0], frames.shape[1]
    tiles = []
    for f, p, s, r in zip(frames, pusher, sampled, recorded, strict=True):
        img = Image.fromarray(np.asarray(f[..., :3])).resize((size, size), Image.NEAREST)
        draw = ImageDraw.Draw(img, "RGBA")
        for j, a in enumerate(list(s) + [r]):
            xy = p + np.concatenate([np.zeros((1, 2)), np.cumsum(a, 0) * scene.dt])
            px = np.asarray(cam.to_pixels(jnp.asarray(xy), res)) * size / res
            colour = (0, 0, 0, 255) if j == len(s) else (40 + 7 * j % 200, 120, 220, 110)
            draw.line([tuple(q) for q in px], fill=colour, width=3 if j == len(s) else 1)
        tiles.append(np.asarray(img))
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.concatenate(tiles, axis=1)).save(path)


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("--run", type=Path, required=True, help="run directory of train/prior.py")
    p.add_argument("--data", type=Path, help="dataset (default: the run's split.json dataset)")
    p.add_argument("--starts", type=int, default=256, help="closed-loop start states")
    p.add_argument("--chunks", type=int, default=8, help="chunks executed from each start")
    p.add_argument("--modality-states", type=int, default=64)
    p.add_argument("--samples", type=int, default=64, help="chunks sampled per state")
    p.add_argument("--neighbours", type=int, default=16, help="data neighbours per state")
    p.add_argument("--figure-states", type=int, default=6)
    p.add_argument("--seed", type=int, default=0, help="start choice and sampler noise")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT)
    p.add_argument("overrides", nargs="*", metavar="key=value",
                   help="sampler overrides of the prior's config, e.g. edm.num_steps=10")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    split, split_data = read_split(args.run / "split.json")
    data = args.data or split_data
    ds = load_dataset(data, verify=False)
    if split["episode_lengths"] != ds.episode_lengths.tolist():
        raise SystemExit(f"{args.run / 'split.json'}: its episode lengths do not match {data}")
    missing = [f for f in ("qpos", "qvel", "poses") if not ds.has(f)]
    if missing:
        raise SystemExit(f"{data}: needs fields {missing} to restore and measure sim states")
    scene = make_scene(ds.metadata["scene"], **ds.metadata["scene_config"])
    prior, params = prior_lib.load(args.run / "params")
    cfg = config_lib.apply_overrides(prior.config, args.overrides)
    if cfg.net != prior.config.net:
        raise SystemExit("overrides may change the sampler (edm.*), not the network (net.*)")
    prior = dataclasses.replace(prior, config=cfg)
    limit = prior.config.action_limit
    if not np.isclose(limit, scene.action_limit):
        raise SystemExit(f"prior action_limit {limit} != scene's {scene.action_limit}")
    n, t_chunk = prior.context, prior.chunk
    steps = args.chunks * t_chunk
    held_out = np.asarray(split["held_out_episodes"], np.int64)
    starts = choose_window_starts(ds.episode_lengths, n - 1 + steps, args.starts, args.seed,
                                  held_out)
    t0 = starts + n - 1  # the step each chunk sequence starts at

    def gather(field, offset, length):
        return np.asarray(ds[field])[starts[:, None] + offset + np.arange(length)]

    qpos, qvel = gather("qpos", 0, n), gather("qvel", 0, n)  # [N, n, nq]
    restore = jax.jit(jax.vmap(jax.vmap(lambda q, v: scene.render(scene.set_state(None, q, v)))))
    frames0 = np.asarray(restore(jnp.asarray(qpos), jnp.asarray(qvel)))  # [N, n, H, W, C]
    render_diff = int(np.abs(frames0.astype(int) - gather("frames", 0, n).astype(int)).max())
    prev = np.concatenate([np.zeros((len(starts), 1, 2), np.float32),
                           gather("actions", 0, n - 1)], axis=1)  # fmt: skip
    hist0 = WorldModelState(frames=jnp.asarray(frames0), actions=jnp.asarray(prev))
    sim0 = scene.set_state(None, qpos[:, -1], qvel[:, -1])

    def closed_loop(params, hist, sim, key):
        def execute(carry, a):
            hist, sim = carry
            contact, pose = scene.contacts(sim), scene.poses(sim)
            sim = scene.step(sim, a)
            frames = jnp.concatenate([hist.frames[1:], scene.render(sim)[None]])
            hist = WorldModelState(frames, jnp.concatenate([hist.actions[1:], a[None]]))
            return (hist, sim), (a, contact, pose)

        def chunk(carry, key):
            actions = prior.sample(params, carry[0], key, 1)[0]  # [T, A]
            return jax.lax.scan(execute, carry, actions)

        _, rec = jax.lax.scan(chunk, (hist, sim), jax.random.split(key, args.chunks))
        return jax.tree.map(lambda x: x.reshape(steps, *x.shape[2:]), rec)

    keys = jax.random.split(jax.random.key(args.seed), len(starts))
    t = time.perf_counter()
    run = jax.jit(jax.vmap(closed_loop, in_axes=(None, 0, 0, 0)))
    acts, contact, poses = (np.asarray(x) for x in run(params, hist0, sim0, keys))
    loop_s = time.perf_counter() - t
    prior_row, prior_speed = play_stats(acts, contact, poses)
    d_acts = gather("actions", n - 1, steps)
    d_contact = (gather("contact", n - 1, steps) if ds.has("contact") else
                 np.asarray(jax.vmap(jax.vmap(scene.contacts))(scene.set_state(
                     None, gather("qpos", n - 1, steps), gather("qvel", n - 1, steps)))))
    data_row, data_speed = play_stats(d_acts, d_contact, gather("poses", n - 1, steps))
    ep = np.concatenate([np.arange(ds.episode_starts[e], ds.episode_starts[e]
                                   + ds.episode_lengths[e]) for e in held_out])  # fmt: skip
    all_contact = np.asarray(ds["contact"])[ep] if ds.has("contact") else None
    all_speed = np.linalg.norm(np.asarray(ds["actions"])[ep], axis=-1)
    rows = [
        {"what": "play_stats", "source": "prior", **prior_row,
         "speed_w1_vs_data_m_per_s": wasserstein1(prior_speed, data_speed)},
        {"what": "play_stats", "source": "data_same_starts", **data_row},
        {"what": "play_stats", "source": "data_held_out_all", "steps": int(ep.size),
         "contact_frac": None if all_contact is None else float(all_contact.any(-1).mean()),
         "speed_mean_m_per_s": float(all_speed.mean()),
         "speed_p50_m_per_s": float(np.quantile(all_speed, 0.5)),
         "speed_p90_m_per_s": float(np.quantile(all_speed, 0.9))},
    ]  # fmt: skip
    checks = []
    for key in ("contact_frac", "speed_mean_m_per_s", "speed_p90_m_per_s", "object_moving_frac"):
        ratio = prior_row[key] / max(data_row[key], 1e-12)
        row = {"what": "ratio", "metric": key, "prior": prior_row[key], "data": data_row[key],
               "ratio": ratio, "within_20pct": bool(abs(ratio - 1) <= TOLERANCE)}  # fmt: skip
        if key != "object_moving_frac":  # informational only
            checks.append(row["within_20pct"])
        rows.append(row)
    rows.append({"what": "target", "metric": "contact_frac, speed_mean, speed_p90 within 20%",
                 "meets_target": all(checks)})  # fmt: skip

    # Multimodality: many chunks from each of the first states.
    m = min(args.modality_states, len(starts))
    sample = jax.jit(jax.vmap(prior.sample, in_axes=(None, 0, 0, None)), static_argnums=3)
    mkeys = jax.random.split(jax.random.key(args.seed + 1), m)
    hist_m = jax.tree.map(lambda x: x[:m], hist0)
    chunks = np.asarray(sample(params, hist_m, mkeys, args.samples))  # [M, K, T, A] (compile)
    t = time.perf_counter()
    jax.block_until_ready(sample(params, hist_m, mkeys, args.samples))
    sample_s = time.perf_counter() - t
    disp = chunks.sum(2) * scene.dt  # [M, K, 2]
    true = d_acts[:m, :t_chunk].sum(1) * scene.dt  # [M, 2]
    min_err = np.linalg.norm(disp - true[:, None], axis=-1).min(1)
    def episodes_of(idx):
        return np.searchsorted(ds.episode_starts, idx, side="right") - 1

    nb, nb_dist = neighbour_chunks(ds, scene, t0[:m], episodes_of, t_chunk, args.neighbours)
    p_spread, d_spread = spread(disp), spread(nb)
    rows.append({"what": "multimodality", "source": "prior", "states": m, "per_state": args.samples,
                 **p_spread, "min_endpoint_err_cm_median": float(100 * np.median(min_err))})
    rows.append({"what": "multimodality", "source": "data_neighbours", "states": m,
                 "per_state": args.neighbours, **d_spread,
                 "neighbour_dist_cm_median": 100 * nb_dist})  # fmt: skip
    for key in ("endpoint_spread_cm", "direction_spread"):
        if p_spread[key] is not None and d_spread[key]:
            rows.append({"what": "ratio", "metric": key, "prior": p_spread[key],
                         "data": d_spread[key], "ratio": p_spread[key] / d_spread[key]})
    calls = num_network_calls(prior.config.edm)
    rows.append({"what": "speed", "batch_chunks": m * args.samples, "network_calls": calls,
                 "sample_chunks_per_s": m * args.samples / sample_s})  # fmt: skip

    g = min(args.figure_states, m)
    figure = args.out.parent / "figures" / f"{args.out.stem}_paths.png"
    pusher = np.asarray(jax.vmap(scene.pusher)(scene.set_state(None, qpos[:g, -1])))
    draw_paths(figure, frames0[:g, -1], pusher, chunks[:g, :16], d_acts[:g, :t_chunk], scene)
    extra = {
        "run": portable_path(args.run), "dataset": portable_path(data),
        "prior": {"context": n, "chunk": t_chunk, "action_limit": limit, "network_calls": calls,
                  "edm": config_lib.to_dict(prior.config.edm), "overrides": args.overrides},
        "starts": len(starts), "chunks": args.chunks, "steps_per_start": steps,
        "seed": args.seed, "render_max_abs_diff": render_diff, "closed_loop_s": loop_s,
        "figure": str(figure),
    }  # fmt: skip
    write_results(args.out, rows, extra=extra)
    for what in dict.fromkeys(r["what"] for r in rows):  # the same rows, one table per kind
        group = [{k: v for k, v in r.items() if k != "what"} for r in rows if r["what"] == what]
        print(f"\n{what}\n{format_table(group)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
