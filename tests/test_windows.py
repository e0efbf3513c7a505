"""Tests of window sampling and the episode split."""

from __future__ import annotations

import numpy as np
import pytest

from wpjax.data import (
    load_dataset,
    sample_variable_windows,
    sample_windows,
    train_test_split_episodes,
    valid_window_starts,
    window_table,
    write_dataset,
)

LENGTHS = (5, 2, 7, 1, 4)


def brute_force_starts(lengths, window, episodes=None) -> list[int]:
    """Start indices whose window stays inside one episode, by checking every index."""
    episode_of = np.repeat(np.arange(len(lengths)), lengths)  # [N]
    keep = range(len(lengths)) if episodes is None else set(episodes)
    n = len(episode_of)
    return [
        s
        for s in range(n - window + 1)
        if episode_of[s] == episode_of[s + window - 1] and episode_of[s] in keep
    ]


@pytest.mark.parametrize("window", [1, 2, 3, 5, 7])
def test_valid_window_starts_match_brute_force(window):
    starts = valid_window_starts(LENGTHS, window)
    assert starts.dtype == np.int64
    assert starts.tolist() == brute_force_starts(LENGTHS, window)
    subset = [2, 0]
    got = valid_window_starts(LENGTHS, window, episodes=subset)
    assert got.tolist() == brute_force_starts(LENGTHS, window, subset)


def test_valid_window_starts_errors():
    with pytest.raises(ValueError, match="longer than every selected episode.*longest 7"):
        valid_window_starts(LENGTHS, 8)
    with pytest.raises(ValueError, match="longer than every selected episode"):
        valid_window_starts(LENGTHS, 6, episodes=[0, 1])  # only episode 2 is long enough
    with pytest.raises(ValueError, match="window must be an int >= 1"):
        valid_window_starts(LENGTHS, 0)
    with pytest.raises(ValueError, match="episodes must lie in"):
        valid_window_starts(LENGTHS, 2, episodes=[5])


@pytest.fixture
def dataset(tmp_path):
    """A dataset whose actions[:, 0] is the global step index and actions[:, 1] the episode."""
    episodes, g = [], 0
    for e, t in enumerate(LENGTHS):
        index = np.arange(g, g + t)
        g += t
        episodes.append(
            {
                "frames": np.broadcast_to(
                    (index % 256).astype(np.uint8)[:, None, None, None], (t, 2, 3, 3)
                ),
                "actions": np.stack([index, np.full(t, e)], axis=1).astype(np.float32),
            }
        )
    return load_dataset(write_dataset(tmp_path / "ds", episodes, {}))


def test_every_sampled_window_lies_within_one_episode(dataset):
    window = 3
    starts = valid_window_starts(dataset.episode_lengths, window)
    batch = sample_windows(
        dataset, starts, np.random.default_rng(0), 64, window, ("frames", "actions")
    )
    assert batch["frames"].shape == (64, window, 2, 3, 3) and batch["frames"].dtype == np.uint8
    assert batch["actions"].shape == (64, window, 2) and batch["actions"].dtype == np.float32
    assert not isinstance(batch["actions"], np.memmap)
    index = batch["actions"][..., 0].astype(np.int64)  # [B, W] global steps
    episode = batch["actions"][..., 1]  # [B, W]
    np.testing.assert_array_equal(np.diff(index, axis=1), 1)  # consecutive steps
    assert (episode == episode[:, :1]).all()  # one episode per window
    np.testing.assert_array_equal(batch["frames"][:, :, 0, 0, 0], index % 256)  # fields aligned
    assert len(np.unique(index[:, 0])) > 5  # actually random over the starts


def test_sampling_is_deterministic_and_works_on_plain_arrays(dataset):
    starts = valid_window_starts(dataset.episode_lengths, 2)
    arrays = {"actions": np.asarray(dataset["actions"])}
    a = sample_windows(dataset, starts, np.random.default_rng(7), 16, 2, ["actions"])
    b = sample_windows(arrays, starts, np.random.default_rng(7), 16, 2, ["actions"])
    np.testing.assert_array_equal(a["actions"], b["actions"])
    # Same as naive per-window slicing, in the sampled order.
    chosen = starts[np.random.default_rng(7).integers(0, starts.size, size=16)]
    naive = np.stack([arrays["actions"][s : s + 2] for s in chosen])
    np.testing.assert_array_equal(a["actions"], naive)


def test_windows_restricted_to_training_episodes(dataset):
    train, test = train_test_split_episodes(dataset.num_episodes, 0.4, seed=1)
    starts = valid_window_starts(dataset.episode_lengths, 1, episodes=train)
    batch = sample_windows(dataset, starts, np.random.default_rng(0), 200, 1, ["actions"])
    seen = set(batch["actions"][:, 0, 1].astype(int).tolist())
    assert seen <= set(train.tolist()) and seen.isdisjoint(test.tolist())


def test_sample_windows_errors(dataset):
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="non-empty"):
        sample_windows(dataset, np.array([], np.int64), rng, 4, 2, ["actions"])
    with pytest.raises(ValueError, match="outside the field's 19 steps"):
        sample_windows(dataset, np.array([18]), rng, 4, 2, ["actions"])
    with pytest.raises(KeyError, match="qpos"):
        sample_windows(dataset, np.array([0]), rng, 4, 2, ["qpos"])


def test_variable_windows_lie_in_one_episode_and_pad_with_their_last_step(dataset):
    table = window_table(dataset.episode_lengths, 2, 5, episodes=[0, 1, 2, 4])
    assert sorted(table) == [2, 3, 4, 5]
    assert table[5].tolist() == brute_force_starts(LENGTHS, 5, [0, 1, 2, 4])
    batch, n = sample_variable_windows(dataset, table, np.random.default_rng(3), 400,
                                       ("frames", "actions"))  # fmt: skip
    assert n.dtype == np.int32 and n.shape == (400,) and set(n.tolist()) == {2, 3, 4, 5}
    assert batch["actions"].shape == (400, 5, 2) and batch["frames"].shape == (400, 5, 2, 3, 3)
    index = batch["actions"][..., 0].astype(np.int64)  # [B, 5] global steps
    episode = batch["actions"][..., 1]
    assert (episode == episode[:, :1]).all() and not np.isin(episode, [3]).any()
    for row, k in zip(index, n, strict=True):  # k consecutive steps, then the last one again
        np.testing.assert_array_equal(row[:k], row[0] + np.arange(k))
        assert (row[k:] == row[k - 1]).all()
    np.testing.assert_array_equal(batch["frames"][:, :, 0, 0, 0], index % 256)
    again, n2 = sample_variable_windows(dataset, table, np.random.default_rng(3), 400,
                                        ("actions",))  # fmt: skip
    np.testing.assert_array_equal(again["actions"], batch["actions"])
    np.testing.assert_array_equal(n2, n)


def test_variable_window_errors(dataset):
    with pytest.raises(ValueError, match="min_window <= max_window"):
        window_table(dataset.episode_lengths, 4, 3)
    with pytest.raises(ValueError, match="longer than every selected episode"):
        window_table(dataset.episode_lengths, 2, 8)
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="non-empty start arrays"):
        sample_variable_windows(dataset, {}, rng, 4, ["actions"])
    with pytest.raises(ValueError, match="batch >= 1"):
        sample_variable_windows(dataset, window_table(LENGTHS, 1, 2), rng, 0, ["actions"])


def test_episode_split_deterministic_disjoint_and_complete():
    train, test = train_test_split_episodes(50, 0.2, seed=3)
    train2, test2 = train_test_split_episodes(50, 0.2, seed=3)
    np.testing.assert_array_equal(train, train2)
    np.testing.assert_array_equal(test, test2)
    assert len(test) == 10 and len(train) == 40
    assert np.intersect1d(train, test).size == 0
    np.testing.assert_array_equal(np.union1d(train, test), np.arange(50))
    assert (np.diff(train) > 0).all() and (np.diff(test) > 0).all()
    assert train.dtype == np.int64 and test.dtype == np.int64
    other = train_test_split_episodes(50, 0.2, seed=4)[1]
    assert not np.array_equal(test, other)  # the seed matters


def test_episode_split_edge_cases():
    assert train_test_split_episodes(5, 0.0, seed=0)[1].size == 0
    assert train_test_split_episodes(5, 0.01, seed=0)[1].size == 1  # at least one held out
    assert train_test_split_episodes(2, 0.9, seed=0)[0].size == 1  # at least one to train on
    with pytest.raises(ValueError, match="test_fraction"):
        train_test_split_episodes(5, 1.0, seed=0)
    with pytest.raises(ValueError, match="at least 2 episodes"):
        train_test_split_episodes(1, 0.5, seed=0)
