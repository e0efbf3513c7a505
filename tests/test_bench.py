"""wpjax.bench: the kernel summary of a profiled run (a synthetic Perfetto trace with known
numbers, and a real CPU profile, which has no device events)."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import pytest

from wpjax.bench import kernel_summary, profile_run


def meta(pid, name):
    return {"ph": "M", "name": "process_name", "pid": pid, "args": {"name": name}}


def test_kernel_summary_counts_device_time_and_idle_gaps():
    trace = {"traceEvents": [
        meta(1, "/device:GPU:0"), meta(2, "/host:CPU"),
        {"ph": "X", "pid": 1, "name": "conv", "ts": 0, "dur": 10},
        {"ph": "X", "pid": 1, "name": "conv", "ts": 5, "dur": 10},  # overlaps the first
        {"ph": "X", "pid": 1, "name": "fusion", "ts": 30, "dur": 10},  # after a 15 us gap
        {"ph": "X", "pid": 2, "name": "host work", "ts": 0, "dur": 100},  # not a device's
        {"ph": "i", "pid": 1, "name": "marker", "ts": 3},  # no duration
    ]}  # fmt: skip
    s = kernel_summary(trace)
    assert s["kernels"] == 3 and s["kernel_us"] == 30.0
    assert s["busy_us"] == 25.0 and s["span_us"] == 40.0 and s["busy_frac"] == pytest.approx(0.625)
    assert [(r["name"], r["count"], r["total_us"]) for r in s["top"]] == [("conv", 2, 20.0),
                                                                          ("fusion", 1, 10.0)]
    assert s["top"][0]["frac"] == pytest.approx(2 / 3) and s["top"][0]["mean_us"] == 10.0
    assert kernel_summary(trace, top=1)["top"][0]["name"] == "conv"


def test_profile_run_on_the_cpu_has_no_device_events(tmp_path):
    f = jax.jit(lambda x: jnp.sin(x @ x).sum())
    x = jnp.ones((64, 64))
    f(x).block_until_ready()
    s = profile_run(lambda: f(x), str(tmp_path))
    assert s["trace"].endswith("perfetto_trace.json.gz") and s["wall_us"] > 0
    if jax.default_backend() == "cpu":
        assert s["kernels"] == 0 and s["top"] == [] and s["busy_frac"] is None


def test_bench_world_model_profiles_its_generate_rows(tmp_path):
    from scripts import load_script

    bwm = load_script("bench_world_model", "eval/bench_world_model.py")
    out = tmp_path / "bwm.json"
    bwm.main(["--tiny", "--batches", "2", "--what", "generate", "--dtypes", "float32",
              "--repeats", "1", "--profile", str(tmp_path / "prof"), "--out", str(out)])
    doc = json.loads(out.read_text())
    (prof,) = doc["profiles"]
    assert (prof["what"], prof["batch"], prof["dtype"]) == ("generate", 2, "float32")
    assert prof["kernels"] >= 0 and prof["trace"].endswith("perfetto_trace.json.gz")
    assert all("profile" not in r for r in doc["rows"])  # beside the rows, not in them
