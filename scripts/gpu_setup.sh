# Sourced at the top of every scripts/gpu_*.sh on the GPU machine (repo root there): what those
# calls share, in one place. Installs what was carried:
#  * .gl/*.deb: the EGL/GL loaders for MuJoCo's renderer (the device README's apt download);
#  * the Python packages the machine lacks (MuJoCo, mink, trimesh, manifold3d, ...) into .site:
#    from $SITE_TAR (default .site_eval.tar.xz) if it exists, an archive of those packages
#    already installed that `bash scripts/gpu_site.sh` makes here (9.6 MB against 18 MB of
#    wheels: what lets a call fit the 64 MiB it may send once the tree holds the DON weights),
#    else from the wheels in $WHL_DIR (default .whl);
# then exports PYTHONPATH, MUJOCO_GL and the JAX compilation cache.
# GPU_NEEDS_PACKAGES=1 before sourcing: return 1 when neither was carried (the evaluation
# needs MuJoCo); otherwise a call without them goes on with what the machine has.

# The PyTorch harness of the shared anchor (bench_ndf_robot.py): its folder, or nothing.
gpu_anchor() {
  local d
  for d in "${ANCHOR_DIR:-}" .anchor shared/anchor ../shared/anchor; do
    if [ -n "$d" ] && [ -f "$d/bench_ndf_robot.py" ]; then echo "$d"; return; fi
  done
}

# What was carried is unpacked once per machine: a later sourcing (another script of the same
# call, or a side-by-side job, scripts/gpu_side_by_side.sh) finds the stamp of the same files
# (names, sizes, modification times) and skips it.
_gl_stamp=/tmp/ndfjax_gl.stamp
if ls .gl/*.deb >/dev/null 2>&1; then
  _gl_sig=$(stat -c '%n %s %Y' .gl/*.deb)
  if [ "$(cat "$_gl_stamp" 2>/dev/null)" != "$_gl_sig" ]; then
    for f in .gl/*.deb; do dpkg -x "$f" /; done; ldconfig
    echo "$_gl_sig" > "$_gl_stamp"
  fi
fi
_site_tar=${SITE_TAR:-.site_eval.tar.xz}
if [ -f "$_site_tar" ]; then
  _site_sig=$(stat -c '%n %s %Y' "$_site_tar")
  if [ "$(cat .site/.unpacked_from 2>/dev/null)" != "$_site_sig" ]; then
    rm -f .site/.unpacked_from
    mkdir -p .site && tar -xJf "$_site_tar" -C .site || return 1
    echo "$_site_sig" > .site/.unpacked_from
  fi
  echo "packages from $_site_tar"
elif ls "${WHL_DIR:-.whl}"/*.whl >/dev/null 2>&1; then
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
    --target .site "${WHL_DIR:-.whl}"/*.whl || return 1
  echo "packages from ${WHL_DIR:-.whl}/"
elif [ "${GPU_NEEDS_PACKAGES:-0}" = 1 ]; then
  echo "no packages carried: carry $_site_tar (bash scripts/gpu_site.sh) or ${WHL_DIR:-.whl}/" >&2
  return 1
fi
export PYTHONPATH=$PWD/.site:$PWD PYTHONUNBUFFERED=1 MUJOCO_GL=egl
export JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache  # one compilation serves every run of a call
