#!/usr/bin/env bash
# Issue 19's GPU measurements in one call, each step time-boxed within BUDGET_S seconds:
#   1. the original PyTorch loop (bench_ndf_robot.py from the shared anchor), fp32 then TF32;
#   2. python -m experiments.bench_pose_opt: reference, fused and fused-bf16 energies side by
#      side, the 4096-pose energy, 10 / 1000 / 100 starts and the pruned rows, roofline
#      fractions, kernel profiles of the energy and 10-start rows (summaries in the JSON),
#      the PyTorch seconds of step 1 beside the matching rows;
#   3. python -m experiments.bench_scaling: the energy against poses and query points, PNG.
# Usage (repo root on the GPU machine; carry [".anchor"]; ".whl" is not needed, the benchmarks
# import only jax and numpy, but its wheels are installed when it is carried):
#   bash scripts/gpu_bench.sh BUDGET_S
# The anchor (the PyTorch harness, 132 kB) does not travel by itself: before the call, here,
#   mkdir -p .anchor && cp -r ../shared/anchor/. .anchor/        (.anchor/ is git-ignored)
# (or set ANCHOR_DIR); without it step 1 is skipped and said so. BUDGET_S <= 570 fits one
# 600-s call with the copy back. Files back under $OUT (6 of
# the 8 allowed): reference_pytorch.jsonl, bench_pose_opt.json, bench_pose_opt.md,
# bench_scaling.json, bench_scaling.png, log.txt. GPU_BENCH_QUICK=1 runs the tiny CPU configs
# instead (a test of this script, not a measurement).
set -uo pipefail
t0=$(date +%s)
budget=${1:?usage: bash scripts/gpu_bench.sh BUDGET_S}
: "${OUT:?OUT must name the output folder}"
source scripts/gpu_setup.sh || exit 1  # packages are optional here
log="$OUT/log.txt"
left() { echo $(( budget - ($(date +%s) - t0) )); }
quick=()
if [ "${GPU_BENCH_QUICK:-0}" = 1 ]; then quick=(--quick); fi
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>&1 | tee -a "$log"

# 1. The PyTorch reference loop: a quarter of the budget, fp32 first (10, 1000, 100 starts:
#    the 1000-start call runs out of memory quickly on an 80 GB card), then TF32.
anchor=$(gpu_anchor)
ref="$OUT/reference_pytorch.jsonl"
: > "$ref"
if [ -z "$anchor" ]; then
  echo "no anchor (bench_ndf_robot.py) found: the PyTorch reference loop is not run" | tee -a "$log"
elif ! python -c "import torch" 2>/dev/null; then
  echo "no PyTorch here: the reference loop is not run" | tee -a "$log"
else
  iters=500; n32=(10 1000 100); n_tf32=(10 100)
  if [ ${#quick[@]} -gt 0 ]; then iters=3; n32=(2); n_tf32=(2); fi
  t_ref=$(( budget / 4 ))
  echo "PyTorch loop from $anchor, at most ${t_ref} s" | tee -a "$log"
  timeout $(( t_ref * 3 / 5 )) python "$anchor/bench_ndf_robot.py" --n-inits "${n32[@]}" \
    --iters $iters --rescale-latent >> "$ref" 2>> "$log"
  echo "fp32 rc $?, $(( $(date +%s) - t0 )) s so far" | tee -a "$log"
  t_tf32=$(( t_ref - ($(date +%s) - t0) ))
  if [ "$t_tf32" -gt 20 ]; then
    timeout "$t_tf32" python "$anchor/bench_ndf_robot.py" --n-inits "${n_tf32[@]}" \
      --iters $iters --rescale-latent --tf32 >> "$ref" 2>> "$log"
    echo "tf32 rc $?, $(( $(date +%s) - t0 )) s so far" | tee -a "$log"
  fi
fi
cat "$ref"

# 2. The JAX benchmark: up to 60 % of what is left (it stops starting rows 30 s before).
t_bench=$(( $(left) * 3 / 5 ))
echo "bench_pose_opt for at most ${t_bench} s" | tee -a "$log"
timeout "$t_bench" python -m experiments.bench_pose_opt "${quick[@]}" --precision default \
  --repeats 2 --time-budget-s $(( t_bench - 30 )) --reference-json "$ref" \
  --profile-dir /tmp/jax_profile \
  --json "$OUT/bench_pose_opt.json" --md "$OUT/bench_pose_opt.md" >> "$log" 2>&1
echo "bench_pose_opt rc $?, $(( $(date +%s) - t0 )) s so far" | tee -a "$log"
cat "$OUT/bench_pose_opt.md" 2>/dev/null

# 3. The scaling curve: the rest, less 20 s for the PNG and the copy back.
t_scale=$(( $(left) - 20 ))
if [ "$t_scale" -gt 30 ]; then
  echo "bench_scaling for at most ${t_scale} s" | tee -a "$log"
  timeout "$t_scale" python -m experiments.bench_scaling "${quick[@]}" --repeats 2 \
    --time-budget-s $(( t_scale - 25 )) --json "$OUT/bench_scaling.json" \
    --png "$OUT/bench_scaling.png" >> "$log" 2>&1
  rc=$?
  echo "bench_scaling rc $rc, $(( $(date +%s) - t0 )) s so far" | tee -a "$log"
  if [ ! -f "$OUT/bench_scaling.png" ] && [ -f "$OUT/bench_scaling.json" ]; then
    timeout 15 python -m experiments.bench_scaling --plot-only "$OUT/bench_scaling.json" \
      --png "$OUT/bench_scaling.png" >> "$log" 2>&1
  fi
else
  echo "no time left for bench_scaling" | tee -a "$log"
fi
grep -v "^ *$" "$log" | tail -n 40
rm -f "$OUT"/*.tmp "$OUT"/*.tmp.png
echo "done, $(( $(date +%s) - t0 )) s in all"
