"""Analytic FLOP counts of a JAX function, from its jaxpr (independent of the backend).

XLA's GPU cost analysis does not count cuDNN convolutions (REFERENCE.md), so model FLOP
utilisation is computed from these counts (or from XLA's CPU cost analysis). Only the
matrix-multiply-like work is counted, at 2 FLOPs per multiply-add:

- ``conv``: every ``conv_general_dilated``;
- ``dense``: ``dot_general`` without batch dimensions (linear layers, 1x1 projections);
- ``attention``: ``dot_general`` with batch dimensions (the QKᵀ and PV products).

Element-wise work (norms, activations, softmax) is left out; it is a few percent of a U-Net.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import jax
from jax.extend import core as jex_core


def _conv_flops(eqn) -> int:
    lhs, rhs = (v.aval for v in eqn.invars)
    out = eqn.outvars[0].aval
    dn = eqn.params["dimension_numbers"]
    kernel_spatial = math.prod(rhs.shape[i] for i in dn.rhs_spec[2:])
    c_in_per_group = rhs.shape[dn.rhs_spec[1]]
    return 2 * math.prod(out.shape) * kernel_spatial * c_in_per_group


def _dot_flops(eqn) -> tuple[int, bool]:
    lhs, rhs = (v.aval for v in eqn.invars)
    (lc, _), (lb, _) = eqn.params["dimension_numbers"]
    contracted = math.prod(lhs.shape[i] for i in lc)
    out = eqn.outvars[0].aval
    return 2 * math.prod(out.shape) * contracted, bool(lb)


def _sub_jaxprs(eqn) -> list[tuple[Any, float]]:
    """Nested jaxprs of an equation with how many times each runs."""
    p = eqn.params
    name = eqn.primitive.name
    if name == "scan":
        return [(p["jaxpr"], float(p["length"]))]
    if name == "cond":
        return [(b, 1.0 / len(p["branches"])) for b in p["branches"]]  # mean over branches
    if name == "while":
        return [(p["body_jaxpr"], 1.0)]  # trip count unknown: counted once
    out = []
    for value in p.values():
        if isinstance(value, jex_core.ClosedJaxpr | jex_core.Jaxpr):
            out.append((value, 1.0))
    return out


def _count(jaxpr, totals: dict[str, float], scale: float) -> None:
    jaxpr = getattr(jaxpr, "jaxpr", jaxpr)  # ClosedJaxpr -> Jaxpr
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name == "conv_general_dilated":
            totals["conv"] += scale * _conv_flops(eqn)
        elif name == "dot_general":
            flops, batched = _dot_flops(eqn)
            totals["attention" if batched else "dense"] += scale * flops
        for sub, times in _sub_jaxprs(eqn):
            _count(sub, totals, scale * times)


def count_flops(fn: Callable, *args: Any, **kwargs: Any) -> dict[str, float]:
    """FLOPs of one call of ``fn(*args, **kwargs)`` (arrays or ``jax.ShapeDtypeStruct``).

    Returns:
        ``{"conv": ..., "dense": ..., "attention": ..., "total": ...}`` in FLOPs.
    """
    jaxpr = jax.make_jaxpr(fn)(*args, **kwargs)
    totals = {"conv": 0.0, "dense": 0.0, "attention": 0.0}
    _count(jaxpr, totals, 1.0)
    totals["total"] = sum(totals.values())
    return totals
