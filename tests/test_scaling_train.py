"""eval/scaling_train.py: the device-limited environments, its arguments, and (slow) a CPU run
on virtual devices end to end."""

from __future__ import annotations

import json

import pytest

from scripts import load_script

scaling = load_script("scaling_train", "eval/scaling_train.py")


def test_each_run_sees_only_its_devices(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false "
                                    "--xla_force_host_platform_device_count=8")  # fmt: skip
    cpu = scaling.device_env(2, "cpu")
    assert cpu["JAX_PLATFORMS"] == "cpu"
    flags = cpu["XLA_FLAGS"].split()
    assert "--xla_force_host_platform_device_count=2" in flags
    assert "--xla_force_host_platform_device_count=8" not in flags
    assert "--xla_cpu_use_fusion_emitters=false" in flags  # other flags are kept
    gpu = scaling.device_env(3, "gpu")
    assert gpu["CUDA_VISIBLE_DEVICES"] == "0,1,2"
    assert "device_count" not in gpu["XLA_FLAGS"]
    assert str(scaling.ROOT) in gpu["PYTHONPATH"].split(":")


def test_arguments():
    args = scaling.parse_args(["--data", "d", "--devices", "4", "2", "--backend", "cpu"])
    assert args.devices == [1, 2, 4]  # the one-device reference is always run, first
    with pytest.raises(SystemExit):
        scaling.parse_args(["--data", "d", "--steps", "10", "--warmup", "10"])
    with pytest.raises(SystemExit):
        scaling.parse_args(["--data", "d", "--devices", "0"])
    assert scaling.relative_gap([1.0, 2.0], [1.0, 2.2]) == pytest.approx(0.1)


@pytest.mark.slow  # four trainer processes: ~4 min on 2 CPU cores
def test_tiny_run_on_two_virtual_devices(play_push_t16, tmp_path):
    out = tmp_path / "scaling.json"
    scaling.main(["--data", play_push_t16, "--config", "configs/world_model_tiny.py",
                  "--devices", "2", "--per-device-batch", "2", "--steps", "8", "--warmup", "2",
                  "--log-every", "2", "--match-steps", "3", "--backend", "cpu",
                  "--work", str(tmp_path / "work"), "--out", str(out)])  # fmt: skip
    doc = json.loads(out.read_text())
    rows = {(r["what"], r["devices"]): r for r in doc["rows"]}
    assert set(rows) == {("scaling", 1), ("scaling", 2), ("loss_match", 2)}
    assert rows[("scaling", 2)]["global_batch"] == 4 and rows[("scaling", 1)]["global_batch"] == 2
    assert rows[("scaling", 1)]["scaling_efficiency"] == 1.0
    assert rows[("scaling", 2)]["windows_per_s"] > 0
    match = rows[("loss_match", 2)]
    assert match["max_rel_loss_diff"] < 1e-4 and match["max_rel_grad_norm_diff"] < 1e-3
    assert len(doc["loss_match_curves"]["1"]) == len(doc["loss_match_curves"]["2"]) == 3
