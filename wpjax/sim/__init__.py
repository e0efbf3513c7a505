"""Ground-truth pusher scenes (MJX physics + JAX camera).

The scene itself (:class:`Scene`, :class:`SimState`, :func:`make_scene`, in
:mod:`wpjax.sim.scene`) needs MuJoCo and is imported on first use; the scene descriptions,
geometry, camera and metrics (:mod:`~wpjax.sim.scenes`, :mod:`~wpjax.sim.geometry`,
:mod:`~wpjax.sim.render`, :mod:`~wpjax.sim.metrics`) do not, so the rewards, the agent and the
external-environment runner work where MuJoCo is not installed (another package's
environment, a real robot's data).
"""

from wpjax.sim.geometry import Shape, ShapeTable
from wpjax.sim.render import Camera, Renderer
from wpjax.sim.scenes import SceneConfig

_SCENE_NAMES = ("Scene", "SimState", "make_scene")


def is_scene(obj) -> bool:
    """Whether ``obj`` is a :class:`Scene`, without importing MuJoCo to find out (no scene
    exists before :mod:`wpjax.sim.scene` is imported)."""
    import sys

    module = sys.modules.get("wpjax.sim.scene")
    return module is not None and isinstance(obj, module.Scene)


def __getattr__(name: str):
    if name in _SCENE_NAMES:
        from wpjax.sim import scene

        return getattr(scene, name)
    raise AttributeError(f"module 'wpjax.sim' has no attribute {name!r}")


__all__ = ["Camera", "Renderer", "Scene", "SceneConfig", "Shape", "ShapeTable", "SimState",
           "is_scene", "make_scene"]
