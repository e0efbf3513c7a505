"""Play-data statistics for every scene: contact, position coverage and yaw coverage.

Generates (or reuses) a play dataset per scene with the documented command's code path
(``wpjax.data.generate``), then measures it. Issue targets (push-T, 4 h, seed 0): contact in
>=30% of steps, >=80% of a 10x10 grid of board cells visited by the T, every one of 12 yaw
bins holding >=3% of the frames.

    python eval/play_data.py --hours 4 --seed 0 --data-dir data --out eval/results/play_data.json
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import wpjax  # noqa: F401  (sets XLA flags before JAX starts)
from wpjax.data import load_dataset
from wpjax.data.generate import generate_play
from wpjax.data.stats import play_statistics
from wpjax.results import write_results
from wpjax.sim import make_scene

TARGETS = {"contact_any_frac": 0.30, "grid_cells_visited_frac": 0.80, "yaw_bin_min_frac": 0.03}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenes", default="push_t,push_cubes,push_chain")
    p.add_argument("--hours", type=float, default=4.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--envs", type=int, default=64)
    p.add_argument("--resolution", type=int, default=64)
    p.add_argument("--data-dir", default="data")
    p.add_argument("--reuse", action="store_true", help="measure existing datasets if present")
    p.add_argument("--out", default="eval/results/play_data.json")
    args = p.parse_args(argv)
    rows = []
    for name in args.scenes.split(","):
        path = Path(args.data_dir) / f"{name}_play_{args.hours:g}h_seed{args.seed}"
        t = time.time()
        if not (args.reuse and path.exists()):
            generate_play(name, path, args.hours, args.seed, args.envs, overwrite=True,
                          scene_overrides={"resolution": args.resolution})
        gen_s = time.time() - t
        ds = load_dataset(path, verify=False)
        sc = make_scene(name)
        for r in play_statistics(name, ds["poses"], ds["contact"], ds["actions"],
                                 sc.config.board_half):
            r.update(hours=args.hours, seed=args.seed, envs=args.envs,
                     generate_wall_s=round(gen_s, 2))
            if name == "push_t":
                r["meets_targets"] = all(
                    r[k] >= v for k, v in TARGETS.items())
            rows.append(r)
    write_results(args.out, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
