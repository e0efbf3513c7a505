"""XLA flags wpjax needs, applied before JAX initialises its backends.

On the CPU, MJX compiled with XLA's fusion emitters runs up to ~1000x slower (jax 0.10.x), so
``--xla_cpu_use_fusion_emitters=false`` is appended to ``XLA_FLAGS`` when wpjax is imported
with a jaxlib older than 0.11 (jaxlib 0.11 no longer knows the flag and aborts on it). The
flag only affects CPU compilation. Set ``WPJAX_KEEP_XLA_FLAGS=1`` to leave ``XLA_FLAGS``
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


def flag_supported() -> bool:
    """Whether the installed jaxlib knows the CPU fusion-emitter flag (it is gone in 0.11)."""
    try:
        from importlib.metadata import version

        major, minor = (int(x) for x in version("jaxlib").split(".")[:2])
    except Exception:  # noqa: BLE001  (unknown or unparsable version: leave flags alone)
        return False
    return (major, minor) < (0, 11)


def configure() -> None:
    """Append the CPU flag to ``XLA_FLAGS`` unless the user opted out or set it already."""
    if os.environ.get("WPJAX_KEEP_XLA_FLAGS") or not flag_supported():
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
