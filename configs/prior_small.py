r"""A CPU-sized play prior, 32×32, the companion of ``world_model_small.py``:

    python train/prior.py --config configs/prior_small.py --data data/gym_pusht_play32 \
        --out runs/prior_gym_pusht32

The push-T prior (``prior_push_t.py``) with a narrower network: encoder levels [16, 32, 64] to
a 4×4 map, a 1-D denoiser of 2 res blocks × 128 channels; chunks of 8, 2 context frames, the
last action; random 2-pixel shifts and the best held-out checkpoint exported, as there.
Batch 64, ``train.max_minutes=20``.
"""

from wpjax.prior import PriorConfig, PriorDataConfig, PriorNetConfig, PriorTrainConfig
from wpjax.train_loop import LoopConfig, OptimConfig

CONFIG = PriorTrainConfig(
    model=PriorConfig(
        net=PriorNetConfig(frame_channels=3, action_dim=2, history=2, action_history=1, chunk=8,
                           encoder_channels=(16, 32, 64), pool=4, width=128, blocks=2, kernel=5,
                           cond_dim=128, dtype="float32"),
        action_limit=0.2, aux_weight=1.0, shift_pixels=2,
    ),
    data=PriorDataConfig(resolution=32, held_out_fraction=0.1, split_seed=0),
    optim=OptimConfig(lr=3e-4, weight_decay=1e-2, eps=1e-8, warmup_steps=200,
                      schedule="cosine", final_lr_fraction=0.05, grad_clip=1.0),
    train=LoopConfig(steps=20_000, batch_size=64, seed=0, log_every=100, eval_every=1000,
                     eval_batches=4, sample_every=0, checkpoint_every=1000, keep_checkpoints=2,
                     max_minutes=20.0, keep_best="held_out_loss"),
)
