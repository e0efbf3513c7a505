r"""Where the push-T table's methods fail: success by how far the start is from the goal.

    python eval/table_breakdown.py                 # every method of the committed table
    python eval/table_breakdown.py --protocol world_model --out runs/breakdown_wm.json

The table (``eval/push_t_table.py``) records its starts' simulator states (``starts.qpos``),
so each start's distance from the goal can be measured without the dataset: the T's position
error (cm) and yaw error (rad) against ``scene.goal``, on the simulator's ground truth. For
each method of ``--methods`` (default: all in the table's ``per_start`` records), under
``--protocol`` (default ``closed_loop``), the starts it has finished are put in bins of the
start's yaw error (``--yaw-edges``, default 0 1 2 rad and up) and, separately, of its position
error (``--pos-edges``, default 0 10 15 cm and up); with ``--common``, only the starts that
every chosen method has finished (listed as ``common_starts``), for rows still partial. Each
row is one bin:

- ``by`` (``start_yaw_err_rad`` or ``start_pos_err_cm``), ``lo`` and ``hi`` (``null``: no
  upper edge), ``starts`` in the bin;
- ``successes_<t>cm``: starts that succeeded at that threshold (a start with several runs, as
  the BC rows have, counts its share of successful runs), ``success_<t>cm`` their rate;
- ``near_miss_5cm``: starts that failed at 5 cm although the T came within 5 cm of the goal
  position at some time (``min_err_cm``): the position was reached, the yaw never with it.

The JSON holds these rows with the source table's provenance under ``source``; the table is
printed. Reads only the table's JSON (and builds the push-T scene to read poses from states):
runs on a CPU in seconds.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))  # eval/table_paired.py, push_t_table.py

from table_paired import (  # noqa: E402
    THRESHOLDS_CM,
    chosen_methods,
    default_out,
    load_table,
    per_start,
    source_record,
)

import wpjax  # noqa: E402,F401  (XLA flags before JAX starts)
from wpjax.results import write_results  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def start_errors(doc: dict, path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``(pos_err_cm [N], yaw_err_rad [N])`` of the table's recorded starts against the
    push-T goal, from their simulator states (read by the table's own
    :func:`push_t_table.starts_from_record`)."""
    import jax
    from push_t_table import starts_from_record

    from wpjax.sim import make_scene
    from wpjax.sim.metrics import pose_errors

    if not isinstance(doc.get("starts"), dict):
        raise SystemExit(f"error: {path} records no starts; a table written before starts "
                         f"were recorded cannot be broken down")  # fmt: skip
    try:
        starts, _ = starts_from_record(doc["starts"], path)
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    scene = make_scene("push_t", resolution=16)  # poses only: no frame is rendered
    poses = jax.vmap(scene.poses)(jax.tree.map(np.asarray, starts.sim))
    pos, yaw = pose_errors(poses[:, 0], scene.goal[0])
    return 100.0 * np.asarray(pos), np.asarray(yaw)


def bin_rows(records: dict[int, list[dict]], values: np.ndarray, edges: list[float],
             by: str) -> list[dict]:
    """One row per bin ``[edges[i], edges[i+1])`` (the last without an upper edge) of the
    starts in ``records`` by ``values[start]``."""
    rows = []
    for i, lo in enumerate(edges):
        hi = edges[i + 1] if i + 1 < len(edges) else None
        starts = [s for s in sorted(records)
                  if values[s] >= lo and (hi is None or values[s] < hi)]  # fmt: skip
        row = dict(by=by, lo=float(lo), hi=None if hi is None else float(hi),
                   starts=len(starts))  # fmt: skip
        for t in THRESHOLDS_CM:
            won = sum(float(np.mean([r[f"success_{t}cm"] for r in records[s]])) for s in starts)
            row[f"successes_{t}cm"] = won
            row[f"success_{t}cm"] = won / len(starts) if starts else None
        row["near_miss_5cm"] = sum(
            float(np.mean([r["success_5cm"] < 0.5 and r["min_err_cm"] < 5.0
                           for r in records[s]])) for s in starts)  # fmt: skip
        rows.append(row)
    return rows


def _edges(p: argparse.ArgumentParser, name: str, edges: list[float]) -> list[float]:
    if not edges or edges[0] != 0 or any(b <= a for a, b in zip(edges, edges[1:], strict=False)):
        p.error(f"--{name} must start at 0 and increase, got {edges}")
    return edges


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--table", type=Path, default=ROOT / "eval/results/push_t_table.json")
    p.add_argument("--methods", nargs="+", default=None,
                   help="the methods to break down (default: all in the table)")
    p.add_argument("--protocol", default="closed_loop",
                   help="world_model, open_loop or closed_loop (default closed_loop)")
    p.add_argument("--yaw-edges", type=float, nargs="+", default=[0.0, 1.0, 2.0],
                   help="lower edges of the start yaw-error bins, rad (default 0 1 2)")
    p.add_argument("--pos-edges", type=float, nargs="+", default=[0.0, 10.0, 15.0],
                   help="lower edges of the start position-error bins, cm (default 0 10 15)")
    p.add_argument("--common", action="store_true",
                   help="only the starts that every method of --methods has finished, so that "
                   "methods whose rows are partial are compared on the same starts")
    p.add_argument("--out", type=Path, default=None,
                   help="default eval/results/push_t_table_breakdown.json for closed_loop, "
                        "push_t_table_breakdown_<protocol>.json for another protocol")
    args = p.parse_args(argv)
    out = args.out or default_out("push_t_table_breakdown", args.protocol)
    yaw_edges = _edges(p, "yaw-edges", args.yaw_edges)
    pos_edges = _edges(p, "pos-edges", args.pos_edges)

    doc = load_table(args.table)
    methods = chosen_methods(p, doc, args.methods, args.protocol)
    pos_cm, yaw_rad = start_errors(doc, args.table)
    by_method = {m: per_start(doc, m, args.protocol) for m in methods}
    common = None
    if args.common:
        common = sorted(set.intersection(*(set(r) for r in by_method.values())))
        if not common:
            raise SystemExit(f"error: --common: no start is finished by all of {methods}")
        by_method = {m: {s: r[s] for s in common} for m, r in by_method.items()}
    rows = []
    for m, records in by_method.items():
        if not records:
            print(f"skipped: {m} has no {args.protocol} records", file=sys.stderr)
            continue
        if max(records) >= len(pos_cm):
            raise SystemExit(f"error: {args.table}: {m} has start {max(records)}, the table "
                             f"records {len(pos_cm)} starts")  # fmt: skip
        for by, values, edges in (("start_yaw_err_rad", yaw_rad, yaw_edges),
                                  ("start_pos_err_cm", pos_cm, pos_edges)):
            rows += [dict(method=m, protocol=args.protocol, **r)
                     for r in bin_rows(records, values, edges, by)]  # fmt: skip
    if not rows:
        raise SystemExit("error: no method has records under that protocol")
    extra = {"source": source_record(args.table, doc)}
    if common is not None:
        extra["common_starts"] = common
    write_results(out, rows, extra=extra)


if __name__ == "__main__":
    main()
