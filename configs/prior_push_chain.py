r"""Play action prior on push-chain play data, 64×64: push-T's prior
(``prior_push_t.py``) with the colour keys of this scene.

    python -m wpjax.data.generate --scene push_chain --hours 4 --resolution 64 \
        --out data/push_chain_play
    python train/prior.py --config configs/prior_push_chain.py \
        --data data/push_chain_play --out runs/prior_push_chain

The observation reads the area, centroid and second moments of each key colour off the frames
(``PriorNetConfig.colour_keys``): here the pusher and the chain (``wpjax.sim.scenes``) instead
of push-T's pusher and T, which the chain's purple does not match. The chain's moments give its
centre and spread, not its shape; the conv encoder sees the rest. Model, optimiser and budget
are push-T's.
"""

import dataclasses
from pathlib import Path

from wpjax.config import load_config
from wpjax.sim.scenes import OBJECT_COLOURS, PUSHER

PUSH_T = load_config(Path(__file__).with_name("prior_push_t.py"))
KEYS = (PUSHER, OBJECT_COLOURS["chain"])

CONFIG = dataclasses.replace(PUSH_T, model=dataclasses.replace(
    PUSH_T.model, net=dataclasses.replace(PUSH_T.model.net, colour_keys=sum(KEYS, ()))))
