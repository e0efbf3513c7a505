"""eval/bench_planning.py runs at CPU-check sizes and writes its rows (timings are not checked:
the benchmark runs on the GPU)."""

from __future__ import annotations

import json
import os

import pytest

from scripts import load_script

bench = load_script("bench_planning", "eval/bench_planning.py")


@pytest.mark.slow  # ten timed MPC updates at the tiny budget: ~3.5 min on 2 CPU cores
def test_tiny_mpc_rows_only(tmp_path):
    out = tmp_path / "bench_planning.json"
    assert bench.main(["--tiny", "--only", "mpc", "--wm-num-steps", "1", "--out", str(out),
                       "--profile", str(tmp_path / "trace"), "--fast-variance"]) == 0
    doc = json.loads(out.read_text())
    assert doc["only"] == "mpc" and doc["xla_flags"] == os.environ.get("XLA_FLAGS", "")
    rows = doc["rows"]
    assert [(r["what"], r["batch"]) for r in rows] == [("mpc", 1), ("mpc", 2)]
    assert all(r["ms_per_update"] > 0 and r["window"] == 4 for r in rows)
    assert all(r["wm_num_steps"] == 1 for r in rows)  # one Euler step instead of the shipped 3
    assert all(r["fast_variance"] for r in rows)  # one-pass group-norm statistics
    assert rows[0]["meets_target"] in (True, False) and rows[1]["meets_target"] is None
    (prof,) = doc["profiles"]  # the one-problem update, profiled (no device events on a CPU)
    assert (prof["what"], prof["batch"]) == ("mpc", 1) and prof["kernels"] >= 0
    assert prof["denoiser_calls"] == rows[0]["iterations"] * 4 * 1
    assert prof["trace"].endswith("perfetto_trace.json.gz")


def test_bad_sampler_steps_exit_naming_the_flag(tmp_path):
    out = tmp_path / "bench_planning.json"
    with pytest.raises(SystemExit, match="--wm-num-steps.*num_steps"):
        bench.main(["--tiny", "--only", "mpc", "--wm-num-steps", "0", "--out", str(out)])
    assert not out.exists()
