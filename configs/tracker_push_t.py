r"""Pose tracker for push-T at 64×64 (the geometric reward's CNN), a ~10–25 minute CPU run.

    python train/tracker.py --config configs/tracker_push_t.py --out runs/tracker_push_t
    python eval/tracker.py --run runs/tracker_push_t --data data/push_t_play_4h_seed0

Data: fresh random valid poses rendered inside every step (:mod:`wpjax.rewards.tracker_data`):
the T anywhere on the board at any yaw, the pusher touching it in half the frames; pixel noise
of std 0.02 (≈ 2.5 grey levels) for robustness to generated frames.

Model (≈0.16 M parameters, 0.6 MB): 2×2 space-to-depth of the frame + CoordConv channels,
levels of 16 / 32 / 64 channels at 32² / 16² / 8² with one residual block each, a U-Net decoder
back to 32², 8 soft-argmax keypoints on full-resolution (64²) heatmaps, an MLP head.

Budget and results (2-core development CPU, ``nice -n 10``): a step of batch 32 takes ≈0.2 s
with the machine to itself. The 3000-step run behind ``checkpoints/tracker_push_t`` took 28.5
minutes while four other jobs shared the two cores (≈10–12 minutes unshared, judging by a
1500-step run of this model without pixel noise: 6.3 minutes, already 0.025 cm and 0.005 rad);
held-out median errors 0.019 cm and 0.0032 rad on 4096 fresh random poses, 0.021 cm and
0.0034 rad on push-T play frames (``eval/results/tracker_push_t.json``; issue target 0.5 cm and
0.05 rad). ``train.max_minutes`` is a safety net only (a cut run stops before its cosine decay
ends). On a GPU, a larger batch (``train.batch_size=256``) would suit the device better
(not measured).
"""

from wpjax.rewards.tracker import TrackerConfig, TrackerLossConfig, TrackerTrainConfig
from wpjax.rewards.tracker_data import TrackerDataConfig
from wpjax.train_loop import LoopConfig, OptimConfig

CONFIG = TrackerTrainConfig(
    model=TrackerConfig(scene="push_t", resolution=64, n_views=1, patch=2, channels=(16, 32, 64),
                        blocks=(1, 1, 1), heatmap_level=0, keypoints=8, head_width=64,
                        offset_scale=0.05),
    data=TrackerDataConfig(contact_prob=0.5, contact_gap=(-0.002, 0.004), wall_margin=0.0,
                           tries=32, noise_std=0.02),
    loss=TrackerLossConfig(pos_unit=0.01, yaw_unit=0.1, eps=0.1),
    optim=OptimConfig(lr=2e-3, weight_decay=1e-4, warmup_steps=100, schedule="cosine",
                      final_lr_fraction=0.01, grad_clip=1.0),
    train=LoopConfig(steps=3000, batch_size=32, seed=0, log_every=50, eval_every=500,
                     eval_batches=1, sample_every=0, checkpoint_every=500, keep_checkpoints=2,
                     max_minutes=40.0),
    held_out=1024,
)
