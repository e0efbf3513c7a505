"""The world-model training script end to end on a tiny play dataset, resume, and sharding."""

import importlib.util
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest
from PIL import Image

from wpjax import checkpoint as ck
from wpjax import config as C
from wpjax.data import DatasetError
from wpjax.runs import read_split
from wpjax.world_model import WorldModel

ROOT = Path(__file__).resolve().parent.parent
TINY = str(ROOT / "configs" / "world_model_tiny.py")


def load_script():
    spec = importlib.util.spec_from_file_location(
        "train_world_model", ROOT / "train" / "world_model.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


script = load_script()


@pytest.fixture(scope="module")
def data(play_push_t16):
    return play_push_t16  # tiny_play.py: 2 episodes (one trained on, one held out), 16×16


def run(data, out, *overrides, resume=False):
    argv = ["--config", TINY, "--data", data, "--out", str(out), *overrides]
    return script.main(argv + (["--resume"] if resume else []))


def final_params(out):
    cfg = C.load_json(script.tl.WorldModelTrainConfig, out / "config.json")
    _, like = WorldModel.create(cfg.model, jax.random.key(0, impl="unsafe_rbg"))
    return ck.load_params(out / "params", like)


def test_read_split_names_what_is_wrong(tmp_path):
    (tmp_path / "split.json").write_text('{"train_episodes": [0]}')
    with pytest.raises(DatasetError, match="split.json: not a readable split.json.*dataset"):
        read_split(tmp_path / "split.json")
    (tmp_path / "split.json").write_text('{"dataset": "/elsewhere/play"}')  # older runs
    assert read_split(tmp_path / "split.json")[1] == Path("/elsewhere/play")


def test_trains_writes_everything_and_resumes_identically(data, tmp_path):
    a = tmp_path / "a"
    assert run(data, a) == 0
    cfg = C.load_json(script.tl.WorldModelTrainConfig, a / "config.json")
    assert cfg == C.load_config(TINY)
    split = json.loads((a / "split.json").read_text())
    assert len(split["train_episodes"]) == len(split["held_out_episodes"]) == 1
    assert set(split["train_episodes"]).isdisjoint(split["held_out_episodes"])
    # the dataset is named relative to the run directory (no machine's absolute path)
    assert not Path(split["dataset"]).is_absolute()
    assert read_split(a / "split.json")[1].resolve() == Path(data).resolve()
    log = [json.loads(x) for x in (a / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [1, 2, 3, 4]
    assert {"loss", "grad_norm", "lr", "steps_per_s", "elapsed_s"} <= set(log[0])
    assert "held_out_loss" in log[1] and "held_out_loss" in log[3]
    assert all(np.isfinite(r["loss"]) for r in log) and log[0]["lr"] == 0.0  # warm-up from 0
    png = a / "samples" / "step_0000004.png"
    image = np.asarray(Image.open(png))  # 2 rows of h + sample_steps = 6 frames, scaled x4
    assert image.shape == ((2 * 16 + 2) * 4, 6 * 17 * 4, 3)
    assert ck.Checkpointer(a / "checkpoints").steps() == [2, 4]
    params_a = final_params(a)

    # the same run, interrupted after 2 steps (in a fresh out dir), then resumed
    b = tmp_path / "b"
    run(data, b, "train.steps=2")
    assert ck.Checkpointer(b / "checkpoints").steps() == [2]
    run(data, b, "train.steps=4", resume=True)
    for x, y in zip(jax.tree.leaves(params_a), jax.tree.leaves(final_params(b)), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    log_b = [json.loads(x) for x in (b / "metrics.jsonl").read_text().splitlines()]
    assert [r["loss"] for r in log_b] == [r["loss"] for r in log]
    assert C.load_json(script.tl.WorldModelTrainConfig, b / "config.json").train.steps == 4

    # resuming with a different model, optimiser or data setting is refused
    with pytest.raises(C.ConfigError, match=r"cannot resume with a different optim.lr"):
        run(data, b, "optim.lr=0.5")
    # a time budget that is already spent: stops at once, still checkpoints and exports
    c = tmp_path / "c"
    run(data, c, "train.max_minutes=0")
    assert ck.Checkpointer(c / "checkpoints").steps() == [0] and (c / "params").is_dir()


@pytest.mark.parametrize(
    "override, error, match",
    [
        ("data.resolution=32", DatasetError, r"frames are 16x16 pixels.*data.resolution=32"),
        ("model.denoiser.frame_channels=6", DatasetError, r"3 channels.*frame_channels=6"),
        ("model.denoiser.action_dim=3", DatasetError, r"2 dimensions.*action_dim=3"),
        ("model.denoiser.levels=8,8,8,8,8,8", C.ConfigError, r"divisible by 2\^\(levels - 1\)"),
        ("train.stepz=3", C.ConfigError, r"unknown config key 'train.stepz'.*train.steps"),
        ("data.sample_steps=30", DatasetError, r"no held-out sample .* window of 32 steps"),
        ("train.batch_size=0", C.ConfigError, r"train.batch_size=0: batch_size must be >= 1"),
    ],
)
def test_mismatched_dataset_or_config_is_a_clear_error(data, tmp_path, override, error, match):
    with pytest.raises(error, match=match):
        run(data, tmp_path / "run", override)


def test_distils_a_teacher_into_a_one_step_model(data, tmp_path):
    """``teacher=`` trains a 1-step model to reproduce a checkpoint's 3-step frames: it starts
    from the teacher's parameters, logs the distillation loss, and exports a model whose
    config samples in one step; a teacher of other sizes is a clear error."""
    teacher = tmp_path / "teacher"
    assert run(data, teacher, "train.steps=2") == 0
    student = tmp_path / "student"
    over = [f"teacher={teacher / 'params'}", "model.edm.num_steps=1"]
    assert run(data, student, *over, "train.max_minutes=0") == 0  # no step: the teacher as is
    for x, y in zip(jax.tree.leaves(final_params(teacher)), jax.tree.leaves(final_params(student)),
                    strict=True):  # fmt: skip
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert run(data, student, *over, "train.steps=4") == 0
    log = read_log(student)
    assert [r["step"] for r in log if "loss" in r] == [1, 2, 3, 4]
    assert all(np.isfinite(r["loss"]) and r["loss"] > 0 for r in log if "loss" in r)
    assert "held_out_loss" in log[-1]
    info = json.loads((student / "params" / "config.json").read_text())
    assert info["teacher"] == str(teacher / "params")
    assert info["model"]["edm"]["num_steps"] == 1
    with pytest.raises(C.ConfigError, match=r"teacher=.*differs from the student's in"):
        run(data, tmp_path / "bad", *over, "model.denoiser.levels=8,16")
    with pytest.raises(ck.CheckpointError, match=r"teacher=.*nowhere"):
        run(data, tmp_path / "bad2", f"teacher={tmp_path / 'nowhere'}")


def test_push_t_distill_config_fits_the_shipped_teacher():
    from wpjax import world_model

    cfg = C.load_config("configs/world_model_push_t_distill.py")
    teacher, _ = world_model.load(ROOT / cfg.teacher)
    student, _ = WorldModel.create(cfg.model, jax.random.key(0, impl="unsafe_rbg"))
    student.check_teacher(teacher)  # the shipped model is two-pass, the student one-pass
    assert cfg.model.edm.num_steps == 1 and teacher.config.edm.num_steps == 3
    assert cfg.model.denoiser.fast_variance and not teacher.config.denoiser.fast_variance


def test_resume_flag_needs_a_checkpoint(data, tmp_path):
    with pytest.raises(ck.CheckpointError, match=r"--resume given but no checkpoint"):
        run(data, tmp_path / "empty", resume=True)


SHARDED = """
import importlib.util, sys
import jax, numpy as np
from wpjax import config as C, train_loop as tl
assert jax.device_count() == 2, jax.devices()
spec = importlib.util.spec_from_file_location("train_world_model", sys.argv[1])
script = importlib.util.module_from_spec(spec)
spec.loader.exec_module(script)
script.main(["--config", sys.argv[2], "--data", sys.argv[3], "--out", sys.argv[4],
             "train.steps=2", "train.progress=false"])
# the programs it ran (the cached build): a data-parallel mesh over both devices
cfg = C.load_config(sys.argv[2])
steps = 2 if cfg.optim.schedule == "cosine" else 0
prog = script.build(cfg.model, cfg.optim, steps, cfg.train.seed, tuple(jax.local_devices()),
                    cfg.teacher)
assert script.build.cache_info().hits == 1 and prog.mesh.devices.size == 2
b = tl.shard_batch({"x": np.zeros((cfg.train.batch_size, 1), np.float32)}, prog.mesh)["x"]
assert len(b.sharding.device_set) == 2  # batch 4 = 2 per device
assert {s.data.shape for s in b.addressable_shards} == {(cfg.train.batch_size // 2, 1)}
"""


def read_log(out):
    return [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]


def test_sharded_training_matches_one_device(data, tmp_path):
    """The script, unchanged, on two virtual CPU devices (a subprocess, so the XLA flag applies):
    the same losses, gradient norms and parameters as on one device, 2 steps each."""
    one, two = tmp_path / "one", tmp_path / "two"
    run(data, one, "train.steps=2")  # in this process: one device (the programs above)
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env["XLA_FLAGS"] = (
        "--xla_force_host_platform_device_count=2 --xla_cpu_use_fusion_emitters=false "
        "--xla_backend_optimization_level=0"  # compiles ~4x faster; agrees within the tolerances
    )
    script_path = ROOT / "train" / "world_model.py"
    argv = [sys.executable, "-c", textwrap.dedent(SHARDED), script_path, TINY, data, two]
    proc = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert ck.Checkpointer(two / "checkpoints").steps() == [2]
    assert (two / "samples" / "step_0000002.png").is_file()
    log_one, log_two = read_log(one), read_log(two)
    assert [r["step"] for r in log_two] == [1, 2] and "held_out_loss" in log_two[1]
    for a, b in zip(log_one, log_two, strict=True):  # (logged to 6 significant digits)
        print(f"step {a['step']}: loss 1 device {a['loss']}, 2 devices {b['loss']}")
        np.testing.assert_allclose(b["loss"], a["loss"], rtol=1e-5)
        np.testing.assert_allclose(b["grad_norm"], a["grad_norm"], rtol=1e-4)
        if "held_out_loss" in a:
            np.testing.assert_allclose(b["held_out_loss"], a["held_out_loss"], rtol=1e-5)
    assert log_one[1]["lr"] > 0  # the second step updates the parameters
    for x, y in zip(jax.tree.leaves(final_params(one)), jax.tree.leaves(final_params(two)),
                    strict=True):  # fmt: skip
        np.testing.assert_allclose(np.asarray(y), np.asarray(x), rtol=1e-4, atol=1e-6)
