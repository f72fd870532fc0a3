"""Training data from a user's own mesh folders: preprocessing, its cache, and a training source.

`build_source(root, MeshPrepConfig(category=...))` turns a folder of meshes into a
`train.DataSource` for `train.train` (`python -m experiments.train_occnet --meshes DIR`). The
folder may be ShapeNet-style (`DIR/<id>/models/model_normalized.obj`) or flat; every file with a
suffix of `mesh_io.MESH_SUFFIXES` below it counts (hidden folders such as the cache are skipped).
The category is any name: the network is category-agnostic, the name only labels the run.

Per mesh, once (`preprocess_mesh`):
  1. read and repair (`mesh_io.read_mesh`, `mesh_io.repair_mesh`: welds seams, drops degenerate
     triangles and internal walls, caps small holes). A mesh that stays open, non-manifold or
     degenerate is skipped with that reason.
  2. orient and size: the file's `up_axis` becomes +z; the size follows `mesh_io.metric_scale`
     (native size when the largest dimension, read as m, mm, cm or inches, lies in the category's
     range, else rescaled uniformly into it, at a quantile fixed by the file's SHA-256 so that a
     normalised dataset such as ShapeNet gets varied sizes); the object frame is the one of
     `mesh_io.load_mesh_instance` (origin at the centre of the bottom footprint, z = 0 lowest).
  3. a signed-distance grid (`mesh_io.voxel_grid` at `grid_pitch_m`, stored as float16) that the
     training pipeline ray-casts (`mesh_io.grid_sdf`, trilinear, through `data.partial_cloud`),
     so the partial clouds come from the same four cameras, poses and cloud settings as the
     procedural data. The zero set of the interpolated grid lies within about one pitch of the
     mesh (2 mm by default), and so do the cloud points.
  4. labelled query points: `n_uniform` uniform in the mesh's bounding box padded by
     `uniform_pad_m`, and `n_near` surface samples (area-uniform) moved by Gaussian offsets, half
     with std `near_std_small_m` and half with `near_std_large_m` (the procedural pipeline's
     mix and defaults). Labels are EXACT point-in-mesh tests (`exact_occupancy`: ray parity
     along +z and -z; points where the two disagree, which only a ray grazing an edge causes,
     go to `trimesh.Trimesh.contains`), not the voxel grid. Training draws each sample's queries
     from this bank (`SampleConfig.near_fraction` of them near the surface), posed with the object.
  5. a check that the grid and the exact labels agree on uniform points farther than two
     pitches from the surface (they do not for self-intersecting meshes, whose ray parity is
     meaningless); a mesh where more than 1 % disagree is skipped.

The cache: `<cache>/<settings fingerprint>/<sha256 of the mesh file>.npz` plus `manifest.json`
listing every mesh file (relative path, SHA-256, "ok" or "skipped" with the reason, sizing).
Every file is written to a temporary name and renamed, and the manifest is rewritten after each
mesh, so a rerun reuses what is done (an .npz whose file hash and settings match), an interrupted
run resumes where it stopped, and changed settings get their own folder. Meshes can be
preprocessed in several spawned processes (`prepare(..., workers=N)`); the cache is the same.
Meshes skipped before are skipped again without retrying (delete the manifest entry, or the
manifest, to retry).

The held-out meshes (`heldout_fraction`, chosen by SHA-256 order, so independent of file names)
are not trained on; the evaluation reports the IoU of the predicted occupancy (p > 0.5) on their
uniform query points (exact labels), for an upright and an arbitrary pose, like the procedural
`train_eval.make_eval_fn`.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ndfjax import checkpoint, data, mesh_io, sharding, train, train_eval

PREP_VERSION = 1  # bump when preprocessing changes what it writes: old caches are then ignored
MANIFEST = "manifest.json"
# Grids above this many voxels are refused (a mesh far larger than a tabletop object, or a pitch
# too fine): 4 M voxels is 8 MB of float16 per mesh.
MAX_GRID_VOXELS = 4_000_000
# Largest fraction of far-from-surface uniform points on which grid and exact labels may differ.
MAX_LABEL_DISAGREEMENT = 0.01


@dataclasses.dataclass(frozen=True)
class MeshPrepConfig:
    """How each mesh is preprocessed (its fingerprint names the cache folder).

    Attributes:
      category: any name; sizes come from `mesh_io.SIZE_RANGES_M[category]` unless
        `size_range_m` is given (required for categories other than mug, bowl, bottle).
      up_axis: which file axis points up ("z"; ShapeNet uses "y").
      size_range_m: (low, high) range of the largest bounding-box dimension, metres.
      grid_pitch_m: voxel size of the signed-distance grid that is ray-cast, metres.
      n_uniform, n_near: labelled query points per mesh, uniform in the box and near the surface.
      near_std_small_m, near_std_large_m: Gaussian offsets of the near points (half each).
      uniform_pad_m: padding of the bounding box for the uniform points, metres.
      max_fill_fraction: see `mesh_io.repair_mesh`.
    """

    category: str
    up_axis: str = "z"
    size_range_m: tuple[float, float] | None = None
    grid_pitch_m: float = 0.002
    n_uniform: int = 8192
    n_near: int = 8192
    near_std_small_m: float = 0.005
    near_std_large_m: float = 0.02
    uniform_pad_m: float = 0.02
    max_fill_fraction: float = mesh_io.MAX_FILL_FRACTION

    def __post_init__(self):
        if not self.category or not isinstance(self.category, str):
            raise ValueError(f"MeshPrepConfig.category must be a non-empty name, got "
                             f"{self.category!r}")
        if self.up_axis not in ("x", "y", "z", "-x", "-y", "-z"):
            raise ValueError(f"up_axis must be one of x, y, z, -x, -y, -z, got {self.up_axis!r}")
        if self.size_range_m is None and self.category not in mesh_io.SIZE_RANGES_M:
            raise ValueError(
                f"category {self.category!r} has no default size range (known: "
                f"{sorted(mesh_io.SIZE_RANGES_M)}); give one, e.g. --size-range-m 0.05,0.20 "
                "(metres, largest bounding-box dimension)")
        if self.size_range_m is not None:
            lo, hi = self.size_range_m
            if not 0 < lo <= hi:
                raise ValueError(f"size_range_m must be (low, high) with 0 < low <= high, got "
                                 f"{self.size_range_m}")
        if self.grid_pitch_m <= 0 or self.uniform_pad_m < 0:
            raise ValueError("grid_pitch_m must be positive and uniform_pad_m non-negative")
        if self.n_uniform < 1 or self.n_near < 2:
            raise ValueError("n_uniform must be >= 1 and n_near >= 2")

    def fingerprint(self) -> str:
        """12 hex digits of the SHA-256 of these settings and PREP_VERSION."""
        payload = json.dumps({"v": PREP_VERSION, **dataclasses.asdict(self)}, sort_keys=True)
        return hashlib.sha256(payload.encode()).hexdigest()[:12]


class MeshParams(NamedTuple):
    """One preprocessed mesh as arrays (a pytree; a bank stacks them along a leading axis).

    Attributes:
      sdf: (X, Y, Z) float16 signed distance at voxel centres, metres (padded to the bank's shape
        by repeating the border).
      origin: (3,) float32 centre of voxel (0, 0, 0), object frame.
      pitch: () float32 voxel size, metres.
      box_lo, box_hi: (3,) float32 bounding box of the mesh, object frame.
      query_uniform: (Nu, 3) float32 points uniform in the padded box; occ_uniform: (Nu,) bool.
      query_near: (Nn, 3) float32 near-surface points; occ_near: (Nn,) bool.
      category: () int32, index into the run's categories.
    """

    sdf: np.ndarray
    origin: np.ndarray
    pitch: np.ndarray
    box_lo: np.ndarray
    box_hi: np.ndarray
    query_uniform: np.ndarray
    occ_uniform: np.ndarray
    query_near: np.ndarray
    occ_near: np.ndarray
    category: np.ndarray


# ---------------------------------------------------------------------------------------------
# Shape functions over MeshParams (what the data pipeline calls)
# ---------------------------------------------------------------------------------------------


def mesh_sdf(params: MeshParams, p_obj: jax.Array) -> jax.Array:
    """Trilinear grid signed distance of one point (3,), metres (`mesh_io.grid_sdf`)."""
    grid = mesh_io.VoxelGrid(occ=None, sdf=params.sdf, origin=params.origin, pitch=params.pitch)
    return mesh_io.grid_sdf(grid, p_obj)


def mesh_occupancy(params: MeshParams, p_obj: jax.Array) -> jax.Array:
    """Grid occupancy of one point (sdf < 0; wrong within about a pitch of the surface). Training
    labels do not use it: they come from the exact bank (`mesh_sample_queries`)."""
    return mesh_sdf(params, p_obj) < 0.0


def mesh_bounding_box(params: MeshParams) -> tuple[jax.Array, jax.Array]:
    return params.box_lo, params.box_hi


def mesh_sample_queries(key: jax.Array, params: MeshParams, cfg: data.SampleConfig):
    """`cfg.n_query` labelled object-frame points drawn (with replacement) from the mesh's bank:
    a fraction `cfg.near_fraction` near the surface, the rest uniform in the box.

    Returns:
      (query_obj (Q, 3), occ (Q,) bool), exact labels.
    """
    n_near = int(round(cfg.n_query * cfg.near_fraction))
    n_unif = cfg.n_query - n_near
    key_u, key_n = jax.random.split(key)
    iu = jax.random.randint(key_u, (n_unif,), 0, params.query_uniform.shape[0])
    i_n = jax.random.randint(key_n, (n_near,), 0, params.query_near.shape[0])
    query = jnp.concatenate([params.query_uniform[iu], params.query_near[i_n]])
    occ = jnp.concatenate([params.occ_uniform[iu], params.occ_near[i_n]])
    return query, occ


SHAPE_FNS = data.ShapeFns(sdf=mesh_sdf, occupancy=mesh_occupancy, bounding_box=mesh_bounding_box,
                          sample_queries=mesh_sample_queries)


# ---------------------------------------------------------------------------------------------
# Preprocessing one mesh
# ---------------------------------------------------------------------------------------------


def _ray_parity(mesh, points: np.ndarray, direction) -> np.ndarray:
    """(P,) bool: odd number of surface crossings on the ray from each point along `direction`."""
    d = np.tile(np.asarray(direction, np.float64), (len(points), 1))
    locs, idx, _ = mesh.ray.intersects_location(points, d, multiple_hits=True)
    t = np.einsum("ij,ij->i", locs - points[idx], d[idx])
    keep = t > 0.0
    idx, t = idx[keep], t[keep]
    order = np.lexsort((t, idx))
    idx, t = idx[order], t[order]
    # A ray through an edge shared by two triangles reports the same crossing twice.
    dup = np.zeros(len(t), bool)
    dup[1:] = (idx[1:] == idx[:-1]) & (np.diff(t) <= 1e-9)
    return np.bincount(idx[~dup], minlength=len(points)) % 2 == 1


def exact_occupancy(mesh, points: np.ndarray) -> np.ndarray:
    """Point-in-mesh test of a watertight mesh: (P, 3) -> (P,) bool, exact but on measure-zero
    sets (points on the surface, rays through silhouette vertices).

    Ray parity along +z and along -z; where they disagree (a ray grazing an edge, counted wrongly
    by one of them) `trimesh.Trimesh.contains` decides.
    """
    points = np.asarray(points, np.float64)
    up = _ray_parity(mesh, points, (0.0, 0.0, 1.0))
    down = _ray_parity(mesh, points, (0.0, 0.0, -1.0))
    out = up.copy()
    differ = np.nonzero(up != down)[0]
    if len(differ):
        out[differ] = mesh.contains(points[differ])
    return out


def _scale_into_range(extent: np.ndarray, lo: float, hi: float, u: float) -> tuple[float, str]:
    """`mesh_io.metric_scale`'s rule for a range given by the user instead of a category."""
    largest = float(np.max(extent))
    if not (np.isfinite(largest) and largest > 0):
        raise ValueError(f"the mesh has no extent (largest dimension {largest})")
    for unit, to_m in mesh_io.FILE_UNITS:
        if lo <= largest * to_m <= hi:
            return to_m, f"native size, file in {unit} ({largest * to_m:.3f} m)"
    target = lo + u * (hi - lo)
    return target / largest, (f"rescaled: largest dimension {largest:.4g} (file units) -> "
                              f"{target:.3f} m (range {lo:.2f}-{hi:.2f} m)")


def _sha_unit(sha256: str, salt: int) -> float:
    """A number in [0, 1) fixed by a file's SHA-256 (and a salt for independent draws)."""
    return int(sha256[8 * salt:8 * salt + 8], 16) / 2.0**32


def _object_frame_mesh(m, cfg: MeshPrepConfig, sha256: str):
    """The repaired mesh rotated, sized and moved into the object frame; returns (mesh, sizing)."""
    import trimesh

    v = m.vertices @ mesh_io._up_rotation(cfg.up_axis).T
    ext = v.max(0) - v.min(0)
    u = _sha_unit(sha256, 0)
    if cfg.size_range_m is None:
        scale, sizing = mesh_io.metric_scale(ext, cfg.category, size_u=u)
    else:
        scale, sizing = _scale_into_range(ext, *cfg.size_range_m, u)
    v = v * scale
    # The object-frame convention of mesh_io.load_mesh_instance: z = 0 at the lowest point, (x, y)
    # origin at the centre of the footprint (vertices in the lowest 5 % of the height).
    z0 = v[:, 2].min()
    foot = v[v[:, 2] <= z0 + 0.05 * (v[:, 2].max() - z0)]
    centre_xy = 0.5 * (foot[:, :2].min(0) + foot[:, :2].max(0))
    v = v - np.array([centre_xy[0], centre_xy[1], z0])
    return trimesh.Trimesh(v, m.faces, process=False), sizing


def preprocess_mesh(path, cfg: MeshPrepConfig, sha256: str) -> tuple[dict, dict]:
    """Everything training needs from one mesh file (see the module docstring, steps 1-5).

    Args:
      path: the mesh file.
      cfg: preprocessing settings.
      sha256: the file's SHA-256 (seeds the size quantile and the query points).

    Returns:
      (arrays: the fields of MeshParams except category, as NumPy; info: {"sizing", "n_faces",
      "extent_m", "label_disagreement"}).

    Raises:
      ValueError: saying why the mesh cannot be used (unreadable, open, non-manifold, degenerate,
        too large a grid, nothing inside, or grid and exact labels disagree).
    """
    import trimesh

    m = mesh_io.repair_mesh(mesh_io.read_mesh(path), path, cfg.max_fill_fraction)
    mesh, sizing = _object_frame_mesh(m, cfg, sha256)
    lo, hi = (np.asarray(b, np.float64) for b in mesh.bounds)
    n_vox = int(np.prod(np.ceil((hi - lo) / cfg.grid_pitch_m) + 17))
    if n_vox > MAX_GRID_VOXELS:
        raise ValueError(f"its grid would hold {n_vox} voxels at pitch {cfg.grid_pitch_m} m "
                         f"(extent {np.round(hi - lo, 3)} m; limit {MAX_GRID_VOXELS}); raise "
                         "--grid-pitch-m or check the size range")
    grid = mesh_io.voxel_grid(mesh, cfg.grid_pitch_m)

    rng = np.random.default_rng(int(sha256[:16], 16))
    pad = cfg.uniform_pad_m
    q_unif = rng.uniform(lo - pad, hi + pad, (cfg.n_uniform, 3))
    surf, _ = trimesh.sample.sample_surface(mesh, cfg.n_near, seed=rng)
    n_small = cfg.n_near // 2
    std = np.where(np.arange(cfg.n_near)[:, None] < n_small, cfg.near_std_small_m,
                   cfg.near_std_large_m)
    q_near = surf + std * rng.standard_normal((cfg.n_near, 3))
    occ_unif = exact_occupancy(mesh, q_unif)
    occ_near = exact_occupancy(mesh, q_near)
    if not occ_unif.any() and not occ_near.any():
        raise ValueError("no query point lies inside it (a mesh without volume)")

    # Grid vs exact labels (nearest voxel), away from the surface, where the grid is certain.
    idx = np.round((q_unif - grid.origin) / grid.pitch).astype(int)
    idx = np.clip(idx, 0, np.array(grid.occ.shape) - 1)
    sdf_u = grid.sdf[idx[:, 0], idx[:, 1], idx[:, 2]]
    far = np.abs(sdf_u) > 2 * cfg.grid_pitch_m
    occ_grid = grid.occ[idx[:, 0], idx[:, 1], idx[:, 2]]
    disagree = float(np.mean(occ_grid[far] != occ_unif[far])) if far.any() else 0.0
    if disagree > MAX_LABEL_DISAGREEMENT:
        raise ValueError(
            f"its voxel grid and exact point-in-mesh labels disagree on {100 * disagree:.1f} % of "
            "points far from the surface: the surface intersects itself (overlapping parts), "
            "so inside and outside are ill-defined. Union the parts into one closed surface "
            "(e.g. trimesh.boolean.union or a remeshing tool) and try again")
    f32 = np.float32
    arrays = dict(
        sdf=grid.sdf.astype(np.float16), origin=grid.origin.astype(f32), pitch=f32(grid.pitch),
        box_lo=lo.astype(f32), box_hi=hi.astype(f32),
        query_uniform=q_unif.astype(f32), occ_uniform=occ_unif,
        query_near=q_near.astype(f32), occ_near=occ_near,
    )
    info = {"sizing": sizing, "n_faces": int(len(mesh.faces)),
            "extent_m": [round(float(x), 4) for x in hi - lo],
            "label_disagreement": disagree}
    return arrays, info


# ---------------------------------------------------------------------------------------------
# The folder, its cache and manifest
# ---------------------------------------------------------------------------------------------


def find_mesh_files(root) -> list[Path]:
    """Mesh files (suffixes `mesh_io.MESH_SUFFIXES`) below root, sorted; hidden folders skipped.

    Raises:
      ValueError: if root is not a folder or holds no mesh file.
    """
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"--meshes {root}: not a folder")
    found = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        found += [Path(dirpath) / f for f in filenames
                  if os.path.splitext(f)[1].lower() in mesh_io.MESH_SUFFIXES]
    if not found:
        raise ValueError(f"--meshes {root}: no mesh files ({', '.join(mesh_io.MESH_SUFFIXES)}) "
                         "in it or its sub-folders")
    return sorted(found)


@dataclasses.dataclass(frozen=True)
class PreparedMeshes:
    """Result of `prepare`.

    Attributes:
      root: the mesh folder.
      cache_dir: the settings' cache folder (holds manifest.json and one .npz per usable mesh).
      ok: [(relative path, sha256)] usable meshes, in file order.
      skipped: [(relative path, reason)].
      n_new, n_cached: meshes preprocessed in this call / taken from the cache.
    """

    root: Path
    cache_dir: Path
    ok: list
    skipped: list
    n_new: int
    n_cached: int

    def summary(self) -> str:
        lines = [f"{len(self.ok) + len(self.skipped)} mesh files in {self.root}: {len(self.ok)} "
                 f"usable ({self.n_new} preprocessed now, {self.n_cached} from the cache "
                 f"{self.cache_dir}), {len(self.skipped)} skipped"]
        lines += [f"  skipped {rel}: {reason}" for rel, reason in self.skipped]
        return "\n".join(lines)


def _write_json(path: Path, obj) -> None:
    checkpoint.atomic_write_bytes(path, json.dumps(obj, indent=1).encode())


def _read_manifest(path: Path) -> dict:
    if not path.is_file():
        return {}
    try:
        return json.loads(path.read_text()).get("meshes", {})
    except (json.JSONDecodeError, UnicodeDecodeError, AttributeError):
        return {}  # a damaged manifest only costs redoing the skipped meshes; .npz files count


def _cache_is_good(npz: Path) -> bool:
    try:
        with np.load(npz, allow_pickle=False) as z:
            return set(MeshParams._fields) - {"category"} <= set(z.files)
    except Exception:  # noqa: BLE001 - any unreadable cache file is redone
        return False


def _lookup(path: Path, folder: Path, prev: dict, seen: dict) -> tuple[str | None, dict | None]:
    """(sha256, entry) of a mesh file from what is known already; entry None: preprocess it."""
    try:
        sha = checkpoint.sha256_file(path)
    except OSError as err:
        return None, {"sha256": None, "status": "skipped", "reason": f"cannot read the file: {err}"}
    if sha in seen:
        return sha, {"sha256": sha, "status": "skipped", "reason": f"identical file to {seen[sha]}"}
    if prev.get("sha256") == sha and prev.get("status") == "skipped":
        return sha, prev
    npz = folder / f"{sha}.npz"
    if npz.is_file() and _cache_is_good(npz):
        entry = {**prev, "sha256": sha, "status": "ok", "cache": npz.name}
        entry.pop("reason", None)
        return sha, entry
    return sha, None


def _preprocess_to_cache(path: Path, cfg: MeshPrepConfig, sha: str, folder: Path) -> dict:
    """Preprocesses one mesh into folder/<sha>.npz; returns its manifest entry (worker body)."""
    t0 = time.monotonic()
    try:
        arrays, info = preprocess_mesh(path, cfg, sha)
    except ValueError as err:  # what mesh_io and preprocess_mesh say is wrong with the mesh
        return {"sha256": sha, "status": "skipped", "reason": str(err)}
    except Exception as err:  # noqa: BLE001 - a library failing on one odd mesh skips only it
        return {"sha256": sha, "status": "skipped",
                "reason": f"preprocessing failed ({type(err).__name__}: {err})"}
    checkpoint.atomic_write_bytes(folder / f"{sha}.npz", checkpoint.npz_bytes(arrays))
    return {"sha256": sha, "status": "ok", "cache": f"{sha}.npz", **info,
            "seconds": round(time.monotonic() - t0, 2)}


def _results(todo: list, cfg: MeshPrepConfig, folder: Path, workers: int):
    """Yields (rel, entry) for each (rel, path, sha) of todo, in this process or in `workers`
    spawned processes (results in completion order)."""
    if workers <= 1:
        for rel, path, sha in todo:
            yield rel, _preprocess_to_cache(path, cfg, sha, folder)
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    # Spawned, not forked: the parent may hold JAX's threads, which a fork would copy mid-state.
    pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"))
    try:
        futures = {pool.submit(_preprocess_to_cache, path, cfg, sha, folder): rel
                   for rel, path, sha in todo}
        for fut in as_completed(futures):
            yield futures[fut], fut.result()
    finally:  # on an interrupt, drop the queued meshes instead of finishing them
        pool.shutdown(wait=True, cancel_futures=True)


def prepare(root, cfg: MeshPrepConfig, cache_dir=None, progress: bool = True,
            workers: int = 1) -> PreparedMeshes:
    """Preprocesses every mesh below root that the cache lacks; returns what is usable.

    Args:
      root: the mesh folder.
      cfg: preprocessing settings.
      cache_dir: cache root (default `root/.ndfjax_cache`); the settings get a sub-folder.
      progress: show a tqdm bar.
      workers: processes that preprocess meshes in parallel (1: this process).

    Returns:
      PreparedMeshes (its `summary()` lists every skipped file with its reason).
    """
    from tqdm.auto import tqdm

    root = Path(root)
    files = find_mesh_files(root)
    folder = Path(cache_dir if cache_dir is not None else root / ".ndfjax_cache") / (
        f"{cfg.category}-{cfg.fingerprint()}")
    folder.mkdir(parents=True, exist_ok=True)
    manifest_path = folder / MANIFEST
    old = _read_manifest(manifest_path)
    ordered = [path.relative_to(root).as_posix() for path in files]
    entries, seen, todo, cached = {}, {}, [], set()
    for rel, path in zip(ordered, files, strict=True):  # hashes and cache look-ups: cheap
        sha, entry = _lookup(path, folder, old.get(rel, {}), seen)
        if sha is not None and sha not in seen:
            seen[sha] = rel
        if entry is None:
            todo.append((rel, path, sha))
        else:
            entries[rel] = entry
            if entry["status"] == "ok":
                cached.add(rel)

    def save():
        statuses = [e["status"] for e in entries.values()]
        summary = {"files": len(files), "done": len(entries), "ok": statuses.count("ok"),
                   "skipped": statuses.count("skipped")}
        _write_json(manifest_path, {"format": 1, "root": str(root), "settings":
                                    dataclasses.asdict(cfg), "fingerprint": cfg.fingerprint(),
                                    "summary": summary,
                                    "meshes": {r: entries[r] for r in ordered if r in entries}})

    save()
    with tqdm(total=len(todo), desc=f"preprocess {cfg.category}", unit="mesh",
              disable=not progress, dynamic_ncols=True) as bar:
        for rel, entry in _results(todo, cfg, folder, workers):
            entries[rel] = entry
            save()
            bar.update(1)
            bar.set_postfix(ok=sum(e["status"] == "ok" for e in entries.values()),
                            skipped=sum(e["status"] == "skipped" for e in entries.values()))
    ok = [(rel, entries[rel]["sha256"]) for rel in ordered if entries[rel]["status"] == "ok"]
    skipped = [(rel, entries[rel]["reason"]) for rel in ordered
               if entries[rel]["status"] == "skipped"]
    n_new = sum(entries[rel]["status"] == "ok" for rel, _, _ in todo)
    return PreparedMeshes(root, folder, ok, skipped, n_new, len(cached))


# ---------------------------------------------------------------------------------------------
# Banks, the held-out split, evaluation, the training source
# ---------------------------------------------------------------------------------------------


def split_heldout(ok: list, heldout_fraction: float) -> tuple[list, list]:
    """(train, heldout) lists of (rel, sha): the first round(fraction * M) meshes in SHA-256
    order are held out (at least one when the fraction is positive and M >= 2; never all)."""
    if not 0.0 <= heldout_fraction < 1.0:
        raise ValueError(f"heldout_fraction must lie in [0, 1), got {heldout_fraction}")
    by_sha = sorted(ok, key=lambda e: e[1])
    n = len(by_sha)
    n_held = int(round(heldout_fraction * n))
    if heldout_fraction > 0 and n >= 2:
        n_held = max(n_held, 1)
    n_held = min(n_held, n - 1)
    held = {e[1] for e in by_sha[:n_held]}
    return [e for e in ok if e[1] not in held], [e for e in ok if e[1] in held]


def load_bank(cache_dir, entries: list, category_index: int = 0) -> MeshParams:
    """Stacks cached meshes into one MeshParams bank (grids padded to a common shape).

    Raises:
      ValueError: if there are no entries, or a cache file is unreadable (rerun to redo it).
    """
    if not entries:
        raise ValueError("no usable meshes to build a bank from (see the skipped reasons)")
    items = []
    for rel, sha in entries:
        path = Path(cache_dir) / f"{sha}.npz"
        try:
            with np.load(path, allow_pickle=False) as z:
                items.append({k: z[k] for k in z.files})
        except Exception as err:  # noqa: BLE001
            raise ValueError(f"cache file {path} (mesh {rel}) is unreadable ({err}); delete it "
                             "and preprocess again") from err
    shape = np.max([it["sdf"].shape for it in items], axis=0)
    n_bytes = len(items) * int(np.prod(shape)) * 2
    if n_bytes > 8 * 2**30:
        raise ValueError(f"the bank's grids would take {n_bytes / 2**30:.1f} GiB ({len(items)} "
                         f"meshes at {tuple(shape)} voxels); raise --grid-pitch-m")

    def pad(sdf):
        return np.pad(sdf, [(0, s - n) for s, n in zip(shape, sdf.shape, strict=True)],
                      mode="edge")

    stacked = {k: np.stack([pad(it[k]) if k == "sdf" else it[k] for it in items])
               for k in items[0] if k != "category"}
    return MeshParams(**stacked, category=np.full(len(items), category_index, np.int32))


def _bank_size(bank: MeshParams) -> int:
    return int(bank.pitch.shape[0])


@functools.lru_cache(maxsize=8)  # one jitted function per settings (train_eval._eval_jit too)
def _heldout_fn(scfg: data.SampleConfig, net, seed: int) -> Callable:
    """jit(params, bank) -> (ious (M, 2), valid (M, 2)): upright and arbitrary poses, fixed by
    seed (a constant of the computation, as the training's other evaluation inputs). Cached,
    so every model measured with the same settings reuses one compilation per bank shape."""
    key_eval = jax.random.fold_in(jax.random.key(seed), 0x5EED)

    def one(params, p, key):
        k_up, k_arb, k_cloud = jax.random.split(key, 3)
        T_all = jnp.stack([data.sample_pose(k_up, p, "upright", scfg, SHAPE_FNS),
                           data.sample_pose(k_arb, p, "arbitrary", scfg, SHAPE_FNS)])

        def at_pose(k, T):
            s = data.sample_at_pose(k, p, T, scfg, shape_fns=SHAPE_FNS)
            q_world = p.query_uniform @ T[:3, :3].T + T[:3, 3]
            pred = train.example_logits(params, net, s.cloud, q_world) > 0.0
            inter, union = jnp.sum(pred & p.occ_uniform), jnp.sum(pred | p.occ_uniform)
            return jnp.where(union > 0, inter / jnp.maximum(union, 1), 1.0), s.valid

        return jax.vmap(at_pose)(jax.random.split(k_cloud, 2), T_all)

    @jax.jit
    def run(params, bank):
        keys = jax.random.split(key_eval, _bank_size(bank))
        return jax.lax.map(lambda kp: one(params, kp[1], kp[0]), (keys, bank))

    return run


def heldout_ious(bank: MeshParams, cfg: train.TrainConfig, params) -> tuple[np.ndarray, ...]:
    """Per-mesh IoU at an upright (random yaw) and an arbitrary pose fixed by cfg.seed and the
    mesh's place in the bank: (ious (M, 2), valid (M, 2)) numpy, poses in
    `train_eval.EVAL_POSES` order. The cloud is made as in training without noise; IoU at
    p > 0.5 on the mesh's uniform query points (exact labels); valid: the cameras saw it."""
    fn = _heldout_fn(train_eval.eval_sample_config(cfg.sample), cfg.net, cfg.seed)
    return tuple(np.asarray(checkpoint.host(a)) for a in fn(params, bank))


def make_heldout_eval(heldout: MeshParams, category: str) -> Callable:
    """`make_eval(cfg, mesh) -> evaluate(params) -> {"<category>/<pose>": IoU, .../n}` over the
    held-out meshes (`heldout_ious`, averaged). Meshes the cameras do not see are left out of
    the mean; "/n" counts the rest."""

    def make_eval(cfg: train.TrainConfig, mesh=None):
        fn = _heldout_fn(train_eval.eval_sample_config(cfg.sample), cfg.net, cfg.seed)
        bank = sharding.put_replicated(heldout, mesh) if mesh is not None else heldout

        def evaluate(params) -> dict:
            ious, valid = (np.asarray(checkpoint.host(a)) for a in fn(params, bank))
            out = {}
            for i, pose in enumerate(train_eval.EVAL_POSES):
                v = valid[:, i]
                out[f"{category}/{pose}"] = float(np.mean(ious[v, i])) if v.any() else math.nan
                out[f"{category}/{pose}/n"] = int(v.sum())
            return out

        return evaluate

    return make_eval


def build_source(root, cfg: MeshPrepConfig, cache_dir=None, heldout_fraction: float = 0.1,
                 progress: bool = True, workers: int = 1,
                 ) -> tuple[train.DataSource, PreparedMeshes, dict]:
    """Preprocesses (or reuses) a mesh folder (`prepare`) and returns the training source.

    Returns:
      (DataSource for `train.train`, PreparedMeshes, split {"train": [rel...], "heldout": [...]}).

    Raises:
      ValueError: if no mesh is usable (the message includes the summary of reasons).
    """
    prepared = prepare(root, cfg, cache_dir, progress, workers)
    if not prepared.ok:
        raise ValueError(f"no usable meshes.\n{prepared.summary()}")
    train_entries, held_entries = split_heldout(prepared.ok, heldout_fraction)
    bank = load_bank(prepared.cache_dir, train_entries)
    make_eval = None
    if held_entries:
        make_eval = make_heldout_eval(load_bank(prepared.cache_dir, held_entries), cfg.category)
    split = {"train": [r for r, _ in train_entries], "heldout": [r for r, _ in held_entries]}
    return train.DataSource(bank, SHAPE_FNS, make_eval), prepared, split
