"""Shared test setup: XLA flags before JAX starts, and small shared fixtures."""

import atexit
import os
import shutil
import tempfile

import jax
import pytest

os.environ.setdefault("JAX_PLATFORMS", "cpu")

# The suite compiles far more than it runs: with XLA's LLVM backend at -O0 the whole suite took
# 632 s instead of 1,079 s on a 2-core CPU (its longest training loops run a few seconds
# slower, its compilations much faster). Tests only; the library never sets it. Set the flag
# yourself in XLA_FLAGS to override. Subprocesses of the CLI tests inherit it.
_flags = os.environ.get("XLA_FLAGS", "")
if "xla_backend_optimization_level" not in _flags:
    os.environ["XLA_FLAGS"] = (_flags + " --xla_backend_optimization_level=0").strip()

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


def _relabelled(src: str, scene: str, dest) -> str:
    """A copy of the dataset at ``src`` whose metadata names ``scene``."""
    import json

    shutil.copytree(src, dest)
    meta = json.loads((dest / "meta.json").read_text())
    meta["metadata"]["scene"] = scene
    (dest / "meta.json").write_text(json.dumps(meta))
    return str(dest)


@pytest.fixture(scope="session")
def play_push_t16_as_cubes(play_push_t16, tmp_path_factory):
    """``play_push_t16`` labelled push-cubes play data: its frames and states are push-T's, for
    the tests of the push-cubes script that only draw problems from a dataset (the scripts
    refuse data of another scene). Read-only, like ``play_push_t16``."""
    return _relabelled(play_push_t16, "push_cubes", tmp_path_factory.mktemp("play") / "cubes")


@pytest.fixture(scope="session")
def play_push_t16_as_chain(play_push_t16, tmp_path_factory):
    """``play_push_t16`` labelled push-chain play data (as ``play_push_t16_as_cubes``)."""
    return _relabelled(play_push_t16, "push_chain", tmp_path_factory.mktemp("play") / "chain")
