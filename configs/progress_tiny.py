r"""Tiny progress reward for the CPU tests: 16×16 frames, a few channels, chunks of 8, a few steps.

    python train/progress.py --config configs/progress_tiny.py \
        --data data/push_t_tiny --out runs/progress_tiny
    python eval/progress_reward.py --run runs/progress_tiny --chunks 4 \
        --out runs/progress_tiny/progress_reward.json

(with a 16-pixel dataset, e.g. ``python -m wpjax.data.generate --scene push_t --hours 0.01
--resolution 16 --envs 2 --out data/push_t_tiny``).
"""

from wpjax.rewards.progress import ProgressConfig, ProgressDataConfig, ProgressTrainConfig
from wpjax.train_loop import LoopConfig, OptimConfig

CONFIG = ProgressTrainConfig(
    model=ProgressConfig(
        encoder_channels=(8, 8),
        feature_dim=16,
        width=16,
        depth=1,
        heads=2,
        mlp_ratio=2,
        queries=4,
    ),
    data=ProgressDataConfig(resolution=16, chunk=8, held_out_fraction=0.5),
    optim=OptimConfig(lr=1e-3, warmup_steps=2),
    train=LoopConfig(
        steps=4,
        batch_size=4,
        log_every=1,
        eval_every=2,
        eval_batches=1,
        sample_every=0,
        checkpoint_every=2,
        keep_checkpoints=2,
    ),
)
