r"""Behaviour-cloning baselines on push-T: closed loop on the true simulator, 100 starts × 5 runs.

    python eval/baselines_push_t.py --policy diffusion_policy=runs/dp_push_t \
        [--policy act=runs/act_push_t]                       # the committed table (GPU)
    python eval/baselines_push_t.py --tiny --policy diffusion_policy=runs/dp_tiny \
        --out runs/baselines_tiny.json                         # a CPU check

Each ``--policy <method>=<run dir>`` is loaded through the registry of
:mod:`wpjax.baselines.rollout` (``diffusion_policy``, ``act``, and ``zero``, a do-nothing floor
that needs no path) and run by :func:`~wpjax.baselines.rollout.evaluate_policy`: ``--starts``
(100) fixed random starts from ``--seed`` (100; the demonstrations use other starts), each
``--runs`` (5) times with policy keys from ``--policy-seed`` (run ``r``: ``fold_in(PRNGKey(
policy_seed), r)`` split per start), episodes of ``--steps`` (300 = 54 s) control steps, every
episode of a method in one jitted, ``vmap``-ped call (or slices of ``--batch``). A policy
executes its action horizon, then is queried again on its last frames.

Metrics (:mod:`wpjax.sim.metrics`): success at 2.5, 5, 7.5 and 10 cm — at some step the T's
position error below the threshold and its yaw error below 0.3 rad — and coverage ≥ 95% of the
goal T's area at some step; per run the fraction of starts, then mean and std over the runs.

Output (``--out``, default ``eval/results/baselines_push_t.json``, via ``write_results``):
``rows`` has one row per method × criterion (``success_mean``, ``success_std``, min, max over
runs); ``per_start`` per method and start the success fraction over runs at each threshold and
the mean best coverage; ``policies`` what was loaded; ``config`` the protocol. ``--merge`` keeps
the rows of methods not evaluated now from an existing file (their provenance goes under
``merged``). ``--gif N`` writes ``figures/<stem>_<method>.gif`` beside the JSON: the first N
starts of run 0. A markdown summary table (methods × thresholds, mean ± std) is printed.

Expected cost on one H100 (an estimate): the 500 Diffusion-Policy episodes as one batch are
300 sequential sim + render steps (~25 ms each at that batch) and 38 policy queries (encoder +
11 U-Net calls on 500 states, ~15 ms each): about 10 s of running after a compile of 1–2
minutes, plus the coverage metric (150k poses on a 1 mm grid, ~10 s).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import wpjax  # noqa: E402,F401  (XLA flags before JAX starts)
from wpjax.baselines import rollout as ro  # noqa: E402
from wpjax.checkpoint import CheckpointError  # noqa: E402
from wpjax.config import ConfigError  # noqa: E402
from wpjax.results import merge_methods, write_results  # noqa: E402
from wpjax.sim import make_scene  # noqa: E402
from wpjax.sim.metrics import THRESHOLDS_M  # noqa: E402

DEFAULT_OUT = Path(__file__).parent / "results" / "baselines_push_t.json"
TINY = dict(starts=2, runs=2, steps=16)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python eval/baselines_push_t.py",
                                description=__doc__.split("\n\n")[0])  # fmt: skip
    p.add_argument("--policy", action="append", required=True, metavar="METHOD[=PATH]",
                   help=f"a method and its run directory; methods: {sorted(ro.LOADERS)}")
    p.add_argument("--tiny", action="store_true", help=f"CPU-check sizes {TINY}")
    p.add_argument("--starts", type=int, default=None, help="fixed starts (default 100)")
    p.add_argument("--runs", type=int, default=None, help="runs per start (default 5)")
    p.add_argument("--steps", type=int, default=None, help="steps per episode (default 300)")
    p.add_argument("--seed", type=int, default=ro.EVAL_START_SEED, help="start seed")
    p.add_argument("--policy-seed", type=int, default=0, help="seed of the policy keys")
    p.add_argument("--batch", type=int, default=None, help="episodes per call (default all)")
    p.add_argument("--gif", type=int, default=0, help="GIF of the first N starts per method")
    p.add_argument("--merge", action="store_true", help="keep other methods' rows of --out")
    p.add_argument("--out", default=str(DEFAULT_OUT))
    args = p.parse_args(argv)
    defaults = TINY if args.tiny else dict(starts=ro.NUM_STARTS, runs=ro.NUM_RUNS,
                                           steps=ro.EPISODE_STEPS)  # fmt: skip
    for k, v in defaults.items():
        if getattr(args, k) is None:
            setattr(args, k, v)
        if getattr(args, k) < 1:
            p.error(f"--{k} must be >= 1, got {getattr(args, k)}")
    if args.batch is not None and args.batch < 1:
        p.error(f"--batch must be >= 1, got {args.batch}")
    if args.gif < 0 or args.gif > args.starts:
        p.error(f"--gif must lie in [0, --starts={args.starts}], got {args.gif}")
    specs = []
    for spec in args.policy:
        method, _, path = spec.partition("=")
        if method not in ro.LOADERS:
            p.error(f"--policy {spec}: unknown method {method!r}; known: {sorted(ro.LOADERS)}")
        if path and not Path(path).exists():
            p.error(f"--policy {spec}: {path} does not exist")
        if method in (m for m, _ in specs):
            p.error(f"--policy {method} given twice")
        specs.append((method, path or None))
    args.specs = specs
    return args


def write_gif(path: Path, frames: np.ndarray, dt: float) -> None:
    """An animated GIF of episodes ``frames [N, T, H, W, C]`` side by side."""
    from wpjax.data.view import _atomic_save, animation

    clip = animation(list(frames), steps=frames.shape[1])
    _atomic_save(clip, path, duration=int(round(1000 * dt)), loop=0)
    print(f"wrote {path}")


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    out = Path(args.out)
    try:
        policies = [ro.load_policy(m, path) for m, path in args.specs]
    except (ValueError, CheckpointError, ConfigError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    rows, per_start, loaded = [], [], []
    for pol in policies:
        scene = make_scene("push_t", resolution=pol.resolution or 64)
        print(f"{pol.name}: {args.starts} starts (seed {args.seed}) x {args.runs} runs x "
              f"{args.steps} steps, history {pol.history}, action horizon {pol.exec_steps}, "
              f"{scene.config.resolution} px, {jax.devices()[0].platform}", flush=True)  # fmt: skip
        starts = ro.eval_starts(scene, args.starts, args.seed)
        t0 = time.perf_counter()
        metrics, _ = ro.evaluate_policy(scene, pol, args.starts, args.runs, args.steps, args.seed,
                                        args.policy_seed, args.batch, starts)
        wall = time.perf_counter() - t0
        n_eps = args.starts * args.runs
        print(f"  {n_eps} episodes in {wall:.1f} s (compile included)", flush=True)
        rows += ro.summary_rows(pol.name, metrics, episode_steps=args.steps, seed=args.seed,
                                policy_seed=args.policy_seed, wall_s=wall)  # fmt: skip
        for i in range(args.starts):
            rec = {"method": pol.name, "start": i}
            for j, th in enumerate(THRESHOLDS_M):
                rec[f"success_{th * 100:g}cm_frac"] = float(metrics["success"][:, i, j].mean())
            rec["coverage95_frac"] = float(metrics["coverage95"][:, i].mean())
            rec["best_coverage_mean"] = float(metrics["best_coverage"][:, i].mean())
            rec["min_err_cm_mean"] = float(metrics["min_err_cm"][:, i].mean())
            per_start.append(rec)
        loaded.append({"method": pol.name, "history": pol.history, "exec_steps": pol.exec_steps,
                       "resolution": pol.resolution, **pol.info})  # fmt: skip
        if args.gif:
            keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(args.policy_seed), 0),
                                    args.starts)[: args.gif]  # fmt: skip
            sub = jax.tree.map(lambda x: x[: args.gif], starts)
            rec = ro.run_policy(scene, pol, sub, keys, args.steps, record_frames=True)
            write_gif(out.parent / "figures" / f"{out.stem}_{pol.name}.gif", rec.frames,
                      scene.dt)  # fmt: skip
    extra = {"per_start": per_start, "policies": loaded,
             "config": {"starts": args.starts, "runs": args.runs, "episode_steps": args.steps,
                        "seed": args.seed, "policy_seed": args.policy_seed,
                        "tiny": args.tiny}}  # fmt: skip
    if args.merge and out.is_file():
        rows, extra = merge_methods(json.loads(out.read_text()), rows, extra,
                                    ("per_start", "policies"))
    write_results(out, rows, extra=extra)
    print()
    print(ro.summary_table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
