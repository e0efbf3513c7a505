r"""Tiny Diffusion Policy for the CPU tests: 16×16 frames, a few channels, a few steps.

    python -m wpjax.baselines.demos --tiny --num 2 --out runs/push_t_demos_tiny
    python train/diffusion_policy.py --config configs/diffusion_policy_tiny.py \
        --data runs/push_t_demos_tiny --out runs/dp_tiny

Same horizons as the push-T config (2 / 16 / 8), an encoder of two stages (8, 16) with one
basic block each, a U-Net [16, 32], Euler 2 steps (2 denoiser calls: one network in the
compiled program, to keep CPU compiles short).
"""

import dataclasses

from wpjax.baselines.diffusion_policy import (
    DP_EDM,
    DPConfig,
    DPDataConfig,
    DPNetConfig,
    DPTrainConfig,
)
from wpjax.train_loop import LoopConfig, OptimConfig

CONFIG = DPTrainConfig(
    model=DPConfig(
        net=DPNetConfig(
            encoder_widths=(8, 16), encoder_blocks=1, keypoints=4, feature_dim=8,
            unet_widths=(16, 32), kernel=3, cond_dim=16,
        ),
        edm=dataclasses.replace(DP_EDM, num_steps=2, sampler="euler"),
        shift_pixels=1,
    ),
    data=DPDataConfig(resolution=16, held_out_fraction=0.5),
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
    ema_decay=0.9,
)
