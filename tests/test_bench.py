"""wpjax.bench: the kernel summary of a profiled run (a synthetic Perfetto trace with known
numbers, and a real CPU profile, which has no device events)."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import pytest

from wpjax.bench import kernel_kind, kernel_summary, profile_run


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
    import signal

    from scripts import load_script

    bwm = load_script("bench_world_model", "eval/bench_world_model.py")
    out = tmp_path / "bwm.json"
    before = signal.getsignal(signal.SIGTERM)
    bwm.main(["--tiny", "--batches", "2", "--what", "generate", "--dtypes", "float32",
              "--repeats", "1", "--profile", str(tmp_path / "prof"), "--out", str(out)])
    assert signal.getsignal(signal.SIGTERM) == before  # its time-limit handler is gone again
    doc = json.loads(out.read_text())
    (prof,) = doc["profiles"]
    assert (prof["what"], prof["batch"], prof["dtype"]) == ("generate", 2, "float32")
    assert prof["kernels"] >= 0 and prof["trace"].endswith("perfetto_trace.json.gz")
    assert all("profile" not in r for r in doc["rows"])  # beside the rows, not in them


def test_kernel_kinds_group_gpu_kernel_names():
    names = {
        "sm90_xmma_fprop_implicit_gemm_bf16bf16_bf16f32_f32_nhwckrsc_nhwc_tilesize128x64x32"
        "_warpgroupsize1x1x1_g1_execute_segment_k_off_kernel__5x_cudnn": "convolution",
        "nvjet_sm90_tst_64x192_64x6_1x2_h_ssched_bz_bias_TNN": "matmul",
        "void nhwcAddPaddingKernel<__nv_bfloat16, __nv_bfloat16, float, true, "
        "(cudnnKernelDataType_t)0>(int, __nv_bfloat16 const*, cudnn::reduced_divisor)": "padding",
        "input_reduce_fusion_84": "reduce fusion",
        "input_add_reduce_fusion_2": "reduce fusion",
        "input_concatenate_fusion_12": "concatenate",
        "wrapped_convert": "convert",
        "loop_convert_fusion_62": "convert",
        "wrapped_transpose_3": "copy",
        "loop_multiply_fusion_33": "elementwise fusion",
        "sort_4_1": "other",
    }  # fmt: skip
    assert {n: kernel_kind(n) for n in names} == names
    trace = {"traceEvents": [meta(1, "/device:GPU:0")] + [
        {"ph": "X", "pid": 1, "name": n, "ts": 10 * i, "dur": d}
        for i, (n, d) in enumerate([("input_reduce_fusion_1", 2), ("input_reduce_fusion_2", 4),
                                    ("loop_add_fusion", 3), ("cudnn_conv", 1)])]}  # fmt: skip
    kinds = {r["kind"]: (r["count"], r["total_us"]) for r in kernel_summary(trace)["kinds"]}
    assert kinds == {"reduce fusion": (2, 6.0), "elementwise fusion": (1, 3.0),
                     "convolution": (1, 1.0)}  # fmt: skip
    assert [r["kind"] for r in kernel_summary(trace)["kinds"]][0] == "reduce fusion"
    assert sum(r["frac"] for r in kernel_summary(trace)["kinds"]) == pytest.approx(1.0)


def test_profile_summary_finds_the_traces_and_divides_by_the_calls(tmp_path):
    import gzip

    from scripts import load_script

    ps = load_script("profile_summary", "eval/profile_summary.py")
    events = [meta(1, "/device:GPU:0")] + [
        {"ph": "X", "pid": 1, "name": n, "ts": 10 * i, "dur": 2}
        for i, n in enumerate(["input_reduce_fusion", "loop_add_fusion"] * 4)]  # fmt: skip
    recorded = "runs/profile/mpc/plugins/profile/2026_12_24_22_24_01/perfetto_trace.json.gz"
    where = tmp_path / "unpacked" / recorded.removeprefix("runs/")
    where.parent.mkdir(parents=True)
    with gzip.open(where, "wt") as f:
        json.dump({"traceEvents": events}, f)
    bench = tmp_path / "bench_mpc_profile.json"
    bench.write_text(json.dumps({
        "provenance": {"device": "gpu: test"},
        "rows": [{"what": "mpc", "batch": 1, "ms_per_update": 5.0}],
        "profiles": [{"what": "mpc", "batch": 1, "kernels": 8, "denoiser_calls": 4,
                      "trace": recorded}]}))  # fmt: skip
    out = tmp_path / "profile.json"
    assert ps.main([str(bench), "--traces", str(tmp_path / "unpacked"), "--out", str(out),
                    "--call", "bash scripts/gpu_jobs.sh $OUT 320 profile"]) == 0
    doc = json.loads(out.read_text())
    assert doc["sources"][0]["call"] == "bash scripts/gpu_jobs.sh $OUT 320 profile"
    (row,) = doc["rows"]
    assert row["kernels_per_call"] == 2.0 and row["device_us_per_call"] == 4.0
    assert {k["kind"]: k["per_call"] for k in row["kinds"]} == {"reduce fusion": 1.0,
                                                               "elementwise fusion": 1.0}
    assert row["timing"]["ms_per_update"] == 5.0
    assert doc["sources"][0]["provenance"]["device"] == "gpu: test"
    # a trace that is not there, or not the recorded one, is an error naming it; no output
    empty, bad = tmp_path / "empty", tmp_path / "bad.json"
    empty.mkdir()
    with pytest.raises(SystemExit, match="ends like"):
        ps.main([str(bench), "--traces", str(empty), "--out", str(bad)])
    other = json.loads(bench.read_text())
    other["profiles"][0]["kernels"] = 9
    bench.write_text(json.dumps(other))
    with pytest.raises(SystemExit, match="recorded 9"):
        ps.main([str(bench), "--traces", str(tmp_path / "unpacked"), "--out", str(bad)])
    assert not bad.exists()
    # without --traces: the kinds the benchmark JSON holds (a run since kinds are counted)
    with pytest.raises(SystemExit, match="predates kernel kinds"):
        ps.main([str(bench), "--out", str(bad)])
    with gzip.open(where, "rt") as f:
        summary = kernel_summary(json.load(f))
    other["profiles"][0] |= summary
    bench.write_text(json.dumps(other))
    assert ps.main([str(bench), "--out", str(out)]) == 0
    assert json.loads(out.read_text())["rows"][0]["kinds"] == row["kinds"]


def test_mpc_sweep_summary_orders_the_variants_and_refuses_a_mixed_sweep(tmp_path):
    from scripts import load_script

    ms = load_script("mpc_sweep_summary", "eval/mpc_sweep_summary.py")

    def bench(variant, ms_per_update, steps=3, device="gpu: H100 x1", out=None):
        f = tmp_path / f"bench_mpc_{variant}.json"
        cmd = f"python eval/bench_planning.py --only mpc --out {out or 'runs/mpcsweep/' + f.name}"
        f.write_text(json.dumps({
            "provenance": {"command": cmd, "git_commit": "abc", "device": device},
            "rows": [{"what": "mpc", "batch": 1, "ms_per_update": ms_per_update,
                      "compile_s": 9.0, "samples": 16, "iterations": 10, "window": 4,
                      "target_ms": 50.0, "meets_target": ms_per_update <= 50,
                      "wm_num_steps": steps, "fast_variance": False}],
            "xla_flags": ""}))  # fmt: skip
        return f

    files = [bench("euler1", 80.0, steps=1), bench("base", 240.0),
             bench("fastvar", 200.0, out="/abs/out/bench_mpc_fastvar.json")]
    out = tmp_path / "sweep.json"
    assert ms.main([*map(str, files), "--out", str(out), "--note", "fastvar: by hand"]) == 0
    doc = json.loads(out.read_text())
    assert [r["variant"] for r in doc["rows"]] == ["base", "euler1", "fastvar"]
    base, euler1, _ = doc["rows"]
    assert base["sequential_denoiser_calls"] == 120 and euler1["sequential_denoiser_calls"] == 40
    assert euler1["vs_base"] == pytest.approx(1 / 3)
    assert doc["measured_on"] == {"device": "gpu: H100 x1", "git_commit": "abc"}
    assert doc["note"] == "fastvar: by hand"
    cmds = {s["variant"]: s["command"] for s in doc["sources"]}
    assert cmds["fastvar"].endswith("--out $OUT/bench_mpc_fastvar.json")  # no machine path
    assert "/abs/out" not in out.read_text()
    # a variant from another machine kind is not one sweep: refused, nothing written
    other = tmp_path / "b"
    other.mkdir()
    odd = bench("iters3", 70.0, device="gpu: H200 x1").rename(other / "bench_mpc_iters3.json")
    with pytest.raises(SystemExit, match="bench_mpc_iters3.json: device 'gpu: H200 x1'"):
        ms.main([str(files[1]), str(odd), "--out", str(tmp_path / "mixed.json")])
    assert not (tmp_path / "mixed.json").exists()
    with pytest.raises(SystemExit, match="no provenance or no one-problem mpc row"):
        ms.main([str(tmp_path / "sweep.json"), "--out", str(tmp_path / "x.json")])
    # a --mpc-variants file: its rows name their variants, beside a one-variant file
    many = json.loads(files[1].read_text())
    many["rows"] = [dict(many["rows"][0], variant="iters3", iterations=3),
                    dict(many["rows"][0], variant="window2", window=2)]  # fmt: skip
    group = tmp_path / "b" / "bench_mpc_variants_0101.json"
    group.write_text(json.dumps(many))
    assert ms.main([str(files[1]), str(group), "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert [(r["variant"], r["sequential_denoiser_calls"]) for r in doc["rows"]] == [
        ("base", 120), ("iters3", 36), ("window2", 60)]
    many["rows"][1]["variant"] = "window3"
    group.write_text(json.dumps(many))
    with pytest.raises(SystemExit, match="unknown variant 'window3'"):
        ms.main([str(group), "--out", str(tmp_path / "y.json")])
    odd_name = tmp_path / "b" / "other.json"  # one unnamed row: the file must name it
    odd_name.write_text(files[1].read_text())
    with pytest.raises(SystemExit, match="expected bench_mpc_<variant>.json"):
        ms.main([str(odd_name), "--out", str(tmp_path / "y.json")])
    with pytest.raises(SystemExit, match="variant base given twice"):
        ms.main([str(files[1]), str(files[1]), "--out", str(tmp_path / "y.json")])
