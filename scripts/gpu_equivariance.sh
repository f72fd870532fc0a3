#!/usr/bin/env bash
# Issue 17 item 5 on the GPU machine (repo root there): train the two PointNet controls with the
# VN model's budget, then measure them against the VN model (docs/EVIDENCE.md, section 5).
# Usage: bash scripts/gpu_equivariance.sh BUDGET_S            (BUDGET_S <= ~580: one command)
#
# Each call, everything time-boxed within BUDGET_S:
#  1. trains the first unfinished control, then the next: pointnet_upright (--pose-mode upright)
#     and pointnet_mixed (--pose-mode mixed, the VN model's own training poses), each to EQ_STEPS
#     (default 25005, the VN model's steps) with the VN model's settings, resuming from
#     carry_ckpt_pointnet_<mode>/ (a previous call's $OUT/pointnet_<mode>/ copied back as is);
#  2. once both are finished: experiments.equivariance (shipped VN + both controls, seed 1),
#     then, if .whl was carried (MuJoCo), experiments.evaluate --task mug --pose upright|arbitrary
#     --trials 100 --seeds 1 per control, then the mug's point-transfer statistics per control.
# Files back (at most 8, 16 MiB each): per control $OUT/pointnet_<mode>/ckpt/params-*.npz
# (6.7 MB), ckpt/opt_state-*.npz (13.4 MB; drop it from the carry once the control is finished:
# the working tree travels within 64 MiB) and pointnet_<mode>/small.tar.gz (state.json, the log,
# curves; unpacked here on the next call); $OUT/results.tar.gz (results/: equivariance.*,
# eval_mug_*_pointnet-*_s1.json, point_transfer_stats_pointnet-*.*; logs/).
# Environment: EQ_STEPS (steps per control), EQ_MODES (default "upright mixed"; "arbitrary" is
# also accepted: a control trained on arbitrary poses only). For a CPU smoke run of this script:
# EQ_PRESET=tiny (default reference), EQ_MEASURE_FLAGS=--quick (extra experiments.equivariance
# flags), EQ_TRIALS (default 100; 0 skips experiments.evaluate), EQ_PT_PAIRS (default 100; 0
# skips the point transfer). EQ_MEASURES (default "equivariance evaluate transfer") picks the
# measurements of step 2, e.g. "evaluate" alone to finish in a later call what did not fit.
set -uo pipefail
t0=$(date +%s)
budget=$1
steps=${EQ_STEPS:-25005}
modes=${EQ_MODES:-"upright mixed"}
preset=${EQ_PRESET:-reference}
trials=${EQ_TRIALS:-100}
pt_pairs=${EQ_PT_PAIRS:-100}
measures=${EQ_MEASURES:-"equivariance evaluate transfer"}
wants() { case " $measures " in *" $1 "*) return 0 ;; *) return 1 ;; esac; }
left() { echo $(( budget - ($(date +%s) - t0) )); }
source scripts/gpu_setup.sh || exit 1  # MuJoCo (packages, GL) only for experiments.evaluate
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
mkdir -p "$OUT/results" "$OUT/logs"
# The VN model's training settings (README, "Shipped weights"); only encoder and poses differ.
train_flags="--preset $preset --batch-size 32 --lr 3e-4 --warmup-steps 300 --grad-clip-norm 1.0
  --ckpt-every 1000 --eval-every 4000 --log-every 100 --steps $steps --encoder pointnet"
step_of() {
  python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['step'])" "$1" 2>/dev/null \
    || echo 0
}

for mode in $modes; do
  run="$OUT/pointnet_$mode"
  mkdir -p "$run"
  if [ -d "carry_ckpt_pointnet_$mode" ]; then cp -r "carry_ckpt_pointnet_$mode/." "$run/"; fi
  if [ -f "$run/small.tar.gz" ]; then tar -xzf "$run/small.tar.gz" -C "$run" && rm "$run/small.tar.gz"; fi
  done_steps=$(step_of "$run/ckpt/state.json")
  if [ "$done_steps" -ge "$steps" ]; then echo "pointnet_$mode: finished ($done_steps steps)"; continue; fi
  l=$(( $(left) - 25 ))
  if [ "$l" -lt 120 ]; then echo "pointnet_$mode: at step $done_steps, no time left this call"; continue; fi
  echo "pointnet_$mode: training from step $done_steps for at most $l s"
  # shellcheck disable=SC2086
  python -m experiments.train_occnet $train_flags --pose-mode "$mode" --out "$run" --resume \
    --time-budget-s "$l" --no-progress > "$OUT/logs/train_$mode.txt" 2>&1
  echo "rc $?, step $(step_of "$run/ckpt/state.json"), $(( $(date +%s) - t0 )) s so far"
  tail -n 2 "$run/train_log.jsonl" | cut -c1-400
done

finished=1
weights=""
for mode in $modes; do
  if [ "$(step_of "$OUT/pointnet_$mode/ckpt/state.json")" -lt "$steps" ]; then finished=0; fi
  weights="$weights pointnet-$mode=/tmp/weights_pointnet_$mode"
done
if [ "$finished" = 1 ]; then
  for mode in $modes; do
    python -m experiments.train_occnet --out "$OUT/pointnet_$mode" \
      --export-weights "/tmp/weights_pointnet_$mode" >> "$OUT/logs/export.txt" 2>&1 || finished=0
  done
fi
if [ "$finished" = 1 ] && [ "$(left)" -gt 60 ] && wants equivariance; then
  echo "equivariance for at most $(( $(left) - 20 )) s"
  # shellcheck disable=SC2086
  timeout $(( $(left) - 20 )) python -m experiments.equivariance --weights $weights --seed 1 \
    --out-dir "$OUT/results" ${EQ_MEASURE_FLAGS:-} > "$OUT/logs/equivariance.txt" 2>&1
  echo "rc $?, $(( $(date +%s) - t0 )) s so far"
  grep "^|" "$OUT/logs/equivariance.txt" | head -n 30
fi
if [ "$finished" = 1 ] && wants evaluate; then
  if [ "$trials" = 0 ]; then
    echo "EQ_TRIALS=0: experiments.evaluate skipped"
  elif python -c "import mujoco" 2>/dev/null; then
    workers=$(( $(nproc) - 1 ))
    for mode in $modes; do
      for pose in upright arbitrary; do
        l=$(( $(left) - 20 ))
        if [ "$l" -lt 60 ]; then echo "no time left for evaluate $mode $pose"; continue; fi
        timeout "$l" python -m experiments.evaluate --weights "/tmp/weights_pointnet_$mode" \
          --task mug --pose "$pose" --trials "$trials" --seeds 1 --tag "pointnet-$mode" \
          --workers "$workers" --out-dir "$OUT/results" >> "$OUT/logs/evaluate.txt" 2>&1
        echo "evaluate $mode $pose: rc $?, $(( $(date +%s) - t0 )) s so far"
      done
    done
    grep "seed 1: grasp" "$OUT/logs/evaluate.txt"
  else
    echo "no MuJoCo (carry .whl and .gl): experiments.evaluate skipped"
  fi
fi
if [ "$finished" = 1 ] && wants transfer; then
  for mode in $modes; do
    l=$(( $(left) - 20 ))
    if [ "$pt_pairs" = 0 ] || [ "$l" -lt 60 ]; then echo "point transfer $mode skipped"; continue; fi
    timeout "$l" python -m experiments.point_transfer_stats --seed 1 --categories mug --n-pairs "$pt_pairs" \
      --weights "/tmp/weights_pointnet_$mode" --tag "_pointnet-$mode" \
      --out-dir "$OUT/results" >> "$OUT/logs/point_transfer.txt" 2>&1
    echo "point transfer $mode: rc $?, $(( $(date +%s) - t0 )) s so far"
  done
fi

# At most 8 files come back: per control the two array files plus one small tarball, and one
# tarball of the results and logs.
for mode in $modes; do
  run="$OUT/pointnet_$mode"
  [ -f "$run/ckpt/state.json" ] || { rm -rf "$run"; continue; }
  small=$(cd "$run" && ls ckpt/state.json train_log.jsonl curves.png 2>/dev/null)
  # shellcheck disable=SC2086
  (cd "$run" && tar -czf small.tar.gz $small && rm -f $small)
  find "$run" -type f ! -name 'small.tar.gz' ! -name 'params-*.npz' ! -name 'opt_state-*.npz' -delete
done
tar -czf "$OUT/results.tar.gz" -C "$OUT" results logs && rm -rf "$OUT/results" "$OUT/logs"
find "$OUT" -type f | sort
echo "done, $(( $(date +%s) - t0 )) s in all"
