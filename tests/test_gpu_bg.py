"""scripts/gpu_bg.sh: gpu_jobs.sh detached, so that a chain of steps runs on across device
calls: `start` returns at once, the chain survives the end of the call that started it, and
`wait` returns what it wrote so far as one archive, with the chain's status (3 while it
runs)."""

from __future__ import annotations

import os
import signal
import subprocess
import tarfile
import time

from scripts import ROOT

FAKE_JOBS = """#!/usr/bin/env bash
# a stand-in gpu_jobs.sh: OUT BUDGET then steps, each "sleep:S" or "fail"
OUT=$1; shift 2
mkdir -p "$OUT/figures"
echo "call GPU_BG=${GPU_BG:-} SCENE=${SCENE:-}" > "$OUT/gpu.txt"
for s in "$@"; do
  case $s in
    sleep:*) sleep "${s#sleep:}"; echo "slept ${s#sleep:}" >> "$OUT/steps.log"
             echo png > "$OUT/figures/f.png" ;;
    fail) echo "failing"; exit 7 ;;
  esac
done
echo "all done"
"""


def checkout(tmp_path):
    work = tmp_path / "work"
    (work / "scripts").mkdir(parents=True)
    (work / "scripts" / "gpu_bg.sh").symlink_to(ROOT / "scripts" / "gpu_bg.sh")
    (work / "scripts" / "gpu_jobs.sh").write_text(FAKE_JOBS)
    return work


def bg(work, *args, env=None, new_session=False):
    return subprocess.run(["bash", "scripts/gpu_bg.sh", *args], cwd=work, capture_output=True,
                          text=True, env={**os.environ, **(env or {})}, timeout=60,
                          start_new_session=new_session)  # fmt: skip


def members(tgz):
    with tarfile.open(tgz) as t:
        return {m.name: (t.extractfile(m).read().decode() if m.isfile() else None)
                for m in t.getmembers()}  # fmt: skip


def test_the_chain_runs_on_after_the_call_and_wait_returns_it(tmp_path):
    work = checkout(tmp_path)
    # the call that starts it is a session of its own, killed as a whole when it returns
    call = subprocess.Popen(["bash", "-c", "bash scripts/gpu_bg.sh start 100 sleep:1 sleep:1;"
                             " sleep 30"], cwd=work, start_new_session=True,
                            env={**os.environ, "SCENE": "push_cubes"},
                            stdout=subprocess.PIPE, text=True)  # fmt: skip
    for _ in range(100):
        if (work / "runs" / "bg" / "pid").is_file():
            break
        time.sleep(0.1)
    time.sleep(0.3)
    os.killpg(call.pid, signal.SIGKILL)  # what the device tool does to a call's processes
    call.wait()
    r = bg(work, "start", "100", "sleep:1")  # one chain at a time
    assert r.returncode == 1 and "a chain is running" in r.stdout
    out = tmp_path / "out1"
    r = bg(work, "wait", str(out), "0")
    assert r.returncode == 3 and "still running" in r.stdout
    r = bg(work, "wait", str(tmp_path / "out2"), "20")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "the chain ended with 0" in r.stdout and "all done" in r.stdout
    got = members(tmp_path / "out2" / "bg_out.tgz")
    assert got["out/steps.log"] == "slept 1\nslept 1\n"
    assert got["out/gpu.txt"] == "call GPU_BG=1 SCENE=push_cubes\n"  # its settings passed on
    assert "out/figures/f.png" in got and "all done" in got["log"]
    assert os.listdir(tmp_path / "out2") == ["bg_out.tgz"]  # one file comes back


def test_a_failed_chain_returns_its_status_and_a_new_start_replaces_it(tmp_path):
    work = checkout(tmp_path)
    assert bg(work, "wait", str(tmp_path / "o"), "1").returncode == 1  # nothing started
    assert bg(work, "start", "100", "sleep:0", "fail").returncode == 0
    r = bg(work, "wait", str(tmp_path / "o"), "20")
    assert r.returncode == 7 and "the chain ended with 7" in r.stdout and "failing" in r.stdout
    assert bg(work, "start", "100", "sleep:0").returncode == 0
    r = bg(work, "wait", str(tmp_path / "o"), "20")
    assert r.returncode == 0 and "failing" not in members(tmp_path / "o" / "bg_out.tgz")["log"]
    assert bg(work, "wait", str(tmp_path / "o"), "x").returncode == 2
    assert bg(work, "start", "100").returncode == 2  # no step: the usage
