"""The static half of a model whose parameters travel apart from it.

wpjax's models (world model, action prior, Diffusion Policy, ACT) are frozen dataclasses that
hold a config and an NNX graph definition, and take their trainable parameters as an argument,
so that every method is a pure function of ``params`` that ``jit``, ``vmap`` and ``grad`` can
take. :class:`StaticModel` is that common half.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Self

from flax import nnx


@dataclasses.dataclass(frozen=True, eq=False)
class StaticModel:
    """A config, an NNX graph definition and the module's non-trainable arrays.

    Attributes:
        config: the model's config (a subclass names its type).
        graphdef: NNX graph definition of the network.
        buffers: the network's fixed non-trainable state (e.g. Fourier frequencies, which the
            config's seed sets, so rebuilding from the config reproduces them).
    """

    config: Any
    graphdef: nnx.GraphDef
    buffers: nnx.State

    @classmethod
    def from_module(cls, config: Any, module: nnx.Module) -> tuple[Self, nnx.State]:
        """``(model, params)``: ``module`` split into its ``nnx.Param`` leaves and the rest."""
        graphdef, params, buffers = nnx.split(module, nnx.Param, ...)
        return cls(config, graphdef, buffers), params

    def network(self, params: nnx.State) -> Any:
        """The network with ``params`` (a merge; cheap under ``jit``)."""
        return nnx.merge(self.graphdef, params, self.buffers)
