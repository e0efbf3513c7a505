"""A plain-Python MCTS over a dictionary tree, the reference for ``wpjax.planning.mcts``.

It implements the algorithm described in ``wpjax/planning/mcts.py`` with Python control flow,
float64 statistics and a dict of nodes. It calls the problem's pure functions one at a time
(no ``vmap``, no ``scan``: a Python loop over steps) and derives its keys with the schedule that
module documents, so both see the same samples. Node ids are handed out in the same order as
the array tree's slots (root 0, expansion ``e`` owns ``1 + e·K … K + e·K``), so statistics can
be compared id by id.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import numpy as np


def _rollout(problem: Any, state: Any, actions: np.ndarray, key: jax.Array) -> tuple[Any, list]:
    keys = jax.random.split(key, actions.shape[0])
    frames = []
    for t in range(actions.shape[0]):
        state, frame = problem.step_fn(problem.model_params, state, actions[t], keys[t])
        frames.append(frame)
    return state, frames


def _stack(frames: list) -> Any:
    return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *frames)


def _simulate(problem: Any, config: Any, state: Any, key: jax.Array) -> float:
    if config.sim_horizon == 0:
        return 0.0
    best = -math.inf
    for k_roll in jax.random.split(key, config.num_sim_rollouts):
        s, frames, actions = state, [], []
        for k_chunk in jax.random.split(k_roll, config.sim_horizon):
            k_prior, k_dyn = jax.random.split(k_chunk)
            chunk = np.asarray(problem.prior_fn(problem.prior_params, s, k_prior, 1))[0]
            s, f = _rollout(problem, s, chunk, k_dyn)
            frames += f
            actions.append(chunk)
        r = np.asarray(
            problem.reward_fn(
                problem.reward_params, _stack(frames), np.concatenate(actions), problem.goal
            ),
            np.float64,
        )
        best = max(best, float(np.max(np.cumsum(r))))
    return best


def reference_search(problem: Any, config: Any, key: jax.Array) -> tuple[dict, int]:
    """Run the reference search.

    Args:
        problem: a ``PlanningProblem``.
        config: an ``MCTSConfig``.
        key: PRNG key.

    Returns:
        ``(nodes, iterations)``: ``nodes[id]`` is a dict with ``parent``, ``depth``,
        ``children`` (list of ids), ``visits``, ``value_sum``, ``sims``, ``path_return``,
        ``state``, ``action`` and ``frames``.
    """
    k_num = config.num_children
    exp_key, sim_key = jax.random.split(key)
    nodes = {
        0: dict(
            parent=-1,
            depth=0,
            children=[],
            visits=0,
            value_sum=0.0,
            sims=0,
            path_return=0.0,
            state=problem.root_state,
            action=None,
            frames=None,
        )
    }
    lo, hi = math.inf, -math.inf
    expansions = 0
    max_depth = config.max_depth if config.max_depth is not None else math.inf
    it = 0
    while it < config.max_iterations:
        # Selection.
        node = 0
        while nodes[node]["children"]:
            parent_visits = nodes[node]["visits"]
            best, best_score = None, -math.inf
            for c in nodes[node]["children"]:
                n = nodes[c]["visits"]
                if n == 0:
                    score = math.inf
                else:
                    q = nodes[c]["value_sum"] / n
                    if config.normalize_values:
                        q = (q - lo) / (hi - lo) if hi > lo else 0.0
                    score = q + config.ucb_c * math.sqrt(math.log(max(parent_visits, 1)) / n)
                if score > best_score:
                    best, best_score = c, score
            node = best
        leaf = nodes[node]
        # Expansion.
        expand = (
            leaf["visits"] > 0 and expansions < config.num_expansions and leaf["depth"] < max_depth
        )
        if expand:
            k_prior, k_dyn = jax.random.split(jax.random.fold_in(exp_key, expansions))
            chunks = np.asarray(
                problem.prior_fn(problem.prior_params, leaf["state"], k_prior, k_num)
            )
            for j, kd in enumerate(jax.random.split(k_dyn, k_num)):
                s, frames = _rollout(problem, leaf["state"], chunks[j], kd)
                frames = _stack(frames)
                r = np.asarray(
                    problem.reward_fn(problem.reward_params, frames, chunks[j], problem.goal),
                    np.float64,
                )
                cid = 1 + expansions * k_num + j
                nodes[cid] = dict(
                    parent=node,
                    depth=leaf["depth"] + 1,
                    children=[],
                    visits=0,
                    value_sum=0.0,
                    sims=0,
                    path_return=leaf["path_return"] + r.sum(),
                    state=s,
                    action=chunks[j],
                    frames=frames,
                )
                leaf["children"].append(cid)
            expansions += 1
        # Simulation.
        k_it = jax.random.fold_in(sim_key, it)
        first = leaf["children"][0] if expand else node
        if config.simulate_all_children:
            targets = list(leaf["children"]) if expand else [node] * k_num
            sim_keys = list(jax.random.split(k_it, k_num))
        else:
            targets, sim_keys = [first], [k_it]
        scores = []
        for t, kk in zip(targets, sim_keys, strict=True):
            g = nodes[t]["path_return"] if config.return_from_root else 0.0
            scores.append(g + _simulate(problem, config, nodes[t]["state"], kk))
        # Backup.
        for t, s in zip(targets, scores, strict=True):
            nodes[t]["visits"] += 1
            nodes[t]["sims"] += 1
            nodes[t]["value_sum"] += s
            lo, hi = min(lo, s), max(hi, s)
        up = nodes[targets[0]]["parent"]
        while up >= 0:
            nodes[up]["visits"] += len(targets)
            nodes[up]["value_sum"] += sum(scores)
            up = nodes[up]["parent"]
        it += 1
        # Early stop.
        if any(
            i > 0
            and v["visits"] > config.min_visits
            and v["value_sum"] / v["visits"] >= config.target_value
            for i, v in nodes.items()
        ):
            break
    return nodes, it


def reference_best_node(nodes: dict, min_visits: int) -> int:
    """The answer: largest average among non-root nodes with ``n > min_visits`` (fallbacks)."""
    for ok in (lambda v: v["visits"] > min_visits, lambda v: v["visits"] > 0):
        cands = [(v["value_sum"] / v["visits"], -i, i) for i, v in nodes.items() if i > 0 and ok(v)]
        if cands:
            return max(cands)[2]
    return 0


def reference_path(nodes: dict, node: int) -> list[int]:
    """Node ids from the root (excluded) to ``node``."""
    path = []
    while node > 0:
        path.append(node)
        node = nodes[node]["parent"]
    return path[::-1]
