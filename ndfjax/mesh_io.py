"""Users' own objects: load an OBJ/STL/PLY mesh and give it the treatment procedural shapes get.

`load_mesh_instance` rescales a mesh to a metric size, moves it into the object-frame convention
(z up, origin at the centre of the bottom footprint, z = 0 at the lowest point), repairs small
holes, and precomputes:

  * an occupancy grid (voxel centres inside the mesh, `grid_pitch_m`, default 2 mm) computed by
    ray parity along z, one ray per voxel column (exact at voxel centres). `grid_occupancy` looks
    it up in JAX (nearest voxel), so labels are wrong only within half a voxel diagonal
    (sqrt(3)/2 * pitch = 1.7 mm at 2 mm) of the surface; `grid_sdf` gives a signed distance from
    the grid's Euclidean distance transform, trilinearly interpolated (error about one pitch);
  * concavity-preserving collision pieces: the mesh voxelised at `piece_pitch_m` (default 3 mm;
    a coarse voxel is filled if any of its 2 x 2 x 2 sub-voxels' centres is inside, so thin walls
    stay closed and the pieces reach at most one coarse voxel beyond the surface), merged greedily
    into axis-aligned boxes ("box" CollisionPieces).

The bottom-centre rule: the origin's (x, y) is the centre of the bounding box of the vertices in
the lowest 5 % of the height (the footprint, which excludes e.g. a mug's handle).
"""

from __future__ import annotations

import dataclasses
import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ndfjax.shapes import CATEGORIES, CollisionPiece

_UP_AXES = ("x", "y", "z", "-x", "-y", "-z")
_SIZE_AXES = ("height", "diameter", "max_extent")


class VoxelGrid(NamedTuple):
    """Occupancy and signed distance sampled at voxel centres (object frame).

    Attributes:
      occ: (nx, ny, nz) bool, voxel centre inside the mesh.
      sdf: (nx, ny, nz) float32 signed distance at voxel centres, metres (negative inside).
      origin: (3,) float32, centre of voxel (0, 0, 0), metres.
      pitch: () float32, voxel edge length, metres.
    """

    occ: np.ndarray
    sdf: np.ndarray
    origin: np.ndarray
    pitch: np.ndarray


@dataclasses.dataclass(frozen=True)
class MeshInstance:
    """A user's mesh in the object-frame convention, with occupancy and collision pieces.

    Attributes:
      name: file name it came from.
      category: one of CATEGORIES.
      mesh: watertight trimesh.Trimesh in the object frame, metres.
      grid: VoxelGrid for occupancy / sdf queries.
      pieces: list of "box" CollisionPieces in the object frame.
      scale: factor applied to the file's coordinates (after the up-axis rotation).
    """

    name: str
    category: str
    mesh: object
    grid: VoxelGrid
    pieces: list
    scale: float

    def bounding_box(self):
        """(lo (3,), hi (3,)) of the mesh in the object frame, metres."""
        lo, hi = self.mesh.bounds
        return np.asarray(lo, np.float64), np.asarray(hi, np.float64)

    def occupancy(self, p_obj):
        """JAX occupancy of one point (3,) from the voxel grid (see `grid_occupancy`)."""
        return grid_occupancy(self.grid, p_obj)

    def sdf(self, p_obj):
        """JAX approximate signed distance of one point (3,) (see `grid_sdf`)."""
        return grid_sdf(self.grid, p_obj)


def _up_rotation(up_axis: str) -> np.ndarray:
    """Rotation (3, 3) that maps the file's `up_axis` onto +z (right-handed)."""
    R = {
        "z": np.eye(3),
        "-z": np.diag([1.0, -1.0, -1.0]),
        "y": np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]),
        "-y": np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]]),
        "x": np.array([[0.0, 0, -1], [0, 1, 0], [1, 0, 0]]),
        "-x": np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]]),
    }
    return R[up_axis]


def load_mesh_instance(
    path,
    category: str,
    size_m: float,
    size_axis: str = "height",
    up_axis: str = "z",
    grid_pitch_m: float = 0.002,
    piece_pitch_m: float = 0.003,
) -> MeshInstance:
    """Load a mesh file (OBJ, STL, PLY) as an object instance of `category`.

    Args:
      path: mesh file.
      category: one of CATEGORIES (used by tasks and demonstrators).
      size_m: target size in metres along `size_axis`.
      size_axis: "height" (extent along up), "diameter" (largest horizontal extent) or
        "max_extent" (largest extent of the bounding box).
      up_axis: which file axis points up: "x", "y", "z", "-x", "-y", "-z".
      grid_pitch_m: voxel size of the occupancy / sdf grid, metres.
      piece_pitch_m: voxel size of the box collision pieces, metres.

    Returns:
      MeshInstance.

    Raises:
      ValueError: bad arguments, an unreadable or empty file, or a mesh that stays open after
        hole filling.
    """
    import trimesh

    if category not in CATEGORIES:
        raise ValueError(f"unknown category {category!r}; use one of {CATEGORIES}")
    if size_axis not in _SIZE_AXES:
        raise ValueError(f"size_axis must be one of {_SIZE_AXES}, got {size_axis!r}")
    if up_axis not in _UP_AXES:
        raise ValueError(f"up_axis must be one of {_UP_AXES}, got {up_axis!r}")
    if not (size_m > 0 and grid_pitch_m > 0 and piece_pitch_m > 0):
        raise ValueError("size_m, grid_pitch_m and piece_pitch_m must be positive")
    name = os.path.basename(str(path))
    try:
        m = trimesh.load(str(path), force="mesh", process=True)
    except Exception as err:  # trimesh raises many types for bad files
        raise ValueError(
            f"could not read mesh file {path!s}: {err}. Pass an OBJ, STL or PLY "
            "file that trimesh can load."
        ) from err
    if not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0:
        raise ValueError(f"mesh file {path!s} holds no triangles; pass a triangle mesh")
    m.merge_vertices()
    if not m.is_watertight:
        m = _fill_holes(m)
    if not m.is_watertight:
        raise ValueError(
            f"mesh {path!s} is not watertight even after filling holes; close it "
            "(e.g. MeshLab 'Close Holes' or Blender '3D Print: Make Manifold') and "
            "export again"
        )
    trimesh.repair.fix_winding(m)
    if m.volume < 0:
        m.invert()

    v = m.vertices @ _up_rotation(up_axis).T
    ext = v.max(0) - v.min(0)
    current = {"height": ext[2], "diameter": max(ext[0], ext[1]), "max_extent": ext.max()}
    if current[size_axis] <= 0:
        raise ValueError(f"mesh {path!s} has zero {size_axis}; check up_axis")
    scale = float(size_m / current[size_axis])
    v = v * scale
    z0 = v[:, 2].min()
    height = v[:, 2].max() - z0
    foot = v[v[:, 2] <= z0 + 0.05 * height]
    centre_xy = 0.5 * (foot[:, :2].min(0) + foot[:, :2].max(0))
    v = v - np.array([centre_xy[0], centre_xy[1], z0])
    mesh = trimesh.Trimesh(v, m.faces, process=True)
    if not mesh.is_watertight:
        raise ValueError(f"mesh {path!s} lost watertightness when rescaled; export it again")

    grid = voxel_grid(mesh, grid_pitch_m)
    pieces = box_pieces(mesh, piece_pitch_m)
    return MeshInstance(
        name=name, category=category, mesh=mesh, grid=grid, pieces=pieces, scale=scale
    )


def _fill_holes(m):
    """Close each boundary loop with a fan of triangles around its centroid (a new vertex).

    Written here because trimesh.repair.fill_holes needs networkx. Loops through non-manifold
    vertices are left open (the caller then raises).
    """
    import trimesh

    directed = m.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    key = np.sort(directed, axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    boundary = directed[counts[inverse.ravel()] == 1]
    if len(boundary) == 0:
        return m
    nxt = {}
    for a, b in boundary:
        if a in nxt:  # two boundary edges leave one vertex: not a simple hole
            return m
        nxt[int(a)] = int(b)
    verts, faces = [m.vertices], [m.faces]
    n_v = len(m.vertices)
    seen = set()
    for start in list(nxt):
        if start in seen:
            continue
        loop, v = [], start
        while v not in seen:
            seen.add(v)
            loop.append(v)
            if v not in nxt:
                return m
            v = nxt[v]
        if v != start:
            return m
        centre = m.vertices[loop].mean(axis=0)
        verts.append(centre[None])
        faces.append(
            np.array([[loop[(i + 1) % len(loop)], loop[i], n_v] for i in range(len(loop))])
        )
        n_v += 1
    return trimesh.Trimesh(np.concatenate(verts), np.concatenate(faces), process=True)


def _column_occupancy(mesh, origin: np.ndarray, pitch: float, shape) -> np.ndarray:
    """(nx, ny, nz) bool: voxel centres inside the mesh, by ray parity along +z per column."""
    nx, ny, nz = shape
    # A tiny irrational offset keeps the rays off mesh edges and vertices.
    xs = origin[0] + pitch * np.arange(nx) + 1.3e-7
    ys = origin[1] + pitch * np.arange(ny) + 0.7e-7
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    z_start = mesh.bounds[0][2] - 1.0
    ray_o = np.stack([X.ravel(), Y.ravel(), np.full(X.size, z_start)], -1)
    ray_d = np.tile([0.0, 0.0, 1.0], (X.size, 1))
    locs, ray_idx, _ = mesh.ray.intersects_location(ray_o, ray_d, multiple_hits=True)
    zc = origin[2] + pitch * np.arange(nz)
    occ = np.zeros((nx * ny, nz), bool)
    order = np.lexsort((locs[:, 2], ray_idx))
    locs, ray_idx = locs[order], ray_idx[order]
    starts = np.searchsorted(ray_idx, np.arange(nx * ny))
    ends = np.searchsorted(ray_idx, np.arange(nx * ny), side="right")
    for c in np.nonzero(ends > starts)[0]:
        z = locs[starts[c] : ends[c], 2]
        z = z[np.concatenate([[True], np.diff(z) > 1e-9])]  # hits on shared edges come twice
        crossings = np.searchsorted(z, zc, side="right")
        occ[c] = crossings % 2 == 1
    return occ.reshape(nx, ny, nz)


def voxel_grid(mesh, pitch_m: float, pad_voxels: int = 8) -> VoxelGrid:
    """Occupancy and signed distance of a watertight mesh at voxel centres (see module doc)."""
    from scipy import ndimage

    lo, hi = mesh.bounds
    origin = lo - pad_voxels * pitch_m
    shape = tuple(int(n) for n in np.ceil((hi - lo) / pitch_m).astype(int) + 2 * pad_voxels + 1)
    occ = _column_occupancy(mesh, origin, pitch_m, shape)
    # Distances between voxel centres across the boundary, less half a voxel for the surface.
    d_out = ndimage.distance_transform_edt(~occ) - 0.5
    d_in = ndimage.distance_transform_edt(occ) - 0.5
    sdf = np.where(occ, -d_in, d_out) * pitch_m
    return VoxelGrid(
        occ=occ,
        sdf=sdf.astype(np.float32),
        origin=origin.astype(np.float32),
        pitch=np.float32(pitch_m),
    )


def grid_occupancy(grid: VoxelGrid, p_obj: jax.Array) -> jax.Array:
    """Nearest-voxel occupancy of one point (3,), object frame; False outside the grid."""
    idx = jnp.round((jnp.asarray(p_obj) - grid.origin) / grid.pitch).astype(jnp.int32)
    shape = jnp.array(grid.occ.shape)
    inside = jnp.all((idx >= 0) & (idx < shape))
    idx = jnp.clip(idx, 0, shape - 1)
    return inside & jnp.asarray(grid.occ)[idx[0], idx[1], idx[2]]


def grid_sdf(grid: VoxelGrid, p_obj: jax.Array) -> jax.Array:
    """Trilinear signed distance of one point (3,) from the grid, metres (error about a pitch).

    The grid reaches 8 voxels (16 mm at the default pitch) beyond the mesh's bounding box; farther
    out the distance to the grid box is added to the boundary value (an estimate, not a bound).
    """
    p = jnp.asarray(p_obj, jnp.float32)
    shape = jnp.array(grid.sdf.shape)
    f = (p - grid.origin) / grid.pitch
    fc = jnp.clip(f, 0.0, shape - 1.0)
    i0 = jnp.clip(jnp.floor(fc).astype(jnp.int32), 0, shape - 2)
    t = fc - i0
    s = jnp.asarray(grid.sdf)
    val = 0.0
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                wgt = (
                    (t[0] if dx else 1 - t[0])
                    * (t[1] if dy else 1 - t[1])
                    * (t[2] if dz else 1 - t[2])
                )
                val = val + wgt * s[i0[0] + dx, i0[1] + dy, i0[2] + dz]
    outside = (f - fc) * grid.pitch
    dout2 = jnp.sum(outside * outside)
    # Double-where: sqrt's derivative is infinite at 0.
    dout = jnp.where(dout2 > 0, jnp.sqrt(jnp.where(dout2 > 0, dout2, 1.0)), 0.0)
    return val + dout


def _greedy_boxes(occ: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Cover the True voxels exactly by disjoint boxes [lo, hi) of voxel indices, greedily."""
    todo = occ.copy()
    boxes = []
    nx, ny, nz = occ.shape
    for i, j, k in zip(*np.nonzero(occ), strict=True):
        if not todo[i, j, k]:
            continue
        k1 = k + 1
        while k1 < nz and todo[i, j, k1]:
            k1 += 1
        j1 = j + 1
        while j1 < ny and todo[i, j1, k:k1].all():
            j1 += 1
        i1 = i + 1
        while i1 < nx and todo[i1, j:j1, k:k1].all():
            i1 += 1
        todo[i:i1, j:j1, k:k1] = False
        boxes.append((np.array([i, j, k]), np.array([i1, j1, k1])))
    return boxes


def box_pieces(mesh, pitch_m: float) -> list[CollisionPiece]:
    """Axis-aligned box pieces covering the mesh voxelised at `pitch_m` (see module doc)."""
    fine = pitch_m / 2
    lo = mesh.bounds[0] - pitch_m
    n = np.ceil((mesh.bounds[1] - lo) / pitch_m).astype(int) + 1
    occ_f = _column_occupancy(mesh, lo + 0.5 * fine, fine, tuple(2 * n))
    occ = occ_f.reshape(n[0], 2, n[1], 2, n[2], 2).any(axis=(1, 3, 5))
    pieces = []
    for a, b in _greedy_boxes(occ):
        box_lo, box_hi = lo + a * pitch_m, lo + b * pitch_m
        pieces.append(
            CollisionPiece(
                "box", 0.5 * (box_lo + box_hi), np.array([1.0, 0, 0, 0]), 0.5 * (box_hi - box_lo)
            )
        )
    return pieces
