r"""DIAMOND-sized world model on push-T play data, 64×64, for a ~20-minute run on one H100.

    python -m wpjax.data.generate --scene push_t --hours 4 --resolution 64 --out data/push_t_play
    python train/world_model.py --config configs/world_model_push_t.py \
        --data data/push_t_play --out runs/wm_push_t

Model and optimiser are DIAMOND's (REFERENCE.md): U-Net levels [64, 64, 64, 64], 2 res blocks
down / 3 up, attention in the middle, 256-d condition, h = 4, one self-fed step per window;
AdamW lr 1e-4, weight decay 1e-2, ε 1e-8, 100 warm-up steps then constant, clip 1.0. Compute
in bfloat16 (parameters and optimiser state stay float32), with one-pass group-norm statistics
(``fast_variance``: 9% more frames/s at batch 1024 on an H200,
``eval/results/bench_world_model_fast_variance.json``). The shipped
``checkpoints/world_model_push_t`` predates that option and was trained with two-pass
statistics (its ``config.json`` has no ``fast_variance``, which loads as off).

Budget: ``train.max_minutes=18`` stops training, evaluates, checkpoints and exports the
parameters within a 20-minute slot (including start-up and compilation), whatever
``train.steps`` is; ``steps`` is only a ceiling. Batch: DIAMOND uses 32; one step on a batch
of B windows costs ≈ 3 (forward + backward) × 2 (prediction + self-fed step) × 6 GFLOP × B ≈
36·B GFLOP, so at batch 32 an H100 is launch-bound, not compute-bound, and a larger batch sees
more windows in the same time. 128 (32 per device on 4 devices; 128 on one) is the default;
``train.batch_size=32`` gives DIAMOND's setting. Measured steps/s go to ``metrics.jsonl``.
"""

from wpjax.nn import DenoiserConfig
from wpjax.train_loop import LoopConfig, OptimConfig, WindowDataConfig, WorldModelTrainConfig
from wpjax.world_model import WorldModelConfig

CONFIG = WorldModelTrainConfig(
    model=WorldModelConfig(
        denoiser=DenoiserConfig(
            frame_channels=3,
            action_dim=2,
            history=4,
            levels=(64, 64, 64, 64),
            res_blocks=2,
            cond_dim=256,
            dtype="bfloat16",
            fast_variance=True,
        )
    ),
    data=WindowDataConfig(
        resolution=64, held_out_fraction=0.1, split_seed=0, self_fed_steps=1, sample_steps=16
    ),
    optim=OptimConfig(
        lr=1e-4,
        weight_decay=1e-2,
        eps=1e-8,
        warmup_steps=100,
        schedule="constant",
        grad_clip=1.0,
    ),
    train=LoopConfig(
        steps=100_000,
        batch_size=128,
        seed=0,
        log_every=100,
        eval_every=2000,
        eval_batches=8,
        sample_every=5000,
        checkpoint_every=5000,
        keep_checkpoints=2,
        max_minutes=18.0,
    ),
)
