"""What the agent evaluations of other scenes share (eval/push_cubes.py, eval/push_chain.py):
the model and budget flags, their checks, loading the models and the dataset, the encoder."""

from __future__ import annotations

import argparse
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
