r"""Tiny latent-reward encoder fine-tuned with turned frames from anywhere, for the CPU check of
``train/push_t_pipeline.py --tiny``: ``configs/encoder_tiny.py`` with 2 turned frames a pair,
started from a tiny encoder run (``init=``, which the pipeline sets to its own).

    python train/encoder.py --config configs/encoder_tiny_turns_any.py --data data/push_t_tiny \
        --out runs/encoder_tiny_turns_any init=runs/encoder_tiny/params
"""

import dataclasses
from pathlib import Path

from wpjax.config import load_config

TINY = load_config(Path(__file__).with_name("encoder_tiny.py"))

CONFIG = dataclasses.replace(
    TINY, objective=dataclasses.replace(TINY.objective, turns=2, turn_at="any", turn_weight=0.05))
