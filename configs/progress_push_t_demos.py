r"""Progress reward on push-T demonstrations (``configs/progress_push_t.py`` on goal-directed
video), 64×64, chunks of 12.8 s, about 2 minutes on one GPU:

    python -m wpjax.baselines.demos --num 100 --seed 200 --out data/push_t_demos
    python train/progress.py --config configs/progress_push_t_demos.py \
        --data data/push_t_demos --out runs/progress_push_t_demos
    python eval/progress_reward.py --run runs/progress_push_t_demos --factors 0.5,1

The model, optimiser and augmentation are those of ``progress_push_t.py``. What changes is the
data: demonstrations end at the goal, so along a chunk time and progress agree, which is the
setting the paper's video reward is trained in. A demonstration is short (the 64-episode set of
seed 200 has lengths 21-134 steps, median 65), so only episodes of at least 71 steps give a
12.8 s chunk; 20% of the episodes are held out (not 10%) so that the evaluation has several
long enough. Training is short: 3,000 steps, or ``train.max_minutes=2``, whichever comes
first, with an evaluation every 500 steps.

Chunk lengths vary: each training chunk has a length drawn uniformly from 18-71 steps (3.2-12.8
s; ``data.min_chunk=18``), its first frame the start and its last the goal, so that the reward
ranks the frames of any stretch of video up to the training length, not of 12.8-s chunks alone.
With every chunk 71 steps long (``data.min_chunk=0``; 64 demonstrations, one H200, 1,891 steps
in 2 minutes) the held-out Spearman was 0.93 at 71 steps but 0.86 at 36.
"""

import dataclasses
from pathlib import Path

from wpjax.config import load_config

PLAY = load_config(Path(__file__).with_name("progress_push_t.py"))

CONFIG = dataclasses.replace(
    PLAY,
    data=dataclasses.replace(PLAY.data, held_out_fraction=0.2, min_chunk=18),
    train=dataclasses.replace(PLAY.train, steps=3_000, eval_every=500, max_minutes=2.0),
)
