r"""Diffusion Policy (image) on oracle push-T demonstrations, 64×64, for a ~5-minute H100 run.

    python -m wpjax.baselines.demos --num 100 --seed 200 --out data/push_t_demos
    python train/diffusion_policy.py --config configs/diffusion_policy_push_t.py \
        --data data/push_t_demos --out runs/dp_push_t
    python eval/baselines_push_t.py --policy diffusion_policy=runs/dp_push_t

Model (``wpjax.baselines.diffusion_policy``): observation horizon 2, prediction horizon 16,
action horizon 8; a ResNet-18-layout encoder with group norm trained from scratch (widths
64-128-256-512, 2 basic blocks a stage, 3×3 stride-2 stem, 32 spatial-softmax keypoints → 64
features a frame; 11.2M parameters, 1.1 GFLOP a frame); a 1-D temporal U-Net [128, 256, 512],
kernel 5, FiLM (adaptive group norm) from a 256-d condition; 30.7M parameters in all. The
U-Net is a quarter of Diffusion Policy's [512, 1024, 2048] widths: about 100 demonstrations
and a few minutes of training do not feed 250M parameters. EDM with Heun 6 steps (11 denoiser
calls) from σ_max·N(0, I) (``DP_EDM``); ±4 px random-shift augmentation.

Budget: ``train.max_minutes=4`` stops training, evaluates, checkpoints and exports within a
5-minute slot (start-up and compilation included), whatever ``train.steps`` is (a ceiling that
also sets the cosine schedule's length). Batch 256 windows (Diffusion Policy: 64); AdamW lr
3e-4 with 500 warm-up steps and a cosine decay, weight decay 1e-2 (Diffusion Policy: 1e-4 and
1e-6), clip 1.0; weight average with decay up to 0.999 (exported).

Export: the held-out loss rises long before the policy stops improving (DP overfits 58
demonstrations within minutes), so every 1000 steps the weight average runs 50 closed-loop
push-T episodes on the simulator from validation starts (seed 300: neither the evaluation's
100 nor the demonstrations' 200), and the step with the lowest ``val_failure`` is exported
(``train.keep_best``), not the last one.
"""

from wpjax.baselines.diffusion_policy import (
    ClosedLoopValConfig,
    DPConfig,
    DPDataConfig,
    DPNetConfig,
    DPTrainConfig,
)
from wpjax.train_loop import LoopConfig, OptimConfig

CONFIG = DPTrainConfig(
    model=DPConfig(
        net=DPNetConfig(
            frame_channels=3,
            action_dim=2,
            obs_horizon=2,
            pred_horizon=16,
            action_horizon=8,
            encoder_widths=(64, 128, 256, 512),
            encoder_blocks=2,
            stem_stride=2,
            keypoints=32,
            feature_dim=64,
            unet_widths=(128, 256, 512),
            kernel=5,
            cond_dim=256,
            dtype="float32",
        ),
        action_limit=0.2,
        shift_pixels=4,
    ),
    data=DPDataConfig(resolution=64, held_out_fraction=0.1, split_seed=0),
    optim=OptimConfig(
        lr=3e-4,
        weight_decay=1e-2,
        eps=1e-8,
        warmup_steps=500,
        schedule="cosine",
        final_lr_fraction=0.05,
        grad_clip=1.0,
    ),
    train=LoopConfig(
        steps=20_000,
        batch_size=256,
        seed=0,
        log_every=100,
        eval_every=1000,
        eval_batches=4,
        sample_every=0,
        checkpoint_every=5000,
        keep_checkpoints=2,
        max_minutes=4.0,
        keep_best="val_failure",
    ),
    ema_decay=0.999,
    val=ClosedLoopValConfig(starts=50, steps=300, seed=300),
)
