"""XLA flags wpjax needs, applied before JAX initialises its backends.

On the CPU, MJX compiled with XLA's fusion emitters runs up to ~1000x slower (jax 0.10.x), so
``--xla_cpu_use_fusion_emitters=false`` is appended to ``XLA_FLAGS`` when wpjax is imported.
The flag only affects CPU compilation. Set ``WPJAX_KEEP_XLA_FLAGS=1`` to leave ``XLA_FLAGS``
untouched. If JAX has already initialised a backend the flag cannot take effect; a warning says
so when the CPU is the default backend.
"""

from __future__ import annotations

import os
import sys
import warnings

CPU_FLAG = "--xla_cpu_use_fusion_emitters=false"


def _backends_initialised() -> bool:
    xb = sys.modules.get("jax._src.xla_bridge")
    if xb is None:
        return False
    backends = getattr(xb, "_backends", None)
    return bool(backends)


def configure() -> None:
    """Append the CPU flag to ``XLA_FLAGS`` unless the user opted out or set it already."""
    if os.environ.get("WPJAX_KEEP_XLA_FLAGS"):
        return
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_use_fusion_emitters" in flags:
        return
    if _backends_initialised():
        import jax

        if jax.default_backend() == "cpu":
            warnings.warn(
                "wpjax was imported after JAX initialised its CPU backend, so "
                f"{CPU_FLAG} could not be set; MJX will be very slow. Import wpjax first "
                "or export XLA_FLAGS yourself.",
                stacklevel=3,
            )
        return
    os.environ["XLA_FLAGS"] = (flags + " " + CPU_FLAG).strip()
