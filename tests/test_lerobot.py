"""LeRobot import/export: a dataset written by LeRobot itself, and wpjax -> LeRobot -> wpjax.

The fixture ``tests/fixtures/lerobot_pusher`` was written by ``lerobot==0.4.4`` with
``scripts/make_lerobot_fixture.py``; its content is synthetic and deterministic, so the script's
own ``episode`` function tells exactly what every frame, state and action should be. Neither
lerobot nor torch is needed here.
"""

import importlib.util
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wpjax.data import DatasetError, load_dataset, valid_window_starts, write_dataset
from wpjax.data import lerobot as lr
from wpjax.sim import make_scene

av = pytest.importorskip("av")
pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")

ROOT = Path(__file__).resolve().parent.parent
FIXTURE = ROOT / "tests" / "fixtures" / "lerobot_pusher"
TOP, SIDE, WRIST = (f"observation.images.{k}" for k in ("top", "side", "wrist"))


def _load(name, path):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


maker = _load("make_lerobot_fixture", ROOT / "scripts" / "make_lerobot_fixture.py")


@pytest.fixture(scope="module")
def truth():
    """The fixture's episodes as the script generated them (before LeRobot encoded them)."""
    rng = np.random.default_rng(0)
    eps = [maker.episode(rng, n) for n in maker.LENGTHS]
    return {k: np.concatenate([e[k] for e in eps]) for k in eps[0]}


def psnr(a, b) -> float:
    mse = np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2)
    return float(10 * np.log10(255.0**2 / max(mse, 1e-12)))


def test_fixture_imports_with_episodes_and_no_state(tmp_path, truth):
    ds = load_dataset(lr.import_lerobot(FIXTURE, tmp_path / "d", resolution=64, progress=False))
    assert ds.episode_lengths.tolist() == list(maker.LENGTHS)
    assert set(ds.fields) == {"frames", "actions"}  # qpos, qvel, poses absent, not faked
    assert ds["frames"].shape == (90, 64, 64, 9)  # top, side, wrist stacked channel-wise
    np.testing.assert_array_equal(ds["actions"], truth["action"])  # velocity: as stored
    md = ds.metadata
    assert md["cameras"] == [TOP, SIDE, WRIST] and md["n_views"] == 3
    assert md["dt"] == pytest.approx(0.1) and md["resolution"] == 64
    assert md["source"]["tasks"] == [[maker.TASK]] * 3 and "scene" not in md


@pytest.mark.parametrize("camera,exact", [(WRIST, True), (TOP, False), (SIDE, False)])
def test_frames_match_what_lerobot_encoded(tmp_path, truth, camera, exact):
    ds = load_dataset(lr.import_lerobot(FIXTURE, tmp_path / "d", cameras=[camera],
                                        progress=False))
    want = truth[camera.rsplit(".", 1)[1]]
    assert ds["frames"].shape == want.shape
    if exact:  # PNG images inside the parquet table: lossless
        np.testing.assert_array_equal(ds["frames"], want)
    else:  # AV1 video, frame t of each episode where it belongs (a shift would cost > 10 dB)
        value = psnr(ds["frames"], want)
        print(f"{camera}: PSNR {value:.1f} dB")
        assert value > 30.0
        assert psnr(ds["frames"][1:], want[:-1]) < value - 5


def test_position_actions_become_velocities(tmp_path, truth):
    ds = load_dataset(lr.import_lerobot(FIXTURE, tmp_path / "p", cameras=[WRIST],
                                        actions="position", action_scale=0.001, progress=False))
    v = (truth["action"].astype(np.float64) - truth["state"]) * 0.001 / 0.1
    np.testing.assert_allclose(ds["actions"], v, rtol=1e-6, atol=1e-7)
    # In the fixture the disc reaches its target: state[t + 1] = action[t] inside an episode.
    for e in range(ds.num_episodes):
        s = truth["state"][ds.episode_starts[e]:ds.episode_starts[e] + ds.episode_lengths[e]]
        a = ds.episode(e)["actions"]
        np.testing.assert_allclose(a[:-1], np.diff(s, axis=0) * 0.001 / 0.1, atol=1e-6)
    conv = lr.PositionToVelocity(dt=0.1, scale=0.001)
    np.testing.assert_allclose(conv.to_target(ds["actions"], truth["state"]), truth["action"],
                               atol=1e-3)
    md = ds.metadata
    assert md["actions"] == "position" and md["action_converter"]["p"] == "observation.state"
    # Without a state: the previous target is the reference, so the first velocity is 0.
    prev = load_dataset(lr.import_lerobot(FIXTURE, tmp_path / "q", cameras=[WRIST],
                                          actions="position", state_key=None, dt=0.2,
                                          action_limit=50.0, progress=False))
    a = prev.episode(1)["actions"]
    target = truth["action"][24:54].astype(np.float64)
    np.testing.assert_array_equal(a[0], [0, 0])
    np.testing.assert_allclose(a[1:], np.clip(np.diff(target, axis=0) / 0.2, -50, 50), atol=1e-4)
    assert prev.metadata["action_limit"] == 50.0 and np.abs(prev["actions"]).max() <= 50.0


def test_keep_episodes_and_crop(tmp_path, truth):
    ds = load_dataset(lr.import_lerobot(FIXTURE, tmp_path / "k", cameras=[SIDE], resolution=32,
                                        fit="crop", keep=["observation.state"], episodes=[2, 0],
                                        progress=False))
    assert ds.episode_lengths.tolist() == [36, 24] and ds["frames"].shape[1:] == (32, 32, 3)
    state = np.concatenate([truth["state"][54:], truth["state"][:24]])
    np.testing.assert_array_equal(ds["observation_state"], state)
    want = lr._fit(np.concatenate([truth["side"][54:], truth["side"][:24]]), 32, "crop")
    assert psnr(ds["frames"], want) > 28.0
    assert ds.metadata["source"]["episode_index"] == [2, 0]


def test_bad_sources_raise_clear_errors(tmp_path):
    with pytest.raises(DatasetError, match="not a LeRobot dataset"):
        lr.import_lerobot(tmp_path, tmp_path / "o", progress=False)
    with pytest.raises(DatasetError, match="no feature 'observation.images.nope'"):
        lr.import_lerobot(FIXTURE, tmp_path / "o", cameras=["observation.images.nope"])
    with pytest.raises(DatasetError, match="expected video or image"):
        lr.import_lerobot(FIXTURE, tmp_path / "o", cameras=["observation.state"])
    with pytest.raises(DatasetError, match="different sizes"):
        lr.import_lerobot(FIXTURE, tmp_path / "o", progress=False)
    with pytest.raises(DatasetError, match="no episodes \\[7\\]"):
        lr.import_lerobot(FIXTURE, tmp_path / "o", cameras=[TOP], episodes=[7])
    old = tmp_path / "v21"
    (old / "meta").mkdir(parents=True)
    (old / "meta" / "info.json").write_text(json.dumps({"codebase_version": "v2.1"}))
    with pytest.raises(DatasetError, match="v2.1"):
        lr.import_lerobot(old, tmp_path / "o")
    (tmp_path / "exists").mkdir()
    with pytest.raises(FileExistsError):
        lr.import_lerobot(FIXTURE, tmp_path / "exists", cameras=[WRIST], progress=False)
    assert not (tmp_path / "o").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["exists", "v21"]  # nothing half-made


@pytest.fixture(scope="module")
def play(tmp_path_factory):
    """A small wpjax dataset (push-T, two views, 32 px) rendered from smooth random motion."""
    scene = make_scene("push_t", resolution=32, n_views=2)
    rng = np.random.default_rng(1)

    @jax.jit
    def record(poses, pusher):  # [T, 1, 3], [T, 2]
        s = jax.vmap(scene.state_from_poses)(poses, pusher)
        return jax.vmap(scene.render)(s), s.qpos, jax.vmap(scene.poses)(s), jax.vmap(
            scene.contacts)(s)

    episodes = []
    for t in (20, 28):
        walk = np.cumsum(rng.normal(0, 0.01, (t, 5)), axis=0)
        poses = (np.array([-0.05, 0.02, 0.3]) + walk[:, :3])[:, None].astype(np.float32)
        pusher = (np.array([0.1, -0.1]) + walk[:, 3:]).astype(np.float32)
        frames, qpos, body, contact = jax.device_get(record(jnp.asarray(poses), jnp.asarray(
            pusher)))
        actions = rng.uniform(-0.2, 0.2, (t, 2)).astype(np.float32)
        episodes.append({"frames": frames, "actions": actions, "qpos": qpos,
                         "qvel": rng.normal(0, 0.1, qpos.shape).astype(np.float32),
                         "poses": body, "contact": contact})
    md = {"kind": "play", "scene": "push_t", "dt": 0.18, "action_limit": 0.2,
          "resolution": 32, "n_views": 2}
    return load_dataset(write_dataset(tmp_path_factory.mktemp("play") / "d", episodes, md))


@pytest.mark.parametrize("vcodec", ["libsvtav1", "libx264"])
def test_round_trip_keeps_actions_and_state_exactly(tmp_path, play, vcodec):
    out = lr.export_lerobot(play.path, tmp_path / "lr", vcodec=vcodec, progress=False)
    back = load_dataset(lr.import_lerobot(out, tmp_path / "back", progress=False))
    assert back.episode_lengths.tolist() == play.episode_lengths.tolist()
    for name in play.fields:
        assert back[name].dtype == play[name].dtype and back[name].shape == play[name].shape
        if name != "frames":
            np.testing.assert_array_equal(back[name], play[name], err_msg=name)
    value = psnr(back["frames"], play["frames"])
    print(f"round trip {vcodec} 32x32x2 views: PSNR {value:.1f} dB")
    assert value > 28.0
    assert back.metadata["scene"] == "push_t" and back.metadata["dt"] == 0.18
    assert back.metadata["imported_from"]["source"]["format"] == "lerobot"
    # Only frames and actions when the cameras are chosen: nothing restored.
    plain = load_dataset(lr.import_lerobot(out, tmp_path / "plain", progress=False,
                                           cameras=["observation.images.view1"]))
    assert set(plain.fields) == {"frames", "actions"}
    np.testing.assert_array_equal(plain["actions"], play["actions"])


def test_export_layout_is_lerobot_v3(tmp_path, play):
    out = lr.export_lerobot(play.path, tmp_path / "lr", progress=False)
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_frames"] == play.num_steps
    assert info["fps"] == pytest.approx(1 / 0.18) and info["total_episodes"] == 2
    ft = info["features"]
    assert ft["observation.images.view0"]["dtype"] == "video"
    assert ft["observation.images.view0"]["shape"] == [32, 32, 3]
    assert ft["action"] == {"dtype": "float32", "shape": [2], "names": ["vx", "vy"]}
    assert ft["observation.state"]["shape"] == [play["qpos"].shape[1]]
    assert ft["observation.environment_state"]["shape"] == [3]
    assert ft["observation.contact"]["dtype"] == "float32"
    data = pq.read_table(out / "data" / "chunk-000" / "file-000.parquet")
    assert pa.types.is_fixed_size_list(data.schema.field("action").type)
    assert pa.types.is_floating(data.schema.field("observation.contact").type)  # shape [1]
    assert data.column("frame_index").to_pylist()[18:22] == [18, 19, 0, 1]
    eps = pq.read_table(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    assert [e["dataset_from_index"] for e in eps] == [0, 20]
    assert eps[1]["videos/observation.images.view1/from_timestamp"] == pytest.approx(20 * 0.18)
    assert np.asarray(eps[0]["stats/observation.images.view0/mean"]).shape == (3, 1, 1)
    tasks = pq.read_table(out / "meta" / "tasks.parquet")
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["__index_level_0__"]
    stats = json.loads((out / "meta" / "stats.json").read_text())
    np.testing.assert_allclose(stats["action"]["mean"], play["actions"].mean(0), atol=1e-6)
    assert stats["action"]["count"] == [play.num_steps]
    with av.open(str(out / "videos" / "observation.images.view0" / "chunk-000" / "file-000.mp4"))\
            as c:
        times = [float(f.time) for f in c.decode(video=0)]
    np.testing.assert_allclose(times, np.arange(play.num_steps) * 0.18, atol=1e-4)
    with pytest.raises(FileExistsError):
        lr.export_lerobot(play.path, out, progress=False)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "keep.txt").write_text("x")
    with pytest.raises(FileExistsError, match="not a LeRobot dataset"):
        lr.export_lerobot(play.path, tmp_path / "other", overwrite=True, progress=False)


def test_command_line(tmp_path, play, capsys):
    assert lr.main(["export", str(play.path), "--out", str(tmp_path / "lr"), "--vcodec",
                    "libx264"]) == 0
    assert lr.main(["import", str(tmp_path / "lr"), "--out", str(tmp_path / "w"),
                    "--resolution", "16", "--cameras", "observation.images.view0"]) == 0
    assert "frames=uint8[48, 16, 16, 3]" in capsys.readouterr().out
    assert lr.main(["import", str(FIXTURE), "--out", str(tmp_path / "f"), "--cameras",
                    f"{TOP},{WRIST}", "--resolution", "16", "--actions", "position",
                    "--state-key", "none"]) == 0
    assert load_dataset(tmp_path / "f")["frames"].shape == (90, 16, 16, 6)


def _train_script(name):
    return _load(f"train_{name}", ROOT / "train" / f"{name}.py")


@pytest.fixture(scope="module")
def imported16(tmp_path_factory):
    """The fixture as the tiny training configs want it: 16 px, one view, velocities in m/s
    within the prior's 0.2 m/s limit."""
    return lr.import_lerobot(FIXTURE, tmp_path_factory.mktemp("imp") / "d", cameras=[TOP],
                             resolution=16, actions="position", action_scale=0.001,
                             action_limit=0.2, progress=False)


@pytest.mark.parametrize("name,config", [("world_model", "world_model_tiny"),
                                         ("prior", "prior_tiny"), ("progress", "progress_tiny")])
def test_training_entry_points_accept_an_import(imported16, name, config):
    from wpjax import config as config_lib

    script = _train_script(name)
    cfg = config_lib.load_config(str(ROOT / "configs" / f"{config}.py"))
    ds = load_dataset(imported16)
    script.check_dataset(ds, cfg)  # raises DatasetError on a mismatch
    assert valid_window_starts(ds.episode_lengths, 9).size > 0


@pytest.mark.slow
def test_training_entry_points_run_on_an_import(imported16, tmp_path):
    for name, config in [("world_model", "world_model_tiny"), ("prior", "prior_tiny"),
                         ("progress", "progress_tiny")]:
        script = _train_script(name)
        argv = ["--config", str(ROOT / "configs" / f"{config}.py"), "--data", str(imported16),
                "--out", str(tmp_path / name)]
        assert script.main(argv) == 0
        assert (tmp_path / name / "params").is_dir()
