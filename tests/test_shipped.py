"""The shipped checkpoints under ``checkpoints/``: they load, run, and say where they came from."""

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import pytest

from wpjax import world_model
from wpjax.checkpoint import CheckpointError

ROOT = Path(__file__).resolve().parents[1] / "checkpoints"


def _no_absolute_paths(obj) -> None:
    if isinstance(obj, dict):
        for v in obj.values():
            _no_absolute_paths(v)
    elif isinstance(obj, list):
        for v in obj:
            _no_absolute_paths(v)
    elif isinstance(obj, str):
        assert not obj.startswith("/"), f"absolute path in a shipped file: {obj}"


@pytest.mark.parametrize(
    "name", sorted(str(p.relative_to(ROOT)) for p in ROOT.glob("*/*.json"))
)
def test_shipped_configs_name_no_machine_paths(name):
    _no_absolute_paths(json.loads((ROOT / name).read_text()))


def test_every_shipped_model_says_how_it_was_made():
    for d in ROOT.iterdir():
        if d.is_dir() and not d.name.endswith(".work"):
            assert (d / "config.json").is_file(), f"{d.name}: no config.json"


RESULTS = ROOT.parent / "eval" / "results"


@pytest.mark.parametrize("name", sorted(p.name for p in RESULTS.glob("*.json")))
def test_committed_results_name_no_machine_paths(name):
    _no_absolute_paths(json.loads((RESULTS / name).read_text()))


def test_shipped_world_model_loads_and_steps():
    path = ROOT / "world_model_push_t"
    info = json.loads((path / "config.json").read_text())
    assert {"commands", "config", "data_seed", "git_commit", "device"} <= set(info["provenance"])
    wm, params = world_model.load(path)
    assert wm.history == 4
    n = sum(x.size for x in jax.tree.leaves(params))
    assert 4.0e6 < n < 5.0e6  # the DIAMOND-sized U-Net (about 4.4M parameters)
    state = world_model.init_state(
        jnp.full((4, 64, 64, 3), 200, jnp.uint8), jnp.zeros((4, 2), jnp.float32)
    )
    new, frame = jax.jit(wm.step)(params, state, jnp.zeros(2), jax.random.PRNGKey(0))
    assert frame.shape == (64, 64, 3) and frame.dtype == jnp.uint8
    assert new.frames.shape == state.frames.shape


def test_world_model_load_rejects_other_checkpoints(tmp_path):
    with pytest.raises(CheckpointError, match="config.json"):
        world_model.load(tmp_path)
    (tmp_path / "config.json").write_text(json.dumps({"prior": {}}))
    with pytest.raises(CheckpointError, match="not a world-model checkpoint"):
        world_model.load(tmp_path)


def test_shipped_prior_loads_and_samples_chunks_within_the_limit():
    from wpjax import prior as prior_lib

    path = ROOT / "prior_push_t"
    info = json.loads((path / "config.json").read_text())
    assert {"commands", "config", "git_commit", "device"} <= set(info["provenance"])
    prior, params = prior_lib.load(path)
    state = world_model.init_state(
        jnp.full((4, 64, 64, 3), 200, jnp.uint8), jnp.zeros((4, 2), jnp.float32)
    )
    chunks = jax.jit(prior.sample, static_argnums=3)(params, state, jax.random.PRNGKey(0), 5)
    limit = prior.config.action_limit
    assert chunks.shape == (5, prior.chunk, 2)
    assert bool(jnp.all(jnp.abs(chunks) <= limit + 1e-6)) and bool(jnp.all(jnp.isfinite(chunks)))


def test_shipped_encoder_loads_and_its_distance_falls_as_the_t_nears_its_goal():
    """The shipped latent-reward encoder: provenance, shape, and on one interpolated approach
    of the T to its goal pose (rendered, pusher out of view) its distance to the goal image
    ranks the steps left (the full measurement is ``eval/latent_reward.py``)."""
    import numpy as np

    from wpjax.rewards import load_encoder, spearman
    from wpjax.sim import make_scene

    path = ROOT / "encoder_push_t"
    info = json.loads((path / "config.json").read_text())
    assert {"commands", "config", "git_commit", "device"} <= set(info["provenance"])
    assert info["objective"]["kind"] == "reconstruction"
    encode, params = load_encoder(path)
    scene = make_scene("push_t")
    start = np.asarray(scene.goal) + np.array([[0.12, -0.08, 1.2]])
    lam = np.linspace(0.0, 1.0, 8)[:, None, None]
    poses = jnp.asarray(start + lam * (np.asarray(scene.goal) - start), jnp.float32)  # [8, 1, 3]
    away = jnp.array([1.0, 1.0])
    frames = jax.jit(jax.vmap(lambda p: scene.render(scene.state_from_poses(p, away))))(poses)
    z = np.asarray(encode(params, frames))
    assert z.shape == (8, 64) and np.all(np.isfinite(z))
    d = np.linalg.norm(z - z[-1], axis=-1)
    assert spearman(d, np.arange(8)[::-1]) > 0.95 and d[0] > 2 * d[-2]


@pytest.mark.parametrize("name", ["progress_push_t", "progress_push_t_turns",
                                  "progress_push_t_turns_any"])
def test_shipped_progress_reward_loads_and_ranks_an_approach_of_the_t_to_its_goal(name):
    """The shipped video rewards (trained on the demonstrations; ``_turns`` and ``_turns_any``
    fine-tuned with turned goals or turned frames): provenance, the chunk lengths they were
    trained on, and on one interpolated approach of the T to its goal pose (rendered, pusher
    out of view: not a training video) the value rises with time (the full measurement on
    held-out demonstrations is ``eval/progress_reward.py``)."""
    import numpy as np

    from wpjax.rewards import progress, spearman
    from wpjax.sim import make_scene

    path = ROOT / name
    info = json.loads((path / "config.json").read_text())
    assert {"commands", "config", "git_commit", "device"} <= set(info["provenance"])
    reward, params, meta = progress.load(path)
    assert (meta["chunk"], meta["min_chunk"]) == (71, 18)
    scene = make_scene("push_t")
    start = np.asarray(scene.goal) + np.array([[-0.1, 0.1, -0.8]])
    lam = np.linspace(0.0, 1.0, 12)[:, None, None]
    poses = jnp.asarray(start + lam * (np.asarray(scene.goal) - start), jnp.float32)
    away = jnp.array([1.0, 1.0])
    frames = jax.jit(jax.vmap(lambda p: scene.render(scene.state_from_poses(p, away))))(poses)
    v = np.asarray(jax.jit(reward.chunk_values)(params, frames))
    assert v.shape == (12,) and np.all(np.isfinite(v))
    assert spearman(v, np.arange(12)) > 0.95 and v[-1] - v[0] > 10


def _check_turned_fixes_the_second_yaw_optimum(reward: str, plain: str, turned: str,
                                                far_max: float) -> None:
    """At the goal position, the reward ``reward`` of the T turned by δ (as MCTS scores it, for
    one start) from checkpoints ``plain`` and ``turned``: the turned one peaks at δ = 0 and
    falls off with |δ| on both sides (nothing in 1.5 ≤ |δ| ≤ ``far_max`` scores as high as
    0.5 ≤ |δ| ≤ 1), while the plain one rises again there to a second maximum (the failure
    ``eval/reward_yaw_profile.py`` measures on the table's 100 starts)."""
    import numpy as np

    from wpjax.agent import tasks
    from wpjax.rewards import spearman
    from wpjax.sim import make_scene

    scene = make_scene("push_t")
    start = scene.state_from_poses(jnp.asarray(scene.goal) + jnp.array([[-0.1, 0.08, -1.0]]),
                                   jnp.array([0.15, -0.15]))  # fmt: skip
    offsets = np.linspace(-np.pi, np.pi, 25)
    frames = jax.jit(lambda s: tasks.turned_goal_images(scene, s, scene.goal, offsets))(start)
    values = {}
    for name in (plain, turned):
        m = tasks.load_method(reward, ROOT / name, scene)
        goal = m.goal_fn(m.params, scene.render(start), tasks.goal_image(scene, start), scene.goal)
        values[name] = np.asarray(jax.jit(m.value_fn)(m.params, frames, goal), np.float64)
    near = (np.abs(offsets) <= 1.0) & (np.abs(offsets) >= 0.5)
    far = (np.abs(offsets) >= 1.5) & (np.abs(offsets) <= far_max)
    v = values[turned]
    assert np.argmax(v) == np.argmin(np.abs(offsets))
    assert spearman(v, -np.abs(offsets)) > 0.9
    assert v[far].max() < v[near].min()  # nothing rises again
    assert values[plain][far].max() > values[plain][near].min()  # the second hill


def test_shipped_turned_goals_reward_has_no_second_yaw_optimum_where_the_first_one_has():
    """The progress reward: the turned-goals checkpoint against the plain one (a second
    maximum near 2 rad)."""
    _check_turned_fixes_the_second_yaw_optimum("progress", "progress_push_t",
                                               "progress_push_t_turns", far_max=2.5)


def test_shipped_turned_frames_encoder_has_no_second_yaw_optimum_where_the_first_one_has():
    """The masked latent reward: the encoder fine-tuned with turned frames
    (``configs/encoder_push_t_turns_any.py``) against the shipped one (a second maximum near
    2.4 rad)."""
    info = json.loads((ROOT / "encoder_push_t_turns_any" / "config.json").read_text())
    assert {"commands", "config", "git_commit", "device"} <= set(info["provenance"])
    assert (info["objective"]["turns"], info["objective"]["turn_at"]) == (8, "any")
    _check_turned_fixes_the_second_yaw_optimum("latent_masked", "encoder_push_t",
                                               "encoder_push_t_turns_any", far_max=4.0)  # all


def test_shipped_demonstration_rounds_write_successful_episodes_from_the_documented_starts(
    tmp_path,
):
    """``checkpoints/push_t_demos_seed200.work``: the two rounds (64 starts each, the second
    with up to 6 re-plans) of the README's demonstrator command, made on a GPU. Their settings
    are those of ``--num 100 --seed 200``, so that command finds its 100 demonstrations there
    (no planning here: the rounds are loaded). Each episode starts at ``scene.reset`` of its
    documented key and meets the success criterion at its success step on the recorded
    poses."""
    import shutil

    import numpy as np

    from wpjax.baselines.demos import DemoCriterion, make_demos
    from wpjax.data import load_dataset
    from wpjax.sim import make_scene
    from wpjax.sim.metrics import pose_errors

    work = tmp_path / "work"
    shutil.copytree(ROOT / "push_t_demos_seed200.work", work)
    out = make_demos(tmp_path / "demos", 100, 200, max_starts=400, work_dir=work, verbose=False)
    ds = load_dataset(out)
    meta = ds.meta["metadata"]
    assert ds.num_episodes == 100 and int(ds.episode_lengths.sum()) == 7283
    assert meta["seed"] == 200 and meta["starts_tried"] == 128 and meta["success_rate"] == 1.0
    assert [(r["first"], r["max_replans"]) for r in meta["rounds"]] == [(0, 9), (64, 6)]
    scene = make_scene("push_t")
    keys = jax.random.split(jax.random.PRNGKey(200), 400)
    crit, goal = DemoCriterion(), scene.goal[0]
    for i, rec in enumerate(meta["episodes"]):
        ep = ds.episode(i)
        start = scene.reset(keys[rec["start_index"]])
        np.testing.assert_allclose(ep["qpos"][0], np.asarray(start.qpos), atol=1e-6)
        pos, yaw = pose_errors(jnp.asarray(ep["poses"][rec["success_step"]][0]), goal)
        assert float(pos) <= crit.pos_m and float(yaw) <= crit.yaw_rad


# the committed problem files and what their evaluations ask of them (seed, count)
START_FILES = {"push_t_seed7.npz": ("push_t", 7, 100), "push_t_seed8.npz": ("push_t", 8, 20),
               "push_cubes_seed11.npz": ("push_cubes", 11, 50),
               "push_chain_seed13.npz": ("push_chain", 13, 80)}  # fmt: skip


def test_every_committed_start_file_is_documented_here():
    have = sorted(p.name for p in (ROOT.parent / "eval" / "starts").glob("*.npz"))
    assert have == sorted(START_FILES)


@pytest.mark.parametrize("name", sorted(START_FILES))
def test_committed_start_files_hold_the_states_their_frames_show(name):
    """Each committed start file passes its evaluation's checks, names no machine path, and
    its states render to the frames it holds (a push-chain goal state to its goal frame):
    the states and frames are of one draw."""
    import numpy as np

    from wpjax.agent import tasks
    from wpjax.sim import SimState, make_scene

    path = ROOT.parent / "eval" / "starts" / name
    scene_name, seed, count = START_FILES[name]
    starts, meta = tasks.load_starts(path)
    tasks.check_start_file(path, starts, meta, seed=seed, num=count, held_out_fraction=0.1,
                           split_seed=0, scene=scene_name, history=tasks.START_HISTORY)
    assert len(starts) == count and meta["resolution"] == starts.frames.shape[2] == 64
    _no_absolute_paths({k: v for k, v in meta.items() if k != "extra"})
    scene = make_scene(scene_name, resolution=64)
    render = jax.jit(jax.vmap(scene.render))
    pick = np.arange(0, count, max(1, count // 8))  # a few of them: the CPU renders slowly
    sim = jax.tree.map(lambda x: jnp.asarray(x[pick]), starts.sim)
    diff = np.abs(np.asarray(render(sim), np.int16) - starts.frames[pick, -1])
    assert diff.mean() < 0.5, f"{name}: states and frames differ by {diff.mean():.2f}"
    if scene_name == "push_chain":
        x = meta["extra"]
        assert sorted(set(x["length"].tolist())) == [8, 16, 32, 64]
        assert np.all(np.bincount(x["length"])[[8, 16, 32, 64]] == 20)
        goal = SimState(qpos=jnp.asarray(x["goal_qpos"][pick]),
                        qvel=jnp.asarray(x["goal_qvel"][pick]))  # fmt: skip
        diff = np.abs(np.asarray(render(goal), np.int16) - x["goal_frames"][pick])
        assert diff.mean() < 0.5, f"{name}: goal states and frames differ by {diff.mean():.2f}"
