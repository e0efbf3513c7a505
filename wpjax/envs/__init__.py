"""Environments: Gymnasium views of the wpjax scenes, and other packages' environments for the
closed-loop runner (``pip install 'wpjax[gym]'``).

Importing this package registers ``wpjax/PushT-v0``, ``wpjax/PushCubes-v0`` and
``wpjax/PushChain-v0`` (see :mod:`wpjax.envs.gym`; ``gym.make("wpjax.envs:wpjax/PushT-v0")``
imports it for you). :mod:`wpjax.envs.external` turns any environment with reset / step /
render into the runner's :class:`~wpjax.planning.Environment` and records play data in it.
"""

from wpjax.envs.external import (
    External,
    ExternalBatch,
    ExternalState,
    collect_play,
    position_actions,
    render_frames,
)
from wpjax.envs.gym import SCENE_IDS, SceneEnv, register_all

register_all()

__all__ = ["SCENE_IDS", "External", "ExternalBatch", "ExternalState", "SceneEnv", "collect_play",
           "position_actions", "register_all", "render_frames"]
