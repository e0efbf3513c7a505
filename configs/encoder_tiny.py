r"""Tiny latent-reward encoder for the CPU tests: 16×16 push-T frames, a few channels and steps.

    python train/encoder.py --config configs/encoder_tiny.py --data data/push_t_tiny \
        --out runs/encoder_tiny

(with a 16-pixel dataset, e.g. ``python -m wpjax.data.generate --scene push_t --hours 0.01
--resolution 16 --envs 2 --out data/push_t_tiny``).
"""

from wpjax.rewards.encoders import (
    EncoderConfig,
    EncoderTrainConfig,
    ObjectiveConfig,
    PairDataConfig,
)
from wpjax.train_loop import LoopConfig, OptimConfig

CONFIG = EncoderTrainConfig(
    model=EncoderConfig(resolution=16, in_channels=3, patch=2, channels=(8, 8), blocks=(1, 0),
                        head_channels=4, hidden=16, embed_dim=8),
    objective=ObjectiveConfig(kind="state_distance"),
    data=PairDataConfig(resolution=16, held_out_fraction=0.5, max_offset=8, held_out_pairs=8),
    optim=OptimConfig(lr=3e-3, weight_decay=0.0, warmup_steps=2),
    train=LoopConfig(steps=4, batch_size=8, log_every=1, eval_every=2, eval_batches=1,
                     sample_every=0, checkpoint_every=2, keep_checkpoints=2),
)
