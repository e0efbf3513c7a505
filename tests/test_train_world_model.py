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


def test_trains_writes_everything_and_resumes_identically(data, tmp_path):
    a = tmp_path / "a"
    assert run(data, a) == 0
    cfg = C.load_json(script.tl.WorldModelTrainConfig, a / "config.json")
    assert cfg == C.load_config(TINY)
    split = json.loads((a / "split.json").read_text())
    assert len(split["train_episodes"]) == len(split["held_out_episodes"]) == 1
    assert set(split["train_episodes"]).isdisjoint(split["held_out_episodes"])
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


def test_resume_flag_needs_a_checkpoint(data, tmp_path):
    with pytest.raises(ck.CheckpointError, match=r"--resume given but no checkpoint"):
        run(data, tmp_path / "empty", resume=True)


SHARDED = """
import jax, jax.numpy as jnp, numpy as np, json, sys
from wpjax import train_loop as tl, world_model as wm_lib
from wpjax.nn import DenoiserConfig
assert jax.device_count() == 2, jax.devices()
cfg = wm_lib.WorldModelConfig(denoiser=DenoiserConfig(history=2, levels=(8,), cond_dim=16))
wm, params = wm_lib.WorldModel.create(cfg, jax.random.key(0, impl="unsafe_rbg"))
rng = np.random.default_rng(0)
batch = {"frames": rng.integers(0, 256, (4, 4, 8, 8, 3), dtype=np.uint8),
         "actions": rng.standard_normal((4, 4, 2)).astype(np.float32)}
opt, sched = tl.make_optimizer(tl.OptimConfig(lr=1e-3, warmup_steps=0), 10)
out = {}
for n in (1, 2):
    mesh = tl.data_mesh(jax.devices()[:n])
    state = tl.init_state(jax.tree.map(jnp.copy, params), opt, mesh, 0)
    b = tl.shard_batch(batch, mesh)
    assert len(b["frames"].sharding.device_set) == n
    new, _, m = tl.make_train_step(wm.loss, opt, sched, mesh, 0)(
        state.params, state.opt_state, b, np.int32(0))
    assert all(len(x.sharding.device_set) == n for x in jax.tree.leaves(new))
    out[n] = {"loss": float(m["loss"]), "grad_norm": float(m["grad_norm"]),
              "params": [np.asarray(x).ravel().tolist() for x in jax.tree.leaves(new)]}
# the whole script, unchanged, on both devices (batch 4 = 2 per device)
import importlib.util
spec = importlib.util.spec_from_file_location("train_world_model", sys.argv[1])
script = importlib.util.module_from_spec(spec)
spec.loader.exec_module(script)
script.main(["--config", sys.argv[2], "--data", sys.argv[3], "--out", sys.argv[4],
             "train.steps=2", "train.progress=false"])
json.dump(out, sys.stdout)
"""


def test_sharded_step_matches_one_device(data, tmp_path):
    """Two virtual CPU devices (a subprocess, so the XLA flag applies): same loss, same update;
    and the script runs unchanged on them."""
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env["XLA_FLAGS"] = (
        "--xla_force_host_platform_device_count=2 --xla_cpu_use_fusion_emitters=false "
        "--xla_backend_optimization_level=0"  # compiles ~4x faster; numerics are unchanged
    )
    script_path, out_dir = ROOT / "train" / "world_model.py", tmp_path / "run"
    argv = [sys.executable, "-c", textwrap.dedent(SHARDED), script_path, TINY, data, out_dir]
    proc = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.splitlines()[-1])
    assert ck.Checkpointer(out_dir / "checkpoints").steps() == [2]
    assert (out_dir / "samples" / "step_0000002.png").is_file()
    one, two = out["1"], out["2"]
    print(f"loss 1 device {one['loss']:.7f}, 2 devices {two['loss']:.7f}")
    np.testing.assert_allclose(two["loss"], one["loss"], rtol=1e-5)
    np.testing.assert_allclose(two["grad_norm"], one["grad_norm"], rtol=1e-4)
    for x, y in zip(one["params"], two["params"], strict=True):
        np.testing.assert_allclose(y, x, rtol=1e-4, atol=1e-6)
