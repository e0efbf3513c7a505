"""Play-data generation: stored states restore exactly, chunking does not change the data."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tiny_play
from PIL import Image
from tiny_play import ENVS, SEED, STEPS

from wpjax.data import load_dataset
from wpjax.data import view as view_mod
from wpjax.data.generate import generate_play
from wpjax.sim import make_scene


@pytest.fixture(scope="module")
def dataset(play_push_t16):
    """The session's shared play dataset (generated in one chunk per episode)."""
    return load_dataset(play_push_t16)


def test_layout_and_metadata(dataset):
    assert dataset.num_episodes == ENVS and dataset.episode_lengths.tolist() == [STEPS] * ENVS
    assert dataset["frames"].shape == (ENVS * STEPS, 16, 16, 3)
    assert dataset["actions"].dtype == np.float32
    md = dataset.metadata
    assert md["scene"] == "push_t" and md["seed"] == SEED and md["resolution"] == 16
    assert abs(md["dt"] - 0.18) < 1e-9
    a = np.asarray(dataset["actions"])
    assert np.abs(a).max() <= md["action_limit"] + 1e-6


def test_stored_state_restores_exactly(dataset):
    sc = make_scene("push_t", resolution=16)
    step, render = jax.jit(sc.step), jax.jit(sc.render)
    for e in range(ENVS):
        ep = dataset.episode(e)
        for t in (0, 4, STEPS - 2):
            s = sc.set_state(None, ep["qpos"][t], ep["qvel"][t])
            np.testing.assert_array_equal(render(s), ep["frames"][t])
            np.testing.assert_array_equal(sc.poses(s), ep["poses"][t])
            s1 = step(s, jnp.asarray(ep["actions"][t]))
            np.testing.assert_allclose(s1.qpos, ep["qpos"][t + 1], atol=1e-6)
            np.testing.assert_array_equal(render(s1), ep["frames"][t + 1])


def test_chunk_size_does_not_change_data(dataset, tmp_path):
    # chunks of 5: four full ones and a short last one, against one chunk per episode
    other = tiny_play.generate(tmp_path / "b", chunk=5)
    b = load_dataset(other)
    np.testing.assert_array_equal(b["frames"], dataset["frames"])
    np.testing.assert_allclose(b["qpos"], dataset["qpos"], atol=1e-6)


def test_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="positive"):
        generate_play("push_t", tmp_path / "x", hours=0.0)
    with pytest.raises(ValueError, match="unknown scene option"):
        generate_play("push_t", tmp_path / "x", hours=tiny_play.HOURS, scene_overrides={"res": 16})
    assert not (tmp_path / "x").exists()


def test_viewer_writes_sheet_and_gif(dataset, tmp_path):
    sheet, gif = tmp_path / "sheet.png", tmp_path / "clip.gif"
    view_mod.main([str(dataset.path), "--sheet", str(sheet), "--gif", str(gif),
                   "--cols", "4", "--stride", "3", "--gif-steps", "6"])
    img = Image.open(sheet)
    assert img.size[0] > 4 * 16 and img.size[1] >= ENVS * 16
    clip = Image.open(gif)
    assert clip.n_frames == 6
