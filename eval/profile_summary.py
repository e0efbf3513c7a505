r"""Where the device time of profiled benchmark runs went, per denoiser call and by kernel kind.

    tar xzf RETURNED/profile.tgz -C runs/prof        # scripts/gpu_jobs.sh step profile
    python eval/profile_summary.py runs/prof/profile/bench_mpc_profile.json \
        runs/prof/profile/bench_wm_profile.json --traces runs/prof \
        --out eval/results/profile_gpu.json

The inputs are the JSONs that ``eval/bench_planning.py --profile`` and
``eval/bench_world_model.py --profile`` write: each lists its ``profiles``, with the Perfetto
trace that ``jax.profiler`` wrote on the machine that ran it. The traces (tens of MB) stay out
of the repository. Benchmarks run since :func:`wpjax.bench.kernel_summary` counts kernel kinds
hold them in their JSON; for older ones this script reads the traces again from ``--traces``
(the folder the returned archive was unpacked into: a trace is found by the end of its
recorded path, which names the profile's own time-stamped folder). It writes what a reader
needs to see where the time goes:
for each profile, the device events per sequential denoiser call and their time, busy time
against the span, and the kinds of kernels (:func:`wpjax.bench.kernel_kind`: convolutions,
matrix products, XLA's reduce and elementwise fusions, concatenations, converts, copies) per
call, with the benchmark's own timing row beside it. Provenance: this run's, with each source
file's (the machine, commit and command that made the trace) under ``sources``.
"""

from __future__ import annotations

import argparse
import gzip
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from wpjax.bench import kernel_summary  # noqa: E402
from wpjax.results import format_table, write_results  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def find_trace(recorded: str, root: Path) -> Path:
    """The file under ``root`` whose path ends with the most components of ``recorded``
    (at least the trace's file name and the two folders above it, the profile's time stamp
    and ``profile``, so that two runs' traces are not confused).

    Raises:
        FileNotFoundError: naming ``recorded`` and ``root`` when no such file exists.
    """
    want = Path(recorded).parts
    best, best_n = None, 0
    for f in root.rglob(want[-1]):
        got = f.parts
        n = 0
        while n < min(len(got), len(want)) and got[-1 - n] == want[-1 - n]:
            n += 1
        if n > best_n:
            best, best_n = f, n
    if best is None or best_n < min(3, len(want)):
        raise FileNotFoundError(f"no trace under {root} ends like {recorded!r} (unpack the "
                                f"returned profile archive there, or pass --traces)")
    return best


def calls_of(prof: dict) -> float:
    """Sequential denoiser calls the profiled run made: ``denoiser_calls`` (bench_planning)
    or ``kernels / kernels_per_call`` (bench_world_model)."""
    if prof.get("denoiser_calls"):
        return float(prof["denoiser_calls"])
    if prof.get("kernels_per_call"):
        return prof["kernels"] / prof["kernels_per_call"]
    raise ValueError(f"profile {prof.get('what')!r} records neither denoiser_calls nor "
                     f"kernels_per_call")


def timing_row(doc: dict, prof: dict) -> dict | None:
    """The benchmark row the profile belongs to (same ``what``, ``batch`` and, where
    recorded, ``dtype``)."""
    for r in doc.get("rows", []):
        if r.get("what") == prof.get("what") and r.get("batch") == prof.get("batch") and (
                "dtype" not in prof or r.get("dtype") == prof["dtype"]):  # fmt: skip
            return {k: v for k, v in r.items() if not isinstance(v, (dict, list))}
    return None


def summarise(path: Path, traces: Path | None, top: int) -> tuple[list[dict], dict]:
    """The rows for one benchmark JSON, and its source entry."""
    doc = json.loads(path.read_text())
    profs = doc.get("profiles") or []
    if not profs:
        raise ValueError(f"{path}: no 'profiles' (run the benchmark with --profile)")
    rows = []
    for prof in profs:
        if traces is None:  # the summary the benchmark wrote (with kinds since they exist)
            if "kinds" not in prof:
                raise ValueError(f"profile {prof.get('what')!r} predates kernel kinds: pass "
                                 f"--traces with its unpacked Perfetto trace")
            s = {k: prof[k] for k in ("kernels", "kernel_us", "busy_frac", "span_us", "kinds")}
            s["top"] = prof.get("top", [])[:top]
        else:
            trace = find_trace(prof["trace"], traces)
            with gzip.open(trace, "rt") as f:
                s = kernel_summary(json.load(f), top)
            if s["kernels"] != prof["kernels"]:
                raise ValueError(f"{trace}: {s['kernels']} device events, but {path} "
                                 f"recorded {prof['kernels']} for it; a different trace?")
        n = calls_of(prof)
        rows.append(dict(
            what=prof["what"], batch=prof["batch"], dtype=prof.get("dtype"), source=path.name,
            denoiser_calls=round(n, 3), kernels_per_call=s["kernels"] / n,
            device_us_per_call=s["kernel_us"] / n, busy_frac=s["busy_frac"],
            span_us=s["span_us"], device_us=s["kernel_us"],
            kinds=[dict(kind=k["kind"], per_call=k["count"] / n, us_per_call=k["total_us"] / n,
                        mean_us=k["mean_us"], frac=k["frac"]) for k in s["kinds"]],
            top=s["top"], timing=timing_row(doc, prof), trace=prof["trace"],
        ))  # fmt: skip
    return rows, {"file": path.name, "provenance": doc.get("provenance")}


def kinds_table(rows: list[dict]) -> str:
    """Markdown: one line per profile and kernel kind."""
    lines = [dict(profile=f"{r['what']} batch {r['batch']}", kind=k["kind"],
                  kernels_per_call=round(k["per_call"], 1), us_per_call=round(k["us_per_call"], 1),
                  share=f"{100 * k['frac']:.1f}%") for r in rows for k in r["kinds"]]  # fmt: skip
    return format_table(lines, ["profile", "kind", "kernels_per_call", "us_per_call", "share"])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("bench", type=Path, nargs="+", help="benchmark JSONs with 'profiles'")
    p.add_argument("--traces", type=Path, default=None,
                   help="folder holding the Perfetto traces (the unpacked profile archive); "
                        "without it, the kernel kinds the benchmark JSONs hold")
    p.add_argument("--top", type=int, default=10, help="kernels kept by name per profile")
    p.add_argument("--call", default=None,
                   help="the GPU call that made the benchmark JSONs (e.g. the scripts/gpu_jobs.sh "
                        "command), recorded with each source")
    p.add_argument("--out", type=Path, default=ROOT / "eval" / "results" / "profile_gpu.json")
    args = p.parse_args(argv)
    if args.traces is not None and not args.traces.is_dir():
        p.error(f"--traces {args.traces}: not a folder")
    rows, sources = [], []
    for path in args.bench:
        if not path.is_file():
            p.error(f"{path}: no such file")
        try:
            r, src = summarise(path, args.traces, args.top)
        except (ValueError, FileNotFoundError, KeyError, json.JSONDecodeError) as e:
            raise SystemExit(f"{path}: {e}") from e
        rows += r
        sources.append(src if args.call is None else {**src, "call": args.call})
    for r in rows:
        print(f"{r['what']} batch {r['batch']}: {r['kernels_per_call']:.0f} kernels and "
              f"{r['device_us_per_call']:.0f} us of device time a denoiser call, busy "
              f"{100 * (r['busy_frac'] or 0):.0f}% of the span")
    print(kinds_table(rows))
    notes = ["kinds: wpjax.bench.kernel_kind of each device event's name; per_call and "
             "us_per_call divide by the run's sequential denoiser calls",
             "busy_frac and span_us are under the profiler, which slows the host side: the "
             "timing row (unprofiled) gives the wall time"]
    write_results(args.out, rows, echo=False, extra=dict(sources=sources, notes=notes))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
