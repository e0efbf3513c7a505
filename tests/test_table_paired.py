"""eval/table_paired.py: the paired comparison of the push-T table's methods on the starts
they share (the exact sign test by hand, partial rows, several runs per start, bad input)."""

from __future__ import annotations

import json
import math

import pytest

from scripts import load_script

paired = load_script("table_paired", "eval/table_paired.py")


def record(method, start, success, yaw=0.1, err=1.0, min_err=1.0, run=None,
           protocol="closed_loop"):  # fmt: skip
    r = {"method": method, "source": method, "protocol": protocol, "start": start,
         "final_yaw_err_rad": yaw, "final_err_cm": err, "min_err_cm": min_err,
         **{f"success_{t}cm": float(success) for t in paired.THRESHOLDS_CM}}  # fmt: skip
    if run is not None:
        r["run"] = run
    return r


def test_sign_test_by_hand():
    # 16 against 2: 2 * (C(18,0) + C(18,1) + C(18,2)) / 2^18
    assert paired.sign_test_p(16, 2) == pytest.approx(2 * (1 + 18 + 153) / 2**18)
    assert paired.sign_test_p(2, 16) == paired.sign_test_p(16, 2)
    assert paired.sign_test_p(0, 0) == 1.0
    assert paired.sign_test_p(3, 3) == 1.0  # an even split
    assert paired.sign_test_p(5, 0) == pytest.approx(2 / 32)
    assert paired.sign_test_p(10, 9) == pytest.approx(1.0)
    assert paired.sign_test_p(30, 10) == pytest.approx(
        2 * sum(math.comb(40, i) for i in range(11)) / 2**40)


def test_compare_pairs_on_the_shared_starts_only():
    # a: 10 starts, succeeds on 0-5; b: only starts 0-5 have run (a partial row) and it
    # succeeds on 4-5 only, with larger yaw errors and never within 5 cm on its failures
    per = [record("a", s, s < 6, yaw=0.1) for s in range(10)]
    per += [record("b", s, s >= 4, yaw=2.0, min_err=1.0 if s >= 4 else 8.0) for s in range(6)]
    per += [record("a", 0, False, protocol="world_model")]  # another protocol: ignored
    rows = paired.compare({"per_start": per}, "a", "b", "closed_loop")
    assert [r["threshold_cm"] for r in rows] == [2.5, 5.0, 7.5, 10.0]
    r = rows[1]
    assert r["starts"] == 6 and r["success_a"] == 1.0 and r["success_b"] == pytest.approx(1 / 3)
    assert (r["only_a"], r["only_b"], r["ties"]) == (4, 0, 2)
    assert r["sign_test_p"] == pytest.approx(2 / 16)
    assert r["final_yaw_err_median_a"] == pytest.approx(0.1)
    assert r["final_yaw_err_median_b"] == pytest.approx(2.0)
    assert r["reached_5cm_a"] == 1.0 and r["reached_5cm_b"] == pytest.approx(1 / 3)
    with pytest.raises(ValueError, match="no start in common"):
        paired.compare({"per_start": per}, "a", "b", "open_loop")


def test_several_runs_per_start_compare_by_their_share_of_successes():
    # a: 2 of 3 runs succeed on start 0, 0 of 3 on start 1; b: 1 of 3 on both
    per = [record("a", 0, k < 2, run=k) for k in range(3)]
    per += [record("a", 1, False, run=k) for k in range(3)]
    per += [record("b", s, k == 0, run=k) for s in (0, 1) for k in range(3)]
    r = paired.compare({"per_start": per}, "a", "b", "closed_loop")[0]
    assert r["starts"] == 2
    assert r["success_a"] == pytest.approx(1 / 3) and r["success_b"] == pytest.approx(1 / 3)
    assert (r["only_a"], r["only_b"], r["ties"]) == (1, 1, 0)


def test_cli_writes_rows_and_rejects_bad_input(tmp_path, capsys):
    per = [record("a", s, s < 6) for s in range(10)] + [record("b", s, s < 2) for s in range(10)]
    per += [record("c", s, True) for s in range(3)]
    table = tmp_path / "table.json"
    table.write_text(json.dumps({"provenance": {"command": "x"}, "per_start": per}))
    out = tmp_path / "res" / "paired.json"
    paired.main(["--table", str(table), "--out", str(out)])
    doc = json.loads(out.read_text())
    pairs = {(r["method_a"], r["method_b"]) for r in doc["rows"]}
    assert pairs == {("a", "b"), ("a", "c"), ("b", "c")}
    assert doc["source"]["provenance"] == {"command": "x"}
    assert "provenance" in doc and "sign_test_p" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="no table at"):
        paired.main(["--table", str(tmp_path / "missing.json"), "--out", str(out)])
    broken = tmp_path / "broken.json"
    broken.write_text("{")
    with pytest.raises(SystemExit, match="not valid JSON"):
        paired.main(["--table", str(broken), "--out", str(out)])
    broken.write_text("{}")
    with pytest.raises(SystemExit, match="no per_start list"):
        paired.main(["--table", str(broken), "--out", str(out)])
    with pytest.raises(SystemExit):
        paired.main(["--table", str(table), "--methods", "a", "zz", "--out", str(out)])
    assert "not in the table" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        paired.main(["--table", str(table), "--protocol", "open_loop", "--out", str(out)])
    assert "--protocol 'open_loop' is not in the table" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        paired.main(["--table", str(table), "--methods", "a", "--out", str(out)])


def test_default_out_keeps_the_protocols_apart():
    closed = paired.default_out("push_t_table_paired", "closed_loop")
    wm = paired.default_out("push_t_table_paired", "world_model")
    assert closed.name == "push_t_table_paired.json"
    assert wm.name == "push_t_table_paired_world_model.json" and wm.parent == closed.parent
    assert closed.parent.relative_to(paired.ROOT).as_posix() == "eval/results"
