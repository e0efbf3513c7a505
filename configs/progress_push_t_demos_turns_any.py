r"""Progress reward on push-T demonstrations with turned frames anywhere in the chunk: as
``progress_push_t_demos_turns.py``, but the frame that is turned is drawn uniformly from each
chunk (not always its goal), with the T where it stands in that frame and the goal frame's
yaw before it is turned (``model.turn_at="any"``; :mod:`wpjax.rewards.progress`):

    python train/progress.py --config configs/progress_push_t_demos_turns_any.py \
        --data data/push_t_demos --out runs/progress_push_t_demos_turns_any
    python eval/reward_yaw_profile.py --data data/push_t_play --at start --rewards progress \
        --progress runs/progress_push_t_demos_turns_any/params \
        --out runs/progress_push_t_demos_turns_any/reward_yaw_profile_at_start.json

Why: turning only the goal frames removes the reward's second optimum in yaw with the T at
the goal position (``eval/results/reward_yaw_profile_turns.json``) but not with the T at the
start's position (``eval/results/reward_yaw_profile_turns_at_start.json``: a trap on 87% of
the table's starts), where a search first turns the T. This ranks the goal's yaw first
wherever the T is. It is more pose supervision than the goal-only variant: the frames come
from the dataset's ``qpos`` and the simulator's renderer, and a table row with it must say so.
"""

import dataclasses
from pathlib import Path

from wpjax.config import load_config

TURNS = load_config(Path(__file__).with_name("progress_push_t_demos_turns.py"))

CONFIG = dataclasses.replace(TURNS, model=dataclasses.replace(TURNS.model, turn_at="any"))
