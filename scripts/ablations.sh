#!/usr/bin/env bash
# The paper's ablations at one step count: six runs from scratch (the full loss as the reference,
# without L_inter, without L_recon, without both, without L_inter + simple L_recon, without
# PE^p), two at a time, then their rows (no guidance) on both test splits.
#   [CLIPS=24] bash scripts/ablations.sh DATA OUT STEPS [EVAL_JSON]
# Resumable: run it again (with the same or a larger STEPS) and every run goes on from its last
# checkpoint (the learning rate is constant, so a larger STEPS simply trains on). CLIPS (default 8)
# is the number of test clips per split. The tables in docs/EVALUATION.md ("Ablations") used
# STEPS=1000 CLIPS=24, on 2 CPU cores.
set -euo pipefail
DATA=${1:?dataset folder}; OUT=${2:?runs folder}; STEPS=${3:?steps}; JSON=${4:-$OUT/ablations.json}
cd "$(dirname "$0")/.."
source scripts/_env.sh dev >/dev/null
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1} MKL_NUM_THREADS=${MKL_NUM_THREADS:-1}
mkdir -p "$OUT"
C=(--data "$DATA" --config small --steps "$STEPS" --batch 32 --seed 0 --workers 1 --ckpt-every 250
   --val-every 500 --stride 5)
run() { local name=$1; shift; .venv/bin/python -m diffgrasp_core train "${C[@]}" --out "$OUT/$name" "$@" \
          >> "$OUT/$name.log" 2>&1; echo "$(date) $name rc=$?" >> "$OUT/chain.log"; }
( run full; run none --w-inter 0 --w-recon 0; run simple --w-inter 0 --simple-recon ) &
( run nope --no-part-pe; run nointer --w-inter 0; run norecon --w-recon 0 ) &
wait
A=()
for spec in "full=full loss" "nointer=without L_inter" "norecon=without L_recon" "none=without both" \
            "simple=without L_inter, simple L_recon" "nope=without PE^p"; do
  A+=(--ablation "Ablation ($STEPS steps): ${spec#*=}=$OUT/${spec%%=*}")
done
pids=()
for split in test_objects test_subjects; do  # one process per split (2 cores)
  rm -f "$OUT/eval_$split.json"  # never merge an earlier run's rows
  .venv/bin/python benchmarks/evaluation_report.py --data "$DATA" --clips "${CLIPS:-8}" --splits "$split" \
    --skip "DiffGrasp," --skip retrieval --skip Teacher "${A[@]}" --json "$OUT/eval_$split.json" \
    --md "$OUT/eval_$split.md" > "$OUT/eval_$split.log" 2>&1 &
  pids+=($!)
done
for p in "${pids[@]}"; do wait "$p"; done  # a failed split stops the script (set -e)
.venv/bin/python benchmarks/evaluation_report.py --data "$DATA" --tables-only --merge "$OUT/eval_test_objects.json" \
  --merge "$OUT/eval_test_subjects.json" --json "$JSON" --md "${JSON%.json}.md"
