#!/usr/bin/env bash
# scripts/gpu_jobs.sh detached on the GPU machine: one chain of steps that runs on across the
# device tool's calls (10 minutes each) without stopping between them.
#
#   bash scripts/gpu_bg.sh start BUDGET_S STEP...  # starts the chain and returns
#   bash scripts/gpu_bg.sh wait OUT WAIT_S          # waits for it, returns what it wrote so far
#
# Called one step at a time, each call's scripts/gpu_jobs.sh ends with the call: a step
# that would not end within the call is not started (sceneeval's slices, gymeval's
# episodes), the rest of the call is idle, and the next call compiles the program again. On
# an H100 in December 2026, push-cubes' three evaluation calls left 30-100 s each unused
# and spent 40 s each compiling from the cache. The device tool lets a process that started
# its own session run on between calls while the machine stays warm (the next call within
# its 30 s idle time), so here gpu_jobs.sh runs under setsid with the whole chain's budget:
# `start` launches it with the settings of its environment (WHEELS, SCENE, ...) and GPU_BG=1
# (recorded in the results' `call`), into runs/bg/out/ on the machine, log runs/bg/log, and
# returns at once; each `wait` call sleeps until the chain ends or WAIT_S seconds pass, then
# packs runs/bg/out/ as OUT/bg_out.tgz (one file: the steps' logs, results and figures;
# gpu_jobs.sh's OUT would otherwise exceed the 8 files that come back) and prints the log's
# tail. Its exit status: 0 when the chain ended with 0, the chain's own status when it ended
# otherwise, 3 while it still runs (call `wait` again, at once: the machine goes after 30 s
# idle). A step's own limits still hold (e.g. 590 s for the data step); sceneeval, gymeval
# and tune take SCENE_LIMIT / GYM_LIMIT / TUNE_LIMIT (default 590) instead, so in a chain set
# them to the chain's budget:
#
#   COMMIT=<sha> WHEELS=.whl_min SCENE=push_cubes WM_MINUTES=5 MODELS_WAIT=60 \
#     SCENE_LIMIT=1650 bash scripts/gpu_bg.sh start 1650 data models sceneeval
#   bash scripts/gpu_bg.sh wait $OUT 580   # again until it exits with 0
#
# (for push-cubes, `data modelseval` instead of `data models sceneeval` compiles the agent while
# the models train: 99 s on an H100, 145 s on an H200, that the chain then does not wait for)
#
# A chain's budget counts from `start`; the device session's time runs on regardless, so
# budget the chain to end before the session's device time does.
set -u
BG=runs/bg
usage() { sed -n '2,/^[^#]/{/^#/p}' "$0"; exit 2; }
running() { [ -f "$BG/pid" ] && [ ! -f "$BG/rc" ] && kill -0 "$(cat "$BG/pid")" 2>/dev/null; }

case ${1:-} in
  start)
    shift
    [ $# -ge 2 ] || usage
    if running; then
      echo "gpu_bg: a chain is running (pid $(cat "$BG/pid")); wait for it"; exit 1
    fi
    rm -rf "$BG"
    mkdir -p "$BG/out"
    # its own session (setsid -f), so that the end of this call does not end it; rc when done
    GPU_BG=1 setsid -f bash -c 'echo $$ > "$0/pid"; bash scripts/gpu_jobs.sh "$0/out" "$@"
                                echo $? > "$0/rc.tmp" && mv "$0/rc.tmp" "$0/rc"' \
      "$BG" "$@" > "$BG/log" 2>&1 < /dev/null
    for _ in $(seq 50); do [ -f "$BG/pid" ] && break; sleep 0.1; done
    [ -f "$BG/pid" ] || { echo "gpu_bg: the chain did not start"; cat "$BG/log"; exit 1; }
    echo "gpu_bg: started (pid $(cat "$BG/pid")): bash scripts/gpu_jobs.sh OUT $*"
    ;;
  wait)
    [ $# -eq 3 ] || usage
    OUT=$2 W=$3
    [[ $W =~ ^[0-9]+$ ]] || { echo "gpu_bg: WAIT_S must be whole seconds, got '$W'"; exit 2; }
    [ -f "$BG/pid" ] || { echo "gpu_bg: no chain was started on this machine"; exit 1; }
    end=$(($(date +%s) + W))
    while running && (($(date +%s) < end)); do sleep 2; done
    mkdir -p "$OUT"
    tar czf "$OUT/bg_out.tgz" -C "$BG" out log
    tail -n 40 "$BG/log"
    if [ -f "$BG/rc" ]; then
      rc=$(cat "$BG/rc")
      echo "gpu_bg: the chain ended with $rc"
      exit "$rc"
    fi
    if running; then echo "gpu_bg: still running; call wait again"; exit 3; fi
    echo "gpu_bg: the chain stopped without an exit status (killed?)"
    exit 1
    ;;
  *) usage ;;
esac
