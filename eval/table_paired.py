r"""Paired comparisons of the push-T table's methods, start by start.

    python eval/table_paired.py                          # every pair in the committed table
    python eval/table_paired.py --protocol world_model   # -> ..._paired_world_model.json
    python eval/table_paired.py --methods mcts_progress mcts_progress_turns \
        --protocol closed_loop --out runs/paired.json

The table (``eval/push_t_table.py``) runs every method on the same fixed starts, so two
methods can be compared on the starts both have finished, which removes the variation between
starts from the comparison. For each pair of ``--methods`` (default: every method of the
table's ``per_start`` records) and each success threshold, with ``--protocol`` (default
``closed_loop``):

- ``starts``: the starts both methods have (a partial row contributes only its finished ones);
- ``success_a`` / ``success_b``: the two success rates on those starts (not the table's rates
  where a row is partial);
- ``only_a`` / ``only_b``: starts where one method did better than the other (with one run per
  start: succeeded while the other failed; with several runs per start, as the BC baselines
  have: had the higher share of successful runs), ``ties`` the rest;
- ``sign_test_p``: the exact two-sided sign test of ``only_a`` against ``only_b`` (the chance,
  were neither method better, of a split at least this uneven);
- ``final_yaw_err_median_a/_b`` (rad), ``final_err_cm_median_a/_b`` and
  ``reached_5cm_a/_b`` (share of starts whose T came within 5 cm of the goal position at some
  time, whatever its yaw): what separates the methods when success does.

The JSON holds these rows with the source table's provenance under ``source``; the table is
printed. Reads only the table's JSON: runs anywhere in seconds.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from wpjax.results import write_results  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
THRESHOLDS_CM = ("2.5", "5", "7.5", "10")


def sign_test_p(wins: int, losses: int) -> float:
    """Exact two-sided sign test: the probability under a fair coin of a split of the
    ``wins + losses`` discordant pairs at least as uneven as the one seen (1 when none)."""
    n = wins + losses
    if n == 0:
        return 1.0
    k = min(wins, losses)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2.0**n
    return min(1.0, 2.0 * tail)


def per_start(doc: dict, method: str, protocol: str) -> dict[int, list[dict]]:
    """The per-start records of one method and protocol, grouped by start (several runs of a
    start stay together)."""
    out: dict[int, list[dict]] = defaultdict(list)
    for r in doc["per_start"]:
        if r.get("source", r.get("method")) == method and r.get("protocol") == protocol:
            out[int(r["start"])].append(r)
    return dict(out)


def _mean(records: list[dict], key: str) -> float:
    return float(np.mean([float(r[key]) for r in records]))


def compare(doc: dict, a: str, b: str, protocol: str) -> list[dict]:
    """The rows of one pair (one per threshold); see the module docstring."""
    ra, rb = per_start(doc, a, protocol), per_start(doc, b, protocol)
    common = sorted(set(ra) & set(rb))
    if not common:
        raise ValueError(f"{a} and {b} have no start in common under protocol {protocol!r}")
    rows = []
    for t in THRESHOLDS_CM:
        key = f"success_{t}cm"
        sa = np.array([_mean(ra[s], key) for s in common])
        sb = np.array([_mean(rb[s], key) for s in common])
        wins, losses = int(np.sum(sa > sb)), int(np.sum(sa < sb))
        row = dict(method_a=a, method_b=b, protocol=protocol, threshold_cm=float(t),
                   starts=len(common), success_a=float(sa.mean()), success_b=float(sb.mean()),
                   only_a=wins, only_b=losses, ties=len(common) - wins - losses,
                   sign_test_p=sign_test_p(wins, losses))
        for side, recs in (("a", ra), ("b", rb)):
            row[f"final_yaw_err_median_{side}"] = float(np.median(
                [_mean(recs[s], "final_yaw_err_rad") for s in common]))
            row[f"final_err_cm_median_{side}"] = float(np.median(
                [_mean(recs[s], "final_err_cm") for s in common]))
            row[f"reached_5cm_{side}"] = float(np.mean(
                [np.mean([float(r["min_err_cm"]) < 5.0 for r in recs[s]]) for s in common]))
        rows.append(row)
    return rows


def load_table(path: Path) -> dict:
    if not path.is_file():
        raise SystemExit(f"error: no table at {path} (write one with eval/push_t_table.py)")
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise SystemExit(f"error: {path} is not valid JSON ({e})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("per_start"), list):
        raise SystemExit(f"error: {path} has no per_start list (not a push-T table document)")
    return doc


def chosen_methods(p: argparse.ArgumentParser, doc: dict, methods: list[str] | None,
                   protocol: str) -> list[str]:
    """``methods`` (default: every method of the table's ``per_start`` records, in order),
    after checking that they and ``protocol`` are in the table (else ``p.error``)."""
    have = list(dict.fromkeys(r.get("source", r.get("method")) for r in doc["per_start"]))
    protocols = sorted({r.get("protocol") for r in doc["per_start"]})
    if protocol not in protocols:
        p.error(f"--protocol {protocol!r} is not in the table (it has {protocols})")
    unknown = [m for m in methods or () if m not in have]
    if unknown:
        p.error(f"--methods {unknown} not in the table (it has {have})")
    return list(methods or have)


def source_record(path: Path, doc: dict) -> dict:
    """The ``source`` entry of a result read from the table ``doc`` at ``path``: its path
    (relative to the checkout when inside it) and provenance."""
    try:
        table = str(path.resolve().relative_to(ROOT))
    except ValueError:
        table = path.name
    return {"table": table, "provenance": doc.get("provenance")}


def default_out(stem: str, protocol: str) -> Path:
    """Where a result read from the table goes without ``--out``: ``eval/results/<stem>.json``
    for the closed loop, ``<stem>_<protocol>.json`` for another protocol, so that running one
    protocol after the other does not overwrite the first."""
    suffix = "" if protocol == "closed_loop" else f"_{protocol}"
    return ROOT / "eval" / "results" / f"{stem}{suffix}.json"


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--table", type=Path, default=ROOT / "eval/results/push_t_table.json")
    p.add_argument("--methods", nargs="+", default=None,
                   help="the methods to compare pairwise (default: all in the table)")
    p.add_argument("--protocol", default="closed_loop",
                   help="world_model, open_loop or closed_loop (default closed_loop)")
    p.add_argument("--out", type=Path, default=None,
                   help="default eval/results/push_t_table_paired.json for closed_loop, "
                        "push_t_table_paired_<protocol>.json for another protocol")
    args = p.parse_args(argv)
    out = args.out or default_out("push_t_table_paired", args.protocol)

    doc = load_table(args.table)
    methods = chosen_methods(p, doc, args.methods, args.protocol)
    if len(methods) < 2:
        p.error("--methods needs two or more methods")
    rows = []
    for a, b in itertools.combinations(methods, 2):
        try:
            rows += compare(doc, a, b, args.protocol)
        except ValueError as e:
            print(f"skipped: {e}", file=sys.stderr)
    if not rows:
        raise SystemExit("error: no pair of methods shares a start")
    write_results(out, rows, extra={"source": source_record(args.table, doc)})


if __name__ == "__main__":
    main()
