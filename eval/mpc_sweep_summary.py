r"""One file for a sweep of CEM-MPC update timings: the variants side by side, each with its source.

    tar xzf RETURNED/mpcsweep.tgz -C runs/sweep          # scripts/gpu_jobs.sh step mpcsweep
    # (which writes this summary there too, as runs/mpcsweep/mpc_sweep.json)
    python eval/mpc_sweep_summary.py runs/sweep/mpcsweep/bench_mpc_*.json \
        --out eval/results/bench_mpc_sweep_h100.json

Each input is a JSON that ``eval/bench_planning.py --only mpc`` wrote: one variant named by
the file (``bench_mpc_<variant>.json``, as ``scripts/gpu_jobs.sh mpcsweep`` names the variants
with XLA flags of their own), or, from ``--mpc-variants``, several whose rows name them. A row
per variant gives the variant, what it changes (:data:`CHANGES`), how many denoiser calls run
one after another in an update (iterations × window × Euler steps: the update's time is close
to proportional to it), the benchmark's own timing row (one problem) and the XLA flags it ran
with. Rows follow :data:`CHANGES`' order, so the baseline comes first; ``vs_base`` is each
variant's time over the ``base`` row's, where there is one.

A timing compares only with timings of the same machine kind, so every input must name the
same ``device`` and ``git_commit`` (else this stops and names the odd file); a sweep that ran
in several calls on one warm machine is one sweep. Provenance: this run's (which only reads
files); the machine and commit the timings come from are ``measured_on``, and each input's
provenance (its command, call and date) is under ``sources``. In each recorded command the
machine's absolute output folder is written ``$OUT``, so that no machine's path lands in the
repository.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from wpjax.results import write_results  # noqa: E402

# the variants of scripts/gpu_jobs.sh mpcsweep, in its order, and what each changes
CHANGES = {
    "base": "XLA defaults (the target's setting: 10 CEM iterations, 4-step window, 3 Euler steps)",
    "cmdbuf_while": "CUDA-graph command buffers extended to conditionals and while loops",
    "cmdbuf_off": "command buffers off",
    "iters3": "3 CEM iterations (the table's tracking setting) instead of 10",
    "euler1": "1 Euler step of the world model instead of 3",
    "window2": "2-step MPC window instead of 4",
    "fastvar": "one-pass group-norm statistics (DenoiserConfig.fast_variance), same parameters",
    "euler1_fastvar": "1 Euler step and one-pass group-norm statistics",
    "euler1_window2": "1 Euler step and a 2-step window",
    "euler1_window2_fastvar": "1 Euler step, a 2-step window and one-pass group-norm statistics",
    "lean_euler1": "1 Euler step in a leaner network of random weights (1 res block a level)",
    "lean3_euler1": "1 Euler step in a leaner network of random weights (3 levels, 1 res block)",
    "lean3_euler1_fastvar": "the same with one-pass group-norm statistics",
    "lean3": "3 Euler steps in the leaner network of 3 levels and 1 res block",
}
NAME = re.compile(r"^bench_mpc_(.+)\.json$")
# an absolute --out path of the machine (the device tool's output folder), written $OUT
ABS_OUT = re.compile(r"(--out )/\S*/(bench_mpc_[^ /]+\.json)")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("inputs", nargs="+", type=Path, metavar="bench_mpc_VARIANT.json")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--note", default=None,
                   help="recorded as the file's note: e.g. how variants that ran outside "
                        "scripts/gpu_jobs.sh were run")
    return p.parse_args(argv)


def load(path: Path) -> list[tuple[str, dict, dict]]:
    """``(variant, one-problem mpc row, JSON)`` for each variant ``path`` holds: the rows of
    an ``eval/bench_planning.py --mpc-variants`` run name their variants, any other file is
    one variant named by the file (``bench_mpc_<variant>.json``).

    Raises:
        SystemExit: naming the file, if it cannot be read, holds no one-problem ``mpc`` row,
            names an unknown variant, or is a one-variant file with another name.
    """
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise SystemExit(f"{path}: cannot read it as JSON ({e})") from e
    rows = [r for r in doc.get("rows", []) if r.get("what") == "mpc" and r.get("batch") == 1]
    if "provenance" not in doc or not rows:
        raise SystemExit(f"{path}: no provenance or no one-problem mpc row; is it an "
                         f"eval/bench_planning.py --only mpc result?")
    if all("variant" in r for r in rows):
        named = [(r["variant"], r) for r in rows]
    else:
        m = NAME.match(path.name)
        if m is None or len(rows) != 1:
            raise SystemExit(f"{path}: expected bench_mpc_<variant>.json with one one-problem "
                             f"mpc row, or rows that name their variants")
        named = [(m.group(1), rows[0])]
    for v, _ in named:
        if v not in CHANGES:
            raise SystemExit(f"{path}: unknown variant {v!r}; known: {', '.join(CHANGES)}")
    return [(v, r, doc) for v, r in named]


def summarise(entries: dict[str, tuple[dict, dict]]) -> list[dict]:
    """The sweep's rows from ``variant -> (row, its JSON)``, in :data:`CHANGES`' order."""
    rows = []
    for v in (v for v in CHANGES if v in entries):
        r, doc = entries[v]
        steps = int(r.get("wm_num_steps", 3))
        rows.append(dict(variant=v, change=CHANGES[v], ms_per_update=r["ms_per_update"],
                         sequential_denoiser_calls=r["iterations"] * r["window"] * steps,
                         compile_s=r["compile_s"], samples=r["samples"],
                         iterations=r["iterations"], window=r["window"], wm_num_steps=steps,
                         fast_variance=bool(r.get("fast_variance", False)),
                         xla_flags=doc.get("xla_flags", ""), target_ms=r["target_ms"],
                         meets_target=r["meets_target"]))  # fmt: skip
    base = next((r["ms_per_update"] for r in rows if r["variant"] == "base"), None)
    for r in rows:
        r["vs_base"] = None if base is None else r["ms_per_update"] / base
    return rows


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    entries: dict[str, tuple[dict, dict]] = {}
    paths: dict[str, Path] = {}
    for path in args.inputs:
        for v, row, doc in load(path):
            if v in entries:
                raise SystemExit(f"{path}: variant {v} given twice (also in {paths[v]})")
            entries[v], paths[v] = (row, doc), path
    first = next(iter(entries))
    for key in ("device", "git_commit"):
        want = entries[first][1]["provenance"].get(key)
        for v, (_, doc) in entries.items():
            if doc["provenance"].get(key) != want:
                raise SystemExit(f"{paths[v]}: {key} {doc['provenance'].get(key)!r}, but "
                                 f"{paths[first]} has {want!r}; a sweep compares timings "
                                 f"of one machine kind and one commit")
    sources = []
    for v in (v for v in CHANGES if v in entries):
        p = dict(entries[v][1]["provenance"])
        p["command"] = ABS_OUT.sub(r"\1$OUT/\2", p.get("command", ""))
        sources.append(dict(variant=v, **p))
    first_p = entries[first][1]["provenance"]
    measured_on = dict(device=first_p["device"], git_commit=first_p["git_commit"])
    extra = dict(measured_on=measured_on, sources=sources)
    if args.note:
        extra["note"] = args.note
    write_results(args.out, summarise(entries), extra=extra)
    return 0


if __name__ == "__main__":
    sys.exit(main())
