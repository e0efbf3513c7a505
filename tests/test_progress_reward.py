"""The progress reward: Bradley–Terry loss, the Reward interface and its gradients,
learning on synthetic monotone videos, the training CLI and the evaluation script."""

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from PIL import Image

from scripts import load_script
from wpjax import config as C
from wpjax import train_loop as tl
from wpjax.data import DatasetError, write_dataset
from wpjax.rewards import progress as P
from wpjax.rewards.encoders import pixel_encoder
from wpjax.rewards.latent import spearman

ROOT = Path(__file__).resolve().parent.parent
TINY = str(ROOT / "configs" / "progress_tiny.py")
STEPS = 24  # per episode; 2 episodes: one trained on, one held out
H = 16
CFG = C.load_config(TINY).model


train_script = load_script("train_progress", "train/progress.py")
eval_script = load_script("eval_progress_reward", "eval/progress_reward.py")


@pytest.fixture(scope="module")
def model():
    return P.ProgressReward.create(CFG, jax.random.key(0, impl="unsafe_rbg"))


def moving_square(rng, length, size=H):
    """Float frames [length, size, size, 3] in [0, 1]: a bright square moving in a straight
    line between two random points (a synthetic video whose progress is monotone in time)."""
    a, b = rng.uniform(2, size - 6, 2), rng.uniform(2, size - 6, 2)
    ys, xs = np.mgrid[:size, :size]
    frames = []
    for u in np.linspace(0, 1, length):
        cy, cx = a + u * (b - a)
        inside = (np.abs(ys + 0.5 - cy - 2) <= 2) & (np.abs(xs + 0.5 - cx - 2) <= 2)
        frames.append(np.where(inside[..., None], 0.95, 0.1) * np.ones(3))
    return np.asarray(frames, np.float32)


def test_bradley_terry_loss_on_hand_values():
    sp = lambda x: np.log1p(np.exp(x))  # noqa: E731
    v, t = jnp.array([0.0, 1.0, 3.0]), jnp.array([0, 1, 2])
    want = (sp(-1.0) + sp(-3.0) + sp(-2.0)) / 3  # −log σ(v_j − v_i) over (0,1), (0,2), (1,2)
    np.testing.assert_allclose(P.bradley_terry_loss(v, t), want, rtol=1e-6)
    perm = jnp.array([2, 0, 1])  # the pairs come from the times, not the order
    np.testing.assert_allclose(P.bradley_terry_loss(v[perm], t[perm]), want, rtol=1e-6)
    np.testing.assert_allclose(P.bradley_terry_loss(v[::-1], t), (sp(1) + sp(3) + sp(2)) / 3,
                               rtol=1e-6)  # fmt: skip
    np.testing.assert_allclose(P.bradley_terry_loss(jnp.zeros(4), jnp.arange(4)), np.log(2))
    # equal times form no pair: only (0, 2) and (1, 2) count
    np.testing.assert_allclose(P.bradley_terry_loss(v, jnp.array([0, 0, 1])),
                               (sp(-3.0) + sp(-2.0)) / 2, rtol=1e-6)  # fmt: skip


def test_chunk_lengths_mask_the_padding(model):
    """A padded chunk with ``length`` k has the loss of its first k frames: the start, the goal
    (frame k - 1) and the queries come from them alone, whatever the padding holds."""
    reward, params = model
    rng = np.random.default_rng(0)
    frames = (rng.uniform(size=(2, 12, H, H, 3)) * 255).astype(np.uint8)
    k = CFG.queries  # every frame of the first k is a query: the draw is a permutation
    padded = frames.copy()
    padded[:, k:] = 255 - padded[:, k:]  # garbage past the length
    key = jax.random.key(1)
    lengths = np.array([k, k], np.int32)
    got = reward.loss(params, {"frames": padded, "length": lengths}, key)
    want = reward.loss(params, {"frames": frames[:, :k]}, key)
    np.testing.assert_allclose(got, want, rtol=1e-5)
    full = reward.loss(params, {"frames": padded, "length": np.array([12, 12], np.int32)}, key)
    assert np.isfinite(full) and abs(float(full) - float(got)) > 1e-6
    with pytest.raises(ValueError, match=r"batch\['length'\] must be int \[2\]"):
        reward.loss(params, {"frames": padded, "length": np.array([4.0, 4.0])}, key)
    with pytest.raises(ValueError, match="min_chunk=3.*model.queries in \\[2, 3\\]"):
        dataclasses.replace(C.load_config(TINY), data=P.ProgressDataConfig(chunk=8, min_chunk=3))
    with pytest.raises(ValueError, match="min_chunk must be 0 or in \\[2, chunk=8\\]"):
        P.ProgressDataConfig(chunk=8, min_chunk=9)


def test_reward_interface_jit_vmap_and_conventions(model):
    reward, params = model
    rng = np.random.default_rng(1)
    frames = rng.integers(0, 256, (2, 6, H, H, 3)).astype(np.uint8)
    actions = rng.normal(size=(2, 6, 2)).astype(np.float32)
    goal = P.ProgressGoal(start=frames[:, 0], goal=frames[:, -1])
    fn = jax.jit(jax.vmap(reward.reward, in_axes=(None, 0, 0, 0)))
    r = fn(params, frames, actions, goal)
    assert r.shape == (2, 6) and r.dtype == jnp.float32 and np.isfinite(r).all()
    # float frames in [0, 1] mean the same as uint8 frames
    floats = P.ProgressGoal(goal.start / np.float32(255), goal.goal / np.float32(255))
    np.testing.assert_allclose(fn(params, frames / np.float32(255), actions, floats), r,
                               rtol=1e-5, atol=1e-5)  # fmt: skip
    # a frame's value depends on it, the start and the goal only, not on the other frames
    part = jax.jit(reward.values)(params, frames[0, 2:4], frames[0, 0], frames[0, -1])
    np.testing.assert_allclose(part, r[0, 2:4], rtol=1e-5, atol=1e-5)
    # the training loss, with and without the random-shift augmentation
    shifted = P.ProgressReward(dataclasses.replace(reward.config, shift=2), reward.graphdef,
                               reward.encoder)  # fmt: skip
    for m in (reward, shifted):
        loss = jax.jit(m.loss)(params, {"frames": frames}, jax.random.key(0))
        assert loss.shape == () and np.isfinite(loss)
    with pytest.raises(ValueError, match="actions must be"):
        reward.reward(params, frames[0], actions[0, :3], P.ProgressGoal(frames[0, 0], frames[0, 1]))
    with pytest.raises(ValueError, match="start .* and goal"):
        reward.values(params, frames[0], frames[0, 0, :8], frames[0, 1])
    with pytest.raises(ValueError, match="batch\\['frames'\\]"):
        reward.loss(params, {"frames": frames[0]}, jax.random.key(0))


def test_grad_wrt_frames_and_actions_matches_finite_differences():
    cfg = dataclasses.replace(CFG, action_cost=0.5)
    reward, params = P.ProgressReward.create(cfg, jax.random.key(3, impl="unsafe_rbg"))
    rng = np.random.default_rng(2)
    frames = jnp.asarray(rng.uniform(0, 1, (4, H, H, 3)), jnp.float32)
    actions = jnp.asarray(rng.normal(size=(4, 2)) * 0.1, jnp.float32)
    goal = P.ProgressGoal(jnp.asarray(rng.uniform(0, 1, (H, H, 3)), jnp.float32),
                          jnp.asarray(rng.uniform(0, 1, (H, H, 3)), jnp.float32))  # fmt: skip
    weights = jnp.asarray(rng.normal(size=4), jnp.float32)

    def scalar(f, a, g):
        return jnp.dot(weights, reward.reward(params, f, a, g))

    gf, ga, gg = jax.jit(jax.grad(scalar, argnums=(0, 1, 2)))(frames, actions, goal)
    for g in (gf, ga, gg.start, gg.goal):
        assert np.isfinite(g).all() and np.abs(g).max() > 0
    np.testing.assert_allclose(ga, -2 * 0.5 * weights[:, None] * actions, rtol=1e-5, atol=1e-7)
    fn = jax.jit(scalar)
    for i, (x, g) in enumerate(((frames, gf), (goal.start, gg.start))):  # directional FD
        d = jnp.asarray(rng.normal(size=x.shape), jnp.float32)
        eps = 1e-2
        if i == 0:
            fd = (fn(x + eps * d, actions, goal) - fn(x - eps * d, actions, goal)) / (2 * eps)
        else:
            plus, minus = (dataclasses.replace(goal, start=x + s * eps * d) for s in (1, -1))
            fd = (fn(frames, actions, plus) - fn(frames, actions, minus)) / (2 * eps)
        np.testing.assert_allclose(fd, jnp.vdot(g, d), rtol=3e-2, atol=1e-4)
    d = jnp.asarray(rng.normal(size=actions.shape), jnp.float32)
    fd = (fn(frames, actions + 1e-2 * d, goal) - fn(frames, actions - 1e-2 * d, goal)) / 2e-2
    np.testing.assert_allclose(fd, jnp.vdot(ga, d), rtol=1e-2, atol=1e-5)


def test_training_on_synthetic_monotone_videos_raises_spearman():
    cfg = dataclasses.replace(CFG, queries=0)  # every frame of the 8-frame chunks
    reward, params = P.ProgressReward.create(cfg, jax.random.key(0, impl="unsafe_rbg"))
    rng = np.random.default_rng(0)
    test = np.stack([moving_square(rng, 8) for _ in range(16)])  # [16, 8, H, H, 3]
    values = jax.jit(jax.vmap(reward.chunk_values, in_axes=(None, 0)))

    def mean_rho(p):
        return np.mean(np.nan_to_num([spearman(v, np.arange(8)) for v in values(p, test)]))

    optimizer, schedule = tl.make_optimizer(tl.OptimConfig(lr=3e-3, warmup_steps=5), 0)
    mesh = tl.data_mesh()
    state = tl.init_state(params, optimizer, mesh, seed=0)
    step = tl.make_train_step(reward.loss, optimizer, schedule, mesh, seed=0)
    before = mean_rho(state.params)
    p, o = state.params, state.opt_state
    losses = []
    for s in range(200):
        batch = {"frames": np.stack([moving_square(rng, 8) for _ in range(8)])}
        p, o, m = step(p, o, tl.shard_batch(batch, mesh), np.int32(s))
        losses.append(float(m["loss"]))
    after = mean_rho(p)
    assert np.mean(losses[-20:]) < np.mean(losses[:20]) - 0.1
    assert after > 0.8 and after > before + 0.3, (before, after)


def test_freeze_encoder_and_external_encoder():
    def encode(p, images):  # any encode(params, images) -> [N, D]: pooled pixels, mapped
        return images.reshape(images.shape[0], -1, 3).mean(1) @ p["w"]

    enc_params = {"w": jnp.ones((3, CFG.feature_dim))}
    reward, params = P.ProgressReward.create(CFG, jax.random.key(1), encode, enc_params)
    chunks = np.random.default_rng(0).integers(0, 256, (2, 5, H, H, 3)).astype(np.uint8)
    optimizer = P.freeze_encoder(optax.adamw(1e-2, weight_decay=0.1))
    grads = jax.jit(jax.grad(reward.loss))(params, {"frames": chunks}, jax.random.key(0))
    new = jax.jit(
        lambda g, p: optax.apply_updates(p, optimizer.update(g, optimizer.init(p), p)[0])
    )(grads, params)
    np.testing.assert_array_equal(new["encoder"]["w"], params["encoder"]["w"])
    moved = jax.tree.leaves(jax.tree.map(lambda a, b: jnp.any(a != b), new["net"], params["net"]))
    assert any(bool(x) for x in moved)
    # an encoder of wpjax.rewards.encoders plugs in as it is
    encode4, enc4_params = pixel_encoder(4)  # 4 × 4 × 3 = 48 features
    pix, pix_params = P.ProgressReward.create(dataclasses.replace(CFG, feature_dim=48),
                                              jax.random.key(2), encode4, enc4_params)  # fmt: skip
    assert jax.jit(pix.chunk_values)(pix_params, chunks[0]).shape == (5,)
    bad, bad_params = P.ProgressReward.create(dataclasses.replace(CFG, feature_dim=8),
                                              jax.random.key(1), encode, enc_params)  # fmt: skip
    with pytest.raises(ValueError, match="model.feature_dim=8"):
        jax.eval_shape(bad.values, bad_params, chunks[0], chunks[0, 0], chunks[0, -1])


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """Two episodes of STEPS frames (a square moving along random segments of 8 steps),
    written in the dataset format with the square's centre as the pose of one body (no
    simulator, no qpos: the evaluation's reference has no pusher)."""
    path = tmp_path_factory.mktemp("video") / "squares"
    rng = np.random.default_rng(0)
    episodes = []
    ys, xs = np.mgrid[:H, :H]
    for _ in range(2):
        frames = np.concatenate([moving_square(rng, 8) for _ in range(STEPS // 8)])
        frames = np.round(frames * 255).astype(np.uint8)  # [STEPS, H, H, 3]
        bright = frames.mean(-1) > 128  # the square's pixels: its centre is the object's pose
        centre = np.stack([(bright * g).sum((1, 2)) / bright.sum((1, 2)) for g in (xs, ys)], -1)
        poses = np.concatenate([centre / H * 0.1, np.zeros((STEPS, 1))], -1)[:, None]
        episodes.append({"frames": frames, "actions": np.zeros((STEPS, 2), np.float32),
                         "poses": poses.astype(np.float32)})  # fmt: skip
    write_dataset(path, episodes, {"scene": "synthetic", "dt": 0.18})
    return str(path)


def train(data, out, *overrides):
    return train_script.main(["--config", TINY, "--data", data, "--out", str(out), *overrides])


def test_cli_trains_resumes_and_evaluates(data, tmp_path):
    a = tmp_path / "a"
    assert train(data, a) == 0
    assert C.load_json(P.ProgressTrainConfig, a / "config.json") == C.load_config(TINY)
    split = json.loads((a / "split.json").read_text())
    assert len(split["train_episodes"]) == len(split["held_out_episodes"]) == 1
    log = [json.loads(x) for x in (a / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [1, 2, 3, 4]
    assert {"held_out_loss", "held_out_spearman"} <= set(log[3])
    assert all(np.isfinite(r["loss"]) for r in log) and -1 <= log[3]["held_out_spearman"] <= 1
    reward, params, info = P.load(a / "params")
    assert info["chunk"] == 8 and info["dt"] == pytest.approx(0.18) and info["step"] == 4
    assert info["min_chunk"] == 8

    v = tmp_path / "v"  # chunks of 4-8 steps
    assert train(data, v, f"data.min_chunk={CFG.queries}", "train.steps=2") == 0
    log_v = [json.loads(x) for x in (v / "metrics.jsonl").read_text().splitlines()]
    assert all(np.isfinite(r["loss"]) for r in log_v)
    assert P.load(v / "params")[2]["min_chunk"] == CFG.queries

    b = tmp_path / "b"  # interrupted after 2 steps, then resumed: the same parameters
    train(data, b, "train.steps=2")
    train(data, b)
    _, params_b, _ = P.load(b / "params")
    for x, y in zip(jax.tree.leaves(params), jax.tree.leaves(params_b), strict=True):
        np.testing.assert_array_equal(x, y)

    f = tmp_path / "f"  # fine-tuned from a: the first step's learning rate is 0 (warm-up)
    assert train(data, f, f"init={a / 'params'}", "train.steps=1") == 0
    for x, y in zip(jax.tree.leaves(params), jax.tree.leaves(P.load(f / "params")[1]),
                    strict=True):  # fmt: skip
        np.testing.assert_array_equal(x, y)
    with pytest.raises(C.ConfigError, match=r"model differs .* width \(16 vs 8\)"):
        train(data, tmp_path / "g", f"init={a / 'params'}", "model.width=8")
    assert not (tmp_path / "g").exists()

    out = tmp_path / "eval" / "progress.json"
    argv = ["--run", str(a), "--factors", "1,2", "--chunks", "3", "--plot-runs", "2",
            "--out", str(out)]  # fmt: skip
    assert eval_script.main(argv) == 0
    doc = json.loads(out.read_text())
    rows = [r for r in doc["rows"] if r["what"] == "length"]
    assert [r["steps"] for r in rows] == [8, 16]
    assert all(r["chunks"] == 3 and -1 <= r["spearman_mean"] <= 1 for r in rows)
    held_out = json.loads((a / "split.json").read_text())["held_out_episodes"]
    assert all(1 <= r["episodes"] <= min(3, len(held_out)) for r in rows)
    assert all(-1 <= r["reference_object_spearman_mean"] <= 1 for r in rows)
    assert all(-1 <= r["reference_object_two_sided_spearman_mean"] <= 1 for r in rows)
    assert all(r["reference_state_spearman_mean"] is None for r in rows)  # no qpos: no pusher
    assert all(r["reference_state_two_sided_spearman_median"] is None for r in rows)
    targets = [r for r in doc["rows"] if r["what"] == "target"]
    assert [t["factor"] for t in targets] == [1.0]
    assert doc["episodes_from"] == "held_out" and set(doc["provenance"]) >= {"command", "jax"}
    image = np.asarray(Image.open(out.parent / "figures" / "progress.png"))
    assert image.shape[1] == 2 * 360 and image.min() < 100
    with pytest.raises(SystemExit, match="32 steps does not fit the held_out episodes"):
        eval_script.main(["--run", str(a), "--factors", "4", "--out", str(out)])


def test_reference_ranks_time_by_ground_truth_distance_to_the_goal():
    """A straight approach to the last pose ranks time perfectly; a there-and-back chunk
    (the object ends where it started) does not; the pusher enters only the state reference."""
    n = 9
    u = np.linspace(0, 1, n)
    approach = np.stack([0.1 * u, np.zeros(n), np.zeros(n)], -1)  # x from 0 to 10 cm
    back = np.stack([0.1 * np.minimum(u, 1 - u), np.zeros(n), np.zeros(n)], -1)  # out and back
    poses = np.concatenate([approach, back])[:, None]  # [2n, 1, 3]
    starts = np.array([0, n])
    ref = eval_script.reference_spearman(poses, None, starts, n, (2 * np.pi,))
    assert ref["state"] is None and ref["state_two_sided"] is None
    np.testing.assert_allclose(ref["object"][0], 1.0)
    np.testing.assert_allclose(ref["object_two_sided"][0], 1.0)
    d = np.abs(back[:, 0] - back[-1, 0])  # the hand-computed distance to the goal
    assert ref["object"][1] == pytest.approx(spearman(-d, np.arange(n)))
    assert ref["object"][1] < 0.5
    # out and back: start and goal coincide, so distance from the start minus distance to the
    # goal is 0 everywhere, which ranks nothing
    assert ref["object_two_sided"][1] == pytest.approx(0.0, abs=1e-6)
    # an object that waits, then reaches the goal by a detour: on the way out its distance to
    # the goal grows for a while; its distance from the start grows too, so the two-sided score
    # keeps rising and ranks time perfectly
    x = 0.1 * np.array([0, 0.01, 0.02, 0.3, 0.5, 0.7, 0.85, 0.95, 1.0])
    y = 0.1 * np.array([0, 0, 0, 0.4, 0.7, 0.8, 0.6, 0.3, 0])
    ref_d = eval_script.reference_spearman(np.stack([x, y, 0 * x], -1)[:, None], None,
                                           np.array([0]), n, (2 * np.pi,))
    t = np.arange(n)
    dg = np.hypot(x - x[-1], y - y[-1])  # hand-computed distance to the goal
    assert ref_d["object"][0] == pytest.approx(spearman(-dg, t)) == pytest.approx(0.95)
    assert ref_d["object_two_sided"][0] == pytest.approx(1.0)
    # a pusher that goes far out and comes back while the object approaches lowers the state
    # reference below the object reference
    pusher = np.zeros((2 * n, 2), np.float32)
    pusher[:n, 1] = np.minimum(u, 1 - u)  # out to 50 cm and back to where it ends
    ref_p = eval_script.reference_spearman(poses, pusher, starts, n, (2 * np.pi,))
    np.testing.assert_allclose(ref_p["object"], ref["object"])
    np.testing.assert_allclose(ref_p["object_two_sided"], ref["object_two_sided"])
    assert ref_p["state"][0] < ref["object"][0] - 0.05
    assert ref_p["state_two_sided"] is not None


def test_cli_errors_clearly_on_bad_input(data, tmp_path):
    out = tmp_path / "long"
    with pytest.raises(DatasetError, match="100 steps is longer than every selected episode"):
        train(data, out, "data.chunk=100")
    assert not out.exists()  # nothing written
    with pytest.raises(DatasetError, match="data.resolution=32"):
        train(data, out, "data.resolution=32")
    with pytest.raises(C.ConfigError, match="data.chunk"):
        train(data, out, "data.chunk=1")
    proc = subprocess.run(
        [sys.executable, str(ROOT / "train" / "progress.py"), "--config", TINY, "--data",
         str(tmp_path / "missing"), "--out", str(out)],
        capture_output=True, text=True, cwd=ROOT,
    )  # fmt: skip
    assert proc.returncode == 2 and "error:" in proc.stderr and "does not exist" in proc.stderr


def test_turned_goals_term_adds_a_yaw_ranking_loss(model):
    """The turned-goals term is ``turn_weight`` times the Bradley–Terry loss of the turned
    frames' values (same start and goal) with smaller |δ| preferred; the batch is checked."""
    reward, params = model
    rng = np.random.default_rng(3)
    chunk = jnp.asarray(np.round(moving_square(rng, 8) * 255).astype(np.uint8))
    turned = jnp.asarray(np.round(moving_square(rng, 3) * 255).astype(np.uint8))
    turn = jnp.array([0.0, 2.0, 1.0])
    key = jax.random.key(5)
    plain = reward.example_loss(params, chunk, key)
    v = reward.values(params, turned, chunk[0], chunk[-1])
    want = P.bradley_terry_loss(v, -turn)  # pairs: 0 over 1, 0 over 2, 2 (1 rad) over 1 (2 rad)
    sp = jax.nn.softplus
    by_hand = (sp(v[1] - v[0]) + sp(v[2] - v[0]) + sp(v[1] - v[2])) / 3
    np.testing.assert_allclose(want, by_hand, rtol=1e-5)
    for w in (1.0, 0.5):
        r = dataclasses.replace(reward, config=dataclasses.replace(reward.config, turn_weight=w))
        got = r.example_loss(params, chunk, key, turned=turned, turn=turn)
        np.testing.assert_allclose(got, plain + w * want, rtol=1e-5)
    batch = {"frames": chunk[None], "turned": turned[None], "turn": turn[None]}
    one = reward.example_loss(params, chunk, jax.random.split(key, 1)[0], turned=turned,
                              turn=turn)  # fmt: skip
    np.testing.assert_allclose(reward.loss(params, batch, key), one, rtol=1e-5)
    with pytest.raises(ValueError, match="come together; got only turned"):
        reward.loss(params, {"frames": chunk[None], "turned": turned[None]}, key)
    with pytest.raises(ValueError, match=r"batch\['turn'\] must be \[1, 3\]"):
        reward.loss(params, {**batch, "turn": turn}, key)
    with pytest.raises(ValueError, match=r"batch\['turned'\] must be \[1, K"):
        reward.loss(params, {**batch, "turned": turned}, key)
    with pytest.raises(ValueError, match="turns must be 0"):
        dataclasses.replace(CFG, turns=1)


def test_turned_goal_images_turn_only_the_t():
    from wpjax.agent import tasks
    from wpjax.sim import make_scene

    scene = make_scene("push_t", resolution=16)
    state = scene.reset(jax.random.key(0))
    goal = jnp.asarray(scene.goal)
    out = jax.jit(lambda s: tasks.turned_goal_images(scene, s, goal, jnp.array([0.0, 1.5])))(state)
    assert out.shape == (2, 16, 16, 3) and out.dtype == jnp.uint8
    np.testing.assert_array_equal(out[0], tasks.goal_image(scene, state, goal))
    turned = goal.at[0, 2].add(1.5)
    np.testing.assert_array_equal(out[1], tasks.goal_image(scene, state, turned))
    assert np.abs(out[0].astype(int) - out[1].astype(int)).sum() > 0


def test_moved_goal_images_shift_and_turn_the_t():
    from wpjax.agent import tasks
    from wpjax.sim import make_scene

    scene = make_scene("push_t", resolution=16)
    state = scene.reset(jax.random.key(0))
    goal = jnp.asarray(scene.goal)
    moves = jnp.array([[0.0, 0.0, 0.0], [0.05, -0.025, 0.0], [0.0, 0.0, 1.5]])
    out = jax.jit(lambda s: tasks.moved_goal_images(scene, s, goal, moves))(state)
    assert out.shape == (3, 16, 16, 3) and out.dtype == jnp.uint8
    np.testing.assert_array_equal(out[0], tasks.goal_image(scene, state, goal))
    shifted = goal.at[0, :2].add(jnp.array([0.05, -0.025]))
    np.testing.assert_array_equal(out[1], tasks.goal_image(scene, state, shifted))
    turned = tasks.turned_goal_images(scene, state, goal, jnp.array([1.5]))
    np.testing.assert_array_equal(out[2], turned[0])
    with pytest.raises(ValueError, match=r"moves must be \[K, 3\]"):
        tasks.moved_goal_images(scene, state, goal, jnp.zeros((2, 2)))


def test_turn_batch_turns_the_goal_or_any_frame_with_the_goal_yaw():
    calls = []

    def turner(qpos, offsets, yaw_from=None):
        calls.append((qpos, yaw_from))
        return np.zeros((*offsets.shape, 2, 2, 3), np.uint8)

    qpos = np.arange(3 * 5 * 4, dtype=np.float32).reshape(3, 5, 4)  # [B, L, nq]
    rng = np.random.default_rng(0)
    out = train_script.turn_batch(turner, {"qpos": qpos}, 5, 4, rng)
    assert out["turned"].shape == (3, 4, 2, 2, 3) and np.all(out["turn"][:, 0] == 0)
    assert np.all((out["turn"] >= 0) & (out["turn"] <= np.pi))
    np.testing.assert_array_equal(calls[-1][0], qpos[:, -1])  # the goal frames
    assert calls[-1][1] is None
    lengths = np.array([1, 3, 5])  # variable chunks: draw only inside each
    for _ in range(20):
        train_script.turn_batch(turner, {"qpos": qpos, "length": lengths}, 5, 4, rng, "any")
        at, yaw_from = calls[-1]
        np.testing.assert_array_equal(yaw_from, qpos[np.arange(3), lengths - 1])
        t = [int(np.flatnonzero((qpos[i] == at[i]).all(axis=1))[0]) for i in range(3)]
        assert t[0] == 0 and 0 <= t[1] < 3 and 0 <= t[2] < 5
    with pytest.raises(ValueError, match="turn_at must be goal or any"):
        dataclasses.replace(CFG, turn_at="start")


def test_turner_gives_the_t_the_goal_yaw_where_it_stands(play_push_t16):
    from wpjax.agent import tasks
    from wpjax.data import load_dataset
    from wpjax.sim import make_scene

    ds = load_dataset(play_push_t16)
    cfg = dataclasses.replace(C.load_config(TINY), model=dataclasses.replace(CFG, turns=2))
    turner = train_script.make_turner(ds, cfg)
    q = np.asarray(ds.episode(0)["qpos"][[0, -1]], np.float32)  # two states of episode 0
    scene = make_scene("push_t", **ds.metadata["scene_config"])
    out = turner(q[:1], np.array([[0.0, 0.7]]), yaw_from=q[1:2])
    state = scene.set_state(None, q[0])
    pose = scene.poses(state).at[0, 2].set(scene.poses(scene.set_state(None, q[1]))[0, 2])
    want = tasks.turned_goal_images(scene, state, pose, jnp.array([0.0, 0.7]))
    np.testing.assert_array_equal(out[0], np.asarray(want))
    yaws = [float(scene.poses(scene.set_state(None, x))[0, 2]) for x in q]
    if abs(np.angle(np.exp(1j * (yaws[1] - yaws[0])))) > 0.1:  # the goal's yaw was applied
        assert not np.array_equal(out, turner(q[:1], np.array([[0.0, 0.7]])))


def test_cli_trains_with_turned_goals_on_push_t(play_push_t16, data, tmp_path):
    out = tmp_path / "turns"
    assert train(play_push_t16, out, "model.turns=3", "train.steps=2") == 0
    log = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert all(np.isfinite(r["loss"]) for r in log)
    assert -1 <= log[-1]["held_out_turn_spearman"] <= 1
    assert P.load(out / "params")[0].config.turns == 3
    anywhere = tmp_path / "turns_any"
    assert train(play_push_t16, anywhere, "model.turns=2", "model.turn_at=any",
                 "train.steps=1") == 0
    assert P.load(anywhere / "params")[0].config.turn_at == "any"
    bad = tmp_path / "bad"
    with pytest.raises(DatasetError, match="turns the T of a push_t dataset with field 'qpos'"):
        train(data, bad, "model.turns=3")
    assert not bad.exists()
