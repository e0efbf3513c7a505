"""MCTS over action chunks in a model (WorldPlanner Alg. 1), on the fixed-size array tree.

One iteration:

1. **Select**: descend from the root by UCB1 (:func:`wpjax.planning.tree.ucb_scores`) among the
   children of expanded nodes until an unexpanded node (a leaf). Unvisited children score
   ``+inf``, so every child is simulated once before UCB compares siblings; ties go to the lowest
   index.
2. **Expand**: a leaf that was already visited, is above the depth limit and fits in the tree is
   expanded: ``K`` chunks from the prior at the leaf's state, rolled out in one ``vmap``-ed model
   call, become its ``K`` children (one contiguous block; states, frames and edge rewards stored).
3. **Simulate**: the first new child (or the leaf itself when nothing was expanded) is scored by
   ``M_sim`` prior rollouts of ``H_sim`` chunks. With ``simulate_all_children`` every iteration
   runs ``K`` simulations: one from each new child, or ``K`` from the leaf when nothing was
   expanded.
4. **Back up**: the score and one visit per simulation go to the simulated node and every
   ancestor (:func:`wpjax.planning.tree.backup`).

Choices the paper leaves open (all documented here, the ones that cost nothing are options):

- **Score.** ``score(v) = G(v) + max_{m ≤ M_sim} max_{1 ≤ τ ≤ H_sim·T_chunk} Σ_{t<τ} r_{m,t}``:
  the truncation time ``τ`` runs over model *steps* (not chunks) and starts at one simulated
  step; ``G(v)`` is the reward summed along the tree path from the root to ``v``
  (``return_from_root=True``, the default) or 0 (``False``: the literal "cumulative reward of
  the rollout"). From the root makes the averages of nodes at different depths comparable (each
  estimates the best total return reachable through the node), which the best-node answer
  needs; with a progress-type reward it is the best progress reached. ``H_sim = 0`` scores a node
  by ``G(v)`` alone. The simulation reward is one ``reward_fn`` call on the whole
  ``H_sim·T_chunk`` rollout; edge rewards are one call per chunk.
- **Normalisation.** UCB uses ``(q − min)/(max − min)`` with the min/max over every score backed
  up so far (``normalize_values``); all averages lie in that range.
- **Budget.** ``max_iterations`` counts iterations (each one or ``K`` simulations). The tree
  holds ``num_expansions`` expansions; once full, or at ``max_depth``, a selected visited leaf is
  simulated again (fresh keys) instead of expanded, so the invariant ``visits = own simulations +
  children's visits`` always holds.
- **Early stop.** After each backup: stop when a non-root node has ``n > min_visits`` and
  average ``≥ target_value``.
- **Answer.** The non-root node with the largest average among those with ``n > min_visits``
  (else among all visited non-root nodes, else the root: an empty plan); the plan is the
  root-to-node path, truncated to ``max_plan_chunks``. Because a score is the best point any
  rollout *through* a node reached, nodes a few chunks short of the goal tie with nodes at it, so
  this plan may stop short (the rollouts finished the job). ``answer="path_return"`` ranks the
  same eligible nodes by ``G(v)``, the return of the plan itself: for progress-type rewards that
  is the plan that gets furthest (with per-step costs it prefers short plans).
- **K-block backup.** With ``simulate_all_children`` each new child gains its own score and
  one visit; every ancestor gains ``K`` visits and the sum of the ``K`` scores.
- **Keys.** ``exp_key, sim_key = split(key)``; expansion ``e`` uses ``fold_in(exp_key, e)``,
  split into (prior, dynamics), the dynamics key split ``K`` ways (one per child); iteration
  ``i`` simulates with ``fold_in(sim_key, i)`` (split ``K`` ways, one per simulation, with
  ``simulate_all_children``), split ``M_sim`` ways into rollouts, each split ``H_sim`` ways into
  chunks, each split into (prior, dynamics); :func:`rollout` splits per step.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
from jax import lax

from wpjax.planning.tree import (
    Array,
    PlanningProblem,
    PyTree,
    Tree,
    add_children,
    backup,
    init_tree,
    path_to,
    rollout,
    select_leaf,
    take,
)


@dataclasses.dataclass(frozen=True)
class MCTSConfig:
    """Static MCTS settings (hashable: pass as a static argument).

    Attributes:
        num_children: ``K`` chunks sampled per expansion.
        num_expansions: ``E``; the tree holds ``1 + E·K`` nodes.
        max_iterations: iteration budget.
        num_sim_rollouts: ``M_sim`` prior rollouts per simulation.
        sim_horizon: ``H_sim`` chunks per rollout (0: score by the path return alone).
        ucb_c: UCB1 exploration constant ``c`` (on normalised values).
        normalize_values: min–max normalise averages in UCB.
        return_from_root: add the root-to-node path return to the score.
        max_depth: deepest node (in chunks) that may be created; ``None``: no limit.
        target_value: early-stop average (``inf``: never stop early).
        min_visits: ``n_min``; early stop and the answer need ``n > n_min``.
        simulate_all_children: simulate all ``K`` new children in one iteration.
        max_plan_chunks: plan buffer length ``L_max`` in chunks; ``None``: ``max_depth`` if set,
            else ``num_expansions``.
        answer: how the answer node is ranked among the eligible nodes: ``"mean"`` (average
            score, the paper's reading) or ``"path_return"`` (the return of the plan itself).
    """

    num_children: int = 8
    num_expansions: int = 32
    max_iterations: int = 256
    num_sim_rollouts: int = 4
    sim_horizon: int = 2
    ucb_c: float = 1.0
    normalize_values: bool = True
    return_from_root: bool = True
    max_depth: int | None = None
    target_value: float = math.inf
    min_visits: int = 1
    simulate_all_children: bool = False
    max_plan_chunks: int | None = None
    answer: str = "mean"

    def __post_init__(self) -> None:
        if self.answer not in ("mean", "path_return"):
            raise ValueError(
                f"MCTSConfig.answer must be 'mean' or 'path_return', got {self.answer!r}"
            )
        for name in ("num_children", "num_expansions", "max_iterations", "num_sim_rollouts"):
            if getattr(self, name) < 1:
                raise ValueError(f"MCTSConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.sim_horizon < 0 or self.min_visits < 0:
            raise ValueError("MCTSConfig.sim_horizon and min_visits must be >= 0")
        if self.max_depth is not None and self.max_depth < 1:
            raise ValueError(f"MCTSConfig.max_depth must be >= 1 or None, got {self.max_depth}")

    @property
    def capacity(self) -> int:
        """Nodes in the tree, ``1 + E·K``."""
        return 1 + self.num_expansions * self.num_children

    @property
    def plan_chunks(self) -> int:
        """``L_max``, the plan buffer length in chunks."""
        if self.max_plan_chunks is not None:
            return self.max_plan_chunks
        return self.max_depth if self.max_depth is not None else self.num_expansions


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Plan:
    """A root-to-node plan in fixed-size buffers; ``L = L_max·T_chunk`` steps.

    Attributes:
        actions: ``[L, A]`` actions, zero past ``length``.
        observations: pytree ``[L, ...]`` the frame the model predicts after each action.
        rewards: ``[L]`` per-step rewards along the plan.
        values: ``[L_max]`` average score of each chunk's node.
        nodes: ``[L_max] int32`` the tree node of each chunk, ``-1`` past the end.
        valid: ``[L] bool`` steps in use.
        length: ``[] int32`` steps in use.
        num_chunks: ``[] int32`` chunks in use.
    """

    actions: Array
    observations: PyTree
    rewards: Array
    values: Array
    nodes: Array
    valid: Array
    length: Array
    num_chunks: Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SearchInfo:
    """Search statistics: ``iterations``, ``stopped_early`` and the answer ``best_node``."""

    iterations: Array
    stopped_early: Array
    best_node: Array


def _specs(problem: PlanningProblem, k: int) -> tuple[tuple[int, int], PyTree]:
    key = jax.random.key(0)
    prior = functools.partial(problem.prior_fn, num=k)
    chunks = jax.eval_shape(
        lambda p, s, kk: prior(p, s, kk), problem.prior_params, problem.root_state, key
    )
    if len(chunks.shape) != 3 or chunks.shape[0] != k:
        raise ValueError(f"prior_fn must return actions [num={k}, T_chunk, A], got {chunks.shape}")
    action = jax.ShapeDtypeStruct(chunks.shape[2:], chunks.dtype)
    state, frame = jax.eval_shape(
        problem.step_fn, problem.model_params, problem.root_state, action, key
    )
    want = jax.tree.structure(problem.root_state)
    if jax.tree.structure(state) != want:
        raise ValueError(
            f"step_fn returned a state of structure {jax.tree.structure(state)}, "
            f"expected the root_state structure {want}"
        )
    return chunks.shape[1:], frame


def _simulate(problem: PlanningProblem, config: MCTSConfig, state: PyTree, key: Array) -> Array:
    """Best truncated return over ``M_sim`` prior rollouts of ``H_sim`` chunks from ``state``."""
    h = config.sim_horizon
    if h == 0:
        return jnp.zeros((), jnp.float32)

    def one(k: Array) -> Array:
        def chunk(s: PyTree, kh: Array) -> tuple[PyTree, tuple[Array, PyTree]]:
            k_prior, k_dyn = jax.random.split(kh)
            actions = problem.prior_fn(problem.prior_params, s, k_prior, 1)[0]  # [T, A]
            s, frames = rollout(problem.step_fn, problem.model_params, s, actions, k_dyn)
            return s, (actions, frames)

        _, (actions, frames) = lax.scan(chunk, state, jax.random.split(k, h))
        flat = lambda x: x.reshape((-1, *x.shape[2:]))  # noqa: E731  [H·T, ...]
        r = problem.reward_fn(
            problem.reward_params, jax.tree.map(flat, frames), flat(actions), problem.goal
        )  # [H·T]
        return jnp.max(jnp.cumsum(r.astype(jnp.float32)))

    return jnp.max(jax.vmap(one)(jax.random.split(key, config.num_sim_rollouts)))


def _expand(problem: PlanningProblem, tree: Tree, leaf: Array, key: Array) -> Tree:
    k_prior, k_dyn = jax.random.split(key)
    k = tree.num_children
    state = take(tree.state, leaf)
    chunks = problem.prior_fn(problem.prior_params, state, k_prior, k)  # [K, T, A]
    states, frames = jax.vmap(
        lambda a, kk: rollout(problem.step_fn, problem.model_params, state, a, kk)
    )(chunks, jax.random.split(k_dyn, k))  # [K, ...], [K, T, ...]
    rewards = jax.vmap(problem.reward_fn, in_axes=(None, 0, 0, None))(
        problem.reward_params, frames, chunks, problem.goal
    )  # [K, T]
    return add_children(tree, leaf, chunks, states, frames, rewards.astype(jnp.float32))


def _target_reached(tree: Tree, config: MCTSConfig) -> Array:
    if math.isinf(config.target_value) and config.target_value > 0:
        return jnp.zeros((), bool)
    ok = (tree.visits > config.min_visits) & (tree.mean_value() >= config.target_value)
    return jnp.any(ok.at[0].set(False))


def _iteration(
    problem: PlanningProblem, config: MCTSConfig, tree: Tree, it: Array, keys: tuple[Array, Array]
) -> Tree:
    exp_key, sim_key = keys
    k = config.num_children
    leaf = select_leaf(tree, config.ucb_c, config.normalize_values)
    can_expand = (tree.visits[leaf] > 0) & (tree.num_expansions < config.num_expansions)
    if config.max_depth is not None:
        can_expand &= tree.depth[leaf] < config.max_depth
    tree = lax.cond(
        can_expand,
        lambda t: _expand(problem, t, leaf, jax.random.fold_in(exp_key, t.num_expansions)),
        lambda t: t,
        tree,
    )
    k_it = jax.random.fold_in(sim_key, it)
    first = tree.first_child[leaf]
    if config.simulate_all_children:
        nodes = jnp.where(can_expand, first + jnp.arange(k, dtype=jnp.int32), leaf)  # [K]
        sims = jax.vmap(lambda s, kk: _simulate(problem, config, s, kk))(
            take(tree.state, nodes), jax.random.split(k_it, k)
        )  # [K]
    else:
        nodes = jnp.where(can_expand, first, leaf)[None]  # [1]
        sims = _simulate(problem, config, take(tree.state, nodes[0]), k_it)[None]
    scores = sims + (tree.path_return[nodes] if config.return_from_root else 0.0)
    return backup(tree, nodes, scores)


@functools.partial(jax.jit, static_argnames=("min_visits", "answer"))
def best_node(tree: Tree, min_visits: int, answer: str = "mean") -> Array:
    """The answer node (see the module docstring), ranked by ``answer``."""
    mean = tree.mean_value() if answer == "mean" else tree.path_return
    non_root = jnp.arange(tree.capacity) > 0
    strict = non_root & (tree.visits > min_visits)
    loose = non_root & (tree.visits > 0)
    pick = lambda m: jnp.argmax(jnp.where(m, mean, -jnp.inf)).astype(jnp.int32)  # noqa: E731
    return jnp.where(jnp.any(strict), pick(strict), jnp.where(jnp.any(loose), pick(loose), 0))


@functools.partial(jax.jit, static_argnames=("config",))
def search(problem: PlanningProblem, config: MCTSConfig, key: Array) -> tuple[Tree, SearchInfo]:
    """Grow the tree (``lax.while_loop`` over iterations, early stop inside).

    Args:
        problem: the planning problem (unbatched; ``vmap`` for a batch).
        config: static settings.
        key: PRNG key.

    Returns:
        ``(tree, info)``.
    """
    chunk_shape, frame_spec = _specs(problem, config.num_children)
    tree = init_tree(
        problem.root_state, frame_spec, chunk_shape, config.num_children, config.num_expansions
    )
    keys = tuple(jax.random.split(key))

    def cond(carry: tuple[Tree, Array, Array]) -> Array:
        _, it, done = carry
        return (it < config.max_iterations) & ~done

    def body(carry: tuple[Tree, Array, Array]) -> tuple[Tree, Array, Array]:
        tree, it, _ = carry
        tree = _iteration(problem, config, tree, it, keys)
        return tree, it + 1, _target_reached(tree, config)

    tree, it, done = lax.while_loop(cond, body, (tree, jnp.int32(0), jnp.zeros((), bool)))
    return tree, SearchInfo(
        iterations=it,
        stopped_early=done,
        best_node=best_node(tree, config.min_visits, config.answer),
    )


@functools.partial(jax.jit, static_argnames=("max_chunks",))
def extract_plan(tree: Tree, node: Array, max_chunks: int) -> Plan:
    """The plan along the root-to-``node`` path in buffers of ``max_chunks`` chunks."""
    nodes, n_chunks = path_to(tree, node, max_chunks)  # [L_max], []
    ok = nodes >= 0
    safe = jnp.where(ok, nodes, 0)
    t = tree.action.shape[1]

    def gather(x: Array) -> Array:  # [N, T, ...] -> [L_max·T, ...], zero padded
        g = x[safe]
        g = jnp.where(ok.reshape((-1,) + (1,) * (g.ndim - 1)), g, jnp.zeros_like(g))
        return g.reshape((max_chunks * t, *x.shape[2:]))

    return Plan(
        actions=gather(tree.action),
        observations=jax.tree.map(gather, tree.frames),
        rewards=gather(tree.edge_reward),
        values=jnp.where(ok, tree.mean_value()[safe], 0.0),
        nodes=nodes,
        valid=jnp.arange(max_chunks * t) < n_chunks * t,
        length=n_chunks * t,
        num_chunks=n_chunks,
    )


@functools.partial(jax.jit, static_argnames=("config",))
def plan(problem: PlanningProblem, config: MCTSConfig, key: Array) -> Plan:
    """Search and return the root-to-best-node :class:`Plan` (the DESIGN §3 entry point)."""
    tree, info = search(problem, config, key)
    return extract_plan(tree, info.best_node, config.plan_chunks)
