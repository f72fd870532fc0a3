#!/usr/bin/env bash
# Several GPU jobs at once on one GPU machine (repo root there), for jobs that leave the card
# idle much of the time (small training steps): each runs in the background with its own
# $OUT/jobN/ and a share of the GPU memory, and what they leave is packed into at most 8 pieces
# (what a device call returns: 8 files of 16 MiB).
# Usage: bash scripts/gpu_side_by_side.sh "COMMAND" ["COMMAND" ...]
#   e.g. bash scripts/gpu_side_by_side.sh "EQ_MODES=upright bash scripts/gpu_equivariance.sh 540" \
#          "bash scripts/gpu_train.sh 530 --steps 140000 --lr-schedule cosine --decay-start 69658"
# Each COMMAND sees OUT=$OUT/jobN (N from 1, in the order given) and
# XLA_PYTHON_CLIENT_MEM_FRACTION=SIDE_MEM (default 0.9 / number of jobs), and its output goes to
# $OUT/jobN/side.log (the last lines are printed). Back here, put the pieces together with
#   cat FILES_AT/bundle.tar.part_* | tar -x -C DEST      (DEST/job1/, DEST/job2/, ...)
# Each job's time box is its own flags' (give each one the call's budget less a margin: packing
# ~60 MB takes a few seconds).
set -uo pipefail
[ "$#" -gt 0 ] || { echo "usage: bash scripts/gpu_side_by_side.sh \"COMMAND\" [\"COMMAND\" ...]" >&2; exit 2; }
t0=$(date +%s)
# The call's set-up (unpacking what was carried) once, here, before the jobs start: each job's
# own sourcing of gpu_setup.sh then finds it done instead of unpacking into the same paths.
source "$(dirname "$0")/gpu_setup.sh" || exit 1
frac=${SIDE_MEM:-$(awk -v n="$#" 'BEGIN { printf "%.3g", 0.9 / n }')}
top=$OUT
pids=()
n=0
for cmd in "$@"; do
  n=$((n + 1))
  mkdir -p "$top/job$n"
  echo "job$n (memory fraction $frac): $cmd"
  OUT="$top/job$n" XLA_PYTHON_CLIENT_MEM_FRACTION=$frac bash -c "$cmd" > "$top/job$n/side.log" 2>&1 &
  pids+=($!)
done
for i in "${!pids[@]}"; do
  wait "${pids[$i]}"
  echo "job$((i + 1)): rc $?, $(( $(date +%s) - t0 )) s"
  tail -n 25 "$top/job$((i + 1))/side.log"
done
# One tar of every job folder, split into pieces under 16 MiB (16,000,000 bytes).
(cd "$top" && tar -cf - job* | split -b 16000000 -d -a 2 - bundle.tar.part_) \
  && rm -rf "$top"/job*
pieces=$(ls "$top"/bundle.tar.part_* | wc -l)
ls -l "$top"
if [ "$pieces" -gt 8 ]; then echo "WARNING: $pieces pieces, only 8 come back" >&2; fi
echo "side by side: $n jobs, $pieces pieces, $(( $(date +%s) - t0 )) s in all"
