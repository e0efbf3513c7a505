r"""The recipe of the shipped ``checkpoints/progress_push_t_turns_any``: the progress reward of
``checkpoints/progress_push_t`` (``configs/progress_push_t_demos.py``) fine-tuned with turned
frames drawn from anywhere in each chunk (``configs/progress_push_t_demos_turns_any.py``'s
objective: 8 turns, weight 1, ``model.turn_at="any"``) for 150 steps of 16 chunks on the
demonstrations it was trained on:

    python train/progress.py --config configs/progress_push_t_turns_any.py \
        --data data/push_t_demos --out runs/progress_push_t_turns_any
    python eval/reward_yaw_profile.py --starts-from eval/starts/push_t_seed7.npz --at start \
        --rewards progress --progress runs/progress_push_t_turns_any/params \
        --out runs/progress_push_t_turns_any/reward_yaw_profile_at_start.json

The shipped checkpoint was made with the command its ``config.json`` records (the same
settings given as overrides of ``progress_push_t_demos_turns_any.py``; 12.7 minutes on a
2-core CPU); ``train/push_t_pipeline.py`` runs this config with ``init=`` its own progress
run. Why the turned frames: ``progress_push_t_demos_turns_any.py``. They are rendered from the
demonstrations' recorded ``qpos``, so this reward has pose supervision that a pure video
reward does not.
"""

import dataclasses
from pathlib import Path

from wpjax.config import load_config

ANY = load_config(Path(__file__).with_name("progress_push_t_demos_turns_any.py"))

CONFIG = dataclasses.replace(
    ANY,
    optim=dataclasses.replace(ANY.optim, warmup_steps=10),
    train=dataclasses.replace(ANY.train, steps=150, batch_size=16, eval_every=50, log_every=10,
                              max_minutes=25.0),
    init="checkpoints/progress_push_t",
)
