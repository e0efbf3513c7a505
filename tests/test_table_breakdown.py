"""eval/table_breakdown.py: success binned by the start's distance from the goal, read from
the simulator states the table records (bins by hand, several runs per start, bad input)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from scripts import load_script
from wpjax.sim import make_scene

bd = load_script("table_breakdown", "eval/table_breakdown.py")
THRESHOLDS = bd.THRESHOLDS_CM


def record(method, start, success, min_err=1.0, run=None):
    r = {"method": method, "source": method, "protocol": "closed_loop", "start": start,
         "min_err_cm": min_err, **{f"success_{t}cm": float(success) for t in THRESHOLDS}}
    if run is not None:
        r["run"] = run
    return r


@pytest.fixture(scope="module")
def table_doc():
    """Four starts at known offsets from the goal: (position cm, yaw rad) = (5, 0.5),
    (12, 1.5), (20, 2.5) and (5, -2.5) (its yaw error is 2.5)."""
    scene = make_scene("push_t", resolution=16)
    goal = np.asarray(scene.goal[0])
    offsets = [(0.05, 0.5), (0.12, 1.5), (0.20, 2.5), (0.05, -2.5)]
    qpos, qvel = [], []
    for d, yaw in offsets:
        pose = goal + np.array([d, 0.0, yaw])
        s = scene.state_from_poses(pose[None], np.array([0.2, 0.2]))
        qpos.append(np.asarray(s.qpos))
        qvel.append(np.asarray(s.qvel))
    starts = {"qpos": np.array(qpos).tolist(), "qvel": np.array(qvel).tolist(),
              "episode": [0, 1, 2, 3], "step": [5, 6, 7, 8], "resolution": 16, "seed": 7}
    return {"starts": starts,
            "per_start": [], "provenance": {"command": "test"}}


def test_start_errors_are_read_from_the_recorded_states(table_doc, tmp_path):
    pos, yaw = bd.start_errors(table_doc, tmp_path)
    np.testing.assert_allclose(pos, [5.0, 12.0, 20.0, 5.0], atol=1e-3)
    np.testing.assert_allclose(yaw, [0.5, 1.5, 2.5, 2.5], atol=1e-4)
    with pytest.raises(SystemExit, match="records no starts"):
        bd.start_errors({"per_start": []}, tmp_path)
    bad = {**table_doc["starts"], "qvel": table_doc["starts"]["qvel"][:2]}
    with pytest.raises(SystemExit, match="malformed"):
        bd.start_errors({"starts": bad}, tmp_path)


def test_bins_count_successes_runs_and_near_misses():
    yaw = np.array([0.5, 1.5, 2.5, 2.5])
    # start 0 succeeds; start 1 fails but came within 5 cm (a near miss); start 2 fails far
    # away; start 3 has two runs, one successful
    records = {0: [record("a", 0, True)], 1: [record("a", 1, False, min_err=3.0)],
               2: [record("a", 2, False, min_err=9.0)],
               3: [record("a", 3, True, run=0), record("a", 3, False, min_err=2.0, run=1)]}
    rows = bd.bin_rows(records, yaw, [0.0, 1.0, 2.0], "start_yaw_err_rad")
    assert [(r["lo"], r["hi"], r["starts"]) for r in rows] == [(0, 1, 1), (1, 2, 1), (2, None, 2)]
    assert [r["successes_5cm"] for r in rows] == [1.0, 0.0, 0.5]
    assert [r["success_5cm"] for r in rows] == [1.0, 0.0, 0.25]
    assert [r["near_miss_5cm"] for r in rows] == [0.0, 1.0, 0.5]
    empty = bd.bin_rows(records, yaw, [0.0, 3.0], "start_yaw_err_rad")[1]
    assert empty["starts"] == 0 and empty["success_5cm"] is None


def test_main_writes_both_breakdowns_and_refuses_bad_input(table_doc, tmp_path, capsys):
    doc = dict(table_doc, per_start=[record("a", s, s < 2) for s in range(4)])
    table, out = tmp_path / "t.json", tmp_path / "b.json"
    table.write_text(json.dumps(doc))
    bd.main(["--table", str(table), "--out", str(out)])
    rows = json.loads(out.read_text())["rows"]
    assert {r["by"] for r in rows} == {"start_yaw_err_rad", "start_pos_err_cm"}
    by_pos = [r for r in rows if r["by"] == "start_pos_err_cm"]
    assert [r["starts"] for r in by_pos] == [2, 1, 1]  # 5, 5 | 12 | 20 cm
    assert [r["successes_5cm"] for r in by_pos] == [1.0, 1.0, 0.0]
    assert json.loads(out.read_text())["source"]["provenance"] == {"command": "test"}
    for argv, match in ((["--yaw-edges", "1", "2"], "must start at 0"),
                        (["--pos-edges", "0", "10", "5"], "must start at 0 and increase"),
                        (["--methods", "b"], "not in the table"),
                        (["--protocol", "open_loop"], "not in the table")):
        with pytest.raises(SystemExit):
            bd.main(["--table", str(table), "--out", str(tmp_path / "x.json"), *argv])
        assert match in capsys.readouterr().err
    doc["per_start"].append(record("a", 7, True))  # a start the table does not record
    table.write_text(json.dumps(doc))
    with pytest.raises(SystemExit, match="has start 7"):
        bd.main(["--table", str(table), "--out", str(tmp_path / "x.json")])
    assert not (tmp_path / "x.json").exists()


def test_common_keeps_only_the_starts_every_method_finished(table_doc, tmp_path, capsys):
    # method a finished all four starts, b (a partial row) only the first two
    doc = dict(table_doc, per_start=[record("a", s, True) for s in range(4)]
               + [record("b", s, False) for s in range(2)])
    table, out = tmp_path / "t.json", tmp_path / "b.json"
    table.write_text(json.dumps(doc))
    bd.main(["--table", str(table), "--out", str(out), "--common"])
    got = json.loads(out.read_text())
    assert got["common_starts"] == [0, 1]
    by_pos = {r["method"]: r for r in got["rows"]
              if r["by"] == "start_pos_err_cm" and r["lo"] == 0}  # starts 0 (5 cm) and 3 (5 cm)
    assert by_pos["a"]["starts"] == 1 and by_pos["a"]["successes_5cm"] == 1.0  # start 3 gone
    assert by_pos["b"]["starts"] == 1 and by_pos["b"]["successes_5cm"] == 0.0
    bd.main(["--table", str(table), "--out", str(out)])
    full = json.loads(out.read_text())
    assert "common_starts" not in full
    assert [r["starts"] for r in full["rows"] if r["method"] == "a"
            and r["by"] == "start_pos_err_cm"] == [2, 1, 1]
    doc["per_start"] = [record("a", 0, True), record("b", 1, True)]  # nothing in common
    table.write_text(json.dumps(doc))
    with pytest.raises(SystemExit, match="no start is finished by all"):
        bd.main(["--table", str(table), "--out", str(tmp_path / "x.json"), "--common"])
