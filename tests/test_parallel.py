"""Batch planning split over devices (wpjax.parallel): padding, and the same results as on one
device, checked on virtual CPU devices in a subprocess (the XLA flag must precede JAX)."""

import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wpjax.parallel import data_mesh, pad_batch, split_batch


def test_pad_batch_repeats_the_last_problem():
    tree = {"a": jnp.arange(5.0), "b": jnp.arange(10).reshape(5, 2)}
    padded, b = pad_batch(tree, 4)
    assert b == 5
    np.testing.assert_array_equal(padded["a"], [0, 1, 2, 3, 4, 4, 4, 4])
    np.testing.assert_array_equal(padded["b"][5:], [[8, 9]] * 3)
    same, b = pad_batch(tree, 5)
    assert b == 5 and same is tree
    with pytest.raises(ValueError, match=r"one non-zero leading size, got \[3, 5\]"):
        pad_batch({"a": jnp.zeros(5), "b": jnp.zeros(3)}, 2)


def test_one_device_is_the_function_itself():
    def fn(x):
        return x

    assert split_batch(fn, None, (True,)) is fn
    assert split_batch(fn, data_mesh(jax.local_devices()[:1]), (True,)) is fn


SPLIT = """
import functools
import jax, jax.numpy as jnp, numpy as np
from wpjax.parallel import data_mesh, split_batch
assert jax.device_count() == 4, jax.devices()
mesh = data_mesh()

def one(scale, x, key):
    # a loop whose trip count differs per problem, as a search's does
    def cond(c):
        return c[0] < x
    def body(c):
        i, acc, k = c
        k, sub = jax.random.split(k)
        return i + 1, acc + scale * jax.random.normal(sub), k
    n, acc, _ = jax.lax.while_loop(cond, body, (0, 0.0, key))
    return {"n": n, "acc": acc}

def batch(scale, xs, keys):
    return jax.vmap(one, in_axes=(None, 0, 0))(scale, xs, keys)

for b in (8, 6, 1):  # divisible, padded, fewer problems than devices
    xs = jnp.arange(b) % 5 + 1
    keys = jax.random.split(jax.random.key(0), b)
    want = jax.jit(batch)(2.0, xs, keys)
    got = jax.jit(split_batch(batch, mesh, (False, True, True)))(2.0, xs, keys)
    np.testing.assert_array_equal(got["n"], xs)
    np.testing.assert_array_equal(got["n"], want["n"])
    np.testing.assert_allclose(got["acc"], want["acc"], rtol=1e-6)
    if b == 8:
        assert len(got["acc"].sharding.device_set) == 4

# MCTS itself (the toy problem of test_mcts.py): 6 searches on 4 devices, each tree and plan
# the one-device batch's.
import dataclasses, sys
sys.path.insert(0, sys.argv[1])
from test_mcts import _toy
from wpjax.planning import MCTSConfig, extract_plan, problem_in_axes, search
config = MCTSConfig(num_children=3, num_expansions=6, max_iterations=18, num_sim_rollouts=2,
                    sim_horizon=2)

def plans(starts, goals, keys):
    batch = dataclasses.replace(_toy(), root_state=starts, goal=goals)
    trees, infos = jax.vmap(search, in_axes=(problem_in_axes(batch), None, 0))(batch, config, keys)
    plan = jax.vmap(extract_plan, in_axes=(0, 0, None))(trees, infos.best_node, config.plan_chunks)
    return trees.visits, trees.value_sum, plan.actions, plan.values

starts = jax.random.uniform(jax.random.key(4), (6, 2), minval=-0.5, maxval=0.5)
goals = jax.random.uniform(jax.random.key(5), (6, 2), minval=-1.0, maxval=1.0)
keys = jax.random.split(jax.random.key(2), 6)
want = jax.jit(plans)(starts, goals, keys)
got = jax.jit(split_batch(plans, mesh, (True, True, True)))(starts, goals, keys)
np.testing.assert_array_equal(got[0], want[0])
for g, w in zip(got[1:], want[1:]):
    np.testing.assert_allclose(g, w, rtol=1e-5, atol=1e-6)

try:
    split_batch(batch, jax.sharding.Mesh(np.array(jax.devices()), ("x",)), (False, True, True))
except ValueError as e:
    assert "axis 'batch'" in str(e)
else:
    raise AssertionError("a mesh without a batch axis was accepted")

# the planning scripts' --devices: all local devices by default, None for one device
from wpjax.parallel import planning_mesh
assert planning_mesh().devices.size == 4 and planning_mesh(2).devices.size == 2
assert planning_mesh(1) is None
for bad in (0, 5):
    try:
        planning_mesh(bad)
    except ValueError as e:
        assert f"devices={bad}" in str(e) and "4 local cpu" in str(e), e
    else:
        raise AssertionError(f"planning_mesh({bad}) was accepted")

print("ok")
"""

ORACLE = """
import jax, numpy as np
from wpjax.parallel import data_mesh
from wpjax.planning import oracle_loop
from wpjax.planning.cem import CEMConfig
from wpjax.planning.mcts import MCTSConfig
from wpjax.planning.runner import RunnerConfig
from wpjax.sim import make_scene
scene = make_scene("push_t", resolution=16)
starts = jax.vmap(scene.reset)(jax.random.split(jax.random.key(3), 3))
mcts = MCTSConfig(num_children=2, num_expansions=2, max_iterations=2, num_sim_rollouts=1,
                  sim_horizon=1, max_depth=2, min_visits=0, answer="path_return")
runner = RunnerConfig(max_steps=6, exec_steps=2, replan_threshold=0.05, max_replans=1,
                      cem=CEMConfig(window=4, num_samples=4, num_zero_mean=0, num_elites=2,
                                    num_iterations=1, action_limit=float(scene.action_limit)))
key = jax.random.key(1)
alone = oracle_loop.run_oracle(scene, starts, mcts, None, runner, key)
calls = []  # the progress callback runs on every device (the padded copy's included)
split = oracle_loop.run_oracle(scene, starts, mcts, None, runner, key, mesh=data_mesh(),
                               progress_fn=lambda seg, n: calls.append(int(seg)))
for a, s in zip(jax.tree.leaves(alone), jax.tree.leaves(split), strict=True):
    np.testing.assert_allclose(np.asarray(s), np.asarray(a), rtol=1e-5, atol=1e-6)
assert calls.count(0) == 4, calls  # each device's first segment: 3 problems + 1 padded
print("ok")
"""


AGENT = """
import sys
import jax, numpy as np
sys.path.insert(0, sys.argv[1])
from test_agent import tiny_problems
from wpjax.agent import run_agent
from wpjax.parallel import data_mesh
s = tiny_problems()
args = (s["agent"], s["scene"], s["params"], s["starts"], s["mcts"], None, s["runner"],
        jax.random.PRNGKey(1))
alone = run_agent(*args, min_plan_return=None)
split = run_agent(*args, min_plan_return=None, mesh=data_mesh())
for a, b in zip(jax.tree.leaves(alone), jax.tree.leaves(split), strict=True):
    np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-5, atol=1e-5)
print("ok")
"""


def run_on_virtual_devices(code: str, n: int = 4) -> None:
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env["XLA_FLAGS"] = (
        f"--xla_force_host_platform_device_count={n} --xla_cpu_use_fusion_emitters=false "
        "--xla_backend_optimization_level=0"  # compiles several times faster
    )
    argv = [sys.executable, "-c", textwrap.dedent(code), os.path.dirname(__file__)]
    proc = subprocess.run(argv, env=env,
                          capture_output=True, text=True, timeout=900)  # fmt: skip
    assert proc.returncode == 0 and proc.stdout.strip().endswith("ok"), proc.stderr[-3000:]


def test_split_batch_matches_one_device_on_four_virtual_devices():
    """Loops of per-problem length, random keys, padding (6 and 1 problems on 4 devices)."""
    run_on_virtual_devices(SPLIT)


@pytest.mark.slow  # two compilations of the oracle's episode: ~3 min on 2 CPU cores
def test_the_sim_oracle_split_over_devices_plans_as_on_one():
    """run_oracle (MCTS + CEM-MPC on MJX, 3 problems) with ``mesh`` over 4 virtual devices:
    every episode equals the one-device run."""
    run_on_virtual_devices(ORACLE)


@pytest.mark.slow  # two compilations of the agent's episode: ~3 min on 2 CPU cores
def test_the_agent_split_over_devices_plans_as_on_one():
    """run_agent (world model + prior + latent reward, MCTS + CEM-MPC, 2 problems of
    tests/test_agent.py) with ``mesh`` over 2 virtual devices: the episodes of one device."""
    run_on_virtual_devices(AGENT, n=2)
