r"""Tiny action prior for the CPU tests: 16×16 frames, a few channels, chunks of 4, a few steps.

    python train/prior.py --config configs/prior_tiny.py \
        --data data/push_t_tiny --out runs/prior_tiny

(with a 16-pixel dataset, e.g. ``python -m wpjax.data.generate --scene push_t --hours 0.01
--resolution 16 --envs 2 --out data/push_t_tiny``).
"""

from wpjax.prior import PriorConfig, PriorDataConfig, PriorNetConfig, PriorTrainConfig
from wpjax.train_loop import LoopConfig, OptimConfig

CONFIG = PriorTrainConfig(
    model=PriorConfig(
        net=PriorNetConfig(
            history=2, action_history=1, chunk=4, encoder_channels=(8, 8), width=16, blocks=1,
            cond_dim=16,
        )
    ),
    data=PriorDataConfig(resolution=16, held_out_fraction=0.5),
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
