"""MCTS against independent implementations.

1. ``reference_mcts`` (plain Python, dict tree, float64) on a stochastic toy, with the same
   keys: tree statistics, structure, stored chunks/states and the chosen plan must be identical.
2. ``mctx.search`` with a UCB1 selection function on a deterministic toy with ``H_sim = 0``: the
   two trees' visit counts and values must match node for node (what is compared: the
   bookkeeping of descent, expansion and backup; the selection rule is the same function of the
   statistics on both sides, written once for each tree layout).
3. ``mctx.muzero_policy`` (its own pUCT) on a deterministic bandit: the same best first action.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from reference_mcts import reference_best_node, reference_path, reference_search

from wpjax.planning import MCTSConfig, PlanningProblem, extract_plan, search

T_CHUNK = 2


def _noisy_step(noise, state, action, key):
    x = state["x"] + 0.3 * action + noise * jax.random.normal(key, (2,))
    return {"x": x, "t": state["t"] + 1}, x


def _noisy_prior(_, state, key, num):
    base = jax.random.normal(key, (num, T_CHUNK, 2))
    return 0.6 * base - 0.2 * state["x"]


def _sq_reward(_, frames, actions, goal):
    return -jnp.sum((frames - goal) ** 2, axis=-1) - 0.01 * jnp.sum(actions**2, axis=-1)


def stochastic_problem() -> PlanningProblem:
    return PlanningProblem(
        step_fn=_noisy_step,
        prior_fn=_noisy_prior,
        reward_fn=_sq_reward,
        model_params=jnp.float32(0.1),
        goal=jnp.array([1.0, -0.5]),
        root_state={"x": jnp.array([0.2, 0.1]), "t": jnp.int32(0)},
    )


def _compare(problem, config, key):
    tree, info = search(problem, config, key)
    tree, info = jax.device_get((tree, info))
    ref, ref_iters = reference_search(problem, config, key)
    assert int(info.iterations) == ref_iters
    assert int(tree.num_nodes) == len(ref)
    n = len(ref)
    ids = sorted(ref)
    assert ids == list(range(n))
    np.testing.assert_array_equal(tree.parent[:n], [ref[i]["parent"] for i in ids])
    np.testing.assert_array_equal(tree.depth[:n], [ref[i]["depth"] for i in ids])
    np.testing.assert_array_equal(tree.visits[:n], [ref[i]["visits"] for i in ids])
    np.testing.assert_array_equal(tree.num_sims[:n], [ref[i]["sims"] for i in ids])
    np.testing.assert_allclose(
        tree.value_sum[:n], [ref[i]["value_sum"] for i in ids], rtol=1e-5, atol=1e-4
    )
    np.testing.assert_allclose(
        tree.path_return[:n], [ref[i]["path_return"] for i in ids], rtol=1e-5, atol=1e-5
    )
    for i in ids:
        kids = ref[i]["children"]
        if kids:
            assert tree.first_child[i] == kids[0]
            np.testing.assert_array_equal(kids, np.arange(kids[0], kids[0] + config.num_children))
        else:
            assert tree.first_child[i] == -1
        if i > 0:
            np.testing.assert_allclose(tree.action[i], ref[i]["action"], rtol=1e-6, atol=1e-6)
            np.testing.assert_allclose(tree.state["x"][i], ref[i]["state"]["x"], atol=1e-5)
            np.testing.assert_allclose(tree.frames[i], ref[i]["frames"], atol=1e-5)
    # unused slots stay empty
    assert np.all(tree.visits[n:] == 0) and np.all(tree.parent[n:] == -1)
    best = reference_best_node(ref, config.min_visits)
    assert int(info.best_node) == best
    plan = extract_plan(tree, info.best_node, config.plan_chunks)
    path = reference_path(ref, best)
    np.testing.assert_array_equal(plan.nodes[: len(path)], path)
    assert int(plan.num_chunks) == len(path)
    return tree, info


@pytest.mark.parametrize(
    "config",
    [
        MCTSConfig(
            num_children=3,
            num_expansions=10,
            max_iterations=30,
            num_sim_rollouts=2,
            sim_horizon=2,
            ucb_c=0.5,
        ),
        # fast variant; the tree fills up and depth 2 is the limit, so leaves get re-simulated
        MCTSConfig(
            num_children=3,
            num_expansions=5,
            max_iterations=10,
            num_sim_rollouts=2,
            sim_horizon=1,
            ucb_c=0.3,
            simulate_all_children=True,
            max_depth=3,
        ),
        # literal (rollout-only) score, raw averages, n_min = 2
        MCTSConfig(
            num_children=2,
            num_expansions=6,
            max_iterations=14,
            num_sim_rollouts=1,
            sim_horizon=2,
            ucb_c=2.0,
            return_from_root=False,
            normalize_values=False,
            min_visits=2,
        ),
    ],
    ids=["default", "fast-depth-limited", "rollout-score-raw"],
)
def test_matches_reference(config):
    _compare(stochastic_problem(), config, jax.random.key(3))


def test_early_stop_matches_reference():
    problem = stochastic_problem()
    base = MCTSConfig(
        num_children=3,
        num_expansions=8,
        max_iterations=20,
        num_sim_rollouts=2,
        sim_horizon=1,
        min_visits=1,
    )
    tree, _ = search(problem, base, jax.random.key(5))
    ok = (np.arange(base.capacity) > 0) & (np.asarray(tree.visits) > 1)
    means = np.asarray(tree.mean_value())[ok]
    target = float(np.sort(means)[-2])  # reached before the end of the full search
    config = MCTSConfig(**{**base.__dict__, "target_value": target})
    _, info = _compare(problem, config, jax.random.key(5))
    assert bool(info.stopped_early) and int(info.iterations) < config.max_iterations


# --- mctx cross-checks --------------------------------------------------------------------

K_ARMS = 3


def _det_step(_, state, action, key):
    x = state + 0.25 * action
    return x, x


def _det_prior(_, state, key, num):
    phase = 0.7 * jnp.sin(3.0 * state[0] + 2.0 * state[1])
    ang = 2 * jnp.pi * jnp.arange(num) / num + phase  # [num]
    d = jnp.stack([jnp.cos(ang), jnp.sin(ang)], -1)  # [num, 2]
    return jnp.broadcast_to(d[:, None, :], (num, T_CHUNK, 2))


def _dist_reward(_, frames, actions, goal):
    return -jnp.linalg.norm(frames - goal, axis=-1)


def _det_problem() -> PlanningProblem:
    return PlanningProblem(
        step_fn=_det_step,
        prior_fn=_det_prior,
        reward_fn=_dist_reward,
        goal=jnp.array([0.9, 0.4]),
        root_state=jnp.array([0.0, 0.0]),
    )


def _mctx_recurrent(problem):
    import mctx

    def recurrent_fn(params, key, action, embedding):
        def one(a, x, g):
            chunk = problem.prior_fn(None, x, key, K_ARMS)[a]  # [T, A]
            s, frames = x, []
            for t in range(T_CHUNK):
                s, f = problem.step_fn(None, s, chunk[t], key)
                frames.append(f)
            r = problem.reward_fn(None, jnp.stack(frames), chunk, problem.goal).sum()
            return s, g + r, r

        x, g = embedding
        s, g2, r = jax.vmap(one)(action, x, g)
        out = mctx.RecurrentFnOutput(
            reward=r,
            discount=jnp.ones_like(r),
            prior_logits=jnp.zeros((r.shape[0], K_ARMS)),
            value=jnp.zeros_like(r),
        )
        return out, (s, g2)

    return recurrent_fn


def _mctx_ucb1(c):
    def select(key, tree, node, depth=None):
        g = tree.embeddings[1]  # [N] path return from the root
        q = g[node] + tree.qvalues(node)  # [K] averages in the from-root frame
        seen = tree.node_visits > 0
        lo = jnp.min(jnp.where(seen, g, jnp.inf))
        hi = jnp.max(jnp.where(seen, g, -jnp.inf))
        qn = jnp.where(hi > lo, (q - lo) / jnp.where(hi > lo, hi - lo, 1.0), 0.0)
        n = tree.children_visits[node]
        big_n = jnp.maximum(tree.node_visits[node], 1).astype(jnp.float32)
        score = jnp.where(n > 0, qn + c * jnp.sqrt(jnp.log(big_n) / jnp.maximum(n, 1)), jnp.inf)
        return jnp.argmax(score).astype(jnp.int32)

    return select


def test_tree_matches_mctx_search_with_ucb1():
    mctx = pytest.importorskip("mctx")
    problem = _det_problem()
    iters = 24
    config = MCTSConfig(
        num_children=K_ARMS,
        num_expansions=iters,
        max_iterations=iters,
        num_sim_rollouts=1,
        sim_horizon=0,
        ucb_c=0.8,
    )
    tree, _ = jax.device_get(search(problem, config, jax.random.key(0)))

    root = mctx.RootFnOutput(
        prior_logits=jnp.zeros((1, K_ARMS)),
        value=jnp.zeros(1),
        embedding=(problem.root_state[None], jnp.zeros(1)),
    )
    sel = _mctx_ucb1(config.ucb_c)
    mt = mctx.search(
        params=None,
        rng_key=jax.random.key(1),
        root=root,
        recurrent_fn=_mctx_recurrent(problem),
        root_action_selection_fn=sel,
        interior_action_selection_fn=sel,
        num_simulations=iters - 1,
    )
    mt = jax.device_get(mt)

    def ours_path(i):
        path = []
        while i > 0:
            p = tree.parent[i]
            path.append(int(i - tree.first_child[p]))
            i = p
        return tuple(path[::-1])

    def mctx_path(i):
        path = []
        while i > 0:
            path.append(int(mt.action_from_parent[0, i]))
            i = int(mt.parents[0, i])
        return tuple(path[::-1])

    ours = {ours_path(i): i for i in range(int(tree.num_nodes)) if tree.visits[i] > 0}
    theirs = {mctx_path(i): i for i in range(iters) if mt.node_visits[0, i] > 0}
    assert set(ours) == set(theirs)
    assert max(len(p) for p in ours) >= 3  # a real tree, not a bandit
    for path, i in ours.items():
        j = theirs[path]
        assert tree.visits[i] == mt.node_visits[0, j], path
        ours_mean = tree.value_sum[i] / tree.visits[i]
        theirs_mean = tree.path_return[i] + mt.node_values[0, j]  # mctx values are node-relative
        np.testing.assert_allclose(ours_mean, theirs_mean, rtol=1e-5, atol=1e-5)


def test_best_first_action_matches_mctx_muzero_on_bandit():
    mctx = pytest.importorskip("mctx")
    problem = _det_problem()
    config = MCTSConfig(
        num_children=K_ARMS,
        num_expansions=1,
        max_iterations=32,
        num_sim_rollouts=1,
        sim_horizon=0,
        max_depth=1,
        min_visits=0,
    )
    p = jax.device_get(extract_plan(*_search_best(problem, config), config.plan_chunks))
    ours = int(p.nodes[0]) - 1  # children block of the root starts at node 1

    root = mctx.RootFnOutput(
        prior_logits=jnp.zeros((1, K_ARMS)),
        value=jnp.zeros(1),
        embedding=(problem.root_state[None], jnp.zeros(1)),
    )
    out = mctx.muzero_policy(
        params=None,
        rng_key=jax.random.key(0),
        root=root,
        recurrent_fn=_mctx_recurrent(problem),
        num_simulations=32,
        max_depth=1,
        temperature=0.0,
    )
    # ground truth: the arm with the largest one-chunk return
    chunks = _det_prior(None, problem.root_state, None, K_ARMS)
    returns = [
        float(
            _dist_reward(None, problem.root_state + 0.25 * jnp.cumsum(c, 0), c, problem.goal).sum()
        )
        for c in chunks
    ]
    assert ours == int(np.argmax(returns)) == int(out.action[0])
    assert not math.isclose(sorted(returns)[-1], sorted(returns)[-2])


def _search_best(problem, config):
    tree, info = search(problem, config, jax.random.key(0))
    return tree, info.best_node
