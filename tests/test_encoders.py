"""Encoders for the latent reward: the interface (own CNN, pixels, DINOv2), the state distance,
the training objectives, and ``train/encoder.py`` end to end on a tiny dataset."""

import dataclasses
import importlib.util
import json
import math
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from wpjax import config as C
from wpjax import train_loop as tl
from wpjax.checkpoint import CheckpointError
from wpjax.data import DatasetError, write_dataset
from wpjax.rewards import dinov2
from wpjax.rewards.encoders import (
    EncoderConfig,
    ObjectiveConfig,
    conv_encoder,
    downsample,
    load_encoder,
    pair_loss,
    pixel_encoder,
    reconstruction_decoder,
    state_distance,
)
from wpjax.rewards.latent import LatentRewardConfig, latent_reward
from wpjax.sim import make_scene, scenes

ROOT = Path(__file__).resolve().parent.parent
TINY = str(ROOT / "configs" / "encoder_tiny.py")
CFG = EncoderConfig(resolution=16, channels=(8, 8), blocks=(1, 1), head_channels=4, hidden=16,
                    embed_dim=8)


def load_script():
    spec = importlib.util.spec_from_file_location("train_encoder", ROOT / "train" / "encoder.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


script = load_script()


def random_walk(scene, rng, steps):
    """A smooth push-T-like episode: T and pusher poses random-walking, rendered."""
    lim = 0.15
    t = np.cumsum(rng.normal(0, [0.01, 0.01, 0.1], (steps, 3)), 0) + rng.uniform(-0.1, 0.1, 3)
    t[:, :2] = np.clip(t[:, :2], -lim, lim)
    p = np.clip(np.cumsum(rng.normal(0, 0.02, (steps, 2)), 0), -0.22, 0.22)

    def one(pose, pusher):
        state = scene.state_from_poses(pose[None], pusher)
        return scene.render(state), state.qpos, scene.poses(state)

    frames, qpos, poses = jax.jit(jax.vmap(one))(jnp.asarray(t, jnp.float32),
                                                 jnp.asarray(p, jnp.float32))
    return {"frames": np.asarray(frames), "actions": rng.normal(0, 0.1, (steps, 2)),
            "qpos": np.asarray(qpos), "qvel": np.zeros((steps, scene.nv), np.float32),
            "poses": np.asarray(poses)}


def make_dataset(path, resolution=16, episodes=2, steps=24, drop=()):
    scene = make_scene("push_t", resolution=resolution)
    rng = np.random.default_rng(0)
    eps = [{k: v for k, v in random_walk(scene, rng, steps).items() if k not in drop}
           for _ in range(episodes)]
    meta = {"kind": "play", "scene": "push_t", "object_names": list(scene.object_names),
            "scene_config": dataclasses.asdict(scene.config)}
    return str(write_dataset(path, eps, meta))


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("enc") / "push_t16")


# --------------------------------------------------------------------------- interface


def test_conv_encoder_interface():
    encode, params = conv_encoder(CFG, jax.random.key(0))
    x = np.random.default_rng(0).integers(0, 256, (3, 16, 16, 3), dtype=np.uint8)
    f = jax.jit(encode)
    z = f(params, x)
    assert z.shape == (3, 8) and z.dtype == jnp.float32
    np.testing.assert_allclose(f(params, jnp.asarray(x) / 255.0), z, atol=1e-5)
    zb = jax.jit(jax.vmap(lambda im: encode(params, im[None])[0]))(jnp.asarray(x))
    np.testing.assert_allclose(zb, z, atol=1e-5)
    with pytest.raises(ValueError, match=r"encoder expects images \[B, 16, 16, 3\]"):
        encode(params, x[..., :2])
    with pytest.raises(ValueError, match="uint8 or float"):
        encode(params, x.astype(np.int32))
    with pytest.raises(ValueError, match="divisible"):
        EncoderConfig(resolution=18, patch=2, channels=(8, 8), blocks=(1, 1))
    with pytest.raises(ValueError, match="one entry per level"):
        EncoderConfig(channels=(8, 8), blocks=(1,))
    with pytest.raises(ValueError, match="kind"):
        ObjectiveConfig(kind="byol")


def test_pixel_and_dinov2_encoders_fit_the_reward():
    x = np.random.default_rng(1).uniform(0, 1, (2, 16, 16, 3)).astype(np.float32)
    encode, params = pixel_encoder(8)
    assert encode(params, x).shape == (2, 8 * 8 * 3)
    cfg = dinov2.Dinov2Config(hidden_size=16, depth=1, num_heads=2, patch_size=4, image_size=16)
    model = dinov2.Dinov2(cfg, rngs=nnx.Rngs(0))
    d_encode, d_params = dinov2.encoder(model, size=16)
    reward = latent_reward(d_encode, LatentRewardConfig(distance="cosine"))
    r = jax.jit(reward)(d_params, x, jnp.zeros((2, 2)), x[0])
    assert r.shape == (2,) and float(r[0]) == pytest.approx(0.0, abs=1e-5) and float(r[1]) < 0
    g = jax.jit(jax.grad(lambda f: jnp.sum(reward(d_params, f, jnp.zeros((2, 2)), x[1]))))(x)
    assert bool(jnp.all(jnp.isfinite(g)))


def test_state_distance():
    obj = ObjectiveConfig(pos_unit=0.05, yaw_unit=0.5, pusher_weight=0.5)
    a = jnp.array([[[0.0, 0.0, 3.1]]])
    b = jnp.array([[[0.03, 0.04, -3.1]]])  # 5 cm and 0.0832 rad the short way round
    yaw = 2 * math.pi - 6.2
    want = math.sqrt(1.0 + (yaw / 0.5) ** 2)
    assert float(state_distance(a, b, (2 * math.pi,), obj)[0]) == pytest.approx(want, rel=1e-4)
    pa, pb = jnp.array([[0.0, 0.0]]), jnp.array([[0.1, 0.0]])  # 2 units at weight 0.5 -> 1
    full = float(state_distance(a, b, (2 * math.pi,), obj, pa, pb)[0])
    assert full == pytest.approx(math.sqrt(want**2 + 1.0), rel=1e-4)
    cube = jnp.array([[[0.0, 0.0, 0.0]]]), jnp.array([[[0.0, 0.0, math.pi / 2]]])
    assert float(state_distance(*cube, (math.pi / 2,), obj)[0]) == pytest.approx(0.0, abs=1e-5)


# --------------------------------------------------------------------------- training


def _fixed_batch(data_path, kind):
    ds = script.load_dataset(data_path, verify=False)
    _, _, pusher = script.scene_info(ds)
    far = 0.5 if kind == "state_distance" else 0.0
    pairs = script.Pairs(ds, np.arange(ds.num_episodes), 4, far, pusher, True)
    return pairs.sample(np.random.default_rng(0), 16)


@pytest.mark.parametrize("kind", ["state_distance", "time_contrastive", "reconstruction"])
def test_training_steps_reduce_the_loss(data, kind):
    encode, params = conv_encoder(CFG, jax.random.key(0))
    obj = ObjectiveConfig(kind=kind, mask_prob=0.5, noise_std=0.0, recon_resolution=8)
    decode = None
    if kind == "reconstruction":
        decode, dec = reconstruction_decoder(CFG, 8, jax.random.key(1))
        params = {"encoder": params, "decoder": dec}
    loss_fn = pair_loss(encode, obj, (2 * math.pi,), (scenes.OBJECT_COLOURS["t"],), decode)
    loss_jit = jax.jit(loss_fn)
    batch = _fixed_batch(data, kind)
    assert batch["frames"].shape == (16, 2, 16, 16, 3) and batch["poses"].shape == (16, 2, 1, 3)
    optimizer, schedule = tl.make_optimizer(tl.OptimConfig(lr=3e-3, warmup_steps=0,
                                                           weight_decay=0.0), 40)
    mesh = tl.data_mesh()
    state = tl.init_state(params, optimizer, mesh, seed=0)
    step = tl.make_train_step(loss_fn, optimizer, schedule, mesh, seed=0)
    key = jax.random.key(0)
    first = float(loss_jit(state.params, batch, key))
    p, o = state.params, state.opt_state
    sharded = tl.shard_batch(batch, mesh)
    for i in range(40):
        p, o, _ = step(p, o, sharded, np.int32(i))
    last = float(loss_jit(p, batch, key))
    assert math.isfinite(first) and last < 0.7 * first


def test_reconstruction_decoder_and_loss():
    """The decoder is one affine map to a low-resolution image; the loss is the squared error
    to the frame downsampled to that size, so a decoder that outputs exactly that scores 0."""
    decode, dec = reconstruction_decoder(CFG, 4, jax.random.key(0))
    z = jax.random.normal(jax.random.key(1), (5, CFG.embed_dim))
    out = decode(dec, z)
    assert out.shape == (5, 4, 4, 3)
    # affine: the midpoint of two codes decodes to the midpoint of their images
    mid = decode(dec, 0.5 * (z[:1] + z[1:2]))
    np.testing.assert_allclose(mid, 0.5 * (out[:1] + out[1:2]), atol=1e-5)
    frames = jax.random.randint(jax.random.key(2), (3, 2, 16, 16, 3), 0, 256).astype(jnp.uint8)
    x = frames.reshape(6, 16, 16, 3)
    target = downsample(x, 4)
    assert target.shape == (6, 4, 4, 3)
    np.testing.assert_allclose(target[0].mean(), (np.asarray(x[0]) / 255.0).mean(), atol=2e-2)
    obj = ObjectiveConfig(kind="reconstruction", mask_prob=0.0, noise_std=0.0, recon_resolution=4)
    encode, enc = conv_encoder(CFG, jax.random.key(3))
    loss_fn = pair_loss(encode, obj, decode=lambda p, z: target)  # a perfect decoder
    assert float(loss_fn({"encoder": enc, "decoder": None}, {"frames": frames},
                         jax.random.key(0))) == pytest.approx(0.0, abs=1e-10)
    loss_fn = pair_loss(encode, obj, decode=lambda p, z: target + 0.1)
    assert float(loss_fn({"encoder": enc, "decoder": None}, {"frames": frames},
                         jax.random.key(0))) == pytest.approx(0.01, rel=1e-4)
    with pytest.raises(ValueError, match="needs decoder"):
        pair_loss(encode, obj)
    with pytest.raises(ValueError, match="takes no decoder"):
        pair_loss(encode, ObjectiveConfig(kind="time_contrastive"), decode=decode)
    with pytest.raises(ValueError, match="recon_resolution"):
        ObjectiveConfig(kind="reconstruction", recon_resolution=0)


def test_pairs_stay_inside_episodes(data):
    ds = script.load_dataset(data, verify=False)
    pairs = script.Pairs(ds, np.array([1]), 5, 0.0, None, False)
    i, j = pairs.indices(np.random.default_rng(0), 200)
    lo, hi = ds.episode_starts[1], ds.episode_starts[1] + ds.episode_lengths[1]
    assert np.all((i >= lo) & (i < hi) & (j >= lo) & (j < hi))
    assert np.all((np.abs(i - j) >= 1) & (np.abs(i - j) <= 5))


# --------------------------------------------------------------------------- the script


def test_cli_trains_writes_and_resumes(data, tmp_path):
    out = tmp_path / "run"
    assert script.main(["--config", TINY, "--data", data, "--out", str(out)]) == 0
    log = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [1, 2, 3, 4]
    assert {"loss", "grad_norm", "lr", "steps_per_s"} <= set(log[0])
    assert {"held_out_loss", "held_out_spearman", "held_out_spearman_masked"} <= set(log[1])
    assert C.load_json(script.EncoderTrainConfig, out / "config.json") == C.load_config(TINY)
    split = json.loads((out / "split.json").read_text())
    assert len(split["train_episodes"]) == len(split["held_out_episodes"]) == 1
    encode, params = load_encoder(out / "params")
    info = json.loads((out / "params" / "config.json").read_text())
    assert info["kind"] == "latent_encoder" and info["scene"] == "push_t" and info["step"] == 4
    frames = np.asarray(script.load_dataset(data, verify=False)["frames"][:3])
    assert encode(params, frames).shape == (3, 8)
    # Resume to more steps; a non-loop setting may not change.
    assert script.main(["--config", TINY, "--data", data, "--out", str(out), "--resume",
                        "train.steps=6"]) == 0
    assert json.loads((out / "params" / "config.json").read_text())["step"] == 6
    with pytest.raises(C.ConfigError, match="objective.pusher_weight"):
        script.main(["--config", TINY, "--data", data, "--out", str(out),
                     "objective.pusher_weight=1"])


def test_cli_reconstruction_exports_only_the_encoder(data, tmp_path):
    """With ``objective.kind=reconstruction`` the decoder trains alongside the encoder and
    resumes with it, and ``params/`` holds the encoder alone (a plain ``load_encoder``)."""
    out = tmp_path / "recon"
    args = ["--config", TINY, "--data", data, "--out", str(out)]
    recon = ["objective.kind=reconstruction", "objective.recon_resolution=8"]
    assert script.main([*args, *recon]) == 0
    encode, params = load_encoder(out / "params")
    frames = np.asarray(script.load_dataset(data, verify=False)["frames"][:3])
    assert encode(params, frames).shape == (3, 8)
    assert "decoder" not in str(jax.tree_util.tree_structure(params))
    log = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert any("held_out_spearman" in r for r in log)
    assert script.main([*args, "--resume", *recon, "train.steps=6"]) == 0
    assert json.loads((out / "params" / "config.json").read_text())["step"] == 6
    _, params6 = load_encoder(out / "params")
    moved = jax.tree.map(lambda a, b: float(jnp.abs(a - b).max()), params, params6)
    assert max(jax.tree.leaves(moved)) > 0  # the resumed steps trained the encoder


def test_cli_keep_best_exports_the_encoder_of_the_lowest_held_out_loss(data, tmp_path):
    """``train.keep_best=held_out_loss``: ``params/`` and ``best_params/`` hold the encoder
    (no decoder) of the evaluation with the lowest held-out loss in metrics.jsonl,
    ``params_last/`` the last step's; ``configs/encoder_push_t.py`` sets it."""
    out = tmp_path / "best"
    recon = ["objective.kind=reconstruction", "objective.recon_resolution=8"]
    assert script.main(["--config", TINY, "--data", data, "--out", str(out), *recon,
                        "train.steps=6", "train.eval_every=1", "optim.lr=0.05",
                        "train.keep_best=held_out_loss"]) == 0  # fmt: skip
    log = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    evals = {r["step"]: r["held_out_loss"] for r in log if "held_out_loss" in r}
    assert sorted(evals) == [1, 2, 3, 4, 5, 6]
    step = min(evals, key=evals.get)
    info = json.loads((out / "params" / "config.json").read_text())
    assert info["kind"] == "latent_encoder" and info["last_step"] == 6
    assert info["best"]["step"] == info["step"] == step
    assert info["best"]["value"] == pytest.approx(evals[step], rel=1e-5)
    assert json.loads((out / "params_last" / "config.json").read_text())["step"] == 6
    _, best = load_encoder(out / "params")
    _, kept = load_encoder(out / "best_params")
    _, last = load_encoder(out / "params_last")
    assert "decoder" not in str(jax.tree_util.tree_structure(kept))
    for x, y in zip(jax.tree.leaves(best), jax.tree.leaves(kept), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    if step != 6:
        assert any(not np.array_equal(np.asarray(x), np.asarray(y))
                   for x, y in zip(jax.tree.leaves(best), jax.tree.leaves(last), strict=True))
    assert C.load_config(ROOT / "configs" / "encoder_push_t.py").train.keep_best == (
        "held_out_loss")


def test_cli_bad_input(data, tmp_path):
    args = ["--config", TINY, "--data", data, "--out", str(tmp_path / "x")]
    with pytest.raises(DatasetError, match="data.resolution=32"):
        script.main([*args, "data.resolution=32", "model.resolution=32"])
    with pytest.raises(C.ConfigError, match="did you mean"):
        script.main([*args, "objective.pusher_wieght=1"])
    with pytest.raises(CheckpointError, match="--resume given"):
        script.main([*args, "--resume"])
    no_poses = make_dataset(tmp_path / "no_poses", episodes=2, steps=8, drop=("poses",))
    with pytest.raises(DatasetError, match="poses"):
        script.main(["--config", TINY, "--data", no_poses, "--out", str(tmp_path / "y")])
    with pytest.raises(CheckpointError, match="not a wpjax params checkpoint"):
        load_encoder(tmp_path)
    res = subprocess.run([sys.executable, str(ROOT / "train" / "encoder.py"), "--config", TINY,
                          "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "z")],
                         capture_output=True, text=True, cwd=ROOT)
    assert res.returncode == 2 and "error:" in res.stderr and "missing" in res.stderr


# --------------------------------------------------------------------------- turned frames


def test_turned_frames_term_is_the_bradley_terry_loss_of_log_distances():
    """With no noise and no masking the term is computable by hand: embedding distances of
    the turned frames to the pair's first frame, ranked by |δ| (smaller preferred)."""
    encode, _ = pixel_encoder(4)
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (3, 2, 16, 16, 3), dtype=np.uint8)
    turned = rng.integers(0, 256, (3, 4, 16, 16, 3), dtype=np.uint8)
    turn = np.abs(rng.uniform(-np.pi, np.pi, (3, 4))).astype(np.float32)
    turn[:, 0] = 0.0
    base = ObjectiveConfig(kind="time_contrastive", mask_prob=0.0, noise_std=0.0)
    obj = dataclasses.replace(base, turns=4, turn_weight=0.5, turn_temperature=0.2,
                              turn_eps=0.01)
    batch = {"frames": frames, "turned": turned, "turn": turn}
    key = jax.random.key(0)
    plain = float(pair_loss(encode, base)({}, {"frames": frames}, key))
    total = float(pair_loss(encode, obj)({}, batch, key))
    z = np.asarray(encode({}, jnp.asarray(turned.reshape(12, 16, 16, 3)))).reshape(3, 4, -1)
    g = np.asarray(encode({}, jnp.asarray(frames[:, 0])))[:, None]
    v = -np.log(np.linalg.norm(z - g, axis=-1) + 0.01) / 0.2  # [B, K]
    want = []
    for b in range(3):
        pairs = [(i, j) for i in range(4) for j in range(4) if turn[b, i] > turn[b, j]]
        want.append(np.mean([np.logaddexp(0.0, v[b, i] - v[b, j]) for i, j in pairs]))
    assert total == pytest.approx(plain + 0.5 * np.mean(want), rel=1e-4)


def test_turned_frames_config_errors():
    with pytest.raises(ValueError, match="turns must be 0"):
        ObjectiveConfig(turns=1)
    with pytest.raises(ValueError, match="turn_at must be goal or any"):
        ObjectiveConfig(turn_at="start")
    with pytest.raises(ValueError, match="turn_temperature"):
        ObjectiveConfig(turn_temperature=0.0)


def test_turner_turns_the_first_frame_in_place_or_the_second_with_the_first_yaw(data):
    from wpjax.agent.tasks import dataset_turner

    ds = script.load_dataset(data, verify=False)
    cfg = C.load_config(TINY)
    q = np.asarray(ds["qpos"][[0, 5]], np.float32)[None]  # one pair [1, 2, nq]
    offsets = np.array([[0.0, 1.0]], np.float32)
    render = dataset_turner(ds, "test")
    for at, want in [("goal", render(q[:, 0], offsets)),
                     ("any", render(q[:, 1], offsets, yaw_from=q[:, 0]))]:
        obj = dataclasses.replace(cfg.objective, turns=2, turn_at=at)
        turner = script.make_turner(ds, dataclasses.replace(cfg, objective=obj))
        np.testing.assert_array_equal(turner(q, offsets), want)
    assert script.make_turner(ds, cfg) is None
    batch = script.with_turns({"frames": np.zeros((1, 2, 16, 16, 3), np.uint8), "qpos": q},
                              turner, 2, np.random.default_rng(0))
    assert set(batch) == {"frames", "turned", "turn"} and batch["turn"][0, 0] == 0
    assert batch["turned"].shape == (1, 2, 16, 16, 3)


def test_cli_fine_tunes_with_turned_frames(data, tmp_path):
    """A reconstruction run, then ``init=`` of its params with turned frames: at lr 1e-12 the
    exported encoder is the initial one, so ``init`` was loaded; the decoder starts from the
    least-squares fit, so its held-out loss is below a fresh decoder's."""
    recon = ["objective.kind=reconstruction", "objective.recon_resolution=8"]
    first = tmp_path / "first"
    assert script.main(["--config", TINY, "--data", data, "--out", str(first), *recon]) == 0
    tuned = tmp_path / "tuned"
    args = ["--config", TINY, "--data", data, "--out", str(tuned), *recon, "objective.turns=3",
            f"init={first / 'params'}", "optim.lr=1e-12"]
    assert script.main(args) == 0
    log = [json.loads(x) for x in (tuned / "metrics.jsonl").read_text().splitlines()]
    assert all(math.isfinite(r["loss"]) for r in log)
    assert -1 <= log[1]["held_out_turn_spearman"] <= 1
    _, want = load_encoder(first / "params")
    _, got = load_encoder(tuned / "params")
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, atol=1e-7, rtol=0),
                 nnx.to_pure_dict(got), nnx.to_pure_dict(want))
    info = json.loads((tuned / "params" / "config.json").read_text())
    assert info["objective"]["turns"] == 3
    # Resuming restores the checkpoint: init= is not read again (here it is gone).
    (first / "params" / "config.json").unlink()
    assert script.main(["--resume", *args, "train.steps=6"]) == 0
    assert json.loads((tuned / "params" / "config.json").read_text())["step"] == 6
    # The fitted decoder: the same run without init= starts from a random encoder and decoder.
    fresh = tmp_path / "fresh"
    assert script.main(["--config", TINY, "--data", data, "--out", str(fresh), *recon,
                        "objective.turns=3", "optim.lr=1e-12"]) == 0
    log_fresh = [json.loads(x) for x in (fresh / "metrics.jsonl").read_text().splitlines()]
    assert log[1]["held_out_loss"] < log_fresh[1]["held_out_loss"]


def test_cli_turned_frames_and_init_bad_input(data, tmp_path):
    args = ["--config", TINY, "--out", str(tmp_path / "x")]
    no_qpos = make_dataset(tmp_path / "no_qpos", episodes=2, steps=8, drop=("qpos",))
    with pytest.raises(DatasetError, match="objective.turns=2 turns the T of a push_t dataset"):
        script.main([*args, "--data", no_qpos, "objective.turns=2",
                     "objective.kind=time_contrastive"])
    with pytest.raises(CheckpointError, match="no such encoder checkpoint"):
        script.main([*args, "--data", data, f"init={tmp_path / 'nothere'}"])
    with pytest.raises(C.ConfigError, match="differs from this config's model"):
        script.main([*args, "--data", data, f"init={ROOT / 'checkpoints/encoder_push_t'}"])
    with pytest.raises(C.ConfigError, match="not a latent-encoder checkpoint"):
        script.main([*args, "--data", data, f"init={ROOT / 'checkpoints/tracker_push_t'}"])
    assert not (tmp_path / "x").exists()
