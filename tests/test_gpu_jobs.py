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
    usage = subprocess.run(["bash", str(SCRIPT)], capture_output=True, text=True, cwd=ROOT)
    assert usage.returncode == 2 and "gpu_jobs.sh OUT BUDGET_S STEP" in usage.stdout
