"""eval/tracker.py on world-model frames: windows of held-out play rolled out by a world model,
the tracker read on the generated frames (tiny untrained models: plumbing and alignment)."""

import json
from pathlib import Path

import jax
import numpy as np
import pytest

from scripts import load_script
from wpjax import config as C
from wpjax.checkpoint import save_params
from wpjax.data import choose_window_starts, load_dataset, train_test_split_episodes
from wpjax.rewards.tracker import Tracker, checkpoint_info, error_stats, pose_errors
from wpjax.world_model import WorldModel, recorded_rollout

ROOT = Path(__file__).resolve().parents[1]
ev = load_script("eval_tracker", "eval/tracker.py")


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("models")
    tcfg = C.load_config(ROOT / "configs" / "tracker_tiny.py")
    tracker, tparams = Tracker.create(tcfg.model, jax.random.key(1))
    save_params(tmp / "tracker", tparams,
                checkpoint_info(tracker, data=C.to_dict(tcfg.data)))  # fmt: skip
    wcfg = C.load_config(ROOT / "configs" / "world_model_tiny.py")
    wm, wparams = WorldModel.create(wcfg.model, jax.random.key(2))
    split = {"split_seed": 0, "held_out_fraction": 0.5}
    save_params(tmp / "wm", wparams, {"model": C.to_dict(wcfg.model), "provenance": split})
    return tmp / "tracker", tmp / "wm", (tracker, tparams), (wm, wparams)


def test_world_model_rows_track_the_generated_frames(tmp_path, models, play_push_t16):
    tdir, wdir, (tracker, tparams), (wm, wparams) = models
    out = tmp_path / "t.json"
    assert ev.main(["--params", str(tdir), "--data", play_push_t16, "--world-model", str(wdir),
                    "--wm-steps", "3", "1", "--wm-windows", "4", "--n", "8", "--batch", "4",
                    "--seed", "5", "--out", str(out)]) == 0  # fmt: skip
    doc = json.loads(out.read_text())
    wm_rows = [r for r in doc["rows"] if r["source"].startswith("world_model")]
    assert doc["world_model"]["episodes"] == "held_out" and doc["world_model"]["windows"] == 4
    assert {(r["source"], r["reference"], r["method"]) for r in wm_rows} == {
        (f"world_model:step{k}", ref, m) for k in (1, 3) for ref, m in
        (("true_pose", "cnn_tracker"), ("true_pose", "image_moments"),
         ("image_moments", "cnn_tracker"))}  # fmt: skip
    assert all(r["frames"] == 4 for r in wm_rows if r["reference"] == "true_pose")
    # No pass/fail target on drifted frames; the rows at step 1 carry none either at 16 px.
    assert not any("meets_target" in r for r in wm_rows)

    # Independent recomputation of the step-3 tracker row against the recorded poses: the same
    # held-out windows, the same rollout keys, generated frame k standing for step s + h + k - 1.
    ds = load_dataset(play_push_t16)
    held_out = train_test_split_episodes(ds.num_episodes, 0.5, 0)[1]
    h, k = wm.history, 3
    starts = choose_window_starts(ds.episode_lengths, h + 3, 4, 5, held_out)
    frames = np.stack([np.asarray(ds["frames"][s : s + h + 3]) for s in starts])
    actions = np.stack([np.asarray(ds["actions"][s : s + h + 2]) for s in starts])
    gen = recorded_rollout(wm, wparams, frames, actions, jax.random.key(5))
    assert gen.shape == (4, 3, *frames.shape[2:])
    pos, yaw = pose_errors(tracker.poses(tparams, gen[:, k - 1]),
                           np.asarray(ds["poses"][starts + h + k - 1]), tracker.periods)
    want = error_stats(np.asarray(pos)[:, 0], np.asarray(yaw)[:, 0])
    row = next(r for r in wm_rows if r["source"] == "world_model:step3"
               and r["reference"] == "true_pose" and r["method"] == "cnn_tracker")
    for key, value in want.items():
        assert row[key] == pytest.approx(value, rel=1e-5, abs=1e-6), key


def test_world_model_needs_data_and_positive_steps(models):
    tdir, wdir, _, _ = models
    with pytest.raises(SystemExit):
        ev.main(["--params", str(tdir), "--world-model", str(wdir)])
    with pytest.raises(SystemExit):
        ev.main(["--params", str(tdir), "--world-model", str(wdir), "--data", "x",
                 "--wm-steps", "0"])


def test_recorded_rollout_checks_shapes(models):
    _, _, _, (wm, wparams) = models
    h = wm.history
    with pytest.raises(ValueError, match="one action fewer"):
        recorded_rollout(wm, wparams, np.zeros((1, h + 2, 16, 16, 3), np.uint8),
                         np.zeros((1, h + 2, 2), np.float32), jax.random.key(0))
    with pytest.raises(ValueError, match=r"\[N, h\+T, H, W, C\]"):
        recorded_rollout(wm, wparams, np.zeros((h + 2, 16, 16, 3), np.uint8),
                         np.zeros((1, h + 1, 2), np.float32), jax.random.key(0))
