"""The tiny push-T play dataset that several test modules share (``play_push_t16`` in
conftest.py): generating it compiles the simulator and the play policy, the slow part."""

from wpjax.data.generate import generate_play

STEPS, ENVS, SEED, RESOLUTION = 24, 2, 3, 16  # 2 episodes: one trained on, one held out
HOURS = STEPS * ENVS * 0.18 / 3600


def generate(path, chunk=STEPS):
    """Writes the dataset to ``path`` (``chunk`` steps per jitted call); returns its path."""
    return generate_play("push_t", path, hours=HOURS, seed=SEED, envs=ENVS, chunk=chunk,
                         scene_overrides={"resolution": RESOLUTION}, progress=False)  # fmt: skip
