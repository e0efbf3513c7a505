"""Shared test setup: XLA flags before JAX starts, and small shared fixtures."""

import atexit
import os
import shutil
import tempfile

import jax
import pytest

os.environ.setdefault("JAX_PLATFORMS", "cpu")

# Importing wpjax first sets the XLA flags MJX needs on the CPU (see wpjax/_xla.py); importing
# jax does not start a backend, so the flags still take effect.
import wpjax  # noqa: E402,F401

# A compilation cache for this session only: many tests compile the same computation (an MJX
# step, a tiny U-Net) through different jitted functions, which jit's in-memory caches do not
# share; an identical computation is then loaded instead of compiled again (about 12% of the
# MJX-heavy tests' time on a 2-core CPU). Removed when the session ends.
_CACHE = tempfile.mkdtemp(prefix="wpjax-test-xla-cache-")
atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


@pytest.fixture(scope="session")
def play_push_t16(tmp_path_factory):
    """The tiny push-T play dataset of tiny_play.py (one chunk per episode), generated once per
    session. Read-only for the tests that share it: generation, world-model and prior training.
    """
    import tiny_play

    return str(tiny_play.generate(tmp_path_factory.mktemp("play") / "push_t"))
