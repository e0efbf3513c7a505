"""Shared test setup: XLA flags before JAX starts, and small shared fixtures."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

# Importing wpjax first sets the XLA flags MJX needs on the CPU (see wpjax/_xla.py).
import wpjax  # noqa: E402,F401
