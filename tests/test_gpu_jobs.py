"""scripts/gpu_jobs.sh: its steps as documented in its header, as checked up front and as
run agree, and a mistyped step stops the call before anything runs."""

from __future__ import annotations

import os
import re
import subprocess

import pytest

from scripts import ROOT

SCRIPT = ROOT / "scripts" / "gpu_jobs.sh"


def test_documented_known_and_run_steps_agree():
    text = SCRIPT.read_text()
    header = text[: text.index("\nset -u")]
    documented = set()
    for line in re.findall(r"^#   ([a-z][a-z, ]*?) +[0-9]", header, re.M):
        documented |= {w.strip() for w in line.split(",")}
    known = set(re.search(r'^STEPS="([a-z ]+)"$', text, re.M).group(1).split())
    body = text[text.index('for s in "$@"; do\n  case $s in') :]
    run = set(re.findall(r"^    ([a-z]+)\)", body, re.M))
    assert known == run
    assert documented == run, (documented ^ run)


def test_a_mistyped_step_stops_the_call_before_it_starts(tmp_path):
    subprocess.run(["bash", "-n", str(SCRIPT)], check=True)
    out = tmp_path / "out"
    r = subprocess.run(["bash", str(SCRIPT), str(out), "10", "table", "tabel"],
                       capture_output=True, text=True, cwd=ROOT)  # fmt: skip
    assert r.returncode == 2 and "unknown step tabel" in r.stdout
    assert not out.exists()  # nothing ran: no output folder, no install
    r = subprocess.run(["bash", str(SCRIPT), str(out), "10", "profile"], capture_output=True,
                       text=True, cwd=ROOT,
                       env={**os.environ, "PROFILE_VARIANT": "fastvariance"})  # fmt: skip
    assert r.returncode == 2 and "unknown PROFILE_VARIANT=fastvariance" in r.stdout
    assert not out.exists()
    r = subprocess.run(["bash", str(SCRIPT), str(out), "10", "mpcsweep"], capture_output=True,
                       text=True, cwd=ROOT,
                       env={**os.environ, "MPC_VARIANTS": "fastvar euler1_fastvr"})  # fmt: skip
    assert r.returncode == 2 and "unknown MPC_VARIANTS entry euler1_fastvr" in r.stdout
    assert "known: base cmdbuf_while" in r.stdout and not out.exists()
    usage = subprocess.run(["bash", str(SCRIPT)], capture_output=True, text=True, cwd=ROOT)
    assert usage.returncode == 2 and "gpu_jobs.sh OUT BUDGET_S STEP" in usage.stdout


def test_the_call_is_recorded_with_its_settings_and_without_machine_paths(tmp_path):
    # run outside the checkout (nothing of the repository is touched); the call is printed
    # before anything is installed or imported, whatever happens after
    loop = re.search(r"^for v in (.*?); do$", SCRIPT.read_text(), re.M | re.S).group(1)
    knobs = set(loop.replace("\\\n", " ").split())
    # every setting the script reads from its environment is recorded
    text = SCRIPT.read_text()
    read = set(re.findall(r"\$\{([A-Z_][A-Z0-9_]*)", text)) - {"PYTHONPATH", "MUJOCO_GL"}
    assert read <= knobs, read - knobs
    assert {"COMMIT", "METHODS", "XLA_FLAGS", "DP_STEPS"} <= knobs
    env = {k: v for k, v in os.environ.items() if k not in knobs}
    env.update(METHODS="mcts_geometric mcts_progress", COMMIT="abc1234", DEMOS="100",
               JAX_COMPILATION_CACHE_DIR=str(tmp_path / "runs" / "jc"))
    r = subprocess.run(["bash", str(SCRIPT), str(tmp_path / "out"), "10", "tablebc"],
                       capture_output=True, text=True, cwd=tmp_path, env=env)  # fmt: skip
    first = r.stdout.splitlines()[0]
    assert first == ('call: COMMIT=abc1234 METHODS="mcts_geometric mcts_progress" '
                     "JAX_COMPILATION_CACHE_DIR=$PWD/runs/jc DEMOS=100 "
                     "bash scripts/gpu_jobs.sh $OUT 10 tablebc")
    assert str(tmp_path) not in first


def test_results_record_the_call_that_ran_them(monkeypatch):
    from wpjax.results import provenance

    monkeypatch.delenv("WPJAX_CALL", raising=False)
    assert "call" not in provenance("python x.py")
    monkeypatch.setenv("WPJAX_CALL", "bash scripts/gpu_jobs.sh $OUT 585 table")
    assert provenance("python x.py")["call"] == "bash scripts/gpu_jobs.sh $OUT 585 table"


def test_the_mpc_sweep_variants_are_the_ones_its_summary_describes():
    from scripts import load_script

    ms = load_script("mpc_sweep_summary", "eval/mpc_sweep_summary.py")
    block = re.search(r"^mpc_sweep=\((.*?)\)$", SCRIPT.read_text(), re.M | re.S).group(1)
    entries = [v.split(":", 1) for v in re.findall(r'"([a-z0-9_]+:[^"]*)"', block)]
    assert [n for n, _ in entries] == list(ms.CHANGES)  # the same variants, in the same order
    # those without XLA flags of their own run in one process: bench_planning knows them all
    bp = load_script("bench_planning", "eval/bench_planning.py")
    assert [n for n, flags in entries if not flags] == list(bp.MPC_VARIANTS)
    assert {n for n, flags in entries if flags} == {"cmdbuf_while", "cmdbuf_off"}


def test_mpcsweep_runs_the_flagged_variants_apart_and_the_others_in_one_process(tmp_path):
    """The step's shell logic with a stand-in python3 whose eval/bench_planning.py writes a
    result of the shape the script writes (every other command runs for real): the variants
    with XLA flags get a process and a file each, the others one process, and the summary
    covers them all."""
    import json
    import sys
    import tarfile

    fake = tmp_path / "bin" / "python3"
    fake.parent.mkdir()
    fake.write_text(f"""#!{sys.executable}
import json, os, sys
if len(sys.argv) > 1 and sys.argv[1] == "eval/bench_planning.py":
    a = sys.argv[2:]
    out = a[a.index("--out") + 1]
    vs = a[a.index("--mpc-variants") + 1:a.index("--out")] if "--mpc-variants" in a else [None]
    row = dict(what="mpc", batch=1, ms_per_update=100.0, compile_s=1.0, samples=16,
               iterations=10, window=4, target_ms=50.0, meets_target=False, wm_num_steps=3,
               fast_variance=False)
    rows = [dict(row, **({{}} if v is None else {{"variant": v}})) for v in vs]
    json.dump(dict(provenance=dict(command=" ".join(sys.argv), git_commit="abc",
                                   device="gpu: test"),
                   rows=rows, xla_flags=os.environ.get("XLA_FLAGS", "")), open(out, "w"))
    with open(os.path.join(os.path.dirname(out), "calls.txt"), "a") as f:
        f.write(" ".join(vs if vs != [None] else ["one"]) + "\\n")
    sys.exit(0)
os.execv({sys.executable!r}, [{sys.executable!r}, *sys.argv[1:]])
""")
    fake.chmod(0o755)
    work = tmp_path / "work"
    work.mkdir()
    for d in ("eval", "wpjax", "scripts"):  # the step runs in the checkout it is given
        (work / d).symlink_to(ROOT / d)
    env = {**os.environ, "PATH": f"{fake.parent}:{os.environ['PATH']}",
           "MPC_VARIANTS": "base cmdbuf_off euler1_window2"}
    env.pop("WHEELS", None)
    r = subprocess.run(["bash", str(SCRIPT), str(tmp_path / "out"), "200", "mpcsweep"],
                       capture_output=True, text=True, cwd=work, env=env)  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    sweep = work / "runs" / "mpcsweep"
    assert (sweep / "calls.txt").read_text().splitlines() == ["one", "base euler1_window2"]
    assert (sweep / "bench_mpc_cmdbuf_off.json").is_file()
    cmdbuf = json.loads((sweep / "bench_mpc_cmdbuf_off.json").read_text())
    assert "--xla_gpu_enable_command_buffer=" in cmdbuf["xla_flags"]
    doc = json.loads((sweep / "mpc_sweep.json").read_text())
    assert [r["variant"] for r in doc["rows"]] == ["base", "cmdbuf_off", "euler1_window2"]
    with tarfile.open(tmp_path / "out" / "mpcsweep.tgz") as t:
        assert "mpcsweep/mpc_sweep.json" in t.getnames()


def stand_in(tmp_path, intercept: str):
    """A checkout whose python3 runs ``intercept`` (Python source that ends with
    ``sys.exit`` for the scripts it stands in for) and execs the real interpreter otherwise.
    Returns the checkout and the environment to run gpu_jobs.sh in."""
    import sys

    fake = tmp_path / "bin" / "python3"
    fake.parent.mkdir()
    fake.write_text(f"#!{sys.executable}\nimport json, os, sys, time\n{intercept}\n"
                    f"os.execv({sys.executable!r}, [{sys.executable!r}, *sys.argv[1:]])\n")
    fake.chmod(0o755)
    work = tmp_path / "work"
    work.mkdir()
    for d in ("eval", "wpjax", "scripts", "configs", "train"):
        (work / d).symlink_to(ROOT / d)
    env = {**os.environ, "PATH": f"{fake.parent}:{os.environ['PATH']}"}
    env.pop("WHEELS", None)
    env.pop("SCENE", None)
    return work, env


TRAINERS = """
if len(sys.argv) > 1 and sys.argv[1].startswith("train/"):
    a = sys.argv[2:]
    out = a[a.index("--out") + 1]
    os.makedirs(os.path.join(out, "params"))
    t0 = time.time()
    if sys.argv[1] == "train/world_model.py":  # its first steps logged, then 2 s more
        time.sleep(0.5)
        open(os.path.join(out, "metrics.jsonl"), "w").write('{"step": 100}\\n')
        logged = time.time()
        time.sleep(2.0)
    else:
        logged = None
        time.sleep(1.0)
    json.dump(dict(script=sys.argv[1], start=t0, end=time.time(), argv=a, logged=logged,
                   fraction=os.environ.get("XLA_PYTHON_CLIENT_MEM_FRACTION")),
              open(os.path.join(out, "ran.json"), "w"))
    sys.exit(0)
"""


def fake_trainers(tmp_path):
    """:func:`stand_in` with trainers that take a second or two (the world model logs its
    first steps after 0.5 s); each records its argv, times and memory share in its run's
    ran.json."""
    return stand_in(tmp_path, TRAINERS)


@pytest.mark.parametrize("minutes, expected", [("6", 6), ("auto", 2)])
def test_models_trains_the_three_at_once_each_with_a_share_of_the_memory(tmp_path, minutes,
                                                                         expected):
    """The models step with stand-in trainers (:func:`fake_trainers`): the prior and the
    encoder start once the world model has logged its first steps, the three then run at the
    same time, each with its memory share, and their runs come back in one archive without
    their parameters. WM_MINUTES=auto gives the world model the whole minutes that the budget
    (200 s) holds after 70 s for its start and export: 2."""
    import json
    import tarfile

    work, env = fake_trainers(tmp_path)
    env.update(SCENE="push_cubes", WM_MINUTES=minutes)
    r = subprocess.run(["bash", str(SCRIPT), str(tmp_path / "out"), "200", "models"],
                       capture_output=True, text=True, cwd=work, env=env)  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    assert "=== wmfid" not in r.stdout  # the fidelity evaluations are push-T's alone
    ran = {k: json.loads((work / "runs" / f"{k}_push_cubes" / "ran.json").read_text())
           for k in ("wm", "prior", "encoder")}  # fmt: skip
    assert {k: v["fraction"] for k, v in ran.items()} == {"wm": ".5", "prior": ".2",
                                                          "encoder": ".2"}
    assert max(v["start"] for v in ran.values()) < min(v["end"] for v in ran.values())
    # the others start once the world model has logged (its compile done)
    assert min(ran["prior"]["start"], ran["encoder"]["start"]) >= ran["wm"]["logged"]
    assert f"train.max_minutes={expected}" in ran["wm"]["argv"]
    assert ran["prior"]["argv"][ran["prior"]["argv"].index("--config") + 1] == \
        "configs/prior_push_cubes.py"
    # one archive of the three runs, without their parameters (they stay on the machine)
    assert not list((tmp_path / "out").glob("*_run.tgz"))
    with tarfile.open(tmp_path / "out" / "models_push_cubes.tgz") as t:
        names = t.getnames()
    assert {f"{k}_push_cubes/ran.json" for k in ("wm", "prior", "encoder")} <= set(names)
    assert not [n for n in names if "/params" in n]
    assert (work / "runs" / "prior_push_cubes" / "params").is_dir()


def test_gymtrain_trains_the_world_model_and_the_prior_at_once_on_gym_pusht(tmp_path):
    """gymtrain is the models step for gym-pusht's play data without an encoder: the prior
    (gym-pusht's colours) starts once the world model has logged, and the two come back in
    one archive."""
    import json
    import tarfile

    work, env = fake_trainers(tmp_path)
    env.update(WM_MINUTES="auto")
    r = subprocess.run(["bash", str(SCRIPT), str(tmp_path / "out"), "200", "gymtrain"],
                       capture_output=True, text=True, cwd=work, env=env)  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    ran = {k: json.loads((work / "runs" / f"{k}_gym_pusht" / "ran.json").read_text())
           for k in ("wm", "prior")}  # fmt: skip
    assert not (work / "runs" / "encoder_gym_pusht").exists()
    assert ran["prior"]["start"] >= ran["wm"]["logged"] and \
        ran["prior"]["start"] < ran["wm"]["end"]  # fmt: skip
    wm, prior = ran["wm"]["argv"], ran["prior"]["argv"]
    assert wm[wm.index("--data") + 1] == "data/gym_pusht_play"
    assert wm[wm.index("--config") + 1] == "configs/world_model_push_t.py"
    assert "train.max_minutes=2" in wm
    assert prior[prior.index("--config") + 1] == "configs/prior_gym_pusht.py"
    with tarfile.open(tmp_path / "out" / "models_gym_pusht.tgz") as t:
        names = t.getnames()
    assert {"wm_gym_pusht/ran.json", "prior_gym_pusht/ran.json"} <= set(names)
    assert not [n for n in names if "/params" in n]


SCENE_EVAL = """
if len(sys.argv) > 1 and sys.argv[1] == "eval/push_cubes.py":
    a = sys.argv[2:]
    out = a[a.index("--out") + 1]
    env = os.environ.get
    ran = dict(argv=a, start=time.time(), preallocate=env("XLA_PYTHON_CLIENT_PREALLOCATE"),
               fraction=env("XLA_PYTHON_CLIENT_MEM_FRACTION"))
    json.dump(ran, open(out, "w"))
    sys.exit(0)
"""


def test_modelseval_starts_the_evaluation_with_the_trainers_to_wait_for_their_models(tmp_path):
    """modelseval is the models step with eval/push_cubes.py started beside the prior and the
    encoder (after the world model has logged), with --wait-for-models and its memory
    allocated as it needs it; its results and the models' archive come back. Another scene
    is refused before anything runs."""
    import json
    import tarfile

    work, env = stand_in(tmp_path, TRAINERS + SCENE_EVAL)
    env.update(SCENE="push_cubes", WM_MINUTES="6")
    r = subprocess.run(["bash", str(SCRIPT), str(tmp_path / "out"), "300", "modelseval"],
                       capture_output=True, text=True, cwd=work, env=env)  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    ran = {k: json.loads((work / "runs" / f"{k}_push_cubes" / "ran.json").read_text())
           for k in ("wm", "prior", "encoder")}  # fmt: skip
    ev = json.loads((tmp_path / "out" / "push_cubes.json").read_text())
    assert ev["start"] >= ran["wm"]["logged"] and ev["start"] < ran["prior"]["end"]
    assert ev["preallocate"] == "false" and ev["fraction"] is None
    a = ev["argv"]
    assert a[a.index("--wait-for-models") + 1] == "600"
    assert a[a.index("--starts") + 1] == "eval/starts/push_cubes_seed11.npz"
    assert 250 < int(a[a.index("--time-limit") + 1]) < 300  # the chain's budget (300 s) left
    with tarfile.open(tmp_path / "out" / "models_push_cubes.tgz") as t:
        assert "prior_push_cubes/ran.json" in t.getnames()
    env.update(SCENE="push_chain")
    r = subprocess.run(["bash", str(SCRIPT), str(tmp_path / "out2"), "300", "modelseval"],
                       capture_output=True, text=True, cwd=work, env=env)  # fmt: skip
    assert r.returncode == 2 and "modelseval: SCENE=push_chain is not push_cubes" in r.stdout
    assert not (work / "runs" / "wm_push_chain").exists()


PIPELINE = """
if len(sys.argv) > 1 and sys.argv[1] == "train/push_t_pipeline.py":
    a = sys.argv[2:]
    root = a[a.index("--root") + 1]
    for d in ("logs", "wm/params", "wm/checkpoints", "data/push_t_play", "prior/params"):
        os.makedirs(os.path.join(root, d), exist_ok=True)
    for f in ("logs/world_model.log", "wm/metrics.jsonl", "wm/params/config.json",
              "data/push_t_play/meta.json", "pipeline_timing.json"):
        open(os.path.join(root, f), "w").write("x")
    json.dump(a, open(os.path.join(root, "argv.json"), "w"))
    sys.exit(0)
"""


def test_pipeline_runs_the_training_stages_and_returns_the_run_without_models(tmp_path):
    """The pipeline step with a stand-in train/push_t_pipeline.py: every stage but the table,
    three at once by default, and the run comes back without parameters, checkpoints or
    data."""
    import json
    import tarfile

    work, env = stand_in(tmp_path, PIPELINE)
    r = subprocess.run(["bash", str(SCRIPT), str(tmp_path / "out"), "200", "pipeline"],
                       capture_output=True, text=True, cwd=work, env=env)  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    argv = json.loads((work / "runs" / "pipeline" / "argv.json").read_text())
    stages = argv[argv.index("--stages") + 1:]
    assert "table" not in stages and {"play", "world_model", "demos", "act"} <= set(stages)
    assert argv[argv.index("--jobs") + 1] == "3"
    with tarfile.open(tmp_path / "out" / "pipeline.tgz") as t:
        names = set(t.getnames())
    assert {"pipeline/logs/world_model.log", "pipeline/wm/metrics.jsonl",
            "pipeline/pipeline_timing.json"} <= names  # fmt: skip
    assert not [n for n in names if "/params" in n or "/checkpoints" in n or "/data" in n]


RECORDER = """
if len(sys.argv) > 1 and sys.argv[1] in ("train/world_model.py", "eval/world_model_fidelity.py",
                                         "eval/bench_planning.py", "eval/push_t_table.py"):
    a = sys.argv[2:]
    out = a[a.index("--out") + 1]
    if sys.argv[1].startswith("train/"):
        for d in ("params", "checkpoints/5"):
            os.makedirs(os.path.join(out, d))
        open(os.path.join(out, "metrics.jsonl"), "w").write("{}")
    else:
        os.makedirs(os.path.dirname(out), exist_ok=True)
        open(out, "w").write("{}")
    with open("runs/calls.jsonl", "a") as f:
        f.write(json.dumps([sys.argv[1], *a]) + "\\n")
    sys.exit(0)
"""


def test_lean_trains_the_mpc_model_and_tune_tracks_in_it(tmp_path):
    """The lean step with stand-ins: trains configs/world_model_push_t_lean.py, measures its
    one-step fidelity and the MPC update tracking in it, and returns the run without its
    checkpoints; tune with MPC_WM tracks in it (its own file) within TUNE_LIMIT."""
    import json
    import tarfile

    work, env = stand_in(tmp_path, RECORDER)
    (work / "runs").mkdir()
    env.update(MPC_WM="runs/wm_lean_push_t/params", REPLANS="4", MPC_WM_NUM_STEPS="1",
               MPC_ITERATIONS="10", TUNE_LIMIT="800", LEAN_MINUTES="7")
    r = subprocess.run(["bash", str(SCRIPT), str(tmp_path / "out"), "900", "lean", "tune"],
                       capture_output=True, text=True, cwd=work, env=env)  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    calls = [json.loads(x) for x in (work / "runs" / "calls.jsonl").read_text().splitlines()]
    assert [c[0] for c in calls] == ["train/world_model.py", "eval/world_model_fidelity.py",
                                     "eval/bench_planning.py", "eval/bench_planning.py",
                                     "eval/push_t_table.py"]  # fmt: skip
    train, fid, mpc, variants, tune = calls
    assert train[train.index("--config") + 1] == "configs/world_model_push_t_lean.py"
    assert "train.max_minutes=7" in train
    lean = "runs/wm_lean_push_t/params"
    assert fid[fid.index("--params") + 1] == lean and fid[fid.index("--num-steps") + 1] == "1"
    assert mpc[mpc.index("--mpc-world-model") + 1] == lean
    assert mpc[mpc.index("--wm-num-steps") + 1] == "1"
    assert "lean3_euler1" in variants[variants.index("--mpc-variants") + 1:]
    assert tune[tune.index("--mpc-world-model") + 1] == lean
    assert tune[tune.index("--mpc-wm-num-steps") + 1] == "1"
    name = "tune_mcts_geometric_seed8_r4_m1_i10_lean.json"
    assert tune[tune.index("--out") + 1] == f"runs/tune/{name}"
    assert 700 < float(tune[tune.index("--time-limit") + 1]) <= 795
    with tarfile.open(tmp_path / "out" / "wm_lean_push_t_run.tgz") as t:
        names = t.getnames()
    assert "wm_lean_push_t/params" in names and not [n for n in names if "checkpoints" in n]
    assert (tmp_path / "out" / name).is_file()
