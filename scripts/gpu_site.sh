#!/usr/bin/env bash
# Here, before a GPU call: the Python packages the GPU machine lacks, installed for its Python
# (3.12, manylinux x86_64) and packed as one xz archive that scripts/gpu_setup.sh unpacks there.
# Usage: bash scripts/gpu_site.sh [WHEEL_DIR [OUT]]   (defaults .whl_eval, .site_eval.tar.xz)
# WHEEL_DIR: the wheels (bash ../shared/tools/gpu-wheels.sh fills .whl; .whl_eval is .whl less
# zstandard, lz4, glfw and mujoco_mjx, what an evaluation does not import). Type stubs (*.pyi),
# MuJoCo's bundled docs and byte code are left out: nothing imports them. Measured in session
# 15: 18.0 MB of wheels -> a 9.6 MB archive (pip's zip deflate against xz). Carry the archive:
# carry [".site_eval.tar.xz", ".gl"] (both git-ignored), no wheel folder.
set -euo pipefail
wheels=${1:-.whl_eval}
out=${2:-.site_eval.tar.xz}
ls "$wheels"/*.whl >/dev/null || { echo "no wheels in $wheels/" >&2; exit 1; }
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target "$tmp/site" \
  --python-version 3.12 --implementation cp --only-binary=:all: \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 \
  --platform manylinux_2_24_x86_64 --platform manylinux_2_17_x86_64 \
  --platform manylinux2014_x86_64 --platform manylinux1_x86_64 "$wheels"/*.whl
find "$tmp/site" \( -name '*.pyi' -o -name '__pycache__' \) -prune -exec rm -rf {} +
rm -rf "$tmp/site/mujoco/doc"
tar -cJf "$out.tmp" -C "$tmp/site" . && mv "$out.tmp" "$out"
echo "wrote $out ($(du -b "$out" | cut -f1) bytes) from $(ls "$wheels"/*.whl | wc -l) wheels"
