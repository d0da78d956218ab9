#!/usr/bin/env bash
# The GPU measurements of docs/results.md and docs/benchmarks.md, in calls of at most 10 minutes
# (the lent machine's limit; a machine may be given back between calls, so every call ends with
# its own results). Usage on the device machine, from the repository root:
#   bash scripts/gpu_study.sh PHASE [DEADLINE_S]
# PHASE
#   ablation  train the ablation sweep (resuming runs/ablation_paper if a warm machine still has
#             it) until DEADLINE_S seconds after the start minus EVAL_RESERVE, then evaluate.
#             Size: ABL_ARGS (default "--seeds 3 --envs 2048", the 2026-12-14 runs) and ABL_CHUNKS
#             (default "--chunks 40"); the full preset is ABL_ARGS="" ABL_CHUNKS="" (~17 min of
#             training on an H100: TRAIN_ONLY=1 in a first call, then the same phase again to finish
#             and evaluate).
#   recipe    experiments.recipe: the three-stage recipe on the preset's seeds at 4,096 envs, from the 650-iteration
#             policies, resumable across calls (the comment at the phase says more).
#   jt        train the joint-target policy of experiments.transfer until the deadline.
#   ps        train row 3's policy on the closed chain in MJX (experiments.transfer) until the deadline.
#   combo     two processes side by side on the card (each with 45 % of its memory): the ablation
#             with COMBO_ABL_ARGS (default "--variants proposed --seeds 2 --envs 2048") and the
#             ps training, both until the deadline (the ablation keeps EVAL_RESERVE for its
#             evaluation). For a session with time for one call only. COMBO_ALT="--env NAME=VALUE ..." adds
#             another process: the same ablation with those settings (runs/ablation_alt), and gives
#             each process 30 % of the card's memory when three run (2026-12-16: COMBO_ALT with the phase weights
#             x3, which became the default). COMBO_ALT_ABL_ARGS gives that process its own size
#             (default: COMBO_ABL_ARGS). COMBO_PS=0 leaves out the ps training.
#   bench     experiments.benchmark (env, rollout, train and its splits: the critic inside the env loop, 1 epoch,
#             bf16 matmuls) and brax's PPO
#             (2026-12-16 with float32 matmuls too: the benchmark's share of 510 s ended before its train row).
#   profile   a jax.profiler trace of one training chunk, summarised by Python source (experiments.profile_summary).
# A policies file too big to carry beside the wheels (the 15-run file is 26 MB; carry is 64 MiB with the
# ~21 MB working tree and ~39 MB of wheels): split it, `head -c 5000000 F > runs/xfer/part1` and
# `tail -c +5000001 F > runs/xfer/part2`, carry .whl + runs/xfer/part1 in one call and runs/xfer/part2 in
# the next (ignored paths stay on a warm machine), then `cat runs/xfer/part1 runs/xfer/part2 > F` and
# ABL_ARGS="--init-from F" (prepared 2026-12-16 for the paper preset's second half; no machine came).
# Simpler, one call (2026-12-16, eighth session): keep docs/ (~20 MB of figures and policies, not needed
# on the device) out of what travels for that call, `git rm -r -q --cached docs; echo /docs/ >> .git/info/exclude`,
# carry .whl + F, then restore here with `sed -i '\#^/docs/$#d' .git/info/exclude; git reset -q -- docs`
# (tried in 8 calls of that session with the 26 MB file: none was refused for size, but no machine came).
# Since commit c2734c8 (ninth session) the continuation trains the preset's chunks 9..16 (before, from chunk 1).
# Since commit 785be97 (twelfth session) --init-from restarts the learning rate at its floor and holds it for one
# iteration (fresh Adam; docs/agents.md): runs continued after that are not comparable to earlier continuations' first chunk.
# The same continuation with the mean-velocity reward and the critic seeing v̄ (eleventh session; best on the CPU):
# ABL_ARGS="--init-from runs/xfer/paper400_policies.npz --env critic_vel_mean=True --widen-critic
#   --env-from 12:rewards.weights.tracking_lin_vel=6.0 --env-from 12:rewards.weights.tracking_mean_lin_vel=6.0".
# Twelfth session (CPU): from a phase-locked policy the same term keeps the hop on the clock (docs/results.md); on a GPU,
# lock first and add the term late, e.g. the 2-seed recipe of 2026-12-16 to 1,350 it., then --env critic_vel_mean=True
# --widen-critic --env rewards.weights.tracking_lin_vel=6.0 --env rewards.weights.tracking_mean_lin_vel=6.0 from its policies.npz.
# Fourteenth session (2026-12-17): runs/xfer/paper400_policies.npz (never in git) was not in the checkout, so the
# preset's second half cannot be continued; the full preset from scratch is TRAIN_ONLY=1 ABL_ARGS="" ABL_CHUNKS=""
# in one call, then the same without TRAIN_ONLY on the warm machine (~1,100 s of device time in all). With less
# time: the best policy on the clock, one run at 4,096 envs (1.7 MB, carry .whl + that file copied to runs/):
#   EVAL_RESERVE=120 PLOT_SEEDS=1 ABL_ARGS="--variants estimation_only --seeds 1 --envs 4096
#   --init-from runs/est_b_policies.npz --env critic_vel_mean=True --env rewards.weights.tracking_lin_vel=6.0
#   --env rewards.weights.tracking_mean_lin_vel=6.0" ABL_CHUNKS="--chunks 100" bash scripts/gpu_study.sh ablation 575
# (runs/est_b_policies.npz = docs/policies/ablation_lock_vmean_est_cpu1024_estimation_only_seed0.npz). Since that
# session the evaluation runs on both robots (--eval-robot both): keep EVAL_RESERVE about twice what it was.
# Fifteenth session (2026-12-17): the preset from scratch ran to 650 of its 800 iterations in two calls (the first
# with TRAIN_ONLY=1 ... 575, the second EVAL_RESERVE=110 ABL_ARGS="" ABL_CHUNKS="" ... 560; docs/results.md). Its 15
# policies are in git (docs/policies/ablation_paper650_gpu_15runs.npz, 26 MB), so the preset's last three chunks are one
# call (~330 s: chunks 14..16 from that file, then both robots' evaluation): docs/ out of the tree with the two git
# commands above, carry [".whl", "docs/policies/ablation_paper650_gpu_15runs.npz"] (~64 MB), and
#   EVAL_RESERVE=110 ABL_ARGS="--init-from docs/policies/ablation_paper650_gpu_15runs.npz" ABL_CHUNKS="" bash scripts/gpu_study.sh ablation 560
# (checked on the CPU: "iteration 650, i.e. from chunk 14 ... stage 2/2: chunks 14..16"; fresh Adam and the learning
# rate restarted at its floor, so not bit-identical to an uninterrupted run).
# Sixteenth session (2026-12-17): no machine came for that command in 14 calls (13 failed starts, 1 refusal), so it
# is still the next GPU step (the carry was accepted). With time left on the warm machine after it: keep its result
# (mv runs/ablation_paper runs/ablation_paper800) and continue the proposed variant past the preset's budget,
#   ABL_ARGS="--variants proposed --init-from runs/ablation_paper800/policies.npz --single-stage --env rewards.weights.tracking_lin_vel=6.0" ABL_CHUNKS="--chunks 28" PLOT_SEEDS=5
# (checked on the CPU: it loads the 5 proposed runs of the 15-run file by name), to see whether 1,400 iterations lock its hop.
# The CPU probes of that session (docs/results.md) suggest the budget alone may not: there, 300 it. at the base tracking
# weight left the hop the same at every T, while --env rewards.weights.off_schedule_contact=-2.0 (keeping the preset's
# stage) locked it in 150 it. at a higher speed error. That continuation is the same ABL_ARGS with that --env and
# --env-from 16:rewards.weights.tracking_lin_vel=6.0 (the tracking stage from the start, as in the probe) in place of
# --single-stage and the tracking --env.
# Seventeenth session (2026-12-17): again no machine in 15 calls; the finish above is still the next GPU step. A CPU
# probe of that session (docs/results.md) from the locked policy docs/policies/ablation_paper1050_osc2_vmean_cpu1024_proposed_seed0.npz
# kept the hop within 0.5 % of T but levelled off at 0.15 m/s randomized / 0.09-0.12 nominal in 500 it.
# Eighteenth session (2026-12-17): no machine in 20 calls; the finish above is still the next GPU step. Its CPU probe
# continued that 1,050-it. policy with smaller PPO steps (--train ppo.desired_kl=0.005 --train ppo.max_lr=1e-3
# --train ppo.entropy_coef=0.003, same --env) and reached 0.051 m/s nominal / 0.131 randomized on the clock at 1,300 it.
# (0.061-0.070 nominal at the later checkpoints). The 5-seed GPU test of that recipe, after the finish, on the warm machine:
# the proposed runs from runs/ablation_paper800 with, in order, --env rewards.weights.off_schedule_contact=-2.0 (150 it.),
# then + --widen-critic --env critic_vel_mean=True and the two tracking weights 6.0 (250 it., --single-stage), then + the
# three --train settings above (250 it.; without --widen-critic, the saved critic is wide already); each stage is one call of ABL_ARGS="--variants proposed --init-from ..." PLOT_SEEDS=5.
# Nineteenth and twentieth sessions (2026-12-17/18): no machine came; the finish above is still the next GPU step. Their CPU
# probes (docs/results.md, fifth and sixth): the three stages on seed 1 lock the hop again (within 0.5 % of T) at 0.093 m/s
# nominal; merged into one stage they lock it on seeds 0 and 1 but at 0.070 / 0.103, so the 5-seed test keeps three stages.
# Twenty-first session (2026-12-18): that 5-seed test is now one phase, `recipe` (above), which starts from the 650-it. file
# and so does not need the finish first: with the same docs/ step and carry as the finish,
#   EVAL_RESERVE=60 bash scripts/gpu_study.sh recipe 570
# and the same again on the warm machine if the deadline cut it (checked on the CPU with RECIPE_ARGS="--seeds 1 --envs 16
# --eval-robot nominal": the three stages from iteration 650 to 800, 1,050 and 1,300, then the evaluation; a second call skips
# the stages already done). Order on a machine: the finish first (~330 s), then the recipe. Third, a question that only the
# GPU can answer (the CPU at 1,024 envs learns per env step, ~3,200 iterations for the preset's 800; docs/results.md, the
# seventh probe): the preset from scratch with the off-schedule penalty -2.0 from the start, in two calls as in the fifteenth
# session with ABL_ARGS="--env rewards.weights.off_schedule_contact=-2.0" (~20 min of device time; mv runs/ablation_paper first).
# Fourth, and last (docs/results.md: a 25-step estimator history took two CPU seeds of the recipe to 0.056-0.058 nominal, but
# over five seeds 0.066 +- 0.009, and a seed-2 control with H = 5 got as far in the same 250 iterations): the same from
# scratch with ABL_ARGS="--env history_len=25" (not the paper's H = 5), only if device time is left after the others.
# Thirtieth session (2026-12-21): THE FINISH RAN, in two calls on one warm H100 (774 s of device time were left when a
# machine came): EVAL_RESERVE=60 PLOT_SEEDS=5 ABL_ARGS="--variants proposed --init-from docs/policies/ablation_paper650_gpu_15runs.npz"
# ABL_CHUNKS="" ... ablation 280 (the 5 proposed runs, 187 s), then mv runs/ablation_paper runs/ablation_paper_proposed and the same
# with --variants estimation_only,latent_only ... ablation 420 (256 s). Policies: docs/policies/ablation_paper800_gpu_proposed_5runs.npz
# and ablation_paper800_gpu_est_lat_10runs.npz (docs/results.md, "all 800 iterations"). The next GPU steps: `recipe 570` (above,
# from the 650-it. file as it is), then the preset from scratch with the off-schedule penalty -2.0, then H = 25.
# Thirty-first session (2026-12-21): THE RECIPE RAN, one variant per call on one warm H200 (522, 417 and 431 s):
#   EVAL_RESERVE=60 bash scripts/gpu_study.sh recipe 570, then RECIPE_ARGS="--variants estimation_only" ... recipe 560 and
#   RECIPE_ARGS="--variants latent_only" ... recipe 540, renaming runs/recipe_{1,2,3} between the calls (a stage whose folder
#   is done is skipped, so the next variant needs its own folders). The proposed hop locked within 0.3 % of T, 0.049 m/s
#   nominal / 0.113 randomized (docs/results.md, "the three-stage recipe on one GPU"); policies in
#   docs/policies/ablation_paper1300_recipe_gpu_{proposed,est,lat}_5runs.npz. From scratch: the preset's first 650 it. with its
#   tracking stage where the 16-chunk preset has it, `python -m experiments.ablation --preset paper --chunks 13 --env-from
#   12:rewards.weights.tracking_lin_vel=6.0 --train-only --out runs/p650`, then RECIPE_FROM=runs/p650/policies.npz. Not yet run: the preset from scratch with the off-schedule
#   penalty -2.0 (above), H = 25. Since then `python -m experiments.recipe [--from F] [--variants V]` runs the same stages
#   as one Python command (from scratch without --from; --train-minutes for all stages, the same command resumes).
# Everything small that a phase wrote (summaries, JSON, figures, policies.npz, metrics.jsonl,
# logs; never the checkpoints, which hold every env's state) is tarred into $OUT, split into
# 15 MiB parts: unpack here with `cat results_*.tgz.* | tar xzf -`.
set -u
T0=$(date +%s)
PHASE=$1; DEADLINE=${2:-570}
export PYTHONUNBUFFERED=1 OMEGA_JAX_CACHE=$PWD/.cache/jax
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT" runs
left() { echo $(( DEADLINE - ($(date +%s) - T0) )); }
log() { echo "[gpu_study $(( $(date +%s) - T0 )) s] $*"; }
quiet() { grep -v "Failed to import" ; }
pack() {  # tar (small files only) into $OUT in 15 MiB parts: the transfer takes 16 MiB a file, 8 files
  local name=$1; shift
  tar czf "/tmp/$name.tgz" --exclude=checkpoints --exclude=tensorboard "$@" 2>/dev/null
  split -b 15M -d "/tmp/$name.tgz" "$OUT/$name.tgz." && ls -la "$OUT" | grep "$name"
}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
python -c "import jax; print('jax', jax.__version__, jax.devices())"
case "$PHASE" in
  ablation)
    # TRAIN_ONLY=1: train until the deadline and stop (a later call on the warm machine resumes and
    # evaluates); EVAL_RESERVE is then only the time kept for packing.
    [ "${TRAIN_ONLY:-0}" = 1 ] && EVAL_ARG=--train-only || EVAL_ARG=
    MIN=$(python -c "print(max(1.0, ($(left) - ${EVAL_RESERVE:-150}) / 60))")
    log "ablation (${ABL_ARGS---seeds 3 --envs 2048}, ${ABL_CHUNKS---chunks 40}) for $MIN min${EVAL_ARG:+, train only}"
    python -m experiments.ablation --preset paper ${ABL_ARGS---seeds 3 --envs 2048} ${ABL_CHUNKS---chunks 40} --out runs/ablation_paper \
      --train-minutes "$MIN" $EVAL_ARG 2>&1 | quiet | tee -a runs/ablation_paper.log
    [ -z "$EVAL_ARG" ] && python -m experiments.plot_training runs/ablation_paper --seeds ${PLOT_SEEDS:-3} 2>&1 | quiet
    pack results_ablation runs/ablation_paper runs/ablation_paper.log ;;
  recipe)
    # The three-stage recipe that locks the proposed hop to the clock (docs/results.md, "The paper preset + the three-stage
    # recipe on one GPU") on the preset's 5 seeds at its 4,096 envs, from their 650-iteration policies (RECIPE_FROM, the
    # 15-run file by default), by experiments.recipe: one folder per stage in runs/recipe (osc to 800 it., vmean to 1,050,
    # fine to 1,300 and both robots' evaluation). A stage already done is skipped and one cut by the deadline resumes, so
    # the same call again on a warm machine (ignored paths stay) goes on where this one stopped. RECIPE_ARGS goes to
    # experiments.recipe (e.g. --variants proposed; the thirty-first session's calls ran one variant each, ~420-520 s on
    # an H200, with this phase's earlier shell version of the same stages, commit a431711, folders runs/recipe_{1,2,3}).
    FROM=${RECIPE_FROM:-docs/policies/ablation_paper650_gpu_15runs.npz}
    MIN=$(python -c "m = ($(left) - ${EVAL_RESERVE:-60}) / 60; print(f'{max(m, 1.0):.2f}')")
    log "recipe from $FROM (${RECIPE_ARGS:-all variants}) for $MIN min"
    python -m experiments.recipe --from "$FROM" ${RECIPE_ARGS:-} --out runs/recipe --train-minutes "$MIN" 2>&1 | quiet | tee -a runs/recipe.log
    [ -f runs/recipe/fine/eval.json ] && python -m experiments.plot_training runs/recipe/fine --seeds ${PLOT_SEEDS:-5} 2>&1 | quiet
    pack results_recipe runs/recipe runs/recipe.log ;;
  jt)
    MIN=$(python -c "print(max(1.0, ($(left) - 40) / 60))")
    log "joint-target policy for $MIN min"
    python -m experiments.transfer --train-joint-target --train-only --preset paper --envs 2048 --chunks 40 \
      --out runs/transfer --train-minutes "$MIN" 2>&1 | quiet | tee runs/transfer_jt.log
    pack results_jt runs/transfer runs/transfer_jt.log ;;
  ps)
    MIN=$(python -c "print(max(1.0, ($(left) - 40) / 60))")
    log "parallel-simulation (closed chain) policy for $MIN min"
    python -m experiments.transfer --train-parallel-sim --train-only --preset paper --envs ${PS_ENVS:-2048} --chunks 40 \
      --out runs/transfer --train-minutes "$MIN" 2>&1 | quiet | tee runs/transfer_ps.log
    pack results_ps runs/transfer runs/transfer_ps.log ;;
  combo)
    MIN_A=$(python -c "print(max(1.0, ($(left) - ${EVAL_RESERVE:-120}) / 60))")
    MIN_B=$(python -c "print(max(1.0, ($(left) - 45) / 60))")
    log "combo: ablation (${COMBO_ABL_ARGS---variants proposed --seeds 2 --envs 2048}) for $MIN_A min + eval, ps for $MIN_B min"
    combo_ablation() {  # OUT_DIR ABLATION_ARGS [EXTRA ARGS...]: train + evaluate + plot into OUT_DIR, log OUT_DIR.log
      local out=$1 args=$2; shift 2
      python -m experiments.ablation --preset paper $args --chunks 40 "$@" --out "$out" --train-minutes "$MIN_A" 2>&1 | quiet > "$out.log"
      python -m experiments.plot_training "$out" --seeds 2 2>&1 | quiet >> "$out.log"
    }
    ABL=${COMBO_ABL_ARGS---variants proposed --seeds 2 --envs 2048}
    NPROC=$(( 1 + ${COMBO_PS:-1} + $( [ -n "${COMBO_ALT:-}" ] && echo 1 || echo 0 ) ))
    export XLA_PYTHON_CLIENT_MEM_FRACTION=$( [ "$NPROC" -ge 3 ] && echo 0.3 || echo 0.45 )  # of the card, per process
    log "combo: $NPROC processes, memory fraction $XLA_PYTHON_CLIENT_MEM_FRACTION each"
    if [ -n "${COMBO_ALT:-}" ]; then  # another process: the same ablation with other --env settings
      log "combo: + the same ablation with $COMBO_ALT into runs/ablation_alt"
      combo_ablation runs/ablation_alt "${COMBO_ALT_ABL_ARGS-$ABL}" $COMBO_ALT &
    fi
    combo_ablation runs/ablation_paper "$ABL" &
    if [ "${COMBO_PS:-1}" != 0 ]; then
      python -m experiments.transfer --train-parallel-sim --train-only --preset paper --envs ${PS_ENVS:-2048} --chunks 40 \
        --out runs/transfer --train-minutes "$MIN_B" 2>&1 | quiet > runs/transfer_ps.log &
    fi
    wait
    tail -n 25 runs/ablation_paper.log; [ -n "${COMBO_ALT:-}" ] && tail -n 25 runs/ablation_alt.log; tail -n 6 runs/transfer_ps.log 2>/dev/null
    pack results_combo runs/ablation_paper runs/ablation_paper.log runs/transfer runs/transfer_ps.log $( [ -n "${COMBO_ALT:-}" ] && echo runs/ablation_alt runs/ablation_alt.log ) ;;
  bench)
    log "benchmark"
    timeout $(( $(left) - 200 )) python -m experiments.benchmark --only env,rollout,train --env-batch ${BENCH_ENV_BATCH:-4096,61440} \
      --train-envs 4096 --sweep 15 --train-cfg value_pass=per_step --train-cfg ppo.num_epochs=1 \
      --train-cfg network.matmul_precision=BF16_BF16_F32 --out runs/benchmark.json 2>&1 | quiet | tee runs/benchmark.log
    log "brax PPO"
    timeout $(( $(left) - 30 )) python -m experiments.brax_baseline --num-envs 4096 --timesteps 5000000 --out runs/brax_baseline.json 2>&1 | quiet | tee runs/brax.log
    pack results_bench runs/benchmark.json runs/benchmark.log runs/brax_baseline.json runs/brax.log ;;
  profile)
    # a jax.profiler trace of one training chunk (1 run, PROFILE_ENVS envs; PROFILE_ONLY=env,train adds the env rows),
    # summarised by source (experiments.profile_summary); the trace itself stays on the machine (~100 MB).
    # PROFILE_ARGS: more benchmark arguments, e.g. "--train-cfg reset_mode=per_rollout" (a row of that form beside it)
    log "profile"
    timeout $(( $(left) - 40 )) python -m experiments.benchmark --only ${PROFILE_ONLY:-train} --env-batch ${PROFILE_ENVS:-4096} \
      --train-envs ${PROFILE_ENVS:-4096} --sweep 1 ${PROFILE_ARGS:-} --profile runs/profile --out runs/benchmark_profile.json 2>&1 | quiet | tee runs/profile.log
    for d in runs/profile runs/profile_cfg*; do [ -f "$d/hlo.txt" ] && python -m experiments.profile_summary "$d" --top 30 2>&1 | quiet | tee -a runs/profile.log; done
    pack results_profile runs/benchmark_profile.json runs/profile.log runs/profile*/profile_summary.json runs/profile*/profile_summary.csv ;;
  *) echo "unknown phase $PHASE (ablation | recipe | jt | ps | combo | bench | profile)"; exit 2 ;;
esac
log "done"
