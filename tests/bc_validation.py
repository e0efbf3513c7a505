"""The check that a BC trainer's closed-loop validation works, shared by the Diffusion Policy
and ACT CLI tests (both trainers run the same validation and best-step export)."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wpjax import checkpoint as ck
from wpjax import config as C
from wpjax import train_loop as tl


def check_closed_loop_validation(run, script, load, tiny: str, model_config, out, bad_out):
    """Trains the tiny config with ``val.starts=2`` (16-px push-T, 3 steps) and
    ``train.keep_best=val_failure`` through ``run(out, *overrides)``; checks the ``val_*``
    records at both evaluations (steps 2 and 4), the exported best step, ``params_last/``, and
    that both hold the weight average of their step's checkpoint; ``val.starts=-1`` (trained
    into ``bad_out``) is a config error."""
    assert run(out, "val.starts=2", "val.steps=3", "train.keep_best=val_failure") == 0
    log = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    evals = [r for r in log if "val_failure" in r]
    assert [r["step"] for r in evals] == [2, 4]
    for r in evals:
        assert {"held_out_loss", "val_success_5cm", "val_min_err_cm"} <= set(r)
        assert 0.0 <= r["val_failure"] <= 1.0 and r["val_min_err_cm"] > 0
    best = min(evals, key=lambda r: r["val_failure"])  # the first of equals is kept
    _, params, info = load(out)  # the run directory: its params/
    assert info["best"] == {"metric": "val_failure", "value": best["val_failure"],
                            "step": best["step"]}  # fmt: skip
    assert info["step"] == best["step"] and info["last_step"] == 4
    _, last, last_info = load(out / "params_last")
    assert last_info["step"] == 4
    # what was validated and exported is the weight average at the step (its checkpoint)
    cfg = C.apply_overrides(C.load_config(tiny), ["train.progress=false"])
    prog = script.build(model_config, cfg.optim, cfg.ema_decay, 0, 0, tuple(jax.local_devices()))
    like = tl.init_state(jax.tree.map(jnp.copy, prog.params), prog.optimizer, prog.mesh, 0)
    cp = ck.Checkpointer(out / "checkpoints")
    for step, got in ((best["step"], params), (4, last)):
        kept, _ = cp.restore(like, step=step)
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(kept.opt_state[-1].ema),
                        strict=True):  # fmt: skip
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(C.ConfigError, match="val.starts must be >= 0"):
        run(bad_out, "val.starts=-1")
