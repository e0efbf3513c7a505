"""The play action prior: sampling contract, batching, training, the training CLI and the eval."""

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from scripts import load_script
from wpjax import checkpoint as ck
from wpjax import config as C
from wpjax import prior as prior_lib
from wpjax import train_loop as tl
from wpjax.data import DatasetError, sample_windows
from wpjax.diffusion import num_network_calls
from wpjax.world_model import init_state

ROOT = Path(__file__).resolve().parent.parent
TINY = str(ROOT / "configs" / "prior_tiny.py")
H = 16
CFG = C.load_config(TINY).model  # history 2, action history 1, chunk 4
LIMIT = CFG.action_limit


script = load_script("train_prior", "train/prior.py")


@pytest.fixture(scope="module")
def model():
    """A tiny prior with perturbed parameters, so that every input matters."""
    prior, params = prior_lib.ActionPrior.create(CFG, jax.random.key(0, impl="unsafe_rbg"))
    rng = np.random.default_rng(0)
    params = jax.tree.map(lambda p: p + 0.3 * rng.standard_normal(p.shape, np.float32), params)
    sample = jax.jit(prior.sample, static_argnums=3)
    return prior, params, sample


def random_state(seed, n=3):
    rng = np.random.default_rng(seed)
    frames = rng.integers(0, 256, (n, H, H, 3), dtype=np.uint8)
    return init_state(frames, rng.uniform(-LIMIT, LIMIT, (n, 2)))


def test_sample_shapes_limit_determinism_and_conditioning(model):
    prior, params, sample = model
    state = random_state(0)
    a = sample(params, state, jax.random.key(1), 7)
    assert a.shape == (7, CFG.net.chunk, 2) and a.dtype == jnp.float32
    assert float(jnp.abs(a).max()) <= LIMIT + 1e-7  # every component within the action limit
    assert float(jnp.abs(a).max()) > 0.5 * LIMIT  # (perturbed parameters: far from zero)
    np.testing.assert_array_equal(a, sample(params, state, jax.random.key(1), 7))
    assert not np.allclose(a, sample(params, state, jax.random.key(2), 7))
    assert len({tuple(np.asarray(x).ravel()) for x in a}) == 7  # chunks differ from each other
    # the frames and the last action are both seen; the oldest action slot is not
    other = init_state(random_state(5).frames, state.actions)
    assert not np.allclose(a, sample(params, other, jax.random.key(1), 7))
    moved = init_state(state.frames, state.actions.at[-1].set(-state.actions[-1]))
    assert not np.allclose(a, sample(params, moved, jax.random.key(1), 7))
    unused = init_state(state.frames, state.actions.at[0].set(0.0))
    np.testing.assert_allclose(a, sample(params, unused, jax.random.key(1), 7), atol=1e-6)
    # a longer (world-model) history: only its last frames are used
    longer = init_state(jnp.concatenate([random_state(9).frames[:2], state.frames]),
                        jnp.concatenate([jnp.ones((2, 2)), state.actions]))  # fmt: skip
    np.testing.assert_allclose(a, sample(params, longer, jax.random.key(1), 7), atol=1e-6)


def test_vmap_over_states_matches_one_by_one(model):
    prior, params, sample = model
    states = [random_state(s) for s in range(3)]
    batch = jax.tree.map(lambda *x: jnp.stack(x), *states)
    keys = jax.random.split(jax.random.key(3), 3)
    batched = jax.jit(jax.vmap(prior.sample, in_axes=(None, 0, 0, None)), static_argnums=3)
    out = batched(params, batch, keys, 5)
    assert out.shape == (3, 5, CFG.net.chunk, 2)
    for i in range(3):
        np.testing.assert_allclose(out[i], sample(params, states[i], keys[i], 5), atol=1e-5)


def test_bad_states_are_clear_errors(model):
    prior, params, _ = model
    with pytest.raises(ValueError, match=r"state.frames must be uint8 \[>= 2, H, W, 3\]"):
        prior.sample(params, init_state(np.zeros((1, H, H, 3), np.uint8), np.zeros((1, 2))),
                     jax.random.key(0), 2)  # fmt: skip
    with pytest.raises(ValueError, match=r"state.frames"):
        prior.sample(params, init_state(np.zeros((2, H, H, 6), np.uint8), np.zeros((2, 2))),
                     jax.random.key(0), 2)  # fmt: skip
    with pytest.raises(ValueError, match=r"batch\['actions'\] must be \[1, >= 5, 2\]"):
        prior.loss(params, {"frames": np.zeros((1, 2, H, H, 3), np.uint8),
                            "actions": np.zeros((1, 4, 2), np.float32)}, jax.random.key(0))


def test_push_t_config_matches_the_contract():
    cfg = C.load_config("prior_push_t")
    assert isinstance(cfg, prior_lib.PriorTrainConfig)
    assert (cfg.model.net.chunk, cfg.model.net.action_dim, cfg.model.action_limit) == (8, 2, 0.2)
    assert cfg.data.resolution == 64 and cfg.train.max_minutes is not None
    assert num_network_calls(cfg.model.edm) <= 10 and cfg.model.edm.offset_noise == 0
    assert cfg.model.edm.clamp_range == (-1.0, 1.0) and cfg.model.edm.clamp_sample


def test_a_few_train_steps_reduce_the_loss():
    """Synthetic play: the chunk repeats the last action, whose sign is drawn in the frame.
    (The training script's compiled programs for the tiny config, shared with the CLI tests.)"""
    cfg = C.load_config(TINY)
    prog = script.build(CFG, cfg.optim, 0, cfg.train.seed, tuple(jax.local_devices()))
    rng = np.random.default_rng(0)
    b, t = cfg.train.batch_size, 1 + CFG.net.chunk
    v = rng.uniform(-LIMIT, LIMIT, (b, 1, 2)).astype(np.float32)
    actions = np.repeat(v, t, axis=1)  # [B, 5, 2]
    frames = np.where(v[:, :, None, None, :1] > 0, 255, 0).astype(np.uint8)
    frames = np.broadcast_to(frames, (b, 2, H, H, 3)).copy()
    batch = tl.shard_batch({"frames": frames, "actions": actions}, prog.mesh)
    state = tl.init_state(jax.tree.map(jnp.copy, prog.params), prog.optimizer, prog.mesh, 0)
    keys = [jax.random.key(100 + i) for i in range(4)]
    before = np.mean([prog.eval_step(state.params, batch, k) for k in keys])
    p, o = state.params, state.opt_state
    for i in range(40):
        p, o, _ = prog.train_step(p, o, batch, np.int32(i))
    after = np.mean([prog.eval_step(p, batch, k) for k in keys])
    print(f"loss {before:.4f} -> {after:.4f}")
    assert after < 0.75 * before  # (measured: 0.52 × before)


def test_sample_windows_lengths_reads_a_prefix():
    arrays = {"x": np.arange(40).reshape(20, 2), "y": np.arange(20) * 10}
    starts = np.arange(0, 15)
    full = sample_windows(arrays, starts, np.random.default_rng(0), 6, 5, ("x", "y"))
    short = sample_windows(arrays, starts, np.random.default_rng(0), 6, 5, ("x", "y"), {"x": 2})
    assert full["x"].shape == (6, 5, 2) and short["x"].shape == (6, 2, 2)
    np.testing.assert_array_equal(short["x"], full["x"][:, :2])
    np.testing.assert_array_equal(short["y"], full["y"])
    with pytest.raises(ValueError, match=r"lengths\['x'\] must be an int in \[1, window=5\]"):
        sample_windows(arrays, starts, np.random.default_rng(0), 6, 5, ("x",), {"x": 6})
    with pytest.raises(ValueError, match=r"not in fields"):
        sample_windows(arrays, starts, np.random.default_rng(0), 6, 5, ("x",), {"z": 1})


# ------------------------------------------------------------------ the training script


@pytest.fixture(scope="module")
def data(play_push_t16):
    return play_push_t16  # tiny_play.py: 2 episodes (one trained on, one held out), 16×16


def run(data, out, *overrides, resume=False):
    argv = ["--config", TINY, "--data", data, "--out", str(out), "train.progress=false",
            *overrides]  # fmt: skip
    return script.main(argv + (["--resume"] if resume else []))


@pytest.fixture(scope="module")
def trained(data, tmp_path_factory):
    out = tmp_path_factory.mktemp("prior") / "run"
    assert run(data, out) == 0
    return out


def test_cli_trains_writes_everything_and_resumes_identically(data, trained, tmp_path):
    a = trained
    want = C.apply_overrides(C.load_config(TINY), ["train.progress=false"])
    assert C.load_json(prior_lib.PriorTrainConfig, a / "config.json") == want
    split = json.loads((a / "split.json").read_text())
    assert len(split["train_episodes"]) == len(split["held_out_episodes"]) == 1
    log = [json.loads(x) for x in (a / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [1, 2, 3, 4]
    assert {"loss", "grad_norm", "lr", "steps_per_s", "elapsed_s"} <= set(log[0])
    for r in (log[1], log[3]):
        assert {"held_out_loss", "held_out_sample_speed_m_per_s"} <= set(r)
        assert 0 <= r["held_out_sample_speed_m_per_s"] <= LIMIT * 2**0.5
    assert ck.Checkpointer(a / "checkpoints").steps() == [2, 4]
    prior, params = prior_lib.load(a / "params")
    assert prior.config == CFG
    chunks = prior.sample(params, random_state(0), jax.random.key(0), 3)
    assert chunks.shape == (3, 4, 2) and float(jnp.abs(chunks).max()) <= LIMIT + 1e-7

    b = tmp_path / "b"  # interrupted after 2 steps, then resumed: the same parameters
    run(data, b, "train.steps=2")
    run(data, b, "train.steps=4", resume=True)
    _, params_b = prior_lib.load(b / "params")
    for x, y in zip(jax.tree.leaves(params), jax.tree.leaves(params_b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    with pytest.raises(C.ConfigError, match=r"cannot resume with a different model.edm.num_steps"):
        run(data, b, "model.edm.num_steps=3")


def test_keep_best_exports_the_lowest_held_out_loss(data, trained, tmp_path):
    """train.keep_best: params/ holds the evaluation with the lowest held-out loss (read back
    from metrics.jsonl), params_last/ the last step; the default run exports the last step."""
    out = tmp_path / "best"
    assert run(data, out, "train.keep_best=held_out_loss", "train.steps=6",
               "train.eval_every=1") == 0  # fmt: skip
    log = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    evals = {r["step"]: r["held_out_loss"] for r in log if "held_out_loss" in r}
    assert sorted(evals) == [1, 2, 3, 4, 5, 6]
    step = min(evals, key=evals.get)
    info = ck.read_params_config(out / "params")
    assert info["best"]["step"] == info["step"] == step and info["last_step"] == 6
    assert info["best"]["value"] == pytest.approx(evals[step], rel=1e-5)
    assert ck.read_params_config(out / "params_last")["step"] == 6
    _, best = prior_lib.load(out / "params")
    _, kept = prior_lib.load(out / "best_params")
    _, last = prior_lib.load(out / "params_last")
    for x, y in zip(jax.tree.leaves(best), jax.tree.leaves(kept), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    if step != 6:
        assert any(not np.array_equal(np.asarray(x), np.asarray(y))
                   for x, y in zip(jax.tree.leaves(best), jax.tree.leaves(last), strict=True))
    assert "best" not in ck.read_params_config(trained / "params")
    assert not (trained / "params_last").exists()
    with pytest.raises(KeyError, match="not among the evaluation's metrics"):
        run(data, tmp_path / "bad", "train.keep_best=held_out_los", "train.steps=2")
    with pytest.raises(ValueError, match="does not export the best"):  # trainers without it
        tl.fit(tl.LoopConfig(keep_best="held_out_loss"), None, None, None, None, None)


def test_best_params_resume_keeps_only_copies_from_before_the_checkpoint(tmp_path):
    params = {"w": np.zeros(2, np.float32)}
    b = tl.BestParams(tmp_path / "b", "loss", {"kind": "x"})
    assert b.update(params, 3, {"loss": 1.0}) and not b.update(params, 4, {"loss": 2.0})
    assert not b.update(params, 5, {"loss": float("nan")})
    assert tl.BestParams(tmp_path / "b", "loss", {}, resume_step=4).value == 1.0
    assert tl.BestParams(tmp_path / "b", "loss", {}, resume_step=2).step is None
    assert tl.BestParams(tmp_path / "b", "other", {}, resume_step=4).step is None


def test_shift_augmentation_changes_only_the_training_loss(model):
    """shift_pixels moves the context frames (so the loss of a textured window changes) and is
    off by default, leaving the loss noise of unshifted runs as it was."""
    import dataclasses

    prior, params, _ = model
    rng = np.random.default_rng(1)
    frames = rng.integers(0, 256, (2, 3, H, H, 3), dtype=np.uint8)
    actions = rng.uniform(-LIMIT, LIMIT, (2, 1 + CFG.net.chunk, 2)).astype(np.float32)
    batch = {"frames": frames, "actions": actions}
    shifted = dataclasses.replace(prior, config=dataclasses.replace(CFG, shift_pixels=2))
    key = jax.random.key(3)
    base = float(prior.loss(params, batch, key))
    losses = {float(shifted.loss(params, batch, jax.random.fold_in(key, i))) for i in range(4)}
    assert base == float(prior.loss(params, batch, key))  # deterministic given the key
    assert len(losses) > 1 and all(np.isfinite(list(losses)))
    with pytest.raises(ValueError, match="shift_pixels >= 0"):
        dataclasses.replace(CFG, shift_pixels=-1)
    c = C.load_config("prior_push_t")
    assert c.model.shift_pixels > 0 and c.train.keep_best == "held_out_loss"


@pytest.mark.parametrize(
    "override, error, match",
    [
        ("data.resolution=32", DatasetError, r"frames are 16x16 pixels.*data.resolution=32"),
        ("model.net.frame_channels=6", DatasetError, r"3 channels.*frame_channels=6"),
        ("model.net.action_dim=3", DatasetError, r"2 dimensions.*action_dim=3"),
        ("model.action_limit=0.1", DatasetError, r"action limit is 0.2 m/s.*action_limit=0.1"),
        ("model.net.chunk=30", DatasetError, r"no training .* window of 31 steps"),
        ("model.net.widht=3", C.ConfigError, r"unknown config key 'model.net.widht'"),
        ("model.edm.sampler=dpm", C.ConfigError, r"sampler must be one of"),
    ],
)
def test_mismatched_dataset_or_config_is_a_clear_error(data, tmp_path, override, error, match):
    with pytest.raises(error, match=match):
        run(data, tmp_path / "run", override)


def test_config_of_another_model_is_refused(data, tmp_path):
    with pytest.raises(C.ConfigError, match=r"not a PriorTrainConfig"):
        script.main(["--config", str(ROOT / "configs" / "world_model_tiny.py"), "--data", data,
                     "--out", str(tmp_path / "run")])  # fmt: skip


def test_eval_script_runs_on_the_tiny_run(trained, tmp_path):
    ev = load_script("eval_prior_play", "eval/prior_play.py")
    out = tmp_path / "prior_play.json"
    ev.main(["--run", str(trained), "--starts", "4", "--chunks", "2", "--modality-states", "3",
             "--samples", "8", "--neighbours", "4", "--figure-states", "2", "--out", str(out)])
    doc = json.loads(out.read_text())
    assert set(doc["provenance"]) == {"command", "git_commit", "device", "jax", "date"}
    assert doc["render_max_abs_diff"] == 0  # restored sim states render the recorded frames
    rows = {(r["what"], r.get("source") or r.get("metric")): r for r in doc["rows"]}
    assert rows[("play_stats", "prior")]["steps"] == 4 * 2 * 4
    assert 0 <= rows[("play_stats", "prior")]["contact_frac"] <= 1
    assert rows[("play_stats", "prior")]["speed_p90_m_per_s"] <= LIMIT * 2**0.5
    assert isinstance(rows[("ratio", "contact_frac")]["within_20pct"], bool)
    assert rows[("multimodality", "prior")]["endpoint_spread_cm"] > 0
    assert rows[("speed", None)]["network_calls"] <= 10
    assert Path(doc["figure"]).is_file()
