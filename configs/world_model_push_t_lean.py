r"""A lean push-T world model for the MPC alone: the tracking model of
:attr:`wpjax.agent.Agent.tracking_model`, trained on the same play data as
``configs/world_model_push_t.py``, for an 8-minute run on one GPU.

    python train/world_model.py --config configs/world_model_push_t_lean.py \
        --data data/push_t_play --out runs/wm_lean_push_t
    python eval/bench_planning.py --only mpc --batch 1 --wm-num-steps 1 \
        --mpc-world-model runs/wm_lean_push_t/params --out runs/bench_mpc_lean.json

Why: the CEM-MPC's update (16 samples × 10 iterations over a 4-step window) is a chain of
sequential denoiser calls on a batch of 16, each bound by its kernels' latency rather than by
arithmetic: on an H100 the DIAMOND-sized network's call is about 1.9 ms, so the update takes
232 ms with 3 Euler steps and 79 ms with 1, against issue 7's 50 ms
(``eval/results/bench_mpc_sweep_h100.json``). The time of a call follows its number of
kernels, not its width, so this network has fewer layers: three levels of 64 channels
(64, 32 and 16 px; attention at 16 px) and one res block a level down and two up, where the
search's model has four levels and two / three. That is about half the convolutions and
group norms of a call (34 and 54 against 64 and 98 in its HLO; 2.3M parameters against 4.4M),
so about 1 ms a call, 40 ms an update with one Euler step (an estimate until
``eval/bench_planning.py --mpc-variants lean3_euler1`` has timed it on a GPU). The MPC asks
the model for 4 steps, not 64, so what it must be good at is short: a training run of 8
minutes (``train.max_minutes``) where the search's model had 18. Everything else is the
search model's config.
"""

import dataclasses
from pathlib import Path

from wpjax.config import load_config

BASE = load_config(Path(__file__).with_name("world_model_push_t.py"))

CONFIG = dataclasses.replace(
    BASE,
    model=dataclasses.replace(BASE.model, denoiser=dataclasses.replace(
        BASE.model.denoiser, levels=(64, 64, 64), res_blocks=1)),  # fmt: skip
    train=dataclasses.replace(BASE.train, max_minutes=8.0),
)
