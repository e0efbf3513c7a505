"""Checkpoints: bit-identical resume, keep-last-k, atomic writes, clear errors, params files."""

import json
import os
import signal

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from wpjax import checkpoint as ck
from wpjax import train_loop as tl


class MLP(nnx.Module):
    def __init__(self, width: int, rngs: nnx.Rngs):
        self.l1 = nnx.Linear(3, width, rngs=rngs)
        self.norm = nnx.LayerNorm(width, rngs=rngs)
        self.l2 = nnx.Linear(width, 2, rngs=rngs)

    def __call__(self, x):
        return self.l2(jax.nn.gelu(self.norm(self.l1(x))))


def make(width=8, seed=0):
    graphdef, params = nnx.split(MLP(width, nnx.Rngs(seed)), nnx.Param)

    def loss_fn(params, batch, key):  # noisy regression, so the key matters
        pred = nnx.merge(graphdef, params)(batch["x"])  # [B, 2]
        noise = 0.1 * jax.random.normal(key, pred.shape)
        return jnp.mean((pred - batch["y"] + noise) ** 2)

    return params, loss_fn


def next_batch(rng):  # the data sampler: its state is part of the checkpoint
    x = rng.standard_normal((4, 3)).astype(np.float32)
    return {"x": x, "y": np.stack([x.sum(1), x[:, 0] * x[:, 1]], 1).astype(np.float32)}


def train(tmp, steps, resume=False, init_seed=0, term_at=None):
    """One 'process': fresh model, optimiser, jitted step and checkpointer objects
    (``term_at``: the process sends itself SIGTERM during that step)."""
    loop = tl.LoopConfig(steps=steps, batch_size=4, log_every=1, checkpoint_every=3,
                         keep_checkpoints=2, progress=False)  # fmt: skip
    params, loss_fn = make(seed=init_seed)
    optimizer, schedule = tl.make_optimizer(tl.OptimConfig(lr=1e-2, warmup_steps=2), 100)
    mesh = tl.data_mesh()
    state = tl.init_state(params, optimizer, mesh, seed=0)
    checkpointer = ck.Checkpointer(tmp / "ckpt", keep=loop.keep_checkpoints)
    if resume:
        state, config = checkpointer.restore(state)
        assert config == {"run": "test"}
    step = tl.make_train_step(loss_fn, optimizer, schedule, mesh, seed=0)
    if term_at is not None:
        jitted = step

        def step(params, opt_state, batch, i):
            if int(i) + 1 == term_at:
                os.kill(os.getpid(), signal.SIGTERM)
            return jitted(params, opt_state, batch, i)

    log = tl.MetricsLog(tmp / "metrics.jsonl", resume_step=state.step if resume else None)
    batches = lambda rng: tl.shard_batch(next_batch(rng), mesh)  # noqa: E731
    state, reason = tl.fit(loop, state, step, batches, checkpointer, log, {"run": "test"})
    checkpointer.close()
    return state, log.read()


def assert_trees_equal(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb) and jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(la, lb, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_resume_reproduces_the_uninterrupted_run_bitwise(tmp_path):
    straight, log_a = train(tmp_path / "a", 8)
    train(tmp_path / "b", 4)
    # a fresh 'process' with differently initialised parameters: restore must replace them
    resumed, log_b = train(tmp_path / "b", 8, resume=True, init_seed=5)
    assert straight.step == resumed.step == 8
    assert_trees_equal(straight.params, resumed.params)
    assert_trees_equal(straight.opt_state, resumed.opt_state)
    assert straight.rng.bit_generator.state == resumed.rng.bit_generator.state
    assert [r["loss"] for r in log_a] == [r["loss"] for r in log_b]
    assert [r["step"] for r in log_b] == list(range(1, 9))
    assert ck.Checkpointer(tmp_path / "a" / "ckpt").steps() == [6, 8]  # keep the last 2


def test_sigterm_saves_the_step_reached_exits_143_and_the_run_resumes_bitwise(tmp_path):
    """SIGTERM during step 5 (checkpoints every 3): that step ends, step 5 is saved, the run
    exits with status 143, and resuming it gives the uninterrupted run's state."""
    previous = signal.signal(signal.SIGTERM, signal.SIG_DFL)  # as in a fresh process
    try:
        with pytest.raises(tl.Terminated) as stopped:
            train(tmp_path / "b", 8, term_at=5)
        assert stopped.value.code == 143 and stopped.value.step == 5
        assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the default is back
        assert ck.Checkpointer(tmp_path / "b" / "ckpt").steps() == [3, 5]
    finally:
        signal.signal(signal.SIGTERM, previous)
    resumed, log_b = train(tmp_path / "b", 8, resume=True)
    straight, log_a = train(tmp_path / "a", 8)
    assert resumed.step == 8
    assert_trees_equal(straight.params, resumed.params)
    assert_trees_equal(straight.opt_state, resumed.opt_state)
    assert [r["loss"] for r in log_a] == [r["loss"] for r in log_b]


def test_metrics_log_drops_records_after_the_checkpoint(tmp_path):
    log = tl.MetricsLog(tmp_path / "m.jsonl")
    for s in range(1, 6):
        log.write({"step": s, "loss": 1.0 / s})
    assert [r["step"] for r in tl.MetricsLog(tmp_path / "m.jsonl", resume_step=3).read()] == [
        1,
        2,
        3,
    ]
    assert tl.MetricsLog(tmp_path / "m.jsonl").read() == []  # a fresh run starts afresh


def small_state(width=8, step=0):
    params, _ = make(width)
    optimizer, _ = tl.make_optimizer(tl.OptimConfig(), 10)
    return ck.TrainState(step, params, optimizer.init(params), np.random.default_rng(0))


def restore(directory, like, **kwargs):
    """One restore through a Checkpointer that is closed afterwards, also when it raises."""
    with ck.Checkpointer(directory) as checkpointer:
        return checkpointer.restore(like, **kwargs)


def test_keep_last_k_atomic_and_idempotent(tmp_path):
    with ck.Checkpointer(tmp_path / "ckpt", keep=2) as checkpointer:
        for s in range(1, 5):
            checkpointer.save(small_state(step=s), {"s": s})
        checkpointer.save(small_state(step=4), {"s": "again"})  # an existing step: no-op
        assert checkpointer.steps() == [3, 4] and ck.latest_step(tmp_path / "ckpt") == 4
        assert sorted(p.name for p in (tmp_path / "ckpt").iterdir()) == ["3", "4"]  # no tmp
        state, config = checkpointer.restore(small_state(), step=3)
        assert state.step == 3 and config == {"s": 3}
    assert checkpointer._manager is None  # closed by the with block
    assert restore(tmp_path / "ckpt", small_state())[1] == {"s": 4}
    assert ck.latest_step(tmp_path / "nowhere") is None


def test_missing_empty_and_corrupt_checkpoints_name_the_path(tmp_path):
    with pytest.raises(ck.CheckpointError, match=r"nowhere: checkpoint directory does not"):
        restore(tmp_path / "nowhere", small_state())
    (tmp_path / "empty").mkdir()
    with pytest.raises(ck.CheckpointError, match=r"empty: no checkpoints"):
        restore(tmp_path / "empty", small_state())
    with ck.Checkpointer(tmp_path / "ckpt") as checkpointer:
        checkpointer.save(small_state(step=1))
        with pytest.raises(ck.CheckpointError, match=r"ckpt/7: no checkpoint for step 7"):
            checkpointer.restore(small_state(), step=7)
    with pytest.raises(
        ck.CheckpointError,
        match=r"ckpt/1: cannot restore.*does not match this model: params/l1/bias/value: expected",
    ):
        restore(tmp_path / "ckpt", small_state(width=16))
    for f in (tmp_path / "ckpt" / "1" / "state" / "d").rglob("*"):  # corrupt the array data
        f.write_bytes(b"garbage")
    with pytest.raises(
        ck.CheckpointError, match=r"ckpt/1: cannot restore checkpoint, it is corrupt"
    ):
        restore(tmp_path / "ckpt", small_state())
    for f in (tmp_path / "ckpt" / "1" / "state").rglob("*"):  # and every other stored byte
        if f.is_file():
            f.write_bytes(b"garbage")
    with pytest.raises(
        ck.CheckpointError, match=r"ckpt/1: cannot restore checkpoint, it is corrupt"
    ):
        restore(tmp_path / "ckpt", small_state())


def test_params_round_trip_and_shape_checks(tmp_path):
    params, _ = make(8)
    path = ck.save_params(tmp_path / "p", params, {"model": {"width": 8}})
    assert ck.read_params_config(path) == {"model": {"width": 8}}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p"]  # built aside, renamed in
    like = nnx.eval_shape(lambda: nnx.split(MLP(8, nnx.Rngs(1)), nnx.Param)[1])
    loaded = ck.load_params(path, like)
    assert isinstance(loaded, nnx.State)
    assert_trees_equal(loaded, params)
    with pytest.raises(ck.CheckpointError, match="already exists"):
        ck.save_params(path, params, {})
    ck.save_params(path, params, {"v": 2}, overwrite=True)
    other = nnx.eval_shape(lambda: nnx.split(MLP(16, nnx.Rngs(1)), nnx.Param)[1])
    match = r"p/params: .*l1/kernel: expected float32\[3, 16\], found float32\[3, 8\]"
    with pytest.raises(ck.CheckpointError, match=match):
        ck.load_params(path, other)
    with pytest.raises(ck.CheckpointError, match=r"missing .*extra"):
        ck.load_params(path, {**nnx.to_pure_dict(params), "extra": jnp.zeros(2)})
    with pytest.raises(ck.CheckpointError, match=r"nowhere/config.json: missing"):
        ck.load_params(tmp_path / "nowhere", like)
    (path / "config.json").write_text("{")
    with pytest.raises(ck.CheckpointError, match=r"config.json: not valid JSON"):
        ck.read_params_config(path)
    (path / "config.json").write_text(json.dumps({}))
    for f in (path / "params").rglob("*"):
        if f.is_file():
            f.write_bytes(b"garbage")
    with pytest.raises(ck.CheckpointError, match=r"p/params: cannot read parameters"):
        ck.load_params(path, like)


def test_portable_path_keeps_no_absolute_path_of_another_machine(tmp_path, monkeypatch):
    from wpjax.checkpoint import portable_path

    monkeypatch.chdir(tmp_path)
    assert portable_path(tmp_path / "runs" / "wm") == "runs/wm"
    assert portable_path("runs/wm") == "runs/wm"
    assert portable_path("/scratch/elsewhere/wm_push_t") == "wm_push_t"


def test_params_stored_in_bfloat16_load_back_in_the_model_dtypes(tmp_path):
    params = {"w": jnp.linspace(-1, 1, 12, dtype=jnp.float32).reshape(3, 4),
              "n": {"0": jnp.arange(3, dtype=jnp.int32)}}  # fmt: skip
    path = ck.save_params(tmp_path / "p", params, {"kind": "x"}, storage_dtype="bfloat16")
    info = json.loads((path / "config.json").read_text())
    assert info["storage_dtype"] == "bfloat16" and info["kind"] == "x"
    back = ck.load_params(path, params)
    assert back["w"].dtype == jnp.float32 and back["n"]["0"].dtype == jnp.int32
    np.testing.assert_allclose(np.asarray(back["w"]), np.asarray(params["w"]), rtol=4e-3)
    np.testing.assert_array_equal(np.asarray(back["n"]["0"]), [0, 1, 2])
    wrong = {"w": jnp.zeros((4, 3), jnp.float32), "n": {"0": jnp.zeros(3, jnp.int32)}}
    with pytest.raises(ck.CheckpointError, match=r"w: expected bfloat16\[4, 3\]"):
        ck.load_params(path, wrong)
    with pytest.raises(ck.CheckpointError, match="floating"):
        ck.save_params(tmp_path / "q", params, {}, storage_dtype="int8")
