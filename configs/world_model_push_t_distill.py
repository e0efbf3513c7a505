r"""The push-T world model distilled to one denoiser call a frame (sampler distillation).

    python train/world_model.py --config configs/world_model_push_t_distill.py \
        --data data/push_t_play --out runs/wm_distill_push_t

The student is ``configs/world_model_push_t.py``'s model with a 1-step Euler sampler
(``model.edm.num_steps=1``), started from the teacher's parameters (``teacher``: the shipped
``checkpoints/world_model_push_t`` by default; pass ``teacher=runs/wm_push_t/params`` for a
newly trained one). From the same starting noise and history it learns to produce, in one call,
the frame the teacher's 3 Euler steps make (``WorldModel.distill_loss``; windows of h + 2 frames,
the second step conditioned on the teacher's own 8-bit frame). A frame then costs one
denoiser call instead of three: for MCTS in the world model, and for the CEM-MPC update, whose
time is proportional to its sequential denoiser calls (README, Speed of planning).

One step should cost about twice a world-model training step (the teacher's 3 calls per
prediction without gradient, the student's one with): from the 25.7 steps/s measured for world-
model training at batch 128 on an H100, 7 minutes would hold about 5,000 steps (an estimate;
no GPU run yet). AdamW at lr 1e-4 (a fine-tune from the teacher), 100 warm-up steps, constant.
Whether the student is as faithful as the teacher is for ``eval/world_model_fidelity.py`` to
say (``--params runs/wm_distill_push_t/params``).
"""

import dataclasses

from wpjax.config import load_config

BASE = load_config("world_model_push_t")
CONFIG = dataclasses.replace(
    BASE,
    model=dataclasses.replace(BASE.model, edm=dataclasses.replace(BASE.model.edm, num_steps=1)),
    train=dataclasses.replace(BASE.train, max_minutes=7.0),
    teacher="checkpoints/world_model_push_t",
)
