r"""Adopt a result JSON that came back from the GPU machine into the repository.

    python scripts/adopt_results.py RETURNED/push_t_table.json eval/results/push_t_table.json \
        --command 'METHODS=mcts_progress COMMIT=abc1234 bash scripts/gpu_jobs.sh $OUT 585 table' \
        --figures RETURNED --note status_note='slices 0-1 on a fresh H200 (2026-12-24)'

``scripts/gpu_jobs.sh`` runs the evaluations on the GPU machine with their outputs under
``runs/`` and returns them through ``$OUT``; what the repository keeps lives under
``eval/results/``. Adopting a returned JSON:

- rewrites every figure path it holds (``runs/<...>/figures/NAME.png`` or ``.gif``, in its
  ``figures`` list and in any ``figure`` or ``figures`` field of its rows and records) to the
  destination's ``figures/`` folder, and copies those figures there from ``--figures`` (the
  folder they came back in; every rewritten figure must be there, or nothing is written);
  ``--figure-suffix S`` names each ``NAME.png`` ``NAME<S>.png`` there, so that a second run of
  the same evaluation (another machine, retrained models) keeps its figures beside the first's;
- prefixes its provenance's ``command`` with ``--command``, the GPU call that ran it
  (``"<call>, which ran: <command>"``), so the file says how to make it again; without
  ``--command``, with the ``call`` its provenance recorded (``scripts/gpu_jobs.sh`` sets it,
  :func:`wpjax.results.provenance`), and the call is then kept as it came back;
- sets provenance notes given as ``--note KEY=TEXT`` (``status_note``, ``paths_note``), and
  keeps the notes of the file it replaces that neither the JSON nor ``--note`` sets (a GPU run
  writes no notes, so a ``paths_note`` written once stays);
- writes the destination atomically (indent 2, as :func:`wpjax.results.write_results` does),
  and, where the JSON came back with its markdown rendering next to it (``t.json`` and
  ``t.md``, as ``eval/push_t_table.py`` writes them), that ``.md`` next to the destination.

The JSON's numbers are not touched.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from wpjax.fileio import atomic_path  # noqa: E402

FIGURE = re.compile(r"^runs/(?:[^/]+/)*figures/([^/]+\.(?:png|gif))$")
FIGURE_KEYS = ("figure", "figures")


def renamed(name: str, suffix: str) -> str:
    """``NAME.ext`` as ``NAME<suffix>.ext``."""
    stem, dot, ext = name.rpartition(".")
    return f"{stem}{suffix}{dot}{ext}"


def rewrite_figures(doc: dict, dest_figures: str, suffix: str = "") -> list[str]:
    """Rewrite the figure paths of ``doc`` in place to ``dest_figures/NAME`` (``NAME<suffix>``
    before its extension); returns the names as they came back (in order, without repeats)."""
    names: list[str] = []

    def fix(v):
        if isinstance(v, str):
            m = FIGURE.match(v)
            if m is None:
                return v
            if m.group(1) not in names:
                names.append(m.group(1))
            return f"{dest_figures}/{renamed(m.group(1), suffix)}"
        if isinstance(v, list):
            return [fix(x) for x in v]
        return v

    def walk(o):
        if isinstance(o, dict):
            for k, v in o.items():
                if k in FIGURE_KEYS:
                    o[k] = fix(v)
                else:
                    walk(v)
        elif isinstance(o, list):
            for x in o:
                walk(x)

    walk(doc)
    return names


def kept_notes(dest: Path) -> dict[str, str]:
    """The ``*_note`` entries of the provenance of the file at ``dest`` (none if there is no
    such file or it is not a result)."""
    try:
        prov = json.loads(dest.read_text()).get("provenance")
    except (OSError, json.JSONDecodeError, AttributeError):
        return {}
    if not isinstance(prov, dict):
        return {}
    return {k: v for k, v in prov.items() if k.endswith("_note") and isinstance(v, str)}


def adopt(src: Path, dest: Path, command: str | None, figures: Path | None,
          notes: dict[str, str], root: Path, figure_suffix: str = "") -> list[str]:
    """Write ``src`` adopted to ``dest`` (module docstring); returns the figures copied (as
    they came back)."""
    if not re.fullmatch(r"[A-Za-z0-9_.-]*", figure_suffix):
        raise SystemExit(f"error: --figure-suffix {figure_suffix!r}: use letters, digits, "
                         f"'_', '.' and '-' only")  # fmt: skip
    try:
        doc = json.loads(src.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise SystemExit(f"error: {src}: not a readable JSON file ({e})") from None
    prov = doc.get("provenance") if isinstance(doc, dict) else None
    if not isinstance(prov, dict) or not isinstance(prov.get("command"), str):
        raise SystemExit(f"error: {src} has no provenance with a command (not a wpjax result)")
    try:
        dest_figures = (dest.resolve().parent / "figures").relative_to(root.resolve())
    except ValueError:
        raise SystemExit(f"error: {dest} is outside the repository") from None
    names = rewrite_figures(doc, dest_figures.as_posix(), figure_suffix)
    if names:
        if figures is None:
            raise SystemExit(f"error: {src} refers to figures {names}: give --figures, the "
                             f"folder they came back in")  # fmt: skip
        missing = [n for n in names if not (figures / n).is_file()]
        if missing:
            raise SystemExit(f"error: --figures {figures} lacks {missing}")
    md_src = src.with_suffix(".md")
    try:
        md = md_src.read_text() if md_src.is_file() else None
    except (OSError, UnicodeDecodeError) as e:
        raise SystemExit(f"error: {md_src}: not a readable markdown file ({e})") from None
    if command is None and isinstance(prov.get("call"), str):
        command = prov["call"]
    if command and not prov["command"].startswith(command):
        prov["command"] = f"{command}, which ran: {prov['command']}"
    prov.update({k: v for k, v in kept_notes(dest).items() if k not in prov})
    prov.update(notes)
    (root / dest_figures).mkdir(parents=True, exist_ok=True)
    for n in names:
        shutil.copyfile(figures / n, root / dest_figures / renamed(n, figure_suffix))
    dest.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(dest) as tmp, open(tmp, "w") as f:
        json.dump(doc, f, indent=2, allow_nan=False)
        f.write("\n")
    if md is not None:
        with atomic_path(dest.with_suffix(".md")) as tmp:
            tmp.write_text(md)
    return names


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("src", type=Path, help="the JSON as it came back")
    p.add_argument("dest", type=Path, help="where the repository keeps it (eval/results/...)")
    p.add_argument("--command", default=None,
                   help="the GPU call that ran it (default: the call its provenance recorded)")
    p.add_argument("--figures", type=Path, default=None,
                   help="the folder its figures came back in")
    p.add_argument("--figure-suffix", default="", metavar="S",
                   help="name each figure NAME<S>.png in the destination (default: as it came)")
    p.add_argument("--note", action="append", default=[], metavar="KEY=TEXT",
                   help="a provenance note to set (status_note, paths_note, ...)")
    args = p.parse_args(argv)
    notes = {}
    for n in args.note:
        key, sep, text = n.partition("=")
        if not sep or not re.fullmatch(r"[a-z_]+", key):
            p.error(f"--note {n!r}: give KEY=TEXT with a lower-case key")
        notes[key] = text
    if args.src.resolve() == args.dest.resolve():
        p.error("src and dest are the same file")
    root = Path(__file__).resolve().parents[1]
    names = adopt(args.src, args.dest, args.command, args.figures, notes, root,
                  args.figure_suffix)
    print(f"wrote {args.dest}" + (f" and {len(names)} figure(s)" if names else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
