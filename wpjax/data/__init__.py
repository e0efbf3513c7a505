"""Datasets on disk: the one format (``meta.json`` + one ``.npy`` per field), and windows.

See :mod:`wpjax.data.format` for the layout and :mod:`wpjax.data.windows` for sampling
training windows that never cross an episode boundary.
"""

from wpjax.data.format import (
    FORMAT_VERSION,
    Dataset,
    DatasetError,
    load_dataset,
)
from wpjax.data.windows import (
    choose_window_starts,
    gather_windows,
    sample_variable_windows,
    sample_windows,
    train_test_split_episodes,
    valid_window_starts,
    window_table,
)
from wpjax.data.writer import DatasetWriter, write_dataset

__all__ = [
    "FORMAT_VERSION",
    "Dataset",
    "DatasetError",
    "DatasetWriter",
    "choose_window_starts",
    "gather_windows",
    "load_dataset",
    "sample_variable_windows",
    "sample_windows",
    "train_test_split_episodes",
    "valid_window_starts",
    "window_table",
    "write_dataset",
]
