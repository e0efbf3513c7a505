"""scripts/gpu_jobs.sh: its steps as documented in its header, as checked up front and as
run agree, and a mistyped step stops the call before anything runs."""

from __future__ import annotations

import os
import re
import subprocess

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
    names = [v.split(":")[0] for v in re.findall(r'"([a-z0-9_]+:[^"]*)"', block)]
    assert names == list(ms.CHANGES)  # the same variants, in the same order
