"""Shared test setup: XLA flags before JAX starts, and small shared fixtures."""

import os

# MJX on the CPU needs this flag (see wpjax/_xla.py); set it before anything imports jax.
if "xla_cpu_use_fusion_emitters" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + " --xla_cpu_use_fusion_emitters=false"
    ).strip()
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import wpjax  # noqa: E402,F401
