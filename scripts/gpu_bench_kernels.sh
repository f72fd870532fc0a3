#!/usr/bin/env bash
# Issue 19's kernel rows in one call, each part in its own process and time box, so that a
# kernel that compiles for minutes (session 12: the Pallas pose gradient) or fails to lower
# cannot take the other rows with it:
#   1. the original PyTorch loop, 10 starts fp32 (the reference beside the JAX rows);
#   2. fused and fused-bf16: energy, 10 and 1000 full starts; 3. their pruned rows;
#   4. pallas-bf16 (ndfjax/pallas_energy.py): energy and 10 starts at the defaults (tile 64,
#      one pipeline stage, 32-KB weight slices), then a sweep of one change at a time: two
#      stages, 16-KB slices, tile 32, tile 128 (session 19, H200: the loop form compiled in
#      seconds but asked for 2.3-3.7 x the shared memory with Triton's default pipelining);
#   5. pallas in float32 last: in session 18 (H100) its unrolled energy compiled for over
#      136 s ("Very slow compile") and took the box that bf16 shared with it.
# Usage (repo root on the GPU machine; carry [".anchor"], made here with
#   mkdir -p .anchor && cp -r ../shared/anchor/. .anchor/ ):
#   bash scripts/gpu_bench_kernels.sh BUDGET_S
# Each part gets a fixed share of BUDGET_S (<= 560 for one 600-s call). Files under $OUT:
# reference_pytorch.jsonl, fused.json, pruned.json, pallas.json, sweep.json (the sweep's
# runs, merged), pallas_f32.json, fused.md, log.txt. GPU_BENCH_QUICK=1 runs the tiny CPU configs
# (a test of this script, not a measurement); GPU_BENCH_SKIP_FUSED=1 leaves out parts 2-3.
set -uo pipefail
t0=$(date +%s)
budget=${1:?usage: bash scripts/gpu_bench_kernels.sh BUDGET_S}
: "${OUT:?OUT must name the output folder}"
source scripts/gpu_setup.sh || exit 1  # packages are optional: the benchmarks need jax, numpy
log="$OUT/log.txt"
quick=(); iters=500
if [ "${GPU_BENCH_QUICK:-0}" = 1 ]; then quick=(--quick); iters=3; fi
share() { echo $(( budget * $1 / 100 )); }
since() { echo "$(( $(date +%s) - t0 )) s so far" | tee -a "$log"; }
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>&1 | tee -a "$log"
bench() {  # bench SHARE_PERCENT NAME ARGS...: one bench_pose_opt process in its box
  local box; box=$(share "$1"); local name=$2; shift 2
  echo "== $name: at most $box s: $*" | tee -a "$log"
  timeout "$box" python -m experiments.bench_pose_opt "${quick[@]}" --precision default \
    --repeats 2 --time-budget-s $(( box * 3 / 4 )) --reference-json "$ref" \
    --json "$OUT/$name.json" "$@" >> "$log" 2>&1
  echo "$name rc $?" | tee -a "$log"; since
}

anchor=$(gpu_anchor)
ref="$OUT/reference_pytorch.jsonl"
: > "$ref"
if [ -n "$anchor" ] && python -c "import torch" 2>/dev/null; then
  n=10; if [ ${#quick[@]} -gt 0 ]; then n=2; fi
  timeout "$(share 10)" python "$anchor/bench_ndf_robot.py" --n-inits $n --iters $iters \
    --rescale-latent >> "$ref" 2>> "$log"
  echo "PyTorch loop rc $?" | tee -a "$log"; since
else
  echo "no anchor or no PyTorch: the reference loop is not run" | tee -a "$log"
fi
cat "$ref"

if [ "${GPU_BENCH_SKIP_FUSED:-0}" = 1 ]; then  # measured in sessions 8, 18 and 19
  echo "fused and pruned rows skipped (GPU_BENCH_SKIP_FUSED=1)" | tee -a "$log"
else
  bench 20 fused --variants fused,fused-bf16 --starts 10,1000 --no-pruned --md "$OUT/fused.md"
  bench 10 pruned --variants fused,fused-bf16 --starts 10 --no-cost-analysis
fi
bench 22 pallas --variants pallas-bf16 --starts 10 --no-pruned
sweep=("stages_2:--pallas-stages 2" "slice_16k:--pallas-slice-bytes 16384"
       "tile_32:--pallas-tile 32" "tile_128:--pallas-tile 128")
for s in "${sweep[@]}"; do
  # shellcheck disable=SC2086  # the flags split into words on purpose
  bench 6 "${s%%:*}" --variants pallas-bf16 ${s#*:} --starts 10 --no-pruned --no-cost-analysis
done
bench 12 pallas_f32 --variants pallas --starts 10 --no-pruned
python - "$OUT" "${sweep[@]%%:*}" <<'EOF' >> "$log" 2>&1
import json, pathlib, sys
out, rows = pathlib.Path(sys.argv[1]), {}
for name in sys.argv[2:]:  # one file per sweep run merged into one: at most 8 files come back
    p = out / f"{name}.json"
    rows[name] = json.loads(p.read_text()) if p.exists() else None
    p.unlink(missing_ok=True)
(out / "sweep.json").write_text(json.dumps(rows, indent=1))
EOF
cat "$OUT/fused.md" 2>/dev/null
grep -v "^ *$" "$log" | tail -n 30
rm -f "$OUT"/*.tmp
echo "done, $(( $(date +%s) - t0 )) s in all"
