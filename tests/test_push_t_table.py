"""The push-T table script's bookkeeping: summary rows rebuilt from per-start records equal the
ones computed from the metric arrays, and resuming keeps only slices made with the same
settings. (The table's episodes themselves are covered by test_agent; a slow test runs the
whole script.)"""

from __future__ import annotations

import dataclasses
import types

import numpy as np
import pytest

from scripts import load_script
from wpjax.agent.tasks import StartSet
from wpjax.baselines import rollout as ro
from wpjax.sim.metrics import THRESHOLDS_M

table = load_script("push_t_table", "eval/push_t_table.py")


def _metrics(n: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    best = rng.uniform(0.5, 1.0, (1, n))
    return {
        "success": rng.uniform(size=(1, n, len(THRESHOLDS_M))) < 0.5,
        "best_coverage": best,
        "coverage95": best >= 0.95,
        "min_err_cm": rng.uniform(0, 5, (1, n)),
        "final_err_cm": rng.uniform(0, 9, (1, n)),
        "final_yaw_err_rad": rng.uniform(0, 3, (1, n)),
    }


def _starts(n: int) -> StartSet:
    return StartSet(sim=None, frames=None, actions=None, episode=np.arange(n) + 10,
                    step=np.arange(n) * 3, seed=7)  # fmt: skip


def test_rows_from_records_match_rows_from_arrays():
    n = 7
    starts = _starts(n)
    m = _metrics(n, 0)
    # records of two slices (4 + 3 starts), in a shuffled order
    first = {k: v[:, :4] for k, v in m.items()}
    second = {k: v[:, 4:] for k, v in m.items()}
    records = table.per_start_rows("mcts_geometric", "closed_loop", second, starts, offset=4)
    records += table.per_start_rows("mcts_geometric", "closed_loop", first, starts)
    assert [r["start"] for r in records] == [4, 5, 6, 0, 1, 2, 3]
    assert records[0]["episode"] == 14 and records[0]["step"] == 12
    got = table.mcts_rows("mcts_geometric", records, num_starts=n)
    want = ro.summary_rows("mcts_geometric (closed_loop)", m)
    assert len(got) == len(want) == len(THRESHOLDS_M) + 1
    for g, w in zip(got, want, strict=True):
        assert g["complete"] and g["protocol"] == "closed_loop" and g["reward"] == "geometric"
        for k, v in w.items():
            assert g[k] == pytest.approx(v), k
    partial = table.mcts_rows("mcts_geometric", records[:3], num_starts=n)
    assert not partial[0]["complete"] and partial[0]["starts"] == 3


def test_markdown_table_has_every_row_the_published_numbers_and_flags_partial_methods():
    n = 5
    m = _metrics(n, 1)
    records = table.per_start_rows("mcts_progress", "world_model", m, _starts(n))
    records += table.per_start_rows("mcts_progress", "closed_loop", m, _starts(n))
    rows = table.mcts_rows("mcts_progress", records[:3] + records[n:], num_starts=n)
    md = table.markdown_table(rows, n).splitlines()
    assert md[0].count("|") == len(THRESHOLDS_M) + 3  # method, 4 thresholds, coverage
    line = next(x for x in md if x.startswith("| mcts_progress (closed_loop) |"))
    first = ro.summary_rows("x", m)[0]["success_mean"]
    assert line.split("|")[2].strip().startswith(f"{100 * first:.0f}%")
    assert "| Diffusion Policy (published) | 49% | 70% | 83% | 88% |  |" in md
    assert md[-1] == "Not complete: mcts_progress (world_model): 3 of 5 starts."
    assert table.markdown_table([], n) == "(no results)\n"


def test_bc_rows_shorter_than_the_longest_mcts_episode_are_flagged():
    timing = [dict(method="mcts_geometric", steps_max=120),
              dict(method="mcts_progress_turns", steps_max=None),  # no slice finished yet
              dict(method="act", steps=144), dict(method="diffusion_policy", steps=120)]
    assert table.longest_mcts_episode(timing) == 120
    assert table.short_bc_rows(timing) == {}
    timing.append(dict(method="mcts_progress", steps_max=150))  # a later slice ran longer
    assert table.longest_mcts_episode(timing) == 150
    assert table.short_bc_rows(timing) == {"act": 144, "diffusion_policy": 120}
    assert table.longest_mcts_episode([dict(method="act", steps=144)]) is None
    n = 5
    rows = table.mcts_rows("mcts_progress", table.per_start_rows(
        "mcts_progress", "closed_loop", _metrics(n, 1), _starts(n)), num_starts=n)
    md = table.markdown_table(rows, n, timing).splitlines()
    assert md[-1] == ("Shorter than the longest MCTS episode (150 steps), so to run again with "
                      "`--policy ... --merge`: act: 144 steps; diffusion_policy: 120 steps.")
    assert table.markdown_table(rows, n).splitlines()[-1].startswith("| ACT (published)")


def _args(tmp_path, **kw):
    ckpt = tmp_path / "prior"
    ckpt.mkdir(exist_ok=True)
    (ckpt / "params").write_bytes(kw.pop("prior_bytes", b"abc"))
    data = tmp_path / "data"
    data.mkdir(exist_ok=True)
    (data / "frames.npy").write_bytes(b"0" * 10)
    base = dict(data=data, world_model=None, prior=ckpt, tracker=None, progress=None,
                progress_turns=None, progress_turns_any=None, encoder=None,
                encoder_turns_any=None, mpc_world_model=None, start_seed=7,
                held_out_fraction=0.1, split_seed=0, plan_seed=1,
                budgets=table.tasks.TINY_AGENT_BUDGETS)  # fmt: skip
    base.update(kw)
    return types.SimpleNamespace(**base)


def test_settings_digest_and_resumable(tmp_path):
    d = table.settings_digest("mcts_geometric", _args(tmp_path), 100, 25)
    assert d == table.settings_digest("mcts_geometric", _args(tmp_path), 100, 25)
    assert d != table.settings_digest("mcts_geometric", _args(tmp_path), 100, 50)
    assert d != table.settings_digest("mcts_geometric", _args(tmp_path, plan_seed=2), 100, 25)
    # the world model's sampler steps, when set (the digests of earlier runs stay the same)
    assert d == table.settings_digest("mcts_geometric", _args(tmp_path, wm_num_steps=None),
                                      100, 25)  # fmt: skip
    assert d != table.settings_digest("mcts_geometric", _args(tmp_path, wm_num_steps=1), 100, 25)
    # and the MPC's own, likewise
    assert d == table.settings_digest("mcts_geometric", _args(tmp_path, mpc_wm_num_steps=None),
                                      100, 25)  # fmt: skip
    assert d != table.settings_digest("mcts_geometric", _args(tmp_path, mpc_wm_num_steps=1),
                                      100, 25)  # fmt: skip
    assert d == table.settings_digest("mcts_geometric", _args(tmp_path, mpc_fast_variance=False),
                                      100, 25)  # fmt: skip
    assert d != table.settings_digest("mcts_geometric", _args(tmp_path, mpc_fast_variance=True),
                                      100, 25)  # fmt: skip
    lean = tmp_path / "lean"
    lean.mkdir()
    (lean / "params").write_bytes(b"lean")
    with_lean = table.settings_digest("mcts_geometric", _args(tmp_path, mpc_world_model=lean),
                                      100, 25)  # fmt: skip
    assert d != with_lean
    (lean / "params").write_bytes(b"leaner")  # by content
    assert with_lean != table.settings_digest("mcts_geometric",
                                              _args(tmp_path, mpc_world_model=lean), 100, 25)
    assert d != table.settings_digest("mcts_geometric", _args(tmp_path, prior_bytes=b"abd"),
                                      100, 25)  # fmt: skip
    # a checkpoint added after the first runs is stamped only into its own method's digest
    turns = tmp_path / "turns"
    turns.mkdir()
    (turns / "params").write_bytes(b"xyz")
    with_turns = _args(tmp_path, progress_turns=turns)
    assert d == table.settings_digest("mcts_geometric", with_turns, 100, 25)
    t = table.settings_digest("mcts_progress_turns", with_turns, 100, 25)
    (turns / "params").write_bytes(b"xyw")
    assert t != table.settings_digest("mcts_progress_turns", with_turns, 100, 25)
    records = [dict(source="mcts_geometric", protocol="closed_loop", start=i) for i in range(4)]
    other = dict(source="act", protocol="closed_loop", start=0)
    old = {"timing": [dict(source="mcts_geometric", settings_digest=d, slice_wall_s={"0": 12.5})],
           "per_start": records + [other]}  # fmt: skip
    slices, kept = table.resumable(old, "mcts_geometric", d)
    assert slices == {0: 12.5} and kept == records
    assert table.resumable(old, "mcts_geometric", "other") == ({}, [])
    assert table.resumable(old, "mcts_progress", d) == ({}, [])
    assert table.resumable(None, "mcts_geometric", d) == ({}, [])


def test_mpc_model_of_the_flags(tmp_path):
    """``--mpc-world-model`` loads a network of its own for the MPC, to which
    ``--mpc-wm-num-steps`` / ``--mpc-fast-variance`` apply; without it they apply to the
    search's model, and without any of the three the MPC tracks in the search's model."""
    import jax

    from wpjax.checkpoint import save_params
    from wpjax.config import to_dict
    from wpjax.nn import DenoiserConfig
    from wpjax.world_model import WorldModel, WorldModelConfig

    def make(levels, fast):
        return WorldModel.create(WorldModelConfig(denoiser=DenoiserConfig(
            history=2, levels=levels, res_blocks=1, cond_dim=16, fast_variance=fast)),
            jax.random.key(0))  # fmt: skip

    wm, _ = make((8, 16), False)
    lean, lean_params = make((8,), True)
    save_params(tmp_path / "lean", lean_params, {"model": to_dict(lean.config)})

    def ns(**kw):
        return types.SimpleNamespace(**{"mpc_wm_num_steps": None, "mpc_fast_variance": False,
                                        "mpc_world_model": None, **kw})

    assert table.mpc_model(ns(), wm) == (None, None)
    tm, own = table.mpc_model(ns(mpc_wm_num_steps=1, mpc_fast_variance=True), wm)
    assert own is None and tm.config.edm.num_steps == 1 and tm.config.denoiser.fast_variance
    assert tm.config.denoiser.levels == (8, 16)
    tm, own = table.mpc_model(ns(mpc_world_model=tmp_path / "lean", mpc_wm_num_steps=1), wm)
    assert tm.config.denoiser.levels == (8,) and tm.config.edm.num_steps == 1
    assert tm.config.denoiser.fast_variance  # its checkpoint's statistics
    for x, y in zip(jax.tree.leaves(own), jax.tree.leaves(lean_params), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_time_limit_skips_a_slice_that_cannot_finish(capsys):
    t0 = table.T0
    walls = {0: 180.0, 1: 190.0}
    assert table.slice_time_short(None, walls, 40.0, now=t0 + 1e6) is None  # no limit
    assert table.slice_time_short(100.0, {}, 40.0, now=t0 + 99) is None  # nothing to go by
    # 1.05 * 190 = 199.5 s: fits in 200 s left, not in 199 s
    assert table.slice_time_short(300.0, walls, None, now=t0 + 100) is None
    short = table.slice_time_short(300.0, walls, None, now=t0 + 101)
    assert "199 s are left" in short and "slice 190 s" in short and "compile" not in short
    # before the program is compiled its recorded compile time counts too
    short = table.slice_time_short(300.0, walls, 40.0, now=t0 + 100)
    assert "compile 40 s" in short and "about 242 s" in short
    assert table.slice_time_short(300.0, walls, 40.0, now=t0 + 58) is None
    # a method with no slice yet goes by the methods before it in the process: their slowest
    # slice, and their quickest compile while this one has not compiled (compile_s 0)
    earlier = {"slice_s": 190.0, "compile_s": 40.0}
    short = table.slice_time_short(300.0, {}, 0.0, now=t0 + 100, earlier=earlier)
    assert "compile 40 s" in short and "about 242 s" in short
    assert table.slice_time_short(300.0, {}, 0.0, now=t0 + 58, earlier=earlier) is None
    assert table.slice_time_short(300.0, {}, None, now=t0 + 100, earlier=earlier) is None
    assert table.slice_time_short(300.0, {}, None, now=t0 + 101, earlier=earlier)
    # its own slices, once it has some, count instead
    assert table.slice_time_short(300.0, {0: 100.0}, None, now=t0 + 150,
                                  earlier=earlier) is None  # fmt: skip
    assert table.slice_time_short(100.0, {}, 0.0, now=t0 + 99, earlier={}) is None
    with pytest.raises(SystemExit):
        table.parse_args(["--starts", "x.npz", "--time-limit", "0"])
    assert "--time-limit must be > 0" in capsys.readouterr().err


def test_resume_refuses_records_made_on_other_starts(tmp_path):
    starts = _starts(4)
    records = table.per_start_rows("mcts_progress", "closed_loop", _metrics(4, 2), starts)
    table.check_kept_starts("mcts_progress", records, starts, tmp_path / "t.json")  # same: fine
    shifted = dataclasses.replace(starts, step=starts.step + np.array([0, 0, 1, 0]))
    with pytest.raises(ValueError, match=r"other start states .*\[2\]"):
        table.check_kept_starts("mcts_progress", records, shifted, tmp_path / "t.json")
    with pytest.raises(ValueError, match=r"\[3\]"):  # fewer starts than the kept records
        fewer = dataclasses.replace(starts, episode=starts.episode[:3], step=starts.step[:3])
        table.check_kept_starts("mcts_progress", records, fewer, tmp_path)


def test_the_shipped_checkpoints_are_the_defaults_and_none_drops_a_method(tmp_path, capsys):
    data = tmp_path / "data"
    data.mkdir()
    args = table.parse_args(["--data", str(data)])
    assert args.prior == table.ROOT / "checkpoints/prior_push_t"
    assert args.methods == list(table.MCTS_METHODS)  # every reward's checkpoint ships
    args = table.parse_args(["--data", str(data), "--progress", "none", "--encoder", "None",
                             "--encoder-turns-any", "none"])
    assert args.progress is None and args.encoder is None and args.encoder_turns_any is None
    assert args.methods == ["mcts_geometric", "mcts_progress_turns", "mcts_progress_turns_any"]
    with pytest.raises(SystemExit):  # a dropped checkpoint cannot be asked for
        table.parse_args(["--data", str(data), "--progress", "none", "--methods", "mcts_progress"])
    with pytest.raises(SystemExit):
        table.parse_args(["--data", str(data), "--progress-turns", "none",
                          "--methods", "mcts_progress_turns"])  # fmt: skip
    assert "needs its checkpoint (--progress-turns)" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # no prior: no MCTS method, and no policy either
        table.parse_args(["--data", str(data), "--prior", "none"])
    args = table.parse_args(["--data", str(data), "--prior", "none", "--policy", "zero"])
    assert args.methods == [] and args.specs == [("zero", None)]


def test_recorded_starts_round_trip_and_guard_the_table(tmp_path):
    """The table records its starts' simulator states exactly, so BC rows can run again
    without the dataset; starts drawn differently later are refused, as are malformed records
    and a --data-less run that has nothing recorded to start from."""
    import json

    from wpjax.sim import SimState

    rng = np.random.default_rng(0)
    qpos, qvel = rng.normal(size=(3, 5)).astype(np.float32), rng.normal(size=(3, 5))
    starts = dataclasses.replace(_starts(3), sim=SimState(qpos=qpos, qvel=qvel.astype(np.float32)))
    rec = json.loads(json.dumps(table.starts_record(starts, 64)))  # through JSON, as on disk
    back, res = table.starts_from_record(rec, tmp_path)
    assert res == 64 and back.seed == 7 and len(back) == 3
    np.testing.assert_array_equal(back.sim.qpos, qpos)  # float32 exactly
    np.testing.assert_array_equal(back.episode, starts.episode)
    table.check_recorded_starts(rec, starts, tmp_path)  # the same starts: fine
    moved = dataclasses.replace(starts, sim=SimState(qpos=qpos + 1e-6, qvel=starts.sim.qvel))
    with pytest.raises(ValueError, match=r"differ from those recorded .*\(qpos\)"):
        table.check_recorded_starts(rec, moved, tmp_path)
    with pytest.raises(ValueError, match="malformed"):
        table.starts_from_record({**rec, "qvel": rec["qvel"][:2]}, tmp_path)
    with pytest.raises(ValueError, match="malformed"):
        table.starts_from_record({k: v for k, v in rec.items() if k != "qpos"}, tmp_path)

    with pytest.raises(SystemExit):  # the MCTS methods need the frames
        table.parse_args(["--methods", "mcts_progress"])
    with pytest.raises(SystemExit):  # no --merge: no recorded starts to use
        table.parse_args(["--prior", "none", "--policy", "zero"])
    out = tmp_path / "t.json"
    out.write_text(json.dumps({"config": {"start_seed": 7, "num_starts": 100}, "rows": []}))
    bc = ["--prior", "none", "--policy", "zero", "--merge", "--out", str(out)]
    with pytest.raises(SystemExit, match="records no starts"):
        table.main(bc)
    out.write_text(json.dumps({"config": {"start_seed": 7, "num_starts": 3,
                                          "held_out_fraction": 0.1, "split_seed": 0},
                               "starts": rec, "rows": []}))  # fmt: skip
    with pytest.raises(SystemExit, match="differs"):
        table.main([*bc, "--num-starts", "3", "--split-seed", "1"])


@pytest.mark.slow
def test_tiny_table_runs_end_to_end_and_resumes_without_rerunning(tmp_path):
    """The whole script on the shipped checkpoints (``--tiny``: 2 starts, tiny budgets, CPU
    ~15 min), one start per slice: every protocol's rows, one record per start and protocol,
    a complete timing and the figure; ``--resume`` keeps both slices and runs none again."""
    import json

    from wpjax.data.generate import generate_play

    data = generate_play("push_t", tmp_path / "play", hours=10 * 40 * 0.18 / 3600, seed=0,
                         envs=10, progress=False)  # fmt: skip
    out = tmp_path / "table" / "push_t_table.json"
    argv = ["--tiny", "--data", str(data), "--methods", "mcts_progress", "--batch", "1",
            "--no-step-progress", "--out", str(out)]  # fmt: skip
    assert table.main(argv) == 0
    doc = json.loads(out.read_text())
    protocols = {r["protocol"] for r in doc["rows"]}
    assert protocols == {"world_model", "open_loop", "closed_loop"}
    assert all(r["starts"] == 2 and r["complete"] for r in doc["rows"])
    assert len(doc["per_start"]) == 2 * 3
    assert sorted({r["start"] for r in doc["per_start"]}) == [0, 1]
    (t,) = doc["timing"]
    assert t["complete"] and t["starts_done"] == 2 and set(t["slice_wall_s"]) == {"0", "1"}
    assert set(t["slice_provenance"]) == {"0", "1"}
    assert t["slice_provenance"]["0"]["git_commit"] == doc["provenance"]["git_commit"]
    assert t["slice_provenance"]["1"]["device"] == doc["provenance"]["device"]
    assert 0 <= t["accepted_mean"] <= t["plans_mean"] and 0 <= t["drift_stops_mean"]
    assert [i for i, _ in t["num_accepted_by_slice"]] == [0, 1]
    (fig,) = doc["figures"]
    assert (out.parent / "figures" / "push_t_table_mcts_progress.png").is_file(), fig
    assert "| mcts_progress (closed_loop) |" in out.with_suffix(".md").read_text()
    assert table.main([*argv, "--resume"]) == 0
    again = json.loads(out.read_text())
    assert again["per_start"] == doc["per_start"] and again["rows"] == doc["rows"]
    assert again["timing"][0]["slice_wall_s"] == t["slice_wall_s"]  # nothing ran again
    assert again["timing"][0]["slice_provenance"] == t["slice_provenance"]  # kept, not restamped
    assert again["timing"][0]["num_drift_stops_by_slice"] == t["num_drift_stops_by_slice"]
    # a BC row added later runs as long as the table's longest MCTS episode
    bc = ["--tiny", "--data", str(data), "--prior", "none", "--policy", "zero", "--merge",
          "--out", str(out)]  # fmt: skip
    assert table.main(bc) == 0
    both = json.loads(out.read_text())
    zero = [x for x in both["timing"] if x["method"] == "zero"]
    assert [x["steps"] for x in zero] == [t["steps_max"]]
    assert [r for r in both["rows"] if r["source"] == "mcts_progress"] == doc["rows"]  # kept
    assert {r["source"] for r in both["rows"]} == {"mcts_progress", "zero"}
    # the BC rows again without the dataset: from the starts the table recorded
    assert both["starts"]["episode"] == [r["episode"] for r in sorted(
        (r for r in doc["per_start"] if r["protocol"] == "closed_loop"), key=lambda r: r["start"])]
    no_data = [a for a in bc if a not in ("--data", str(data))]
    assert table.main(no_data) == 0
    again = json.loads(out.read_text())
    assert again["rows"] == both["rows"] and again["starts"] == both["starts"]


def test_start_file_fixes_the_starts_for_every_later_run(tmp_path, capsys):
    """``--save-starts`` writes the starts drawn from --data; ``--starts`` runs from that file
    alone (here a BC row), records the file, and a table made on other starts refuses it."""
    import json

    from wpjax.agent import tasks
    from wpjax.data import load_dataset
    from wpjax.data.generate import generate_play

    data = generate_play("push_t", tmp_path / "play", hours=40 * 2 * 0.18 / 3600, seed=3,
                         envs=2, chunk=40, progress=False)  # fmt: skip
    f = tmp_path / "starts.npz"
    assert table.main(["--data", str(data), "--save-starts", str(f), "--num-starts", "2"]) == 0
    starts, meta = tasks.load_starts(f)
    drawn = tasks.held_out_starts(load_dataset(data), 2, 7, 4)
    np.testing.assert_array_equal(starts.frames, drawn.frames)
    np.testing.assert_array_equal(starts.sim.qpos, drawn.sim.qpos)
    sha = json.loads((data / "meta.json").read_text())["fields"]["qpos"]["sha256"]
    assert meta["dataset"]["sha256"]["qpos"] == sha and meta["history"] == table.START_HISTORY
    out = tmp_path / "t.json"
    bc = ["--starts", str(f), "--num-starts", "2", "--prior", "none", "--policy", "zero",
          "--runs", "1", "--bc-steps", "2", "--figures", "0", "--out", str(out)]  # fmt: skip
    assert table.main(bc) == 0
    doc = json.loads(out.read_text())
    assert doc["config"]["starts_file"]["path"].endswith("starts.npz")
    table.check_recorded_starts(doc["starts"], starts, out)  # the file's states, recorded
    assert {r["method"] for r in doc["rows"]} == {"zero"}
    # a table whose recorded starts are other states refuses the file
    doc["starts"]["qpos"][0][0] += 0.01
    out.write_text(json.dumps(doc))
    with pytest.raises(SystemExit, match="differ from those recorded"):
        table.main([*bc, "--merge"])
    with pytest.raises(SystemExit, match="differs from the 0 of the start file"):
        table.main([*bc, "--split-seed", "1"])
    with pytest.raises(SystemExit, match="holds 2 starts of seed 7, not 3"):
        table.main([*bc, "--num-starts", "3"])
    with pytest.raises(SystemExit):  # one source of starts
        table.parse_args(["--data", str(data), "--starts", str(f), "--policy", "zero"])
    with pytest.raises(SystemExit):
        table.parse_args(["--save-starts", str(f)])
    assert "draws the starts from --data" in capsys.readouterr().err


@pytest.mark.slow
def test_wm_num_steps_reaches_the_planner_and_keeps_its_own_slices(tmp_path, monkeypatch):
    """``--wm-num-steps 1`` end to end (one start, tiny budgets, CPU ~4 min): the agent that
    plans gets the world model with one Euler step (the shipped one has 3), the table records
    it, and a later run without the flag does not take its slices as its own."""
    import json

    from wpjax.data.generate import generate_play

    seen = []
    real_agent = table.ag.Agent

    def spy(wm, *a, **k):
        seen.append(wm.config.edm.num_steps)
        return real_agent(wm, *a, **k)

    monkeypatch.setattr(table.ag, "Agent", spy)
    data = generate_play("push_t", tmp_path / "play", hours=10 * 40 * 0.18 / 3600, seed=0,
                         envs=10, progress=False)  # fmt: skip
    out = tmp_path / "push_t_table.json"
    argv = ["--tiny", "--data", str(data), "--methods", "mcts_geometric", "--num-starts", "1",
            "--batch", "1", "--figures", "0", "--no-step-progress", "--out", str(out)]
    assert table.main([*argv, "--wm-num-steps", "1"]) == 0
    assert seen and set(seen) == {1}
    doc = json.loads(out.read_text())
    assert doc["config"]["wm_num_steps"] == 1
    assert all(r["complete"] and r["starts"] == 1 for r in doc["rows"])
    (t,) = doc["timing"]
    # the same table resumed without the flag: the one-step slice is not reused
    seen.clear()
    assert table.main([*argv, "--resume"]) == 0
    assert seen and set(seen) == {3}
    again = json.loads(out.read_text())
    assert "wm_num_steps" not in again["config"]
    (t2,) = again["timing"]
    assert t2["settings_digest"] != t["settings_digest"] and t2["complete"]


@pytest.mark.slow
def test_mpc_wm_num_steps_reaches_the_tracker_only(tmp_path, monkeypatch):
    """``--mpc-wm-num-steps 1 --mpc-fast-variance`` end to end (one start, tiny budgets, CPU
    ~4 min): the agent searches with the shipped 3-step world model and tracks with its 1-step
    sampler and one-pass statistics, and the table records the settings."""
    import json

    from wpjax.data.generate import generate_play

    seen = []
    real_agent = table.ag.Agent

    def spy(wm, *a, **k):
        tm = k.get("tracking_model")
        seen.append((wm.config.edm.num_steps, wm.config.denoiser.fast_variance,
                     tm.config.edm.num_steps, tm.config.denoiser.fast_variance))
        return real_agent(wm, *a, **k)

    monkeypatch.setattr(table.ag, "Agent", spy)
    data = generate_play("push_t", tmp_path / "play", hours=10 * 40 * 0.18 / 3600, seed=0,
                         envs=10, progress=False)  # fmt: skip
    out = tmp_path / "push_t_table.json"
    assert table.main(["--tiny", "--data", str(data), "--methods", "mcts_geometric",
                       "--num-starts", "1", "--batch", "1", "--figures", "0",
                       "--no-step-progress", "--mpc-wm-num-steps", "1", "--mpc-fast-variance",
                       "--out", str(out)]) == 0  # fmt: skip
    assert seen and set(seen) == {(3, False, 1, True)}
    doc = json.loads(out.read_text())
    assert doc["config"]["mpc_wm_num_steps"] == 1 and "wm_num_steps" not in doc["config"]
    assert doc["config"]["mpc_fast_variance"] is True
    assert all(r["complete"] and r["starts"] == 1 for r in doc["rows"])
