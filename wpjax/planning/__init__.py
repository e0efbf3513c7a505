"""Planners: array-tree MCTS, spline CEM-MPC and the closed-loop runner.

Planners import no model: they take pure functions and their parameters
(:class:`PlanningProblem`, :class:`TrackingProblem`, :class:`Environment`), so the same code
plans in a toy, in the true simulator and in a learned world model.
"""

from wpjax.planning.cem import (
    CEMConfig,
    CEMResult,
    TrackingProblem,
    predictive_sampling_config,
    squared_distance,
    track,
)
from wpjax.planning.mcts import (
    MCTSConfig,
    Plan,
    SearchInfo,
    best_node,
    extract_plan,
    plan,
    search,
)
from wpjax.planning.runner import Environment, Episode, RunnerConfig, run_episode
from wpjax.planning.splines import fit_knots, interpolate, knot_times, spline_basis
from wpjax.planning.tree import (
    PlanningProblem,
    Tree,
    problem_in_axes,
    rollout,
    select_leaf,
    ucb_scores,
)

__all__ = [
    "CEMConfig",
    "CEMResult",
    "Environment",
    "Episode",
    "MCTSConfig",
    "Plan",
    "PlanningProblem",
    "RunnerConfig",
    "SearchInfo",
    "TrackingProblem",
    "Tree",
    "best_node",
    "extract_plan",
    "fit_knots",
    "interpolate",
    "knot_times",
    "plan",
    "predictive_sampling_config",
    "problem_in_axes",
    "rollout",
    "run_episode",
    "search",
    "select_leaf",
    "spline_basis",
    "squared_distance",
    "track",
    "ucb_scores",
]
