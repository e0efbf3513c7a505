"""The Gymnasium view of the scenes: Gymnasium's own checker, and agreement with the Scene."""

import os
import subprocess
import sys
import textwrap
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")
from gymnasium.utils.env_checker import check_env  # noqa: E402

import wpjax.envs  # noqa: E402,F401  (registers the ids)
from wpjax.data import load_dataset  # noqa: E402
from wpjax.data.lerobot import PositionToVelocity  # noqa: E402
from wpjax.envs import SCENE_IDS, SceneEnv  # noqa: E402
from wpjax.envs.external import External, collect_play, position_actions, render_frames  # noqa: E402
from wpjax.planning import (  # noqa: E402
    CEMConfig,
    Environment,
    Plan,
    RunnerConfig,
    TrackingProblem,
    rollout,
    run_episode,
)
from wpjax.sim import is_scene, make_scene  # noqa: E402

RES = 16  # one compiled program per (scene, options), shared by every env and test below


def checked(env):
    """Gymnasium's environment checker, with any warning it raises turned into a failure."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    messages = [str(w.message) for w in caught if "gymnasium" in str(w.filename)]
    assert not messages, messages


def test_ids_are_registered_with_a_time_limit():
    assert set(SCENE_IDS.values()) <= set(gym.registry)
    for env_id in SCENE_IDS.values():
        assert gym.spec(env_id).max_episode_steps == 300


@pytest.mark.parametrize("obs_type", ["pixels", "state", "pixels_state"])
def test_gymnasium_env_checker_passes(obs_type):
    env = gym.make("wpjax/PushT-v0", render_mode="rgb_array", resolution=RES, obs_type=obs_type)
    checked(env)
    obs, info = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.shape == (RES, RES, 3)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert env.observation_space.contains(obs)
    assert isinstance(reward, float) and not truncated
    assert {"pos_err_m", "yaw_err_rad", "is_success", "coverage"} <= set(info)
    env.close()


@pytest.mark.parametrize("env_id", ["wpjax/PushCubes-v0", "wpjax/PushChain-v0"])
def test_other_scenes_reset_and_render(env_id):
    env = gym.make(env_id, render_mode="rgb_array", resolution=RES, obs_type="pixels_state",
                   n_views=2)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert obs["pixels"].shape == (RES, RES, 6) and env.render().shape == (RES, 2 * RES, 3)
    n = env.unwrapped.scene.n_bodies
    assert obs["state"].shape == (2 + 3 * n,) and "coverage" not in info


def test_env_is_the_scene():
    env = SceneEnv("push_t", obs_type="pixels_state", resolution=RES)
    scene = make_scene("push_t", resolution=RES)
    assert is_scene(scene) and is_scene(env.unwrapped.scene) and not is_scene(env)
    obs, _ = env.reset(seed=5)
    obs2, _ = env.reset(seed=5)
    np.testing.assert_array_equal(obs["pixels"], obs2["pixels"])  # seeded resets repeat
    state = env.unwrapped.state
    np.testing.assert_array_equal(obs["pixels"], scene.render(state))
    np.testing.assert_allclose(obs["state"][:2], scene.pusher(state))
    np.testing.assert_allclose(obs["state"][2:], scene.poses(state).reshape(-1))
    action = np.array([0.15, -0.05], np.float32)
    obs, *_ = env.step(action)
    np.testing.assert_array_equal(obs["pixels"], scene.render(env.unwrapped.state))
    moved = np.asarray(scene.pusher(env.unwrapped.state) - scene.pusher(state))
    np.testing.assert_allclose(moved, action * scene.dt, rtol=0.2, atol=2e-3)  # velocity, m/s
    # A chosen start state through reset's options.
    start = scene.state_from_poses(np.array([[0.05, -0.02, 1.0]]), np.array([-0.2, 0.2]))
    obs, info = env.reset(options={"qpos": np.asarray(start.qpos)})
    np.testing.assert_allclose(obs["state"][2:], [0.05, -0.02, 1.0], atol=1e-6)
    assert 0.0 <= info["coverage"] <= 1.0


def test_success_at_the_goal_terminates():
    env = SceneEnv("push_t", obs_type="state", resolution=RES)
    scene = env.scene
    at_goal = scene.state_from_poses(scene.goal, np.array([-0.2, -0.2]))
    obs, info = env.reset(options={"qpos": np.asarray(at_goal.qpos)})
    assert info["is_success"] and info["pos_err_m"] < 1e-6 and info["coverage"] > 0.99
    _, reward, terminated, _, info = env.step(np.zeros(2, np.float32))
    assert terminated and info["is_success"] and reward > -1e-3
    keep_going = SceneEnv("push_t", obs_type="state", resolution=RES, terminate_on_success=False)
    keep_going.reset(options={"qpos": np.asarray(at_goal.qpos)})
    assert not keep_going.step(np.zeros(2, np.float32))[2]


def test_bad_options():
    with pytest.raises(ValueError, match="obs_type"):
        SceneEnv("push_t", obs_type="depth")
    with pytest.raises(ValueError, match="render_mode"):
        SceneEnv("push_t", render_mode="human")
    with pytest.raises(ValueError, match="unknown scene option"):
        SceneEnv("push_t", colour="red")
    with pytest.raises(RuntimeError, match="reset"):
        SceneEnv("push_t", resolution=RES).step(np.zeros(2, np.float32))


# ------------------------------------------------------------------ external environments
GOAL = np.array([0.6, 0.4])


class PointTarget(gym.Env):
    """Another package's environment, in NumPy: a point sent to a target position each step
    (like gym-pusht's agent), pushed by ``kick`` at step 9, with its own success signal."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, kick=(0.0, 0.0)):
        self.kick = np.asarray(kick, np.float64)
        self.action_space = gym.spaces.Box(-2.0, 2.0, (2,), np.float32)
        self.observation_space = gym.spaces.Box(-2.0, 2.0, (2,), np.float32)
        self.render_mode = "rgb_array"

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.trace = np.array([-0.5, -0.3]), []
        return self.x.astype(np.float32), {"is_success": False}

    def step(self, target):
        self.x = np.asarray(target, np.float64) + (self.kick if len(self.trace) == 9 else 0.0)
        self.trace.append(self.x)
        dist = float(np.linalg.norm(self.x - GOAL))
        return self.x.astype(np.float32), -dist, False, False, {"is_success": dist < 0.02}

    def render(self):
        img = np.zeros((8, 8, 3), np.uint8)
        i, j = np.clip(((self.x + 1) * 4).astype(int), 0, 7)
        img[j, i] = 255
        return img


def model_step(_, x, action, key):
    """The planner's model of PointTarget, in velocities (m/s, dt 0.1 s)."""
    x = x + 0.1 * jnp.clip(action, -1.0, 1.0)
    return x, x


def line_plan(key, x):
    a = jnp.clip((jnp.asarray(GOAL, jnp.float32) - x) / 2.0, -1.0, 1.0)
    actions = jnp.zeros((32, 2)).at[:20].set(a)
    _, obs = rollout(model_step, None, x, actions, key)
    valid = jnp.arange(32) < 20
    return Plan(actions=actions, observations=jnp.where(valid[:, None], obs, 0.0),
                rewards=jnp.zeros(32), values=jnp.zeros(8), nodes=jnp.full(8, -1), valid=valid,
                length=jnp.int32(20), num_chunks=jnp.int32(5))


RUNNER = RunnerConfig(max_steps=48, exec_steps=2, replan_threshold=0.1, max_replans=2,
                      cem=CEMConfig(window=4, num_knots=2, num_samples=16, num_elites=4,
                                    num_iterations=4, sigma_init=0.1, action_limit=1.0))


def test_runner_executes_in_an_external_gymnasium_env():
    """The jitted runner drives a NumPy Gymnasium env through External (target positions from
    velocities by PositionToVelocity): the same episode as with the env's pure-JAX twin."""
    env = PointTarget(kick=(0.0, -0.35))
    ext = External(env, observe=lambda e, last: last[0],
                   action=position_actions(PositionToVelocity(dt=0.1), lambda e, last: last[0]))
    start = ext.reset(seed=0)
    ep = jax.device_get(run_episode(ext.environment(), TrackingProblem(step_fn=model_step),
                                    line_plan, None, start, RUNNER, jax.random.key(1)))
    n = int(ep.num_steps)
    assert int(ep.num_replans) == 1 and n == 30  # the kick at step 9 made it re-plan
    assert ext.steps == len(env.trace) == n  # every executed step reached the env once
    np.testing.assert_allclose(ep.observations[:n], np.stack(env.trace), atol=1e-6)
    assert ext.success and ext.infos[-1]["is_success"]  # the env's own success signal

    def twin_step(kick, s, a):
        x = s["x"] + 0.1 * a
        return {"x": jnp.where(s["t"] == 9, x + kick, x), "t": s["t"] + 1}

    twin = Environment(step_fn=twin_step, observe_fn=lambda p, s: s["x"],
                       model_state_fn=lambda p, s: s["x"], params=jnp.array([0.0, -0.35]))
    start = {"x": jnp.array([-0.5, -0.3]), "t": jnp.int32(0)}
    want = jax.device_get(run_episode(twin, TrackingProblem(step_fn=model_step), line_plan,
                                      None, start, RUNNER, jax.random.key(1)))
    np.testing.assert_array_equal(ep.plan_id, want.plan_id)
    np.testing.assert_allclose(ep.actions, want.actions, atol=1e-4)


def test_a_batch_of_externals_runs_under_one_vmapped_runner():
    """ExternalBatch: two PointTargets, one kicked (it re-plans and runs longer), under one
    vmapped runner: each env executes exactly its episode's steps, once, in order (the
    shorter episode's env takes no step while the loop runs on for the other), and each
    episode is the one a single External gives."""
    from wpjax.envs import ExternalBatch

    def make(kick):
        return External(PointTarget(kick=kick), observe=lambda e, last: last[0],
                        action=position_actions(PositionToVelocity(dt=0.1),
                                                lambda e, last: last[0]))  # fmt: skip

    kicks = [(0.0, -0.35), (0.0, 0.0)]
    batch = ExternalBatch([make(k) for k in kicks])
    starts = batch.reset(seeds=[0, 1])
    keys = jax.random.split(jax.random.key(1), 2)
    env = batch.environment()
    ep = jax.device_get(jax.jit(jax.vmap(lambda s, k: run_episode(
        env, TrackingProblem(step_fn=model_step), line_plan, None, s, RUNNER, k)))(
        starts, keys))  # fmt: skip
    n = [int(k) for k in ep.num_steps]
    assert n == [30, 20] and [int(r) for r in ep.num_replans] == [1, 0]
    for b, ext in enumerate(batch.externals):
        assert ext.steps == len(ext.env.trace) == n[b]
        np.testing.assert_allclose(ep.observations[b, :n[b]], np.stack(ext.env.trace),
                                   atol=1e-6)  # fmt: skip
        one = make(kicks[b])
        start = one.reset(seed=b)
        want = jax.device_get(run_episode(one.environment(), TrackingProblem(step_fn=model_step),
                                          line_plan, None, start, RUNNER, keys[b]))
        np.testing.assert_allclose(ep.actions[b], want.actions, atol=1e-5)
    assert batch.success == [True, True]
    np.testing.assert_allclose(batch.observations(), np.stack([e.env.trace[-1] for e in
                                                               batch.externals]), atol=1e-6)
    with pytest.raises(ValueError, match="action sizes differ"):
        ExternalBatch([make(kicks[0]), External(PointTarget(), action_dim=3)])


def test_external_ignores_actions_after_the_end_and_rejects_reuse():
    class Short(PointTarget):
        def step(self, target):
            obs, r, _, _, info = super().step(target)
            return obs, r, len(self.trace) >= 3, False, info

    ext = External(Short(), observe=lambda e, last: last[0])
    ext.reset()
    for _ in range(5):
        ext.execute(np.zeros(2))
    assert ext.done and ext.steps == 5 and len(ext.env.trace) == 3
    with pytest.raises(RuntimeError, match="executed 5"):
        ext._sync(2, np.zeros(2))
    with pytest.raises(RuntimeError, match="reset"):
        External(PointTarget()).environment()


def point_target_external():
    """The toy environment as a collect_play worker makes it (picklable: module level)."""
    return External(PointTarget(), observe=render_frames(16))


def test_collect_play_in_worker_processes_gives_the_same_dataset(tmp_path):
    """Each episode draws from its own stream, so two spawned workers write what one process
    writes."""
    kw = dict(episodes=3, steps=12, action_limit=0.5, dt=0.1, progress=False)
    one = load_dataset(collect_play(point_target_external(), tmp_path / "one", **kw))
    two = load_dataset(collect_play(point_target_external(), tmp_path / "two", workers=2,
                                    make_external=point_target_external, **kw))  # fmt: skip
    for f in ("frames", "actions", "success"):
        np.testing.assert_array_equal(one[f], two[f])
    assert not np.array_equal(one["actions"][:12], one["actions"][12:24])  # own streams
    assert two.metadata["play"]["noise"] == "numpy.random.default_rng([seed, episode])"
    with pytest.raises(ValueError, match="make_external"):
        collect_play(point_target_external(), tmp_path / "x", workers=2, **kw)
    assert not (tmp_path / "x").exists()


def test_collect_play_in_external_envs(tmp_path):
    ext = External(PointTarget(), observe=render_frames(16))
    path = collect_play(ext, tmp_path / "toy", episodes=2, steps=12, action_limit=0.5, dt=0.1,
                        progress=False)
    ds = load_dataset(path)
    assert ds.episode_lengths.tolist() == [12, 12] and ds["frames"].shape == (24, 16, 16, 3)
    assert np.abs(ds["actions"]).max() <= 0.5 and ds["success"].dtype == np.bool_
    assert ds.metadata["dt"] == 0.1 and "qpos" not in ds
    # wpjax's own Gymnasium env, driven the same way as any other package's.
    scene_env = gym.make("wpjax/PushT-v0", render_mode="rgb_array", resolution=RES)
    path = collect_play(External(scene_env), tmp_path / "scene", episodes=1, steps=4,
                        action_limit=0.2, dt=0.18, progress=False)
    frames = load_dataset(path)["frames"]
    assert frames.shape == (4, RES, RES, 3) and len(np.unique(frames.reshape(4, -1), axis=0)) > 1


NO_MUJOCO = textwrap.dedent("""
    import sys
    sys.modules["mujoco"] = None  # every import of MuJoCo now fails
    import wpjax.agent, wpjax.agent.tasks, wpjax.data.lerobot, wpjax.envs, wpjax.rewards
    import wpjax.planning.oracle_settings, wpjax.segment
    from wpjax.envs import External, collect_play
    from wpjax.rewards import latent_reward, pixel_encoder
    from wpjax.sim import is_scene
    assert not is_scene(object())
    assert "wpjax.sim.scene" not in sys.modules
    try:
        from wpjax.sim import make_scene
    except ImportError as e:
        assert "mujoco" in str(e), e
    else:
        raise AssertionError("the scene imported without MuJoCo")
    print("ok")
""")


def test_the_external_environment_path_needs_no_mujoco():
    """Another package's environment (gym-pusht, a robot's LeRobot data) needs no MuJoCo: the
    agent, its budgets, the rewards, the external runner and the LeRobot converters import with
    MuJoCo blocked; only the scene itself needs it."""
    r = subprocess.run([sys.executable, "-c", NO_MUJOCO], capture_output=True, text=True,
                       timeout=300, env={**os.environ, "JAX_PLATFORMS": "cpu"})  # fmt: skip
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr[-3000:]
