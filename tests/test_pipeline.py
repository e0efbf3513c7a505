"""The push-T pipeline command: its stages, their order, skipping and errors (no training)."""

import pytest

from scripts import load_script

# as a script (the other tests' way): the suite does not put the repository on sys.path, so
# `from train import ...` worked only after another test file's import had
pp = load_script("push_t_pipeline", "train/push_t_pipeline.py")


def test_stages_run_in_dependency_order_with_their_documented_commands(tmp_path):
    st = pp.stages(tmp_path, tiny=False, minutes=pp.MINUTES)
    names = [s.name for s in st]
    assert names == ["play", "world_model", "prior", "tracker", "encoder", "encoder_turns_any",
                     "demos", "progress", "progress_turns_any", "diffusion_policy", "act",
                     "table"]  # fmt: skip
    pos = {n: i for i, n in enumerate(names)}
    for s in st:
        assert all(pos[n] < pos[s.name] for n in s.needs), s.name
    wm = st[1].command
    assert wm[:3] == ["train/world_model.py", "--config", "configs/world_model_push_t.py"]
    assert "train.max_minutes=15.0" in wm and str(tmp_path / "data" / "push_t_play") in wm
    by = {s.name: s.command for s in st}
    # the progress reward learns from the demonstrations, as the shipped one did
    assert by["progress"][2] == "configs/progress_push_t_demos.py"
    assert str(tmp_path / "data" / "push_t_demos") in by["progress"]
    # the turned-frame fine-tunes start from the pipeline's own runs, not the shipped ones
    for name, base, config in [("encoder_turns_any", "encoder", "encoder_push_t_turns_any"),
                               ("progress_turns_any", "progress", "progress_push_t_turns_any")]:
        assert by[name][2] == f"configs/{config}.py"
        assert by[name][-1] == f"init={tmp_path / base / 'params'}"
        assert base in dict((s.name, s.needs) for s in st)[name]
    table = by["table"]
    for flag, out in [("--encoder-turns-any", "encoder_turns_any"),
                      ("--progress-turns-any", "progress_turns_any")]:
        assert table[table.index(flag) + 1] == str(tmp_path / out / "params")
    tiny = pp.stages(tmp_path, tiny=True, minutes=pp.TINY_MINUTES)
    assert all("_push_t" not in " ".join(s.command) for s in tiny)
    assert "--tiny" in tiny[-1].command
    for s in [*st, *tiny]:  # every config named exists
        if "--config" in s.command:
            assert (pp.ROOT / s.command[s.command.index("--config") + 1]).is_file(), s.name


def test_dry_run_prints_and_complete_stages_are_skipped(tmp_path, capsys):
    done = tmp_path / "prior" / "params"
    done.mkdir(parents=True)
    (done / "config.json").write_text("{}")
    assert pp.main(["--root", str(tmp_path), "--dry-run", "--stages", "prior", "tracker"]) == 0
    out = capsys.readouterr().out
    assert "prior: complete" in out and "tracker: train/tracker.py" in out
    assert "world_model" not in out
    assert pp.main(["--root", str(tmp_path), "--dry-run", "--stages", "prior",
                    "--redo", "prior"]) == 0  # fmt: skip
    assert "prior: train/prior.py" in capsys.readouterr().out


def test_a_stage_whose_inputs_are_missing_stops_the_pipeline(tmp_path, capsys):
    assert pp.main(["--root", str(tmp_path), "--stages", "world_model"]) == 2
    assert "needs ['play'] first" in capsys.readouterr().err


@pytest.mark.parametrize("argv, match", [
    (["--stages", "nope"], "unknown stages"),
    (["--minutes", "world_model=x"], "not a number"),
    (["--minutes", "demos=3"], "unknown trainer"),
    (["--minutes", "prior=0"], "must be > 0"),
    (["--starts", "no/such.npz"], "no file no/such.npz"),
    (["--tiny", "--starts", "eval/starts/push_t_seed7.npz"], "16-pixel"),
])  # fmt: skip
def test_bad_arguments_are_named(tmp_path, capsys, argv, match):
    with pytest.raises(SystemExit):
        pp.parse_args(["--root", str(tmp_path), *argv])
    assert match in capsys.readouterr().err


def test_a_partial_table_is_not_complete(tmp_path):
    """The table is rewritten after every slice of starts: it counts as done only when every
    method in it has all its starts, and the pipeline resumes it."""
    import json

    table = pp.stages(tmp_path, tiny=False, minutes=pp.MINUTES)[-1]
    assert table.name == "table" and "--resume" in table.command
    assert not table.complete()
    doc = {"rows": [], "timing": [{"source": "mcts_geometric", "complete": False}]}
    table.done.write_text(json.dumps(doc))
    assert not table.complete()
    doc["timing"] = [{"source": "mcts_geometric", "complete": True}, {"source": "act"}]
    table.done.write_text(json.dumps(doc))
    assert table.complete()
    table.done.write_text("{not json")
    assert not table.complete()


def test_the_table_runs_on_the_committed_starts_unless_told_otherwise(tmp_path):
    table = pp.parse_args(["--root", str(tmp_path)]).all[-1].command
    i = table.index("--starts")
    assert table[i + 1] == str(pp.STARTS) and "--data" not in table
    # the goal-only turned progress reward is not a stage: no shipped one stands in
    assert table[table.index("--progress-turns") + 1] == "none"
    assert (pp.ROOT / pp.STARTS).is_file()
    table = pp.parse_args(["--root", str(tmp_path), "--starts", "data"]).all[-1].command
    assert table[table.index("--data") + 1] == str(tmp_path / "data" / "push_t_play")
    assert "--starts" not in table
    tiny = pp.parse_args(["--root", str(tmp_path), "--tiny"]).all[-1].command
    assert "--data" in tiny and "--starts" not in tiny


@pytest.mark.slow
def test_the_tiny_pipeline_runs_every_stage_and_a_second_run_skips_them(tmp_path, capsys):
    """Every stage for real with the tiny configs (about 11 minutes on a 2-core CPU): the
    fine-tunes start from the pipeline's own runs, the table has a complete row for every model
    the pipeline trains, and a second run finds every stage complete."""
    import json

    root = tmp_path / "pp"
    assert pp.main(["--root", str(root), "--tiny"]) == 0
    st = pp.stages(root, tiny=True, minutes=pp.TINY_MINUTES)
    assert all(s.complete() for s in st), [s.name for s in st if not s.complete()]
    for run, base in [("encoder_turns_any", "encoder"), ("progress_turns_any", "progress")]:
        config = json.loads((root / run / "config.json").read_text())
        assert config["init"] == str(root / base / "params")
    doc = json.loads((root / "push_t_table.json").read_text())
    methods = [t["method"] for t in doc["timing"]]
    assert methods == ["mcts_geometric", "mcts_progress", "mcts_progress_turns_any",
                       "mcts_latent_masked", "mcts_latent_masked_turns_any",
                       "diffusion_policy", "act"]  # fmt: skip
    assert all(t["complete"] for t in doc["timing"])
    capsys.readouterr()
    assert pp.main(["--root", str(root), "--tiny"]) == 0
    out = capsys.readouterr().out
    assert all(f"{s.name}: complete" in out for s in st), out


def test_the_progress_fine_tune_config_is_the_shipped_checkpoints_recipe():
    """``configs/progress_push_t_turns_any.py`` is the command that made the shipped
    ``checkpoints/progress_push_t_turns_any`` (its provenance), written as a config."""
    import json
    import shlex

    from wpjax.config import apply_overrides, diff, load_config

    prov = json.loads((pp.ROOT / "checkpoints/progress_push_t_turns_any/config.json")
                      .read_text())["provenance"]  # fmt: skip
    argv = shlex.split(prov["commands"][-1])
    i = argv.index("--config")
    made = apply_overrides(load_config(pp.ROOT / argv[i + 1]),
                           [a for a in argv if "=" in a and not a.startswith("-")])
    assert diff(made, load_config(pp.ROOT / "configs/progress_push_t_turns_any.py")) == []


def _fake_stages(root, commands):
    return [pp.Stage(name, ["-c", code], root / f"{name}.done") for name, code in commands]


def test_every_stage_run_is_timed_in_a_file(tmp_path, monkeypatch):
    """Each stage run lands in ``pipeline_timing.json``: done and failed ones with their exit
    status, and the sums by stage over runs (a stage resumed over several calls)."""
    import json

    ok = f"open({str(tmp_path / 'a.done')!r}, 'w').write('x')"
    monkeypatch.setattr(pp, "stages", lambda root, *a, **k: _fake_stages(
        root, [("a", ok), ("b", "raise SystemExit(3)")]))  # fmt: skip
    assert pp.main(["--root", str(tmp_path)]) == 3
    doc = json.loads((tmp_path / "pipeline_timing.json").read_text())
    assert [(r["stage"], r["status"], r["exit"]) for r in doc["runs"]] == [("a", "done", 0),
                                                                           ("b", "failed", 3)]
    assert all(r["minutes"] >= 0 and r["started"] <= r["ended"] for r in doc["runs"])
    assert pp.main(["--root", str(tmp_path)]) == 3  # a is complete and skipped: b again
    doc = json.loads((tmp_path / "pipeline_timing.json").read_text())
    assert [r["stage"] for r in doc["runs"]] == ["a", "b", "b"]
    runs_b = [r["minutes"] for r in doc["runs"] if r["stage"] == "b"]
    assert doc["minutes_by_stage"]["b"] == pytest.approx(sum(runs_b))
    assert doc["minutes_total"] == pytest.approx(sum(doc["minutes_by_stage"].values()))


def test_a_terminated_pipeline_records_the_stage_it_stopped(tmp_path, monkeypatch):
    """SIGTERM (what ``timeout`` sends) during a stage kills the stage, records it as
    interrupted with the minutes it ran, and exits 143, so the next run resumes it."""
    import json
    import os
    import signal
    import threading

    monkeypatch.setattr(pp, "stages", lambda root, *a, **k: _fake_stages(
        root, [("slow", "import time; time.sleep(60)")]))  # fmt: skip
    before = signal.getsignal(signal.SIGTERM)
    timer = threading.Timer(2.0, os.kill, (os.getpid(), signal.SIGTERM))
    timer.start()
    try:
        assert pp.main(["--root", str(tmp_path)]) == 143
    finally:
        timer.cancel()
    (run,) = json.loads((tmp_path / "pipeline_timing.json").read_text())["runs"]
    assert run["stage"] == "slow" and run["status"] == "interrupted"
    assert 0 < run["minutes"] < 0.5
    assert signal.getsignal(signal.SIGTERM) == before  # the handler is restored


def test_jobs_runs_ready_stages_at_once_each_with_its_memory_share_and_log(tmp_path,
                                                                          monkeypatch):
    """``--jobs 2``: independent stages overlap, a stage waits for those it needs, each
    process gets its memory share, its output goes to its log, and every run is timed; a
    failed stage starts nothing more and its exit status is the pipeline's."""
    import json

    def code(name, sleep, rc=0):
        done = tmp_path / f"{name}.done"
        return ("import json, os, time; t0 = time.time(); "
                f"print('hello from {name}'); time.sleep({sleep}); "
                f"json.dump(dict(start=t0, end=time.time(), "
                f"share=os.environ.get('XLA_PYTHON_CLIENT_MEM_FRACTION')), "
                f"open({str(done)!r}, 'w')) if {rc} == 0 else None; raise SystemExit({rc})")

    def fake(root, *a, **k):
        return [pp.Stage("world_model", ["-c", code("world_model", 1.5)],
                         root / "world_model.done"),
                pp.Stage("prior", ["-c", code("prior", 0.5)], root / "prior.done"),
                pp.Stage("act", ["-c", code("act", 0.2)], root / "act.done", ("prior",))]

    monkeypatch.setattr(pp, "stages", fake)
    assert pp.main(["--root", str(tmp_path), "--jobs", "2"]) == 0
    ran = {n: json.loads((tmp_path / f"{n}.done").read_text())
           for n in ("world_model", "prior", "act")}  # fmt: skip
    assert ran["prior"]["start"] < ran["world_model"]["end"]  # at once
    assert ran["act"]["start"] >= ran["prior"]["end"]  # after what it needs
    assert ran["world_model"]["share"] == "0.45" and ran["prior"]["share"] == "0.15"
    assert "hello from prior" in (tmp_path / "logs" / "prior.log").read_text()
    doc = json.loads((tmp_path / "pipeline_timing.json").read_text())
    assert sorted(r["stage"] for r in doc["runs"]) == ["act", "prior", "world_model"]
    assert all(r["status"] == "done" for r in doc["runs"])
    # a failure: the stage after it does not start
    monkeypatch.setattr(pp, "stages", lambda root, *a, **k: [
        pp.Stage("prior", ["-c", code("prior", 0.1, rc=4)], root / "p2.done"),
        pp.Stage("act", ["-c", code("act", 0.1)], root / "a2.done", ("prior",))])
    assert pp.main(["--root", str(tmp_path), "--jobs", "2"]) == 4
    assert not (tmp_path / "a2.done").exists()
    # a stage whose inputs are neither there nor chosen to run
    monkeypatch.setattr(pp, "stages", lambda root, *a, **k: [
        pp.Stage("prior", ["-c", code("prior", 0.1)], root / "p3.done"),
        pp.Stage("act", ["-c", code("act", 0.1)], root / "a3.done", ("prior",))])
    assert pp.main(["--root", str(tmp_path), "--jobs", "2", "--stages", "act"]) == 2
    with pytest.raises(SystemExit):
        pp.parse_args(["--root", str(tmp_path), "--jobs", "0"])


def test_jobs_waits_for_a_stage_run_again_even_if_its_old_output_is_there(tmp_path,
                                                                          monkeypatch):
    """``--jobs`` with ``--redo``: a stage whose output exists from an earlier run, run again,
    is not taken as complete by the stages that need it while it runs."""
    import json

    prior_done = tmp_path / "prior.done"
    prior_done.write_text("{}")  # an earlier run's output
    code_prior = ("import json, time; t0 = time.time(); time.sleep(1.0); "
                  f"json.dump(dict(end=time.time()), open({str(prior_done)!r}, 'w'))")
    act_done = tmp_path / "act.done"
    code_act = ("import json, time; "
                f"json.dump(dict(start=time.time()), open({str(act_done)!r}, 'w'))")
    monkeypatch.setattr(pp, "stages", lambda root, *a, **k: [
        pp.Stage("prior", ["-c", code_prior], prior_done),
        pp.Stage("act", ["-c", code_act], act_done, ("prior",))])
    assert pp.main(["--root", str(tmp_path), "--jobs", "2", "--redo", "prior"]) == 0
    assert json.loads(act_done.read_text())["start"] >= json.loads(prior_done.read_text())["end"]


def test_an_interrupted_trainer_resumes_with_what_is_left_of_its_budget(tmp_path, monkeypatch):
    """A trainer's interrupted runs (since it last finished) count against its minutes: the
    next run gets the rest (at least one minute); a finished run resets the count, and
    ``--redo`` gives a whole budget."""
    import json

    every = pp.stages(tmp_path, tiny=False, minutes=pp.MINUTES)  # the real trainers' budgets
    assert {s.name: s.minutes for s in every if s.minutes is not None} == pp.MINUTES
    out = tmp_path / "argv.json"
    code = (f"import json, sys; json.dump(sys.argv[1:], open({str(out)!r}, 'w')); "
            f"open({str(tmp_path / 't.done')!r}, 'w').write('x')")  # fmt: skip
    monkeypatch.setattr(pp, "stages", lambda root, *a, **k: [
        pp.Stage("t", ["-c", code, "train.max_minutes=10.0"], root / "t.done", minutes=10.0)])

    def timing(*runs):
        (tmp_path / "pipeline_timing.json").write_text(json.dumps({"runs": [
            dict(stage=s, status=st, minutes=m) for s, st, m in runs]}))  # fmt: skip

    def budget(*argv):
        (tmp_path / "t.done").unlink(missing_ok=True)
        assert pp.main(["--root", str(tmp_path), *argv]) == 0
        (arg,) = [a for a in json.loads(out.read_text()) if a.startswith("train.max_minutes=")]
        return float(arg.partition("=")[2])

    assert budget() == 10.0  # no runs recorded
    timing(("t", "interrupted", 4.0), ("t", "failed", 1.0), ("u", "interrupted", 3.0),
           ("t", "interrupted", 2.5))  # fmt: skip
    assert budget() == 3.5  # 10 - 4 - 2.5: failed runs and other stages do not count
    timing(("t", "interrupted", 4.0), ("t", "done", 6.0), ("t", "interrupted", 1.5))
    assert budget() == 8.5  # only since the last finished run
    timing(("t", "interrupted", 9.7))
    assert budget() == 1.0  # at least a minute, to restore and export
    assert budget("--redo", "t") == 10.0  # run again: another whole budget
