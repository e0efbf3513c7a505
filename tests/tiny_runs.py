"""Training runs of the tiny configs (world model, prior, encoder) as the trainers leave them
when they start and when they end, for the tests of ``--wait-for-models``."""

from __future__ import annotations

import argparse
from pathlib import Path


def make(tmp_path, history: int | None = None, resolution: int | None = None):
    """``(train configs, export, args)``: runs of the tiny configs in ``tmp_path`` as the
    trainers start them (``config.json`` only; the world model with ``history`` frames and
    the encoder for frames of ``resolution`` if given); ``export()`` writes their checkpoints
    as the trainers end them (with parameters of other keys than
    :func:`wpjax.world_model.from_config`'s; ``export(world_model=cfg)``: that world model
    config instead of its run's); ``args`` names them as an evaluation's flags do."""
    import dataclasses

    import jax

    from wpjax import config as config_lib
    from wpjax import prior as prior_lib
    from wpjax import world_model as wm_lib
    from wpjax.checkpoint import save_params
    from wpjax.rewards import conv_encoder
    from wpjax.rewards.encoders import checkpoint_info

    root = Path(__file__).resolve().parents[1]
    cfgs = {k: config_lib.load_config(root / "configs" / f"{k}_tiny.py")
            for k in ("world_model", "prior", "encoder")}  # fmt: skip
    if history is not None:
        w = cfgs["world_model"]
        cfgs["world_model"] = dataclasses.replace(w, model=dataclasses.replace(
            w.model, denoiser=dataclasses.replace(w.model.denoiser, history=history)))
    if resolution is not None:
        e = cfgs["encoder"]
        cfgs["encoder"] = dataclasses.replace(e, model=dataclasses.replace(
            e.model, resolution=resolution))
    for k, cfg in cfgs.items():
        (tmp_path / k).mkdir()
        config_lib.save_json(cfg, tmp_path / k / "config.json")

    def export(world_model=None):
        m = world_model or cfgs["world_model"].model
        _, p = wm_lib.WorldModel.create(m, jax.random.key(3))
        save_params(tmp_path / "world_model" / "params", p,
                    {"model": config_lib.to_dict(m), "step": 1})  # fmt: skip
        _, p = prior_lib.ActionPrior.create(cfgs["prior"].model, jax.random.key(4))
        save_params(tmp_path / "prior" / "params", p,
                    {"prior": config_lib.to_dict(cfgs["prior"].model)})  # fmt: skip
        _, p = conv_encoder(cfgs["encoder"].model, jax.random.key(5))
        save_params(tmp_path / "encoder" / "params", p, checkpoint_info(cfgs["encoder"].model))

    args = argparse.Namespace(**{k: tmp_path / k / "params" for k in cfgs})
    return cfgs, export, args

