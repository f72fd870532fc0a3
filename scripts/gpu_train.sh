#!/usr/bin/env bash
# One chunk of the reference training run on the GPU machine (run from the repo root there).
# Usage: bash scripts/gpu_train.sh BUDGET_S [more experiments.train_occnet flags]
# Resumes from carry_ckpt/ (a copy of the previous chunk's $OUT/run, carried with the call) and
# leaves the run folder (ckpt/, train_log.jsonl, curves.png) under $OUT/run.
set -uo pipefail
source scripts/gpu_setup.sh || exit 1  # training imports only jax and numpy: optional
budget=$1; shift
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
mkdir -p "$OUT/run"
if [ -f carry_ckpt/ckpt/state.json ]; then cp -r carry_ckpt/. "$OUT/run/"; fi
python -m experiments.train_occnet --preset reference --out "$OUT/run" --resume \
  --time-budget-s "$budget" --no-progress "$@" 2>&1 | tail -c 20000 > "$OUT/stdout.txt"
tail -n 30 "$OUT/stdout.txt"
tail -n 3 "$OUT/run/train_log.jsonl"
