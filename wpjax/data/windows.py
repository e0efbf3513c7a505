"""Fixed-length windows of consecutive steps, for training sequence models on a dataset.

A window ``[s, s + window)`` is a run of global step indices (into the ``[N, ...]`` arrays of a
:class:`~wpjax.data.format.Dataset`) that lies inside one episode, so it never spans the seam
between two episodes. The usual pipeline::

    train_eps, test_eps = train_test_split_episodes(ds.num_episodes, 0.1, seed=0)
    starts = valid_window_starts(ds.episode_lengths, window=h + 1, episodes=train_eps)
    batch = sample_windows(ds, starts, rng, batch=64, window=h + 1, fields=("frames", "actions"))
    # batch["frames"]: uint8 [64, h + 1, H, W, C]; batch["actions"]: float32 [64, h + 1, A]
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from wpjax.data.format import Dataset


def valid_window_starts(
    episode_lengths: Sequence[int] | np.ndarray,
    window: int,
    episodes: Sequence[int] | np.ndarray | None = None,
) -> np.ndarray:
    """Every global start index ``s`` such that ``[s, s + window)`` lies inside one episode.

    Args:
        episode_lengths: steps per episode, [E].
        window: window length in steps, >= 1.
        episodes: if given, only windows inside these episodes (e.g. the training split).

    Returns:
        int64 [M], sorted ascending; episode ``e`` contributes ``max(T_e - window + 1, 0)``.

    Raises:
        ValueError: ``window < 1``, a bad episode index, or no selected episode is at least
            ``window`` steps long.
    """
    lengths = np.asarray(episode_lengths, dtype=np.int64)  # [E]
    if lengths.ndim != 1 or lengths.size == 0 or (lengths < 0).any():
        raise ValueError(f"episode_lengths must be a non-empty 1-D list of counts, got {lengths}")
    if isinstance(window, bool) or not isinstance(window, int | np.integer) or window < 1:
        raise ValueError(f"window must be an int >= 1, got {window!r}")
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)  # [E]
    if episodes is None:
        chosen = np.arange(lengths.size)
    else:
        chosen = np.unique(np.asarray(episodes, dtype=np.int64))  # sorted, no repeats
        if chosen.size and (chosen[0] < 0 or chosen[-1] >= lengths.size):
            raise ValueError(f"episodes must lie in [0, {lengths.size}), got {chosen.tolist()}")
    counts = np.maximum(lengths[chosen] - window + 1, 0)  # [E'] windows per chosen episode
    total = int(counts.sum())
    if total == 0:
        longest = int(lengths[chosen].max()) if chosen.size else 0
        raise ValueError(
            f"window of {window} steps is longer than every selected episode "
            f"({chosen.size} episodes, longest {longest} steps)"
        )
    # Start of each chosen episode, repeated once per window, plus the offset within it.
    first = np.repeat(starts[chosen], counts)  # [M]
    offset = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)  # [M]
    return first + offset


def choose_window_starts(
    episode_lengths: Sequence[int] | np.ndarray,
    window: int,
    n: int,
    seed: int | Sequence[int],
    episodes: Sequence[int] | np.ndarray | None = None,
) -> np.ndarray:
    """``n`` distinct window starts (all of them if fewer exist), drawn without replacement by
    ``numpy.random.default_rng(seed)`` from :func:`valid_window_starts`, sorted: the fixed,
    documented choice of the evaluation scripts.

    Raises:
        ValueError: as :func:`valid_window_starts`, or ``n < 1``.
    """
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
        raise ValueError(f"n must be an int >= 1, got {n!r}")
    starts = valid_window_starts(episode_lengths, window, episodes)
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(starts, size=min(n, len(starts)), replace=False))


def sample_windows(
    dataset_or_arrays: Dataset | Mapping[str, Any],
    starts: np.ndarray,
    rng: np.random.Generator,
    batch: int,
    window: int,
    fields: Sequence[str],
    lengths: Mapping[str, int] | None = None,
) -> dict[str, np.ndarray]:
    """Samples ``batch`` windows uniformly (with replacement) from ``starts`` and gathers them.

    Each field is read once with sorted, de-duplicated indices (overlapping windows share reads),
    which keeps memmapped access close to sequential, then expanded to the batch order.

    Args:
        dataset_or_arrays: a :class:`Dataset` or a mapping ``{field: array [N, ...]}``.
        starts: int [M] global window starts, typically from :func:`valid_window_starts`.
        rng: numpy generator; the only source of randomness.
        batch: number of windows B, >= 1.
        window: steps per window W, >= 1 (the length ``starts`` were computed for).
        fields: which fields to gather.
        lengths: optional ``{field: L}`` with ``1 <= L <= W``: gather only the first ``L`` steps
            of each window for that field (e.g. a few context frames but a long action chunk);
            fields not named get the whole window.

    Returns:
        ``{field: array [B, W (or L), ...]}`` in memory (not memmaps), in the sampled order.

    Raises:
        ValueError: empty ``starts``, bad sizes, or a window running past the arrays' end.
        KeyError: a field the source does not hold.
    """
    starts = np.asarray(starts, dtype=np.int64)  # [M]
    if starts.ndim != 1 or starts.size == 0:
        raise ValueError(f"starts must be a non-empty 1-D array, got shape {starts.shape}")
    if batch < 1 or window < 1:
        raise ValueError(f"batch and window must be >= 1, got batch={batch}, window={window}")
    chosen = starts[rng.integers(0, starts.size, size=batch)]  # [B]
    return gather_windows(dataset_or_arrays, chosen, window, fields, lengths)


def gather_windows(
    dataset_or_arrays: Dataset | Mapping[str, Any],
    starts: np.ndarray,
    window: int,
    fields: Sequence[str],
    lengths: Mapping[str, int] | None = None,
) -> dict[str, np.ndarray]:
    """The windows at ``starts`` (in that order, repeats allowed), gathered as
    :func:`sample_windows` does: ``{field: array [len(starts), W (or L), ...]}`` in memory.

    Raises:
        ValueError: as :func:`sample_windows`.
        KeyError: a field the source does not hold.
    """
    chosen = np.asarray(starts, dtype=np.int64)  # [B]
    if chosen.ndim != 1 or chosen.size == 0:
        raise ValueError(f"starts must be a non-empty 1-D array, got shape {chosen.shape}")
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    if not fields:
        raise ValueError("fields must name at least one field")
    lengths = dict(lengths or {})
    if unknown := set(lengths) - set(fields):
        raise ValueError(f"lengths names fields {sorted(unknown)} that are not in fields")
    for name, n in lengths.items():
        if isinstance(n, bool) or not isinstance(n, int | np.integer) or not 1 <= n <= window:
            raise ValueError(f"lengths[{name!r}] must be an int in [1, window={window}], got {n!r}")
    steps = {name: int(lengths.get(name, window)) for name in fields}
    index = {n: chosen[:, None] + np.arange(n, dtype=np.int64) for n in set(steps.values())}
    return {name: _gather(dataset_or_arrays, name, index[n]) for name, n in steps.items()}


def _gather(dataset_or_arrays: Dataset | Mapping[str, Any], name: str,
            index: np.ndarray) -> np.ndarray:  # fmt: skip
    """``field[index]`` for global step indices ``index [B, n]``, read once per distinct step
    in ascending order (overlapping windows share reads; memmapped access stays sequential)."""
    unique, inverse = np.unique(index, return_inverse=True)  # [U] sorted, [B * n]
    array = dataset_or_arrays[name]  # [N, ...]
    if unique[0] < 0 or unique[-1] >= len(array):
        raise ValueError(
            f"field {name!r}: windows reach steps [{unique[0]}, {unique[-1]}], "
            f"outside the field's {len(array)} steps"
        )
    rows = np.take(array, unique, axis=0)  # [U, ...]
    return rows[inverse.reshape(index.shape)]  # [B, n, ...]


def window_table(
    episode_lengths: Sequence[int] | np.ndarray,
    min_window: int,
    max_window: int,
    episodes: Sequence[int] | np.ndarray | None = None,
) -> dict[int, np.ndarray]:
    """``{n: valid_window_starts(episode_lengths, n, episodes)}`` for every length ``n`` in
    ``[min_window, max_window]``: the table :func:`sample_variable_windows` draws from.

    Raises:
        ValueError: ``not 1 <= min_window <= max_window``, or as :func:`valid_window_starts`
            for ``max_window`` (no selected episode holds a window of the longest length).
    """
    if not 1 <= min_window <= max_window:
        raise ValueError(f"need 1 <= min_window <= max_window, got {min_window}, {max_window}")
    return {n: valid_window_starts(episode_lengths, n, episodes)
            for n in range(int(min_window), int(max_window) + 1)}  # fmt: skip


def sample_variable_windows(
    dataset_or_arrays: Dataset | Mapping[str, Any],
    table: Mapping[int, np.ndarray],
    rng: np.random.Generator,
    batch: int,
    fields: Sequence[str],
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Samples ``batch`` windows of random lengths: a length ``n`` uniformly from the table's
    lengths, then a start uniformly among the windows of that length (with replacement).

    Every field comes back padded to the longest length ``W`` of the table: steps ``n .. W-1``
    of a window repeat its last step ``n - 1``, so the shapes stay fixed for ``jit`` and the
    padding never reaches into the next episode.

    Args:
        dataset_or_arrays: a :class:`Dataset` or a mapping ``{field: array [N, ...]}``.
        table: ``{length: window starts}`` from :func:`window_table`.
        rng: numpy generator; the only source of randomness.
        batch: number of windows B, >= 1.
        fields: which fields to gather.

    Returns:
        ``({field: array [B, W, ...]}, lengths int32 [B])``.

    Raises:
        ValueError: an empty table or length, ``batch < 1``, no fields, or a window past the
            arrays' end.
    """
    if not table or any(np.asarray(s).size == 0 for s in table.values()):
        raise ValueError("table must map lengths >= 1 to non-empty start arrays")
    if batch < 1 or not fields:
        raise ValueError(f"need batch >= 1 and at least one field, got {batch}, {fields}")
    sizes = np.array(sorted(table), dtype=np.int64)  # [K]
    if sizes[0] < 1:
        raise ValueError(f"window lengths must be >= 1, got {sizes[0]}")
    n = sizes[rng.integers(0, sizes.size, size=batch)]  # [B]
    starts = np.empty(batch, dtype=np.int64)
    for k in np.unique(n):
        pick = np.flatnonzero(n == k)
        options = np.asarray(table[int(k)], dtype=np.int64)
        starts[pick] = options[rng.integers(0, options.size, size=pick.size)]
    index = starts[:, None] + np.minimum(np.arange(sizes[-1]), n[:, None] - 1)  # [B, W]
    return {name: _gather(dataset_or_arrays, name, index) for name in fields}, n.astype(np.int32)


def train_test_split_episodes(
    num_episodes: int, test_fraction: float, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """Splits episode indices into disjoint train and test sets, deterministically from ``seed``.

    Splitting by whole episodes keeps held-out trajectories unseen: no training window overlaps
    a test episode. The test set has ``test_fraction * num_episodes`` episodes rounded half up,
    at least one when ``test_fraction > 0`` and at most ``num_episodes - 1``.

    Args:
        num_episodes: E, >= 1.
        test_fraction: in [0, 1).
        seed: seed of the permutation (same seed, same split, on every machine).

    Returns:
        (train, test): sorted int64 arrays that partition ``range(num_episodes)``.
    """
    if isinstance(num_episodes, bool) or not isinstance(num_episodes, int | np.integer):
        raise ValueError(f"num_episodes must be an int, got {num_episodes!r}")
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    if not 0.0 <= test_fraction < 1.0:
        raise ValueError(f"test_fraction must be in [0, 1), got {test_fraction}")
    num_test = int(np.floor(test_fraction * num_episodes + 0.5))
    if test_fraction > 0:
        if num_episodes < 2:
            raise ValueError("a non-empty test split needs at least 2 episodes, got 1")
        num_test = min(max(num_test, 1), num_episodes - 1)
    order = np.random.default_rng(seed).permutation(num_episodes)  # [E]
    return np.sort(order[num_test:]).astype(np.int64), np.sort(order[:num_test]).astype(np.int64)
