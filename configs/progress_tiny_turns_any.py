r"""Tiny progress reward fine-tuned with turned frames from anywhere, for the CPU check of
``train/push_t_pipeline.py --tiny``: ``configs/progress_tiny.py`` with 2 turns drawn anywhere
in the chunk, started from a tiny progress run (``init=``, which the pipeline sets to its own).

    python train/progress.py --config configs/progress_tiny_turns_any.py \
        --data data/push_t_tiny --out runs/progress_tiny_turns_any init=runs/progress_tiny/params
"""

import dataclasses
from pathlib import Path

from wpjax.config import load_config

TINY = load_config(Path(__file__).with_name("progress_tiny.py"))

CONFIG = dataclasses.replace(
    TINY, model=dataclasses.replace(TINY.model, turns=2, turn_weight=1.0, turn_at="any"))
