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
Model and optimiser are push-T's. Training stops at 8,000 steps (the cosine schedule with
it) instead of 20,000: in runs 2, 3 and 4 on push-cubes (H200, H200, H100, December 2026)
the held-out loss was lowest at step 5,000 (0.4915, 0.4915, 0.4841), rose from step 7,000
(0.4923 in run 4) and reached 0.59 at step 17,000, so the last 12,000 steps only took GPU time
from the world model that trains beside it (``scripts/gpu_jobs.sh models``) and delayed the
evaluation after it by about 40 s. ``train.keep_best`` still exports the step of the lowest
held-out loss.
"""

import dataclasses
from pathlib import Path

from wpjax.config import load_config
from wpjax.sim.scenes import OBJECT_COLOURS, PUSHER

PUSH_T = load_config(Path(__file__).with_name("prior_push_t.py"))
KEYS = (PUSHER, *(OBJECT_COLOURS[f"cube_{c}"] for c in ("red", "green", "yellow")))

CONFIG = dataclasses.replace(
    PUSH_T,
    model=dataclasses.replace(
        PUSH_T.model, net=dataclasses.replace(PUSH_T.model.net, colour_keys=sum(KEYS, ()))),
    train=dataclasses.replace(PUSH_T.train, steps=8_000),
)  # fmt: skip
