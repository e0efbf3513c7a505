"""Evaluation problems of the agent: held-out starts with their histories, goal images."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wpjax.agent.tasks import (
    check_start_file,
    goal_image,
    held_out_starts,
    load_starts,
    save_drawn_starts,
    save_starts,
)
from wpjax.data import load_dataset, train_test_split_episodes, write_dataset
from wpjax.sim import make_scene


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    """Synthetic episodes whose every field encodes (episode, step), to check the slicing."""
    eps = []
    for e, n in enumerate((12, 9, 15, 7, 11)):
        t = np.arange(n)
        code = (100 * e + t).astype(np.float32)
        frames = np.zeros((n, 4, 4, 3), np.uint8)
        frames[..., 0] = (e * 40 + t)[:, None, None]
        eps.append({"frames": frames,
                    "actions": np.stack([code, -code], -1),
                    "qpos": np.repeat(code[:, None], 6, 1),
                    "qvel": np.repeat(-code[:, None], 5, 1)})  # fmt: skip
    path = tmp_path_factory.mktemp("play") / "play"
    write_dataset(path, eps, {"kind": "play"})
    return load_dataset(path)


def test_starts_come_from_held_out_episodes_with_their_history(ds):
    h = 3
    s = held_out_starts(ds, 6, seed=5, history=h, held_out_fraction=0.4, split_seed=1)
    _, test = train_test_split_episodes(ds.num_episodes, 0.4, 1)
    assert len(s) == 6 and set(s.episode) <= set(test.tolist())
    assert len({(int(e), int(t)) for e, t in zip(s.episode, s.step, strict=True)}) == 6
    for b in range(6):
        e, t = int(s.episode[b]), int(s.step[b])
        assert h <= t < ds.episode_lengths[e]
        np.testing.assert_array_equal(s.sim.qpos[b], 100 * e + t)  # the state at step t
        np.testing.assert_array_equal(s.frames[b, :, 0, 0, 0], e * 40 + np.arange(t - h + 1, t + 1))
        # actions[i] led to frames[i]: the actions of steps t-h .. t-1
        np.testing.assert_array_equal(s.actions[b, :, 0], 100 * e + np.arange(t - h, t))
    again = held_out_starts(ds, 6, seed=5, history=h, held_out_fraction=0.4, split_seed=1)
    np.testing.assert_array_equal(again.step, s.step)
    other = held_out_starts(ds, 6, seed=6, history=h, held_out_fraction=0.4, split_seed=1)
    assert not np.array_equal(other.step, s.step) or not np.array_equal(other.episode, s.episode)
    sub = s.take(np.array([4, 1]))
    np.testing.assert_array_equal(sub.step, s.step[[4, 1]])


def test_starts_refuse_impossible_requests(ds):
    with pytest.raises(ValueError, match="eligible"):
        held_out_starts(ds, 500, seed=0, history=3, held_out_fraction=0.4)
    with pytest.raises(ValueError, match="num and history"):
        held_out_starts(ds, 0, seed=0, history=3)


def test_start_files_keep_states_and_histories_exactly_and_refuse_bad_files(ds, tmp_path):
    import json
    import zipfile

    s = held_out_starts(ds, 5, seed=5, history=3, held_out_fraction=0.4, split_seed=1)
    path = save_starts(tmp_path / "starts.npz", s, held_out_fraction=0.4, split_seed=1,
                       dataset={"sha256": {"qpos": "abc"}})  # fmt: skip
    back, meta = load_starts(path)
    assert back.seed == 5 and len(back) == 5 and meta["history"] == 3
    assert meta["split_seed"] == 1 and meta["dataset"]["sha256"] == {"qpos": "abc"}
    for a, b in ((back.frames, s.frames), (back.actions, s.actions), (back.sim.qpos, s.sim.qpos),
                 (back.sim.qvel, s.sim.qvel), (back.episode, s.episode), (back.step, s.step)):
        np.testing.assert_array_equal(a, b)
    assert back.frames.dtype == np.uint8 and back.sim.qpos.dtype == np.float32
    assert not list(tmp_path.glob(".starts.npz.*"))  # nothing half-written left behind
    with pytest.raises(ValueError, match="must end in .npz"):
        save_starts(tmp_path / "starts.bin", s)
    with pytest.raises(ValueError, match="does not exist"):
        load_starts(tmp_path / "none.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a readable .npz"):
        load_starts(tmp_path / "junk.npz")
    np.savez(tmp_path / "other.npz", frames=s.frames)  # an .npz, but not a start file
    with pytest.raises(ValueError, match="not a wpjax start file"):
        load_starts(tmp_path / "other.npz")
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    bad = dict(arrays, qpos=arrays["qpos"][:3])
    np.savez(tmp_path / "short.npz", **bad)
    with pytest.raises(ValueError, match="qpos is float32 \\(3, 6\\)"):
        load_starts(tmp_path / "short.npz")
    nan = dict(arrays, qvel=np.full_like(arrays["qvel"], np.nan))
    np.savez(tmp_path / "nan.npz", **nan)
    with pytest.raises(ValueError, match="non-finite"):
        load_starts(tmp_path / "nan.npz")
    no_step = {k: v for k, v in arrays.items() if k != "step"}
    np.savez(tmp_path / "nostep.npz", **no_step)
    with pytest.raises(ValueError, match=r"lacks \['step'\]"):
        load_starts(tmp_path / "nostep.npz")
    assert json.loads(str(arrays["meta"]))["format"] == "wpjax-starts"
    no_seed = json.loads(str(arrays["meta"]))
    del no_seed["seed"]
    np.savez(tmp_path / "noseed.npz", **dict(arrays, meta=np.array(json.dumps(no_seed))))
    with pytest.raises(ValueError, match=r"lacks integer \['seed'\]"):
        load_starts(tmp_path / "noseed.npz")
    assert zipfile.is_zipfile(path)


def test_start_files_keep_extra_arrays_and_the_draw_which_the_check_compares(ds, tmp_path):
    """Extra per-start arrays (a push-chain problem's goal) round-trip; a drawn file records
    its dataset, and :func:`check_start_file` names the setting that differs."""
    s = held_out_starts(ds, 4, seed=2, history=2, held_out_fraction=0.4, split_seed=1)
    goal = np.arange(4 * 6, dtype=np.float32).reshape(4, 6)
    length = np.array([3, 3, 5, 5])
    path = save_drawn_starts(tmp_path / "p.npz", ds, s, 0.4, 1,
                             extra=dict(goal_qpos=goal, length=length), note="x")  # fmt: skip
    back, meta = load_starts(path)
    assert sorted(meta["extra"]) == ["goal_qpos", "length"] and meta["note"] == "x"
    np.testing.assert_array_equal(meta["extra"]["goal_qpos"], goal)
    np.testing.assert_array_equal(meta["extra"]["length"], length)
    assert meta["resolution"] == 4 and meta["dataset"]["sha256"]["qpos"] == \
        ds.meta["fields"]["qpos"]["sha256"]
    assert meta["dataset"]["metadata"]["kind"] == "play"
    ok = dict(seed=2, num=4, held_out_fraction=0.4, split_seed=1, history=2)
    check_start_file(path, back, meta, **ok)  # passes
    check_start_file(path, back, meta, **dict(ok, num=3))  # fewer than the file holds
    for change, match in ((dict(seed=3), "holds 4 starts of seed 2, not 4 of seed 3"),
                          (dict(num=5), "holds 4 starts of seed 2, not 5"),
                          (dict(split_seed=0), "--split-seed 0 differs from the 1"),
                          (dict(held_out_fraction=0.1), "--held-out-fraction 0.1 differs"),
                          (dict(history=4), "histories of 2 frames, the world model needs 4")):
        with pytest.raises(ValueError, match=match):
            check_start_file(path, back, meta, **dict(ok, **change))
    meta["dataset"]["metadata"]["scene"] = "push_t"
    check_start_file(path, back, meta, **ok, scene="push_t")
    with pytest.raises(ValueError, match="holds push_t starts, not push_chain ones"):
        check_start_file(path, back, meta, **ok, scene="push_chain")
    with pytest.raises(ValueError, match=r"extra 'length' has shape \(3,\), not \[4"):
        save_starts(tmp_path / "bad.npz", s, extra=dict(length=length[:3]))
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    np.savez(tmp_path / "lost.npz", **{k: v for k, v in arrays.items() if k != "extra_length"})
    with pytest.raises(ValueError, match=r"extra arrays \['goal_qpos'\] against meta"):
        load_starts(tmp_path / "lost.npz")
    nan = dict(arrays, extra_goal_qpos=np.full_like(goal, np.nan))
    np.savez(tmp_path / "nan.npz", **nan)
    with pytest.raises(ValueError, match="extra 'goal_qpos' is float32"):
        load_starts(tmp_path / "nan.npz")


def test_goal_image_shows_the_t_at_the_goal_and_a_clear_pusher():
    scene = make_scene("push_t", resolution=32)
    for k in range(3):
        start = scene.reset(jax.random.PRNGKey(k))
        img = goal_image(scene, start)
        assert img.shape == (32, 32, 3) and img.dtype == jnp.uint8
    # A start whose pusher sits on the goal T: the goal image moves the pusher off it.
    on_t = scene.state_from_poses(scene.goal, scene.goal[0, :2])
    img = goal_image(scene, on_t)
    t_only = scene.renderer.render(scene.goal, jnp.array([9.0, 9.0]))  # pusher off the board
    assert not np.array_equal(np.asarray(img), np.asarray(t_only))  # the pusher is drawn...
    masks = scene.masks(scene.state_from_poses(scene.goal, jnp.array([9.0, 9.0])))
    diff = np.any(np.asarray(img) != np.asarray(t_only), axis=-1)
    assert not np.any(diff & (np.asarray(masks[0]) > 0.5))  # ...but not over the T
