#!/usr/bin/env bash
# The evaluation on the GPU machine (16 CPU cores beside the GPU), files back under $OUT.
# Usage (repo root there, carry [".whl", ".gl"]; WHL_DIR=DIR installs DIR/*.whl instead, e.g. a
# copy of .whl without the wheels an evaluation does not import, to stay under the 64 MiB carry):
#   bash scripts/gpu_eval.sh TIME_S "RUN1" ["RUN2" ...]
# each RUN is the flags of one `python -m experiments.evaluate` call, e.g.
#   bash scripts/gpu_eval.sh 580 "--task all --pose all --seeds 1" "--task mug --pose any --seeds 2"
#   PAR=2 bash scripts/gpu_eval.sh 580 RUN1 RUN2 RUN3 RUN4   (two runs at a time; see below)
# The runs share TIME_S; a run still going when the time is up is stopped, and the cells it
# finished are kept (each (cell, seed) writes its own JSON). Results go to $OUT/results.tar.gz
# (eval_*_s<seed>.json: at most 8 files come back, so they travel as one) and the log to
# $OUT/eval_log.txt. Locally: tar -xzf results.tar.gz, copy the JSONs into results/, then
# `python -m experiments.eval_report` pools them.
set -uo pipefail
t0=$(date +%s)
GPU_NEEDS_PACKAGES=1 source scripts/gpu_setup.sh || exit 1  # GL, packages, environment
total=$1; shift
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
python -c "import mujoco; m = mujoco.MjModel.from_xml_string('<mujoco/>'); \
r = mujoco.Renderer(m, 48, 64); print('EGL rendering works')" || echo "EGL failed: ray casting"
# PAR=N runs N evaluations at once, each with 1/N of the CPU cores for its workers and of the
# GPU memory. Measured on an H100 (session 14): no faster for the gpu preset, whose solves keep
# the GPU at 100 % (two 3-cell runs side by side 330 s, one alone 133-140 s); it can pay for the
# cpu presets or CPU-bound cells.
par=${PAR:-1}
workers=$(( ($(nproc) - 1) / par )); [ "$workers" -ge 1 ] || workers=1
if [ "$par" -gt 1 ]; then
  export XLA_PYTHON_CLIENT_MEM_FRACTION=$(python3 -c "print(round(0.9 / $par, 2))")
fi
mkdir -p "$OUT/results" "$OUT/logs"
i=0
for run in "$@"; do
  while [ "$(jobs -rp | wc -l)" -ge "$par" ]; do wait -n; done
  left=$(( total - ($(date +%s) - t0) - 15 ))
  if [ "$left" -lt 30 ]; then echo "no time left for: $run"; continue; fi
  i=$(( i + 1 ))
  echo "evaluate $run with $workers workers for at most $left s (log $i)"
  # shellcheck disable=SC2086
  ( timeout "$left" python -m experiments.evaluate $run --workers "$workers" \
      --out-dir "$OUT/results" > "$OUT/logs/run_$i.txt" 2>&1
    echo "rc $? of run $i ($run), $(( $(date +%s) - t0 )) s so far"
    tar -czf "$OUT/results.tar.gz.$i" -C "$OUT" results && mv -f "$OUT/results.tar.gz.$i" "$OUT/results.tar.gz"
  ) &
done
wait
cat "$OUT"/logs/run_*.txt > "$OUT/eval_log.txt"; rm -rf "$OUT/logs"
tar -czf "$OUT/results.tar.gz" -C "$OUT" results
tr "\r" "\n" < "$OUT/eval_log.txt" | grep -v "it/s\]\|s/it\]" | grep -v '^ \|^{\|^}' | \
  grep "seed\|wrote\|Error\|error\|all \|s wall" | tail -n 60
rm -rf "$OUT/results"
echo "done, $(( $(date +%s) - t0 )) s in all"
