"""Shared test setup: XLA flags before JAX starts, and small shared fixtures."""

import os

import pytest

os.environ.setdefault("JAX_PLATFORMS", "cpu")

# Importing wpjax first sets the XLA flags MJX needs on the CPU (see wpjax/_xla.py).
import wpjax  # noqa: E402,F401


@pytest.fixture(scope="session")
def play_push_t16(tmp_path_factory):
    """The tiny push-T play dataset of tiny_play.py (one chunk per episode), generated once per
    session. Read-only for the tests that share it: generation, world-model and prior training.
    """
    import tiny_play

    return str(tiny_play.generate(tmp_path_factory.mktemp("play") / "push_t"))
