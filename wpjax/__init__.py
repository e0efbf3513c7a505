"""wpjax: WorldPlanner in JAX.

Plan robot pushing tasks with Monte Carlo Tree Search and a zeroth-order (CEM) MPC inside a
learned, action-conditioned diffusion world model trained on unstructured play data. A MuJoCo
MJX pusher scene stands in for the robot: it generates the play data and is the ground truth
every plan is checked against.
"""

from wpjax import _xla

_xla.configure()

__version__ = "0.1.0"
