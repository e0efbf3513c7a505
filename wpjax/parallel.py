"""Data parallelism over the local devices: the batch mesh, and batched functions split over it.

Training shards each batch over a 1-D mesh (axis ``"batch"``, :func:`data_mesh`) and lets XLA
partition the step (``wpjax.train_loop``). Batch *planning* is different: every problem runs
its own search, with loops (``while_loop`` over tree iterations, re-plans, episode steps)
whose trip counts differ between problems. :func:`split_batch` runs such a function with
``shard_map``, so each device loops over its own slice of the batch and stops when its own
problems are done, with no communication at all; problem ``b`` gets exactly the inputs (and
PRNG key) it would get on one device. A batch that does not divide over the devices is padded
with copies of its last problem, whose results are dropped.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec

BATCH_AXIS = "batch"


def data_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A 1-D mesh (axis ``"batch"``) over ``devices`` (default: all local devices)."""
    return Mesh(np.asarray(list(devices) if devices else jax.local_devices()), (BATCH_AXIS,))


def planning_mesh(devices: int | None = None) -> Mesh | None:
    """The mesh a batch of plans is split over: the first ``devices`` local devices (default:
    all of them); ``None`` when that is one device, the unsplit path.

    Raises:
        ValueError: ``devices`` is below 1 or above the number of local devices.
    """
    local = jax.local_devices()
    n = len(local) if devices is None else int(devices)
    if not 1 <= n <= len(local):
        raise ValueError(f"devices={devices}: this host has {len(local)} local "
                         f"{local[0].platform} device(s)")  # fmt: skip
    return None if n == 1 else data_mesh(local[:n])


def add_devices_flag(parser) -> None:
    """The ``--devices N`` option of the planning scripts (see :func:`planning_mesh`)."""
    parser.add_argument("--devices", type=int, default=None,
                        help="local devices the batch of problems is split over "
                        "(default: all)")  # fmt: skip


def mesh_from_args(parser, args) -> Mesh | None:
    """:func:`planning_mesh` of ``args.devices`` (the :func:`add_devices_flag` option); a bad
    count exits through ``parser.error`` with the reason (status 2)."""
    try:
        return planning_mesh(args.devices)
    except ValueError as e:
        parser.error(f"--devices: {e}")


def _shard_map(fn: Callable, mesh: Mesh, in_specs: tuple, out_specs: Any) -> Callable:
    """``shard_map`` without its replication checks, across JAX versions."""
    if hasattr(jax, "shard_map"):  # jax >= 0.6
        return jax.shard_map(fn, mesh=mesh, in_specs=in_specs, out_specs=out_specs,
                             check_vma=False)  # fmt: skip
    from jax.experimental.shard_map import shard_map  # pragma: no cover - older jax

    return shard_map(fn, mesh=mesh, in_specs=in_specs, out_specs=out_specs, check_rep=False)


def pad_batch(tree: Any, multiple: int) -> tuple[Any, int]:
    """``(padded, b)``: every leaf's leading axis (of size ``b``) padded to a multiple of
    ``multiple`` with copies of its last entry.

    Raises:
        ValueError: the leaves disagree on ``b``, or ``b`` is 0.
    """
    sizes = {int(jnp.shape(x)[0]) for x in jax.tree.leaves(tree)}
    if len(sizes) != 1 or 0 in sizes:
        raise ValueError(
            f"pad_batch: the leaves need one non-zero leading size, got {sorted(sizes)}"
        )
    (b,) = sizes
    extra = -b % multiple
    if not extra:
        return tree, b

    def pad(x):
        return jnp.concatenate([x, jnp.repeat(x[-1:], extra, axis=0)], axis=0)

    return jax.tree.map(pad, tree), b


def split_batch(fn: Callable, mesh: Mesh | None, batched: Sequence[bool]) -> Callable:
    """``fn`` with its batch split over ``mesh`` (call it under ``jit``).

    Args:
        fn: ``fn(*args) -> out`` where the args marked in ``batched`` are pytrees with one
            leading batch axis ``[B, ...]`` and the others are shared by the whole batch;
            every leaf of ``out`` has the leading ``[B]`` axis, and problem ``b``'s outputs
            depend only on its own inputs (a ``vmap``-ped function).
        mesh: a 1-D mesh with axis ``"batch"`` (:func:`data_mesh`); ``None`` or one device:
            ``fn`` itself.
        batched: one flag per positional argument.

    Returns:
        A function of the same arguments and result. With several devices each runs ``fn``
        on its ``ceil(B / n)`` problems (the batch padded with copies of the last problem)
        and the result is sharded along ``B``.
    """
    if mesh is None or mesh.devices.size == 1:
        return fn
    if mesh.axis_names != (BATCH_AXIS,):
        raise ValueError(f"split_batch needs a 1-D mesh with axis {BATCH_AXIS!r}, got "
                         f"{mesh.axis_names}")  # fmt: skip
    batched = tuple(batched)
    n = mesh.devices.size

    def run(*args):
        if len(args) != len(batched):
            raise TypeError(f"split_batch: {len(args)} arguments, {len(batched)} flags")
        which = [a for a, is_b in zip(args, batched, strict=True) if is_b]
        padded, b = pad_batch(which, n)
        it = iter(padded)
        args = [next(it) if is_b else a for a, is_b in zip(args, batched, strict=True)]
        specs = tuple(PartitionSpec(BATCH_AXIS) if is_b else PartitionSpec() for is_b in batched)
        out = _shard_map(fn, mesh, specs, PartitionSpec(BATCH_AXIS))(*args)
        return jax.tree.map(lambda x: x[:b], out)

    return run


__all__ = [
    "BATCH_AXIS",
    "add_devices_flag",
    "data_mesh",
    "pad_batch",
    "planning_mesh",
    "split_batch",
]
