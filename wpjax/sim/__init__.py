"""Ground-truth pusher scenes (MJX physics + JAX camera)."""

from wpjax.sim.geometry import Shape, ShapeTable
from wpjax.sim.render import Camera, Renderer
from wpjax.sim.scene import Scene, SimState, make_scene
from wpjax.sim.scenes import SceneConfig

__all__ = ["Camera", "Renderer", "Scene", "SceneConfig", "Shape", "ShapeTable", "SimState",
           "make_scene"]
