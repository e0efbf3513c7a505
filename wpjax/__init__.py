"""wpjax: WorldPlanner in JAX.

Plan robot pushing tasks with Monte Carlo Tree Search and a zeroth-order (CEM) MPC inside a
learned, action-conditioned diffusion world model trained on unstructured play data. A MuJoCo
MJX pusher scene stands in for the robot: it generates the play data and is the ground truth
every plan is checked against.
"""

from wpjax import _xla

_xla.configure()

__version__ = "0.1.0"

# Sub-packages load on first use (``wpjax.sim`` imports MuJoCo, ``wpjax.nn`` Flax), so
# ``import wpjax`` stays cheap and sets the XLA flags before anything starts JAX.
_SUBMODULES = ("sim", "data", "diffusion", "nn", "planning", "world_model", "prior", "rewards",
               "baselines", "envs", "config", "checkpoint", "train_loop", "results")


def __getattr__(name):
    if name in _SUBMODULES:
        import importlib

        return importlib.import_module(f"wpjax.{name}")
    raise AttributeError(f"module 'wpjax' has no attribute {name!r}")


def __dir__():
    return sorted([*globals(), *_SUBMODULES])
