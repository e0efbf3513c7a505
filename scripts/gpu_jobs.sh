#!/usr/bin/env bash
# The GPU steps the open issues wait for, run in order within one time budget.
#
#   bash scripts/gpu_jobs.sh OUT BUDGET_S STEP...
#   WHEELS=.whl_min bash scripts/gpu_jobs.sh "$OUT" 585 bench data prior priorev
#
# Each step runs under its own time limit, cut to what is left of BUDGET_S seconds (a step
# with under 30 s left is skipped and the script says so); its log is OUT/<step>.log, the
# last lines of which are printed, and its results are written or copied to OUT. Outputs
# that later steps need (data/, runs/) stay in the checkout, so a second call on the same
# machine continues where the first stopped.
#
# WHEELS=DIR installs DIR/*.whl (no index, no dependencies) into a temporary site folder
# first, for a machine without network access whose image lacks them: MuJoCo's pair for the
# push-T steps, gym-pusht's (gym-pusht, pymunk, pygame, shapely, gymnasium, cffi; its cv2 from
# the image) for the gym steps, which import no MuJoCo. The checkout and the carried wheels
# must fit the device tool's 64 MiB: carry the MuJoCo pair slimmed by
# `python scripts/slim_wheels.py .whl .whl_min` (11 MB instead of 33; WHEELS=.whl_min).
# scripts/gpu_bg.sh runs this script detached, so that one chain of steps runs on across
# the device tool's calls (GPU_BG=1 then marks the call recorded below).
# COMMIT=<sha> records that commit in the results' provenance when the checkout has no .git.
# Every result written by a step also records this call (the settings below that are set, then
# `bash scripts/gpu_jobs.sh $OUT BUDGET_S STEP...`, with this checkout's path written $PWD) as
# its provenance's `call` (WPJAX_CALL; printed first), so a file that comes back, and every
# entry merged into it on the machine, says which call made it.
# RETURN_CACHE=1 also returns JAX's compilation cache (runs/jax_cache, every program compiled
# on this machine: the table's slice program, ~80 s to compile) as OUT/jax_cache.tgz when it
# is under 15 MiB; unpacked into runs/jax_cache here and carried (carry runs/jax_cache), a
# fresh machine of the same GPU model and jax version loads it instead of compiling.
#
# Steps (the issue each one is for, and the command it runs):
#   bench     4   eval/bench_planner.py with the oracle-plan rows (batch 20 and 100)
#   planbench 7   eval/bench_planning.py (100 MCTS plans in the world model, one MPC update;
#                 REPEATS timed runs, default 1) -> OUT/bench_planning.json
#   mpcsweep  7   one CEM-MPC update (16 samples x 10 iterations, one problem) under XLA's
#                 default flags, with CUDA-graph command buffers extended to while loops
#                 (cmdbuf_while) and switched off (cmdbuf_off), with 3 iterations (the
#                 table's tracking), with one Euler step of the world model instead of 3
#                 (euler1), with a 2-step window (window2), with one-pass group-norm
#                 statistics (fastvar, --fast-variance), with both of those cuts
#                 (euler1_fastvar), with one Euler step and a 2-step window (euler1_window2)
#                 and with that and one-pass statistics (euler1_window2_fastvar)
#                 -> in OUT/mpcsweep.tgz: bench_mpc_<variant>.json for the two with XLA
#                 flags of their own (each its own process, about 80 s on an H100, most of it
#                 set-up), bench_mpc_variants_<time>.json for the others (eval/bench_planning.py
#                 --mpc-variants: one process, one set-up, then the update's compile and 20
#                 timed repeats a variant), their logs, and eval/mpc_sweep_summary.py's
#                 mpc_sweep.json of all the variants this machine has run: is the 219 ms
#                 update bound by kernel launches, and which cut reaches 50 ms?
#                 MPC_VARIANTS="euler1_window2 euler1_window2_fastvar" runs those only (a
#                 later call on the same machine adds to runs/mpcsweep)
#   profile   3,7 where the device time goes: one MPC update (eval/bench_planning.py --only
#                 mpc --batch 1 --profile) and world-model rollouts at batch 16 and 1024 in
#                 bf16 (eval/bench_world_model.py --what generate --profile), each profiled
#                 with jax.profiler -> OUT/bench_mpc_profile.json, bench_wm_profile.json
#                 (kernel summaries by name and kind; eval/profile_summary.py turns them into
#                 eval/results/profile_gpu.json); RETURN_TRACES=1 also returns the Perfetto
#                 traces as OUT/profile.tgz; PROFILE_VARIANT=fastvar: the same with the world
#                 model's one-pass group-norm statistics (--fast-variance), files suffixed
#                 _fastvar
#   table     7   eval/push_t_table.py --resume with the shipped models on the fixed starts
#                 of eval/starts/push_t_seed7.npz (no play data needed: regenerated play data
#                 holds other states at the same episodes and steps):
#                 METHODS (default mcts_progress; or mcts_geometric, mcts_progress_turns,
#                 mcts_progress_turns_any, mcts_latent_masked, mcts_latent_masked_turns_any),
#                 --batch TABLE_BATCH
#                 (default 20: two 217-s slices and the compile fit one call); the table
#                 is runs/table/push_t_table.json (rewritten after every slice, so a call cut
#                 off by its limit keeps what it finished and the next call continues it; a
#                 machine without it starts from eval/results/push_t_table.json, the committed
#                 partial table, if there is one), copied with its .md and figures to OUT;
#                 TABLE_LIMIT (s, default 590) ends it sooner, to leave the rest of the
#                 budget to later steps when a slice would not fit anyway; within its limit
#                 the table starts no slice that its earlier slice (and compile) times say
#                 cannot end in time (push_t_table.py --time-limit; a method's first slice
#                 goes by the methods run before it in the call), so such a call ends
#                 early instead of being cut off mid-slice
#   SCENE (push_t, push_cubes or push_chain; default push_t) names the scene of the steps
#   data, wm, prior, encoder and sceneeval; the others are push-T's.
#   tablebc   7   the BC rows of the table: eval/push_t_table.py --merge with the runs of
#                 the dp and act steps (those that exist; --policy diffusion_policy, act,
#                 act_ensemble) on the table's starts, 5 runs each for as many steps as the
#                 table's longest MCTS episode (so run it after the MCTS rows: 300 steps
#                 without any); on the start file's states, as table; the table (and .md)
#                 copied to OUT as for table
#   tune      7   the table's protocol on another start set, for settings not tuned on the
#                 table's starts (eval/starts/push_t_seed<TUNE_SEED>.npz if it exists, else
#                 drawn from data/push_t_play): METHODS (default mcts_geometric), TUNE_SEED (8),
#                 TUNE_STARTS (20), TUNE_BATCH (10), --max-replans REPLANS (9; the table's
#                 budget has 4, and every table episode used all 5 plans) ->
#                 OUT/tune_<method>_seed<seed>_r<replans>.json (resumable like table);
#                 WM_NUM_STEPS=N: the world model samples with N Euler steps
#                 (push_t_table.py --wm-num-steps; 1: a third of the denoiser calls), file
#                 suffix _eN; the MPC alone, for the 50 ms control update:
#                 MPC_WM_NUM_STEPS=N (--mpc-wm-num-steps, the search keeps 3 steps; _mN),
#                 MPC_ITERATIONS=N (--mpc-iterations, the table's 3; _iN), MPC_WINDOW=N
#                 (--mpc-window, the table's 4; _wN), MPC_FAST_VARIANCE=1 (--mpc-fast-variance,
#                 one-pass group-norm statistics in the MPC's model; _fv), MPC_WM=PATH
#                 (--mpc-world-model: the MPC tracks in a network of its own, e.g. the lean
#                 step's runs/wm_lean_push_t/params; _lean); at most TUNE_LIMIT s (590; a
#                 gpu_bg.sh chain's budget), and a call starts no slice it cannot finish
#   data      3-8 play data: 4 h at 64 px, seed 0 (skipped if data/<scene>_play exists)
#   wm        3,8 the world model (configs/world_model_push_t.py, any scene) on that data for
#                 WM_MINUTES (whole minutes, default 8; auto: what the budget left holds, 1
#                 to 8, less 70 s) into runs/wm_<scene>; a second call on
#                 the same machine resumes it for another WM_MINUTES (one call of 590 s holds
#                 6 minutes after the data step, 7 with the fidelity step). For push-T then
#                 eval/world_model_fidelity.py on it (into runs/wm_push_t/fidelity/), on
#                 held-out windows of this data and on the committed fixed windows
#                 (eval/windows/push_t_fidelity_seed0.npz: ..._windows.json); the
#                 run's params, config, metrics, samples (and fidelity files) as
#                 OUT/wm_<scene>_run.tgz (the Orbax training checkpoints stay behind)
#   distill   3,7 the push-T world model distilled to one denoiser call a frame
#                 (configs/world_model_push_t_distill.py; TEACHER, default the shipped
#                 checkpoints/world_model_push_t, or runs/wm_push_t/params after the wm step)
#                 on data/push_t_play (the data step) for DISTILL_MINUTES (default 5, so that
#                 the three fit one 590-s call; a second call resumes it) into
#                 runs/wm_distill_push_t, then its fidelity on the
#                 committed fixed windows (--min-coverage 0.2, as the committed 1- and
#                 3-step rows of world_model_fidelity_windows_*cov02_cpu.json) and one
#                 CEM-MPC update with it
#                 (eval/bench_planning.py --only mpc --batch 1 --world-model ...); the run
#                 without its checkpoints as OUT/wm_distill_push_t_run.tgz
#   lean      7   the lean push-T world model that only the MPC tracks in
#                 (configs/world_model_push_t_lean.py) on data/push_t_play (the data step)
#                 for LEAN_MINUTES (default 8) into runs/wm_lean_push_t, then its fidelity with
#                 one Euler step on the committed fixed windows (--min-coverage 0.2, as the
#                 committed rows of world_model_fidelity_windows_*cov02_cpu.json), and one
#                 CEM-MPC update (16 × 10, the issue's setting) tracking in it with one Euler
#                 step, beside the lean3_euler1 variant with random weights and the search
#                 model's euler1 (eval/bench_planning.py --only mpc --batch 1); the run without
#                 its checkpoints as OUT/wm_lean_push_t_run.tgz (its params are 9 MB)
#   prior     5,8 train/prior.py configs/prior_<scene>.py; the run (without its checkpoints)
#                 as OUT/prior_<scene>_run.tgz
#   encoder   6,8 train/encoder.py configs/encoder_push_t.py (any scene) into
#                 runs/encoder_<scene>, returned likewise
#   models    3-8 the trainers of wm, prior and encoder at once on the one GPU (each with its
#                 share of the GPU's memory: .5, .2, .2), each to its own budget (WM_MINUTES
#                 for the world model, the configs' 4 and 5 minutes for the others; sharing
#                 the GPU, each makes fewer steps in its minutes than alone: their
#                 metrics.jsonl say how many), the three runs' configs, metrics and splits
#                 (not their parameters, which stay in runs/ for sceneeval: the prior's run
#                 alone exceeds what a file from OUT may hold) as OUT/models_<scene>.tgz:
#                 the three models of a scene in one call after its data step. The prior and the
#                 encoder start when the world model's metrics.jsonl has its first line, or
#                 after MODELS_WAIT s (150): started with it on an H100, its first step
#                 came 138 s after its start (its compile times kernels on the GPU), and it
#                 ran at 13 steps/s beside them and 25 alone (push-cubes, 2026-12-25: 2,924
#                 steps in 5 minutes, 394 s for data and models); alone for its first
#                 60 s (MODELS_WAIT=60), its first step came at 52 s (push-chain: 2,792
#                 steps in 5 minutes, 398 s for data and models with WM_MINUTES=auto in a
#                 480-s call)
#   sceneeval 8   eval/push_cubes.py or eval/push_chain.py (SCENE) with those three runs and
#                 --merge, EVAL_ARGS appended, in slices of SCENE_BATCH (20) runs, each
#                 written as it ends (and mirrored to OUT), with --time-limit (the call's
#                 budget left, at most SCENE_LIMIT, 590 s), so a call starts no slice it
#                 cannot finish and the next call on the machine continues (push-cubes:
#                 100 problems, 200 s a slice on an H100, 176-181 on an H200, two slices a
#                 call; push-chain: 80 problems and 20 repeats, 169-198 s a slice; with
#                 EVAL_ARGS="--lengths 8 16 32" first, then "--lengths 64
#                 --multimodal-length 0", a call cut short loses a length, not the repeats)
#                 into
#                 runs/<scene>_eval/<scene>.json -> OUT/<scene>.json, figures/;
#                 the problems come from the committed problem file
#                 (eval/starts/push_cubes_seed11.npz, push_chain_seed13.npz: the same states
#                 on every machine, so this step needs no play data), else from the data
#   modelseval 8  models and sceneeval at once (push-cubes): eval/push_cubes.py starts with
#                 the prior and the encoder, with --wait-for-models 600 (the world model's
#                 limit with WM_MINUTES 8 is 540 s, from before its start) and its GPU memory
#                 allocated as it needs it; it builds the three models from their runs'
#                 config.json, compiles the agent while they train and runs the slices once
#                 their checkpoints are there. On an H100 (2026-12-25, run 4) the compile
#                 took 99 s after the 265-s models step, and the fifth slice (212 s) then no
#                 longer fit in the session: the chain needed about 1,590 s of the 1,558 it
#                 had
#   priorev   5   eval/prior_play.py on the push-T prior run
#   demos     5   100 push-T demonstrations, seed 200, resumed after the rounds kept in
#                 checkpoints/push_t_demos_seed200.work, new rounds of DEMO_ROUND starts
#                 (64) with up to DEMO_REPLANS re-plans (9; a round lasts as long as its
#                 slowest episode: round 2 at 9 ran past a 554 s limit on an H200, its last
#                 segments searching for a few episodes; DEMO_REPLANS=6 drops only those
#                 that need more plans; it then ran in 358 s at 6 on an H100, so the two
#                 shipped rounds hold all 100 and this step only renders them); every
#                 round's states and actions
#                 (not the frames, which exceed what comes back; the command rewrites them
#                 from the rounds in seconds) as OUT/push_t_demos_work.tgz
#   progdemos 6   the progress reward on the demonstrations (configs/progress_push_t_demos.py):
#                 data/push_t_demos (when missing, written from the kept rounds without
#                 planning: DEMOS=100, the default, takes both shipped rounds, DEMOS=64
#                 the first), training,
#                 eval/progress_reward.py at 0.25, 0.5, 0.75 and 1x; the run (without its checkpoints)
#                 as OUT/progress_demos_run.tgz
#   progturns 7   the progress reward with turned goals (configs/progress_push_t_demos_turns.py)
#                 on data/push_t_demos (written first when missing, as for progdemos), then
#                 eval/reward_yaw_profile.py with it on data/push_t_play (run step data
#                 first) -> OUT/reward_yaw_profile_turns.json; its params as
#                 OUT/progress_turns_params.tgz
#   dp, act   5   Diffusion Policy / ACT (configs/*_push_t.py; train.max_minutes from DP_MINUTES /
#                 ACT_MINUTES, whole minutes, default 4; train.steps, the cosine schedule's
#                 length, from DP_STEPS / ACT_STEPS when set: the configs' 20,000 / 10,000
#                 are far more than a run makes (on an H100, validations included, 2,500
#                 Diffusion Policy steps took 244 s and 4,500 ACT steps 331 s), so without
#                 them the rate hardly decays; a run in the same out directory resumes;
#                 DP_VARIANT / ACT_VARIANT=pusher: model.net.pusher_obs=true into
#                 runs/*_push_t_pusher, which bceval and tablebc evaluate as
#                 diffusion_policy_pusher, act_pusher, act_ensemble_pusher; DP_OVERRIDES /
#                 ACT_OVERRIDES: more config overrides, space-separated key=value, e.g.
#                 "model.shift_pixels=8 optim.weight_decay=0.1", recorded in the run's
#                 config.json) on
#                 data/push_t_demos (written first when missing, as
#                 for progdemos); the runs' configs and metrics as OUT/{dp,act}_run.tgz
#   bceval    5   eval/baselines_push_t.py on the runs that exist (100 starts x 5 runs), merged
#                 into (a copy of) eval/results/baselines_push_t.json
#   gymdata   10  gym-pusht play data, 300 episodes at 64 px in 12 processes (one took about
#                 1 s an episode on the 2-core CPU machine; WHEELS=.whl_gym_min: gym-pusht's
#                 wheels, slimmed as scripts/slim_wheels.py says, instead of MuJoCo's)
#   gymtrain  10  the world model (configs/world_model_push_t.py, WM_MINUTES, auto as for wm)
#                 and the prior (configs/prior_gym_pusht.py: push-T's with gym-pusht's
#                 colours) on it at once, as the models step does, into runs/wm_gym_pusht,
#                 runs/prior_gym_pusht (configs and metrics as OUT/models_gym_pusht.tgz)
#   gymeval   10  eval/pusht_external.py evaluate, GYM_EPISODES (50) episodes from seed 1000,
#                 GYM_BATCH (25) at once (as many gym-pusht environments under one vmapped
#                 loop), written after each batch to runs/gym_pusht_eval/gym_pusht.json
#                 (mirrored to OUT) with --merge and --time-limit (at most GYM_LIMIT, 590 s),
#                 so a call starts no batch it cannot finish and the next call on the machine
#                 continues
#   pipeline  7   train/push_t_pipeline.py --root runs/pipeline --jobs PIPELINE_JOBS (3), the
#                 stages PIPELINE_STAGES (every one but the table: play data, the models,
#                 the demonstrations planned from scratch, Diffusion Policy, ACT), limit
#                 PIPELINE_LIMIT (590; in a scripts/gpu_bg.sh chain, the chain's budget), then
#                 runs/pipeline without parameters, checkpoints and data (logs,
#                 pipeline_timing.json, configs, metrics) as OUT/pipeline.tgz; stopped by
#                 the limit, it resumes in the next call, each trainer for what is left of its
#                 budget
#   scaling   9   on a host with several GPUs: eval/scaling_train.py (world-model training on
#                 1, 2, 4, 8 of them) and eval/bench_planning.py --devices (split planning)
set -u
if [ $# -lt 3 ]; then sed -n '2,/^[^#]/{/^#/p}' "$0"; exit 2; fi
OUT=$1 TOTAL=$2; shift 2
# every step named is checked before anything runs (a typo would otherwise stop the call
# only after the steps before it)
STEPS="bench data wm distill lean prior encoder models modelseval sceneeval priorev demos progdemos progturns dp act bceval mpcsweep profile planbench table tablebc tune gymdata gymtrain gymeval pipeline scaling"
for s in "$@"; do
  [[ " $STEPS " == *" $s "* ]] || { echo "unknown step $s (known: $STEPS)"; exit 2; }
done
case ${PROFILE_VARIANT:-} in
  ""|fastvar) ;;
  *) echo "unknown PROFILE_VARIANT=$PROFILE_VARIANT (known: fastvar)"; exit 2 ;;
esac
# the mpcsweep variants, name:XLA flags; what the flag-less ones change is eval/bench_planning.py's
# MPC_VARIANTS (tests/test_gpu_jobs.py checks that the two lists agree)
cb=FUSION,CUBLAS,CUBLASLT,CUDNN,CUSTOM_CALL,CONDITIONAL,WHILE
mpc_sweep=("base:" "cmdbuf_while:--xla_gpu_enable_command_buffer=$cb"
           "cmdbuf_off:--xla_gpu_enable_command_buffer=" "iters3:" "euler1:" "window2:"
           "fastvar:" "euler1_fastvar:" "euler1_window2:" "euler1_window2_fastvar:"
           "lean_euler1:" "lean3_euler1:" "lean3_euler1_fastvar:" "lean3:")
known=$(for v in "${mpc_sweep[@]}"; do printf '%s ' "${v%%:*}"; done)
for m in ${MPC_VARIANTS:-}; do
  [[ " $known" == *" $m "* ]] || { echo "unknown MPC_VARIANTS entry $m (known: ${known% })"; exit 2; }
done
T0=$(date +%s)
# this call as the results' provenance records it (wpjax.results.provenance: `call`): the
# settings of this header that are set, in this order, and the arguments
call=() plain='^[A-Za-z0-9_./:=,+@%$-]*$'
for v in COMMIT WHEELS SCENE METHODS TABLE_LIMIT TABLE_BATCH JAX_COMPILATION_CACHE_DIR \
         RETURN_CACHE RETURN_TRACES PROFILE_VARIANT MPC_VARIANTS REPEATS EVAL_ARGS SCENE_BATCH \
         MODELS_WAIT DEMOS DEMO_ROUND \
         DEMO_REPLANS ACT_MINUTES ACT_STEPS ACT_VARIANT ACT_OVERRIDES DP_MINUTES DP_STEPS \
         DP_VARIANT DP_OVERRIDES WM_MINUTES DISTILL_MINUTES TEACHER WM_NUM_STEPS MPC_WM_NUM_STEPS \
         MPC_ITERATIONS MPC_WINDOW MPC_FAST_VARIANCE REPLANS \
         TUNE_SEED TUNE_STARTS TUNE_BATCH GYM_EPISODES GYM_BATCH SCENE_LIMIT GYM_LIMIT GPU_BG \
         MPC_WM TUNE_LIMIT LEAN_MINUTES \
         PIPELINE_JOBS PIPELINE_STAGES PIPELINE_LIMIT XLA_FLAGS; do
  [ -n "${!v:-}" ] || continue
  q=${!v//$PWD/\$PWD}  # double-quoted where it holds more than a shell word's plain characters
  if [[ $q =~ $plain ]]; then call+=("$v=$q"); else call+=("$v=\"$q\""); fi
done
call+=(bash scripts/gpu_jobs.sh '$OUT' "$TOTAL" "$@")
export WPJAX_CALL="${call[*]}"
echo "call: $WPJAX_CALL"
mkdir -p "$OUT"
export MUJOCO_GL=${MUJOCO_GL:-disable} PYTHONUNBUFFERED=1
# compiled programs kept for the next call on the same machine (the table's slice program
# compiles in ~50 s; it runs without in-program progress lines so that it can be cached)
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-$PWD/runs/jax_cache}
[ -n "${COMMIT:-}" ] && export WPJAX_GIT_COMMIT=$COMMIT
sc=${SCENE:-push_t}
# the push-T table's fixed starts (eval/push_t_table.py --save-starts; see that script)
STARTS=eval/starts/push_t_seed7.npz
if [ -n "${WHEELS:-}" ]; then
  site=$(mktemp -d)
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
    --target "$site" "$WHEELS"/*.whl > "$OUT/pip.log" 2>&1 || { tail "$OUT/pip.log"; exit 1; }
  export PYTHONPATH=$site:$PWD${PYTHONPATH:+:$PYTHONPATH}
else
  export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH}
fi
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader 2>/dev/null | tee "$OUT/gpu.txt"
python3 -c "import jax; print(jax.__version__, jax.devices())" || exit 1

left() { echo $((TOTAL - ($(date +%s) - T0))); }
mirror() {  # file: copy it to OUT every 5 s while a step runs (it is written atomically)
  ( while sleep 5; do [ -f "$1" ] && cp -f "$1" "$OUT/"; done ) &
  MIRROR=$!
}
unmirror() { kill "$MIRROR" 2>/dev/null; wait "$MIRROR" 2>/dev/null; return 0; }
cut() {  # limit_s: that limit, cut to what is left of the budget (less 10 s)
  local limit=$1 l
  l=$(left)
  ((limit > l - 10)) && limit=$((l - 10))
  echo "$limit"
}
step() {  # name limit_s command...
  local name=$1 limit l
  limit=$(cut "$2")
  l=$(left)
  shift 2
  if ((limit < 30)); then echo "SKIP $name: $l s left"; return 1; fi
  echo "=== $name: limit $limit s, $l s left, $(date +%T)"
  timeout "$limit" "$@" > "$OUT/$name.log" 2>&1
  local rc=$?
  echo "=== $name: exit $rc, $(date +%T)"
  tail -n 25 "$OUT/$name.log"
  return $rc
}

# the demonstrator's finished rounds shipped in the repository, to resume after (once)
seed_rounds() {
  [ -e data/push_t_demos.work ] || [ -f data/push_t_demos/meta.json ] || {
    mkdir -p data && cp -r checkpoints/push_t_demos_seed200.work data/push_t_demos.work; }
}
# data/push_t_demos for the steps that train on it: the first DEMOS (default 100) episodes
# of the rounds there are (planning more only if they hold fewer)
demoset() {
  [ -f data/push_t_demos/meta.json ] && return 0
  seed_rounds
  step demoset 590 python3 -m wpjax.baselines.demos --num "${DEMOS:-100}" --max-starts 400 \
    --seed 200 --round-size "${DEMO_ROUND:-64}" --max-replans "${DEMO_REPLANS:-9}" \
    --out data/push_t_demos --keep-work
}
# DP_VARIANT / ACT_VARIANT: "" (the shipped config) or "pusher" (model.net.pusher_obs=true,
# into runs/<dp|act>_push_t_pusher, evaluated under the policies' "_pusher" names)
variant() {
  case $1 in
    "") sfx="" over=() ;;
    pusher) sfx=_pusher over=(model.net.pusher_obs=true) ;;
    *) echo "DP_VARIANT/ACT_VARIANT: unknown variant '$1' (known: pusher)"; exit 2 ;;
  esac
}
# pols: the --policy arguments of the BC runs there are, each variant under its own names
bc_policies() {
  pols=()
  for v in "" _pusher; do
    [ -d "runs/dp_push_t$v/params" ] && pols+=(--policy "diffusion_policy$v=runs/dp_push_t$v")
    [ -d "runs/act_push_t$v/params" ] && pols+=(--policy "act$v=runs/act_push_t$v" \
                                                --policy "act_ensemble$v=runs/act_push_t$v")
  done
  return 0
}

# the trainers of the steps wm, prior and encoder (the models step runs the three at once)
train_wm() {
  local m=${WM_MINUTES:-8}
  # auto: as many whole minutes (1 to 8) as the budget left holds, less 70 s for the start
  # and the export (so that a call's data step, whose time is not known ahead, leaves the
  # world model the rest of the call)
  if [ "$m" = auto ]; then m=$((($(left) - 70) / 60)); ((m > 8)) && m=8; ((m < 1)) && m=1; fi
  # train.max_minutes counts from the trainer's start, compilation included
  step wm $((m * 60 + 60)) python3 train/world_model.py --config \
    configs/world_model_push_t.py --data "data/${sc}_play" --out "runs/wm_$sc" \
    train.max_minutes="$m" \
  && { [ "$sc" != push_t ] || { step wmfid 240 python3 eval/world_model_fidelity.py \
    --run runs/wm_push_t --data data/push_t_play \
    --out runs/wm_push_t/fidelity/world_model_fidelity.json \
    && step wmfidw 120 python3 eval/world_model_fidelity.py --run runs/wm_push_t \
    --windows eval/windows/push_t_fidelity_seed0.npz \
    --out runs/wm_push_t/fidelity/world_model_fidelity_windows.json; }; }
  [ -z "${pack:-}" ] && [ -d "runs/wm_$sc/params" ] && tar czf "$OUT/wm_${sc}_run.tgz" \
    -C runs --exclude="wm_$sc/checkpoints" "wm_$sc"
  return 0
}
train_prior() {
  step prior 330 python3 train/prior.py --config "configs/prior_$sc.py" \
    --data "data/${sc}_play" --out "runs/prior_$sc" \
  && { [ -n "${pack:-}" ] || tar czf "$OUT/prior_${sc}_run.tgz" --exclude=checkpoints -C runs \
    "prior_$sc"; }
}
train_encoder() {
  step encoder 330 python3 train/encoder.py --config configs/encoder_push_t.py \
    --data "data/${sc}_play" --out "runs/encoder_$sc" \
  && { [ -n "${pack:-}" ] || tar czf "$OUT/encoder_${sc}_run.tgz" --exclude=checkpoints \
    -C runs "encoder_$sc"; }
}

# the world model and the trainers named (prior, encoder) at once on the one GPU, each with
# its share of the memory (JAX would otherwise take 75% for the first); each stops at its own
# budget. The others start once the world model logs its first steps (at most MODELS_WAIT s,
# 150), so that they do not share the GPU with its compilation. One archive of the runs comes
# back, without their parameters (the prior's run alone exceeds what a file from OUT may
# hold; the models stay in runs/ for the steps after this one on the machine)
# trainer... [-- command...]: the command (modelseval: scene_eval --wait-for-models) starts
# with the trainers named, its memory allocated as it needs it (the trainers hold .9 of it
# until they end)
train_together() {
  local trainers=() with=()
  while [ $# -gt 0 ] && [ "$1" != -- ]; do trainers+=("$1"); shift; done
  [ "${1:-}" = -- ] && { shift; with=("$@"); }
  pack=1
  ( export XLA_PYTHON_CLIENT_MEM_FRACTION=.5; train_wm ) &
  for _ in $(seq "${MODELS_WAIT:-150}"); do
    [ -s "runs/wm_$sc/metrics.jsonl" ] && break; sleep 1; done
  for r in "${trainers[@]}"; do ( export XLA_PYTHON_CLIENT_MEM_FRACTION=.2; "train_$r" ) & done
  [ ${#with[@]} -gt 0 ] && ( export XLA_PYTHON_CLIENT_PREALLOCATE=false; "${with[@]}" ) &
  wait
  pack=
  runs=(); for r in wm "${trainers[@]}"; do [ -d "runs/${r}_$sc" ] && runs+=("${r}_$sc"); done
  [ ${#runs[@]} -gt 0 ] && tar czf "$OUT/models_${sc}.tgz" --exclude=checkpoints \
    --exclude='params*' --exclude='best_params*' --exclude=samples -C runs "${runs[@]}"
  return 0
}

scene_ok() {  # step: is SCENE one that eval/<scene>.py evaluates
  case $sc in push_cubes|push_chain) ;; *) echo "$1: SCENE=$sc is not push_cubes or"\
    "push_chain"; return 1 ;; esac
}
# [flag...]: the sceneeval step with these flags added
scene_eval() {
  # every call on this machine merges into runs/<scene>_eval/<scene>.json; not the committed
  # eval/results/<scene>.json, whose models are not kept (a machine trains its own, and
  # --merge refuses results of other models)
  mkdir -p "runs/${sc}_eval"
  local f probs tl sl
  f=eval/starts/${sc}_seed$([ "$sc" = push_cubes ] && echo 11 || echo 13).npz
  probs=(--data "data/${sc}_play"); [ -f "$f" ] && probs=(--starts "$f")
  # slices of SCENE_BATCH runs, each written as it ends (and copied to OUT), starting none
  # that cannot end in time; --merge continues it
  tl=$(cut "${SCENE_LIMIT:-590}")
  sl=(--batch "${SCENE_BATCH:-20}" --time-limit $((tl > 35 ? tl - 5 : 30)))
  mirror "runs/${sc}_eval/$sc.json"
  step sceneeval "$tl" python3 "eval/$sc.py" "${probs[@]}" \
    --world-model "runs/wm_$sc/params" --prior "runs/prior_$sc/params" \
    --encoder "runs/encoder_$sc/params" --merge "${sl[@]}" ${EVAL_ARGS:-} "$@" \
    --out "runs/${sc}_eval/$sc.json"
  local rc=$?
  unmirror
  cp -r "runs/${sc}_eval/." "$OUT/"
  return $rc
}

for s in "$@"; do
  case $s in
    bench) step bench 330 python3 eval/bench_planner.py --oracle-batch 20 100 \
             --oracle-repeats 1 --out "$OUT/bench_planner.json" ;;
    data) [ -f "data/${sc}_play/meta.json" ] || step data 590 python3 -m wpjax.data.generate \
            --scene "$sc" --hours 4 --resolution 64 --seed 0 --out "data/${sc}_play" ;;
    wm) train_wm ;;
    models) train_together prior encoder ;;
    modelseval) [ "$sc" = push_cubes ] || { echo "modelseval: SCENE=$sc is not push_cubes"\
                  "(eval/push_chain.py has no --wait-for-models)"; exit 2; }
                train_together prior encoder -- scene_eval --wait-for-models 600 ;;
    distill) m=${DISTILL_MINUTES:-5} d=runs/wm_distill_push_t
             step distill $((m * 60 + 60)) python3 train/world_model.py --config \
               configs/world_model_push_t_distill.py --data data/push_t_play --out "$d" \
               teacher="${TEACHER:-checkpoints/world_model_push_t}" train.max_minutes="$m" \
             && step distillfid 150 python3 eval/world_model_fidelity.py --params "$d/params" \
               --windows eval/windows/push_t_fidelity_seed0.npz --gif-episodes 0 \
               --min-coverage 0.2 --out "$d/fidelity/world_model_fidelity_windows.json" \
             ; [ -d "$d/params" ] && step distillmpc 150 python3 eval/bench_planning.py \
               --only mpc --batch 1 --repeats 10 --world-model "$d/params" \
               --out "$d/bench_mpc.json"
             [ -d "$d/params" ] && tar czf "$OUT/wm_distill_push_t_run.tgz" -C runs \
               --exclude=wm_distill_push_t/checkpoints wm_distill_push_t ;;
    lean) m=${LEAN_MINUTES:-8} d=runs/wm_lean_push_t
          step lean $((m * 60 + 60)) python3 train/world_model.py --config \
            configs/world_model_push_t_lean.py --data data/push_t_play --out "$d" \
            train.max_minutes="$m" \
          && step leanfid 150 python3 eval/world_model_fidelity.py --params "$d/params" \
            --windows eval/windows/push_t_fidelity_seed0.npz --gif-episodes 0 --num-steps 1 \
            --min-coverage 0.2 --out "$d/fidelity/world_model_fidelity_windows_euler1.json" \
          ; [ -d "$d/params" ] && step leanmpc 200 python3 eval/bench_planning.py \
            --only mpc --batch 1 --repeats 10 --wm-num-steps 1 --mpc-world-model "$d/params" \
            --out "$d/bench_mpc_lean.json" \
          && step leanvar 240 python3 eval/bench_planning.py --only mpc --batch 1 \
            --repeats 10 --mpc-variants euler1 lean_euler1 lean3_euler1 lean3_euler1_fastvar \
            --out "$d/bench_mpc_lean_variants.json"
          [ -d "$d/params" ] && tar czf "$OUT/wm_lean_push_t_run.tgz" -C runs \
            --exclude=wm_lean_push_t/checkpoints wm_lean_push_t ;;
    prior) train_prior ;;
    encoder) train_encoder ;;
    sceneeval) scene_ok sceneeval || exit 2; scene_eval ;;
    priorev) step priorev 240 python3 eval/prior_play.py --run runs/prior_push_t \
               --out "$OUT/prior_push_t.json" ;;
    demos) seed_rounds; step demos 590 python3 -m wpjax.baselines.demos --num 100 --seed 200 \
             --round-size "${DEMO_ROUND:-64}" --max-replans "${DEMO_REPLANS:-9}" \
             --out data/push_t_demos --keep-work
           tar czf "$OUT/push_t_demos_work.tgz" -C data push_t_demos.work ;;
    progdemos) demoset && step progdemos 200 python3 train/progress.py --data data/push_t_demos \
                    --config configs/progress_push_t_demos.py --out runs/progress_push_t_demos \
               && step progdemosev 150 python3 eval/progress_reward.py --factors 0.25,0.5,0.75,1 \
                    --run runs/progress_push_t_demos --out "$OUT/progress_reward.json"
               [ -d runs/progress_push_t_demos ] && tar czf "$OUT/progress_demos_run.tgz" \
                 --exclude=checkpoints -C runs progress_push_t_demos ;;
    progturns) demoset && step progturns 200 python3 train/progress.py --data data/push_t_demos \
                    --config configs/progress_push_t_demos_turns.py \
                    --out runs/progress_push_t_demos_turns \
               && step progturnsev 150 python3 eval/reward_yaw_profile.py --data data/push_t_play \
                    --rewards progress --progress runs/progress_push_t_demos_turns/params \
                    --out "$OUT/reward_yaw_profile_turns.json"
               [ -d runs/progress_push_t_demos_turns/params ] && tar czf \
                 "$OUT/progress_turns_params.tgz" -C runs/progress_push_t_demos_turns params \
                 config.json metrics.jsonl split.json ;;
    dp) m=${DP_MINUTES:-4}; variant "${DP_VARIANT:-}"; r=dp_push_t$sfx
        demoset && step "dp$sfx" $((m * 60 + 90)) python3 train/diffusion_policy.py \
          --data data/push_t_demos --config configs/diffusion_policy_push_t.py --out "runs/$r" \
          train.max_minutes="$m" ${DP_STEPS:+train.steps=$DP_STEPS} ${over[@]+"${over[@]}"} \
          ${DP_OVERRIDES:-} \
        && tar czf "$OUT/dp${sfx}_run.tgz" --exclude=checkpoints --exclude='params*' \
             --exclude=best_params -C runs "$r" ;;
    act) m=${ACT_MINUTES:-4}; variant "${ACT_VARIANT:-}"; r=act_push_t$sfx
         demoset && step "act$sfx" $((m * 60 + 90)) python3 train/act.py \
           --config configs/act_push_t.py --data data/push_t_demos --out "runs/$r" \
           train.max_minutes="$m" ${ACT_STEPS:+train.steps=$ACT_STEPS} ${over[@]+"${over[@]}"} \
           ${ACT_OVERRIDES:-} \
         && tar czf "$OUT/act${sfx}_run.tgz" --exclude=checkpoints --exclude='params*' \
              --exclude=best_params -C runs "$r" ;;
    bceval) bc_policies; args=(${pols[@]+"${pols[@]}"})
            # merged into the committed table: the methods evaluated now replace their rows
            [ -f eval/results/baselines_push_t.json ] \
              && cp eval/results/baselines_push_t.json "$OUT/" && args+=(--merge)
            step bceval 590 python3 eval/baselines_push_t.py "${args[@]}" --policy zero \
              --out "$OUT/baselines_push_t.json" ;;
    mpcsweep) mkdir -p runs/mpcsweep; group=()
              for v in "${mpc_sweep[@]}"; do
                name=${v%%:*} flags=${v#*:}
                # MPC_VARIANTS: only the variants it names (default: all, in this order)
                [ -z "${MPC_VARIANTS:-}" ] || [[ " $MPC_VARIANTS " == *" $name "* ]] \
                  || continue
                # a variant with XLA flags of its own runs in its own process; the others
                # (eval/bench_planning.py MPC_VARIANTS) in one, after one set-up for all
                if [ -z "$flags" ]; then group+=("$name"); continue; fi
                # logs and results under runs/mpcsweep (OUT takes few files), one archive back
                XLA_FLAGS="${XLA_FLAGS:+$XLA_FLAGS }$flags" JAX_ENABLE_COMPILATION_CACHE=false \
                  OUT=runs/mpcsweep step "mpc_$name" 150 python3 eval/bench_planning.py \
                    --only mpc --batch 1 --repeats 20 --out "runs/mpcsweep/bench_mpc_$name.json"
              done
              if [ ${#group[@]} -gt 0 ]; then
                t=$(date +%H%M%S)  # a later call on this machine adds its own file
                JAX_ENABLE_COMPILATION_CACHE=false OUT=runs/mpcsweep step "mpc_variants_$t" 590 \
                  python3 eval/bench_planning.py --only mpc --batch 1 --repeats 20 \
                    --mpc-variants "${group[@]}" --out "runs/mpcsweep/bench_mpc_variants_$t.json"
              fi
              # every variant this machine has run so far, side by side
              python3 eval/mpc_sweep_summary.py runs/mpcsweep/bench_mpc_*.json \
                --out runs/mpcsweep/mpc_sweep.json
              tar czf "$OUT/mpcsweep.tgz" -C runs mpcsweep ;;
    profile) pv=${PROFILE_VARIANT:-}; pa=()
             [ "$pv" = fastvar ] && pa=(--fast-variance)
             d=profile${pv:+_$pv}; mkdir -p "runs/$d"
             step "profmpc${pv}" 200 python3 eval/bench_planning.py --only mpc --batch 1 \
               --repeats 10 ${pa[@]+"${pa[@]}"} --profile "runs/$d/mpc" \
               --out "runs/$d/bench_mpc_profile.json"
             step "profwm${pv}" 300 python3 eval/bench_world_model.py --what generate \
               --batches 16,1024 --dtypes bfloat16 --repeats 2 ${pa[@]+"${pa[@]}"} \
               --profile "runs/$d/wm" --out "runs/$d/bench_wm_profile.json"
             for f in "runs/$d"/bench_*_profile.json; do
               [ -f "$f" ] && cp "$f" "$OUT/$(basename "$f" .json)${pv:+_$pv}.json"; done
             # the Perfetto traces (about 16 MB gzipped) only on request
             [ -z "${RETURN_TRACES:-}" ] || tar czf "$OUT/$d.tgz" -C runs "$d" ;;
    planbench) step planbench 590 python3 eval/bench_planning.py --repeats "${REPEATS:-1}" \
                 --out "$OUT/bench_planning.json" ;;
    table) mkdir -p runs/table
           # a fresh machine continues the committed (partial) table
           [ -f runs/table/push_t_table.json ] || [ ! -f eval/results/push_t_table.json ] \
             || cp eval/results/push_t_table.json runs/table/
           # each finished slice is copied to OUT as it lands, so that the slices done come
           # back even if the call is cut off before the step ends
           mirror runs/table/push_t_table.json
           # --time-limit: no slice is started that could not end within the step's limit
           tl=$(cut "${TABLE_LIMIT:-590}")
           step table "$tl" python3 eval/push_t_table.py --starts "$STARTS" --resume \
             --methods ${METHODS:-mcts_progress} --batch "${TABLE_BATCH:-20}" \
             --time-limit $((tl > 35 ? tl - 5 : 30)) --no-step-progress \
             --out runs/table/push_t_table.json
           unmirror
           for f in runs/table/push_t_table.json runs/table/push_t_table.md; do
             [ -f "$f" ] && cp "$f" "$OUT/"; done
           for f in runs/table/figures/*.png; do [ -f "$f" ] && cp "$f" "$OUT/"; done ;;
    tablebc) mkdir -p runs/table
             [ -f runs/table/push_t_table.json ] || [ ! -f eval/results/push_t_table.json ] \
               || cp eval/results/push_t_table.json runs/table/
             bc_policies
             if [ ${#pols[@]} -eq 0 ]; then echo "tablebc: no runs/dp_push_t or runs/act_push_t"\
               "(run the dp or act step first)"; else
               step tablebc 590 python3 eval/push_t_table.py --starts "$STARTS" --prior none \
                 "${pols[@]}" --merge --figures 0 --out runs/table/push_t_table.json
               for f in runs/table/push_t_table.json runs/table/push_t_table.md; do
                 [ -f "$f" ] && cp "$f" "$OUT/"; done
             fi ;;
    tune) r=${REPLANS:-9}; name=tune_${METHODS:-mcts_geometric}_seed${TUNE_SEED:-8}_r$r
          # WM_NUM_STEPS=N: the world model samples with N Euler steps (its own file, _eN)
          e=(); [ -n "${WM_NUM_STEPS:-}" ] && { e=(--wm-num-steps "$WM_NUM_STEPS")
            name=${name}_e$WM_NUM_STEPS; }
          # the MPC's own settings, each with its file suffix
          [ -n "${MPC_WM_NUM_STEPS:-}" ] && { e+=(--mpc-wm-num-steps "$MPC_WM_NUM_STEPS")
            name=${name}_m$MPC_WM_NUM_STEPS; }
          [ -n "${MPC_ITERATIONS:-}" ] && { e+=(--mpc-iterations "$MPC_ITERATIONS")
            name=${name}_i$MPC_ITERATIONS; }
          [ -n "${MPC_WINDOW:-}" ] && { e+=(--mpc-window "$MPC_WINDOW")
            name=${name}_w$MPC_WINDOW; }
          [ -n "${MPC_FAST_VARIANCE:-}" ] && { e+=(--mpc-fast-variance); name=${name}_fv; }
          [ -n "${MPC_WM:-}" ] && { e+=(--mpc-world-model "$MPC_WM"); name=${name}_lean; }
          mkdir -p runs/tune
          # the seed's start file where there is one (eval/starts/push_t_seed8.npz: 20 starts)
          src=(--data data/push_t_play); f=eval/starts/push_t_seed${TUNE_SEED:-8}.npz
          [ -f "$f" ] && src=(--starts "$f")
          mirror "runs/tune/$name.json"  # its slices come back as they land, as for table
          tl=$(cut "${TUNE_LIMIT:-590}")
          step tune "$tl" python3 eval/push_t_table.py "${src[@]}" --resume \
            --time-limit $((tl > 35 ? tl - 5 : 30)) "${e[@]}" \
            --methods ${METHODS:-mcts_geometric} --start-seed "${TUNE_SEED:-8}" \
            --num-starts "${TUNE_STARTS:-20}" --batch "${TUNE_BATCH:-10}" --max-replans "$r" \
            --figures 0 --no-step-progress --out "runs/tune/$name.json"
          unmirror
          [ -f "runs/tune/$name.json" ] && cp "runs/tune/$name.json" "$OUT/" ;;
    gymdata) [ -f data/gym_pusht_play/meta.json ] || step gymdata 590 python3 \
               eval/pusht_external.py collect --out data/gym_pusht_play --episodes 300 \
               --workers 12 ;;
    gymtrain) ( sc=gym_pusht; train_together prior ) ;;
    gymeval) mkdir -p runs/gym_pusht_eval
             tl=$(cut "${GYM_LIMIT:-590}")
             mirror runs/gym_pusht_eval/gym_pusht.json
             step gymeval "$tl" python3 eval/pusht_external.py evaluate \
               --world-model runs/wm_gym_pusht/params --prior runs/prior_gym_pusht/params \
               --episodes "${GYM_EPISODES:-50}" --batch "${GYM_BATCH:-25}" --merge \
               --time-limit $((tl > 35 ? tl - 5 : 30)) \
               --out runs/gym_pusht_eval/gym_pusht.json
             unmirror
             cp runs/gym_pusht_eval/gym_pusht.json "$OUT/" 2>/dev/null ;;
    pipeline) st=${PIPELINE_STAGES:-play world_model prior tracker encoder encoder_turns_any \
                   demos progress progress_turns_any diffusion_policy act}
              # shellcheck disable=SC2086  # the stage names are words
              step pipeline "${PIPELINE_LIMIT:-590}" python3 train/push_t_pipeline.py \
                --root runs/pipeline --jobs "${PIPELINE_JOBS:-3}" --stages $st
              [ -d runs/pipeline ] && tar czf "$OUT/pipeline.tgz" --exclude=checkpoints \
                --exclude='params*' --exclude='best_params*' --exclude=samples \
                --exclude=data -C runs pipeline ;;
    scaling) n=$(nvidia-smi -L | grep -c '^GPU '); d=$(for k in 1 2 4 8; do ((k <= n)) && echo $k; done)
             step scaling 590 python3 eval/scaling_train.py --data data/push_t_play --devices $d \
               --out "$OUT/scaling_train.json" \
             && step planscale 590 python3 eval/bench_planning.py --devices $d \
               --out "$OUT/bench_planning.json" ;;
    *) echo "unknown step $s (see: bash $0)"; exit 2 ;;
  esac
done
if [ -n "${RETURN_CACHE:-}" ] && [ -d "$JAX_COMPILATION_CACHE_DIR" ]; then
  tar czf "$OUT/jax_cache.tgz" -C "$JAX_COMPILATION_CACHE_DIR" .
  if (($(stat -c %s "$OUT/jax_cache.tgz") > 15 * 1024 * 1024)); then
    echo "RETURN_CACHE: the cache is over 15 MiB, not returned"; rm -f "$OUT/jax_cache.tgz"
  fi
fi
ls -la "$OUT"
