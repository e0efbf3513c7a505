"""Measured results as files: ``{"provenance": {...}, "rows": [flat records]}`` JSON + a table.

Every ``eval/`` script writes its numbers through :func:`write_results`, so all result files
share one shape (DESIGN §5): provenance names the command, git commit, device, JAX version and
date; rows are flat records whose field names carry units (``steps_per_s``, ``err_cm``).
"""

from __future__ import annotations

import datetime
import hashlib
import json
import os
import shlex
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from wpjax.fileio import atomic_path


def git_commit() -> str:
    """The checkout's commit (with ``+dirty`` if it has uncommitted changes), or ``unknown``.

    ``WPJAX_GIT_COMMIT`` overrides it, for copies of a checkout without ``.git`` (a GPU box).
    """
    if os.environ.get("WPJAX_GIT_COMMIT"):
        return os.environ["WPJAX_GIT_COMMIT"]
    try:
        here = Path(__file__).resolve().parent
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True,
                             text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=here, capture_output=True, text=True, check=True).stdout
        return sha + ("+dirty" if dirty.strip() else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def device_description() -> str:
    """E.g. ``gpu: NVIDIA H100 80GB HBM3 x1`` or ``cpu: 2 cores``."""
    import jax

    devs = jax.devices()
    kind = devs[0].platform
    if kind == "cpu":
        return f"cpu: {os.cpu_count()} cores"
    return f"{kind}: {devs[0].device_kind} x{len(devs)}"


_COMMIT_AT_START: str | None = None


def provenance(command: str | None = None) -> dict[str, str]:
    """Provenance of a result; the commit is the one checked out when this module was first
    imported (the start of the run), not when the result is written.

    ``WPJAX_CALL``, where set, is the outer command that ran this one, recorded as ``call``
    (``scripts/gpu_jobs.sh`` sets it to its own call, so that results written on the GPU
    machine, and the provenance entries merged into them there, say which call made them).
    """
    import jax

    prov = {
        "command": command or " ".join(shlex.quote(a) for a in ["python", *sys.argv]),
        "git_commit": _COMMIT_AT_START or git_commit(),
        "device": device_description(),
        "jax": jax.__version__,
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    }
    if os.environ.get("WPJAX_CALL"):
        prov["call"] = os.environ["WPJAX_CALL"]
    return prov


def format_table(rows: Sequence[dict[str, Any]], columns: Sequence[str] | None = None) -> str:
    """A markdown table of flat records (floats to 4 significant digits)."""
    if not rows:
        return "(no rows)"
    cols = list(columns or dict.fromkeys(k for r in rows for k in r))

    def fmt(v):
        if isinstance(v, float):
            return f"{v:.4g}"
        return str(v)

    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(fmt(r.get(c, "")) for c in cols) + " |" for r in rows]
    return "\n".join(lines)


def write_results(path: str | os.PathLike, rows: list[dict[str, Any]],
                  command: str | None = None, extra: dict[str, Any] | None = None,
                  echo: bool = True) -> Path:
    """Write rows with provenance to ``path`` atomically and (with ``echo``) print them as a
    table."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    doc: dict[str, Any] = {"provenance": provenance(command), "rows": rows}
    if extra:
        doc.update(extra)
    with atomic_path(path) as tmp, open(tmp, "w") as f:
        json.dump(doc, f, indent=2, allow_nan=False)
        f.write("\n")
    if echo:
        print(format_table(rows))
        try:  # the path as the user would type it from here, not the machine's absolute one
            shown = path.resolve().relative_to(Path.cwd().resolve())
        except ValueError:
            shown = path
        print(f"wrote {shown}")
    return path


def fingerprint(settings: dict[str, Any]) -> str:
    """12 hex digits identifying ``settings`` (JSON with sorted keys; ``str`` of anything
    else), to tell whether stored results were made with the same settings."""
    text = json.dumps(settings, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def files_digest(path: str | os.PathLike, content: bool) -> str:
    """A hash of the files under ``path``: their names and sizes, and with ``content`` their
    bytes."""
    path = Path(path)
    h = hashlib.sha256()
    files = sorted(q for q in path.rglob("*") if q.is_file()) if path.is_dir() else [path]
    for q in files:
        h.update(f"{q.relative_to(path) if path.is_dir() else q.name}:{q.stat().st_size};".encode())
        if content:
            h.update(q.read_bytes())
    return h.hexdigest()[:16]


_COMMIT_AT_START = git_commit()


def merge_methods(old: dict[str, Any], rows: list[dict[str, Any]], extra: dict[str, Any],
                  keys: Sequence[str] = (), field: str = "method") -> tuple[list, dict]:
    """Rows and extras with those of ``old`` (a results document) for the methods not
    evaluated now kept in front, so one table can be filled method by method.

    Args:
        old: the existing document (``{"provenance", "rows", ...}``).
        rows: the new rows; ``row[field]`` names each row's method.
        extra: the new document's other keys.
        keys: keys of ``extra`` holding lists of per-method records (``record[field]``),
            merged the same way.
        field: the record field that names the method.

    Returns:
        ``(rows, extra)``; ``old``'s provenance and kept methods go under ``extra["merged"]``.
    """
    now = {r[field] for r in rows}
    kept = [r for r in old.get("rows", []) if r.get(field) not in now]
    if not kept:
        return rows, extra
    extra = dict(extra)
    for key in keys:
        extra[key] = [r for r in old.get(key, []) if r.get(field) not in now] + extra.get(key, [])
    merged = {"provenance": old.get("provenance"),
              "methods": sorted({str(r.get(field)) for r in kept})}
    extra["merged"] = old.get("merged", []) + [merged]
    return kept + rows, extra
