#!/usr/bin/env bash
# The Dense Object Nets baseline on the GPU machine (docs/DON.md): train one network per
# category, each time-boxed, then evaluate it on the NDF evaluation's trials. Files under $OUT.
# Usage (repo root there, carry [".whl", ".gl"] and, to resume, "carry_don"):
#   bash scripts/gpu_don.sh TOTAL_S TRAIN_S "TRAIN FLAGS" ["EVAL RUN1" ...]
# e.g.
#   bash scripts/gpu_don.sh 585 150 "--downscale 2 --steps 20000" \
#     "--task all --pose all --trials 100 --seeds 1"
# TRAIN_S 0 skips training and evaluates the networks in carry_don/ (mug/, bowl/, bottle/,
# each exported weights or a run folder of experiments.train_don).
# Each EVAL RUN is the flags of one `experiments.evaluate --method don` call; the runs share what
# is left of TOTAL_S, on the exported float16 weights (what ndfjax/weights/don/ ships). Back under
# $OUT: don_weights_<cat>.tar (weights/<cat>/: state.json + float16 params, 5.8 MB at the
# default size), don_runs.tar.gz (train_log.jsonl, summary.json per category), results.tar.gz (eval
# JSONs), log.txt. The training state (float32 params + Adam, 35 MB a category, over the 16 MB a
# file may have) does not come back, so training does not resume across calls.
# DON_CATS (default "mug bowl bottle"): the categories this call trains (and ships), e.g.
# DON_CATS=mug with "--task mug ..." runs: one category a call, so no weights need carrying
# (the tracked tree + .whl_eval leave no room for them under the 64 MiB a call may send).
set -uo pipefail
t0=$(date +%s)
GPU_NEEDS_PACKAGES=1 source scripts/gpu_setup.sh || exit 1  # GL, packages, environment
total=$1; train_s=$2; train_flags=$3; shift 3
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
workers=$(nproc)
runs=/tmp/don_runs; ship=/tmp/don_ship/weights; mkdir -p "$runs" "$ship" "$OUT/results"
log="$OUT/log.txt"
cats=${DON_CATS:-"mug bowl bottle"}
for cat in $cats; do
  if [ -d "carry_don/$cat" ]; then cp -r "carry_don/$cat" "$ship/$cat"; fi
  if [ "$train_s" -gt 0 ]; then
    echo "train $cat for $train_s s: $train_flags" | tee -a "$log"
    # shellcheck disable=SC2086
    timeout $(( train_s + 60 )) python -m experiments.train_don --category "$cat" \
      --out "$runs/$cat" --workers "$workers" --time-budget-s "$train_s" \
      --export-weights "$ship/$cat" --no-progress $train_flags >> "$log" 2>&1
    echo "rc $?, $(( $(date +%s) - t0 )) s so far" | tee -a "$log"
    tail -n 1 "$runs/$cat/train_log.jsonl" | cut -c1-400
  fi
done
for run in "$@"; do
  left=$(( total - ($(date +%s) - t0) - 20 ))
  if [ "$left" -lt 30 ]; then echo "no time left for: $run" | tee -a "$log"; continue; fi
  echo "evaluate --method don $run for at most $left s" | tee -a "$log"
  # shellcheck disable=SC2086
  timeout "$left" python -m experiments.evaluate --method don --don-weights "$ship" $run \
    --workers $(( workers - 1 )) --out-dir "$OUT/results" >> "$log" 2>&1
  echo "rc $?, $(( $(date +%s) - t0 )) s so far" | tee -a "$log"
done
tar -czf "$OUT/results.tar.gz" -C "$OUT" results && rm -rf "$OUT/results"
for cat in $cats; do  # one file each: a file back is at most 16 MB
  [ -d "$ship/$cat" ] && tar -cf "$OUT/don_weights_$cat.tar" -C /tmp/don_ship "weights/$cat"
done
tar -czf "$OUT/don_runs.tar.gz" -C "$runs" --exclude='*.npz' .
tr "\r" "\n" < "$log" | grep -v "it/s\]\|s/it\]" | grep "train \|rc \|step\|seed\|wrote\|Error\|error\|overall\|s wall" | tail -n 60
echo "done, $(( $(date +%s) - t0 )) s in all"
