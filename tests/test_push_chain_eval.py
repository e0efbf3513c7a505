"""The push-chain evaluation's problems (chunks of held-out play) and its mask overlaps."""

from __future__ import annotations

import numpy as np
import pytest

from scripts import load_script
from wpjax.data import load_dataset, train_test_split_episodes

pch = load_script("push_chain", "eval/push_chain.py")


def test_chunk_problems_start_and_goal_come_from_one_held_out_chunk(play_push_t16):
    ds = load_dataset(play_push_t16, verify=False)
    h, length = 2, 5
    starts, goal, goal_frames = pch.chunk_problems(ds, length, 4, seed=13, history=h,
                                                   held_out_fraction=0.5, split_seed=0)
    _, test = train_test_split_episodes(ds.num_episodes, 0.5, 0)
    assert len(starts) == 4 and set(starts.episode) <= set(test.tolist())
    for b in range(4):
        e, t = int(starts.episode[b]), int(starts.step[b])
        assert h <= t <= ds.episode_lengths[e] - 1 - length
        i = ds.episode_starts[e] + t
        np.testing.assert_array_equal(starts.frames[b], ds["frames"][i - h + 1 : i + 1])
        np.testing.assert_array_equal(starts.actions[b], ds["actions"][i - h : i])
        np.testing.assert_array_equal(starts.sim.qpos[b], ds["qpos"][i])
        np.testing.assert_array_equal(goal.qpos[b], ds["qpos"][i + length])
        np.testing.assert_array_equal(goal_frames[b], ds["frames"][i + length])
    again = pch.chunk_problems(ds, length, 4, 13, h, 0.5, 0)[0]
    np.testing.assert_array_equal(again.step, starts.step)  # fixed problems


def test_overlap_iou_and_coverage():
    a = np.zeros((2, 4, 4), bool)
    b = np.zeros((2, 4, 4), bool)
    a[0, :2], b[0, 1:3] = True, True  # 8 and 8 pixels, 4 shared
    a[1, :, :1] = True  # 4 pixels, b[1] empty
    iou, cov = pch.overlap(a, b)
    np.testing.assert_allclose(iou, [4 / 12, 0.0])
    np.testing.assert_allclose(cov, [0.5, 0.0])


def test_overlay_colours_and_cases_sheet(tmp_path):
    goal, final, start = (np.zeros((4, 4), bool) for _ in range(3))
    goal[0, :2], final[0, 1:3], start[3, 3] = True, True, True
    img = pch.overlay(goal, final, start)
    assert img.shape == (4, 4, 3) and img.dtype == np.uint8
    assert tuple(img[0, 0]) == (40, 200, 60)  # goal only
    assert tuple(img[0, 1]) == (240, 220, 40)  # both
    assert tuple(img[0, 2]) == (220, 50, 40)  # final only
    assert tuple(img[3, 3]) == (40, 60, 150) and tuple(img[2, 2]) == (24, 24, 24)
    from PIL import Image

    path = tmp_path / "f" / "cases.png"
    pch.cases_figure(path, [("a", img), ("b", img), ("c", img)], cols=2)
    sheet = np.asarray(Image.open(path))
    assert sheet.shape == (2 * (4 + 14 + 4), 2 * (4 + 4), 3)
    np.testing.assert_array_equal(sheet[14:18, 0:4], img)  # first case under its label


def test_problem_file_holds_every_length_with_its_goals(play_push_t16, play_push_t16_as_chain,
                                                        tmp_path, capsys):
    """``--save-starts`` writes the problems of every length with their goal states and
    frames, and refuses another scene's data before writing; ``--starts`` gives back those of
    the run's lengths in the order of a draw from the data, and refuses a file of another
    scene, without goals or with too few problems."""
    import json

    from wpjax.agent import tasks
    from wpjax.data import load_dataset

    f = tmp_path / "problems.npz"
    flags = ["--lengths", "3", "5", "--per-length", "2", "--held-out-fraction", "0.5",
             "--multimodal-length", "0"]  # fmt: skip
    with pytest.raises(SystemExit, match="holds push_t play data, this script needs push_chain"):
        pch.main(["--data", play_push_t16, "--save-starts", str(f), *flags[:-2]])
    assert not f.exists()
    # saving needs no --multimodal-length among the lengths (nothing runs)
    assert pch.main(["--data", play_push_t16_as_chain, "--save-starts", str(f), *flags[:-2]]) == 0
    assert "4 push-chain problems of seed 13" in capsys.readouterr().out
    wm = tmp_path / "wm"
    wm.mkdir()
    run = ["--starts", str(f), "--world-model", str(wm), "--prior", str(wm)]
    args = pch.parse_args([*run, *flags])
    # a file whose record names another scene is refused
    with np.load(f) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays["meta"]))
    meta["dataset"]["metadata"]["scene"] = "push_t"
    other = tmp_path / "other.npz"
    np.savez(other, **dict(arrays, meta=np.array(json.dumps(meta))))
    with pytest.raises(SystemExit, match="holds push_t starts, not push_chain ones"):
        pch.file_problems(pch.parse_args(["--starts", str(other), *run[2:], *flags]),
                          tasks.START_HISTORY)  # fmt: skip
    starts, goal, frames = pch.file_problems(args, tasks.START_HISTORY)
    want = pch.all_problems(load_dataset(play_push_t16_as_chain), args, tasks.START_HISTORY)
    np.testing.assert_array_equal(starts.sim.qpos, want[0].sim.qpos)
    np.testing.assert_array_equal(starts.frames, want[0].frames)
    np.testing.assert_array_equal(goal.qpos, want[1].qpos)
    np.testing.assert_array_equal(frames, want[2])
    one = pch.parse_args([*run, "--lengths", "5", "--per-length", "1", "--held-out-fraction",
                          "0.5", "--multimodal-length", "0"])  # fmt: skip
    s1, g1, f1 = pch.file_problems(one, tasks.START_HISTORY)
    np.testing.assert_array_equal(s1.sim.qpos, want[0].sim.qpos[2:3])  # the first of length 5
    np.testing.assert_array_equal(f1, want[2][2:3])
    for argv, match in ((["--lengths", "4"], "holds 0 problems of length 4"),
                        (["--per-length", "3"], "holds 2 problems of length 3, not")):
        a = pch.parse_args([*run, *flags, *argv])
        with pytest.raises(SystemExit, match=match):
            pch.file_problems(a, tasks.START_HISTORY)
    plain = tmp_path / "starts.npz"  # a start file without goals
    tasks.save_starts(plain, starts, held_out_fraction=0.5, split_seed=0)
    a = pch.parse_args(["--starts", str(plain), "--world-model", str(wm), "--prior", str(wm),
                        *flags])  # fmt: skip
    with pytest.raises(SystemExit, match="lacks the goals of a push-chain problem file"):
        pch.file_problems(a, tasks.START_HISTORY)


def test_a_run_in_slices_keeps_both_runs_of_a_problem_for_the_multimodality(tmp_path,
                                                                           monkeypatch):
    """``--batch``, ``--time-limit`` and ``--merge`` with the agent replaced by a stand-in:
    the repeats of the multi-modality length may run in another slice, or another process,
    than their problems, and the measure over both runs still comes out of the file."""
    import json
    import types
    from typing import NamedTuple

    import jax
    import jax.numpy as jnp

    from wpjax.agent import tasks
    from wpjax.sim import SimState, make_scene

    class Log(NamedTuple):
        num_steps: np.ndarray
        num_plans: np.ndarray

    class Ep(NamedTuple):
        poses: np.ndarray
        pusher: np.ndarray
        initial_poses: np.ndarray
        log: Log

    scene = make_scene("push_chain", resolution=16)
    n, steps = 3, 4
    sims = jax.vmap(scene.reset)(jax.random.split(jax.random.PRNGKey(3), 2 * n))
    sims = jax.tree.map(np.asarray, sims)
    starts = tasks.StartSet(sim=SimState(qpos=sims.qpos[:n], qvel=sims.qvel[:n]),
                            frames=np.zeros((n, 2, 16, 16, 3), np.uint8),
                            actions=np.zeros((n, 2, 2), np.float32), episode=np.arange(n),
                            step=np.zeros(n, np.int64), seed=13)  # fmt: skip
    goal = SimState(qpos=sims.qpos[n:], qvel=sims.qvel[n:])
    wm = tmp_path / "wm"
    wm.mkdir()
    (wm / "p").write_text("weights")
    monkeypatch.setattr(pch.agent_common, "load_models",
                        lambda args, scene: (None, types.SimpleNamespace(history=2), None,
                                             None, None))  # fmt: skip
    monkeypatch.setattr(pch, "file_problems",
                        lambda args, h: (starts, goal, np.zeros((n, 16, 16, 3), np.uint8)))
    monkeypatch.setattr(pch, "reward_method", lambda args, scene: None)
    calls, clock = [], [0.0]
    monkeypatch.setattr(pch.agent_common, "now", lambda: pch.T0 + clock[0])

    def fake_run(scene_, wm_, wm_p, prior, prior_p, method, part, goal_poses, goal_frames,
                 budgets, key, min_plan_return=None, mesh=None, compiled=None):
        # a run ends on its goal when its start's episode is even (episode 1's runs execute
        # no step); a repeat's pusher path (its second time in the calls) lies 1 cm beside
        # the first's
        b = len(goal_poses)
        seen = [int(e) for c in calls for e in c]
        calls.append([int(e) for e in part.episode])
        init = np.asarray(jax.vmap(scene.poses)(jax.tree.map(jnp.asarray, part.sim)))
        end = np.where((part.episode % 2 == 0)[:, None, None], goal_poses, init)
        shift = np.array([0.01 * (int(e) in seen) for e in part.episode])
        pusher = np.zeros((b, steps, 2))
        pusher[..., 0] += shift[:, None]
        clock[0] += 300.0
        ep = Ep(np.repeat(end[:, None], steps, axis=1), pusher, init,
                Log(np.where(part.episode == 1, 0, steps), np.full(b, 1)))  # fmt: skip
        return ep, 5.0, 300.0

    monkeypatch.setattr(pch.tasks, "run_method", fake_run)
    out = tmp_path / "push_chain.json"
    argv = ["--starts", str(wm), "--world-model", str(wm), "--prior", str(wm), "--lengths",
            "5", "--per-length", str(n), "--multimodal-length", "5", "--metric-resolution",
            "32", "--batch", "2", "--out", str(out)]  # fmt: skip
    assert pch.main([*argv, "--time-limit", "700"]) == 0  # 2 of the 3 slices of 6 runs
    assert calls == [[0, 1], [2, 0]]
    doc = json.loads(out.read_text())
    (row,) = doc["rows"]
    assert row["problems"] == 3 and row["complete"] and row["wall_s"] == pytest.approx(450)
    assert [r["iou"] == 1.0 for r in doc["per_problem"]] == [True, False, True]
    assert doc["per_problem"][1]["iou"] == pytest.approx(doc["per_problem"][1]["start_iou"])
    assert row["best_problem"] == 0 and row["worst_problem"] == 1
    assert (row["idle"], row["raised"], row["lowered"], row["matched_at_start"]) == (1, 2, 0, 0)
    mm = doc["multimodality"]
    assert mm["problems"] == 1 and not mm["complete"]
    assert mm["pusher_path_gap_cm"] == pytest.approx([1.0])
    assert mm["final_chain_iou_between_runs"] == [1.0]
    assert (tmp_path / "figures" / "push_chain_iou.png").is_file()
    clock[0] = 0.0  # another process continues it
    assert pch.main([*argv, "--merge", "--time-limit", "700"]) == 0
    assert calls[2:] == [[1, 2]]
    doc = json.loads(out.read_text())
    mm = doc["multimodality"]
    assert mm["complete"] and mm["pusher_path_gap_cm"] == pytest.approx([1.0] * 3)
    assert mm["idle_pairs"] == 1 and mm["pusher_path_gap_cm_mean_moved"] == pytest.approx(1.0)
    assert [e["first"] for e in doc["slices"]] == ["problem L=5 #0", "problem L=5 #2",
                                                   "repeat L=5 #1"]  # fmt: skip
    assert (tmp_path / "figures" / "push_chain_cases_L5.png").is_file()
    assert pch.main([*argv, "--merge"]) == 0 and len(calls) == 3  # all there: nothing runs
