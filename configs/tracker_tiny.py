r"""Tiny pose tracker for the CPU tests: 16×16 push-T frames, a few channels, a few steps.

    python train/tracker.py --config configs/tracker_tiny.py --out runs/tracker_tiny
"""

from wpjax.rewards.tracker import TrackerConfig, TrackerTrainConfig
from wpjax.rewards.tracker_data import TrackerDataConfig
from wpjax.train_loop import LoopConfig, OptimConfig

CONFIG = TrackerTrainConfig(
    model=TrackerConfig(scene="push_t", resolution=16, patch=2, channels=(8, 8), blocks=(1, 0),
                        heatmap_level=0, keypoints=2, head_width=8),
    data=TrackerDataConfig(tries=8),
    optim=OptimConfig(lr=3e-3, weight_decay=0.0, warmup_steps=2),
    train=LoopConfig(steps=4, batch_size=8, log_every=1, eval_every=2, eval_batches=1,
                     sample_every=0, checkpoint_every=2, keep_checkpoints=2),
    held_out=16,
)
