r"""Tiny world model for the CPU tests: 16×16 frames, U-Net levels [8, 8], a few steps.

    python train/world_model.py --config configs/world_model_tiny.py \
        --data data/push_t_tiny --out runs/wm_tiny

(with a 16-pixel dataset, e.g. ``python -m wpjax.data.generate --scene push_t --hours 0.01
--resolution 16 --envs 2 --out data/push_t_tiny``).
"""

from wpjax.nn import DenoiserConfig
from wpjax.train_loop import LoopConfig, OptimConfig, WindowDataConfig, WorldModelTrainConfig
from wpjax.world_model import WorldModelConfig

CONFIG = WorldModelTrainConfig(
    model=WorldModelConfig(
        denoiser=DenoiserConfig(history=2, levels=(8, 8), res_blocks=1, cond_dim=16)
    ),
    data=WindowDataConfig(resolution=16, held_out_fraction=0.5, sample_steps=4),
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
