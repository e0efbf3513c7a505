r"""The whole push-T pipeline, one command: play data → world model, prior, tracker, encoder,
progress reward, demonstrations → Diffusion Policy, ACT → the table.

    python train/push_t_pipeline.py --root runs/push_t            # everything (one H100)
    python train/push_t_pipeline.py --root runs/push_t --stages prior encoder
    python train/push_t_pipeline.py --tiny --root runs/push_t_tiny  # a CPU check, minutes
    python train/push_t_pipeline.py --root runs/push_t --dry-run  # print the commands

Each stage is the documented command of its model (``train/<model>.py --config
configs/<model>_push_t.py``, ``python -m wpjax.data.generate``, ``python -m
wpjax.baselines.demos``, ``eval/push_t_table.py``), run as its own process, with its outputs
under ``--root``: ``data/push_t_play``, ``data/push_t_demos``, ``wm``, ``prior``, ``tracker``,
``encoder``, ``encoder_turns_any``, ``progress``, ``progress_turns_any``, ``dp``, ``act`` and
``push_t_table.json``. The progress reward is trained on the demonstrations
(``configs/progress_push_t_demos.py``), as the shipped ``checkpoints/progress_push_t`` was.
The two turned-frame fine-tunes start from the pipeline's own encoder and progress runs
(``init=``): ``configs/encoder_push_t_turns_any.py`` and ``configs/progress_push_t_turns_any.py``,
the recipes of the shipped ``checkpoints/*_turns_any``.

Resumable: a stage whose output is complete (a dataset's ``meta.json``, a run's
``params/config.json``, the table's JSON with every method complete) is skipped; an
interrupted trainer resumes from its last checkpoint when the pipeline runs again (the
trainers do that by themselves); an interrupted demonstration run keeps its finished rounds;
an interrupted table keeps its finished slices of starts (``--resume``). An interrupted
trainer gets what is left of its budget: its minutes less those of its interrupted runs
since it last finished (recorded in ``pipeline_timing.json``; at least one minute, for its
restore and export), so a pipeline cut into calls shorter than its longest stage (the world
model's 15 minutes against a 10-minute call) keeps its budgets. ``--redo STAGE`` runs a
finished stage again (a trainer then continues from its checkpoint for another whole
``--minutes`` budget).

The table runs on the committed table's 100 starts (``eval/starts/push_t_seed7.npz``), so
that its rows compare start by start with ``eval/results/push_t_table.json``: play data
regenerated on another machine holds other states at the same episodes and steps.
``--starts data`` draws the starts from the pipeline's own held-out play data instead (as
``--tiny`` does), ``--starts FILE`` takes another start file. Its MCTS rows are those of
the models it trains: geometric, progress, progress with turned frames anywhere, masked
latent and masked latent with turned frames. The goal-only turned progress reward
(``configs/progress_push_t_demos_turns.py``, the table's ``mcts_progress_turns``) is not a
stage, and the table is told so (``--progress-turns none``) rather than let the shipped
checkpoint stand in.

Budgets (``train.max_minutes`` of each trainer, ``--minutes stage=M`` overrides), sized for one
H100: play data ~1, world model 15, prior 4, tracker 4, encoder 5 and its fine-tune 3, 100
demonstrations ~14 (two rounds of 64 starts), progress 2 and its fine-tune 2, Diffusion Policy
4, ACT 4: 58 minutes of training budgets, plus each stage's start-up, compiles and export
(estimated at about a minute a stage), most of it the world model and the demonstrations.
The table comes on top and is the longest stage: each of its five MCTS methods takes about
19 minutes on 100 starts on an H100 (5 slices of 20 starts at 213-220 s, plus an 80-s compile;
measured for ``mcts_progress_turns`` in ``eval/results/push_t_table.json``) and the two BC
policies about 3, so about 100 minutes. The pipeline has not been run as a whole on a GPU:
one lent device session (30 minutes, 10 a call, the machine and its files gone afterwards)
cannot hold it with the table; its training stages alone may fit one with ``--jobs`` under
``scripts/gpu_bg.sh`` (``scripts/gpu_jobs.sh``'s ``pipeline`` step), untried. Each stage's
own docstring gives its measured or estimated cost, and every
stage run is timed in ``--root``/``pipeline_timing.json`` (stage, status ``done``,
``failed`` or ``interrupted`` by SIGTERM, minutes, command, commit, start and end), with the
minutes summed by stage over the runs of a pipeline resumed across calls.

``--jobs N`` runs up to N stages at once on the one GPU, each in its own process with its
share of the GPU's memory (:data:`MEMORY_SHARES`) and its output in ``--root``/logs/
<stage>.log, each started once the stages it needs are complete, the longest first. The
training's critical path is then the play data and the world model (16 minutes of budget)
or the demonstrations and the progress reward and its fine-tune (18), so about 20 minutes
plus start-up instead of 58, not counting the table. The price is steps: a trainer stops at
its minutes, and beside others it runs slower (on an H100 the push-cubes world model ran at
13 steps/s beside the prior and the encoder, 25 alone; ``scripts/gpu_jobs.sh``'s models
step). ``--jobs`` has not run the pipeline on a GPU.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# the committed push-T table's 100 starts (eval/push_t_table.py --save-starts): a pipeline's
# regenerated play data holds other states at the same episodes and steps, so its table runs
# on these unless told otherwise, and compares start by start with the committed one
# (relative to the repository, where every stage runs)
STARTS = Path("eval/starts/push_t_seed7.npz")


@dataclasses.dataclass(frozen=True)
class Stage:
    """One step of the pipeline.

    Attributes:
        name: its name on the command line.
        command: the argument list after the Python executable.
        done: the file whose existence marks the stage complete.
        needs: stages whose outputs it reads.
        minutes: a trainer's budget (its command's ``train.max_minutes``); None otherwise.
    """

    name: str
    command: list[str]
    done: Path
    needs: tuple[str, ...] = ()
    minutes: float | None = None

    def complete(self) -> bool:
        """Whether the stage's output is complete: ``done`` exists (for the table: and every
        method in it has all its starts; the table is rewritten after each slice of starts)."""
        if not self.done.exists():
            return False
        if self.name != "table":
            return True
        try:
            doc = json.loads(self.done.read_text())
        except (OSError, ValueError):
            return False
        return all(t.get("complete", True) for t in doc.get("timing", []))


MINUTES = dict(world_model=15.0, prior=4.0, tracker=4.0, encoder=5.0, encoder_turns_any=3.0,
               progress=2.0, progress_turns_any=2.0, diffusion_policy=4.0, act=4.0)  # fmt: skip
TINY_MINUTES = {k: 2.0 for k in MINUTES}


def stages(root: Path, tiny: bool, minutes: dict[str, float],
           starts: Path | None = None) -> list[Stage]:
    """The stages in the order they run. The table runs from the start file ``starts`` when
    given, else from starts drawn from the pipeline's own play data."""
    play, demos = root / "data" / "push_t_play", root / "data" / "push_t_demos"
    suffix = "tiny" if tiny else "push_t"
    gen = (["--hours", "0.02", "--resolution", "16", "--envs", "2"] if tiny
           else ["--hours", "4", "--resolution", "64", "--envs", "64"])  # fmt: skip

    def train(stage: str, model: str, config: str, out: str, data: Path | None,
              init: str | None = None) -> list[str]:
        cmd = [f"train/{model}.py", "--config", f"configs/{config.format(suffix)}.py"]
        if data is not None:
            cmd += ["--data", str(data)]
        cmd += ["--out", str(root / out), f"train.max_minutes={minutes[stage]}"]
        # a fine-tune starts from the pipeline's own run, never from a shipped checkpoint
        return cmd + ([f"init={root / init / 'params'}"] if init else [])

    def run(name, model, config, out, data, needs=(), init=None):
        return Stage(name, train(name, model, config, out, data, init),
                     root / out / "params" / "config.json", needs, minutes[name])  # fmt: skip

    # Tiny budgets rarely reach 2.5 cm: the CPU check accepts any episode (it tests plumbing).
    demo_args = (["--tiny", "--num", "2", "--success-cm", "100", "--success-yaw", "4"] if tiny
                 else ["--num", "100"])  # fmt: skip
    source = ["--data", str(play)] if starts is None else ["--starts", str(starts)]
    table = ["eval/push_t_table.py", *source,
             "--world-model", str(root / "wm" / "params"),
             "--prior", str(root / "prior" / "params"),
             "--tracker", str(root / "tracker" / "params"),
             "--progress", str(root / "progress" / "params"),
             "--progress-turns-any", str(root / "progress_turns_any" / "params"),
             "--encoder", str(root / "encoder" / "params"),
             "--encoder-turns-any", str(root / "encoder_turns_any" / "params"),
             # the goal-only turned progress reward is not trained here: the shipped one may
             # not stand in
             "--progress-turns", "none",
             "--policy", f"diffusion_policy={root / 'dp'}", "--policy", f"act={root / 'act'}",
             "--out", str(root / "push_t_table.json"), "--resume"] + (
                 ["--tiny"] if tiny else [])  # fmt: skip
    return [
        Stage("play", ["-m", "wpjax.data.generate", "--scene", "push_t", "--seed", "0", *gen,
                       "--out", str(play)], play / "meta.json"),  # fmt: skip
        run("world_model", "world_model", "world_model_{}", "wm", play, ("play",)),
        run("prior", "prior", "prior_{}", "prior", play, ("play",)),
        run("tracker", "tracker", "tracker_{}", "tracker", None),
        run("encoder", "encoder", "encoder_{}", "encoder", play, ("play",)),
        run("encoder_turns_any", "encoder", "encoder_{}_turns_any", "encoder_turns_any", play,
            ("play", "encoder"), init="encoder"),
        Stage("demos", ["-m", "wpjax.baselines.demos", *demo_args, "--seed", "200",
                        "--out", str(demos)], demos / "meta.json"),  # fmt: skip
        run("progress", "progress", "progress_tiny" if tiny else "progress_push_t_demos",
            "progress", demos, ("demos",)),
        run("progress_turns_any", "progress", "progress_{}_turns_any", "progress_turns_any",
            demos, ("demos", "progress"), init="progress"),
        run("diffusion_policy", "diffusion_policy", "diffusion_policy_{}", "dp", demos,
            ("demos",)),
        run("act", "act", "act_{}", "act", demos, ("demos",)),
        Stage("table", table, root / "push_t_table.json",
              ("play", "world_model", "prior", "tracker", "encoder", "encoder_turns_any",
               "progress", "progress_turns_any", "diffusion_policy", "act")),  # fmt: skip
    ]


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python train/push_t_pipeline.py",
                                description=__doc__.split("\n\n")[0])  # fmt: skip
    p.add_argument("--root", type=Path, required=True, help="directory of every output")
    p.add_argument("--tiny", action="store_true", help="tiny configs and data (a CPU check)")
    p.add_argument("--stages", nargs="*", default=None, help="run only these (in order)")
    p.add_argument("--redo", nargs="*", default=[], help="run these even if complete")
    p.add_argument("--minutes", nargs="*", default=[], metavar="STAGE=M",
                   help=f"trainer budgets in minutes (defaults {MINUTES})")
    p.add_argument("--starts", default=None, metavar="FILE|data",
                   help=f"the table's start file (default {STARTS}, the "
                        "committed table's starts; 'data' draws them from the pipeline's own "
                        "play data, as --tiny always does)")
    p.add_argument("--jobs", type=int, default=1,
                   help="stages run at once on the one GPU, each in its own process with its "
                   "share of the GPU's memory (MEMORY_SHARES) and its log under "
                   "ROOT/logs/ (default 1: one after the other)")
    p.add_argument("--dry-run", action="store_true", help="print the commands, run nothing")
    args = p.parse_args(argv)
    if args.jobs < 1:
        p.error(f"--jobs must be >= 1, got {args.jobs}")
    if args.starts is None:
        args.starts = None if args.tiny else STARTS
    elif args.starts == "data":
        args.starts = None
    else:
        if args.tiny:
            p.error("--starts: --tiny draws its 16-pixel starts from its own data")
        if not Path(args.starts).is_file():
            p.error(f"--starts: no file {args.starts}")
        args.starts = Path(args.starts).resolve()  # the stages run in the repository
    minutes = dict(TINY_MINUTES if args.tiny else MINUTES)
    for spec in args.minutes:
        name, _, value = spec.partition("=")
        if name not in minutes:
            p.error(f"--minutes {spec}: unknown trainer {name!r}; known: {sorted(minutes)}")
        try:
            minutes[name] = float(value)
        except ValueError:
            p.error(f"--minutes {spec}: {value!r} is not a number")
        if minutes[name] <= 0:
            p.error(f"--minutes {spec}: must be > 0")
    args.all = stages(args.root, args.tiny, minutes, args.starts)
    names = [s.name for s in args.all]
    for opt in ("stages", "redo"):
        unknown = [s for s in (getattr(args, opt) or []) if s not in names]
        if unknown:
            p.error(f"--{opt}: unknown stages {unknown}; known: {names}")
    return args


def now() -> str:
    """The time in UTC, ISO 8601 to the second."""
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")


class Interrupted(Exception):
    """The pipeline was sent SIGTERM (e.g. by ``timeout``) while a stage ran."""


def record_stage(root: Path, entry: dict) -> Path:
    """Append ``entry`` (a stage run: name, status, minutes, command, dates) to
    ``root/pipeline_timing.json``, rewritten atomically; a missing or unreadable file starts
    a new one. Every run of a stage is kept, so the time of a stage run over several calls
    (interrupted, then resumed) is the sum of its entries. Not through
    :func:`wpjax.results.write_results`: its provenance starts JAX, which on a GPU would take
    the device's memory in this process while the stages run in theirs."""
    from wpjax.fileio import atomic_path
    from wpjax.results import git_commit

    path = root / "pipeline_timing.json"
    try:
        doc = json.loads(path.read_text())
        runs = list(doc["runs"])
    except (OSError, ValueError, KeyError, TypeError):
        runs = []
    entry = dict(entry, git_commit=git_commit(), ended=now())
    runs.append(entry)
    total: dict[str, float] = {}
    for r in runs:
        total[r["stage"]] = total.get(r["stage"], 0.0) + float(r["minutes"])
    root.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp, open(tmp, "w") as f:
        json.dump({"note": "one entry per stage run of train/push_t_pipeline.py (status done, "
                           "failed or interrupted); minutes_by_stage sums a stage's runs",
                   "minutes_by_stage": total, "minutes_total": sum(total.values()),
                   "runs": runs}, f, indent=2)  # fmt: skip
        f.write("\n")
    return path


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    chosen = set(args.stages) if args.stages is not None else {s.name for s in args.all}
    by_name = {s.name: s for s in args.all}
    t_start = time.monotonic()

    def on_term(signum, frame):
        raise Interrupted()

    import threading

    if threading.current_thread() is not threading.main_thread():  # no signals there
        return run_stages(args, chosen, by_name, t_start)
    old_handler = signal.signal(signal.SIGTERM, on_term)
    try:
        return run_stages(args, chosen, by_name, t_start)
    finally:
        signal.signal(signal.SIGTERM, old_handler)


# --jobs > 1: the share of the GPU's memory each stage's process may take
# (XLA_PYTHON_CLIENT_MEM_FRACTION; JAX takes 75% by default, so two processes would not fit),
# and the order in which ready stages start: the longest first (world model and
# demonstrations: 15 and ~14 minutes), so that they bound the wall time. Only the world
# model's, the prior's and the encoder's needs are known to fit (gpu_jobs.sh's models step
# ran them at .5, .2 and .2 on an H100); the others' shares are estimates.
MEMORY_SHARES = dict(play=0.1, world_model=0.45, demos=0.2, table=0.9)
DEFAULT_SHARE = 0.15
FIRST = ("play", "world_model", "demos")


def run_stages(args, chosen: set[str], by_name: dict[str, Stage], t_start: float) -> int:
    """The chosen stages in order (see :func:`main`), or with ``--jobs`` several at once
    (:func:`run_parallel`); each run is recorded in ``pipeline_timing.json`` under
    ``--root``."""
    if args.jobs > 1 and not args.dry_run:
        return run_parallel(args, chosen, by_name, t_start)
    for stage in args.all:
        if stage.name not in chosen:
            continue
        if stage.complete() and stage.name not in args.redo:
            print(f"[pipeline] {stage.name}: complete ({stage.done}), skipped", flush=True)
            continue
        missing = [n for n in stage.needs if not by_name[n].complete()]
        cmd = stage_command(args, stage)
        print(f"[pipeline] {stage.name}: {shlex.join(cmd[1:])}", flush=True)
        if args.dry_run:
            continue
        if missing:
            print(f"[pipeline] {stage.name}: needs {missing} first (run those stages)",
                  file=sys.stderr)  # fmt: skip
            return 2
        t0 = time.monotonic()
        entry = dict(stage=stage.name, command=shlex.join(cmd[1:]), started=now())
        try:
            rc = subprocess.run(cmd, cwd=ROOT).returncode  # the stage is killed on SIGTERM
        except (Interrupted, KeyboardInterrupt) as e:
            took = (time.monotonic() - t0) / 60
            record_stage(args.root, dict(entry, status="interrupted", minutes=took))
            print(f"[pipeline] {stage.name}: interrupted after {took:.1f} min; run the "
                  f"pipeline again to resume", file=sys.stderr, flush=True)  # fmt: skip
            return 143 if isinstance(e, Interrupted) else 130  # as a shell reports them
        took = (time.monotonic() - t0) / 60
        record_stage(args.root, dict(entry, status="done" if rc == 0 else "failed",
                                     minutes=took, exit=rc))  # fmt: skip
        if rc != 0:
            print(f"[pipeline] {stage.name}: failed (exit {rc}) after {took:.1f} min; fix it and "
                  f"run the pipeline again: finished stages are skipped", file=sys.stderr)
            return rc
        print(f"[pipeline] {stage.name}: done in {took:.1f} min "
              f"({(time.monotonic() - t_start) / 60:.1f} min so far)", flush=True)  # fmt: skip
    return 0


# a resumed trainer gets at least this many minutes, whatever its interrupted runs took: its
# start-up, the restore of its checkpoint and the export of its parameters
MIN_RESUME_MINUTES = 1.0


def budget_left(root: Path, stage: Stage) -> float | None:
    """What is left of a trainer's budget (``stage.minutes``): its budget less the minutes of
    its runs recorded as interrupted in ``root/pipeline_timing.json`` since its last run that
    finished (``done``), at least :data:`MIN_RESUME_MINUTES`; None for a stage that is not
    a trainer. A trainer cut off by a time limit (SIGTERM) thus resumes from its checkpoint
    for the rest of its minutes, not for another whole budget, so a pipeline run in calls
    shorter than its longest stage keeps its budgets."""
    if stage.minutes is None:
        return None
    try:
        runs = json.loads((root / "pipeline_timing.json").read_text())["runs"]
        spent = 0.0
        for r in runs:
            if r["stage"] != stage.name:
                continue
            if r["status"] == "done":
                spent = 0.0
            elif r["status"] == "interrupted":
                spent += float(r["minutes"])
    except (OSError, ValueError, KeyError, TypeError):
        spent = 0.0
    return max(stage.minutes - spent, min(MIN_RESUME_MINUTES, stage.minutes))


def stage_command(args, stage: Stage) -> list[str]:
    """The stage's command line, as :func:`run_stages` runs it (``--redo`` included; a
    trainer that was interrupted gets what is left of its budget, :func:`budget_left`,
    unless it is run again with ``--redo``, which gives it a whole budget)."""
    cmd = [sys.executable, *stage.command]
    left = None if stage.name in args.redo else budget_left(args.root, stage)
    if left is not None and left < stage.minutes:
        cmd[cmd.index(f"train.max_minutes={stage.minutes}")] = f"train.max_minutes={left:.2f}"
        print(f"[pipeline] {stage.name}: resumed with {left:.2f} of its {stage.minutes:g} "
              f"minutes (the rest went to its interrupted runs)", flush=True)  # fmt: skip
    if stage.name == "demos" and stage.name in args.redo:
        cmd.append("--overwrite")
    if stage.name == "table" and stage.name in args.redo:
        cmd.remove("--resume")  # every slice again
    return cmd


def run_parallel(args, chosen: set[str], by_name: dict[str, Stage], t_start: float) -> int:
    """``--jobs N``: the chosen stages, up to N at once, each started when the stages it
    needs are complete and the memory shares of those running leave room for its own
    (:data:`MEMORY_SHARES`, 0.95 in all), the longest first (:data:`FIRST`). Each writes its
    output to ``--root``/logs/<stage>.log. A failed stage starts no more stages (those
    running finish) and its exit status is returned; SIGTERM or Ctrl-C terminates the
    running stages and records them as interrupted."""
    order = sorted((s for s in args.all if s.name in chosen),
                   key=lambda s: FIRST.index(s.name) if s.name in FIRST else len(FIRST))
    todo = []
    for stage in order:
        if stage.complete() and stage.name not in args.redo:
            print(f"[pipeline] {stage.name}: complete ({stage.done}), skipped", flush=True)
        else:
            todo.append(stage)
    logs = args.root / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    running: dict[str, tuple] = {}  # name -> (Popen, entry, t0, share, log file)
    finished: set[str] = set()
    failed = 0

    def ready(stage):
        # a need is ready when it finished here, or when it is not to run (nor running: a
        # stage run again with --redo has its old output until it ends) and is complete
        waiting = {t.name for t in todo} | set(running)
        return all(n in finished or (n not in waiting and by_name[n].complete())
                   for n in stage.needs)  # fmt: skip

    try:
        while todo or running:
            used = sum(r[3] for r in running.values())
            for stage in list(todo):
                share = MEMORY_SHARES.get(stage.name, DEFAULT_SHARE)
                if failed or len(running) >= args.jobs or not ready(stage) \
                        or used + share > 0.95:
                    continue
                cmd = stage_command(args, stage)
                log = open(logs / f"{stage.name}.log", "w")
                env = dict(os.environ, XLA_PYTHON_CLIENT_MEM_FRACTION=f"{share:g}")
                print(f"[pipeline] {stage.name}: {shlex.join(cmd[1:])} (memory share "
                      f"{share:g}, log {log.name})", flush=True)  # fmt: skip
                entry = dict(stage=stage.name, command=shlex.join(cmd[1:]), started=now())
                proc = subprocess.Popen(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
                                        env=env)  # fmt: skip
                running[stage.name] = (proc, entry, time.monotonic(), share, log)
                todo.remove(stage)
                used += share
            if not running:
                if todo and not failed:
                    names = [t.name for t in todo]
                    print(f"[pipeline] {names}: their inputs are missing (run the stages they "
                          f"need)", file=sys.stderr)  # fmt: skip
                    return 2
                break
            time.sleep(0.2)
            for name, (proc, entry, t0, _, log) in list(running.items()):
                rc = proc.poll()
                if rc is None:
                    continue
                log.close()
                del running[name]
                took = (time.monotonic() - t0) / 60
                record_stage(args.root, dict(entry, status="done" if rc == 0 else "failed",
                                             minutes=took, exit=rc))  # fmt: skip
                if rc == 0:
                    finished.add(name)
                    print(f"[pipeline] {name}: done in {took:.1f} min "
                          f"({(time.monotonic() - t_start) / 60:.1f} min so far)", flush=True)
                else:
                    failed = failed or rc
                    print(f"[pipeline] {name}: failed (exit {rc}) after {took:.1f} min (its "
                          f"log: {log.name}); the stages running finish, no more start",
                          file=sys.stderr, flush=True)  # fmt: skip
    except (Interrupted, KeyboardInterrupt) as e:
        for name, (proc, entry, t0, _, log) in running.items():
            proc.terminate()
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
            log.close()
            took = (time.monotonic() - t0) / 60
            record_stage(args.root, dict(entry, status="interrupted", minutes=took))
            print(f"[pipeline] {name}: interrupted after {took:.1f} min; run the pipeline "
                  f"again to resume", file=sys.stderr, flush=True)  # fmt: skip
        return 143 if isinstance(e, Interrupted) else 130
    return failed


if __name__ == "__main__":
    sys.exit(main())
