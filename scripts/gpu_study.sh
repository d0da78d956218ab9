#!/usr/bin/env bash
# The GPU measurements of docs/results.md and docs/benchmarks.md, in calls of at most 10 minutes
# (the lent machine's limit). Usage on the device machine, from the repository root:
#   bash scripts/gpu_study.sh PHASE DEADLINE_S
# PHASE a: environment benchmark, then the ablation's training until DEADLINE_S (seconds after
#          the script's start) minus a margin; b: resume the ablation, evaluate, then the other
#          experiments' GPU parts. Outputs are tarred into $OUT (checkpoints, JAX cache, logs).
set -u
T0=$(date +%s)
PHASE=$1; DEADLINE=${2:-570}
export PYTHONUNBUFFERED=1 OMEGA_JAX_CACHE=$PWD/.cache/jax
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT" runs
left() { echo $(( DEADLINE - ($(date +%s) - T0) )); }
log() { echo "[gpu_study $(( $(date +%s) - T0 )) s] $*"; }
pack() {  # tar a folder into $OUT (files over 15 MiB are split: the transfer takes 16 MiB a file)
  local name=$1; shift
  tar czf "/tmp/$name.tgz" "$@" 2>/dev/null && split -b 15M -d "/tmp/$name.tgz" "$OUT/$name.tgz." && ls -la "$OUT" | grep "$name"
}
# what an earlier call packed comes back in .carry/ (copied there by hand, carried with the call)
for a in $(ls .carry 2>/dev/null | sed -n 's/\.tgz\.[0-9]*$//p' | sort -u); do cat .carry/$a.tgz.* | tar xzf - && log "unpacked $a"; done
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
python -c "import jax; print('jax', jax.__version__, jax.devices())"
if [ "$PHASE" = a ]; then
  log "benchmark env"
  timeout 200 python -m experiments.benchmark --only env --env-batch 4096,65536 --out "$OUT/bench_env.json" 2>&1 | grep -v "Failed to import warp"
  # size of the sweep from the measured env.step rate at 65,536 envs (training ≈ half of it):
  # the full preset (15 runs x 4096 envs) only if ~1000 iterations fit in ~13 min of training.
  ABL_ARGS=${ABL_ARGS:-$(python - "$OUT/bench_env.json" <<'PY'
import json, sys
try:
    rows = json.load(open(sys.argv[1]))["rows"]
    rate = max(r["steps_per_s"] for r in rows if r["layer"] == "env.step")
except Exception:
    rate = 0.0
print("--seeds 5" if rate >= 3.8e6 else "--seeds 3 --envs 2048" if rate >= 1.0e6 else "--seeds 3 --envs 1024")
PY
)}
  echo "$ABL_ARGS" > "$OUT/abl_args.txt"
  MIN=$(python -c "print(max(1.0, ($(left) - 45) / 60))")
  # the joint-target policy of experiments.transfer trains beside it on the same card (MJX leaves
  # the H100 far from busy at these batch sizes); each process gets part of the memory.
  export XLA_PYTHON_CLIENT_MEM_FRACTION=0.45
  (python -m experiments.transfer --train-joint-target --train-only --preset paper --envs 2048 --out runs/transfer \
     --train-minutes "$MIN" 2>&1 | grep -v "Failed to import warp" > "$OUT/joint_target_$PHASE.log") &
  log "ablation ($ABL_ARGS) training for $MIN min"
  python -m experiments.ablation --preset paper $ABL_ARGS --out runs/ablation_paper --train-minutes "$MIN" --train-only 2>&1 | grep -v "Failed to import warp" | tee "$OUT/ablation_a.log"
  wait
fi
if [ "$PHASE" = b ]; then
  MIN=$(python -c "print(max(1.0, ($(left) - ${EVAL_RESERVE:-150}) / 60))")
  log "ablation: resume for $MIN min, then evaluate"
  python -m experiments.ablation --preset paper $ABL_ARGS --out runs/ablation_paper --train-minutes "$MIN" 2>&1 | grep -v "Failed to import warp" | tee "$OUT/ablation_b.log"
  cp runs/ablation_paper/*.png runs/ablation_paper/summary.md "$OUT/" 2>/dev/null
fi
log "packing"
if [ "$PHASE" = a ]; then pack runs_$PHASE runs/ablation_paper runs/transfer; else
  pack results_$PHASE --exclude=checkpoints --exclude=tensorboard runs/ablation_paper runs/transfer; fi
pack cache_$PHASE .cache/jax
log "done"
