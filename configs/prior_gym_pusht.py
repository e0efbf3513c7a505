r"""Play action prior on gym-pusht play data (LeRobot's pymunk Push-T), 64×64: push-T's prior
(``prior_push_t.py``) with the colour keys of gym-pusht's frames.

    python eval/pusht_external.py collect --out data/gym_pusht_play --episodes 300
    python train/prior.py --config configs/prior_gym_pusht.py \
        --data data/gym_pusht_play --out runs/prior_gym_pusht

The observation reads the area, centroid and second moments of each key colour off the frames
(``PriorNetConfig.colour_keys``). gym-pusht draws its T LightSlateGray and its agent RoyalBlue,
and pymunk fills both lighter than their outlines; resized from gym-pusht's 96 px to 64 (as
``eval/pusht_external.py`` does), the T's fill is RGB (0.56, 0.64, 0.72) and the agent's
pixels have a median of (0.37, 0.53, 0.96) (measured on the first frames of reset seeds 0-19).
push-T's keys miss both: its T key (red) weighs 0 pixels of these frames and its pusher key
2.3 a frame, against 95 and 6 for the keys here. Neither key reaches the LightGreen goal zone
(RGB distance 0.33 from the T's at a tolerance of 0.25) or the light grey walls. Model,
optimiser and budget are push-T's.
"""

import dataclasses
from pathlib import Path

from wpjax.config import load_config

PUSH_T = load_config(Path(__file__).with_name("prior_push_t.py"))
AGENT = (0.37, 0.53, 0.96)  # gym-pusht's RoyalBlue agent, as rendered and resized
TEE = (0.56, 0.64, 0.72)  # its LightSlateGray T's fill

CONFIG = dataclasses.replace(PUSH_T, model=dataclasses.replace(
    PUSH_T.model, net=dataclasses.replace(PUSH_T.model.net, colour_keys=AGENT + TEE)))
