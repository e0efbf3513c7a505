r"""Train the latent-reward image encoder on a play dataset (config in, encoder params out).

    python train/encoder.py --config configs/encoder_push_t.py --data data/push_t_play \
        --out runs/encoder_push_t [key=value ...]

Overrides such as ``train.steps=2000`` or ``objective.kind=state_distance`` change any field of
the config (:class:`wpjax.rewards.encoders.EncoderTrainConfig`; the objective and the encoder
are described in :mod:`wpjax.rewards.encoders`). Whole episodes are split into train and
held-out sets; training draws frame pairs from the training episodes (near: same episode, up to
``data.max_offset`` steps apart; far: any two frames). The ``state_distance`` objective needs
the dataset's ``poses`` and ``qpos`` fields; ``reconstruction`` treats both frames of a pair as
examples of their own and trains its decoder alongside the encoder (in the checkpoints, not in
``params/``). The run directory ``--out`` receives::

    config.json        the resolved config
    split.json         the dataset and its train / held-out episodes
    metrics.jsonl      step, loss, grad_norm, lr, steps_per_s, elapsed_s, and every eval_every
                       steps held_out_loss, held_out_spearman (embedding distance vs state
                       distance over fixed held-out pairs), held_out_spearman_masked (on
                       object-masked frames vs object distance)
    checkpoints/<N>/   Orbax training checkpoints (the newest few)
    params/            inference-only parameters + config.json
                       (:func:`wpjax.rewards.encoders.load_encoder`)

If ``--out`` already holds a checkpoint the run resumes from it; ``--resume`` insists on one.
``train.max_minutes`` stops cleanly within a budget.
"""

from __future__ import annotations

import argparse
import functools
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import wpjax  # noqa: F401  (sets XLA flags before JAX starts)
from wpjax import config as config_lib
from wpjax import train_loop as tl
from wpjax.checkpoint import portable_path, save_params
from wpjax.data import Dataset, DatasetError, load_dataset
from wpjax.rewards.encoders import (
    EncoderTrainConfig,
    ObjectiveConfig,
    checkpoint_info,
    conv_encoder,
    pair_loss,
    reconstruction_decoder,
    scene_info,
    state_distance,
    yaw_periods,
)
from wpjax.rewards.latent import colour_segmenter, l2_distance, mask_frames, spearman
from wpjax.runs import (
    check_batch_size,
    cli,
    last_record,
    load_train_config,
    open_checkpoints,
    parse_train_args,
    record_split,
    start_state,
)
from wpjax.sim import scenes

# Settings that may change when resuming; any other difference is an error.



class Pairs:
    """Draws frame pairs from some episodes of a dataset (numpy; the generator is the only
    randomness). ``pusher`` is the pusher's position of every step ``[N, 2]`` (or None)."""

    def __init__(self, ds: Dataset, episodes: np.ndarray, max_offset: int, far_fraction: float,
                 pusher: np.ndarray | None, labels: bool):
        self.ds, self.pusher, self.labels = ds, pusher, labels
        self.starts = ds.episode_starts[episodes]  # [E']
        self.lengths = ds.episode_lengths[episodes]  # [E']
        self.p = self.lengths / self.lengths.sum()
        self.max_offset, self.far_fraction = max_offset, far_fraction

    def _steps(self, rng, n):
        e = rng.choice(self.lengths.size, size=n, p=self.p)
        return e, rng.integers(0, self.lengths[e])

    def indices(self, rng: np.random.Generator, batch: int) -> tuple[np.ndarray, np.ndarray]:
        """Global step indices ``(i, j)`` ``[B]`` of the two frames of each pair."""
        e, t = self._steps(rng, batch)
        k = np.floor(np.exp(rng.uniform(0, np.log(self.max_offset + 1), batch))).astype(int)
        k = np.clip(k, 1, self.max_offset)
        t2 = np.where(rng.random(batch) < 0.5, t + k, t - k)
        t2 = np.where((t2 < 0) | (t2 >= self.lengths[e]), 2 * t - t2, t2)  # reflect inside
        t2 = np.clip(t2, 0, self.lengths[e] - 1)
        e_far, t_far = self._steps(rng, batch)
        far = rng.random(batch) < self.far_fraction
        i = self.starts[e] + t
        j = np.where(far, self.starts[e_far] + t_far, self.starts[e] + t2)
        return i, j

    def gather(self, i: np.ndarray, j: np.ndarray) -> dict[str, np.ndarray]:
        """``frames`` uint8 ``[B, 2, H, W, C]`` (+ ``poses [B, 2, n, 3]``, ``pusher [B, 2, 2]``)."""
        index = np.stack([i, j], 1)  # [B, 2]
        unique, inverse = np.unique(index, return_inverse=True)
        inverse = inverse.reshape(index.shape)
        out = {"frames": np.take(self.ds["frames"], unique, axis=0)[inverse]}
        if self.labels:
            out["poses"] = np.take(self.ds["poses"], unique, axis=0)[inverse]
            out["pusher"] = self.pusher[unique][inverse]
        return out

    def sample(self, rng: np.random.Generator, batch: int) -> dict[str, np.ndarray]:
        return self.gather(*self.indices(rng, batch))


def check_dataset(ds: Dataset, cfg: EncoderTrainConfig) -> None:
    """Raises DatasetError if the frames do not fit the encoder or labels are missing."""
    _, h, w, c = ds["frames"].shape
    m, res = cfg.model, cfg.data.resolution
    if (h, w) != (res, res) or res != m.resolution:
        raise DatasetError(
            f"{ds.path}: frames are {h}x{w} pixels but the config expects data.resolution={res} "
            f"and model.resolution={m.resolution}; use a dataset generated with --resolution "
            f"{res} or override both")
    if c != m.in_channels:
        raise DatasetError(f"{ds.path}: frames have {c} channels but the config expects "
                           f"model.in_channels={m.in_channels}")
    if cfg.objective.kind == "state_distance":
        missing = [f for f in ("poses", "qpos") if not ds.has(f)]
        if missing or "scene" not in ds.metadata:
            raise DatasetError(
                f"{ds.path}: objective.kind=state_distance needs the fields poses and qpos and "
                f"metadata['scene'] (missing: {missing or ['metadata.scene']}); use a dataset "
                "from wpjax.data.generate, or objective.kind=reconstruction")


@functools.lru_cache(maxsize=2)
def build(cfg: EncoderTrainConfig, periods: tuple, colours: tuple, devices: tuple):
    """Encoder, fresh params, optimiser, mesh and jitted functions (cached)."""
    c = cfg.train
    key = jax.random.key(c.seed, impl="unsafe_rbg")
    encode, params = conv_encoder(cfg.model, key)
    decode = None
    if cfg.objective.kind == "reconstruction":  # the decoder trains alongside, is not exported
        decode, dec_params = reconstruction_decoder(cfg.model, cfg.objective.recon_resolution,
                                                    jax.random.fold_in(key, 1))  # fmt: skip
        params = {"encoder": params, "decoder": dec_params}
    optimizer, schedule = tl.make_optimizer(cfg.optim, c.steps)
    mesh = tl.data_mesh(list(devices))
    loss_fn = pair_loss(encode, cfg.objective, periods, colours, decode)
    train_step = tl.make_train_step(loss_fn, optimizer, schedule, mesh, c.seed)
    eval_step = tl.make_eval_step(loss_fn, mesh)
    segment = colour_segmenter(colours) if colours else None

    @jax.jit
    def distances(params, frames):  # [B, 2, H, W, C] -> plain, masked [B]
        params = encoder_params(params, cfg.objective)
        b = frames.shape[0]
        x = frames.reshape(2 * b, *frames.shape[2:])
        z = encode(params, x).reshape(b, 2, -1)
        plain = l2_distance(z[:, 0], z[:, 1])
        if segment is None:
            return plain, plain
        zm = encode(params, mask_frames(x, segment(x))).reshape(b, 2, -1)
        return plain, l2_distance(zm[:, 0], zm[:, 1])

    return params, optimizer, mesh, train_step, eval_step, distances


def encoder_params(params, objective: ObjectiveConfig):
    """The encoder's part of the trained parameters (all of them but a ``reconstruction``
    objective's decoder)."""
    return params["encoder"] if objective.kind == "reconstruction" else params


def make_evaluator(pairs: Pairs, cfg: EncoderTrainConfig, periods, eval_step, distances, mesh):
    """``evaluate(params)``: held-out loss and rank correlations on fixed held-out pairs."""
    rng = np.random.default_rng([cfg.train.seed, 1])
    b = cfg.train.batch_size
    batches = [pairs.sample(rng, b) for _ in range(max(1, cfg.data.held_out_pairs // b))]
    obj: ObjectiveConfig = cfg.objective
    targets = None
    if pairs.labels:
        poses = np.concatenate([x["poses"] for x in batches])
        pusher = np.concatenate([x["pusher"] for x in batches])
        full = state_distance(poses[:, 0], poses[:, 1], periods, obj, pusher[:, 0], pusher[:, 1])
        targets = np.asarray(full), np.asarray(state_distance(poses[:, 0], poses[:, 1],
                                                              periods, obj))
    key = jax.random.key(cfg.train.seed + 1)

    def evaluate(params):
        loss = np.mean([float(eval_step(params, tl.shard_batch(x, mesh), key)) for x in batches])
        out = {"held_out_loss": float(loss)}
        if targets is not None:
            d = [distances(params, jnp.asarray(x["frames"])) for x in batches]
            out["held_out_spearman"] = spearman(np.concatenate([x[0] for x in d]), targets[0])
            out["held_out_spearman_masked"] = spearman(np.concatenate([x[1] for x in d]),
                                                       targets[1])
        return out

    return evaluate


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    return parse_train_args(argv, "python train/encoder.py", __doc__, data="play dataset directory")


def main(argv: list[str] | None = None) -> int:
    """Runs training; returns 0. Raises ConfigError / DatasetError / CheckpointError."""
    start_time = time.monotonic()
    args = parse_args(argv)
    cfg = load_train_config(args, EncoderTrainConfig)
    c = cfg.train
    check_batch_size(c.batch_size)
    ds = load_dataset(args.data, verify=args.verify or cfg.data.verify)
    check_dataset(ds, cfg)
    out = Path(args.out)
    checkpointer, resume = open_checkpoints(out, c.keep_checkpoints, args.resume)
    out.mkdir(parents=True, exist_ok=True)
    train_eps, held_out_eps = record_split(out, ds, cfg, resume)

    scene, objects, pusher = scene_info(ds)
    labels = pusher is not None and ds.has("poses")  # state_distance needs them; eval uses them
    periods = yaw_periods(scene, ds["poses"].shape[1]) if labels else ()
    far = cfg.data.far_fraction if cfg.objective.kind == "state_distance" else 0.0
    colours = tuple(tuple(scenes.OBJECT_COLOURS[n]) for n in objects
                    if n in scenes.OBJECT_COLOURS)
    train_pairs = Pairs(ds, train_eps, cfg.data.max_offset, far, pusher, labels)
    params, optimizer, mesh, train_step, eval_step, distances = build(
        cfg, periods, colours, tuple(jax.local_devices()))
    state, log = start_state(out, cfg, params, optimizer, mesh, checkpointer, resume)
    evaluate = None
    if held_out_eps.size:
        held = Pairs(ds, held_out_eps, cfg.data.max_offset, far, pusher, labels)
        evaluate = make_evaluator(held, cfg, periods, eval_step, distances, mesh)
    local_batch = c.batch_size // jax.process_count()

    def next_batch(rng):
        return tl.shard_batch(train_pairs.sample(rng, local_batch), mesh)

    state, reason = tl.fit(
        c, state, train_step, next_batch, checkpointer, log,
        run_config=config_lib.to_dict(cfg), evaluate=evaluate, start_time=start_time,
        desc="encoder",
    )  # fmt: skip
    checkpointer.close()
    info = checkpoint_info(cfg.model, scene=scene, object_names=objects,
                           objective=config_lib.to_dict(cfg.objective), step=state.step,
                           run=portable_path(out), dataset=portable_path(ds.path))
    save_params(out / "params", encoder_params(state.params, cfg.objective), info, overwrite=True)
    summary = ""
    if r := last_record(log):
        summary = f", held-out loss {r['held_out_loss']:.4f}"
        if "held_out_spearman" in r:
            summary += (f", spearman {r['held_out_spearman']:.3f} "
                        f"(masked {r['held_out_spearman_masked']:.3f})")
    minutes = (time.monotonic() - start_time) / 60
    print(f"encoder: {reason} at step {state.step}/{c.steps} after {minutes:.1f} min{summary}; "
          f"run dir {out}")
    return 0


if __name__ == "__main__":
    cli(main)
