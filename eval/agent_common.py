"""What the agent evaluations of other scenes share (eval/push_cubes.py, eval/push_chain.py):
the model and budget flags, their checks, loading the models and the dataset, the encoder."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from wpjax.agent import tasks
from wpjax.data import DatasetError, load_dataset
from wpjax.parallel import add_devices_flag, mesh_from_args
from wpjax.planning.oracle_settings import add_budget_flags, budgets_from_args


def add_model_flags(p: argparse.ArgumentParser, scene: str) -> None:
    """``--data --world-model --prior --encoder --tiny --devices`` and the agent's budget
    flags."""
    p.add_argument("--data", type=Path, required=True, help=f"{scene} play dataset")
    p.add_argument("--world-model", type=Path, required=True)
    p.add_argument("--prior", type=Path, required=True)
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
    ``args.mesh`` (the devices the batch is split over)."""
    for name in ("data", "world_model", "prior"):
        if not getattr(args, name).exists():
            p.error(f"--{name.replace('_', '-')}: {getattr(args, name)} does not exist")
    if args.encoder != "pixel" and not Path(args.encoder).exists():
        p.error(f"--encoder: {args.encoder} does not exist (or give 'pixel')")
    args.budgets = budgets_from_args(args, args.tiny, tasks.AGENT_BUDGETS,
                                     tasks.TINY_AGENT_BUDGETS)  # fmt: skip
    args.min_plan_return = None if args.tiny else 0.0
    args.mesh = mesh_from_args(p, args)


def load_models(args: argparse.Namespace):
    """``(dataset, world_model, wm_params, prior, prior_params)``; a bad dataset exits with
    its error."""
    from wpjax import prior as prior_lib
    from wpjax import world_model as wm_lib

    try:
        ds = load_dataset(args.data, verify=False)
    except DatasetError as e:
        raise SystemExit(f"--data: {e}") from e
    wm, wm_params = wm_lib.load(args.world_model)
    prior, prior_params = prior_lib.load(args.prior)
    return ds, wm, wm_params, prior, prior_params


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


def merge_earlier(old: dict | None, rows: list[dict], extra: dict, field: str,
                  keys: tuple[str, ...] = ("per_problem",)):
    """``(rows, extra)`` with the rows and ``keys`` records of ``old`` (from
    :func:`merge_base`) whose ``field`` (the task, the length) this run did not evaluate kept
    in front (:func:`wpjax.results.merge_methods`), its figures too; its provenance goes under
    ``merged``. Unchanged when ``old`` is None."""
    from wpjax.results import merge_methods

    if old is None:
        return rows, extra
    rows, extra = merge_methods(old, rows, extra, keys, field)
    extra["figures"] = sorted(set(old.get("figures", [])) | set(extra.get("figures", [])))
    return rows, extra
