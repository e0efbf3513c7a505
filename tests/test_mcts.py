"""MCTS: tree invariants, stored states, the point-mass maze, vmap, plan buffers."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wpjax.planning import (
    MCTSConfig,
    PlanningProblem,
    best_node,
    extract_plan,
    plan,
    problem_in_axes,
    rollout,
    search,
)

# --- the point-mass maze ------------------------------------------------------------------
# Kinematic point in [-1, 1]^2, steps of 0.1·clip(a, -1, 1); a step ending inside a wall (or
# outside the box) is cancelled. One wall 0.8 wide sits between the start and the goal, so
# moving straight at the goal ends against its middle, where every move either is blocked or
# increases the distance: greedy one-step search stalls there, 0.46 from the goal.

T_CHUNK = 4
WALLS = jnp.array([[-0.4, 0.14, 0.4, 0.26]])  # [x0, y0, x1, y1]
START, GOAL = jnp.array([0.0, -0.3]), jnp.array([0.0, 0.6])


def _blocked(x):
    inside = (
        (x[0] > WALLS[:, 0]) & (x[0] < WALLS[:, 2]) & (x[1] > WALLS[:, 1]) & (x[1] < WALLS[:, 3])
    )
    return jnp.any(inside) | jnp.any(jnp.abs(x) > 1.0)


def maze_step(_, state, action, key):
    new = state + 0.1 * jnp.clip(action, -1.0, 1.0)
    new = jnp.where(_blocked(new), state, new)
    return new, {"pos": new, "prev": state}


def maze_prior(_, state, key, num):
    """Straight chunks: a uniform heading and a speed in [0.3, 1]."""
    k1, k2 = jax.random.split(key)
    heading = jax.random.uniform(k1, (num,), maxval=2 * jnp.pi)
    speed = jax.random.uniform(k2, (num,), minval=0.3, maxval=1.0)
    d = speed[:, None] * jnp.stack([jnp.cos(heading), jnp.sin(heading)], -1)  # [num, 2]
    return jnp.broadcast_to(d[:, None], (num, T_CHUNK, 2))


def progress_reward(_, frames, actions, goal):
    """Distance to the goal lost in each step (sums telescope to the total progress)."""
    dist = lambda x: jnp.linalg.norm(x - goal, axis=-1)  # noqa: E731
    return dist(frames["prev"]) - dist(frames["pos"])


def maze_problem(start=START, goal=GOAL) -> PlanningProblem:
    return PlanningProblem(
        step_fn=maze_step,
        prior_fn=maze_prior,
        reward_fn=progress_reward,
        goal=goal,
        root_state=start,
    )


MAZE_CONFIG = MCTSConfig(
    num_children=6,
    num_expansions=400,
    max_iterations=2400,
    num_sim_rollouts=4,
    sim_horizon=3,
    ucb_c=0.3,
    max_plan_chunks=24,
)


@jax.jit
def greedy_end(key):
    """One-step greedy search: best of 6 prior chunks by immediate reward, 12 times."""
    problem = maze_problem()

    def body(x, l):
        k = jax.random.fold_in(key, l)
        chunks = maze_prior(None, x, k, MAZE_CONFIG.num_children)
        ends, frames = jax.vmap(lambda c: rollout(maze_step, None, x, c, k))(chunks)
        r = jax.vmap(progress_reward, (None, 0, 0, None))(None, frames, chunks, problem.goal)
        return ends[jnp.argmax(r.sum(-1))], None

    return jax.lax.scan(body, START, jnp.arange(12))[0]


def test_maze_mcts_reaches_goal_where_greedy_fails():
    problem = maze_problem()
    keys = jax.random.split(jax.random.key(0), 4)
    trees, infos = jax.vmap(lambda k: search(problem, MAZE_CONFIG, k))(keys)

    def ends(answer):
        nodes = jax.vmap(lambda t: best_node(t, MAZE_CONFIG.min_visits, answer))(trees)
        plans = jax.vmap(lambda t, n: extract_plan(t, n, MAZE_CONFIG.plan_chunks))(trees, nodes)
        last = jax.vmap(lambda p: p.observations["pos"][p.length - 1])(plans)
        return plans, np.asarray(jnp.linalg.norm(last - GOAL, axis=-1))

    plans, dist = ends("path_return")
    greedy = np.asarray(jnp.linalg.norm(jax.vmap(greedy_end)(keys) - GOAL, axis=-1))
    assert np.all(greedy > 0.4), greedy  # stuck under the wall
    assert np.sum(dist < 0.1) >= 3, dist  # the plan ends at the goal
    # ... by going around the wall: some plan step is beside it
    pos = np.asarray(plans.observations["pos"])
    assert np.any(np.abs(pos[..., 0]) > 0.4)
    # the faithful answer (best average) ends behind the wall, its rollouts reaching the goal
    _, dist_mean = ends("mean")
    assert np.sum(dist_mean < 0.36) >= 3, dist_mean


def test_stored_states_replay_and_plan_buffers():
    """Deterministic maze: every node's stored state/frames are its edge replayed from its parent,
    and the plan's observations are its actions replayed from the root."""
    problem = maze_problem()
    config = MCTSConfig(
        num_children=4,
        num_expansions=12,
        max_iterations=40,
        num_sim_rollouts=2,
        sim_horizon=2,
        max_plan_chunks=6,
        answer="path_return",
    )
    tree, info = jax.device_get(search(problem, config, jax.random.key(1)))
    idx = np.arange(1, int(tree.num_nodes))
    par = tree.parent[idx]
    replay = jax.jit(jax.vmap(lambda s, a: rollout(maze_step, None, s, a, jax.random.key(0))))
    s, f = replay(tree.state[par], tree.action[idx])
    np.testing.assert_allclose(s, tree.state[idx], atol=1e-6)
    np.testing.assert_allclose(f["pos"], tree.frames["pos"][idx], atol=1e-6)
    r = jax.vmap(progress_reward, (None, 0, 0, None))(None, f, tree.action[idx], GOAL)
    np.testing.assert_allclose(tree.path_return[idx], tree.path_return[par] + r.sum(-1), atol=1e-5)
    pl = jax.device_get(plan(problem, config, jax.random.key(1)))
    n = int(pl.length)
    assert n == T_CHUNK * int(pl.num_chunks) and n > 0
    np.testing.assert_array_equal(pl.valid, np.arange(6 * T_CHUNK) < n)
    end, frames = rollout(maze_step, None, START, jnp.asarray(pl.actions[:n]), jax.random.key(0))
    np.testing.assert_allclose(frames["pos"], pl.observations["pos"][:n], atol=1e-5)
    assert np.all(pl.actions[n:] == 0) and np.all(pl.observations["pos"][n:] == 0)
    assert np.all(pl.nodes[: pl.num_chunks] > 0) and np.all(pl.nodes[pl.num_chunks :] == -1)
    np.testing.assert_allclose(
        pl.rewards[:n].sum(), tree.path_return[pl.nodes[pl.num_chunks - 1]], atol=1e-5
    )
    assert int(pl.nodes[pl.num_chunks - 1]) == int(info.best_node)


# --- tree invariants on a stochastic toy ---------------------------------------------------


def _noisy_step(_, state, action, key):
    x = state + 0.3 * action + 0.1 * jax.random.normal(key, (2,))
    return x, x


def _noisy_prior(_, state, key, num):
    return 0.6 * jax.random.normal(key, (num, 2, 2)) - 0.2 * state


def _sq_reward(_, frames, actions, goal):
    return -jnp.sum((frames - goal) ** 2, axis=-1)


def _toy(start=(0.2, 0.1), goal=(1.0, -0.5)) -> PlanningProblem:
    return PlanningProblem(
        step_fn=_noisy_step,
        prior_fn=_noisy_prior,
        reward_fn=_sq_reward,
        goal=jnp.array(goal),
        root_state=jnp.array(start),
    )


@pytest.mark.parametrize(
    "config",
    [
        MCTSConfig(
            num_children=3, num_expansions=10, max_iterations=40, num_sim_rollouts=2, sim_horizon=2
        ),
        MCTSConfig(
            num_children=4,
            num_expansions=6,
            max_iterations=12,
            num_sim_rollouts=2,
            sim_horizon=1,
            simulate_all_children=True,
            max_depth=2,
        ),
    ],
    ids=["default-full", "fast-depth2"],
)
def test_tree_invariants(config):
    tree, info = jax.device_get(search(_toy(), config, jax.random.key(7)))
    k, n = config.num_children, int(tree.num_nodes)
    used = int(tree.num_expansions)
    assert n == 1 + k * used <= config.capacity
    # parents precede children; unused slots are empty
    assert np.all(tree.parent[1:n] < np.arange(1, n)) and np.all(tree.parent[1:n] >= 0)
    assert np.all(tree.parent[n:] == -1) and np.all(tree.visits[n:] == 0)
    # each expansion is one contiguous block, in expansion order
    expanded = np.flatnonzero(tree.first_child >= 0)
    firsts = np.sort(tree.first_child[expanded])
    np.testing.assert_array_equal(firsts, 1 + k * np.arange(used))
    for p in expanded:
        block = tree.first_child[p] + np.arange(k)
        assert np.all(tree.parent[block] == p)
        assert np.all(tree.depth[block] == tree.depth[p] + 1)
    # visits = own simulations + the children's visits
    child_visits = np.zeros(config.capacity, int)
    np.add.at(child_visits, tree.parent[1:n], tree.visits[1:n])
    np.testing.assert_array_equal(tree.visits, tree.num_sims + child_visits)
    sims_per_iter = k if config.simulate_all_children else 1
    assert tree.visits[0] == tree.num_sims.sum() == sims_per_iter * int(info.iterations)
    # averages lie within the range the normalisation uses
    seen = tree.visits > 0
    mean = tree.value_sum[seen] / tree.visits[seen]
    assert np.all(mean >= tree.value_min - 1e-5) and np.all(mean <= tree.value_max + 1e-5)
    if config.max_depth is not None:
        assert tree.depth.max() <= config.max_depth


def test_vmap_over_problems_matches_each_alone():
    config = MCTSConfig(
        num_children=3, num_expansions=6, max_iterations=18, num_sim_rollouts=2, sim_horizon=2
    )
    starts = jnp.array([[0.2, 0.1], [-0.5, 0.3], [0.0, 0.0]])
    goals = jnp.array([[1.0, -0.5], [0.0, 1.0], [-1.0, -1.0]])
    keys = jax.random.split(jax.random.key(2), 3)
    batch = dataclasses.replace(_toy(), root_state=starts, goal=goals)
    trees, infos = jax.vmap(search, in_axes=(problem_in_axes(batch), None, 0))(batch, config, keys)
    plans = jax.vmap(extract_plan, in_axes=(0, 0, None))(trees, infos.best_node, config.plan_chunks)
    for b in range(3):
        one = _toy(tuple(starts[b].tolist()), tuple(goals[b].tolist()))
        t, info = search(one, config, keys[b])
        p = extract_plan(t, info.best_node, config.plan_chunks)
        np.testing.assert_array_equal(trees.visits[b], t.visits)
        np.testing.assert_array_equal(trees.parent[b], t.parent)
        np.testing.assert_allclose(trees.value_sum[b], t.value_sum, rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal(plans.nodes[b], p.nodes)
        np.testing.assert_allclose(plans.actions[b], p.actions, atol=1e-6)
        np.testing.assert_allclose(plans.values[b], p.values, rtol=1e-5, atol=1e-5)


def test_same_key_same_tree_other_key_other_tree():
    config = MCTSConfig(
        num_children=3, num_expansions=6, max_iterations=18, num_sim_rollouts=2, sim_horizon=2
    )
    a, _ = search(_toy(), config, jax.random.key(0))
    b, _ = search(_toy(), config, jax.random.key(0))
    c, _ = search(_toy(), config, jax.random.key(1))
    np.testing.assert_array_equal(a.value_sum, b.value_sum)
    assert not np.allclose(a.action, c.action)


def test_config_errors():
    with pytest.raises(ValueError, match="num_children"):
        MCTSConfig(num_children=0)
    with pytest.raises(ValueError, match="answer"):
        MCTSConfig(answer="best")
    bad = dataclasses.replace(_toy(), prior_fn=lambda p, s, k, num: jnp.zeros((num, 2)))
    with pytest.raises(ValueError, match="prior_fn must return"):
        search(bad, MCTSConfig(num_children=2, num_expansions=1), jax.random.key(0))
