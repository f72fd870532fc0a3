#!/usr/bin/env bash
# One GPU call that does what this project needs a GPU for, each step time-boxed:
# the pose-optimisation and data benchmarks, then a training chunk for the rest of the call.
# Usage (repo root on the GPU machine): bash scripts/gpu_all.sh TOTAL_S [train flags]
set -uo pipefail
t0=$(date +%s)
GPU_NEEDS_PACKAGES=1 source scripts/gpu_setup.sh || exit 1
total=$1; shift
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 
mkdir -p "$OUT/run"
timeout 170 python -m experiments.bench_pose_opt --precision default \
  --json "$OUT/bench_pose_opt.json" > /tmp/bench_pose_opt.txt 2>&1
tail -n 25 /tmp/bench_pose_opt.txt
timeout 80 python -m experiments.bench_data --batch-sizes 16 64 --iters 10 \
  --json "$OUT/bench_data.json" > /tmp/bench_data.txt 2>&1
tail -n 8 /tmp/bench_data.txt
if [ -f carry_ckpt/ckpt/state.json ]; then cp -r carry_ckpt/. "$OUT/run/"; fi
left=$(( total - ($(date +%s) - t0) - 25 ))
echo "training for ${left} s"
python -m experiments.train_occnet --preset reference --out "$OUT/run" --resume \
  --time-budget-s "$left" --no-progress "$@" > /tmp/train_stdout.txt 2>&1
tail -n 5 /tmp/train_stdout.txt
tail -n 3 "$OUT/run/train_log.jsonl" | cut -c1-600
# At most 8 files come back: keep the JSONs, the run log and the checkpoint; one text log.
rm -f "$OUT/run/curves.png"
cat /tmp/bench_pose_opt.txt /tmp/bench_data.txt /tmp/train_stdout.txt 2>/dev/null | tail -c 2000000 > "$OUT/log.txt"
