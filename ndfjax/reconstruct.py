"""The network's own shape: a mesh and collision boxes from the occupancy of an observed cloud.

Only what the robot observed goes in: the partial cloud is encoded (`occnet.encode`), the
occupancy probability is evaluated on a regular grid around the cloud, and

* `reconstruct` extracts the `level` iso-surface with marching cubes (PyMCubes, the classic
  Lorensen-Cline algorithm: `mcubes.marching_cubes`), keeping connected pieces of at least
  `min_component_frac` of the faces, so that specks of the field far from the object go;
* `box_pieces` turns the occupied cells into disjoint axis-aligned boxes (greedy merging of
  voxels at `piece_voxel_m`, as `mesh_io` does for external meshes), the convex pieces a physics
  engine needs for a concave object (MuJoCo collides a mesh as its convex hull), in the
  `ndfjax.shapes.CollisionPiece` form the scene builds objects from;
* `chamfer_mm` measures a reconstruction against a reference surface (evaluation only: the
  true mesh is never an input of the policy path).

The grid box is the cloud's bounding box grown by `margin_m` on every side (the unseen back of the
object lies beyond the observed points), with cubic cells of side `max(extent) / resolution`.
Occupancy is decoded in fixed-size chunks by one jitted function, so there is one compilation
per network configuration whatever the grid size.

Everything is host NumPy around one jitted decoder call; no MuJoCo.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ndfjax import mesh_io, occnet, shapes, validate


@dataclasses.dataclass(frozen=True)
class ReconConfig:
    """Settings of `reconstruct` and `box_pieces`.

    Attributes:
      resolution: grid cells along the longest side of the grid box (>= 8).
      margin_m: growth of the cloud's bounding box on every side, metres (>= 0).
      level: occupancy probability of the surface, in (0, 1).
      chunk: query points per decoder call (>= 1).
      min_component_frac: connected surface pieces with fewer faces than this fraction of the
        largest are dropped, in [0, 1).
      piece_voxel_m: voxel side of the collision boxes, metres (> 0); a coarse voxel is occupied
        when any grid cell inside it is, so thin walls keep at least one voxel.
    """

    resolution: int = 48
    margin_m: float = 0.04
    level: float = 0.5
    chunk: int = 8192
    min_component_frac: float = 0.05
    piece_voxel_m: float = 0.006

    def __post_init__(self):
        if not self.resolution >= 8:
            raise ValueError(f"ReconConfig.resolution must be >= 8, got {self.resolution}.")
        validate.non_negative("ReconConfig", margin_m=self.margin_m)
        if not 0.0 < self.level < 1.0:
            raise ValueError(f"ReconConfig.level must be in (0, 1), got {self.level}.")
        validate.positive("ReconConfig", chunk=self.chunk, piece_voxel_m=self.piece_voxel_m)
        validate.in_range("ReconConfig", "min_component_frac", self.min_component_frac, 0.0,
                          1.0, hi_open=True)


class Grid(NamedTuple):
    """Occupancy probabilities on a regular grid: cell (i, j, k) centres at lo + spacing * idx.

    Attributes:
      occ: (nx, ny, nz) float32 probabilities.
      lo: (3,) world position of cell (0, 0, 0)'s centre.
      spacing: cell side, metres.
    """

    occ: np.ndarray
    lo: np.ndarray
    spacing: float


class Reconstruction(NamedTuple):
    """A reconstructed surface in the world frame.

    Attributes:
      vertices: (V, 3) float64, world metres.
      faces: (F, 3) int64, outward winding.
      grid: the occupancy grid it came from.
    """

    vertices: np.ndarray
    faces: np.ndarray
    grid: Grid


def grid_box(cloud_world, cfg: ReconConfig) -> tuple[np.ndarray, float, tuple[int, int, int]]:
    """(lo (3,), spacing, shape) of the grid around an observed cloud (see the module doc)."""
    cloud = validate.point_cloud(cloud_world, min_points=1, where="cloud_world")
    lo = cloud.min(axis=0).astype(np.float64) - cfg.margin_m
    hi = cloud.max(axis=0).astype(np.float64) + cfg.margin_m
    spacing = float((hi - lo).max()) / cfg.resolution
    shape = tuple(int(n) for n in np.maximum(np.ceil((hi - lo) / spacing), 2).astype(int))
    return lo + 0.5 * spacing, spacing, shape


@functools.partial(jax.jit, static_argnums=(1,))
def _occupancy_chunk(params: dict, net_cfg: occnet.OccNetConfig, latent: occnet.Latent,
                     x: jax.Array) -> jax.Array:
    return jax.vmap(lambda p: occnet.occupancy(params, net_cfg, latent, p))(x)


def occupancy_grid(params: dict, net_cfg: occnet.OccNetConfig, latent: occnet.Latent,
                   lo, spacing: float, shape: tuple[int, int, int], chunk: int = 8192) -> Grid:
    """The occupancy probabilities of the cells of a grid, decoded in chunks of `chunk` points
    (the last one padded, so every call has one shape)."""
    axes = [lo[i] + spacing * np.arange(shape[i]) for i in range(3)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    out = np.empty(len(pts), np.float32)
    for start in range(0, len(pts), chunk):
        block = pts[start:start + chunk]
        pad = np.concatenate([block, np.repeat(block[-1:], chunk - len(block), axis=0)])
        occ = _occupancy_chunk(params, net_cfg, latent, jnp.asarray(pad, jnp.float32))
        out[start:start + len(block)] = np.asarray(occ)[:len(block)]
    return Grid(out.reshape(shape), np.asarray(lo, np.float64), float(spacing))


def mesh_from_grid(grid: Grid, level: float = 0.5, min_component_frac: float = 0.05
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3) world, faces (F, 3)) of the `level` iso-surface of a grid; the grid is
    padded with empty cells so the surface is closed where the object touches the grid's side.

    Raises:
      ValueError: no cell reaches `level` (the network sees no object in the box).
    """
    import mcubes  # PyMCubes: marching cubes (README "Dependencies and why")

    if not (grid.occ >= level).any():
        raise ValueError(f"no grid cell has occupancy >= {level} (max {grid.occ.max():.3f}): the "
                         "cloud may not be of an object the network knows, or be in millimetres")
    vol = np.pad(grid.occ.astype(np.float64), 1, constant_values=0.0)
    verts, faces = mcubes.marching_cubes(vol, level)
    verts = (verts - 1.0) * grid.spacing + grid.lo
    faces = np.asarray(faces, np.int64)
    return _keep_large_components(verts, faces, min_component_frac)


def _keep_large_components(verts, faces, frac: float):
    import trimesh

    mesh = trimesh.Trimesh(verts, faces, process=True)
    parts = mesh.split(only_watertight=False)
    if len(parts) > 1:
        big = max(len(p.faces) for p in parts)
        mesh = trimesh.util.concatenate([p for p in parts if len(p.faces) >= frac * big])
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)


def reconstruct(params: dict, net_cfg: occnet.OccNetConfig, cloud_world,
                cfg: ReconConfig | None = None) -> Reconstruction:
    """The network's surface of the object in an observed cloud (world frame, metres)."""
    cfg = ReconConfig() if cfg is None else cfg
    cloud = validate.point_cloud(cloud_world, min_points=net_cfg.k,
                                 where="cloud_world")
    latent = occnet.encode(params, net_cfg, jnp.asarray(cloud, jnp.float32))
    lo, spacing, shape = grid_box(cloud, cfg)
    grid = occupancy_grid(params, net_cfg, latent, lo, spacing, shape, cfg.chunk)
    verts, faces = mesh_from_grid(grid, cfg.level, cfg.min_component_frac)
    return Reconstruction(verts, faces, grid)


def _pooled(grid: Grid, level: float, voxel_m: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Boolean coarse voxels (any fine cell >= level inside), their lower corner, side."""
    f = max(1, int(round(voxel_m / grid.spacing)))
    occ = grid.occ >= level
    pad = [(0, (-n) % f) for n in occ.shape]
    occ = np.pad(occ, pad, constant_values=False)
    nx, ny, nz = (n // f for n in occ.shape)
    coarse = occ.reshape(nx, f, ny, f, nz, f).any(axis=(1, 3, 5))
    corner = grid.lo - 0.5 * grid.spacing
    return coarse, corner, f * grid.spacing


def box_pieces(grid: Grid, level: float = 0.5, voxel_m: float = 0.006,
               origin_world=None) -> list[shapes.CollisionPiece]:
    """Disjoint axis-aligned boxes covering exactly the occupied voxels (greedy merging:
    `ndfjax.mesh_io.greedy_boxes`, as for external meshes).

    Args:
      grid: occupancy grid (`occupancy_grid`, or `Reconstruction.grid`).
      level: occupancy probability of "inside".
      voxel_m: voxel side of the boxes (cells are pooled: a voxel is occupied if any cell is).
      origin_world: (3,) the frame origin the pieces are expressed in (default: the world
        origin); e.g. the cloud's mean, for a body placed there.

    Returns:
      CollisionPiece boxes (kind "box", identity orientation); empty if nothing is occupied.
    """
    occ, corner, side = _pooled(grid, level, voxel_m)
    origin = np.zeros(3) if origin_world is None else np.asarray(origin_world, np.float64)
    pieces = []
    for a, b in mesh_io.greedy_boxes(occ):  # the one box-merging definition (also external meshes)
        lo, hi = corner + side * a, corner + side * b
        pieces.append(shapes.CollisionPiece("box", 0.5 * (lo + hi) - origin,
                                            np.array([1.0, 0.0, 0.0, 0.0]), 0.5 * (hi - lo)))
    return pieces


def surface_points(vertices, faces, n: int, seed: int = 0) -> np.ndarray:
    """(n, 3) points uniform on a triangle mesh's surface (area-weighted), seeded."""
    v = np.asarray(vertices, np.float64)
    tri = v[np.asarray(faces)]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(tri), size=n, p=area / area.sum())
    u, w = rng.random((2, n))
    flip = u + w > 1.0
    u, w = np.where(flip, 1.0 - u, u), np.where(flip, 1.0 - w, w)
    t = tri[idx]
    return t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + w[:, None] * (t[:, 2] - t[:, 0])


def nearest_distances(a, b, chunk: int = 2048) -> np.ndarray:
    """For each point of a (N, 3), the distance to the nearest point of b (M, 3) (exact)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    out = np.empty(len(a))
    bb = (b * b).sum(axis=1)
    for s in range(0, len(a), chunk):
        x = a[s:s + chunk]
        d2 = (x * x).sum(axis=1)[:, None] - 2.0 * x @ b.T + bb[None, :]
        out[s:s + chunk] = np.sqrt(np.maximum(d2.min(axis=1), 0.0))
    return out


def chamfer_mm(points_recon, points_true) -> dict:
    """Chamfer distance between two point samples of surfaces, millimetres: `accuracy` (mean
    distance of reconstructed points to the true surface), `completeness` (true to
    reconstructed), `chamfer` (their mean) and the 90th percentiles of both directions."""
    acc = nearest_distances(points_recon, points_true) * 1e3
    comp = nearest_distances(points_true, points_recon) * 1e3
    return {"accuracy": float(acc.mean()), "completeness": float(comp.mean()),
            "chamfer": float(0.5 * (acc.mean() + comp.mean())),
            "accuracy_p90": float(np.percentile(acc, 90)),
            "completeness_p90": float(np.percentile(comp, 90))}
