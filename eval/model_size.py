"""Parameter count and FLOPs per call of the DIAMOND-sized world-model denoiser.

Run (CPU is fine; nothing is executed, the call is only traced and compiled)::

    python eval/model_size.py                      # 64x64, 3 channels, 2-D actions, h = 4
    python eval/model_size.py --size 32 --views 2  # other sizes

Two FLOP counts per denoiser call (one frame, batch ``--batch``, reported per frame):

- ``xla_cpu``: XLA's cost analysis of the compiled call on the CPU, which does count
  convolutions (the GPU one does not count cuDNN convolutions, REFERENCE.md);
- ``analytic``: 2 FLOPs per multiply-add of every convolution, dense layer and attention
  product, from the jaxpr (``wpjax.nn.flops``; element-wise work excluded).

A generated frame costs ``num_network_calls`` denoiser calls (3 with DIAMOND's Euler sampler).
Writes ``eval/results/world_model_size.json`` (``--out``) in the DESIGN §5 shape and prints a
table.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from flax import nnx  # noqa: E402

from wpjax import diffusion  # noqa: E402
from wpjax.nn import Buffer, Denoiser, DenoiserConfig, count_params  # noqa: E402
from wpjax.nn.flops import count_flops  # noqa: E402
from wpjax.results import write_results  # noqa: E402


def denoiser_inputs(config: DenoiserConfig, batch: int, size: int) -> tuple:
    """Abstract arguments of ``Denoiser.__call__``."""
    c, h, a = config.frame_channels, config.history, config.action_dim
    f32 = jnp.float32
    return (
        jax.ShapeDtypeStruct((batch, size, size, c), f32),  # noisy frame
        jax.ShapeDtypeStruct((batch,), f32),  # c_noise
        jax.ShapeDtypeStruct((batch, h, size, size, c), f32),  # past frames
        jax.ShapeDtypeStruct((batch, h, a), f32),  # past actions
    )


def xla_cost(fn, *args) -> dict[str, float]:
    """XLA's cost analysis of ``jax.jit(fn)`` compiled for the default backend."""
    cost = jax.jit(fn).lower(*args).compile().cost_analysis()
    if isinstance(cost, list | tuple):  # older JAX returned one dict per computation
        cost = cost[0]
    return {k: float(v) for k, v in cost.items()}


def measure(config: DenoiserConfig, size: int, batch: int) -> list[dict]:
    """Rows for one configuration: parameter count and both FLOP counts."""
    model = nnx.eval_shape(lambda: Denoiser(config, rngs=nnx.Rngs(0)))
    graphdef, state = nnx.split(model)

    def call(state, *args):
        return nnx.merge(graphdef, state)(*args)

    args = denoiser_inputs(config, batch, size)
    edm = diffusion.EDMConfig()
    calls = diffusion.num_network_calls(edm)
    common = {
        "config": "diamond" if config == DenoiserConfig() else "custom",
        "frame_size": size,
        "frame_channels": config.frame_channels,
        "action_dim": config.action_dim,
        "history": config.history,
        "levels": "-".join(map(str, config.levels)),
        "res_blocks": config.res_blocks,
        "cond_dim": config.cond_dim,
        "params": count_params(model),
        "fixed_buffers": sum(int(b.size) for b in jax.tree.leaves(nnx.state(model, Buffer))),
        "batch": batch,
        "calls_per_frame": calls,
    }
    analytic = count_flops(call, state, *args)
    cost = xla_cost(call, state, *args)
    xla_row = {
        **common,
        "counter": f"xla_{jax.default_backend()}",
        "gflop_per_call": cost.get("flops", float("nan")) / batch / 1e9,
        "mbytes_accessed_per_call": cost.get("bytes accessed", float("nan")) / batch / 1e6,
    }
    analytic_row = {
        **common,
        "counter": "analytic",
        "gflop_per_call": analytic["total"] / batch / 1e9,
        **{
            f"{k}_gflop_per_call": analytic[k] / batch / 1e9 for k in ("conv", "dense", "attention")
        },
    }
    rows = [xla_row, analytic_row]
    for row in rows:
        row["gflop_per_frame"] = calls * row["gflop_per_call"]
    return rows


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--size", type=int, default=64, help="frame height = width")
    parser.add_argument("--views", type=int, default=1, help="camera views (3 channels each)")
    parser.add_argument("--action-dim", type=int, default=2)
    parser.add_argument("--history", type=int, default=4)
    parser.add_argument("--batch", type=int, default=1, help="batch of the analysed call")
    parser.add_argument("--out", default="eval/results/world_model_size.json")
    args = parser.parse_args(argv)
    config = DenoiserConfig(
        frame_channels=3 * args.views, action_dim=args.action_dim, history=args.history
    )
    rows = measure(config, args.size, args.batch)
    print(f"{rows[0]['params']:,} trainable parameters")
    write_results(args.out, rows)


if __name__ == "__main__":
    main()
