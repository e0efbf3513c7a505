"""The push-cubes evaluation's problem construction and its cube-cube contact measure."""

from __future__ import annotations

import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from scripts import load_script
from wpjax.sim import make_scene

pc = load_script("push_cubes", "eval/push_cubes.py")
common = load_script("agent_common", "eval/agent_common.py")


@pytest.fixture(scope="module")
def scene():
    return make_scene("push_cubes", resolution=16)


def test_goals_of_the_one_cube_task_move_only_that_cube(scene):
    starts = jax.vmap(scene.reset)(jax.random.split(jax.random.PRNGKey(0), 3))
    poses = np.asarray(jax.vmap(scene.poses)(starts))
    h = scene.config.cube_half
    for i in range(3):
        goal, cubes = pc.goal_poses(scene, poses[i], "one", i, seed=12)
        c = i % 3
        assert cubes == [c]
        others = [j for j in range(3) if j != c]
        np.testing.assert_array_equal(goal[others], poses[i][others])
        assert np.linalg.norm(goal[c, :2] - poses[i][c, :2]) >= pc.MIN_GOAL_SHIFT_M
        for j in others:
            assert np.linalg.norm(goal[c, :2] - goal[j, :2]) > 2 * np.sqrt(2) * h
        again, _ = pc.goal_poses(scene, poses[i], "one", i, seed=12)
        np.testing.assert_array_equal(goal, again)  # fixed problems
    goal, cubes = pc.goal_poses(scene, poses[0], "all", 0, seed=12)
    assert cubes == [0, 1, 2] and goal.shape == (3, 3)
    assert np.all(np.abs(goal[:, :2]) < scene.config.board_half)


def test_a_cube_pushed_by_another_cube_counts_as_moved_untouched(scene):
    """The pusher drives cube 0 into cube 1: cube 0 moves while touched, cube 1 moves without
    the pusher ever touching it, cube 2 (far away) does not move."""
    h, r = scene.config.cube_half, scene.config.pusher_radius
    poses = jnp.array([[0.0, 0.0, 0.0], [2 * h + 0.004, 0.0, 0.0], [-0.15, 0.15, 0.0]])
    state = scene.state_from_poses(poses, jnp.array([-h - r - 0.003, 0.0]))
    actions = jnp.tile(jnp.array([[0.1, 0.0]]), (8, 1))
    free = np.asarray(jax.jit(lambda s, a: pc.contact_moves(scene, s, a, 6))(state, actions))
    assert free.shape == (8, 3)
    assert free[:, 1].any() and not free[:, 0].any() and not free[:, 2].any()
    assert not free[6:].any()  # past num_steps


def test_one_reward_serves_every_choice_of_cubes(scene):
    """The tasks' shared reward: a problem's goal selects its cubes, and under ``vmap`` each
    problem scores like a reward built for its own cubes alone."""
    import argparse

    from wpjax.rewards import LatentRewardConfig, latent_reward, pixel_encoder, scene_segmenter

    method = pc.reward_method(argparse.Namespace(encoder="pixel"), scene)
    states = jax.vmap(scene.reset)(jax.random.split(jax.random.PRNGKey(1), 4))
    frames = jax.vmap(scene.render)(states)  # [4, H, W, 3]
    goal_frames = frames[::-1]
    cubes = [[0], [1], [2], [0, 1, 2]]
    select = np.zeros((4, 3), np.float32)
    for b, c in enumerate(cubes):
        select[b, c] = 1.0
    goals = jax.vmap(lambda f, g, s: method.goal_fn(method.params, f, g, None, s))(
        frames, goal_frames, jnp.asarray(select))
    got = jax.vmap(lambda f, g: method.value_fn(method.params, f[None], g))(frames, goals)
    encode, params = pixel_encoder(16)
    for b, c in enumerate(cubes):
        names = tuple(scene.object_names[j] for j in c)
        alone = latent_reward(encode, LatentRewardConfig(masked=True), scene_segmenter(names))
        want = alone(params, frames[b:b + 1], jnp.zeros((1, 2)), goal_frames[b])
        np.testing.assert_allclose(got[b], want, atol=1e-6)
    assert float(jnp.max(got)) < 0  # the goals differ from the starts


def test_problem_file_fixes_the_starts_and_is_checked_against_the_run(
        play_push_t16, play_push_t16_as_cubes, tmp_path, capsys):
    """``--save-starts`` writes the starts drawn from --data and refuses another scene's data
    before writing; ``--starts`` loads them back exactly, and a file of another scene, seed or
    history is refused with its reason."""
    from wpjax.agent import tasks
    from wpjax.data import load_dataset

    f = tmp_path / "starts.npz"
    flags = ["--num-problems", "3", "--held-out-fraction", "0.5"]
    with pytest.raises(SystemExit, match="holds push_t play data, this script needs push_cubes"):
        pc.main(["--data", play_push_t16, "--save-starts", str(f), *flags])
    assert not f.exists()
    assert pc.main(["--data", play_push_t16_as_cubes, "--save-starts", str(f), *flags]) == 0
    assert "wrote" in capsys.readouterr().out
    drawn = tasks.held_out_starts(load_dataset(play_push_t16_as_cubes), 3, 11,
                                  tasks.START_HISTORY, 0.5)  # fmt: skip
    wm = tmp_path / "wm"  # the flags' checks only need the paths to exist
    wm.mkdir()
    args = pc.parse_args(["--starts", str(f), "--world-model", str(wm), "--prior", str(wm),
                          *flags])  # fmt: skip
    starts, meta = common.load_problems(args, "push_cubes", 11, 3, tasks.START_HISTORY)
    np.testing.assert_array_equal(starts.sim.qpos, drawn.sim.qpos)
    np.testing.assert_array_equal(starts.frames, drawn.frames)
    assert meta["provenance"]["command"] and common.problems_record(args)["digest"]
    with pytest.raises(SystemExit, match="holds push_cubes starts, not push_t ones"):
        common.load_problems(args, "push_t", 11, 3, tasks.START_HISTORY)
    with pytest.raises(SystemExit, match="not 3 of seed 12"):
        common.load_problems(args, "push_cubes", 12, 3, tasks.START_HISTORY)
    with pytest.raises(SystemExit, match="the world model needs 2"):
        common.load_problems(args, "push_cubes", 11, 3, 2)
    for argv, match in ((["--save-starts", str(f)], "draws the problems from --data"),
                        (["--data", play_push_t16, "--starts", str(f), "--world-model", str(wm),
                          "--prior", str(wm)], "give one of --data"),
                        (["--starts", str(f), "--prior", str(wm)], "--world-model is needed")):
        with pytest.raises(SystemExit):
            pc.parse_args(argv)
        assert match in capsys.readouterr().err


def test_a_run_in_slices_writes_each_slice_stops_in_time_and_continues(scene, tmp_path,
                                                                       monkeypatch, capsys):
    """``--batch``, ``--time-limit`` and ``--merge`` with the agent replaced by a stand-in
    (the agent itself is covered by test_agent): slices that cannot end in time are not
    started, every finished slice is written, a second run with ``--merge`` runs only the
    slices left, each slice plans with its own key, and other settings are refused."""
    import json
    from typing import NamedTuple

    from wpjax.agent import tasks

    class Log(NamedTuple):
        num_steps: np.ndarray
        num_plans: np.ndarray
        actions: np.ndarray

    class Ep(NamedTuple):
        poses: np.ndarray
        initial_poses: np.ndarray
        log: Log

    n, steps = 3, 4
    sims = jax.vmap(scene.reset)(jax.random.split(jax.random.PRNGKey(2), n))
    starts = tasks.StartSet(sim=jax.tree.map(np.asarray, sims),
                            frames=np.zeros((n, 2, 16, 16, 3), np.uint8),
                            actions=np.zeros((n, 2, 2), np.float32), episode=np.arange(n),
                            step=np.zeros(n, np.int64), seed=11)  # fmt: skip
    wm = tmp_path / "wm"
    wm.mkdir()
    (wm / "p").write_text("weights")
    files = tmp_path / "starts.npz"
    files.write_bytes(b"fixed problems")
    monkeypatch.setattr(pc.agent_common, "load_models",
                        lambda args, scene: (None, types.SimpleNamespace(history=2), None,
                                             None, None))  # fmt: skip
    monkeypatch.setattr(pc.agent_common, "load_problems", lambda *a, **k: (starts, {}))
    calls = []

    def fake_run(args, scene_, wm_, wm_p, prior, prior_p, part, goals, cubes, key, compiled):
        # problem b ends on its goal when its start's episode is even, and takes 300 s
        b = len(cubes)
        calls.append(([int(e) for e in part.episode], np.asarray(key).tolist()))
        init = np.asarray(jax.vmap(scene.poses)(jax.tree.map(jnp.asarray, part.sim)))
        end = np.where((part.episode % 2 == 0)[:, None, None], goals, init)
        poses = np.repeat(end[:, None], steps, axis=1)
        log = Log(np.full(b, steps), np.full(b, 2), np.zeros((b, steps, 2)))
        first = not compiled
        compiled[b] = "program"
        clock[0] += 300.0  # the stand-in's run time passes on the script's clock
        return Ep(poses, init, log), np.zeros((b, steps, 3), bool), 10.0 * first, 300.0, 8

    monkeypatch.setattr(pc, "run_task", fake_run)
    clock = [0.0]
    monkeypatch.setattr(pc.agent_common, "now", lambda: pc.T0 + clock[0])
    out = tmp_path / "push_cubes.json"
    argv = ["--starts", str(files), "--world-model", str(wm), "--prior", str(wm),
            "--num-problems", str(n), "--batch", "2", "--figures", "0", "--out", str(out)]
    assert pc.main([*argv, "--time-limit", "700"]) == 0  # 300 s, 600 s; a third: no
    doc = json.loads(out.read_text())
    assert [c[0] for c in calls] == [[0, 1], [2, 0]]
    assert [e["index"] for e in doc["slices"]] == [0, 1] and doc["slices"][0]["compile_s"] == 10
    assert doc["slices"][1]["first"] == "all 2" and doc["slices"][1]["last"] == "one 0"
    assert doc["slices"][1]["compile_s"] == 0 and doc["slices"][1]["of"] == 3
    rows = {r["task"]: r for r in doc["rows"]}
    assert rows["all"]["complete"] and rows["all"]["problems"] == 3
    assert rows["one"]["problems"] == 1 and not rows["one"]["complete"]
    assert rows["all"]["success_final"] == pytest.approx(2 / 3)  # episodes 0 and 2
    assert rows["all"]["wall_s"] == pytest.approx(3 * 150.0)
    assert [(r["task"], r["problem"], r["slice"]) for r in doc["per_problem"]] == \
        [("all", 0, 0), ("all", 1, 0), ("all", 2, 1), ("one", 0, 1)]
    assert doc["config"]["batch"] == 2 and set(doc["config"]["models"]) == {"world_model",
                                                                           "prior"}
    # the rest, with --merge: only the last slice runs (its last row padded), with its own key
    clock[0] = 0.0  # a new process
    assert pc.main([*argv, "--merge", "--time-limit", "700"]) == 0
    assert [c[0] for c in calls] == [[0, 1], [2, 0], [1, 2]]
    assert len({str(c[1]) for c in calls}) == 3
    doc = json.loads(out.read_text())
    assert all(r["complete"] and r["problems"] == 3 for r in doc["rows"])
    assert [(r["task"], r["problem"]) for r in doc["per_problem"]][3:] == \
        [("one", 0), ("one", 1), ("one", 2)]
    assert [e["index"] for e in doc["slices"]] == [0, 1, 2] and len(doc["merged"]) == 1
    assert pc.main([*argv, "--merge"]) == 0 and len(calls) == 3  # all there: nothing runs
    (wm / "p").write_text("other weights")  # other models: refused before any work
    with pytest.raises(SystemExit, match=r"other settings \(models differ\)"):
        pc.main([*argv, "--merge"])
    for bad, match in ((["--batch", "0"], "--batch must be >= 1"),
                       (["--time-limit", "0"], "--time-limit must be > 0")):
        with pytest.raises(SystemExit):
            pc.parse_args([*argv, *bad])
        assert match in capsys.readouterr().err



def test_wait_for_models_compiles_ahead_then_runs_the_checkpoints_that_appear(
        scene, tmp_path, monkeypatch, capsys):
    """``--wait-for-models``, as scripts/gpu_jobs.sh's ``modelseval`` step runs it: the agent
    is compiled from the runs' ``config.json`` before any checkpoint exists, then runs the
    checkpoints that appear while it waits (other parameter values than those it compiled
    with; that such a program runs them as one compiled for them does is test_agent's
    ``test_run_method_compiled_with_other_parameters_of_the_same_config_runs_the_real_ones``),
    and the results name those checkpoints and the compile ahead. The problems are two
    16-px push-cubes starts of the scene's reset (the committed problem file's 64-px frames
    would take the tiny agent a minute more to compile)."""
    import json

    import tiny_runs

    from wpjax import world_model as wm_lib
    from wpjax.agent import tasks
    from wpjax.rewards import load_encoder

    cfgs, export, paths = tiny_runs.make(tmp_path)
    h = cfgs["world_model"].model.denoiser.history
    sims = jax.vmap(scene.reset)(jax.random.split(jax.random.PRNGKey(2), 2))
    frames = np.asarray(jax.vmap(scene.render)(sims))
    problems = tasks.StartSet(sim=jax.tree.map(np.asarray, sims),
                              frames=np.repeat(frames[:, None], h, axis=1),
                              actions=np.zeros((2, h, 2), np.float32), episode=np.arange(2),
                              step=np.zeros(2, np.int64), seed=11)  # fmt: skip
    starts = tmp_path / "starts.npz"
    starts.write_bytes(b"fixed problems")  # its digest is recorded; load_problems is replaced
    monkeypatch.setattr(pc.agent_common, "load_problems", lambda *a, **k: (problems, {}))
    looks, calls = [], []

    def pause(s):  # the trainers end while it waits
        looks.append(s)
        if len(looks) == 2:
            export()

    run_method = pc.tasks.run_method

    def spy(scene, wm, wm_params, prior, prior_params, method, *a, compile_only=False, **k):
        calls.append((compile_only, jax.tree.leaves(wm_params), jax.tree.leaves(method.params)))
        return run_method(scene, wm, wm_params, prior, prior_params, method, *a,
                          compile_only=compile_only, **k)  # fmt: skip

    monkeypatch.setattr(pc.agent_common, "pause", pause)
    monkeypatch.setattr(pc.tasks, "run_method", spy)
    monkeypatch.setattr(pc, "T0", pc.agent_common.now())  # S counts from the script's start
    out = tmp_path / "push_cubes.json"
    assert pc.main(["--starts", str(starts), "--world-model", str(paths.world_model),
                    "--prior", str(paths.prior), "--encoder", str(paths.encoder), "--tiny",
                    "--num-problems", "2", "--tasks", "one", "--figures", "0",
                    "--wait-for-models", "600", "--out", str(out)]) == 0  # fmt: skip
    printed = capsys.readouterr().out
    assert printed.index("agent: compiled in") < printed.index("waiting for the trained")
    assert len(looks) == 2 and [c[0] for c in calls] == [True, False]
    trained = (jax.tree.leaves(wm_lib.load(paths.world_model)[1]),
               jax.tree.leaves(load_encoder(paths.encoder)[1]))
    for got, want in zip(calls[1][1:], trained, strict=True):  # the run had the checkpoints'
        assert all(np.array_equal(g, w) for g, w in zip(got, want, strict=True))
    assert not all(np.array_equal(g, w) for g, w in zip(calls[0][1], trained[0], strict=True))
    doc = json.loads(out.read_text())
    assert doc["compiled_ahead"]["compile_s"] > 0 and doc["slices"][0]["compile_s"] == 0
    assert doc["config"]["models"] == common.models_record(pc.parse_args(
        ["--starts", str(starts), "--world-model", str(paths.world_model), "--prior",
         str(paths.prior), "--encoder", str(paths.encoder)]))  # fmt: skip
    assert [r["problem"] for r in doc["per_problem"]] == [0, 1]
    assert all(r["steps"] > 0 for r in doc["per_problem"])
