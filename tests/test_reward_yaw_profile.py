"""eval/reward_yaw_profile.py: the spurious-optimum statistics on known profiles, and a tiny
run on the shipped rewards (the geometric reward must peak at the goal yaw and nowhere else)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from scripts import load_script

profile = load_script("reward_yaw_profile", "eval/reward_yaw_profile.py")


def test_profile_stats_on_known_profiles():
    offsets = np.linspace(-np.pi, np.pi, 73)
    single = np.cos(offsets) + 2.0  # one peak at the goal yaw
    # a second peak at +2 rad, half as high above the minimum as the goal's
    double = np.exp(-(offsets**2) / 0.1) + 0.5 * np.exp(-((offsets - 2.0) ** 2) / 0.1)
    shifted = np.cos(offsets - 1.0)  # the best yaw is 1 rad off
    s = profile.profile_stats(offsets, np.stack([single, double, shifted]), margin=0.5)
    assert s["argmax_offset_median"] == pytest.approx(0.0, abs=1e-9)
    assert s["argmax_within_0.3rad"] == pytest.approx(2 / 3)
    # double's second peak and shifted's only one are local maxima beyond the margin
    assert s["spurious_frac"] == pytest.approx(2 / 3)
    assert s["spurious_offset_median"] == pytest.approx((2.0 + 1.0) / 2, abs=0.05)
    # relative heights: single 0, double 0.5, shifted (1 + 1) / (cos 1 + 1) = 1.30
    rel = profile.profile_stats(offsets, shifted[None], margin=0.5)["spurious_rel_median"]
    assert rel == pytest.approx(2 / (np.cos(1.0) + 1), abs=0.01)
    assert s["spurious_rel_median"] == pytest.approx(0.5, abs=0.02)
    none = profile.profile_stats(offsets, single[None], margin=0.5)
    assert none["spurious_frac"] == 0.0 and none["spurious_offset_median"] is None
    assert none["trap_depth_median"] == 0.0 and none["trap_frac_0.1"] == 0.0


def test_trap_depth_tells_a_second_hill_from_a_wiggle():
    offsets = np.linspace(-np.pi, np.pi, 73)
    hill = np.exp(-(offsets**2) / 0.1) + 0.5 * np.exp(-((offsets - 2.0) ** 2) / 0.1)
    # a slope down from the goal (about 0.03 a grid step there) with one value 0.05 higher at
    # 1.5 rad: a local maximum, but only about 0.02 above the way to higher ground; no trap
    wiggle = np.cos(offsets / 2)
    wiggle[np.argmin(np.abs(offsets - 1.5))] += 0.05
    s = profile.per_start_stats(offsets, np.stack([hill, wiggle]), margin=0.5)
    assert np.isfinite(s["spurious_offset"]).all()  # both have a spurious local maximum
    lo = wiggle.min()
    assert s["trap_depth"][0] == pytest.approx(0.5, abs=0.01)  # down to ~0 between the hills
    assert 0 < s["trap_depth"][1] < 0.03 / (wiggle.max() - lo)
    rows = profile.profile_stats(offsets, np.stack([hill, wiggle]), margin=0.5)
    assert rows["trap_frac_0.1"] == 0.5
    # the descent, by hand: from 3 down to 1, then up to 4 one way; down to 0 the other way
    assert profile.descent(np.array([4.0, 1.0, 3.0, 0.0, 2.0]), 2) == 2.0
    assert profile.descent(np.array([4.0, 1.0, 3.0, 0.0, 2.0]), 0) == 0.0


def test_shift_stats_in_the_yaw_profiles_units():
    offsets = np.linspace(-np.pi, np.pi, 73)
    yaw = np.stack([np.cos(offsets), np.cos(offsets)])  # goal 1, lowest -1: range 2
    # start 0 loses 0.5 at 1 cm and 1.0 at 5 cm (a mean over 4 directions); start 1 cannot
    # see a shift at all
    shifted = np.stack([np.stack([np.full(4, 0.0), [0.0, -0.5, 0.5, -1.0]]),
                        np.ones((2, 4))])  # fmt: skip
    s = profile.shift_stats(offsets, yaw, shifted, [1.0, 5.0])
    np.testing.assert_allclose(s["shift_drop_1cm"], [0.5, 0.0], atol=1e-12)
    np.testing.assert_allclose(s["shift_drop_5cm"], [0.625, 0.0], atol=1e-12)
    expected = (1 - np.cos(0.3)) / 2  # interpolated on the 73-point grid
    np.testing.assert_allclose(s["yaw_drop_0.3rad"], expected, rtol=0.05)
    moves = profile.shift_moves([1.0, 5.0], 4)
    assert moves.shape == (8, 3) and np.all(moves[:, 2] == 0)
    np.testing.assert_allclose(np.linalg.norm(moves[:, :2], axis=1), [0.01] * 4 + [0.05] * 4)


def test_tiny_run_on_the_shipped_rewards(tmp_path):
    from wpjax.data.generate import generate_play

    data = generate_play("push_t", tmp_path / "play", hours=40 * 2 * 0.18 / 3600, seed=3,
                         envs=2, chunk=40, progress=False)  # fmt: skip
    out = tmp_path / "res" / "reward_yaw_profile.json"
    assert profile.main(["--data", str(data), "--rewards", "geometric", "progress",
                         "--num-starts", "1", "--offsets", "13", "--radii", "2.5", "10",
                         "--directions", "4", "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    rows = {r["reward"]: r for r in doc["rows"]}
    assert set(rows) == {"geometric", "progress"}
    g = rows["geometric"]
    assert g["argmax_offset_median"] == 0.0 and g["spurious_frac"] == 0.0
    # the pose tracker sees a 10 cm miss, and more than a 2.5 cm one
    assert g["shift_drop_10cm_median"] > g["shift_drop_2.5cm_median"] > 0
    assert np.isfinite(rows["progress"]["yaw_drop_0.3rad_median"])
    assert doc["shifts"] == {"radii_cm": [2.5, 10.0], "directions": 4}
    assert rows["progress"]["argmax_within_0.3rad"] == 1.0
    assert len(doc["profiles"]["progress"]["median_scaled"]) == 13
    g_start = [r for r in doc["per_start"] if r["reward"] == "geometric"]
    assert len(g_start) == 1 and g_start[0]["spurious_offset"] is None
    assert g_start[0]["argmax_offset"] == 0.0
    assert (out.parent / "figures" / "reward_yaw_profile.png").is_file()
    # the T at the start's position: the yaw profile only
    at = tmp_path / "res" / "at_start.json"
    assert profile.main(["--data", str(data), "--rewards", "geometric", "pixels_masked",
                         "--num-starts", "1", "--offsets", "13", "--at", "start",
                         "--out", str(at)]) == 0
    doc = json.loads(at.read_text())
    assert doc["at"] == "start" and doc["shifts"] is None
    row, pixels = doc["rows"]
    assert row["argmax_offset_median"] <= 0.6 and not any("drop" in k for k in row)
    assert pixels["reward"] == "pixels_masked" and set(doc["checkpoints"]) == {"geometric"}
    # the same start from a table's starts record: its frame rendered from the recorded state
    # is the dataset's, so every number agrees with the run on the data
    table = load_script("push_t_table", "eval/push_t_table.py")
    from wpjax.agent import tasks
    from wpjax.data import load_dataset

    starts = tasks.held_out_starts(load_dataset(data), 1, 7, 4)
    rec = tmp_path / "table.json"
    rec.write_text(json.dumps(dict(config=dict(held_out_fraction=0.1, split_seed=0),
                                   starts=table.starts_record(starts, 64))))  # fmt: skip
    again = tmp_path / "res" / "again.json"
    assert profile.main(["--starts-from", str(rec), "--rewards", "geometric", "pixels_masked",
                         "--num-starts", "1", "--offsets", "13", "--at", "start",
                         "--out", str(again)]) == 0
    doc2 = json.loads(again.read_text())
    assert doc2["rows"] == doc["rows"] and doc2["starts"]["states"] == "recorded"
    assert [r["episode"] for r in doc2["per_start"]] == [r["episode"] for r in doc["per_start"]]
    npz = tasks.save_starts(tmp_path / "starts.npz", starts, held_out_fraction=0.1, split_seed=0)
    assert profile.main(["--starts-from", str(npz), "--rewards", "geometric", "pixels_masked",
                         "--num-starts", "1", "--offsets", "13", "--at", "start",
                         "--out", str(again)]) == 0
    assert json.loads(again.read_text())["rows"] == doc["rows"]  # a start file: the same
    with pytest.raises(SystemExit, match="fewer than --num-starts 2"):
        profile.main(["--starts-from", str(rec), "--num-starts", "2", "--out", str(again)])
    with pytest.raises(SystemExit, match="seed 7, not --start-seed 8"):
        profile.main(["--starts-from", str(rec), "--start-seed", "8", "--out", str(again)])
    with pytest.raises(SystemExit):  # one source of starts, not both
        profile.main(["--data", str(data), "--starts-from", str(rec), "--out", str(again)])
    with pytest.raises(SystemExit):
        profile.main(["--data", str(data), "--offsets", "3", "--out", str(out)])
    with pytest.raises(SystemExit):
        profile.main(["--data", str(data), "--radii", "0", "--out", str(out)])
