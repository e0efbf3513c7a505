r"""Latent-reward encoder for push-T at 64×64, trained on the 4-hour play dataset, a ~5-minute
run on one GPU.

    python -m wpjax.data.generate --scene push_t --hours 4 --resolution 64 --out data/push_t_play
    python train/encoder.py --config configs/encoder_push_t.py --data data/push_t_play \
        --out runs/encoder_push_t
    python eval/latent_reward.py --encoder runs/encoder_push_t/params \
        --out eval/results/latent_reward_push_t.json

Objective ``reconstruction`` (:mod:`wpjax.rewards.encoders`; self-supervised, no labels): the
64-d embedding of a frame (pixel noise 0.02, half the pairs object-masked by colour key) is
decoded by one affine map to the clean frame at 16×16, squared error; the decoder is dropped.
``objective.kind=time_contrastive`` (InfoNCE between frames up to ``max_offset`` steps apart)
and ``objective.kind=state_distance`` (privileged simulator labels; a comparison, not the
default) are the alternatives. CNN: 2×2 patchify → levels (32, 64, 128) at 32, 16, 8 px →
8×8×16 flattened → MLP 256 → 64-d embedding (0.76M parameters).

Budget: ``train.max_minutes=5`` stops training, evaluates, checkpoints and exports the
parameters whatever ``train.steps`` is (the cosine schedule is laid out for ``steps``).
``params/`` holds the evaluation (every 1,000 steps) with the lowest held-out loss
(``train.keep_best``), the last step's encoder ``params_last/``: in December 2026 one of three
push-cubes runs of this config (the same data and seed on an H200) jumped from a held-out loss
of 0.0015 at step 3,000 to 0.0025 at step 4,000 and stayed there, its Spearman correlation
with the pose distance falling from 0.90 to 0.45 by the end; the other two ended at 0.0009.
The same config at 32 px for a CPU check: ``data.resolution=32 model.resolution=32
train.batch_size=32``.
"""

from wpjax.rewards.encoders import (
    EncoderConfig,
    EncoderTrainConfig,
    ObjectiveConfig,
    PairDataConfig,
)
from wpjax.train_loop import LoopConfig, OptimConfig

CONFIG = EncoderTrainConfig(
    model=EncoderConfig(resolution=64, in_channels=3, patch=2, channels=(32, 64, 128),
                        blocks=(1, 1, 1), head_channels=16, hidden=256, embed_dim=64),
    objective=ObjectiveConfig(kind="reconstruction", pos_unit=0.05, yaw_unit=0.5,
                              pusher_weight=0.25, mask_prob=0.5, noise_std=0.02,
                              recon_resolution=16),
    data=PairDataConfig(resolution=64, held_out_fraction=0.1, split_seed=0, max_offset=100,
                        far_fraction=0.5, held_out_pairs=1024),
    optim=OptimConfig(lr=1e-3, weight_decay=1e-4, warmup_steps=200, schedule="cosine",
                      final_lr_fraction=0.05, grad_clip=1.0),
    train=LoopConfig(steps=20_000, batch_size=128, seed=0, log_every=100, eval_every=1000,
                     eval_batches=1, sample_every=0, checkpoint_every=5000, keep_checkpoints=2,
                     max_minutes=5.0, keep_best="held_out_loss"),
)
