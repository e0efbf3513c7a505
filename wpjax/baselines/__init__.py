"""Behaviour-cloning baselines trained on goal-directed demonstrations, and the demonstrator.

- :mod:`wpjax.baselines.demos`: oracle demonstrations (MCTS + CEM-MPC on the true simulator),
  ``python -m wpjax.baselines.demos``.
- :mod:`wpjax.baselines.diffusion_policy`: image Diffusion Policy on the shared EDM code.
- :mod:`wpjax.baselines.act`: ACT, a CVAE transformer with action chunks (and temporal
  ensembling).
- :mod:`wpjax.baselines.rollout`: the policy contract, the registry of policy loaders and the
  closed-loop evaluation on the true simulator (``eval/baselines_push_t.py``).

Import the sub-module you need; this package imports none of them, so it stays cheap.
"""
