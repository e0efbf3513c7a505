"""The agent: learned-model problems for the planners and closed-loop episodes on the sim.

Tiny untrained models (16 px): the checks are about plumbing that can be wrong regardless of
training (histories, telescoping rewards, ground-truth replay, batching), not about success.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wpjax.agent import (
    Agent,
    AgentParams,
    image_distance,
    image_drift,
    run_agent,
    state_value,
)
from wpjax.nn import DenoiserConfig
from wpjax.planning import CEMConfig, MCTSConfig, RunnerConfig
from wpjax.prior import ActionPrior, PriorConfig, PriorNetConfig
from wpjax.rewards import latent_reward, pixel_encoder
from wpjax.sim import make_scene
from wpjax.world_model import WorldModel, WorldModelConfig

RES, H = 16, 2


def tiny_problems():
    """Tiny untrained agent, two push-T starts with the goal image, and tiny budgets (also
    used by tests/test_parallel.py on several devices)."""
    scene = make_scene("push_t", resolution=RES)
    key = jax.random.key(0, impl="unsafe_rbg")
    k_wm, k_pr = jax.random.split(key)
    wm, wm_params = WorldModel.create(
        WorldModelConfig(
            denoiser=DenoiserConfig(history=H, levels=(8, 8), res_blocks=1, cond_dim=16)
        ),
        k_wm,
    )
    prior, prior_params = ActionPrior.create(
        PriorConfig(
            net=PriorNetConfig(
                history=2, action_history=1, chunk=4, encoder_channels=(8, 8), width=16,
                blocks=1, cond_dim=16,
            )
        ),
        k_pr,
    )  # fmt: skip
    encode, enc_params = pixel_encoder(8)
    reward = latent_reward(encode)
    agent = Agent(wm, prior, state_value(reward, 2))
    params = AgentParams(world_model=wm_params, prior=prior_params, reward=enc_params)

    # Two starts; the goal is the image of the T at the board's goal pose.
    sims = jax.vmap(scene.reset)(jax.random.split(jax.random.PRNGKey(3), 2))
    goal_img = scene.render(scene.state_from_poses(scene.goal, jnp.array([0.2, 0.2])))
    frames = jax.vmap(lambda s: jnp.stack([scene.render(s)] * H))(sims)
    actions = jnp.zeros((2, H, 2))
    goal = jnp.stack([goal_img, goal_img])
    starts = jax.vmap(lambda s, f, a, g: agent.env_state(scene, params, s, f, a, g))(
        sims, frames, actions, goal
    )
    mcts = MCTSConfig(
        num_children=3, num_expansions=3, max_iterations=3, num_sim_rollouts=1, sim_horizon=1,
        max_depth=2, ucb_c=0.5, answer="path_return", min_visits=0,
    )  # fmt: skip
    runner = RunnerConfig(
        max_steps=12, exec_steps=2, replan_threshold=0.05, max_replans=2,
        cem=CEMConfig(window=4, num_samples=4, num_zero_mean=0, num_elites=2, num_iterations=1,
                      action_limit=float(scene.action_limit)),
    )  # fmt: skip
    return dict(scene=scene, agent=agent, params=params, starts=starts, mcts=mcts,
                runner=runner, goal_img=goal_img)  # fmt: skip


@pytest.fixture(scope="module")
def setup():
    s = tiny_problems()
    ep = run_agent(s["agent"], s["scene"], s["params"], s["starts"], s["mcts"], None,
                   s["runner"], jax.random.PRNGKey(1), min_plan_return=None)  # fmt: skip
    return dict(s, ep=jax.device_get(ep))


def test_episode_shapes_and_budgets(setup):
    ep, runner = setup["ep"], setup["runner"]
    s = runner.max_steps
    assert ep.log.actions.shape == (2, s, 2)
    assert ep.log.observations.image.shape == (2, s, RES, RES, 3)
    assert ep.poses.shape == (2, s, 1, 3)
    n = ep.log.num_steps
    assert np.all((n > 0) & (n <= s))
    assert np.all(ep.log.num_plans >= 1) and np.all(ep.log.num_plans <= runner.max_replans + 1)
    for b in range(2):
        assert ep.log.valid[b].sum() == n[b]
        assert np.all(ep.log.plan_id[b, : n[b]] >= 0) and np.all(ep.log.plan_id[b, n[b] :] == -1)
        limit = float(setup["scene"].action_limit)
        assert np.all(np.abs(ep.log.actions[b]) <= limit + 1e-6)


def test_camera_history_matches_the_replayed_ground_truth(setup):
    """The logged camera frames are renders of the ground-truth states the replay recovers."""
    scene, ep, starts = setup["scene"], setup["ep"], setup["starts"]
    step, render = jax.jit(scene.step), jax.jit(scene.render)
    for b in range(2):
        sim = jax.tree.map(lambda x, b=b: x[b], starts.sim)
        for t in range(int(ep.log.num_steps[b])):
            sim = step(sim, jnp.asarray(ep.log.actions[b, t]))
            np.testing.assert_allclose(np.asarray(scene.poses(sim)), ep.poses[b, t], atol=1e-5)
            if t in (0, int(ep.log.num_steps[b]) - 1):
                np.testing.assert_array_equal(
                    np.asarray(render(sim)), ep.log.observations.image[b, t]
                )
    # Past the end the last pose is held.
    b = int(np.argmin(ep.log.num_steps))
    n = int(ep.log.num_steps[b])
    if n < ep.poses.shape[1]:
        np.testing.assert_array_equal(ep.poses[b, n:], np.broadcast_to(ep.poses[b, n - 1],
                                                                       ep.poses[b, n:].shape))


def test_plan_rewards_telescope_to_the_value_gain(setup):
    """Σ shaped rewards of a plan = φ(last frame) − φ(root) − action costs, with φ recomputed
    from the plan's generated images and the goal image."""
    agent, params, ep = setup["agent"], setup["params"], setup["ep"]
    for b in range(2):
        pl = jax.tree.map(lambda x, b=b: x[b], ep.first_plan)
        n = int(pl.length)
        assert n > 0
        phi = agent.value_fn(params.reward, jnp.asarray(pl.observations.image[:n]),
                             setup["goal_img"])  # fmt: skip
        np.testing.assert_allclose(np.asarray(phi), pl.observations.value[:n], rtol=1e-4,
                                   atol=1e-5)  # fmt: skip
        a = pl.actions[:n] / agent.config.action_limit
        cost = agent.config.action_weight * np.sum(a * a)
        root_value = float(jax.tree.map(lambda x, b=b: x[b], setup["starts"]).agent.value)
        want = float(phi[-1]) - root_value - cost
        np.testing.assert_allclose(pl.rewards[:n].sum(), want, rtol=1e-4, atol=1e-4)


def test_open_loop_replays_the_first_plan(setup):
    scene, ep, starts = setup["scene"], setup["ep"], setup["starts"]
    b = 0
    pl = jax.tree.map(lambda x, b=b: x[b], ep.first_plan)
    sim = jax.tree.map(lambda x, b=b: x[b], starts.sim)
    step = jax.jit(scene.step)
    for t in range(int(pl.length)):
        sim = step(sim, jnp.asarray(pl.actions[t]))
    np.testing.assert_allclose(
        np.asarray(scene.poses(sim)), ep.open_loop_poses[b, int(pl.length) - 1], atol=1e-5
    )


def test_distances_and_bad_histories(setup):
    a = jnp.zeros((3, RES, RES, 3), jnp.uint8)
    frames = dataclasses.replace(setup["ep"].first_plan.observations)  # any AgentFrame
    one = jax.tree.map(lambda x: jnp.asarray(x[0, :3]), frames)
    ref = dataclasses.replace(one, image=a)
    d = image_distance(None, one, ref)
    want = np.mean((np.asarray(one.image, np.float32) / 255.0) ** 2, axis=(1, 2, 3))
    np.testing.assert_allclose(np.asarray(d), want, rtol=1e-5)
    drift = image_drift(jax.tree.map(lambda x: x[0], one), jax.tree.map(lambda x: x[0], ref))
    np.testing.assert_allclose(float(drift), np.sqrt(want[0]), rtol=1e-5)

    agent, params, scene = setup["agent"], setup["params"], setup["scene"]
    sim = scene.reset(jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="renders"):
        agent.env_state(scene, params, sim, jnp.zeros((H, 32, 32, 3), jnp.uint8),
                        jnp.zeros((H, 2)), setup["goal_img"])  # fmt: skip
    with pytest.raises(ValueError, match=r"uint8 \[2, H, W, 3\]"):
        agent.initial_state(params, jnp.zeros((H + 1, RES, RES, 3), jnp.uint8),
                            jnp.zeros((H + 1, 2)), setup["goal_img"])  # fmt: skip


def recording(env):
    """``env`` (a Gymnasium env) recording the actions it executes and the frames it returns
    since its last reset (``.actions``, ``.frames``)."""
    import gymnasium as gym

    class Recorder(gym.Wrapper):
        def reset(self, **kw):
            self.actions, self.frames = [], []
            return self.env.reset(**kw)

        def step(self, action):
            out = self.env.step(action)
            self.actions.append(np.asarray(action))
            self.frames.append(np.asarray(out[0]))
            return out

    return Recorder(env)


def test_external_environment_reproduces_the_sim_episode(setup):
    """The same agent executed through ``External`` around the Gymnasium view of the same
    scene: every committed action reaches the environment once, in order, the logged frames
    are the environment's observations, and the episode is the one ``run_agent`` ran on the
    scene from the same start with the same key."""
    from wpjax.agent import external_episode
    from wpjax.envs import External, SceneEnv

    ep, starts = setup["ep"], setup["starts"]
    env = recording(SceneEnv("push_t", resolution=RES, terminate_on_success=False))
    ext = External(env, observe=lambda env, last: np.asarray(last[0]))
    sim0 = jax.tree.map(lambda x: np.asarray(x[0]), starts.sim)
    ext.reset(options={"qpos": sim0.qpos, "qvel": sim0.qvel})
    key = jax.random.split(jax.random.PRNGKey(1), 2)[0]  # run_agent's key of start 0
    a0 = jax.tree.map(lambda x: x[0], starts.agent)
    log = jax.device_get(external_episode(
        setup["agent"], ext, setup["params"], a0.model.frames, a0.model.actions, a0.goal,
        setup["mcts"], setup["runner"], key, min_plan_return=None))  # fmt: skip
    n = int(log.num_steps)
    assert n == int(ep.log.num_steps[0]) and ext.steps == n == len(env.actions)
    np.testing.assert_allclose(np.stack(env.actions), log.actions[:n], atol=1e-6)
    np.testing.assert_array_equal(np.stack(env.frames), log.observations.image[:n])
    np.testing.assert_allclose(log.actions[:n], ep.log.actions[0, :n], atol=1e-4)
    assert int(log.num_plans) == int(ep.log.num_plans[0])
    with pytest.raises(RuntimeError, match="call reset"):
        External(env).render(None)


def test_a_batch_of_external_environments_reproduces_the_batched_sim_episodes(setup):
    """Both starts at once through ``ExternalBatch`` (two Gymnasium views of the scene) under
    one vmapped loop: each environment executes exactly its problem's logged steps, in order,
    and nothing more (no step of a plan past the step budget), and each episode is the one
    ``run_agent`` ran on the scene with the same key."""
    from wpjax.agent import external_episodes
    from wpjax.envs import External, ExternalBatch, SceneEnv

    ep, starts = setup["ep"], setup["starts"]
    envs = [recording(SceneEnv("push_t", resolution=RES, terminate_on_success=False))
            for _ in range(2)]  # fmt: skip
    batch = ExternalBatch([External(e, observe=lambda env, last: np.asarray(last[0]))
                           for e in envs])  # fmt: skip
    sims = jax.tree.map(np.asarray, starts.sim)
    batch.reset(options=[{"qpos": sims.qpos[b], "qvel": sims.qvel[b]} for b in range(2)])
    keys = jax.random.split(jax.random.PRNGKey(1), 2)  # run_agent's keys
    a = starts.agent
    log = jax.device_get(external_episodes(
        setup["agent"], batch, setup["params"], a.model.frames, a.model.actions, a.goal,
        setup["mcts"], setup["runner"], keys, min_plan_return=None))  # fmt: skip
    n = [int(k) for k in log.num_steps]
    assert n == [int(k) for k in ep.log.num_steps]
    assert list(log.num_plans) == list(ep.log.num_plans)
    for b in range(2):
        assert batch.externals[b].steps == n[b] == len(envs[b].actions)
        np.testing.assert_allclose(np.stack(envs[b].actions), log.actions[b, :n[b]], atol=1e-6)
        np.testing.assert_array_equal(np.stack(envs[b].frames), log.observations.image[b, :n[b]])
        np.testing.assert_allclose(log.actions[b, :n[b]], ep.log.actions[b, :n[b]], atol=1e-4)
    # no re-planning on drift: 4-step plans, the third cut at the budget's 10 steps; the
    # environments execute no step past it (the log would drop it)
    cut = dataclasses.replace(setup["runner"], max_steps=10, replan_threshold=float("inf"))
    batch.reset(options=[{"qpos": sims.qpos[b], "qvel": sims.qvel[b]} for b in range(2)])
    log = jax.device_get(external_episodes(
        setup["agent"], batch, setup["params"], a.model.frames, a.model.actions, a.goal,
        setup["mcts"], cut, keys, min_plan_return=None))  # fmt: skip
    assert log.plan_steps.tolist() == [[4, 4, 2]] * 2 and log.num_steps.tolist() == [10, 10]
    assert [len(e.actions) for e in envs] == [10, 10]
    assert [e.steps for e in batch.externals] == [10, 10]
    with pytest.raises(ValueError, match="2 environments, but frames"):
        external_episodes(setup["agent"], batch, setup["params"], a.model.frames[:1],
                          a.model.actions, a.goal, setup["mcts"], setup["runner"], keys)
    with pytest.raises(ValueError, match="1 seeds for 2 environments"):
        batch.reset(seeds=[0])
    with pytest.raises(RuntimeError, match="call reset"):
        ExternalBatch([External(envs[0])]).render(None)


def test_the_mpc_can_track_in_a_cheaper_sampler_or_a_network_of_its_own(setup):
    from wpjax.world_model import with_sampler

    agent, params = setup["agent"], setup["params"]
    wm = agent.world_model
    one_step = with_sampler(wm, num_steps=1)
    cheap = Agent(wm, agent.prior, agent.value_fn, agent.config, tracking_model=one_step)
    plain_1 = Agent(one_step, agent.prior, agent.value_fn, agent.config)
    state = jax.tree.map(lambda x: x[0], setup["starts"].agent)
    action, key = jnp.array([0.05, -0.03]), jax.random.PRNGKey(4)

    def frame(step_fn):
        return np.asarray(step_fn(params, state, action, key)[1].image)

    tracked = frame(cheap.tracking_problem(params).step_fn)
    np.testing.assert_array_equal(tracked, frame(plain_1.tracking_problem(params).step_fn))
    # the search keeps the 3-step sampler; the two samplers give other frames
    searched = frame(cheap.planning_problem(params, state).step_fn)
    np.testing.assert_array_equal(searched, frame(agent.planning_problem(params, state).step_fn))
    assert not np.array_equal(tracked, searched)
    assert agent.fns["tracking_step_fn"] is agent.fns["step_fn"]  # no tracking model: the same
    assert agent.mpc_model is wm and cheap.mpc_model is one_step
    # a network of its own (a leaner one) steps in its own parameters, AgentParams.tracking
    other, other_params = WorldModel.create(WorldModelConfig(denoiser=DenoiserConfig(
        history=H, levels=(8, 16), res_blocks=1, cond_dim=16)), jax.random.key(1))  # fmt: skip
    lean = Agent(wm, agent.prior, agent.value_fn, agent.config, tracking_model=other)
    assert lean.tracking_network_own and not cheap.tracking_network_own
    with_own = dataclasses.replace(params, tracking=other_params)
    tracked_own = np.asarray(lean.tracking_problem(with_own).step_fn(
        with_own, state, action, key)[1].image)  # fmt: skip
    alone = Agent(other, agent.prior, agent.value_fn, agent.config)
    other_only = dataclasses.replace(params, world_model=other_params)
    np.testing.assert_array_equal(tracked_own, np.asarray(alone.planning_problem(
        other_only, state).step_fn(other_only, state, action, key)[1].image))  # fmt: skip
    np.testing.assert_array_equal(  # the search still steps in the world model
        frame(lean.planning_problem(with_own, state).step_fn), searched)
    with pytest.raises(ValueError, match="give its parameters as AgentParams.tracking"):
        lean.tracking_problem(params).step_fn(params, state, action, key)
    # the same sampler of the network, with parameters of its own (e.g. a fine-tuned copy)
    moved = jax.tree.map(lambda x: x * 0.5, params.world_model)
    halved = dataclasses.replace(params, tracking=moved)
    np.testing.assert_array_equal(
        np.asarray(cheap.tracking_problem(halved).step_fn(halved, state, action, key)[1].image),
        np.asarray(plain_1.tracking_problem(dataclasses.replace(params, world_model=moved))
                   .step_fn(dataclasses.replace(params, world_model=moved), state, action,
                            key)[1].image))  # fmt: skip
    # it must step the same state: the world model's history, channels and action size
    short, _ = WorldModel.create(WorldModelConfig(denoiser=DenoiserConfig(
        history=H + 1, levels=(8, 16), res_blocks=1, cond_dim=24)), jax.random.key(1))  # fmt: skip
    with pytest.raises(ValueError, match=f"history {H + 1} against {H}"):
        Agent(wm, agent.prior, agent.value_fn, agent.config, tracking_model=short)


def method_problems():
    """:func:`tiny_problems` as ``tasks.run_method`` takes them: ``(tiny_problems(), method,
    starts, goal poses, goal frames)`` for two push-T starts."""
    from wpjax.agent import tasks

    s = tiny_problems()
    scene, agent = s["scene"], s["agent"]
    method = tasks.RewardMethod("latent", agent.value_fn, s["params"].reward,
                                lambda p, f, g_frame, g_poses: g_frame)  # fmt: skip
    sims = jax.vmap(scene.reset)(jax.random.split(jax.random.PRNGKey(5), 2))
    frames = jax.vmap(lambda x: jnp.stack([scene.render(x)] * H))(sims)
    starts = tasks.StartSet(sim=jax.tree.map(np.asarray, sims), frames=np.asarray(frames),
                            actions=np.zeros((2, H, 2), np.float32), episode=np.arange(2),
                            step=np.zeros(2, np.int64), seed=0)  # fmt: skip
    goal_poses = np.broadcast_to(np.asarray(scene.goal), (2, *np.shape(scene.goal)))
    goal_frames = np.stack([np.asarray(s["goal_img"])] * 2)
    return s, method, starts, goal_poses, goal_frames


def test_run_method_reuses_the_agent_it_compiled_for_a_batch_of_the_same_size():
    """``tasks.run_method(compiled=...)``, as the scene evaluations' slices call it: a later
    batch of the same size runs the program compiled for the first (no compile time) and
    gives what that compile gave."""
    from wpjax.agent import tasks

    s, method, starts, goal_poses, goal_frames = method_problems()
    scene, agent = s["scene"], s["agent"]
    cache: dict = {}
    runs = [tasks.run_method(scene, agent.world_model, s["params"].world_model, agent.prior,
                             s["params"].prior, method, starts, goal_poses, goal_frames,
                             tasks.TINY_AGENT_BUDGETS, jax.random.PRNGKey(2),
                             min_plan_return=None, verbose=False, compiled=cache)
            for _ in range(2)]  # fmt: skip
    (first, c1, _), (second, c2, _) = runs
    assert c1 > 0 and c2 == 0 and list(cache) == [2]
    np.testing.assert_array_equal(second.log.actions, first.log.actions)
    np.testing.assert_array_equal(second.poses, first.poses)


def test_run_method_compiled_with_other_parameters_of_the_same_config_runs_the_real_ones():
    """``compile_only`` with the initial parameters of another key (the models of a run that
    is still training) keeps a program that then runs the real parameters exactly as a
    program compiled with them does; without a ``compiled`` dict it is an error."""
    from wpjax.agent import tasks

    s, method, starts, goal_poses, goal_frames = method_problems()
    scene, agent = s["scene"], s["agent"]
    key = jax.random.key(7, impl="unsafe_rbg")
    wm, wm_init = WorldModel.create(agent.world_model.config, key)
    prior, prior_init = ActionPrior.create(agent.prior.config, key)
    assert not all(np.array_equal(a, b) for a, b in zip(
        jax.tree.leaves(wm_init), jax.tree.leaves(s["params"].world_model), strict=True))

    def run(wm, wm_p, prior, prior_p, cache, **kw):
        return tasks.run_method(scene, wm, wm_p, prior, prior_p, method, starts, goal_poses,
                                goal_frames, tasks.TINY_AGENT_BUDGETS, jax.random.PRNGKey(2),
                                min_plan_return=None, verbose=False, compiled=cache, **kw)

    with pytest.raises(ValueError, match="compile_only needs a `compiled` dict"):
        run(wm, wm_init, prior, prior_init, None, compile_only=True)
    early: dict = {}
    ep, c_early, wall = run(wm, wm_init, prior, prior_init, early, compile_only=True)
    assert ep is None and c_early > 0 and wall == 0 and list(early) == [2]
    real = (agent.world_model, s["params"].world_model, agent.prior, s["params"].prior)
    got, c_got, _ = run(*real, early)
    want, _, _ = run(*real, {})
    assert c_got == 0
    np.testing.assert_array_equal(got.log.actions, want.log.actions)
    np.testing.assert_array_equal(got.poses, want.poses)
