r"""Play action prior on push-cubes play data, 64×64: push-T's prior
(``prior_push_t.py``) with the colour keys of this scene.

    python -m wpjax.data.generate --scene push_cubes --hours 4 --resolution 64 \
        --out data/push_cubes_play
    python train/prior.py --config configs/prior_push_cubes.py \
        --data data/push_cubes_play --out runs/prior_push_cubes

The observation reads the area, centroid and second moments of each key colour off the frames
(``PriorNetConfig.colour_keys``). push-T's keys are the pusher and the T; here they are the
pusher and the three cubes (red, green, yellow; ``wpjax.sim.scenes``). push-T's T key would
half-count the red cube (RGB distance 0.14 at a tolerance of 0.25) and miss the other two.
Model, optimiser and budget are push-T's.
"""

import dataclasses
from pathlib import Path

from wpjax.config import load_config
from wpjax.sim.scenes import OBJECT_COLOURS, PUSHER

PUSH_T = load_config(Path(__file__).with_name("prior_push_t.py"))
KEYS = (PUSHER, *(OBJECT_COLOURS[f"cube_{c}"] for c in ("red", "green", "yellow")))

CONFIG = dataclasses.replace(PUSH_T, model=dataclasses.replace(
    PUSH_T.model, net=dataclasses.replace(PUSH_T.model.net, colour_keys=sum(KEYS, ()))))
