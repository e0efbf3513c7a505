"""The oracle planner's budgets, the configs they make, and its progress printer.

One place for the settings shared by the oracle evaluation (``eval/oracle_push_t.py``) and the
demonstrator (:mod:`wpjax.baselines.demos`), which run the same MCTS + CEM-MPC on the true
push-T simulator (:func:`wpjax.planning.oracle_loop.run_oracle`). Why these defaults: see the
docstring of ``eval/oracle_push_t.py``.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

from wpjax.planning.cem import CEMConfig
from wpjax.planning.mcts import MCTSConfig
from wpjax.planning.oracle import OracleConfig
from wpjax.planning.runner import RunnerConfig


@dataclasses.dataclass(frozen=True)
class PlannerBudgets:
    """Search, tracking and closed-loop budgets of MCTS + CEM-MPC, whatever the model (each is
    a command-line flag, see ``HELP``); :func:`planner_configs` turns them into configs."""

    children: int = 8
    expansions: int = 48
    iterations: int | None = None
    sim_rollouts: int = 2
    sim_horizon: int = 2
    ucb_c: float = 0.5
    max_depth: int = 12
    min_visits: int = 0
    fast: bool = True
    answer: str = "path_return"
    mpc_window: int = 4
    mpc_knots: int = 2
    mpc_samples: int = 16
    mpc_zero_mean: int = 4
    mpc_elites: int = 4
    mpc_iterations: int = 3
    mpc_sigma: float = 0.05
    mpc_sigma_min: float = 0.005
    max_steps: int = 300
    exec_steps: int = 2
    replan_threshold: float = 0.03
    max_replans: int = 9


@dataclasses.dataclass(frozen=True)
class OracleBudgets(PlannerBudgets):
    """:class:`PlannerBudgets` plus the oracle's random chunk prior."""

    chunk_steps: int = 8
    prior_knots: int = 3
    toward_prob: float = 0.6


HELP = {
    "children": "MCTS K, chunks per expansion",
    "expansions": "MCTS E, expansions per plan (tree of 1 + E*K nodes)",
    "iterations": "MCTS iterations (default: --expansions)",
    "sim_rollouts": "MCTS M_sim rollouts per simulation",
    "sim_horizon": "MCTS H_sim chunks per rollout",
    "ucb_c": "UCB1 exploration constant on normalised values",
    "max_depth": "deepest node in chunks (also the plan buffer length)",
    "min_visits": "n_min of the answer node",
    "fast": "MCTS simulate_all_children (score every new child at once)",
    "answer": "answer node ranking: path_return or mean",
    "chunk_steps": "T_chunk, control steps per prior chunk",
    "prior_knots": "velocity knots per prior chunk",
    "toward_prob": "probability a prior chunk heads at the T",
    "mpc_window": "MPC window W (steps)",
    "mpc_knots": "MPC spline knots over the window",
    "mpc_samples": "MPC K samples",
    "mpc_zero_mean": "MPC K' zero-mean samples",
    "mpc_elites": "MPC elites",
    "mpc_iterations": "MPC N_MPC iterations",
    "mpc_sigma": "MPC initial / zero-mean std (m/s)",
    "mpc_sigma_min": "MPC std floor (m/s)",
    "max_steps": "episode step budget (0.18 s each)",
    "exec_steps": "h_exec, steps executed per MPC update",
    "replan_threshold": "d_max, drift that ends a plan early (oracle: m; agent: RMS image "
    "difference in [0, 1] units)",
    "max_replans": "plans after the first",
}

DEFAULT_BUDGETS = OracleBudgets()
"""The budgets of the committed oracle evaluation."""

TINY_BUDGETS = OracleBudgets(
    children=3, expansions=3, sim_rollouts=1, sim_horizon=1, max_depth=3, chunk_steps=4,
    prior_knots=2, mpc_samples=4, mpc_zero_mean=0, mpc_elites=2, mpc_iterations=1,
    max_steps=16, max_replans=1,
)  # fmt: skip
"""CPU-check sizes (``--tiny``)."""


def planner_configs(b: PlannerBudgets, action_limit: float) -> tuple[MCTSConfig, RunnerConfig]:
    """The MCTS and closed-loop (CEM included) settings of ``b``.

    Args:
        b: the budgets.
        action_limit: the scene's per-component action limit (m/s), for the MPC.

    Raises:
        ValueError: from the configs' own checks, for inconsistent budgets.
    """
    mcts = MCTSConfig(
        num_children=b.children, num_expansions=b.expansions,
        max_iterations=b.expansions if b.iterations is None else b.iterations,
        num_sim_rollouts=b.sim_rollouts, sim_horizon=b.sim_horizon, ucb_c=b.ucb_c,
        min_visits=b.min_visits, simulate_all_children=b.fast, max_depth=b.max_depth,
        max_plan_chunks=b.max_depth, answer=b.answer,
    )  # fmt: skip
    cem = CEMConfig(
        window=b.mpc_window, num_knots=b.mpc_knots, num_samples=b.mpc_samples,
        num_zero_mean=b.mpc_zero_mean, num_elites=b.mpc_elites, num_iterations=b.mpc_iterations,
        sigma_init=b.mpc_sigma, sigma_min=b.mpc_sigma_min, action_limit=action_limit,
    )  # fmt: skip
    runner = RunnerConfig(max_steps=b.max_steps, exec_steps=b.exec_steps,
                          replan_threshold=b.replan_threshold, max_replans=b.max_replans, cem=cem)
    return mcts, runner


def oracle_configs(
    b: OracleBudgets,
    action_limit: float,
    stop_pos_m: float | None = None,
    stop_yaw_rad: float = 0.3,
) -> tuple[MCTSConfig, RunnerConfig, OracleConfig]:
    """The MCTS, closed-loop and oracle settings of ``b``.

    Args:
        b: the budgets.
        action_limit: the scene's per-component action limit (m/s), for the MPC.
        stop_pos_m: end an episode once the T is within this distance (and ``stop_yaw_rad``);
            ``None`` runs the whole step budget.
        stop_yaw_rad: the yaw bound of that stop.

    Raises:
        ValueError: from the configs' own checks, for inconsistent budgets.
    """
    mcts, runner = planner_configs(b, action_limit)
    oracle = OracleConfig(chunk_steps=b.chunk_steps, prior_knots=b.prior_knots,
                          toward_prob=b.toward_prob, stop_pos_m=stop_pos_m,
                          stop_yaw_rad=stop_yaw_rad)  # fmt: skip
    return mcts, runner, oracle


def add_budget_flags(
    p: argparse.ArgumentParser,
    defaults: PlannerBudgets = DEFAULT_BUDGETS,
    tiny: PlannerBudgets = TINY_BUDGETS,
) -> None:
    """Adds one ``--flag`` per field of ``defaults`` (default ``None``: take it from
    :func:`budgets_from_args`); the help shows the default and the ``--tiny`` value."""
    for f in dataclasses.fields(defaults):
        default = getattr(defaults, f.name)
        flag = "--" + f.name.replace("_", "-")
        help_ = f"{HELP[f.name]} (default {default}, tiny {getattr(tiny, f.name)})"
        if isinstance(default, bool):
            p.add_argument(flag, action=argparse.BooleanOptionalAction, default=None, help=help_)
        elif f.name == "answer":
            p.add_argument(flag, choices=("path_return", "mean"), default=None, help=help_)
        else:
            typ = int if f.name == "iterations" else type(default)
            p.add_argument(flag, type=typ, default=None, help=help_)


def budgets_from_args(
    args: argparse.Namespace,
    tiny: bool = False,
    defaults: PlannerBudgets = DEFAULT_BUDGETS,
    tiny_budgets: PlannerBudgets = TINY_BUDGETS,
) -> PlannerBudgets:
    """The budgets of the flags of :func:`add_budget_flags`, over the default or tiny ones."""
    base = tiny_budgets if tiny else defaults
    over = {
        f.name: getattr(args, f.name)
        for f in dataclasses.fields(base)
        if getattr(args, f.name, None) is not None
    }
    return dataclasses.replace(base, **over)


class Progress:
    """Prints how far the oracle's plan segments have got (a ``run_oracle`` ``progress_fn``).

    ``run_oracle`` compiles once per ``progress_fn`` object, so one instance can serve several
    calls: :meth:`start` resets it before each.
    """

    def __init__(self, every_s: float = 10.0):
        self.every, self.total, self.t0 = every_s, 0, None

    def start(self, total_steps: int) -> None:
        """Starts counting toward ``total_steps`` executed steps (all episodes together)."""
        self.total, self.steps, self.segments = total_steps, 0, 0
        self.t0 = self.last = time.perf_counter()

    def __call__(self, segment, steps) -> None:
        if self.t0 is None:
            return
        self.segments += 1
        self.steps += int(steps)
        now = time.perf_counter()
        if now - self.last >= self.every:
            self.last = now
            frac = min(self.steps / max(self.total, 1), 1.0)
            eta = (now - self.t0) * (1 - frac) / frac if frac > 0 else float("nan")
            print(
                f"  {self.segments} plan segments, steps {self.steps}/{self.total} "
                f"({100 * frac:.0f}% of the budget), {now - self.t0:.0f} s, "
                f"ETA ~{eta:.0f} s (upper bound)",
                flush=True,
            )
