"""The closed-loop BC runner, its metrics, the policy registry and the evaluation CLI.

MJX compiles slowly on the CPU: the runner checks share one scripted policy whose parameters
switch it between "rest" (known outcomes) and a ramp that reads its observation.
"""

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from scripts import load_script
from wpjax import checkpoint as ck
from wpjax import config as C
from wpjax.baselines import diffusion_policy as dpl
from wpjax.baselines import rollout as ro
from wpjax.results import merge_methods
from wpjax.sim import make_scene
from wpjax.sim.metrics import push_t_summary

ROOT = Path(__file__).resolve().parent.parent
H, STEPS, EXEC = 16, 8, 3  # 8 steps: queries at 0, 3, 6 (the last one cut)
SCENE = make_scene("push_t", resolution=H)


def scripted_act(params, obs, key):
    """x: a ramp continuing the last executed action; y: a function of the two newest frames
    and (with ``p``) of the pusher position the observation carries."""
    del key
    i = jnp.arange(1, EXEC + 1, dtype=jnp.float32)
    ax = obs.actions[-1, 0] + params["d"] * i
    f = obs.frames.astype(jnp.float32).mean((1, 2, 3)) / 255.0  # [history]
    ay = (params["k"] * (f[-1] + 0.5 * f[-2]) + params.get("p", 0.0) * obs.pusher[-1, 0]
          + params.get("p", 0.0) * 0.5 * obs.pusher[-2, 1]) * jnp.ones_like(i)
    return jnp.stack([ax, ay], -1)  # [EXEC, 2]


POLICY = ro.Policy("scripted", scripted_act, None, history=2, exec_steps=EXEC, resolution=H)


def known_starts():
    """The T resting at known offsets from the goal, the pusher far away (+x edge)."""
    goal = np.asarray(SCENE.goal)  # [1, 3]
    offsets = np.array([[0.0, 0.0, 0.0],  # at the goal: every criterion
                        [0.06, 0.0, 0.0],  # 6 cm: success at 7.5 and 10 cm only
                        [0.0, 0.0, 0.5],  # 0.5 rad off: no success at any distance
                        [0.02, 0.0, 0.1]], np.float32)  # 2 cm, 0.1 rad: all, coverage < 95%
    states = [SCENE.state_from_poses(goal + o[None], jnp.array([0.22, 0.2])) for o in offsets]
    return jax.tree.map(lambda *x: jnp.stack(x), *states)


@pytest.fixture(scope="module")
def rest():
    """The scripted policy with d = k = 0 (it never moves), 2 runs over the known starts."""
    pol = ro.Policy("scripted", scripted_act, {"d": jnp.float32(0), "k": jnp.float32(0)},
                    history=2, exec_steps=EXEC, resolution=H)  # fmt: skip
    return ro.evaluate_policy(SCENE, pol, num_starts=4, runs=2, max_steps=STEPS,
                              starts=known_starts())  # fmt: skip


def test_success_and_coverage_of_known_outcomes(rest):
    metrics, rollouts = rest
    assert rollouts.poses.shape == (8, STEPS, 1, 3) and rollouts.actions.shape == (8, STEPS, 2)
    np.testing.assert_array_equal(rollouts.actions, 0.0)
    # the T rests where it started
    np.testing.assert_allclose(rollouts.poses[:, -1], rollouts.initial_poses, atol=1e-6)
    want = np.array([[1, 1, 1, 1], [0, 0, 1, 1], [0, 0, 0, 0], [1, 1, 1, 1]], bool)
    for r in range(2):
        np.testing.assert_array_equal(metrics["success"][r], want)
        np.testing.assert_array_equal(metrics["coverage95"][r], [True, False, False, False])
    assert metrics["best_coverage"][0, 0] == pytest.approx(1.0, abs=1e-3)
    np.testing.assert_allclose(metrics["min_err_cm"][0], [0, 6, 0, 2], atol=1e-4)
    # the same figures as the summary of wpjax.sim.metrics
    summary = push_t_summary(SCENE, rollouts.poses[:4])
    rows = ro.summary_rows("scripted", metrics)
    assert [r["criterion"] for r in rows] == ["pos<2.5cm&yaw<0.3rad", "pos<5cm&yaw<0.3rad",
                                              "pos<7.5cm&yaw<0.3rad", "pos<10cm&yaw<0.3rad",
                                              "coverage>=95%"]  # fmt: skip
    for row, key in zip(rows, ["success_2.5cm_frac", "success_5cm_frac", "success_7.5cm_frac",
                               "success_10cm_frac", "coverage95_frac"], strict=True):  # fmt: skip
        assert row["success_mean"] == pytest.approx(summary[key]) and row["success_std"] == 0
        assert row["runs"] == 2 and row["starts"] == 4
    assert [r["success_mean"] for r in rows] == [0.5, 0.5, 0.75, 0.75, 0.25]


def test_closed_loop_validation_scores_known_outcomes():
    """The trainers' validator on the known starts, twice over (8 episodes, the batch the rest
    fixture compiled): success fractions, failure and closest approach as documented."""
    pol = ro.Policy("scripted", scripted_act, None, history=2, exec_steps=EXEC, resolution=H)
    starts = jax.tree.map(lambda x: jnp.concatenate([x, x]), known_starts())
    validate = ro.closed_loop_validator(SCENE, pol, 8, STEPS, seed=300, starts=starts)
    got = validate({"d": jnp.float32(0), "k": jnp.float32(0)})
    want = {"val_success_2.5cm": 0.5, "val_success_5cm": 0.5, "val_success_7.5cm": 0.75,
            "val_success_10cm": 0.75, "val_failure": 0.375}  # fmt: skip
    for k, v in want.items():
        assert got[k] == pytest.approx(v), k
    assert got["val_min_err_cm"] == pytest.approx((0 + 6 + 0 + 2) / 4, abs=0.05)
    with pytest.raises(ValueError, match="num_starts >= 1"):
        ro.closed_loop_validator(SCENE, pol, 0, STEPS, seed=300)


def test_the_runner_executes_chunks_and_feeds_back_observations():
    """Re-query every EXEC steps on the newest two frames, the pusher positions at them and
    the last executed action."""
    params = {"d": jnp.float32(0.002), "k": jnp.float32(0.01), "p": jnp.float32(0.05)}
    pol = ro.Policy("scripted", scripted_act, params, history=2, exec_steps=EXEC, resolution=H)
    starts = jax.tree.map(lambda x: jnp.concatenate([x, x]), known_starts())  # the rest batch
    keys = jax.random.split(jax.random.PRNGKey(0), 8)  # raw keys, as evaluate_policy's
    out = ro.run_policy(SCENE, pol, starts, keys, STEPS, batch=8)  # (one compiled program)
    a = out.actions  # [8, S, 2]
    # x ramps by d per step across queries: each chunk continues from the last executed action
    ramp = np.broadcast_to(0.002 * np.arange(1, STEPS + 1), (8, STEPS))
    np.testing.assert_allclose(a[:, :, 0], ramp, atol=1e-6)
    # y is constant within a chunk and computed from the frames at query time
    render = jax.jit(jax.vmap(lambda p, q: SCENE.render(SCENE.state_from_poses(p, q))))
    start_pusher = np.asarray(jax.vmap(SCENE.pusher)(starts))  # [8, 2]
    for b in range(0, 8, 3):
        poses = np.concatenate([out.initial_poses[b][None], out.poses[b]])  # state t, [S + 1]
        pusher = np.concatenate([start_pusher[b][None], out.pusher[b]])
        means = np.asarray(render(poses, pusher)).astype(np.float32).mean((1, 2, 3)) / 255
        for q, t in enumerate(range(0, STEPS, EXEC)):
            prev = means[max(t - 1, 0)]  # at the start the first frame is repeated
            want = (0.01 * (means[t] + 0.5 * prev) + 0.05 * pusher[t, 0]
                    + 0.05 * 0.5 * pusher[max(t - 1, 0), 1])  # the pusher of those frames
            np.testing.assert_allclose(a[b, t : t + EXEC, 1], want, atol=2e-5, err_msg=f"q{q}")
        # the pusher moved as commanded (no contact: it is far from the T)
        assert float(np.linalg.norm(out.pusher[b, -1] - pusher[0])) > 1e-3


def test_policy_contract_errors_are_clear():
    def wrong(params, obs, key):
        return jnp.zeros((EXEC - 1, 2))

    bad = ro.Policy("wrong", wrong, None, history=2, exec_steps=EXEC, resolution=H)
    starts = known_starts()
    with pytest.raises(ValueError, match=r"act must return \[>= 3, 2\] actions, got \(2, 2\)"):
        jax.eval_shape(lambda s, k: ro.rollout_episode(SCENE, wrong, None, s, k, history=2,
                                                        exec_steps=EXEC, max_steps=STEPS),
                       jax.tree.map(lambda x: x[0], starts), jax.random.key(0))  # fmt: skip
    with pytest.raises(ValueError, match="expects 32-px frames but the scene renders 16"):
        ro.run_policy(SCENE, ro.Policy("p", wrong, None, 2, EXEC, 32), starts,
                      jax.random.split(jax.random.key(0), 4), STEPS)  # fmt: skip
    with pytest.raises(ValueError, match="one key per start"):
        ro.run_policy(SCENE, bad, starts, jax.random.split(jax.random.key(0), 3), STEPS)
    with pytest.raises(ValueError, match="history >= 1"):
        ro.Policy("p", wrong, None, 0, EXEC, H)


def test_registry_loads_by_name():
    with pytest.raises(ValueError, match=r"unknown policy 'nope'; known: \[.*'act'.*"
                                         r"'diffusion_policy'.*\]"):  # fmt: skip
        ro.load_policy("nope", None)
    ro.register_policy("missing", "wpjax.baselines.no_such_module:load_policy")
    with pytest.raises(ValueError, match="cannot import wpjax.baselines.no_such_module"):
        ro.load_policy("missing", None)
    ro.register_policy("scripted", lambda path: POLICY)
    assert ro.load_policy("scripted", "x").act is scripted_act
    assert ro.load_policy("zero", None).name == "zero"
    with pytest.raises(ValueError, match="needs a checkpoint"):
        ro.load_policy("diffusion_policy", None)
    # a "_pusher" name takes only a policy that observes the pusher, and only it takes one
    ro.register_policy("scripted_pusher", lambda path: POLICY)
    with pytest.raises(ValueError, match="trained without the pusher .* as 'scripted'"):
        ro.load_policy("scripted_pusher", "x")
    seeing = dataclasses.replace(POLICY, info={"pusher_obs": True})
    ro.register_policy("scripted", lambda path: seeing)
    with pytest.raises(ValueError, match="trained with the pusher .* as 'scripted_pusher'"):
        ro.load_policy("scripted", "x")
    ro.register_policy("scripted_pusher", lambda path: seeing)
    assert ro.load_policy("scripted_pusher", "x").name == "scripted_pusher"
    ro.register_policy("scripted", lambda path: POLICY)
    assert {"diffusion_policy_pusher", "act_pusher", "act_ensemble_pusher"} <= set(ro.LOADERS)


# ------------------------------------------------------------------ the evaluation script


eval_script = load_script("baselines_push_t", "eval/baselines_push_t.py")


@pytest.fixture(scope="module")
def dp_run(tmp_path_factory):
    """An untrained tiny Diffusion Policy exported as a run would be (no training needed)."""
    cfg = C.load_config("diffusion_policy_tiny")
    dp, params = dpl.DiffusionPolicy.create(cfg.model, jax.random.key(0, impl="unsafe_rbg"))
    run = tmp_path_factory.mktemp("dp") / "run"
    info = {"diffusion_policy": C.to_dict(cfg.model), "resolution": H, "step": 0, "ema": True}
    ck.save_params(run / "params", params, info)
    return run


def test_eval_cli_writes_the_table(dp_run, tmp_path, capsys):
    out = tmp_path / "baselines.json"
    assert eval_script.main(["--tiny", "--policy", f"diffusion_policy={dp_run}",
                             "--out", str(out)]) == 0  # fmt: skip
    doc = json.loads(out.read_text())
    assert {"command", "git_commit", "device", "jax", "date"} <= set(doc["provenance"])
    rows = doc["rows"]
    assert len(rows) == 5 and {r["method"] for r in rows} == {"diffusion_policy"}
    assert [r["threshold_cm"] for r in rows] == [2.5, 5, 7.5, 10, None]
    for r in rows:
        assert 0 <= r["success_mean"] <= 1 and r["success_std"] >= 0
        assert (r["runs"], r["starts"], r["episode_steps"], r["seed"]) == (2, 2, 16, 100)
    assert len(doc["per_start"]) == 2 and doc["policies"][0]["exec_steps"] == 8
    text = capsys.readouterr().out
    assert "| method | ≤2.5 cm | ≤5 cm | ≤7.5 cm | ≤10 cm | coverage ≥95% |" in text
    # --merge keeps the other methods' rows (and says where they came from)
    new = [dict(r, method="act") for r in rows]
    keys = ("per_start", "policies")
    merged, extra = merge_methods(doc, new, {"per_start": [], "policies": [{"method": "act"}]},
                                  keys)  # fmt: skip
    assert [r["method"] for r in merged] == ["diffusion_policy"] * 5 + ["act"] * 5
    assert extra["merged"][0] == {"provenance": doc["provenance"],
                                  "methods": ["diffusion_policy"]}  # fmt: skip
    assert len(extra["per_start"]) == 2 and len(extra["policies"]) == 2
    again, _ = merge_methods(doc, rows, {"per_start": [], "policies": []}, keys)
    assert again == rows  # re-evaluating a method replaces its rows
    gif = tmp_path / "x.gif"
    eval_script.write_gif(gif, np.zeros((2, 3, H, H, 3), np.uint8), 0.18)
    assert gif.is_file()


@pytest.mark.parametrize("argv, message", [
    (["--policy", "nope=x"], "unknown method 'nope'"),
    (["--policy", "diffusion_policy=/no/such/run"], "/no/such/run does not exist"),
    (["--policy", "zero", "--runs", "0"], "--runs must be >= 1"),
    (["--policy", "zero", "--policy", "zero"], "--policy zero given twice"),
    (["--policy", "zero", "--gif", "200"], "--gif must lie in"),
])  # fmt: skip
def test_eval_cli_errors_clearly(argv, message, capsys):
    with pytest.raises(SystemExit) as e:
        eval_script.main(argv)
    assert e.value.code == 2 and message in capsys.readouterr().err


def test_eval_cli_reports_a_bad_checkpoint(tmp_path, capsys):
    (tmp_path / "run").mkdir()
    assert eval_script.main(["--policy", f"diffusion_policy={tmp_path / 'run'}",
                             "--out", str(tmp_path / "x.json")]) == 2  # fmt: skip
    assert "config.json: missing" in capsys.readouterr().err
    assert not (tmp_path / "x.json").exists()
