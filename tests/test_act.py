"""ACT: chunks and the prior interface, the CVAE loss, temporal ensembling, training, the CLI."""

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from bc_validation import check_closed_loop_validation
from flax import nnx

from scripts import load_script
from wpjax import checkpoint as ck
from wpjax import config as C
from wpjax import train_loop as tl
from wpjax.baselines import act as actl
from wpjax.baselines import rollout as ro
from wpjax.data import DatasetError, write_dataset
from wpjax.world_model import init_state

ROOT = Path(__file__).resolve().parent.parent
TINY = str(ROOT / "configs" / "act_tiny.py")
CFG = C.load_config(TINY).model  # chunk 8, exec 4, ensemble window 4, latent 4, 1 frame
LIMIT, K, L, H = CFG.action_limit, CFG.net.chunk, CFG.net.latent_dim, 16


script = load_script("train_act", "train/act.py")


@pytest.fixture(scope="module")
def prog():
    """The training script's compiled programs for the tiny config (shared with the CLI)."""
    cfg = C.load_config(TINY)
    return script.build(CFG, cfg.optim, cfg.ema_decay, 0, 0, tuple(jax.local_devices()))


@pytest.fixture(scope="module")
def model(prog):
    """The tiny ACT with perturbed parameters (so every input matters) and jitted functions."""
    rng = np.random.default_rng(0)
    params = jax.tree.map(lambda p: p + 0.1 * rng.standard_normal(p.shape, np.float32),
                          prog.params)  # fmt: skip
    act = prog.model
    return act, params, jax.jit(act.sample, static_argnums=3), jax.jit(act.act)


def random_state(seed, n=3):
    rng = np.random.default_rng(seed)
    frames = rng.integers(0, 256, (n, H, H, 3), dtype=np.uint8)
    return init_state(frames, rng.uniform(-LIMIT, LIMIT, (n, 2)))


def test_sample_shapes_limit_latents_and_conditioning(model):
    act, params, sample, act_fn = model
    state = random_state(0)
    a = sample(params, state, jax.random.key(1), 5)
    assert a.shape == (5, K, 2) and a.dtype == jnp.float32
    assert float(jnp.abs(a).max()) <= LIMIT + 1e-7  # every component within the action limit
    assert 0 < float(jnp.abs(a).mean()) < LIMIT  # (perturbed parameters: moving, not all clipped)
    np.testing.assert_array_equal(a, sample(params, state, jax.random.key(1), 5))
    assert len({tuple(np.asarray(x).ravel()) for x in a}) == 5  # z ~ N(0, I): chunks differ
    # temperature 0: every chunk is the z = 0 one, which is what the policy executes
    mean = sample(params, state, jax.random.key(2), 5, temperature=0.0)
    chunk = act_fn(params, state, jax.random.key(3))
    assert chunk.shape == (K, 2)
    np.testing.assert_allclose(mean, np.broadcast_to(chunk, (5, K, 2)), atol=1e-6)
    # the newest frame is seen (obs_horizon 1); older frames and past actions are not
    newest = init_state(state.frames.at[-1].set(255 - state.frames[-1]), state.actions)
    assert not np.allclose(chunk, act_fn(params, newest, jax.random.key(3)), atol=1e-4)
    older = init_state(state.frames.at[0].set(0), -state.actions)
    np.testing.assert_allclose(chunk, act_fn(params, older, jax.random.key(3)), atol=1e-6)


def test_sample_and_act_under_jit_and_vmap(model, prog):
    """``sample`` over a batch of world-model states (h = 4) and the policy over a batch of
    observations (h = 1, as the runner's; the training script's jit(vmap(act))): the same as
    one state at a time."""
    act, params, sample, act_fn = model
    states = [random_state(s, n=4) for s in range(4)]
    batch = jax.tree.map(lambda *x: jnp.stack(x), *states)
    keys = jax.random.split(jax.random.key(3), 4)
    out = jax.jit(jax.vmap(act.sample, in_axes=(None, 0, 0, None)), static_argnums=3)(
        params, batch, keys, 5)  # fmt: skip
    assert out.shape == (4, 5, K, 2) and float(jnp.abs(out).max()) <= LIMIT + 1e-7
    newest = jax.tree.map(lambda x: x[:, -1:], batch)
    chunks = prog.act(params, newest, keys)
    assert chunks.shape == (4, K, 2)
    for i in range(4):
        np.testing.assert_allclose(out[i], sample(params, states[i], keys[i], 5), atol=1e-5)
        np.testing.assert_allclose(chunks[i], act_fn(params, states[i], keys[i]), atol=1e-5)


def test_kl_and_l1_on_known_values(model, prog):
    kl = actl.kl_divergence(jnp.array([[1.0, 0.0], [0.0, 0.0]]),
                            jnp.array([[0.0, np.log(4.0)], [0.0, 0.0]]))  # fmt: skip
    # 0.5 (1 + 1 - 1 - 0) + 0.5 (0 + 4 - 1 - ln 4), and 0 at the prior
    np.testing.assert_allclose(kl, [0.5 + 0.5 * (3 - np.log(4.0)), 0.0], rtol=1e-6)
    # a network whose posterior and head are constants: loss = L1 + 10 KL exactly
    act, params, _, _ = model
    mu, logvar = np.linspace(-1, 1, L), np.linspace(-0.5, 0.5, L)
    bias = np.array([0.3, -0.2], np.float32)
    net = act.network(params)
    net.latent_out.kernel[...] = 0.0
    net.latent_out.bias[...] = jnp.asarray(np.concatenate([mu, logvar]), jnp.float32)
    net.head.kernel[...] = 0.0
    net.head.bias[...] = jnp.asarray(bias)
    p = nnx.state(net, nnx.Param)
    rng = np.random.default_rng(0)
    batch = {"frames": rng.integers(0, 256, (4, 1, H, H, 3), dtype=np.uint8),
             "actions": rng.uniform(-LIMIT, LIMIT, (4, K, 2)).astype(np.float32)}  # fmt: skip
    terms = prog.eval_terms(p, batch, jax.random.key(0))
    want_l1 = np.abs(bias - batch["actions"] / LIMIT).mean()
    want_kl = 0.5 * np.sum(mu**2 + np.exp(logvar) - 1 - logvar)
    np.testing.assert_allclose(terms["l1"], want_l1, rtol=1e-5)
    np.testing.assert_allclose(terms["kl"], want_kl, rtol=1e-5)
    np.testing.assert_allclose(terms["loss"], want_l1 + CFG.kl_weight * want_kl, rtol=1e-5)
    assert CFG.kl_weight == 10.0
    # a fresh network's posterior is the prior (zero-initialised head): KL 0
    assert float(prog.eval_terms(prog.params, batch, jax.random.key(0))["kl"]) == 0.0


def test_temporal_ensembling_matches_an_explicit_buffer(model):
    """The stateless ensemble reproduces ACT's loop (a buffer of every query's chunk, weights
    exp(-m i) with the oldest i = 0) on observations built as the runner builds them."""
    act, params, _, act_fn = model
    ens = dataclasses.replace(act, config=dataclasses.replace(CFG, ensemble_decay=0.5))
    hist, m, steps = ens.ensemble_history, CFG.ensemble_window, 9
    assert hist == CFG.net.obs_horizon + m - 1 == 4
    rng = np.random.default_rng(5)
    frames = rng.integers(0, 256, (steps, H, H, 3), dtype=np.uint8)
    frames[3] = frames[2]  # the image does not change for a step while the pusher moves
    ens_fn = jax.jit(ens.act_ensemble)
    obs = ro.initial_observation(jnp.asarray(frames[0]), hist, 2)  # the runner's first one
    chunks, executed = [], []
    for t in range(steps):
        chunks.append(np.asarray(act_fn(params, init_state(frames[t : t + 1], np.zeros((1, 2))),
                                        jax.random.key(0))))  # fmt: skip
        mine = [chunks[s][t - s] for s in range(max(0, t - m + 1), t + 1)]  # oldest first
        w = np.exp(-0.5 * np.arange(len(mine)))
        want = np.clip(np.sum(w[:, None] * np.array(mine), 0) / w.sum(), -LIMIT, LIMIT)
        got = np.asarray(ens_fn(params, obs, jax.random.key(t)))
        assert got.shape == (1, 2)
        np.testing.assert_allclose(got[0], want, atol=1e-5, err_msg=f"step {t}")
        a = jnp.clip(jnp.asarray(got[0]), -LIMIT, LIMIT)
        executed.append(a)
        nxt = jnp.asarray(frames[min(t + 1, steps - 1)])
        obs = init_state(jnp.concatenate([obs.frames[1:], nxt[None]]),
                         jnp.concatenate([obs.actions[1:], a[None]]))  # fmt: skip
    np.testing.assert_allclose(executed[0], chunks[0][0], atol=1e-6)  # step 0: one chunk
    with pytest.raises(ValueError, match=r"obs.frames must be uint8 \[>= 4, H, W, 3\]"):
        ens.act_ensemble(params, random_state(0, n=3), jax.random.key(0))


def test_pusher_observation_is_a_token_and_ensembling_uses_each_windows_own(model):
    """``pusher_obs``: the pusher centres enter as a memory token; temporal ensembling decodes
    every past window with that window's pusher (the explicit buffer of ACT's loop, on
    PolicyObs observations); a world-model state without a pusher is refused."""
    net = dataclasses.replace(CFG.net, pusher_obs=True)
    cfg = dataclasses.replace(CFG, net=net, ensemble_decay=0.5)
    act, params = actl.ACT.create(cfg, jax.random.key(0, impl="unsafe_rbg"))
    rng = np.random.default_rng(3)
    params = jax.tree.map(lambda p: p + 0.05 * rng.standard_normal(p.shape, np.float32), params)
    act_fn, ens_fn = jax.jit(act.act), jax.jit(act.act_ensemble)
    state = random_state(0, n=1)
    obs = ro.PolicyObs(frames=state.frames, actions=state.actions,
                       pusher=jnp.asarray([[0.1, -0.05]]))  # fmt: skip
    a = np.asarray(act_fn(params, obs, jax.random.key(0)))
    moved = dataclasses.replace(obs, pusher=obs.pusher + 0.05)
    assert not np.allclose(a, act_fn(params, moved, jax.random.key(0)))
    with pytest.raises(ValueError, match="no pusher position"):
        act.act(params, state, jax.random.key(0))
    with pytest.raises(ValueError, match="needs 'pusher'"):
        act.loss(params, {"frames": np.zeros((2, 1, H, H, 3), np.uint8),
                          "actions": np.zeros((2, K, 2), np.float32)}, jax.random.key(0))
    hist, m, steps = act.ensemble_history, cfg.ensemble_window, 6
    frames = rng.integers(0, 256, (steps, H, H, 3), dtype=np.uint8)
    pusher = rng.uniform(-0.2, 0.2, (steps, 2)).astype(np.float32)
    first = ro.initial_observation(jnp.asarray(frames[0]), hist, 2, jnp.asarray(pusher[0]))
    obs, chunks = first, []
    for t in range(steps):
        one = ro.PolicyObs(frames=jnp.asarray(frames[t : t + 1]), actions=jnp.zeros((1, 2)),
                           pusher=jnp.asarray(pusher[t : t + 1]))  # fmt: skip
        chunks.append(np.asarray(act_fn(params, one, jax.random.key(0))))
        # (the ensemble averages unclipped chunks: compare where no chunk reaches the limit)
        assert np.abs(chunks[-1]).max() < LIMIT
        mine = [chunks[s][t - s] for s in range(max(0, t - m + 1), t + 1)]  # oldest first
        w = np.exp(-0.5 * np.arange(len(mine)))
        want = np.clip(np.sum(w[:, None] * np.array(mine), 0) / w.sum(), -LIMIT, LIMIT)
        got = np.asarray(ens_fn(params, obs, jax.random.key(t)))[0]
        np.testing.assert_allclose(got, want, atol=1e-5, err_msg=f"step {t}")
        n = min(t + 1, steps - 1)
        obs = ro.PolicyObs(frames=jnp.concatenate([obs.frames[1:], jnp.asarray(frames[n])[None]]),
                           actions=jnp.concatenate([obs.actions[1:], jnp.asarray(got)[None]]),
                           pusher=jnp.concatenate([obs.pusher[1:],
                                                   jnp.asarray(pusher[n])[None]]))  # fmt: skip


def test_a_few_train_steps_reduce_the_loss(prog):
    """Synthetic demos: the chunk repeats one velocity whose sign is drawn in the frame."""
    cfg = C.load_config(TINY)
    rng = np.random.default_rng(0)
    b = cfg.train.batch_size
    v = rng.uniform(-LIMIT, LIMIT, (b, 1, 2)).astype(np.float32)
    actions = np.repeat(v, K, axis=1)  # [B, K, 2]
    frames = np.where(v[:, :, None, None, :1] > 0, 255, 0).astype(np.uint8)
    frames = np.broadcast_to(frames, (b, 1, H, H, 3)).copy()
    batch = tl.shard_batch({"frames": frames, "actions": actions}, prog.mesh)
    state = tl.init_state(jax.tree.map(jnp.copy, prog.params), prog.optimizer, prog.mesh, 0)
    keys = [jax.random.key(100 + i) for i in range(4)]
    before = np.mean([prog.eval_terms(state.params, batch, k)["loss"] for k in keys])
    p, o = state.params, state.opt_state
    for i in range(30):
        p, o, metrics = prog.train_step(p, o, batch, np.int32(i))
    after = np.mean([prog.eval_terms(p, batch, k)["loss"] for k in keys])
    print(f"loss {before:.4f} -> {after:.4f}")
    assert np.isfinite(float(metrics["loss"])) and after < 0.6 * before
    assert int(o[-1].count) == 30  # the weight average rides in the optimiser state


# ------------------------------------------------------------------ the training script


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """Synthetic demonstrations in the dataset format (no simulator needed to train)."""
    rng = np.random.default_rng(0)
    eps = []
    for n in (20, 14):
        eps.append({"frames": rng.integers(0, 256, (n, H, H, 3), dtype=np.uint8),
                    "actions": rng.uniform(-LIMIT, LIMIT, (n, 2)).astype(np.float32)})  # fmt: skip
    path = tmp_path_factory.mktemp("demos") / "demos"
    write_dataset(path, eps, {"kind": "demos", "action_limit": LIMIT, "resolution": H})
    return str(path)


def run(data, out, *overrides):
    argv = ["--config", TINY, "--data", data, "--out", str(out), "train.progress=false",
            *overrides]  # fmt: skip
    return script.main(argv)


def test_cli_trains_writes_everything_resumes_and_exports_both_policies(data, tmp_path):
    out = tmp_path / "run"
    assert run(data, out) == 0
    want = C.apply_overrides(C.load_config(TINY), ["train.progress=false"])
    assert C.load_json(actl.ACTTrainConfig, out / "config.json") == want
    split = json.loads((out / "split.json").read_text())
    assert len(split["train_episodes"]) == len(split["held_out_episodes"]) == 1
    log = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [1, 2, 3, 4]
    assert {"loss", "grad_norm", "lr", "steps_per_s", "elapsed_s"} <= set(log[0])
    for r in (log[1], log[3]):
        assert {"held_out_loss", "held_out_l1", "held_out_kl",
                "held_out_action_err_m_per_s"} <= set(r)  # fmt: skip
        assert r["held_out_loss"] == pytest.approx(r["held_out_l1"] + 10 * r["held_out_kl"],
                                                   rel=1e-4)  # fmt: skip
        assert 0 <= r["held_out_action_err_m_per_s"] <= 2 * LIMIT * 2**0.5
    assert ck.Checkpointer(out / "checkpoints").steps() == [2, 4]
    model, params, info = actl.load(out)  # the run directory or its params/
    assert model.config == CFG and info["resolution"] == H and info["step"] == 4 and info["ema"]
    chunked = ro.load_policy("act", str(out / "params"))
    assert (chunked.name, chunked.history, chunked.exec_steps, chunked.resolution) == (
        "act", 1, 4, H)  # fmt: skip
    ens = ro.load_policy("act_ensemble", str(out))
    assert (ens.history, ens.exec_steps, ens.info["temporal_ensemble"]) == (4, 1, True)
    for pol, shape in ((chunked, (K, 2)), (ens, (1, 2))):
        obs = ro.initial_observation(jnp.zeros((H, H, 3), jnp.uint8), pol.history, 2)
        assert jax.eval_shape(pol.act, pol.params, obs, jax.random.key(0)).shape == shape
    # resuming continues from the checkpoint
    assert run(data, out, "train.steps=6") == 0
    log = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [1, 2, 3, 4, 5, 6]


def test_cli_validates_in_closed_loop_and_exports_the_best_step(data, tmp_path):
    """val.starts > 0: every evaluation runs ACT's weight average on the simulator; with
    train.keep_best=val_failure the best step is exported (bc_validation.py)."""
    check_closed_loop_validation(lambda out, *o: run(data, out, *o), script, actl.load, TINY, CFG,
                                 tmp_path / "run", tmp_path / "v")  # fmt: skip


@pytest.mark.slow
def test_cli_trains_with_the_pusher_observation(data, tmp_path):
    """``model.net.pusher_obs=true``: the pusher from the dataset's simulator states; a dataset
    without them is refused by name."""
    from wpjax.data import load_dataset

    with pytest.raises(DatasetError, match="pusher_obs needs the simulator states"):
        run(data, tmp_path / "x", "model.net.pusher_obs=true")
    src, rng = load_dataset(data), np.random.default_rng(1)
    eps = [{**src.episode(i), "qpos": rng.uniform(-0.2, 0.2, (int(n), 5)).astype(np.float32)}
           for i, n in enumerate(src.episode_lengths)]  # fmt: skip
    with_q = tmp_path / "demos_q"
    write_dataset(with_q, eps, {"kind": "demos", "action_limit": LIMIT, "resolution": H,
                                "scene": "push_t"})  # fmt: skip
    out = tmp_path / "run"
    assert run(str(with_q), out, "model.net.pusher_obs=true") == 0
    policy = actl.load_policy(out)
    obs = ro.PolicyObs(frames=random_state(0, n=1).frames, actions=jnp.zeros((1, 2)),
                       pusher=jnp.zeros((1, 2)))  # fmt: skip
    assert jax.eval_shape(policy.act, policy.params, obs, jax.random.key(0)).shape == (K, 2)


def test_bad_inputs_are_clear_errors(model, data, tmp_path):
    act, params, _, _ = model
    with pytest.raises(ValueError, match=r"state.frames must be uint8 \[>= 1, H, W, 3\]"):
        act.sample(params, init_state(np.zeros((2, H, H, 1), np.uint8), np.zeros((2, 2))),
                   jax.random.key(0), 2)  # fmt: skip
    with pytest.raises(ValueError, match=r"batch\['actions'\] must be \[1, 8, 2\]"):
        act.loss(params, {"frames": np.zeros((1, 1, H, H, 3), np.uint8),
                          "actions": np.zeros((1, 16, 2), np.float32)},
                 jax.random.key(0))  # fmt: skip
    with pytest.raises(ValueError, match=r"exec_horizon=9 must lie in \[1, net.chunk=8\]"):
        dataclasses.replace(CFG, exec_horizon=9)
    with pytest.raises(ValueError, match="divisible by heads"):
        actl.ACTNetConfig(width=20, heads=8)
    with pytest.raises(ValueError, match="act needs a checkpoint"):
        ro.load_policy("act", None)
    with pytest.raises(DatasetError, match=r"frames are 16x16 pixels .* data.resolution=32"):
        run(data, tmp_path / "x", "data.resolution=32")
    with pytest.raises(DatasetError, match=r"action limit is 0.2 m/s .* model.action_limit=0.1"):
        run(data, tmp_path / "y", "model.action_limit=0.1")
    with pytest.raises(C.ConfigError, match="ensemble_window"):
        run(data, tmp_path / "z", "model.ensemble_window=0")
    (tmp_path / "dp").mkdir()
    ck.save_params(tmp_path / "dp" / "params", {"w": np.zeros(1, np.float32)},
                   {"diffusion_policy": {}, "resolution": H})  # fmt: skip
    with pytest.raises(ck.CheckpointError, match="not an ACT checkpoint"):
        actl.load(tmp_path / "dp")


def test_push_t_config_matches_the_reference():
    cfg = C.load_config("act_push_t")
    assert isinstance(cfg, actl.ACTTrainConfig)
    m, n = cfg.model, cfg.model.net
    assert (n.latent_dim, m.kl_weight, n.encoder_layers, n.decoder_layers) == (32, 10.0, 4, 1)
    assert (n.chunk, m.exec_horizon, m.ensemble_window, m.ensemble_decay) == (16, 8, 16, 0.01)
    assert n.encoder_widths == (64, 128, 256, 512) and n.encoder_blocks == 2  # ResNet-18 layout
    assert cfg.data.resolution == 64 and cfg.train.max_minutes is not None
    net = nnx.eval_shape(lambda: actl.ACTNet(n, rngs=nnx.Rngs(0)))
    count = sum(x.size for x in jax.tree.leaves(nnx.state(net, nnx.Param)))
    assert 18.6e6 < count < 18.8e6  # documented: 18.7M
