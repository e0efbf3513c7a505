"""Diffusion Policy: sampling contract, batching, training, padded windows, EMA, the train CLI."""

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from bc_validation import check_closed_loop_validation

from scripts import load_script
from wpjax import checkpoint as ck
from wpjax import config as C
from wpjax import train_loop as tl
from wpjax.baselines import diffusion_policy as dpl
from wpjax.data import DatasetError, write_dataset
from wpjax.diffusion import num_network_calls
from wpjax.world_model import init_state

ROOT = Path(__file__).resolve().parent.parent
TINY = str(ROOT / "configs" / "diffusion_policy_tiny.py")
CFG = C.load_config(TINY).model  # horizons 2 / 16 / 8
LIMIT = CFG.action_limit
H = 16


script = load_script("train_diffusion_policy", "train/diffusion_policy.py")


@pytest.fixture(scope="module")
def model():
    """A tiny policy with perturbed parameters, so that every input matters."""
    dp, params = dpl.DiffusionPolicy.create(CFG, jax.random.key(0, impl="unsafe_rbg"))
    rng = np.random.default_rng(0)
    params = jax.tree.map(lambda p: p + 0.3 * rng.standard_normal(p.shape, np.float32), params)
    predict = jax.jit(dp.predict, static_argnums=3)
    return dp, params, predict


def random_state(seed, n=2):
    rng = np.random.default_rng(seed)
    frames = rng.integers(0, 256, (n, H, H, 3), dtype=np.uint8)
    return init_state(frames, rng.uniform(-LIMIT, LIMIT, (n, 2)))


def test_predict_shapes_limit_determinism_and_conditioning(model):
    dp, params, predict = model
    state = random_state(0)
    a = predict(params, state, jax.random.key(1), 5)
    assert a.shape == (5, 16, 2) and a.dtype == jnp.float32
    assert float(jnp.abs(a).max()) <= LIMIT + 1e-7  # every component within the action limit
    assert float(jnp.abs(a).max()) > 0.3 * LIMIT  # (perturbed parameters: far from zero)
    np.testing.assert_array_equal(a, predict(params, state, jax.random.key(1), 5))
    assert not np.allclose(a, predict(params, state, jax.random.key(2), 5))
    assert len({tuple(np.asarray(x).ravel()) for x in a}) == 5  # samples differ
    # both frames are seen; past actions are not
    for i in range(2):
        other = init_state(state.frames.at[i].set(255 - state.frames[i]), state.actions)
        assert not np.allclose(a, predict(params, other, jax.random.key(1), 5))
    same = init_state(state.frames, -state.actions)
    np.testing.assert_allclose(a, predict(params, same, jax.random.key(1), 5), atol=1e-6)


def test_sample_is_the_executed_slice_under_jit_and_vmap(model):
    """``sample`` (the prior interface) over a batch of world-model states (h = 4): entries
    T_o - 1 ... T_o + T_a - 2 of ``predict`` on each state's last two frames."""
    dp, params, predict = model
    states = [random_state(s, n=4) for s in range(3)]
    batch = jax.tree.map(lambda *x: jnp.stack(x), *states)
    keys = jax.random.split(jax.random.key(3), 3)
    out = jax.jit(jax.vmap(dp.sample, in_axes=(None, 0, 0, None)), static_argnums=3)(
        params, batch, keys, 5)
    assert out.shape == (3, 5, 8, 2) and float(jnp.abs(out).max()) <= LIMIT + 1e-7
    for i in range(3):
        last_two = init_state(states[i].frames[2:], states[i].actions[2:])
        np.testing.assert_allclose(out[i], predict(params, last_two, keys[i], 5)[:, 1:9],
                                   atol=1e-5)  # fmt: skip
    act = jax.eval_shape(dp.act, params, states[0], keys[0])  # the policy: one chunk
    assert act.shape == (8, 2)


def test_bad_inputs_are_clear_errors(model):
    dp, params, _ = model
    with pytest.raises(ValueError, match=r"state.frames must be uint8 \[>= 2, H, W, 3\]"):
        dp.sample(params, init_state(np.zeros((1, H, H, 3), np.uint8), np.zeros((1, 2))),
                  jax.random.key(0), 2)  # fmt: skip
    with pytest.raises(ValueError, match=r"batch\['actions'\] must be \[1, 16, 2\]"):
        dp.loss(params, {"frames": np.zeros((1, 2, H, H, 3), np.uint8),
                         "actions": np.zeros((1, 8, 2), np.float32)}, jax.random.key(0))
    with pytest.raises(ValueError, match="exceeds pred_horizon"):
        dpl.DPNetConfig(obs_horizon=2, pred_horizon=8, action_horizon=8)
    with pytest.raises(ValueError, match="divisible by"):
        dpl.DPNetConfig(pred_horizon=10, unet_widths=(8, 8, 8))


def test_push_t_config_matches_the_reference():
    cfg = C.load_config("diffusion_policy_push_t")
    assert isinstance(cfg, dpl.DPTrainConfig)
    n = cfg.model.net
    assert (n.obs_horizon, n.pred_horizon, n.action_horizon) == (2, 16, 8)
    assert n.encoder_widths == (64, 128, 256, 512) and n.encoder_blocks == 2  # ResNet-18 layout
    assert cfg.data.resolution == 64 and cfg.train.max_minutes is not None
    assert num_network_calls(cfg.model.edm) == 11 and cfg.model.edm.offset_noise == 0
    assert cfg.model.edm.clamp_range == (-1.0, 1.0) and cfg.model.edm.clamp_denoised


def test_a_few_train_steps_reduce_the_loss_and_the_average_follows():
    """Synthetic demos: the sequence repeats one velocity, whose sign is drawn in the frames.
    (The training script's compiled programs, shared with the CLI test.)"""
    cfg = C.load_config(TINY)
    prog = script.build(CFG, cfg.optim, cfg.ema_decay, 0, 0, tuple(jax.local_devices()))
    rng = np.random.default_rng(0)
    b = cfg.train.batch_size
    v = rng.uniform(-LIMIT, LIMIT, (b, 1, 2)).astype(np.float32)
    actions = np.repeat(v, 16, axis=1)  # [B, 16, 2]
    frames = np.where(v[:, :, None, None, :1] > 0, 255, 0).astype(np.uint8)
    frames = np.broadcast_to(frames, (b, 2, H, H, 3)).copy()
    batch = tl.shard_batch({"frames": frames, "actions": actions}, prog.mesh)
    state = tl.init_state(jax.tree.map(jnp.copy, prog.params), prog.optimizer, prog.mesh, 0)
    keys = [jax.random.key(100 + i) for i in range(8)]
    before = np.mean([prog.eval_step(state.params, batch, k) for k in keys])
    p, o = state.params, state.opt_state
    for i in range(60):
        p, o, _ = prog.train_step(p, o, batch, np.int32(i))
    after = np.mean([prog.eval_step(p, batch, k) for k in keys])
    print(f"loss {before:.4f} -> {after:.4f}")
    assert after < 0.75 * before
    ema = o[-1]
    assert int(ema.count) == 60
    # the average tracks the trained weights without being equal to them, and has learnt too
    gap = max(float(jnp.abs(e - q).max()) for e, q in zip(jax.tree.leaves(ema.ema),
                                                         jax.tree.leaves(p), strict=True))
    assert 0 < gap < 0.5
    assert np.mean([prog.eval_step(ema.ema, batch, k) for k in keys]) < before


def test_ema_tracker_is_the_documented_average():
    opt = optax.chain(optax.sgd(1.0), dpl.ema_tracker(0.5))
    params = {"w": jnp.zeros(())}
    state = opt.init(params)
    ema = 0.0
    for n in range(1, 6):
        updates, state = opt.update({"w": jnp.asarray(-1.0)}, state, params)
        params = optax.apply_updates(params, updates)
        d = min(0.5, (1 + n) / (10 + n))
        ema = d * ema + (1 - d) * float(params["w"])
        assert float(state[-1].ema["w"]) == pytest.approx(ema, rel=1e-6)


def test_padded_windows_clamp_at_both_ends():
    lengths = np.array([10, 12])
    table = dpl.padded_window_index(lengths, np.array([1]), 2, 16, 8)
    # t from -(T_o - 1) = -1 to L - T_p + T_a - 1 = 3, in episode 1 (first global step 10)
    assert table[:, 2].tolist() == [-1, 0, 1, 2, 3] and set(table[:, 0]) == {10}
    arrays = {"frames": np.arange(22)[:, None, None, None].astype(np.uint8),
              "actions": np.stack([np.arange(22), -np.arange(22)], -1).astype(np.float32)}
    for row in table:
        out = dpl.sample_padded_windows(arrays, row[None], np.random.default_rng(0), 3, 2, 16)
        assert out["frames"].shape == (3, 2, 1, 1, 1) and out["actions"].shape == (3, 16, 2)
        t = int(row[2])
        np.testing.assert_array_equal(out["frames"][0, :, 0, 0, 0], 10 + np.clip(t + np.arange(2),
                                                                                0, 11))
        np.testing.assert_array_equal(out["actions"][0, :, 0], 10 + np.clip(t + np.arange(16),
                                                                            0, 11))
    # with the pusher positions: those of the frames, clamped alike
    pusher = np.stack([np.arange(22), 100 + np.arange(22)], -1).astype(np.float32)
    for row in table:
        out = dpl.sample_padded_windows(arrays, row[None], np.random.default_rng(0), 2, 2, 16,
                                        pusher)  # fmt: skip
        assert out["pusher"].shape == (2, 2, 2)
        np.testing.assert_array_equal(out["pusher"][0, :, 0], out["frames"][0, :, 0, 0, 0])
    # all four sampled windows of a batch come from the table
    many = dpl.sample_padded_windows(arrays, table, np.random.default_rng(1), 64, 2, 16)
    assert many["actions"][:, :, 0].min() == 10 and many["actions"][:, :, 0].max() == 21
    with pytest.raises(ValueError, match="shorter than 8 steps"):
        dpl.padded_window_index(np.array([7]), np.array([0]), 2, 16, 8)


def test_pusher_observation_conditions_the_policy_and_refuses_world_model_states():
    """``pusher_obs``: the pusher centres at the observed frames enter the condition; the
    runner's PolicyObs carries them, a world-model state does not (no prior then)."""
    import dataclasses

    from wpjax.baselines.rollout import PolicyObs

    net = dataclasses.replace(CFG.net, pusher_obs=True)
    dp, params = dpl.DiffusionPolicy.create(dataclasses.replace(CFG, net=net),
                                            jax.random.key(0, impl="unsafe_rbg"))  # fmt: skip
    rng = np.random.default_rng(0)
    params = jax.tree.map(lambda p: p + 0.3 * rng.standard_normal(p.shape, np.float32), params)
    state = random_state(0)
    obs = PolicyObs(frames=state.frames, actions=state.actions,
                    pusher=jnp.asarray([[0.1, -0.05], [0.12, -0.04]]))  # fmt: skip
    predict = jax.jit(dp.predict, static_argnums=3)
    a = predict(params, obs, jax.random.key(1), 3)
    assert a.shape == (3, 16, 2)
    for i in range(2):  # both positions are seen
        moved = dataclasses.replace(obs, pusher=obs.pusher.at[i, 0].add(0.05))
        assert not np.allclose(a, predict(params, moved, jax.random.key(1), 3))
    with pytest.raises(ValueError, match="no pusher position"):
        dp.sample(params, state, jax.random.key(0), 2)
    batch = {"frames": np.zeros((2, 2, H, H, 3), np.uint8),
             "actions": np.zeros((2, 16, 2), np.float32)}  # fmt: skip
    with pytest.raises(ValueError, match="needs 'pusher'"):
        dp.loss(params, batch, jax.random.key(0))
    with pytest.raises(ValueError, match=r"batch\['pusher'\] must be \[2, 2, 2\]"):
        dp.loss(params, {**batch, "pusher": np.zeros((2, 1, 2))}, jax.random.key(0))
    loss = dp.loss(params, {**batch, "pusher": np.zeros((2, 2, 2))}, jax.random.key(0))
    assert np.isfinite(float(loss))
    with pytest.raises(ValueError, match="pusher_scale"):
        dpl.DPNetConfig(pusher_scale=0.0)


# ------------------------------------------------------------------ the training script


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """Synthetic demonstrations in the dataset format (no simulator needed to train)."""
    rng = np.random.default_rng(0)
    eps = []
    for n in (20, 14):
        eps.append({"frames": rng.integers(0, 256, (n, H, H, 3), dtype=np.uint8),
                    "actions": rng.uniform(-LIMIT, LIMIT, (n, 2)).astype(np.float32)})
    path = tmp_path_factory.mktemp("demos") / "demos"
    write_dataset(path, eps, {"kind": "demos", "action_limit": LIMIT, "resolution": H})
    return str(path)


def run(data, out, *overrides):
    argv = ["--config", TINY, "--data", data, "--out", str(out), "train.progress=false",
            *overrides]  # fmt: skip
    return script.main(argv)


def test_cli_trains_writes_everything_resumes_and_exports_a_policy(data, tmp_path):
    out = tmp_path / "run"
    assert run(data, out) == 0
    want = C.apply_overrides(C.load_config(TINY), ["train.progress=false"])
    assert C.load_json(dpl.DPTrainConfig, out / "config.json") == want
    split = json.loads((out / "split.json").read_text())
    assert len(split["train_episodes"]) == len(split["held_out_episodes"]) == 1
    log = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [1, 2, 3, 4]
    assert {"loss", "grad_norm", "lr", "steps_per_s", "elapsed_s"} <= set(log[0])
    for r in (log[1], log[3]):
        assert {"held_out_loss", "held_out_action_err_m_per_s"} <= set(r)
        assert 0 <= r["held_out_action_err_m_per_s"] <= 2 * LIMIT * 2**0.5
    assert ck.Checkpointer(out / "checkpoints").steps() == [2, 4]
    dp, params, info = dpl.load(out)  # the run directory or its params/
    assert dp.config == CFG and info["resolution"] == H and info["step"] == 4 and info["ema"]
    # the exported parameters are the weight average kept in the optimiser state
    cp = ck.Checkpointer(out / "checkpoints")
    prog = script.build(CFG, want.optim, want.ema_decay, 0, 0, tuple(jax.local_devices()))
    restored, _ = cp.restore(tl.init_state(jax.tree.map(jnp.copy, prog.params), prog.optimizer,
                                           prog.mesh, 0))  # fmt: skip
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(restored.opt_state[-1].ema),
                    strict=True):  # fmt: skip
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    policy = dpl.load_policy(out / "params")
    assert (policy.history, policy.exec_steps, policy.resolution) == (2, 8, H)
    chunk = jax.eval_shape(policy.act, policy.params, random_state(0), jax.random.key(0))
    assert chunk.shape == (8, 2)
    # resuming continues from the checkpoint
    assert run(data, out, "train.steps=6") == 0
    log = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [1, 2, 3, 4, 5, 6]


def test_cli_validates_in_closed_loop_and_exports_the_best_step(data, tmp_path):
    """val.starts > 0: every evaluation runs the weight average on the simulator; with
    train.keep_best=val_failure the best step is exported (bc_validation.py)."""
    check_closed_loop_validation(lambda out, *o: run(data, out, *o), script, dpl.load, TINY, CFG,
                                 tmp_path / "run", tmp_path / "v")  # fmt: skip


@pytest.mark.slow
def test_cli_trains_with_the_pusher_observation(data, tmp_path):
    """``model.net.pusher_obs=true`` reads the pusher from the dataset's simulator states (its
    scene's pusher coordinates of ``qpos``); a dataset without them is refused by name."""
    from wpjax.baselines import rollout as ro
    from wpjax.baselines.rollout import PolicyObs
    from wpjax.data import load_dataset

    with pytest.raises(DatasetError, match="pusher_obs needs the simulator states"):
        run(data, tmp_path / "x", "model.net.pusher_obs=true")
    src = load_dataset(data)
    rng = np.random.default_rng(1)
    eps = []
    for i in range(src.num_episodes):
        ep = src.episode(i)
        n = len(ep["actions"])
        eps.append({**ep, "qpos": rng.uniform(-0.2, 0.2, (n, 5)).astype(np.float32)})
    with_q = tmp_path / "demos_q"
    write_dataset(with_q, eps, {"kind": "demos", "action_limit": LIMIT, "resolution": H,
                                "scene": "push_t"})  # fmt: skip
    np.testing.assert_array_equal(dpl.dataset_pusher(load_dataset(with_q)),
                                  np.concatenate([e["qpos"][:, :2] for e in eps]))  # push-T's
    out = tmp_path / "run"
    assert run(str(with_q), out, "model.net.pusher_obs=true") == 0
    policy = dpl.load_policy(out)
    assert policy.info["pusher_obs"]
    with pytest.raises(ValueError, match="evaluate it as 'diffusion_policy_pusher'"):
        ro.load_policy("diffusion_policy", out)
    state = random_state(0)
    obs = PolicyObs(frames=state.frames, actions=state.actions, pusher=jnp.zeros((2, 2)))
    assert jax.eval_shape(policy.act, policy.params, obs, jax.random.key(0)).shape == (8, 2)


def test_cli_rejects_data_that_does_not_fit(data, tmp_path):
    with pytest.raises(DatasetError, match=r"frames are 16x16 pixels .* data.resolution=32"):
        run(data, tmp_path / "x", "data.resolution=32")
    with pytest.raises(DatasetError, match=r"action limit is 0.2 m/s .* model.action_limit=0.1"):
        run(data, tmp_path / "y", "model.action_limit=0.1")
    with pytest.raises(C.ConfigError, match="ema_decay"):
        run(data, tmp_path / "z", "ema_decay=2")
