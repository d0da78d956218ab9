#!/usr/bin/env bash
# The GPU studies of docs/results.md and docs/benchmarks.md in calls of at most 10 minutes (a lent
# machine may be given back between calls, so every call packs its own results). From the repository root:
#   bash scripts/gpu_study.sh PHASE [DEADLINE_S]
# PHASE
#   ablation  experiments.ablation --preset paper with ABL_ARGS (default none: the whole preset; "--variants proposed":
#             its 5 proposed runs, one 10-minute call on an H100) until DEADLINE_S minus EVAL_RESERVE, then the
#             evaluation; TRAIN_ONLY=1 trains only. The same call again resumes runs/ablation_paper.
#   jt        the joint-target policy of experiments.transfer until the deadline.
#   ps        the closed-chain policy of experiments.transfer (ClosedChainEnv) until the deadline.
#   bench     experiments.benchmark (env, rollout, train and its splits) and brax's PPO.
#   warp      experiments.benchmark's env, agreement, rollout and train rows on both MJX backends (--physics-impl jax,warp;
#             WARP_ONLY picks sections); needs warp-lang carried in .whl/warp_a + .whl/warp_b.
#   flags     experiments.benchmark's env and train rows (raw stepping, env.step; 1 and 15 training runs of 4,096 envs) per XLA flag set of
#             XLA_SETS (';'-separated; an empty set is XLA's defaults), each in its own process: launch-bound programs
#             are sensitive to XLA:GPU's command buffers (CUDA graphs) and while-loop handling. Sizes: FLAGS_ENV_BATCH,
#             FLAGS_TRAIN_ENVS, FLAGS_SWEEP.
#   profile   a jax.profiler trace of one training chunk, summarised by Python source (experiments.profile_summary);
#             its HLO text comes back too (the source attribution of GPU fusions is read from it).
# Everything small that a phase wrote (summaries, JSON, figures, policies.npz, metrics.jsonl, logs; never the
# checkpoints) is tarred into $OUT in 15 MiB parts: unpack with `cat results_*.tgz.* | tar xzf -`.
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
# A machine without MuJoCo, MJX and brax installed: a carried site tarball (.whl/site_tgz/site.tgz) is unpacked once.
if [ -f .whl/site_tgz/site.tgz ] && [ ! -d .whl/site/mujoco ]; then mkdir -p .whl/site && tar xzf .whl/site_tgz/site.tgz -C .whl/site; fi
# warp-lang (for MJX's Warp backend) travels as an xz'd tar in two parts, .whl/warp_a and .whl/warp_b, over two calls
# to a warm machine (ignored paths stay there): unpacked once both are there.
if [ -d .whl/warp_a ] && [ -d .whl/warp_b ] && [ ! -d .whl/site/warp ]; then
  mkdir -p .whl/site && cat .whl/warp_a/* .whl/warp_b/* | xz -d | tar x -C .whl/site && echo "warp-lang unpacked"
fi
[ -d .whl/site ] && export PYTHONPATH=$PWD/.whl/site:$PWD
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
python -c "import jax; print('jax', jax.__version__, jax.devices())"
case "$PHASE" in
  ablation)
    [ "${TRAIN_ONLY:-0}" = 1 ] && EVAL_ARG=--train-only || EVAL_ARG=
    MIN=$(python -c "print(max(1.0, ($(left) - ${EVAL_RESERVE:-150}) / 60))")
    log "ablation (${ABL_ARGS:-the whole preset}) for $MIN min${EVAL_ARG:+, train only}"
    python -m experiments.ablation --preset paper ${ABL_ARGS:-} --out runs/ablation_paper \
      --train-minutes "$MIN" $EVAL_ARG 2>&1 | quiet | tee -a runs/ablation_paper.log
    pack results_ablation runs/ablation_paper runs/ablation_paper.log  # first: the curves can be drawn on the CPU
    [ -z "$EVAL_ARG" ] && python -m experiments.plot_training runs/ablation_paper --seeds ${PLOT_SEEDS:-3} 2>&1 | quiet \
      && pack results_curves runs/ablation_paper/train/*.png ;;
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
  bench)
    log "benchmark"
    timeout $(( $(left) - 200 )) python -m experiments.benchmark --only env,rollout,train --env-batch ${BENCH_ENV_BATCH:-4096,61440} \
      --train-envs 4096 --sweep 15 --train-cfg value_pass=per_step --train-cfg ppo.num_epochs=1 \
      --train-cfg network.matmul_precision=BF16_BF16_F32 --out runs/benchmark.json 2>&1 | quiet | tee runs/benchmark.log
    log "brax PPO"
    timeout $(( $(left) - 30 )) python -m experiments.brax_baseline --num-envs 4096 --timesteps 5000000 --out runs/brax_baseline.json 2>&1 | quiet | tee runs/brax.log
    pack results_bench runs/benchmark.json runs/benchmark.log runs/brax_baseline.json runs/brax.log ;;
  warp)
    log "benchmark on MJX's JAX and Warp backends (${WARP_ONLY:-env,agreement,rollout,train})"
    timeout $(( $(left) - 30 )) python -m experiments.benchmark --only ${WARP_ONLY:-env,agreement,rollout,train} \
      --env-batch ${BENCH_ENV_BATCH:-4096,61440} --train-envs 4096 --sweep 15 --physics-impl jax,warp \
      --out runs/benchmark_warp.json 2>&1 | quiet | tee runs/benchmark_warp.log
    pack results_warp runs/benchmark_warp.json runs/benchmark_warp.log ;;
  flags)
    SETS=${XLA_SETS-";--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,CONDITIONAL,WHILE;--xla_gpu_enable_command_buffer="}
    BASE_FLAGS=${XLA_FLAGS:-}; i=0
    IFS=';' read -r -a SET_LIST <<< "$SETS"; [ "${SETS: -1}" = ";" ] && SET_LIST+=("")
    for f in "${SET_LIST[@]}"; do
      [ "$(left)" -lt 60 ] && { log "no time left for set $i ($f)"; break; }
      log "flag set $i: '${f:-XLA defaults}'"
      echo "$i	$f" >> runs/bench_flags.tsv
      XLA_FLAGS="$BASE_FLAGS $f" timeout $(( $(left) - 20 )) python -m experiments.benchmark --only env,train --env-batch ${FLAGS_ENV_BATCH:-4096,61440} \
        --train-envs ${FLAGS_TRAIN_ENVS:-4096} --sweep ${FLAGS_SWEEP:-15} --out runs/bench_flags_$i.json 2>&1 | quiet | tee -a runs/bench_flags.log
      i=$((i + 1))
    done
    pack results_flags runs/bench_flags.tsv runs/bench_flags.log runs/bench_flags_*.json ;;
  profile)
    # 1 run of PROFILE_ENVS envs (PROFILE_ONLY=env,train adds the env rows; PROFILE_ARGS more benchmark options)
    log "profile"
    timeout $(( $(left) - 40 )) python -m experiments.benchmark --only ${PROFILE_ONLY:-train} --env-batch ${PROFILE_ENVS:-4096} \
      --train-envs ${PROFILE_ENVS:-4096} --sweep 1 ${PROFILE_ARGS:-} --profile runs/profile --out runs/benchmark_profile.json 2>&1 | quiet | tee runs/profile.log
    for d in runs/profile runs/profile_cfg*; do [ -f "$d/hlo.txt" ] && python -m experiments.profile_summary "$d" --top 30 2>&1 | quiet | tee -a runs/profile.log; done
    pack results_profile runs/benchmark_profile.json runs/profile.log runs/profile*/profile_summary.json runs/profile*/profile_summary.csv runs/profile*/hlo.txt ;;
  *) echo "unknown phase $PHASE (ablation | jt | ps | bench | flags | profile)"; exit 2 ;;
esac
log "done"
