r"""Tiny ACT for the CPU tests: 16×16 frames, a few channels, one layer each, a few steps.

    python -m wpjax.baselines.demos --tiny --num 2 --out runs/push_t_demos_tiny
    python train/act.py --config configs/act_tiny.py --data runs/push_t_demos_tiny \
        --out runs/act_tiny
    python eval/baselines_push_t.py --tiny --policy act=runs/act_tiny \
        --policy act_ensemble=runs/act_tiny --out runs/baselines_act_tiny.json

Chunks of 8 (4 executed, ensembles over 4 queries), a 4-d latent, KL weight 10; an encoder of
two stages (8, 16) with one basic block each (4×4 tokens at 16 px), transformer width 16.
"""

from wpjax.baselines.act import ACTConfig, ACTNetConfig, ACTTrainConfig
from wpjax.baselines.diffusion_policy import DPDataConfig
from wpjax.train_loop import LoopConfig, OptimConfig

CONFIG = ACTTrainConfig(
    model=ACTConfig(
        net=ACTNetConfig(
            chunk=8, encoder_widths=(8, 16), encoder_blocks=1, width=16, heads=2, mlp_ratio=2,
            encoder_layers=1, decoder_layers=1, cvae_layers=1, latent_dim=4,
        ),
        shift_pixels=1,
        exec_horizon=4,
        ensemble_window=4,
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
