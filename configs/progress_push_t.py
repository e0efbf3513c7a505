r"""Progress reward on push-T play video, 64×64, chunks of 12.8 s, for a few minutes on one GPU.

    python -m wpjax.data.generate --scene push_t --hours 4 --resolution 64 --out data/push_t_play
    python train/progress.py --config configs/progress_push_t.py \
        --data data/push_t_play --out runs/progress_push_t
    python eval/progress_reward.py --run runs/progress_push_t

Until goal-directed demonstrations exist the chunks are play data: start = a chunk's first
frame, goal = its last, and the Bradley–Terry objective ranks its frames by time (REFERENCE.md:
WorldPlanner's video reward, trained on 12.8 s chunks = 71 steps at dt 0.18 s).

Model: the built-in conv encoder (levels [32, 64, 128], spatial-softmax keypoints + mean
features → 128-d), trained jointly, and a 2-block transformer (width 128, 4 heads) over the
[start, goal, query] tokens with learned position/type embeddings; the query token's output →
scalar (``model.pool=cls`` reads a CLS token instead). Each chunk contributes 16 query frames
(120 ordered pairs) to the loss and is shifted by one random offset of up to 4 pixels
(DrQ-style; on the 0.25-hour CPU dataset at 32 px a 2-pixel shift raised the held-out Spearman
at 1× from 0.57 to 0.70, and the held-out loss stopped climbing as the training loss fell).

Budget: ``train.max_minutes=4`` stops training, evaluates, checkpoints and exports within a
5-minute slot (start-up and compilation included), whatever ``train.steps`` is (a ceiling that
also sets the cosine schedule's length; 8000 guesses what one GPU does in 4 minutes, where
gathering 64 × 71 frames a step from the memmap, ≈ 0.1 s on a busy 2-core CPU, likely bounds
the rate; ``metrics.jsonl`` records the measured ``steps_per_s``). Batch 64 chunks; AdamW lr
3e-4 with 200 warm-up steps and a cosine decay, weight decay 1e-2, clip 1.0.
"""

from wpjax.rewards.progress import ProgressConfig, ProgressDataConfig, ProgressTrainConfig
from wpjax.train_loop import LoopConfig, OptimConfig

CONFIG = ProgressTrainConfig(
    model=ProgressConfig(
        frame_channels=3,
        encoder_channels=(32, 64, 128),
        feature_dim=128,
        width=128,
        depth=2,
        heads=4,
        mlp_ratio=4,
        pool="query",
        queries=16,
        shift=4,
        action_cost=0.0,
        dtype="float32",
    ),
    data=ProgressDataConfig(resolution=64, chunk=71, held_out_fraction=0.1, split_seed=0),
    optim=OptimConfig(
        lr=3e-4,
        weight_decay=1e-2,
        eps=1e-8,
        warmup_steps=200,
        schedule="cosine",
        final_lr_fraction=0.05,
        grad_clip=1.0,
    ),
    train=LoopConfig(
        steps=8_000,
        batch_size=64,
        seed=0,
        log_every=100,
        eval_every=1000,
        eval_batches=4,
        sample_every=0,
        checkpoint_every=5000,
        keep_checkpoints=2,
        max_minutes=4.0,
    ),
)
