"""The run-directory pieces every trainer shares (wpjax.runs): state, log, checks, the CLI."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wpjax import config as config_lib
from wpjax import runs
from wpjax import train_loop as tl
from wpjax.checkpoint import Checkpointer, CheckpointError
from wpjax.data import DatasetError


def tiny_setup(cfg):
    params = {"w": jnp.arange(4.0), "b": jnp.zeros(())}
    optimizer, _ = tl.make_optimizer(cfg.optim, runs.schedule_steps(cfg))
    return params, optimizer, tl.data_mesh()


def test_start_state_fresh_then_resumed_and_checked(tmp_path):
    cfg = tl.WorldModelTrainConfig()
    params, optimizer, mesh = tiny_setup(cfg)
    out = tmp_path / "run"
    ckpt = Checkpointer(out / "checkpoints")
    state, log = runs.start_state(out, cfg, params, optimizer, mesh, ckpt, resume=False)
    assert state.step == 0
    # the caller's parameters are copied, not aliased (train steps donate their inputs)
    assert state.params["w"] is not params["w"]
    np.testing.assert_array_equal(np.asarray(state.params["w"]), np.arange(4.0))
    assert json.loads((out / "config.json").read_text()) == config_lib.to_dict(cfg)
    for s in (1, 2, 3):
        log.write({"step": s, "loss": 1.0})
    saved = dataclasses.replace(state, step=2, params={"w": jnp.full(4, 7.0), "b": jnp.ones(())})
    ckpt.save(saved, config_lib.to_dict(cfg))

    # Resuming restores step 2, drops the record of step 3, and a loop setting may change.
    longer = dataclasses.replace(cfg.train, steps=cfg.train.steps * 2)
    later = dataclasses.replace(cfg, train=longer)
    state, log = runs.start_state(out, later, params, optimizer, mesh, ckpt, resume=True)
    assert state.step == 2
    np.testing.assert_array_equal(np.asarray(state.params["w"]), np.full(4, 7.0))
    assert [r["step"] for r in log.read()] == [1, 2]

    # A different seed is not resumable, and the error names the key.
    other = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, seed=cfg.train.seed + 1))
    with pytest.raises(config_lib.ConfigError, match="train.seed"):
        runs.start_state(out, other, params, optimizer, mesh, ckpt, resume=True)
    ckpt.close()


def test_batch_size_schedule_and_last_record(tmp_path, monkeypatch):
    runs.check_batch_size(6)  # one CPU device: anything goes
    monkeypatch.setattr(jax, "device_count", lambda: 4)
    with pytest.raises(config_lib.ConfigError, match=r"train.batch_size=6 .* devices, 4"):
        runs.check_batch_size(6)
    runs.check_batch_size(8)

    cfg = tl.WorldModelTrainConfig()
    cosine = dataclasses.replace(cfg, optim=dataclasses.replace(cfg.optim, schedule="cosine"))
    constant = dataclasses.replace(cfg, optim=dataclasses.replace(cfg.optim, schedule="constant"))
    assert runs.schedule_steps(cosine) == cfg.train.steps
    assert runs.schedule_steps(constant) == 0

    log = tl.MetricsLog(tmp_path / "metrics.jsonl")
    assert runs.last_record(log) == {}
    for r in ({"step": 1, "loss": 2.0}, {"step": 2, "held_out_loss": 1.5},
              {"step": 3, "loss": 1.0}, {"step": 4, "held_out_loss": 1.25, "x": 0.5},
              {"step": 5, "loss": 0.5}):  # fmt: skip
        log.write(r)
    assert runs.last_record(log)["step"] == 4
    assert runs.last_record(log, "x") == {"step": 4, "held_out_loss": 1.25, "x": 0.5}
    assert runs.last_record(log, "missing") == {}


@pytest.mark.parametrize("error", [config_lib.ConfigError, DatasetError, CheckpointError])
def test_cli_turns_expected_errors_into_exit_status_2(error, capsys):
    def main():
        raise error("something named is wrong")

    with pytest.raises(SystemExit) as e:
        runs.cli(main)
    assert e.value.code == 2
    assert capsys.readouterr().err == "error: something named is wrong\n"


def test_cli_passes_the_status_and_unexpected_errors_through():
    with pytest.raises(SystemExit) as e:
        runs.cli(lambda: 0)
    assert e.value.code == 0

    def broken():
        raise KeyError("a bug, not bad input")

    with pytest.raises(KeyError):
        runs.cli(broken)
    def bad_data():
        raise DatasetError("x")

    with pytest.raises(DatasetError):  # not in this command's list of expected errors
        runs.cli(bad_data, (config_lib.ConfigError,))
