"""The pose tracker: labels and decoding, the random-pose generator, training, the script."""

import functools
import importlib.util
import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wpjax import config as C
from wpjax import train_loop as tl
from wpjax.rewards.tracker import (
    Tracker,
    TrackerConfig,
    decode_outputs,
    encode_poses,
    load_tracker,
    pose_errors,
    wrap_period,
)
from wpjax.rewards.tracker_data import (
    HELD_OUT_STREAM,
    TRAIN_STREAM,
    TrackerDataConfig,
    example_keys,
    objects_disjoint,
    objects_inside,
    poses_valid,
    pusher_clearance,
    synthetic_batch,
    tracker_scene,
)
from wpjax.segment import t_pose_from_frame
from wpjax.sim import scenes
from wpjax.sim.geometry import object_sdf

ROOT = Path(__file__).resolve().parent.parent
TINY = str(ROOT / "configs" / "tracker_tiny.py")
DATA = TrackerDataConfig()


def tiny(scene="push_t", resolution=16, seed=0):
    cfg = TrackerConfig(scene=scene, resolution=resolution, channels=(8, 8), blocks=(1, 0),
                        keypoints=2, head_width=8)
    return Tracker.create(cfg, jax.random.key(seed, impl="unsafe_rbg"))


# --------------------------------------------------------------------------- labels


@pytest.mark.parametrize("period", [2 * math.pi, math.pi / 2])
def test_encode_decode_round_trip_modulo_the_period(period):
    rng = np.random.default_rng(0)
    poses = jnp.asarray(rng.uniform(-4, 4, (100, 1, 3)), jnp.float32)
    periods = jnp.asarray([period])
    back = decode_outputs(encode_poses(poses, periods), periods)
    np.testing.assert_allclose(back[..., :2], poses[..., :2], atol=1e-6)
    assert np.all(np.abs(back[..., 2]) <= period / 2 + 1e-6)
    # The decoded yaw differs from the input by whole periods only.
    k = (poses[..., 2] - back[..., 2]) / period
    np.testing.assert_allclose(k, np.round(k), atol=1e-4)
    pos, yaw = pose_errors(back, poses, periods)
    assert float(pos.max()) < 1e-6 and float(yaw.max()) < 1e-4
    # The (cos, sin) scale does not matter to the decoded yaw.
    out = encode_poses(poses, periods)
    scaled = out.at[..., 2:].multiply(3.7)
    np.testing.assert_allclose(decode_outputs(scaled, periods), back, atol=1e-5)


def test_yaw_errors_wrap_with_each_body_period():
    t, cube = jnp.asarray([2 * math.pi]), jnp.asarray([math.pi / 2])
    a = jnp.asarray([[[0.0, 0.0, 3.1]]])
    b = jnp.asarray([[[0.0, 0.0, -3.1]]])
    assert float(pose_errors(a, b, t)[1][0, 0]) == pytest.approx(2 * math.pi - 6.2, abs=1e-5)
    quarter = jnp.asarray([[[0.0, 0.0, math.pi / 2 + 0.01]]])
    zero = jnp.zeros((1, 1, 3))
    assert float(pose_errors(quarter, zero, cube)[1][0, 0]) == pytest.approx(0.01, abs=1e-5)
    assert float(pose_errors(quarter, zero, t)[1][0, 0]) == pytest.approx(math.pi / 2 + 0.01,
                                                                         abs=1e-5)
    assert float(wrap_period(jnp.float32(math.pi / 4 + 0.1), math.pi / 2)) == pytest.approx(
        -math.pi / 4 + 0.1, abs=1e-5)


# --------------------------------------------------------------------------- random poses


@pytest.mark.parametrize("name", ["push_t", "push_cubes"])
def test_random_poses_are_valid_and_cover_the_board(name):
    scene = tracker_scene(name, 16)
    n = 128
    b = generator(name, 16, DATA)(np.arange(n, dtype=np.uint32), TRAIN_STREAM)
    poses, pusher = b["poses"], b["pusher"]
    assert b["frames"].shape == (n, 16, 16, 3) and b["frames"].dtype == jnp.uint8
    assert poses.shape == (n, scene.n_bodies, 3)
    # Independently of the rectangle test: no object point beyond the walls (2 mm grid).
    h = scene.config.board_half
    u = np.arange(-h - 0.02, h + 0.02, 0.002)
    gx, gy = np.meshgrid(u, u)
    ring = np.stack([gx.ravel(), gy.ravel()], -1)
    ring = jnp.asarray(ring[np.max(np.abs(ring), -1) > h + 1e-4], jnp.float32)

    @jax.jit
    def checks(poses, pusher):
        valid = jax.vmap(lambda p, q: poses_valid(scene, DATA, p, q))(poses, pusher)
        beyond = jax.vmap(lambda p: object_sdf(scene.table, scene.n_objects, ring, p,
                                               jnp.zeros(2))[0].min())(poses[:32])
        gaps = jax.vmap(lambda p, q: pusher_clearance(scene, p, q))(poses, pusher)
        return valid, beyond, gaps

    valid, beyond, gaps = checks(poses, pusher)
    assert bool(jnp.all(valid))
    assert float(beyond.min()) > -1e-4
    # Wider than reset's placements (the T's centre within 16.5 cm of the board's centre,
    # cubes 22 cm): objects reach the walls; all yaws; the pusher often touching.
    reach = {"push_t": 0.18, "push_cubes": 0.225}[name]
    assert float(jnp.max(jnp.abs(poses[..., :2]))) > reach
    assert float(poses[..., 2].min()) < -2.8 and float(poses[..., 2].max()) > 2.8
    contact = float(jnp.mean(gaps < DATA.contact_gap[1] + 1e-4))
    assert 0.35 < contact < 0.75
    assert float(gaps.min()) >= DATA.contact_gap[0] - 1e-4


def test_validity_checks_reject_bad_configurations():
    t = tracker_scene("push_t", 16)
    ok = jnp.asarray([[0.0, 0.0, 0.3]])
    far = jnp.asarray([0.2, 0.2])
    assert bool(poses_valid(t, DATA, ok, far))
    assert not bool(objects_inside(t, jnp.asarray([[0.22, 0.0, 0.0]])))  # crossbar past wall
    assert not bool(poses_valid(t, DATA, ok, jnp.asarray([0.0, 0.0])))  # pusher inside the T
    assert not bool(poses_valid(t, DATA, ok, jnp.asarray([0.25, 0.1])))  # pusher in the wall
    cubes = tracker_scene("push_cubes", 16)
    apart = jnp.asarray([[-0.1, 0.0, 0.0], [0.0, 0.0, 0.7], [0.1, 0.0, 0.0]])
    assert bool(objects_disjoint(cubes, apart))
    touching = apart.at[1, 0].set(-0.06)  # centres 4 cm apart: a turned cube overlaps
    assert not bool(objects_disjoint(cubes, touching))
    side_by_side = apart.at[1].set(jnp.asarray([-0.0595, 0.0, 0.0]))  # 0.5 mm gap, aligned
    assert bool(objects_disjoint(cubes, side_by_side))


def test_labels_match_the_rendered_frames():
    """Image moments of the colour-keyed T (no learning) agree with the labels."""
    scene = tracker_scene("push_t", 64)
    far = TrackerDataConfig(contact_prob=0.0, contact_gap=(0.02, 0.03))
    b = generator("push_t", 64, far)(np.arange(64, dtype=np.uint32), TRAIN_STREAM)
    m = jax.vmap(lambda f: t_pose_from_frame(scene, f))(b["frames"])
    pos, yaw = pose_errors(m[:, None, :3], b["poses"], jnp.asarray([2 * math.pi]))
    assert float(jnp.median(pos)) < 0.002 and float(jnp.median(yaw)) < 0.02
    area = np.asarray(m[:, 3])
    np.testing.assert_allclose(np.median(area), scenes.T_AREA, rtol=0.03)


def test_streams_and_seeds_are_deterministic_and_distinct():
    gen = generator("push_t", 16, DATA)  # the same compiled program as above
    s = np.arange(128, dtype=np.uint32)
    a, b, c = gen(s, TRAIN_STREAM), gen(s, TRAIN_STREAM), gen(s, HELD_OUT_STREAM)
    np.testing.assert_array_equal(a["poses"], b["poses"])
    assert not np.allclose(a["poses"], c["poses"])
    assert example_keys(s, 0).shape == (128,)


class _Stub:
    """Just what synthetic_batch reads from a tracker."""

    def __init__(self, scene, resolution):
        self.config = TrackerConfig(scene=scene, resolution=resolution, channels=(8,), blocks=(0,))


@functools.lru_cache
def generator(scene, resolution, data):
    """Jitted ``(seeds, stream) -> batch``, compiled once per (scene, size, data, shapes)."""
    return jax.jit(lambda s, stream: synthetic_batch(_Stub(scene, resolution), data, s, stream))


# --------------------------------------------------------------------------- model, training


def test_poses_shapes_and_errors():
    tracker, params = tiny("push_cubes")
    frames = jnp.zeros((2, 3, 16, 16, 3), jnp.uint8)
    p = jax.jit(tracker.poses)(params, frames)
    assert p.shape == (2, 3, 3, 3)
    assert float(jnp.max(jnp.abs(p[..., 2]))) <= math.pi / 4 + 1e-6
    with pytest.raises(ValueError, match="tracker expects frames"):
        tracker.poses(params, jnp.zeros((1, 8, 8, 3), jnp.uint8))
    with pytest.raises(ValueError, match="scene"):
        TrackerConfig(scene="push_chain")


def load_script():
    spec = importlib.util.spec_from_file_location("train_tracker", ROOT / "train" / "tracker.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


script = load_script()  # one module: its cached programs are shared by the tests below


def test_a_few_training_steps_reduce_the_loss():
    """The training script's compiled programs for the tiny config (shared with the CLI test)."""
    cfg = C.load_config(TINY)
    _, params, optimizer, mesh, step, _ = script.build(
        cfg.model, cfg.data, cfg.loss, cfg.optim, 0, cfg.train.seed, tuple(jax.local_devices()))
    state = tl.init_state(jax.tree.map(jnp.copy, params), optimizer, mesh, 0)
    batch = tl.shard_batch({"seed": np.arange(cfg.train.batch_size, dtype=np.uint32)},
                           mesh)  # one fixed batch  # fmt: skip
    p, o = state.params, state.opt_state
    losses = []
    for i in range(40):
        p, o, m = step(p, o, batch, np.int32(i))
        losses.append(float(m["loss"]))  # the loss of the parameters before this update
    first, last = losses[0], losses[-1]
    assert np.isfinite(losses).all() and last < 0.6 * first  # (measured: 0.40 × first)


def test_train_script_writes_a_loadable_run_and_resumes(tmp_path):
    out = tmp_path / "run"
    assert script.main(["--config", TINY, "--out", str(out), "train.progress=false"]) == 0
    for name in ("config.json", "metrics.jsonl", "params/config.json"):
        assert (out / name).is_file()
    records = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records if "loss" in r] == [1, 2, 3, 4]
    assert "held_out_pos_err_cm_median" in records[-1]
    tracker, params = load_tracker(out / "params")
    assert tracker.config == C.load_config(TINY).model
    assert tracker.poses(params, jnp.zeros((1, 16, 16, 3), jnp.uint8)).shape == (1, 1, 3)
    # Resume to 6 steps; a changed model is refused.
    assert script.main(["--config", TINY, "--out", str(out), "--resume", "train.steps=6",
                        "train.progress=false"]) == 0
    steps = [json.loads(x)["step"] for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert steps[-1] == 6
    with pytest.raises(C.ConfigError, match="model.head_width"):
        script.main(["--config", TINY, "--out", str(out), "model.head_width=4",
                     "train.steps=8", "train.progress=false"])
