"""The planning problem and the fixed-size array tree that MCTS grows over it.

A planner never imports a model: it receives a :class:`PlanningProblem`, a bundle of pure
functions (dynamics step, chunk prior, reward) with their parameters, the goal and the root
state. States and frames are arbitrary pytrees (a sim state of ``qpos``/``qvel``, a world-model
history of frames and actions, a toy point).

The tree (:class:`Tree`) is mctx-style: every per-node quantity is an array with a leading node
axis of static size ``capacity = 1 + E·K`` (root plus ``E`` expansions of ``K`` children). The
children of one expansion are one contiguous block ``[first_child, first_child + K)``, so the
``e``-th expansion (0-based) owns nodes ``1 + e·K … K + e·K`` and parents always precede their
children. Each node stores the chunk of actions on the edge from its parent, the model state it
reached (never recomputed) and the frames seen along that edge, so a plan can be tracked.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
from jax import lax

PyTree = Any
Array = jax.Array

StepFn = Callable[[PyTree, PyTree, Array, Array], tuple[PyTree, PyTree]]
PriorFn = Callable[[PyTree, PyTree, Array, int], Array]
RewardFn = Callable[[PyTree, PyTree, Array, PyTree], Array]


def _static(**kwargs: Any) -> Any:
    return dataclasses.field(metadata={"static": True}, **kwargs)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PlanningProblem:
    """Everything a planner needs, as pure functions and their arguments.

    Attributes:
        step_fn: ``step_fn(model_params, state, action [A], key) -> (state, frame)``, one
            model step; ``frame`` is any pytree (an image, an observation vector, a dict).
        prior_fn: ``prior_fn(prior_params, state, key, num) -> actions [num, T_chunk, A]``,
            the action-chunk sampler; ``num`` is a static Python int.
        reward_fn: ``reward_fn(reward_params, frames [T, ...], actions [T, A], goal) -> [T]``,
            the per-step reward of a window of consecutive steps.
        model_params: parameters of ``step_fn``.
        prior_params: parameters of ``prior_fn``.
        reward_params: parameters of ``reward_fn``.
        goal: the goal pytree handed to ``reward_fn``.
        root_state: the model state to plan from.
    """

    step_fn: StepFn = _static()
    prior_fn: PriorFn = _static()
    reward_fn: RewardFn = _static()
    model_params: PyTree = None
    prior_params: PyTree = None
    reward_params: PyTree = None
    goal: PyTree = None
    root_state: PyTree = None


def problem_in_axes(
    problem: PlanningProblem, batched: Sequence[str] = ("goal", "root_state")
) -> PlanningProblem:
    """``vmap`` ``in_axes`` for a batch of problems sharing functions and (by default) params.

    Args:
        problem: a problem of the structure to batch.
        batched: names of the data fields that carry a leading batch axis.

    Returns:
        A :class:`PlanningProblem` prefix with ``0`` on ``batched`` fields and ``None`` elsewhere.
    """
    data = ("model_params", "prior_params", "reward_params", "goal", "root_state")
    unknown = set(batched) - set(data)
    if unknown:
        raise ValueError(f"problem_in_axes: unknown fields {sorted(unknown)}; expected {data}")
    return dataclasses.replace(problem, **{f: (0 if f in batched else None) for f in data})


def rollout(
    step_fn: StepFn, params: PyTree, state: PyTree, actions: Array, key: Array
) -> tuple[PyTree, PyTree]:
    """Roll ``step_fn`` over ``actions`` with ``lax.scan``.

    Step ``t`` uses ``jax.random.split(key, T)[t]``.

    Args:
        step_fn: the model step.
        params: its parameters.
        state: the start state.
        actions: ``[T, A]``.
        key: PRNG key.

    Returns:
        ``(final_state, frames [T, ...])``.
    """

    def body(s: PyTree, inputs: tuple[Array, Array]) -> tuple[PyTree, PyTree]:
        action, k = inputs
        return step_fn(params, s, action, k)

    return lax.scan(body, state, (actions, jax.random.split(key, actions.shape[0])))


def take(tree: PyTree, index: Array | int) -> PyTree:
    """Index the leading axis of every leaf."""
    return jax.tree.map(lambda x: x[index], tree)


def _put_block(buffer: PyTree, block: PyTree, start: Array) -> PyTree:
    return jax.tree.map(
        lambda buf, x: lax.dynamic_update_slice_in_dim(buf, x.astype(buf.dtype), start, 0),
        buffer,
        block,
    )


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Tree:
    """A fixed-size search tree; ``N = capacity``, ``T = T_chunk``.

    Attributes:
        visits: ``[N] int32`` visit count ``n`` (own simulations plus the children's visits).
        value_sum: ``[N] float32`` sum of the scores backed up through the node.
        num_sims: ``[N] int32`` simulations started at the node itself.
        parent: ``[N] int32`` parent index; ``-1`` for the root and unused slots.
        depth: ``[N] int32`` edges from the root (chunks).
        first_child: ``[N] int32`` first index of the children block; ``-1`` if unexpanded.
        action: ``[N, T, A]`` the chunk on the edge from the parent (zeros at the root).
        edge_reward: ``[N, T]`` per-step rewards along that edge.
        path_return: ``[N]`` reward summed along the path from the root.
        state: pytree ``[N, ...]`` the model state reached at the node.
        frames: pytree ``[N, T, ...]`` the frames along the edge.
        num_nodes: ``[] int32`` slots in use (``1 + K·num_expansions``).
        num_expansions: ``[] int32`` expansions made.
        value_min: ``[] float32`` smallest score backed up so far (``+inf`` before any).
        value_max: ``[] float32`` largest score backed up so far (``-inf`` before any).
        num_children: static ``K``.
    """

    visits: Array
    value_sum: Array
    num_sims: Array
    parent: Array
    depth: Array
    first_child: Array
    action: Array
    edge_reward: Array
    path_return: Array
    state: PyTree
    frames: PyTree
    num_nodes: Array
    num_expansions: Array
    value_min: Array
    value_max: Array
    num_children: int = _static(default=1)

    @property
    def capacity(self) -> int:
        return self.visits.shape[0]

    def mean_value(self) -> Array:
        """``[N]`` average backed-up score, 0 where unvisited."""
        return self.value_sum / jnp.maximum(self.visits, 1)

    def children(self, node: Array | int) -> Array:
        """``[K]`` indices of ``node``'s children block (meaningless if unexpanded)."""
        return self.first_child[node] + jnp.arange(self.num_children, dtype=jnp.int32)


def init_tree(
    root_state: PyTree,
    frame_spec: PyTree,
    chunk_shape: tuple[int, int],
    num_children: int,
    num_expansions: int,
) -> Tree:
    """An empty tree holding only the (unvisited) root.

    Args:
        root_state: the root model state.
        frame_spec: a pytree of ``jax.ShapeDtypeStruct`` describing one frame.
        chunk_shape: ``(T_chunk, A)``.
        num_children: ``K``.
        num_expansions: ``E``; capacity is ``1 + E·K``.

    Returns:
        The tree.
    """
    n = 1 + num_expansions * num_children
    t, a = chunk_shape
    state = jax.tree.map(
        lambda x: jnp.broadcast_to(jnp.asarray(x)[None], (n, *jnp.shape(x))), root_state
    )
    frames = jax.tree.map(lambda s: jnp.zeros((n, t, *s.shape), s.dtype), frame_spec)
    return Tree(
        visits=jnp.zeros(n, jnp.int32),
        value_sum=jnp.zeros(n, jnp.float32),
        num_sims=jnp.zeros(n, jnp.int32),
        parent=jnp.full(n, -1, jnp.int32),
        depth=jnp.zeros(n, jnp.int32),
        first_child=jnp.full(n, -1, jnp.int32),
        action=jnp.zeros((n, t, a), jnp.float32),
        edge_reward=jnp.zeros((n, t), jnp.float32),
        path_return=jnp.zeros(n, jnp.float32),
        state=state,
        frames=frames,
        num_nodes=jnp.ones((), jnp.int32),
        num_expansions=jnp.zeros((), jnp.int32),
        value_min=jnp.full((), jnp.inf, jnp.float32),
        value_max=jnp.full((), -jnp.inf, jnp.float32),
        num_children=num_children,
    )


def ucb_scores(tree: Tree, node: Array, c: float, normalize: bool = True) -> Array:
    """UCB1 of ``node``'s children: ``q̄ + c·sqrt(log N / n)``, ``+inf`` where ``n = 0``.

    ``q = value_sum / n`` is min–max normalised with the smallest and largest score backed up
    anywhere in the tree so far (every average lies in that range, so ``q̄ ∈ [0, 1]`` and ``c``
    is scale-free); while all scores are equal ``q̄ = 0``. ``N`` is the parent's visit count.

    Args:
        tree: the tree.
        node: an expanded node.
        c: exploration constant.
        normalize: apply the min–max normalisation (else raw averages).

    Returns:
        ``[K]`` scores.
    """
    kids = tree.children(node)
    n = tree.visits[kids]
    q = tree.value_sum[kids] / jnp.maximum(n, 1)
    if normalize:
        span = tree.value_max - tree.value_min
        q = jnp.where(span > 0, (q - tree.value_min) / jnp.where(span > 0, span, 1.0), 0.0)
    big_n = jnp.maximum(tree.visits[node], 1).astype(jnp.float32)
    explore = c * jnp.sqrt(jnp.log(big_n) / jnp.maximum(n, 1))
    return jnp.where(n > 0, q + explore, jnp.inf)


def select_leaf(tree: Tree, c: float, normalize: bool = True) -> Array:
    """Descend from the root by UCB1 (ties: lowest index) to the first unexpanded node."""

    def body(node: Array) -> Array:
        return tree.children(node)[jnp.argmax(ucb_scores(tree, node, c, normalize))]

    return lax.while_loop(lambda node: tree.first_child[node] >= 0, body, jnp.int32(0))


def add_children(
    tree: Tree,
    parent: Array,
    actions: Array,
    states: PyTree,
    frames: PyTree,
    rewards: Array,
) -> Tree:
    """Append one expansion: ``K`` children of ``parent`` as the next contiguous block.

    Args:
        tree: the tree (must have a free block; the caller checks).
        parent: the expanded node.
        actions: ``[K, T, A]`` edge chunks.
        states: pytree ``[K, ...]`` states reached.
        frames: pytree ``[K, T, ...]`` frames along the edges.
        rewards: ``[K, T]`` per-step edge rewards.

    Returns:
        The tree with the block filled and ``parent.first_child`` set.
    """
    k = tree.num_children
    first = tree.num_nodes
    path = tree.path_return[parent] + rewards.sum(axis=1)  # [K]
    put = lambda buf, x: lax.dynamic_update_slice_in_dim(buf, x.astype(buf.dtype), first, 0)  # noqa: E731
    return dataclasses.replace(
        tree,
        parent=put(tree.parent, jnp.full(k, parent, jnp.int32)),
        depth=put(tree.depth, jnp.full(k, tree.depth[parent] + 1, jnp.int32)),
        first_child=tree.first_child.at[parent].set(first),
        action=put(tree.action, actions),
        edge_reward=put(tree.edge_reward, rewards),
        path_return=put(tree.path_return, path),
        state=_put_block(tree.state, states, first),
        frames=_put_block(tree.frames, frames, first),
        num_nodes=first + k,
        num_expansions=tree.num_expansions + 1,
    )


def backup(tree: Tree, nodes: Array, scores: Array) -> Tree:
    """Record simulations at sibling ``nodes`` and back their sum up to the root.

    Each entry of ``nodes`` (all with one parent; repeats allowed) gains one visit, one own
    simulation and its score; every ancestor gains ``M`` visits and the sum of the ``M`` scores.
    So a K-block simulated at once adds ``K`` visits and the K scores' sum to the ancestors.

    Args:
        tree: the tree.
        nodes: ``[M] int32`` simulated nodes, siblings (or the same node repeated).
        scores: ``[M]`` their scores.

    Returns:
        The updated tree (including the running min/max of scores).
    """
    scores = scores.astype(jnp.float32)
    visits = tree.visits.at[nodes].add(1)
    value_sum = tree.value_sum.at[nodes].add(scores)
    count, total = jnp.int32(nodes.shape[0]), scores.sum()

    def body(carry: tuple[Array, Array, Array]) -> tuple[Array, Array, Array]:
        v, s, node = carry
        return v.at[node].add(count), s.at[node].add(total), tree.parent[node]

    visits, value_sum, _ = lax.while_loop(
        lambda carry: carry[2] >= 0, body, (visits, value_sum, tree.parent[nodes[0]])
    )
    return dataclasses.replace(
        tree,
        visits=visits,
        value_sum=value_sum,
        num_sims=tree.num_sims.at[nodes].add(1),
        value_min=jnp.minimum(tree.value_min, scores.min()),
        value_max=jnp.maximum(tree.value_max, scores.max()),
    )


def path_to(tree: Tree, node: Array, max_len: int) -> tuple[Array, Array]:
    """The nodes from the root (excluded) down to ``node``.

    Args:
        tree: the tree.
        node: the last node of the path.
        max_len: static buffer length; deeper paths keep their first ``max_len`` nodes.

    Returns:
        ``(nodes [max_len] int32, -1 padded, length [] int32)``.
    """

    def body(carry: tuple[Array, Array]) -> tuple[Array, Array]:
        path, n = carry
        pos = tree.depth[n] - 1
        path = jnp.where(pos < max_len, path.at[jnp.clip(pos, 0, max_len - 1)].set(n), path)
        return path, tree.parent[n]

    path, _ = lax.while_loop(
        lambda carry: carry[1] > 0,
        body,
        (jnp.full(max_len, -1, jnp.int32), jnp.asarray(node, jnp.int32)),
    )
    return path, jnp.minimum(tree.depth[node], max_len)
