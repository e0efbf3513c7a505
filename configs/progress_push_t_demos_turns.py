r"""Progress reward on push-T demonstrations with the *turned goals* term: as
``progress_push_t_demos.py``, plus 8 frames of each chunk's goal with the T turned about its
centre of mass (one by 0, seven by yaw offsets uniform in [−π, π)), ranked so that a smaller
offset scores higher (``model.turns``; :mod:`wpjax.rewards.progress`):

    python train/progress.py --config configs/progress_push_t_demos_turns.py \
        --data data/push_t_demos --out runs/progress_push_t_demos_turns
    python eval/reward_yaw_profile.py --data data/push_t_play --rewards progress \
        --progress runs/progress_push_t_demos_turns/params \
        --out runs/progress_push_t_demos_turns/reward_yaw_profile.json

Why: the shipped progress reward (``progress_push_t_demos.py``) peaks at the goal yaw but has a
second local maximum about 2 rad away for every start of the push-T table
(``eval/results/reward_yaw_profile.json``), and MCTS with it centres the T in the wrong
orientation. The demonstrations rarely show the T at the goal position in a wrong
orientation, so nothing in the chunk term ranks those frames; the turned goals show them
directly. The frames are rendered from the recorded state of each chunk's last frame, so this
term uses the simulator's renderer and the dataset's ``qpos``: it is pose supervision, which
the pure video reward does not have (a table row with it must say so).
"""

import dataclasses
from pathlib import Path

from wpjax.config import load_config

DEMOS = load_config(Path(__file__).with_name("progress_push_t_demos.py"))

CONFIG = dataclasses.replace(
    DEMOS, model=dataclasses.replace(DEMOS.model, turns=8, turn_weight=1.0)
)
