"""What the agent evaluations of other scenes share (eval/push_cubes.py, eval/push_chain.py):
the model and budget flags, their checks, loading the models and the dataset, the encoder,
``--merge`` and the slices a long evaluation runs in."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from wpjax.agent import tasks
from wpjax.data import DatasetError, load_dataset
from wpjax.parallel import add_devices_flag, mesh_from_args
from wpjax.planning.oracle_settings import add_budget_flags, budgets_from_args


def add_model_flags(p: argparse.ArgumentParser, scene: str) -> None:
    """``--data --starts --save-starts --held-out-fraction --split-seed --world-model --prior
    --encoder --tiny --devices`` and the agent's budget flags."""
    p.add_argument("--data", type=Path, default=None,
                   help=f"{scene} play dataset (the problems are drawn from it)")  # fmt: skip
    p.add_argument("--starts", type=Path, default=None,
                   help="a problem file (--save-starts) instead of --data: the problems' states "
                   "fixed once, as drawn from the play data")  # fmt: skip
    p.add_argument("--save-starts", type=Path, default=None, metavar="FILE",
                   help="draw the problems from --data, write them to FILE (.npz) and exit "
                   "(histories of --world-model's length if given, else 4)")  # fmt: skip
    p.add_argument("--held-out-fraction", type=float, default=0.1,
                   help="the world model's episode split the problems come from (0.1)")
    p.add_argument("--split-seed", type=int, default=0)
    p.add_argument("--world-model", type=Path, default=None)
    p.add_argument("--prior", type=Path, default=None)
    p.add_argument("--encoder", default="pixel", help="encoder params, or 'pixel' (default)")
    p.add_argument("--tiny", action="store_true",
                   help="CPU-check sizes; every plan is executed (an untrained model's plans "
                   "rarely have a positive predicted return)")  # fmt: skip
    p.add_argument("--merge", action="store_true",
                   help="keep the rows of an existing --out that this run does not redo (made "
                   "with the same settings): a long evaluation can run in parts")  # fmt: skip
    add_devices_flag(p)
    add_budget_flags(p, tasks.AGENT_BUDGETS, tasks.TINY_AGENT_BUDGETS)


def check_model_flags(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Paths that must exist; sets ``args.budgets``, ``args.min_plan_return`` and
    ``args.mesh`` (the devices the batch is split over). ``--save-starts`` needs only
    ``--data``; an evaluation needs ``--world-model``, ``--prior`` and one of ``--data`` and
    ``--starts``."""
    if args.save_starts is not None:
        if args.data is None or args.starts is not None or args.save_starts.suffix != ".npz":
            p.error("--save-starts FILE.npz draws the problems from --data (not --starts)")
        names = ("data",) + (("world_model",) if args.world_model is not None else ())
    else:
        if (args.data is None) == (args.starts is None):
            p.error("give one of --data (draw the problems) and --starts (a problem file)")
        names = ("data" if args.data is not None else "starts", "world_model", "prior")
    wait = getattr(args, "wait_for_models", None)  # the models may not exist yet
    if wait is not None and not wait > 0:
        p.error(f"--wait-for-models must be > 0 seconds, got {wait}")
    for name in names:
        value = getattr(args, name)
        if value is None or not (value.exists() or (wait and name in CONFIG_KEYS)):
            p.error(f"--{name.replace('_', '-')}: {value} does not exist" if value is not None
                    else f"--{name.replace('_', '-')} is needed")  # fmt: skip
    if args.encoder != "pixel" and not (Path(args.encoder).exists() or wait):
        p.error(f"--encoder: {args.encoder} does not exist (or give 'pixel')")
    args.budgets = budgets_from_args(args, args.tiny, tasks.AGENT_BUDGETS,
                                     tasks.TINY_AGENT_BUDGETS)  # fmt: skip
    args.min_plan_return = None if args.tiny else 0.0
    args.mesh = mesh_from_args(p, args)


def load_dataset_arg(args: argparse.Namespace, scene: str, verify: bool = False):
    """The dataset of ``--data``, or None without it; a bad dataset, or one whose metadata
    names a scene other than ``scene``, exits with its error (before any problem is drawn
    from it or a file is written)."""
    if args.data is None:
        return None
    try:
        ds = load_dataset(args.data, verify=verify)
    except DatasetError as e:
        raise SystemExit(f"--data: {e}") from e
    recorded = ds.metadata.get("scene")
    if recorded not in (None, scene):
        raise SystemExit(f"--data: {args.data} holds {recorded} play data, this script needs "
                         f"{scene} data")  # fmt: skip
    return ds


def load_models(args: argparse.Namespace, scene: str):
    """``(dataset or None, world_model, wm_params, prior, prior_params)`` (the dataset as
    :func:`load_dataset_arg` checks it for ``scene``)."""
    return (load_dataset_arg(args, scene), *load_trained(args))


def load_trained(args: argparse.Namespace) -> tuple:
    """``(world_model, wm_params, prior, prior_params)`` of ``--world-model`` and ``--prior``."""
    from wpjax import prior as prior_lib
    from wpjax import world_model as wm_lib

    return (*wm_lib.load(args.world_model), *prior_lib.load(args.prior))


def saved_history(args: argparse.Namespace) -> int:
    """The frames of history ``--save-starts`` gives each problem: the ``--world-model``'s
    when one is given, else :data:`wpjax.agent.tasks.START_HISTORY` (the shipped configs')."""
    if args.world_model is None:
        return tasks.START_HISTORY
    from wpjax import world_model as wm_lib

    return wm_lib.load(args.world_model)[0].history


def save_problems(args: argparse.Namespace, starts: tasks.StartSet, ds, what: str,
                  extra: dict | None = None, **meta) -> int:
    """``--save-starts``: write the drawn problems (``starts`` from ``ds``, with ``extra``
    arrays and ``meta``) to the file and say so."""
    from wpjax.checkpoint import portable_path
    from wpjax.results import provenance

    tasks.save_drawn_starts(args.save_starts, ds, starts, args.held_out_fraction,
                            args.split_seed, extra, provenance=provenance(), **meta)  # fmt: skip
    print(f"wrote {portable_path(args.save_starts)}: {len(starts)} {what} of seed "
          f"{starts.seed} from {portable_path(args.data)}")
    return 0


def load_problems(args: argparse.Namespace, scene: str, seed: int, num: int,
                  history: int) -> tuple[tasks.StartSet, dict]:
    """``(starts, meta)`` of ``--starts``, checked against this run's seed, split, scene and
    the world model's ``history`` (:func:`wpjax.agent.tasks.check_start_file`); anything else
    exits with a message naming the file."""
    try:
        starts, meta = tasks.load_starts(args.starts)
        tasks.check_start_file(args.starts, starts, meta, seed=seed, num=num,
                               held_out_fraction=args.held_out_fraction,
                               split_seed=args.split_seed, scene=scene,
                               history=history)  # fmt: skip
    except ValueError as e:
        raise SystemExit(f"--starts: {e}") from e
    return starts, meta


def problems_record(args: argparse.Namespace) -> dict | None:
    """The ``config`` entry of ``--starts`` (its path and content digest), None without."""
    if args.starts is None:
        return None
    from wpjax.checkpoint import portable_path
    from wpjax.results import files_digest

    return dict(path=portable_path(args.starts), digest=files_digest(args.starts, content=True))


def encoder(spec) -> tuple:
    """``(encode, params)`` of ``--encoder``: a ``train/encoder.py`` run, or ``pixel`` (the
    raw-pixel baseline at 16 × 16, no training)."""
    from wpjax.rewards import load_encoder, pixel_encoder

    return pixel_encoder(16) if str(spec) == "pixel" else load_encoder(spec)


def merge_base(args: argparse.Namespace, config: dict, ignore: tuple[str, ...] = ()):
    """The results document already at ``--out`` that this run merges into (``--merge``),
    checked before any work is done; None without ``--merge`` or without that file.

    Raises:
        SystemExit: the file is not a results document, or its ``config`` differs from
            ``config`` (this run's) in a key other than those of ``ignore``.
    """
    if not args.merge or not args.out.is_file():
        return None
    try:
        old = json.loads(args.out.read_text())
        old_config = dict(old["config"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise SystemExit(f"--merge: {args.out} is not a results document of this script "
                         f"({type(e).__name__}: {e})") from e
    new_config = json.loads(json.dumps(config))  # compared as stored
    differ = sorted(k for k in set(old_config) | set(new_config)
                    if k not in ignore and old_config.get(k) != new_config.get(k))
    if differ:
        raise SystemExit(f"--merge: {args.out} was made with other settings ({', '.join(differ)} "
                         f"differ); run without --merge or with another --out")
    return old


def merged_provenance(old: dict) -> list[dict]:
    """The ``merged`` list of a document that continues ``old`` (from :func:`merge_base`):
    ``old``'s own ``merged`` entries and its provenance, so the file says which runs made its
    records."""
    return old.get("merged", []) + [{"provenance": old.get("provenance")}]


def models_record(args: argparse.Namespace) -> dict:
    """The models' files by content (the world model, the prior and a trained encoder), for
    an evaluation's ``config``: ``--merge`` then keeps only results of the same models."""
    from wpjax.results import files_digest

    return {k: files_digest(v, content=True) for k, v in model_paths(args).items()}


def model_paths(args: argparse.Namespace) -> dict[str, Path]:
    """``{name: checkpoint}`` of ``--world-model``, ``--prior`` and a trained ``--encoder``."""
    paths = dict(world_model=Path(args.world_model), prior=Path(args.prior))
    if str(args.encoder) != "pixel":
        paths["encoder"] = Path(args.encoder)
    return paths


# the key each model's checkpoint config.json keeps its config under (its training run's
# config.json keeps it under "model")
CONFIG_KEYS = dict(world_model="model", prior="prior", encoder="model")


def add_wait_flag(p: argparse.ArgumentParser) -> None:
    """``--wait-for-models S`` (:func:`models_ahead`, :func:`wait_for_models`)."""
    p.add_argument("--wait-for-models", type=float, default=None, metavar="S",
                   help="the models are still training: build them from their runs' "
                   "config.json (the folder above each checkpoint), compile the agent, then "
                   "wait for the checkpoints, until S seconds after the script started")


def _wait(paths: dict[str, Path], what: str, deadline: float, poll_s: float) -> float:
    """Waits until every path exists, saying so every minute; the seconds waited. SystemExit
    at ``deadline`` (:func:`now`) names the paths still missing."""
    t0, said = now(), None
    while missing := [f"{k} {v}" for k, v in paths.items() if not v.exists()]:
        if now() >= deadline:
            raise SystemExit(f"--wait-for-models: after {now() - t0:.0f} s, still no "
                             f"{what} for: {', '.join(missing)}")  # fmt: skip
        if said is None or now() - said >= 60:
            print(f"waiting for the {what} of: {', '.join(missing)}", flush=True)
            said = now()
        pause(poll_s)
    return now() - t0


def models_ahead(args: argparse.Namespace, deadline: float, poll_s: float = 2.0) -> dict:
    """``{name: (model, initial params, config dict)}`` of :func:`model_paths`, for compiling
    the agent while they train (``--wait-for-models``): each built from its checkpoint's
    config if it is there already, else from its training run's ``config.json`` (the
    trainers write it when they start; waited for until ``deadline``). Only the parameters'
    structure, shapes and dtypes count: a program compiled with them runs the trained ones
    (:func:`wait_for_models` checks that they are of the same config)."""
    from wpjax import prior as prior_lib
    from wpjax import world_model as wm_lib
    from wpjax.checkpoint import CheckpointError, read_params_config
    from wpjax.rewards import encoder_from_config

    build = dict(world_model=wm_lib.from_config, prior=prior_lib.from_config,
                 encoder=encoder_from_config)  # fmt: skip
    paths = model_paths(args)
    runs = {k: v.parent / "config.json" for k, v in paths.items() if not v.exists()}
    _wait(runs, "training run's config.json", deadline, poll_s)
    out = {}
    for k, path in paths.items():
        try:
            d = (read_params_config(path)[CONFIG_KEYS[k]] if k not in runs
                 else json.loads(runs[k].read_text())["model"])  # fmt: skip
            out[k] = (*build[k](d), d)
        except (OSError, ValueError, KeyError, TypeError, CheckpointError) as e:
            where = runs.get(k, path)
            raise SystemExit(f"--wait-for-models: {k}: {where} gives no model config ({e})") from e
    return out


def wait_for_models(args: argparse.Namespace, ahead: dict, deadline: float,
                    poll_s: float = 5.0) -> float:
    """Waits until every checkpoint of :func:`model_paths` is there (the trainers build each
    under a temporary name and rename it into place, so one that exists is complete), then
    checks that each holds the config :func:`models_ahead` built its model from; returns the
    seconds waited.

    Raises:
        SystemExit: at ``deadline`` with checkpoints missing (named), or a checkpoint whose
            config differs from its run's (the program compiled ahead is not for it).
    """
    from wpjax.checkpoint import CheckpointError, read_params_config

    paths = model_paths(args)
    waited = _wait(paths, "trained checkpoint", deadline, poll_s)
    for k, path in paths.items():
        try:
            got = read_params_config(path).get(CONFIG_KEYS[k])
        except CheckpointError as e:
            raise SystemExit(f"--wait-for-models: {k}: {e}") from e
        if got != ahead[k][2]:
            raise SystemExit(f"--wait-for-models: {k}: the config in {path} differs from the "
                             f"one the agent was compiled for ({path.parent / 'config.json'}); "
                             f"run without --wait-for-models")  # fmt: skip
    return waited


def add_slice_flags(p: argparse.ArgumentParser) -> None:
    """``--batch`` and ``--time-limit`` of an evaluation that runs in slices
    (:func:`run_slices`)."""
    p.add_argument("--batch", type=int, default=None,
                   help="runs per jitted call (default: all in one); the results are written "
                   "after each slice, and --merge skips the slices already in --out")
    p.add_argument("--time-limit", type=float, default=None, metavar="S",
                   help="start no slice that would end more than S seconds after the script "
                   "started (from the slice and compile times so far); --merge continues")


def check_slice_flags(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    if args.batch is not None and args.batch < 1:
        p.error(f"--batch must be >= 1, got {args.batch}")
    if args.time_limit is not None and not args.time_limit > 0:
        p.error(f"--time-limit must be > 0 seconds, got {args.time_limit}")


def now() -> float:
    """The clock of :func:`run_slices`' time limit and of ``--wait-for-models``
    (``time.monotonic``)."""
    import time

    return time.monotonic()


def pause(seconds: float) -> None:
    """How ``--wait-for-models`` waits between looks (``time.sleep``)."""
    import time

    time.sleep(seconds)


def run_slices(total: int, batch: int, plan_seed: int, slices: list[dict], done, run, write,
               label, time_limit: float | None, start: float) -> int:
    """Runs ``0 .. total - 1`` in slices of ``batch``, one compiled program for all of them:
    what :mod:`push_cubes` and :mod:`push_chain` share.

    A slice whose runs are all ``done(idx)`` already (kept from ``--out`` by ``--merge``) is
    skipped; a slice that the slowest slice so far (``slices``, plus the quickest compile on
    record until this process has compiled) says cannot end within ``time_limit`` s of
    ``start`` is not started, nor any after it (:func:`push_t_table.slice_time_short`).
    ``run(s, idx, padded, key)`` runs slice ``s``: the runs ``idx``, ``padded`` to ``batch``
    rows by repeating the last, with key ``PRNGKey(plan_seed)`` when there is one slice and
    ``fold_in(PRNGKey(plan_seed), s)`` otherwise; it keeps its records and returns
    ``(wall_s, compile_s)``. Each slice is appended to ``slices`` (its index, its first and
    last run as ``label(i)`` names them, times and provenance), and ``write()`` is called.

    Returns:
        The number of slices run.
    """
    import jax
    from push_t_table import slice_time_short

    from wpjax.results import provenance

    num = -(-total // batch)
    compile_s = min((e["compile_s"] for e in slices if e.get("compile_s")), default=None)
    ran = 0
    for s in range(num):
        idx = np.arange(s * batch, min((s + 1) * batch, total))
        if done(idx):
            continue
        walls = {i: e["wall_s"] for i, e in enumerate(slices)}
        short = slice_time_short(time_limit, walls, compile_s, now=now(), start=start)
        if short:
            print(f"stopping before slice {s + 1}/{num}: {short}; the same command with "
                  f"--merge runs the rest", flush=True)  # fmt: skip
            break
        padded = np.concatenate([idx, np.full(batch - len(idx), idx[-1])])
        key = jax.random.PRNGKey(plan_seed)
        key = key if num == 1 else jax.random.fold_in(key, s)
        print(f"slice {s + 1}/{num}: {label(idx[0])} to {label(idx[-1])}", flush=True)
        wall, c_s = run(s, idx, padded, key)
        compile_s, ran = None, ran + 1
        slices.append(dict(index=s, of=num, first=label(idx[0]), last=label(idx[-1]),
                           wall_s=wall, compile_s=c_s,
                           provenance={k: v for k, v in provenance().items()
                                       if k != "command"}))  # fmt: skip
        write()
    return ran
