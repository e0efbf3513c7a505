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


@pytest.mark.slow  # three variants x (compile + ten timed updates) at the tiny budget, one set-up
def test_mpc_variants_run_in_one_process_and_name_their_rows(tmp_path):
    out = tmp_path / "bench_mpc_variants.json"
    assert bench.main(["--tiny", "--only", "mpc", "--batch", "1", "--mpc-variants", "base",
                       "euler1_window2_fastvar", "lean3_euler1", "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    base, cheap, lean = doc["rows"]
    assert (base["variant"], cheap["variant"]) == ("base", "euler1_window2_fastvar")
    assert (base["wm_num_steps"], base["window"], base["fast_variance"]) == (3, 4, False)
    assert (cheap["wm_num_steps"], cheap["window"], cheap["fast_variance"]) == (1, 2, True)
    assert base["tracking_network"] == cheap["tracking_network"] == {"network": "world_model"}
    # a leaner network of its own, random weights (timed only)
    net = lean["tracking_network"]
    assert (net["network"], net["levels"], net["res_blocks"]) == ("own", [64, 64, 64], 1)
    assert net["weights"] == "random (timing only)" and 0 < net["params"] < 4_405_891
    assert (lean["wm_num_steps"], lean["window"]) == (1, 4)
    assert doc["setup_s"] > 0 and all(r["ms_per_update"] > 0 for r in doc["rows"])


@pytest.mark.parametrize("argv, match", [
    (["--mpc-variants", "base"], "needs --only mpc"),
    (["--only", "mpc", "--mpc-variants", "base", "base"], "named twice"),
    (["--only", "mpc", "--mpc-variants", "base", "--profile", "p"], "one variant at a time"),
    (["--only", "mpc", "--mpc-variants", "window3"], "invalid choice"),
    (["--only", "mpc", "--mpc-variants", "lean3", "--mpc-world-model", "w"],
     "gives one already"),
])  # fmt: skip
def test_bad_mpc_variants_are_named(tmp_path, capsys, argv, match):
    with pytest.raises(SystemExit):
        bench.parse_args(["--tiny", *argv, "--out", str(tmp_path / "x.json")])
    assert match in capsys.readouterr().err
