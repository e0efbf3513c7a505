r"""The push-T table: MCTS in the learned world model with three rewards, and the BC baselines,
on the same fixed starts, judged three ways.

    python eval/push_t_table.py --data data/push_t_play \
        --policy diffusion_policy=runs/dp_push_t --policy act=runs/act_push_t   # the table (GPU)
    python eval/push_t_table.py --tiny --data runs/push_t_play --methods mcts_progress \
        --out runs/push_t_table_tiny.json          # a CPU check (2 starts, tiny budgets)

Methods (each one only when its checkpoint is there; every checkpoint defaults to the shipped
one under ``checkpoints/``, and ``--prior none``, ``--progress none``, ``--progress-turns none``,
``--progress-turns-any none``, ``--encoder none``, ``--encoder-turns-any none`` drop the
methods that need it):
``mcts_geometric`` (pose tracker → pose cost), ``mcts_progress`` (the progress reward, start and
goal frames), ``mcts_progress_turns`` (the same reward fine-tuned to rank the goal above the goal
with the T turned, ``configs/progress_push_t_demos_turns.py``: the turned goals are rendered from
the demonstrations' states, so it has pose supervision that the plain video reward does not),
``mcts_progress_turns_any`` (the same with turned frames from anywhere in the demonstrations,
each given the goal's yaw first, ``configs/progress_push_t_demos_turns_any.py``: more pose
supervision),
``mcts_latent_masked`` (latent distance of object-masked frames, in-project
encoder), ``mcts_latent_masked_turns_any`` (the same with the encoder fine-tuned on turned frames
of the play data, ``configs/encoder_push_t_turns_any.py``: pose supervision, as for
``mcts_progress_turns_any``), and every ``--policy`` (Diffusion Policy, ACT, through the registry of
:mod:`wpjax.baselines.rollout`). The MCTS methods run :func:`wpjax.agent.run_agent`: MCTS over
prior chunks in the world model, CEM-MPC tracking in the world model, execution on the MJX
scene, re-planning on drift (budgets: the flags, defaults :data:`wpjax.agent.tasks.AGENT_BUDGETS`).
``--wm-num-steps N`` makes the world model sample with N Euler steps for search and MPC alike;
``--mpc-wm-num-steps N`` only for the MPC (:attr:`wpjax.agent.Agent.tracking_model`), which
makes each control update cheaper while the search keeps the checkpoint's sampler, and
``--mpc-fast-variance`` gives the MPC's model one-pass group-norm statistics;
``--mpc-world-model PATH`` makes the MPC track in a leaner network of its own
(``configs/world_model_push_t_lean.py``), to which the other two then apply.

Starts: ``--num-starts`` (100) states of held-out play episodes
(:func:`wpjax.agent.tasks.held_out_starts`: the world model's episode split,
``--held-out-fraction`` 0.1, ``--split-seed`` 0) drawn with ``--start-seed`` (7; fixed,
documented, never tuned on; any other seed draws another set). Play data regenerated on
another machine holds other states at the same episodes and steps (MJX is chaotic over a
1,250-step episode, and GPU reductions are not bit-reproducible), so a drawn set is fixed in a
start file: ``--data D --save-starts FILE`` draws the starts and writes them
(:func:`wpjax.agent.tasks.save_starts`: states, camera histories, the draw's settings and the
SHA-256 of the dataset's fields), and ``--starts FILE`` runs every method from it instead of
``--data``. The committed ``eval/starts/push_t_seed7.npz`` is the table's. Goal: the T at
the board centre (``scene.goal``); the image rewards compare with
:func:`wpjax.agent.tasks.goal_image`. The BC
policies start from the same simulator states (their first observation is the start frame
repeated, as in their own evaluation) and run ``--runs`` (5) times per start for as many steps
as the longest MCTS episode (``--bc-steps`` overrides).

Protocols for each MCTS method (success at some time: T within {2.5, 5, 7.5, 10} cm and 0.3
rad; and ≥95% coverage):

1. ``world_model``: the first plan's generated frames judged by the pose tracker (the paper's
   protocol; only as good as the world model's honesty);
2. ``open_loop``: the first plan's actions replayed on the simulator from the start;
3. ``closed_loop``: the episode on the simulator (MPC tracking, re-planning).

Output (``--out``, default ``eval/results/push_t_table.json``): ``rows`` one per method ×
protocol × criterion (:func:`wpjax.baselines.rollout.summary_rows`; ``source`` names the
method, ``complete`` says whether all starts are in; ``--merge`` keeps the other methods'
results of an earlier run on the same starts, so the table can be filled one method per run);
``per_start`` per method, protocol and start (everything the rows are computed from);
``timing`` compile and wall time per method (per problem: the batch's time divided by its
size), the wall time of each slice and a ``settings_digest``; ``reference`` the published
numbers (REFERENCE.md); ``starts`` the starts' held-out episode, step and simulator state
(``qpos``, ``qvel``, float32 values exactly), so that ``--prior none --policy ... --merge``
can add BC rows without ``--data`` (on a machine without the play dataset); a later run with
``--data`` whose starts differ from the recorded ones is refused.

Long runs: the MCTS methods run ``--batch`` problems per jitted call (a slice; the planner key
of a slice is that of its first start, so a result depends on ``--batch``). The file is
rewritten after every slice, so a run cut off by a time limit keeps what it finished
(``complete: false``, ``starts_done``), and ``--resume`` continues it: slices of a method
already in ``--out`` with the same ``settings_digest`` (a hash of the checkpoints' bytes, the
dataset's file sizes, starts, seeds, ``--batch`` and budgets) are kept and only the others run;
with other settings the method starts over. Each slice's commit, machine, JAX version and
end time are kept in its method's timing (``slice_provenance``), since a resumed table mixes
runs. A 100-start method takes about 5 × 217 s plus an
80 s compile at ``--batch 20`` on one H100 (measured for ``mcts_progress``); with
``--no-step-progress`` (no host callback in the program) and ``JAX_COMPILATION_CACHE_DIR`` set,
a later process on the same machine loads that program from JAX's persistent cache instead of
compiling it again (same results; 24 s instead of 80 on the H100). ``--time-limit S`` stops
before a slice that would not end within S seconds of the script's start (the slowest slice
of the method so far, plus its recorded compile time if the program is not compiled yet, plus
5%; a method with no slice timed yet goes by the slowest slice and quickest compile of the
methods this process ran before it), so that a call under a time limit does not spend its
last minutes on a slice it cannot finish; the table stays resumable.
Figures beside it
(``figures/push_t_table_<method>.png``, ``--figures`` starts): the first plan's world-model
frames above the simulator's frames of its open-loop replay, every ``T_chunk`` steps. A
markdown table (methods × thresholds, the published numbers, the methods not yet complete) is
printed and written next to the JSON (``--out`` with the suffix ``.md``), after every slice too.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

T0 = time.monotonic()  # --time-limit counts from here, before JAX is imported

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))  # eval/agent_common.py

import agent_common  # noqa: E402  (the problem files' flags, shared with push_cubes.py)

import wpjax  # noqa: E402,F401  (XLA flags before JAX starts)
from wpjax import agent as ag  # noqa: E402
from wpjax.agent import tasks  # noqa: E402
from wpjax.baselines import rollout as ro  # noqa: E402
from wpjax.checkpoint import CheckpointError, portable_path  # noqa: E402
from wpjax.config import ConfigError  # noqa: E402
from wpjax.fileio import atomic_path  # noqa: E402
from wpjax.parallel import add_devices_flag, mesh_from_args  # noqa: E402
from wpjax.planning.oracle_settings import (  # noqa: E402
    Progress,
    add_budget_flags,
    budgets_from_args,
    planner_configs,
)
from wpjax.results import (  # noqa: E402
    files_digest,
    fingerprint,
    merge_methods,
    provenance,
    write_results,
)
from wpjax.sim import SimState, make_scene  # noqa: E402
from wpjax.sim.metrics import THRESHOLDS_M  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "eval" / "results" / "push_t_table.json"
START_SEED = 7
REFERENCE = {  # REFERENCE.md, push-T, success at 2.5 / 5 / 7.5 / 10 cm and 0.3 rad
    "WorldPlanner MCTS + video reward": [0.69, 0.92, 0.95, 0.97],
    "Diffusion Policy": [0.49, 0.70, 0.83, 0.88],
    "ACT": [0.32, 0.54, 0.57, 0.60],
}
# Each MCTS method: its reward (:data:`wpjax.agent.tasks.REWARDS`) and the flag of its checkpoint.
METHOD_REWARDS = {
    "mcts_geometric": ("geometric", "tracker"),
    "mcts_progress": ("progress", "progress"),
    "mcts_progress_turns": ("progress", "progress_turns"),
    "mcts_progress_turns_any": ("progress", "progress_turns_any"),
    "mcts_latent_masked": ("latent_masked", "encoder"),
    "mcts_latent_masked_turns_any": ("latent_masked", "encoder_turns_any"),
}
MCTS_METHODS = tuple(METHOD_REWARDS)
# The checkpoints stamped into every method's settings digest. The first MCTS runs stamped all
# of these, whichever reward a method uses; the list stays as it was so that their committed
# slices can still be resumed. A checkpoint added later is stamped only into the digest of the
# method that uses it (``progress_turns``, ``progress_turns_any``, ``encoder_turns_any``).
DIGEST_FILES = ("data", "world_model", "prior", "tracker", "progress", "encoder",
                "mpc_world_model")  # the last only when given (the digests before it hold)
START_HISTORY = tasks.START_HISTORY  # see --starts


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python eval/push_t_table.py",
                                description=__doc__.split("\n\n")[0])  # fmt: skip
    src = p.add_mutually_exclusive_group()
    src.add_argument("--data", type=Path, default=None,
                     help="push-T play dataset (the starts are drawn from it); a run of --policy "
                     "rows only, with --merge, may leave it out if --out records its starts")
    src.add_argument("--starts", type=Path, default=None,
                     help="a start file (--save-starts): the first --num-starts of its starts")
    p.add_argument("--save-starts", type=Path, default=None, metavar="FILE",
                   help="draw the starts from --data, write them to FILE (.npz) and exit")
    p.add_argument("--world-model", type=Path, default=ROOT / "checkpoints/world_model_push_t")
    p.add_argument("--prior", type=Path, default=ROOT / "checkpoints/prior_push_t",
                   help="action prior (train/prior.py); 'none' runs no MCTS method")
    p.add_argument("--tracker", type=Path, default=ROOT / "checkpoints/tracker_push_t")
    p.add_argument("--progress", type=Path, default=ROOT / "checkpoints/progress_push_t",
                   help="progress reward (train/progress.py); 'none' drops mcts_progress")
    p.add_argument("--progress-turns", type=Path,
                   default=ROOT / "checkpoints/progress_push_t_turns",
                   help="progress reward fine-tuned with turned goals (configs/"
                   "progress_push_t_demos_turns.py); 'none' drops mcts_progress_turns")
    p.add_argument("--progress-turns-any", type=Path,
                   default=ROOT / "checkpoints/progress_push_t_turns_any",
                   help="progress reward fine-tuned with turned frames from anywhere (configs/"
                   "progress_push_t_demos_turns_any.py); 'none' drops mcts_progress_turns_any")
    p.add_argument("--encoder", type=Path, default=ROOT / "checkpoints/encoder_push_t",
                   help="latent encoder (train/encoder.py); 'none' drops mcts_latent_masked")
    p.add_argument("--encoder-turns-any", type=Path,
                   default=ROOT / "checkpoints/encoder_push_t_turns_any",
                   help="latent encoder fine-tuned with turned frames (configs/"
                   "encoder_push_t_turns_any.py); 'none' drops mcts_latent_masked_turns_any")
    p.add_argument("--policy", action="append", default=[], metavar="METHOD=PATH",
                   help=f"a BC baseline and its run directory; methods: {sorted(ro.LOADERS)}")
    p.add_argument("--methods", nargs="*", default=None,
                   help=f"subset of {list(MCTS_METHODS)} (default: all with checkpoints)")
    p.add_argument("--tiny", action="store_true", help="CPU-check sizes (2 starts, tiny budgets)")
    p.add_argument("--num-starts", type=int, default=None, help="starts (default 100)")
    p.add_argument("--start-seed", type=int, default=START_SEED, help="seed of the start draw")
    p.add_argument("--held-out-fraction", type=float, default=0.1)
    p.add_argument("--split-seed", type=int, default=0)
    p.add_argument("--plan-seed", type=int, default=1, help="planner key seed")
    p.add_argument("--policy-seed", type=int, default=0, help="BC policy key seed")
    p.add_argument("--runs", type=int, default=None, help="BC runs per start (default 5)")
    p.add_argument("--bc-steps", type=int, default=None, help="BC episode steps")
    p.add_argument("--batch", type=int, default=None, help="MCTS problems per call (all)")
    p.add_argument("--figures", type=int, default=4, help="starts in each method's figure")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted run: keep the finished slices of each method "
                   "already in --out (same settings), run the others; implies --merge")
    p.add_argument("--merge", action="store_true",
                   help="keep the other methods' results already in --out (fill the table "
                   "method by method)")
    p.add_argument("--no-step-progress", action="store_true",
                   help="no progress lines from inside the compiled search (a host callback); "
                   "without it, JAX's persistent compilation cache (JAX_COMPILATION_CACHE_DIR) "
                   "can keep the compiled slice program for the next process")
    p.add_argument("--wm-num-steps", type=int, default=None, metavar="N",
                   help="the world model samples with N Euler steps instead of its "
                   "checkpoint's (3), for MCTS and MPC alike; part of the settings digest. "
                   "Write such runs to their own --out: the table's config records one value")
    p.add_argument("--mpc-wm-num-steps", type=int, default=None, metavar="N",
                   help="the MPC tracks in the world model sampling with N Euler steps, "
                   "the search keeps its own (--wm-num-steps, else the checkpoint's): a "
                   "faster control update for less fidelity over the MPC's window; part of "
                   "the settings digest; write such runs to their own --out")
    p.add_argument("--mpc-world-model", type=Path, default=None, metavar="PATH",
                   help="the MPC tracks in this world model, a network of its own trained on "
                   "the same data (e.g. configs/world_model_push_t_lean.py's), with "
                   "--mpc-wm-num-steps and --mpc-fast-variance applied to it; the search "
                   "keeps --world-model; part of the settings digest (by content)")
    p.add_argument("--mpc-fast-variance", action="store_true",
                   help="the MPC's world model takes one-pass group-norm statistics "
                   "(DenoiserConfig.fast_variance: the same parameters, fewer kernels a "
                   "call); part of the settings digest when set")
    p.add_argument("--time-limit", type=float, default=None, metavar="S",
                   help="do not start an MCTS slice that would end more than S seconds after "
                   "the script started (estimated from the method's slice and compile times "
                   "so far, or, before its first slice, from the methods run before it); "
                   "the methods' remaining slices are left for --resume")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT)
    add_devices_flag(p)
    add_budget_flags(p, tasks.AGENT_BUDGETS, tasks.TINY_AGENT_BUDGETS)
    args = p.parse_args(argv)
    args.mesh = mesh_from_args(p, args)
    for name in ("prior", "progress", "progress_turns", "progress_turns_any", "encoder",
                 "encoder_turns_any"):  # fmt: skip
        if str(getattr(args, name)).lower() == "none":
            setattr(args, name, None)
    if args.num_starts is None:
        args.num_starts = 2 if args.tiny else 100
    if args.runs is None:
        args.runs = 2 if args.tiny else ro.NUM_RUNS
    for name in ("num_starts", "runs", "batch", "bc_steps", "wm_num_steps", "mpc_wm_num_steps"):
        v = getattr(args, name)
        if v is not None and v < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {v}")
    if args.time_limit is not None and not args.time_limit > 0:
        p.error(f"--time-limit must be > 0 seconds, got {args.time_limit}")
    args.budgets = budgets_from_args(args, args.tiny, tasks.AGENT_BUDGETS,
                                     tasks.TINY_AGENT_BUDGETS)  # fmt: skip
    if args.save_starts is not None:
        if args.data is None or args.save_starts.suffix != ".npz":
            p.error("--save-starts FILE.npz draws the starts from --data")
        return args
    have = {m: getattr(args, flag) for m, (_, flag) in METHOD_REWARDS.items()}
    if args.methods is None:
        args.methods = [m for m in MCTS_METHODS if have[m] is not None] if args.prior else []
    for m in args.methods:
        if m not in MCTS_METHODS:
            p.error(f"--methods: unknown {m!r}; known: {list(MCTS_METHODS)}")
        if have[m] is None:
            flag = METHOD_REWARDS[m][1].replace("_", "-")
            p.error(f"--methods {m} needs its checkpoint (--{flag})")
    if args.methods and args.prior is None:
        p.error("the MCTS methods need --prior")
    specs = []
    for spec in args.policy:
        method, _, path = spec.partition("=")
        if method not in ro.LOADERS:
            p.error(f"--policy {spec}: unknown method {method!r}; known: {sorted(ro.LOADERS)}")
        specs.append((method, path or None))
    args.specs = specs
    if not args.methods and not specs:
        p.error("nothing to evaluate: give --prior with a reward checkpoint, or --policy")
    if args.data is None and args.starts is None and (args.methods or not args.merge):
        p.error("--data or --starts is needed: " + (
            "the MCTS methods start from their frames" if args.methods
            else "without --merge there is no --out whose recorded starts could be used"))
    for name in ("data", "starts", "world_model", "prior", "tracker", "progress", "progress_turns",
                 "progress_turns_any", "encoder", "encoder_turns_any"):  # fmt: skip
        path = getattr(args, name)
        if path is not None and not path.exists():
            p.error(f"--{name.replace('_', '-')}: {path} does not exist")
    return args


def reward_method(name: str, args, scene) -> tasks.RewardMethod:
    """The reward of MCTS method ``name`` (:data:`METHOD_REWARDS`) from its checkpoint flag."""
    reward, flag = METHOD_REWARDS[name]
    return tasks.load_method(reward, getattr(args, flag), scene)


def tracked_plan_poses(tracker, params, plans) -> np.ndarray:
    """The pose tracker on every plan's world-model frames, ``[B, L, n, 3]``; past a plan's
    length its last pose is held (a plan of length 0 holds nothing: the start's pose is not
    known to the tracker here, so the first frame's pose stands in)."""
    images = jnp.asarray(plans.observations.image)  # [B, L, H, W, C]
    poses = np.asarray(jax.jit(jax.vmap(lambda f: tracker.poses(params, f)))(images))
    length = np.asarray(plans.length)
    out = poses.copy()
    for b, n in enumerate(length):
        if 0 < n < poses.shape[1]:
            out[b, n:] = poses[b, n - 1]
    return out


PROTOCOLS = ("world_model", "open_loop", "closed_loop")
PER_START_FIELDS = ("best_coverage", "min_err_cm", "final_err_cm", "final_yaw_err_rad")


def per_start_rows(method: str, protocol: str, metrics: dict, starts: tasks.StartSet,
                   offset: int = 0) -> list:
    """One record per start of ``metrics`` (arrays ``[runs, B, ...]`` of
    :func:`wpjax.baselines.rollout.episode_metrics`, averaged over runs); ``start`` is the
    index in the full start set, ``offset`` + the index in ``metrics``."""
    rows = []
    for b in range(metrics["coverage95"].shape[1]):
        i = offset + b
        row = dict(method=method, source=method, protocol=protocol, start=i,
                   episode=int(starts.episode[i]), step=int(starts.step[i]))  # fmt: skip
        for j, th in enumerate(THRESHOLDS_M):
            row[f"success_{th * 100:g}cm"] = float(np.mean(metrics["success"][:, b, j]))
        row["coverage95"] = float(np.mean(metrics["coverage95"][:, b]))
        for k in PER_START_FIELDS:
            row[k] = float(np.mean(metrics[k][:, b]))
        rows.append(row)
    return rows


def metrics_from_records(records: list[dict]) -> dict:
    """The ``[1, B, ...]`` metrics of :func:`per_start_rows` records of one protocol (a single
    run per start, as the MCTS methods have), in start order."""
    records = sorted(records, key=lambda r: r["start"])
    success = np.array([[r[f"success_{th * 100:g}cm"] for th in THRESHOLDS_M] for r in records])
    out = {"success": success[None] > 0.5,
           "coverage95": np.array([r["coverage95"] for r in records])[None] > 0.5}
    for k in PER_START_FIELDS:
        out[k] = np.array([r[k] for r in records])[None]
    return out


def mcts_rows(name: str, records: list[dict], num_starts: int) -> list[dict]:
    """Summary rows of an MCTS method from its per-start records (every protocol present);
    ``complete`` says whether all ``num_starts`` starts are in."""
    rows = []
    for protocol in dict.fromkeys(r["protocol"] for r in records):
        m = metrics_from_records([r for r in records if r["protocol"] == protocol])
        done = int(m["coverage95"].shape[1])
        rows += [dict(r, protocol=protocol, reward=name.split("_", 1)[1], source=name,
                      complete=done == num_starts)
                 for r in ro.summary_rows(f"{name} ({protocol})", m)]  # fmt: skip
    return rows


def longest_mcts_episode(timing: list[dict]) -> int | None:
    """The most steps any MCTS episode of ``timing`` (the table's timing records) ran, or None
    where no MCTS method has finished a slice."""
    steps = [t["steps_max"] for t in timing
             if t.get("method") in MCTS_METHODS and t.get("steps_max") is not None]  # fmt: skip
    return max(steps, default=None)


def short_bc_rows(timing: list[dict]) -> dict[str, int]:
    """The BC methods of ``timing`` whose episodes are shorter than the longest MCTS episode
    (the protocol runs them as long as it): method -> the steps they ran. A BC row goes stale
    this way when MCTS slices added after it run longer episodes; ``--policy ... --merge``
    runs it again at the new length."""
    longest = longest_mcts_episode(timing)
    if longest is None:
        return {}
    return {t["method"]: int(t["steps"]) for t in timing
            if t.get("method") not in MCTS_METHODS and t.get("steps") is not None
            and int(t["steps"]) < longest}  # fmt: skip


def markdown_table(rows: list[dict], num_starts: int, timing: list[dict] | None = None) -> str:
    """The table as markdown (written next to the JSON): success per method and protocol, then
    the published numbers, then the methods that do not have all ``num_starts`` starts yet and
    the BC rows (from ``timing``) whose episodes are shorter than the longest MCTS episode."""
    if not rows:
        return "(no results)\n"
    lines = ro.summary_table(rows).splitlines()
    crits = list(dict.fromkeys(r["criterion"] for r in rows))
    for name, values in REFERENCE.items():
        cells = [f"{100 * v:.0f}%" for v in values][: len(crits)]
        cells += [""] * (len(crits) - len(cells))
        lines.append(f"| {name} (published) | " + " | ".join(cells) + " |")
    partial = {r["method"]: r["starts"] for r in rows if not r.get("complete", True)}
    if partial:
        lines += ["", "Not complete: " + "; ".join(f"{m}: {k} of {num_starts} starts"
                                                   for m, k in partial.items()) + "."]  # fmt: skip
    short = short_bc_rows(timing or [])
    if short:
        longest = longest_mcts_episode(timing)
        which = "; ".join(f"{m}: {k} steps" for m, k in short.items())
        lines += ["", f"Shorter than the longest MCTS episode ({longest} steps), so to run again "
                  f"with `--policy ... --merge`: {which}."]
    return "\n".join(lines) + "\n"


def mpc_model(args, wm):
    """``(tracking_model, its own parameters)`` of :class:`wpjax.agent.Agent` from
    ``--mpc-world-model`` (a network of its own, else ``wm``), ``--mpc-wm-num-steps`` and
    ``--mpc-fast-variance`` (else the checkpoint's statistics); ``(None, None)`` without any
    of them (the MPC tracks in ``wm``)."""
    steps, fast = getattr(args, "mpc_wm_num_steps", None), getattr(args, "mpc_fast_variance", False)
    own = getattr(args, "mpc_world_model", None)
    if steps is None and not fast and own is None:
        return None, None
    from wpjax import world_model as wm_lib

    tracking, params = (wm, None) if own is None else wm_lib.load(own)
    tracking = wm_lib.with_fast_variance(wm_lib.with_sampler(tracking, num_steps=steps),
                                         fast or tracking.config.denoiser.fast_variance)
    return tracking, params


def settings_digest(name: str, args, n: int, batch: int) -> str:
    """A hash of everything a method's episodes depend on: checkpoints (by content), the
    dataset (by file names and sizes), starts, seeds, slice size and budgets."""
    stamp = {}
    own = METHOD_REWARDS[name][1] if name in METHOD_REWARDS else None
    for k in DIGEST_FILES + ((own,) if own not in DIGEST_FILES and own else ()):
        p = getattr(args, k)
        if p is not None:
            stamp[k] = files_digest(Path(p), content=k != "data")
    if getattr(args, "starts", None) is not None:
        stamp["starts"] = files_digest(Path(args.starts), content=True)
    settings = dict(method=name, files=stamp, num_starts=n, batch=batch,
                    start_seed=args.start_seed, held_out_fraction=args.held_out_fraction,
                    split_seed=args.split_seed, plan_seed=args.plan_seed,
                    budgets=dataclasses.asdict(args.budgets))  # fmt: skip
    for k in ("wm_num_steps", "mpc_wm_num_steps"):  # absent from the earlier digests
        if getattr(args, k, None) is not None:
            settings[k] = getattr(args, k)
    if getattr(args, "mpc_fast_variance", False):
        settings["mpc_fast_variance"] = True
    return fingerprint(settings)


def resumable(old: dict | None, name: str, digest: str) -> tuple[dict[int, float], list[dict]]:
    """The finished slices (index → wall seconds) and per-start records of method ``name`` in
    an earlier document ``old`` written with the same settings (``digest``); none otherwise."""
    if not old:
        return {}, []
    for t in old.get("timing", []):
        if t.get("source") == name and t.get("settings_digest") == digest:
            slices = {int(k): float(v) for k, v in t.get("slice_wall_s", {}).items()}
            records = [r for r in old.get("per_start", []) if r.get("source") == name]
            return slices, records
    return {}, []


def check_kept_starts(name: str, records: list[dict], starts, out: Path) -> None:
    """Raise ValueError unless every kept record was made on the current start of its index
    (same held-out episode and step): the settings digest knows the dataset only by its file
    sizes, so a dataset regenerated differently would otherwise pass unnoticed."""
    moved = sorted({r["start"] for r in records
                    if r["start"] >= len(starts)
                    or (r["episode"], r["step"]) != (int(starts.episode[r["start"]]),
                                                     int(starts.step[r["start"]]))})  # fmt: skip
    if moved:
        raise ValueError(f"--resume: the kept records of {name} in {out} were made on other "
                         f"start states (episode and step differ at starts {moved[:5]}); "
                         f"regenerate the dataset with the same seed or run without --resume")


def slice_time_short(limit: float | None, slice_wall: dict, compile_s: float | None,
                     now: float | None = None, earlier: dict | None = None,
                     start: float | None = None) -> str | None:
    """Why the next slice would not end within ``limit`` s of ``start`` (a
    ``time.monotonic()`` reading; default :data:`T0`, this script's start), or ``None`` if it
    would (or no slice time is known yet, or there is no limit).

    The estimate is the slowest slice so far (``slice_wall``: slice -> s), plus ``compile_s``
    (the recorded compile time; ``None`` once compiled), plus 5%. A method with no slice timed
    yet goes by ``earlier`` (:func:`run_mcts`'s record of the methods this process ran before
    it: their slowest slice, ``"slice_s"``, and quickest compile, ``"compile_s"``, the one
    counted when ``compile_s`` is 0, i.e. not yet compiled): every method's slice calls the
    same world model and planner, so the second method of a call no longer starts a slice that
    the time left cannot hold."""
    earlier = earlier or {}
    if not slice_wall and "slice_s" in earlier:
        slice_wall = {0: earlier["slice_s"]}
        if compile_s == 0.0:
            compile_s = earlier.get("compile_s", 0.0)
    if limit is None or not slice_wall:
        return None
    need = 1.05 * (max(slice_wall.values()) + (compile_s or 0.0))
    start = T0 if start is None else start
    left = limit - ((time.monotonic() if now is None else now) - start)
    if need <= left:
        return None
    what = f"slice {max(slice_wall.values()):.0f} s" + (
        f" + compile {compile_s:.0f} s" if compile_s else "")
    return f"it needs about {need:.0f} s ({what}, +5%), {max(left, 0.0):.0f} s are left of " \
           f"--time-limit {limit:g}"


def run_mcts(name: str, args, scene, wm, prior_params, prior, starts, wm_params,
             old: dict | None, save, earlier: dict | None = None) -> dict:
    """All starts of one MCTS method, slice by slice (``--batch`` problems per jitted call).

    After every slice the per-start records and the summary so far are written through
    ``save(rows, per_start, timing, figures)``, so a run cut off by a time limit keeps its
    finished slices; with ``--resume`` the slices already in ``old`` (same settings) are
    kept and only the others run. ``earlier`` (a dict shared by the methods of one process)
    gets the slowest slice and the quickest compile timed here, for the ``--time-limit``
    estimate of the methods after this one (:func:`slice_time_short`)."""
    earlier = {} if earlier is None else earlier
    from wpjax.rewards import load_tracker

    method = reward_method(name, args, scene)
    tracking, tracking_params = mpc_model(args, wm)
    agent = ag.Agent(wm, prior, method.value_fn,
                     ag.AgentConfig(action_limit=float(scene.action_limit)),
                     tracking_model=tracking)  # fmt: skip
    params = ag.AgentParams(world_model=wm_params, prior=prior_params, reward=method.params,
                            tracking=tracking_params)  # fmt: skip
    mcts, runner = planner_configs(args.budgets, float(scene.action_limit))
    tracker, t_params = load_tracker(args.tracker)

    def env_start(sim, frames, actions):
        g_img = tasks.goal_image(scene, sim)
        goal = method.goal_fn(method.params, frames[-1], g_img, scene.goal)
        return agent.env_state(scene, params, sim, frames, actions, goal)

    n = len(starts)
    batch = n if args.batch is None else min(args.batch, n)
    num_slices = -(-n // batch)
    digest = settings_digest(name, args, n, batch)
    slice_wall, records = resumable(old if args.resume else None, name, digest)
    slice_wall = {i: w for i, w in slice_wall.items() if i < num_slices}
    reused = sorted(slice_wall)
    kept = {r["start"] // batch for r in records}
    records = [r for r in records if r["start"] // batch in slice_wall]
    if set(reused) - kept:
        raise ValueError(f"--resume: slices {sorted(set(reused) - kept)} of {name} have no "
                         f"per-start records in {args.out}")  # fmt: skip
    check_kept_starts(name, records, starts, args.out)
    progress = Progress()
    keys = jax.random.split(jax.random.PRNGKey(args.plan_seed), n)
    build = jax.jit(jax.vmap(env_start))
    compiled, compile_s, figures = None, 0.0, []
    # per start: steps executed, plans searched, the first plan's length, plans executed (the
    # others were refused for a predicted return <= 0) and segments ended by a drift
    stats = {"num_steps": [], "num_plans": [], "plan_length": [], "num_accepted": [],
             "num_drift_stops": []}  # fmt: skip
    old_timing = next((t for t in (old or {}).get("timing", [])
                       if t.get("source") == name and reused), {})  # fmt: skip
    compile_s = float(old_timing.get("compile_s", 0.0))  # this run's, if it compiles
    # which commit, machine and time ran each slice (a resumed table mixes runs)
    slice_prov = {int(i): v for i, v in old_timing.get("slice_provenance", {}).items()
                  if int(i) in slice_wall}  # fmt: skip
    for k in stats:
        if old_timing.get(f"{k}_by_slice"):
            stats[k] = [[i, v] for i, v in old_timing[f"{k}_by_slice"] if i in slice_wall]
    print(f"{name}: {n} problems in {num_slices} slices of {batch}"
          + (f"; slices {reused} kept from {args.out}" if reused else ""), flush=True)  # fmt: skip

    def timing() -> dict:
        wall = sum(slice_wall.values())
        done = sum(min(batch, n - i * batch) for i in slice_wall)
        flat = {k: [x for _, v in stats[k] for x in v] for k in stats}
        # slices run before the last two were recorded lack them: means over those that have them
        mean = {k: float(np.mean(v)) if v else None for k, v in flat.items()}
        devices = 1 if args.mesh is None else int(args.mesh.devices.size)
        return dict(method=name, source=name, problems=n, batch=batch, devices=devices,
                    settings_digest=digest,
                    complete=done == n, starts_done=done, compile_s=compile_s, wall_s=wall,
                    wall_s_per_problem=wall / max(done, 1),
                    slice_wall_s={str(i): w for i, w in sorted(slice_wall.items())},
                    slice_provenance={str(i): v for i, v in sorted(slice_prov.items())},
                    steps_mean=float(np.mean(flat["num_steps"])) if done else None,
                    steps_max=int(np.max(flat["num_steps"])) if done else None,
                    plans_mean=float(np.mean(flat["num_plans"])) if done else None,
                    plan_length_mean=float(np.mean(flat["plan_length"])) if done else None,
                    accepted_mean=mean["num_accepted"],
                    drift_stops_mean=mean["num_drift_stops"],
                    **{f"{k}_by_slice": stats[k] for k in stats})  # fmt: skip

    for s in range(num_slices):
        if s in slice_wall:
            continue
        short = slice_time_short(args.time_limit, slice_wall, None if compiled else compile_s,
                                 earlier=earlier)  # fmt: skip
        if short:
            print(f"  stopping before slice {s + 1}/{num_slices}: {short}; --resume runs the "
                  f"rest", flush=True)  # fmt: skip
            break
        i = s * batch
        keep = min(batch, n - i)
        idx = np.minimum(np.arange(i, i + batch), n - 1)  # pad the last slice
        part = starts.take(idx)
        env = build(jax.tree.map(jnp.asarray, part.sim), jnp.asarray(part.frames),
                    jnp.asarray(part.actions))  # fmt: skip
        k = keys[i]
        if compiled is None:
            t0 = time.perf_counter()
            compiled = ag.run_agent.lower(agent, scene, params, env, mcts, None, runner, k,
                                          progress_fn=None if args.no_step_progress
                                          else progress,
                                          mesh=args.mesh).compile()  # fmt: skip
            compile_s = time.perf_counter() - t0
            earlier["compile_s"] = min(compile_s, earlier.get("compile_s", compile_s))
            print(f"  compiled in {compile_s:.1f} s", flush=True)
        progress.start(batch * runner.max_steps)
        t0 = time.perf_counter()
        ep = jax.device_get(jax.block_until_ready(compiled(params, env, k)))
        slice_wall[s] = time.perf_counter() - t0
        earlier["slice_s"] = max(slice_wall[s], earlier.get("slice_s", 0.0))
        slice_prov[s] = {k: v for k, v in provenance().items() if k != "command"}
        ep = jax.tree.map(lambda x, keep=keep: np.asarray(x)[:keep], ep)
        judged = {
            "world_model": tracked_plan_poses(tracker, t_params, ep.first_plan),
            "open_loop": ep.open_loop_poses,
            "closed_loop": ep.poses,
        }
        for protocol, poses in judged.items():
            m = {key: v[None] for key, v in ro.episode_metrics(scene, poses).items()}
            records += per_start_rows(name, protocol, m, starts, offset=i)
        records.sort(key=lambda r: (PROTOCOLS.index(r["protocol"]), r["start"]))
        stats["num_steps"].append([s, np.asarray(ep.log.num_steps).tolist()])
        stats["num_plans"].append([s, np.asarray(ep.log.num_plans).tolist()])
        stats["plan_length"].append([s, np.asarray(ep.first_plan.length).tolist()])
        accepted = np.asarray(ep.log.accepted).sum(axis=-1)  # [B]
        stats["num_accepted"].append([s, accepted.astype(int).tolist()])
        stats["num_drift_stops"].append([s, np.asarray(ep.log.num_drift_stops).tolist()])
        if s == 0 and args.figures > 0:
            path = args.out.parent / "figures" / f"{args.out.stem}_{name}.png"
            plan_figure(path, scene, ep, agent.chunk, args.figures)
            figures.append(str(path.relative_to(ROOT) if path.is_relative_to(ROOT) else path))
        closed = [r for r in records if r["protocol"] == "closed_loop"]
        print(f"  slice {s + 1}/{num_slices}: {keep} problems in {slice_wall[s]:.1f} s; "
              f"closed loop so far ({len(closed)} starts): success at 5 cm "
              f"{np.mean([r['success_5cm'] for r in closed]):.0%}", flush=True)  # fmt: skip
        save(mcts_rows(name, records, n), records, [timing()], figures)
    t = timing()
    print(f"  ran in {t['wall_s']:.1f} s ({t['wall_s_per_problem']:.2f} s per problem)",
          flush=True)  # fmt: skip
    return dict(rows=mcts_rows(name, records, n), per_start=records, timing=t, figures=figures)


def plan_figure(path: Path, scene, ep, chunk: int, count: int) -> None:
    """World-model frames of the first plan (top) over the simulator's open-loop frames
    (bottom), every ``chunk`` steps, one pair of rows per start."""
    from PIL import Image

    render = jax.jit(jax.vmap(scene.renderer.render))
    count = min(count, ep.open_loop_poses.shape[0])
    rows = []
    for b in range(count):
        n = max(int(ep.first_plan.length[b]), 1)
        ts = list(range(chunk - 1, n, chunk)) or [n - 1]
        wm = np.asarray(ep.first_plan.observations.image[b, ts])
        sim = np.asarray(render(jnp.asarray(ep.open_loop_poses[b, ts]),
                                jnp.asarray(ep.open_loop_pusher[b, ts])))  # fmt: skip
        rows.append(np.concatenate(list(wm), axis=1))
        rows.append(np.concatenate(list(sim), axis=1))
    w = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 2), (0, w - r.shape[1]), (0, 0)), constant_values=255) for r in rows]
    img = np.concatenate(rows, axis=0)[..., :3]
    scale = max(1, 96 // int(ep.first_plan.observations.image.shape[2]))  # small frames: enlarge
    img = img.repeat(scale, axis=0).repeat(scale, axis=1)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.png")
    Image.fromarray(img).save(tmp)
    tmp.replace(path)
    print(f"wrote {path}")


def starts_record(starts: tasks.StartSet, resolution: int) -> dict:
    """The start states as the output records them (``starts``): enough to run the BC rows
    again without the dataset (float32 values, which JSON keeps exactly)."""
    return dict(resolution=resolution, seed=int(starts.seed),
                episode=[int(e) for e in starts.episode], step=[int(t) for t in starts.step],
                qpos=np.asarray(starts.sim.qpos, np.float32).tolist(),
                qvel=np.asarray(starts.sim.qvel, np.float32).tolist())  # fmt: skip


def starts_from_record(rec: dict, out: Path) -> tuple[tasks.StartSet, int]:
    """``(starts, resolution)`` from a :func:`starts_record` (no camera histories: enough for
    the BC rows). Raises ValueError when the record is malformed."""
    try:
        episode = np.asarray(rec["episode"], np.int64)
        step = np.asarray(rec["step"], np.int64)
        qpos = np.asarray(rec["qpos"], np.float32)
        qvel = np.asarray(rec["qvel"], np.float32)
        res, seed = int(rec["resolution"]), int(rec["seed"])
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{out}: its 'starts' record is malformed ({e!r})") from e
    n = len(episode)
    shapes_ok = step.shape == (n,) and qpos.ndim == qvel.ndim == 2 and len(qpos) == len(qvel) == n
    if not shapes_ok or not (np.isfinite(qpos).all() and np.isfinite(qvel).all()):
        raise ValueError(f"{out}: its 'starts' record is malformed (episode {episode.shape}, "
                         f"step {step.shape}, qpos {qpos.shape}, qvel {qvel.shape}, or "
                         f"non-finite states)")  # fmt: skip
    sim = SimState(qpos=qpos, qvel=qvel)
    empty = np.zeros((n, 0, res, res, 3), np.uint8)
    return tasks.StartSet(sim=sim, frames=empty, actions=np.zeros((n, 0, 2), np.float32),
                          episode=episode, step=step, seed=seed), res  # fmt: skip


def check_recorded_starts(rec: dict, starts: tasks.StartSet, out: Path) -> None:
    """Raise ValueError unless the starts drawn now are those ``out`` recorded (same episode,
    step and simulator state): a dataset regenerated differently (another machine's physics)
    would otherwise mix two start sets in one table."""
    now = starts_record(starts, 0)
    for key in ("episode", "step", "qpos", "qvel"):
        if not np.array_equal(np.asarray(rec.get(key)), np.asarray(now[key])):
            raise ValueError(f"--merge/--resume: the starts of --data/--starts differ from "
                             f"those recorded in {out} ({key}); use the start file or dataset "
                             f"the table was made with, or neither for the BC rows")  # fmt: skip


def read_old(args, num_starts: int) -> dict | None:
    """The existing ``--out`` document for ``--merge``/``--resume`` (None without either, or
    when there is none); it must hold the same starts."""
    import json

    if not (args.merge or args.resume) or not args.out.is_file():
        return None
    try:
        old = json.loads(args.out.read_text())
    except (OSError, ValueError) as e:
        msg = f"--merge/--resume: {args.out} is not a readable results file ({e})"
        raise SystemExit(msg) from e
    cfg = old.get("config", {})
    if cfg.get("start_seed") != args.start_seed or cfg.get("num_starts") != num_starts:
        raise SystemExit(f"--merge/--resume: {args.out} holds other starts (seed "
                         f"{cfg.get('start_seed')}, {cfg.get('num_starts')} starts)")
    return old


def save_starts(args) -> int:
    """``--save-starts``: draw the table's starts from ``--data`` and write the start file."""
    ds = agent_common.load_dataset_arg(args, "push_t", verify=True)
    starts = tasks.held_out_starts(ds, args.num_starts, args.start_seed, START_HISTORY,
                                   args.held_out_fraction, args.split_seed)  # fmt: skip
    return agent_common.save_problems(args, starts, ds, "push-T starts")


def file_starts(args, history: int | None) -> tuple[tasks.StartSet, int]:
    """``(starts, resolution)`` of ``--starts``: its first ``--num-starts``, drawn with the
    flags' seed and split and with ``history`` frames when given (anything else exits with a
    message)."""
    starts, _ = agent_common.load_problems(args, "push_t", args.start_seed, args.num_starts,
                                           history)  # fmt: skip
    return starts.take(np.arange(args.num_starts)), int(starts.frames.shape[2])


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.save_starts is not None:
        return save_starts(args)
    old = read_old(args, args.num_starts)
    recorded = (old or {}).get("starts")
    history = START_HISTORY
    if args.methods:
        from wpjax import world_model as wm_lib

        try:
            wm, wm_params = wm_lib.load(args.world_model)
        except (CheckpointError, ConfigError, ValueError) as e:
            raise SystemExit(f"--world-model: {e}") from e
        if args.wm_num_steps is not None:
            wm = wm_lib.with_sampler(wm, num_steps=args.wm_num_steps)
        history = wm.history
    if args.starts is not None:
        starts, res = file_starts(args, history if args.methods else None)
    elif args.data is None:  # BC rows only, on the starts recorded in --out
        if recorded is None:
            raise SystemExit(f"--data is needed: {args.out} records no starts (a table written "
                             f"before they were recorded, or none); run once with --data")
        cfg = old.get("config", {})
        for key in ("held_out_fraction", "split_seed"):
            if cfg.get(key) != getattr(args, key):
                raise SystemExit(f"--{key.replace('_', '-')} {getattr(args, key)} differs from "
                                 f"the {cfg.get(key)} of the starts recorded in {args.out}")
        try:
            starts, res = starts_from_record(recorded, args.out)
        except ValueError as e:
            raise SystemExit(str(e)) from e
        if len(starts) != args.num_starts or starts.seed != args.start_seed:
            raise SystemExit(f"{args.out} records {len(starts)} starts of seed {starts.seed}, "
                             f"not {args.num_starts} of seed {args.start_seed}")
    else:
        ds = agent_common.load_dataset_arg(args, "push_t")
        res = int(ds["frames"].shape[1])
    scene = make_scene("push_t", resolution=res)
    rows, per_start, timing, figures = [], [], [], []
    if args.data is not None:
        starts = tasks.held_out_starts(ds, args.num_starts, args.start_seed, history,
                                       args.held_out_fraction, args.split_seed)  # fmt: skip
    if recorded is not None and (args.data is not None or args.starts is not None):
        try:
            check_recorded_starts(recorded, starts, args.out)
        except ValueError as e:
            raise SystemExit(str(e)) from e
    config = dict(
        num_starts=len(starts), start_seed=args.start_seed,
        held_out_fraction=args.held_out_fraction, split_seed=args.split_seed,
        plan_seed=args.plan_seed, policy_seed=args.policy_seed, runs=args.runs,
        budgets=dataclasses.asdict(args.budgets),
        goal="scene.goal (T at the board centre)",
    )  # fmt: skip
    if args.starts is not None:
        config["starts_file"] = agent_common.problems_record(args)
    for k in ("wm_num_steps", "mpc_wm_num_steps"):
        if getattr(args, k) is not None:
            config[k] = getattr(args, k)
    if args.mpc_world_model is not None:
        config["mpc_world_model"] = portable_path(args.mpc_world_model)
    if args.mpc_fast_variance:
        config["mpc_fast_variance"] = True

    def write(new_rows, new_per_start, new_timing, new_figures, echo=True):
        """Everything so far (finished methods and the one in progress) to ``--out``."""
        all_rows = rows + new_rows
        extra = dict(per_start=per_start + new_per_start, timing=timing + new_timing,
                     figures=figures + new_figures, config=config, reference=REFERENCE,
                     starts=starts_record(starts, res))  # fmt: skip
        if old is not None:
            all_rows, extra = merge_methods(old, all_rows, extra, ("per_start", "timing"),
                                            field="source")  # fmt: skip
            extra["figures"] = sorted(set(old.get("figures", [])) | set(extra["figures"]))
        write_results(args.out, all_rows, extra=extra, echo=echo)
        with atomic_path(args.out.with_suffix(".md")) as tmp:
            tmp.write_text(markdown_table(all_rows, len(starts), extra["timing"]))
        return all_rows

    try:
        if args.methods:
            from wpjax import prior as prior_lib

            prior, prior_params = prior_lib.load(args.prior)
            earlier = {}  # the slice and compile times so far, for --time-limit
            for name in args.methods:
                out = run_mcts(name, args, scene, wm, prior_params, prior, starts, wm_params,
                               old, lambda *a: write(*a, echo=False), earlier)  # fmt: skip
                rows += out["rows"]
                per_start += out["per_start"]
                timing.append(out["timing"])
                figures += out["figures"]
        # the longest MCTS episode of the table: the methods run now and those kept from
        # --out (a BC row added to a finished table runs as long as its MCTS rows did)
        kept = [t for t in (old or {}).get("timing", []) if t.get("method") in MCTS_METHODS
                and t.get("method") not in args.methods]  # fmt: skip
        longest = longest_mcts_episode(timing + kept) or args.budgets.max_steps
        bc_steps = args.bc_steps or longest
        sims = SimState(qpos=jnp.asarray(starts.sim.qpos), qvel=jnp.asarray(starts.sim.qvel))
        for method, path in args.specs:
            policy = ro.load_policy(method, path)
            t0 = time.perf_counter()
            m, _ = ro.evaluate_policy(scene, policy, num_starts=len(starts), runs=args.runs,
                                      max_steps=bc_steps, policy_seed=args.policy_seed,
                                      starts=sims)  # fmt: skip
            wall = time.perf_counter() - t0
            rows += [dict(r, protocol="closed_loop", source=method, complete=True)
                     for r in ro.summary_rows(method, m)]  # fmt: skip
            per_start += per_start_rows(method, "closed_loop", m, starts)
            timing.append(dict(method=method, source=method, problems=len(starts), runs=args.runs,
                               steps=bc_steps, wall_s=wall, complete=True))  # fmt: skip
    except (CheckpointError, ConfigError, ValueError) as e:
        raise SystemExit(f"push_t_table: {e}") from e
    all_rows = write([], [], [], [])
    print(ro.summary_table(all_rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
