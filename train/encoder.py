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
``params/``). With ``objective.turns=K`` (push-T datasets with ``qpos``) each pair also brings
K frames of a T turned by yaw offsets δ (the first 0, the others uniform in [−π, π)), rendered
from the recorded states (:func:`wpjax.agent.tasks.dataset_turner`): the first frame's T in
place (``objective.turn_at=goal``) or the second frame's T given the first frame's yaw
(``any``); the objective ranks their embedding distances to the first frame by ``|δ|``.
``init=PATH`` fine-tunes an encoder checkpoint (``params/``). The run directory ``--out``
receives::

    config.json        the resolved config
    split.json         the dataset and its train / held-out episodes
    metrics.jsonl      step, loss, grad_norm, lr, steps_per_s, elapsed_s, and every eval_every
                       steps held_out_loss, held_out_spearman (embedding distance vs state
                       distance over fixed held-out pairs), held_out_spearman_masked (on
                       object-masked frames vs object distance); with objective.turns also
                       held_out_turn_spearman (mean over held-out pairs of the rank
                       correlation of the masked embedding distance with |δ| over 13 turns,
                       δ evenly spaced in [−π, π), placed as objective.turn_at says), and
                       held_out_loss includes the turned-frames term
    checkpoints/<N>/   Orbax training checkpoints (the newest few)
    params/            inference-only parameters + config.json
                       (:func:`wpjax.rewards.encoders.load_encoder`)
    best_params/       with train.keep_best=METRIC (the shipped configs: held_out_loss): the
                       encoder at the evaluation with the lowest METRIC; params/ then holds it
                       (its config.json says "best": {metric, value, step}, and "last_step"),
                       and the last step's encoder goes to params_last/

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
from flax import nnx

import wpjax  # noqa: F401  (sets XLA flags before JAX starts)
from wpjax import config as config_lib
from wpjax import train_loop as tl
from wpjax.checkpoint import CheckpointError, portable_path, read_params_config
from wpjax.data import Dataset, DatasetError, load_dataset
from wpjax.rewards.encoders import (
    EncoderTrainConfig,
    ObjectiveConfig,
    checkpoint_info,
    conv_encoder,
    downsample,
    load_encoder,
    pair_loss,
    reconstruction_decoder,
    scene_info,
    state_distance,
    yaw_periods,
)
from wpjax.rewards.latent import (
    colour_segmenter,
    images_to_float,
    l2_distance,
    mask_frames,
    spearman,
)
from wpjax.runs import (
    best_tracker,
    check_batch_size,
    cli,
    export_params,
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
                 pusher: np.ndarray | None, labels: bool, qpos: bool = False):
        self.ds, self.pusher, self.labels, self.qpos = ds, pusher, labels, qpos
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
        """``frames`` uint8 ``[B, 2, H, W, C]`` (+ ``poses [B, 2, n, 3]``, ``pusher [B, 2, 2]``
        with labels, ``qpos [B, 2, nq]`` with ``qpos``)."""
        index = np.stack([i, j], 1)  # [B, 2]
        unique, inverse = np.unique(index, return_inverse=True)
        inverse = inverse.reshape(index.shape)
        out = {"frames": np.take(self.ds["frames"], unique, axis=0)[inverse]}
        if self.labels:
            out["poses"] = np.take(self.ds["poses"], unique, axis=0)[inverse]
            out["pusher"] = self.pusher[unique][inverse]
        if self.qpos:
            out["qpos"] = np.take(self.ds["qpos"], unique, axis=0)[inverse]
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


EVAL_TURNS = 13
"""Evenly spaced turns per held-out pair in the ``held_out_turn_spearman`` evaluation."""


def make_turner(ds: Dataset, cfg: EncoderTrainConfig):
    """``None`` without ``objective.turns``, else ``turn(qpos [B, 2, nq], offsets [B, K]) ->
    uint8 [B, K, H, W, C]``: the T of each pair turned by each offset, placed as
    ``objective.turn_at`` says (module docstring).

    Raises:
        DatasetError: the dataset lacks ``qpos`` or its scene is not push-T.
    """
    o = cfg.objective
    if not o.turns:
        return None
    from wpjax.agent.tasks import dataset_turner

    render = dataset_turner(ds, f"objective.turns={o.turns}")

    def turn(qpos, offsets):
        if o.turn_at == "goal":
            return render(qpos[:, 0], offsets)
        return render(qpos[:, 1], offsets, yaw_from=qpos[:, 0])

    return turn


def with_turns(batch: dict, turner, turns: int, rng: np.random.Generator) -> dict:
    """``batch`` without its ``qpos``, plus ``turned`` ``[B, K, H, W, C]`` and ``turn``
    ``[B, K]`` (absolute offsets, the first 0) from ``turner`` (:func:`make_turner`'s)."""
    from wpjax.agent.tasks import random_turns

    batch = dict(batch)
    qpos = batch.pop("qpos")
    offsets = random_turns(rng, qpos.shape[0], turns)
    return {**batch, "turned": turner(qpos, offsets), "turn": np.abs(offsets)}


def check_init(cfg: EncoderTrainConfig) -> None:
    """Checks that ``cfg.init`` is an encoder checkpoint of ``cfg.model``'s sizes.

    Raises:
        ConfigError: its model is not ``cfg.model``, or it is not an encoder checkpoint.
        CheckpointError: it does not exist or cannot be read.
    """
    if not Path(cfg.init).exists():
        raise CheckpointError(f"init={cfg.init}: no such encoder checkpoint")
    info = read_params_config(cfg.init)
    if info.get("kind") != "latent_encoder":
        raise config_lib.ConfigError(f"init={cfg.init}: not a latent-encoder checkpoint (kind "
                                     f"{info.get('kind')!r})")  # fmt: skip
    saved = config_lib.from_dict(type(cfg.model), info["model"])
    if saved != cfg.model:
        raise config_lib.ConfigError(f"init={cfg.init}: its model {saved} differs from this "
                                     f"config's model {cfg.model}")  # fmt: skip


def initial_params(cfg: EncoderTrainConfig, params, pairs: Pairs, colours: tuple):
    """The parameters of the checkpoint ``cfg.init`` (:func:`check_init` passed) in the
    structure of ``params``; with a ``reconstruction`` objective its decoder is the
    least-squares fit (with bias) of the clean low-resolution frames to the embeddings of
    2,048 training frames, the second half of them object-masked."""
    encode, loaded = load_encoder(cfg.init)
    if cfg.objective.kind != "reconstruction":
        return loaded
    rng = np.random.default_rng([cfg.train.seed, 2])
    frames = pairs.sample(rng, 1024)["frames"]
    x = images_to_float(jnp.asarray(frames.reshape(-1, *frames.shape[2:])))
    if colours:
        half = x.shape[0] // 2
        x = jnp.concatenate([x[:half], mask_frames(x[half:], colour_segmenter(colours)(x[half:]))])
    z = np.asarray(jax.jit(encode)(loaded, x), np.float64)
    y = np.asarray(downsample(x, cfg.objective.recon_resolution), np.float64)
    y = y.reshape(y.shape[0], -1) - 0.5  # the decoder adds 0.5
    sol = np.linalg.lstsq(np.concatenate([z, np.ones((len(z), 1))], 1), y, rcond=None)[0]
    decoder = jax.tree.map(jnp.copy, params["decoder"])
    nnx.replace_by_pure_dict(decoder, {"kernel": jnp.asarray(sol[:-1], jnp.float32),
                                       "bias": jnp.asarray(sol[-1], jnp.float32)})
    return {"encoder": loaded, "decoder": decoder}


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

    return params, optimizer, mesh, train_step, eval_step, distances, encode


def encoder_params(params, objective: ObjectiveConfig):
    """The encoder's part of the trained parameters (all of them but a ``reconstruction``
    objective's decoder)."""
    return params["encoder"] if objective.kind == "reconstruction" else params


def make_evaluator(pairs: Pairs, cfg: EncoderTrainConfig, periods, eval_step, distances, mesh,
                   turner=None, encode=None, colours: tuple = ()):  # fmt: skip
    """``evaluate(params)``: held-out loss and rank correlations on fixed held-out pairs (and
    with ``turner``, :func:`make_turner`'s, and ``encode``, the turned-frame correlation on the
    first batch)."""
    rng = np.random.default_rng([cfg.train.seed, 1])
    b = cfg.train.batch_size
    batches = [pairs.sample(rng, b) for _ in range(max(1, cfg.data.held_out_pairs // b))]
    obj: ObjectiveConfig = cfg.objective
    turn_eval = None
    if turner is not None:
        even = np.linspace(-np.pi, np.pi, EVAL_TURNS, endpoint=False, dtype=np.float32)
        turned = turner(batches[0]["qpos"], np.broadcast_to(even, (b, EVAL_TURNS)))
        turn_eval = jnp.asarray(batches[0]["frames"][:, 0]), jnp.asarray(turned), np.abs(even)
        batches = [with_turns(x, turner, obj.turns, rng) for x in batches]
        segment = colour_segmenter(colours) if colours else None

        @jax.jit
        def turn_distances(params, goal, turned):  # [B, H, W, C], [B, K, H, W, C] -> [B, K]
            x = jnp.concatenate([goal[:, None], turned], 1).reshape(-1, *goal.shape[1:])
            x = images_to_float(x)
            if segment is not None:
                x = mask_frames(x, segment(x))
            z = encode(encoder_params(params, obj), x)
            z = z.reshape(goal.shape[0], turned.shape[1] + 1, z.shape[-1])
            return l2_distance(z[:, 1:], z[:, :1])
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
        if turn_eval is not None:
            d = np.asarray(turn_distances(params, turn_eval[0], turn_eval[1]))
            out["held_out_turn_spearman"] = float(np.mean(np.nan_to_num(
                [spearman(x, turn_eval[2]) for x in d])))  # fmt: skip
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
    turner = make_turner(ds, cfg)  # before anything is written: it checks the dataset
    out = Path(args.out)
    checkpointer, resume = open_checkpoints(out, c.keep_checkpoints, args.resume)
    if cfg.init and not resume:  # a resumed run restores its checkpoint instead
        check_init(cfg)
    out.mkdir(parents=True, exist_ok=True)
    train_eps, held_out_eps = record_split(out, ds, cfg, resume)

    scene, objects, pusher = scene_info(ds)
    labels = pusher is not None and ds.has("poses")  # state_distance needs them; eval uses them
    periods = yaw_periods(scene, ds["poses"].shape[1]) if labels else ()
    far = cfg.data.far_fraction if cfg.objective.kind == "state_distance" else 0.0
    colours = tuple(tuple(scenes.OBJECT_COLOURS[n]) for n in objects
                    if n in scenes.OBJECT_COLOURS)
    qpos = turner is not None
    train_pairs = Pairs(ds, train_eps, cfg.data.max_offset, far, pusher, labels, qpos)
    params, optimizer, mesh, train_step, eval_step, distances, encode = build(
        cfg, periods, colours, tuple(jax.local_devices()))
    if cfg.init and not resume:
        params = initial_params(cfg, params, train_pairs, colours)
    state, log = start_state(out, cfg, params, optimizer, mesh, checkpointer, resume)
    evaluate = None
    if held_out_eps.size:
        held = Pairs(ds, held_out_eps, cfg.data.max_offset, far, pusher, labels, qpos)
        evaluate = make_evaluator(held, cfg, periods, eval_step, distances, mesh, turner, encode,
                                  colours)  # fmt: skip
    local_batch = c.batch_size // jax.process_count()

    def next_batch(rng):
        batch = train_pairs.sample(rng, local_batch)
        if turner is not None:
            batch = with_turns(batch, turner, cfg.objective.turns, rng)
        return tl.shard_batch(batch, mesh)

    info = checkpoint_info(cfg.model, scene=scene, object_names=objects,
                           objective=config_lib.to_dict(cfg.objective),
                           run=portable_path(out), dataset=portable_path(ds.path))
    select = functools.partial(encoder_params, objective=cfg.objective)
    best = best_tracker(out, cfg, info, evaluate, state, resume, select)

    state, reason = tl.fit(
        c, state, train_step, next_batch, checkpointer, log,
        run_config=config_lib.to_dict(cfg), evaluate=evaluate, start_time=start_time,
        desc="encoder", best=best,
    )  # fmt: skip
    checkpointer.close()
    exported = export_params(out, state.params, info, state.step, best, select)
    summary = ""
    if r := last_record(log):
        summary = f", held-out loss {r['held_out_loss']:.4f}"
        if "held_out_spearman" in r:
            summary += (f", spearman {r['held_out_spearman']:.3f} "
                        f"(masked {r['held_out_spearman_masked']:.3f})")
    summary += exported
    minutes = (time.monotonic() - start_time) / 60
    print(f"encoder: {reason} at step {state.step}/{c.steps} after {minutes:.1f} min{summary}; "
          f"run dir {out}")
    return 0


if __name__ == "__main__":
    cli(main)
