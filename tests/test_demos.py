"""The demonstrator: keeps successful episodes only, trims them, writes a dataset that restores.

MJX compiles slowly on the CPU, so the checks use a scripted round runner (one compiled
simulation program, also used to replay the written dataset) instead of the oracle's search;
the oracle itself runs in the ``slow`` end-to-end test.
"""

import dataclasses
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wpjax.baselines import demos
from wpjax.data import load_dataset
from wpjax.sim import make_scene
from wpjax.sim.geometry import object_sdf
from wpjax.sim.metrics import pose_errors

H, S, HOLD = 16, 6, 3
SCENE = make_scene("push_t", resolution=H)
PUSH = jnp.array([-0.1, 0.0])  # m/s, along -x
CRIT = demos.DemoCriterion(pos_m=0.025, yaw_rad=0.3, hold_steps=HOLD)


def near_goal(pusher_side: float):
    """The T 4 cm from the goal along +x at the goal yaw; the pusher touching it on the +x side
    (a push along -x brings it home in two steps) or 12 cm away on the -x side (the push moves
    the pusher away: the T never moves)."""
    t = jnp.asarray(SCENE.goal).at[0, 0].add(0.04)  # [1, 3]
    ray = t[0, :2] + jnp.linspace(0.0, 0.15, 301)[:, None] * jnp.array([1.0, 0.0])
    d_obj, _ = object_sdf(SCENE.table, SCENE.n_objects, ray, t, jnp.zeros(2))
    behind = ray[jnp.argmax(d_obj[0] > SCENE.config.pusher_radius + 0.002)]
    away = t[0, :2] - jnp.array([0.12, 0.0])
    return SCENE.state_from_poses(t, jnp.where(pusher_side > 0, behind, away))


def good_start(key):
    return jax.random.uniform(key) < 0.5


def reset_fn(key):
    return near_goal(jnp.where(good_start(key), 1.0, -1.0))


@jax.jit
def simulate(starts, actions):
    """States after each action, ``[B, T]``, for starts ``[B]`` and actions ``[B, T, 2]``."""

    def one(s, a):
        return jax.lax.scan(lambda st, x: (SCENE.step(st, x),) * 2, s, a)[1]

    return jax.vmap(one)(starts, actions)


def scripted_runner(scene, starts, key):
    """Push along -x for S steps (the contract of demos.RoundRunner)."""
    b = starts.qpos.shape[0]
    actions = jnp.broadcast_to(PUSH, (b, S, 2))
    traj = simulate(starts, actions)
    return types.SimpleNamespace(actions=actions, qpos=traj.qpos, qvel=traj.qvel,
                                 num_steps=jnp.full((b,), S, jnp.int32))  # fmt: skip


def pattern(seed, n):
    keys = jax.random.split(jax.random.PRNGKey(seed), n)
    return np.asarray(jax.vmap(good_start)(keys))


SEED = next(s for s in range(1, 99) if pattern(s, 6).tolist()[:4] == [False, True, True, True])


def make(out, num=2, **kw):
    kw = dict(dict(resolution=H, round_size=2, max_starts=6, criterion=CRIT,
                   runner=scripted_runner, reset_fn=reset_fn, scene=SCENE, verbose=False), **kw)
    return demos.make_demos(out, num, SEED, **kw)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos") / "demos"
    make(out)
    return load_dataset(out, verify=True)


def test_only_successful_episodes_trimmed_with_a_hold(dataset):
    md = dataset.metadata
    assert md["kind"] == "demos" and md["seed"] == SEED and md["resolution"] == H
    assert md["success_pos_m"] == 0.025 and md["hold_steps"] == HOLD
    # starts 0..3 ran (two rounds of two); start 0 fails, 1 and 2 succeed: num = 2 reached
    assert [e["start_index"] for e in md["episodes"]] == [1, 2]
    assert md["starts_tried"] == 4 and md["success_rate"] == 0.75
    assert dataset.num_episodes == 2
    for i, rec in enumerate(md["episodes"]):
        ep = dataset.episode(i)
        j = rec["success_step"]
        assert j == 2 and rec["held_success"]  # the push gets the T home after two steps
        assert rec["length"] == len(ep["actions"]) == j + HOLD + 1
        np.testing.assert_array_equal(ep["actions"][:j], np.broadcast_to(PUSH, (j, 2)))
        np.testing.assert_array_equal(ep["actions"][j:], 0.0)  # the hold, and the last step
        pos, yaw = pose_errors(jnp.asarray(ep["poses"][:, 0]), SCENE.goal[0])
        ok = np.asarray((pos < 0.025) & (yaw < 0.3))
        assert not ok[:j].any() and ok[j:].all()  # first success at j; the T stays home
        # the first step is the documented start
        key = jax.random.split(jax.random.PRNGKey(SEED), 6)[rec["start_index"]]
        start = reset_fn(key)
        np.testing.assert_array_equal(ep["qpos"][0], start.qpos)
        np.testing.assert_array_equal(ep["qvel"][0], start.qvel)


def test_dataset_restores_exactly_into_the_scene(dataset):
    render = jax.jit(jax.vmap(lambda q, v: SCENE.render(SCENE.set_state(None, q, v))))
    for i in range(dataset.num_episodes):
        ep = dataset.episode(i)
        np.testing.assert_array_equal(render(ep["qpos"], ep["qvel"]), ep["frames"])
    # restore mid-episode states (the success step and the first hold step) and replay the
    # stored actions: every later stored state comes back
    rows = [(0, 2), (1, 3)]
    eps = [dataset.episode(i) for i, _ in rows]
    starts = jax.tree.map(lambda *x: jnp.stack(x), *[
        SCENE.set_state(None, ep["qpos"][t], ep["qvel"][t]) for ep, (_, t) in zip(eps, rows,
                                                                                  strict=True)])
    acts = np.zeros((2, S, 2), np.float32)
    for b, (ep, (_, t)) in enumerate(zip(eps, rows, strict=True)):
        n = len(ep["actions"]) - t - 1
        acts[b, :n] = ep["actions"][t : t + n]
    traj = simulate(starts, jnp.asarray(acts))  # the runner's compiled program
    for b, (ep, (_, t)) in enumerate(zip(eps, rows, strict=True)):
        n = len(ep["actions"]) - t - 1
        np.testing.assert_allclose(traj.qpos[b, :n], ep["qpos"][t + 1 :], atol=1e-6)
        np.testing.assert_allclose(traj.qvel[b, :n], ep["qvel"][t + 1 :], atol=1e-5)


def test_interrupted_runs_resume_and_settings_are_checked(dataset, tmp_path):
    out = tmp_path / "demos"
    calls = []

    def failing_second_round(scene, starts, key):
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("interrupted")
        return scripted_runner(scene, starts, key)

    failing_second_round.__qualname__ = "scripted_runner"  # the same runner, as far as it knows
    with pytest.raises(RuntimeError, match="interrupted"):
        make(out, runner=failing_second_round)
    assert not out.exists() and (tmp_path / "demos.work" / "round_0000.npz").is_file()
    with pytest.raises(ValueError, match="different settings.*max_starts"):
        make(out, max_starts=8)
    calls.clear()
    make(out, runner=failing_second_round)  # round 0 is read back, round 1 runs
    assert len(calls) == 1
    again = load_dataset(out, verify=True)
    for name in dataset.fields:
        np.testing.assert_array_equal(again[name], dataset[name])
    assert not (tmp_path / "demos.work").exists()
    # fewer wanted than found: the lowest start indices; none found: an error, nothing written
    one = load_dataset(make(tmp_path / "one", num=1, keep_work=True))
    assert (tmp_path / "one.work" / "round_0000.npz").is_file()
    assert [e["start_index"] for e in one.metadata["episodes"]] == [1]

    def never(scene, starts, key):
        log = scripted_runner(scene, starts, key)
        return types.SimpleNamespace(**{**vars(log), "num_steps": jnp.zeros_like(log.num_steps)})

    with pytest.raises(ValueError, match="no episode met the criterion in 6 starts"):
        make(tmp_path / "none", runner=never)
    assert not (tmp_path / "none").exists()


def test_later_rounds_may_change_round_size_and_replans(tmp_path):
    """A work directory's later rounds may batch more starts and allow fewer re-plans; each
    round keeps the starts it covered, and the other settings are still checked."""
    out, work = tmp_path / "demos", tmp_path / "demos.work"
    sizes, fail = [], [True]

    def recording(scene, starts, key):
        sizes.append(int(starts.qpos.shape[0]))
        if len(sizes) == 2 and fail[0]:
            raise RuntimeError("interrupted")
        return scripted_runner(scene, starts, key)

    recording.__qualname__ = "scripted_runner"
    with pytest.raises(RuntimeError, match="interrupted"):
        make(out, num=3, runner=recording)  # round 0 (starts 0-1) is kept
    fewer = dataclasses.replace(demos.DEFAULT_BUDGETS, max_replans=5)
    with pytest.raises(ValueError, match="different settings.*budgets"):
        make(out, num=3, budgets=dataclasses.replace(fewer, children=3))
    sizes[:], fail[0] = [], False
    ds = load_dataset(make(out, num=3, round_size=3, budgets=fewer, keep_work=True,
                           runner=recording))  # fmt: skip
    assert sizes == [3]  # only round 1 ran, with 3 starts
    rounds = [{k: r[k] for k in ("first", "round_size", "max_replans", "tried", "kept")}
              for r in ds.metadata["rounds"]]  # fmt: skip
    assert rounds == [dict(first=0, round_size=2, max_replans=9, tried=2, kept=1),
                      dict(first=2, round_size=3, max_replans=5, tried=3, kept=3)]
    # starts 1, 2 and 3 succeed (start 0 fails): the lowest three
    assert [e["start_index"] for e in ds.metadata["episodes"]] == [1, 2, 3]
    # a round file from before rounds recorded their layout takes the first settings' one
    with np.load(work / "round_0000.npz") as z:
        old = {k: z[k] for k in z.files if k not in ("first", "round_size", "max_replans")}
    np.savez(work / "round_0000.npz", **old)
    again = load_dataset(make(tmp_path / "again", num=3, round_size=3, budgets=fewer,
                              work_dir=work, keep_work=True))  # fmt: skip
    assert again.metadata["rounds"][0]["round_size"] == 2
    np.testing.assert_array_equal(again["actions"], ds["actions"])
    (work / "round_0001.npz").write_bytes(b"not a round")
    with pytest.raises(ValueError, match="round_0001.npz: not a readable demonstration round"):
        make(tmp_path / "bad", num=3, work_dir=work)


@pytest.mark.parametrize("argv, message", [
    (["--num", "2", "--seed", "100", "--out", "x"], "eval/baselines_push_t.py"),
    (["--num", "2", "--seed", "0", "--out", "x"], "eval/oracle_push_t.py"),
    (["--num", "0", "--out", "x"], "--num must be >= 1"),
    (["--num", "5", "--max-starts", "3", "--out", "x"], "--max-starts (3) must be >= --num"),
    (["--num", "2", "--success-cm", "0", "--out", "x"], "--success-cm"),
    (["--num", "2", "--exec-steps", "5", "--out", "x"], "exceeds the MPC window"),
    (["--num", "2", "--resolution", "4", "--out", "x"], "--resolution must be >= 8"),
    (["--num", "2", "--devices", "0", "--out", "x"], "--devices: devices=0: this host has"),
])  # fmt: skip
def test_cli_errors_clearly(argv, message, capsys):
    with pytest.raises(SystemExit) as e:
        demos.main(argv)
    assert e.value.code == 2 and message in capsys.readouterr().err


def test_cli_refuses_to_overwrite(tmp_path, capsys):
    (tmp_path / "d").mkdir()
    with pytest.raises(SystemExit):
        demos.main(["--num", "1", "--out", str(tmp_path / "d")])
    assert "already exists; pass --overwrite" in capsys.readouterr().err


@pytest.mark.slow
def test_oracle_demonstrator_end_to_end(tmp_path):
    """The real oracle (tiny budgets, near-goal starts so that a few steps can succeed)."""
    out = tmp_path / "demos"
    demos.make_demos(out, 2, SEED, resolution=H, round_size=2, max_starts=2,
                     budgets=demos.TINY_BUDGETS, criterion=demos.DemoCriterion(0.05, 0.3, 2),
                     reset_fn=lambda k: near_goal(1.0), scene=SCENE)  # fmt: skip
    ds = load_dataset(out, verify=True)
    assert ds.num_episodes >= 1
    for rec in ds.metadata["episodes"]:
        assert rec["length"] == rec["success_step"] + 3
