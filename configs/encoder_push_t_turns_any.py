r"""The push-T latent-reward encoder fine-tuned with turned frames from anywhere: the shipped
``checkpoints/encoder_push_t`` (``configs/encoder_push_t.py``) trained on, its reconstruction
objective kept, with the *turned frames* term of :class:`wpjax.rewards.encoders.ObjectiveConfig`
added. Each pair's second frame is re-rendered with the T given the first frame's yaw and then
turned by 8 yaw offsets (the first 0), and the masked embedding distances of those frames to
the first frame are ranked by the offset. The masked latent reward of the shipped encoder has
a second optimum about 2.4 rad from the goal's yaw (``eval/reward_yaw_profile.py``), the trap
that the table's ``mcts_latent_masked`` falls into; this is the fix that the progress reward's
``configs/progress_push_t_demos_turns_any.py`` applies to it. The turned frames are rendered
from the play data's recorded states, so this encoder has pose supervision that a
self-supervised encoder does not. Sized for the 2-core CPU that made the shipped
``checkpoints/encoder_push_t_turns_any``: batch 32, 1,500 steps planned, a 40-minute limit
(1,446 steps ran, about 1.6 s each).

    python train/encoder.py --config configs/encoder_push_t_turns_any.py \
        --data data/push_t_play --out runs/encoder_push_t_turns_any
    python eval/reward_yaw_profile.py --data data/push_t_play --rewards latent_masked \
        --latent-masked runs/encoder_push_t_turns_any/params \
        --out runs/encoder_push_t_turns_any/reward_yaw_profile.json
"""

import dataclasses
from pathlib import Path

from wpjax.config import load_config
from wpjax.train_loop import OptimConfig

BASE = load_config(Path(__file__).with_name("encoder_push_t.py"))

CONFIG = dataclasses.replace(
    BASE,
    objective=dataclasses.replace(BASE.objective, turns=8, turn_at="any", turn_weight=0.05),
    optim=OptimConfig(lr=3e-4, weight_decay=1e-4, warmup_steps=50, schedule="cosine",
                      final_lr_fraction=0.1, grad_clip=1.0),
    train=dataclasses.replace(BASE.train, steps=1500, batch_size=32, eval_every=250,
                              checkpoint_every=250, max_minutes=40.0),
    init="checkpoints/encoder_push_t",
)
