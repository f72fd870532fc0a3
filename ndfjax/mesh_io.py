"""Users' own objects: load an OBJ/STL/PLY mesh and give it the treatment procedural shapes get.

`load_mesh_instance` reads a mesh (`read_mesh`: a missing, junk or truncated file gets a message
saying so), repairs it (`repair_mesh`: welds vertices split at texture or normal seams, drops
degenerate and duplicate triangles, caps small holes; open, non-manifold and degenerate meshes
each get their own message saying what was wrong and what to try), sizes it (`metric_scale`:
native size when its largest dimension lies in the category's range `SIZE_RANGES_M`, reading the
file as m, mm, cm or inches; otherwise scaled uniformly so that the largest dimension lies in the
range: proportions are always kept), moves it into the object-frame convention (z up, origin at
the centre of the bottom footprint, z = 0 at the lowest point), and precomputes:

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

`export_mesh` writes a mesh with enough precision that small edges survive (OBJ decimals chosen
from the shortest edge, PLY in float64), atomically.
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

# Metric size range per category of the LARGEST bounding-box dimension, metres (a mug's width
# with its handle, a bowl's diameter, a bottle's height). They cover the procedural families
# (mug 0.115-0.153, bowl 0.100-0.196, bottle 0.151-0.293 over seeds 0-39) and common real objects.
SIZE_RANGES_M = {"mug": (0.08, 0.16), "bowl": (0.10, 0.20), "bottle": (0.15, 0.30)}
# Units a file's coordinates are tried in, in this order, for its native size.
FILE_UNITS = (("m", 1.0), ("mm", 1e-3), ("cm", 1e-2), ("in", 0.0254))
# Holes are capped automatically while the caps total at most this fraction of the surface area
# (scan holes, a bottle's open mouth); a larger opening is a missing part of the object.
MAX_FILL_FRACTION = 0.02
# Vertices closer than this fraction of the bounding-box diagonal are one vertex (seams).
WELD_TOL_REL = 1e-7
MESH_SUFFIXES = (".obj", ".stl", ".ply", ".off", ".glb", ".gltf")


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
      sizing: how the size was chosen (e.g. "native size, file in mm (0.121 m)").
    """

    name: str
    category: str
    mesh: object
    grid: VoxelGrid
    pieces: list
    scale: float
    sizing: str = ""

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


# ---------------------------------------------------------------------------------------------
# Reading, repairing and writing mesh files
# ---------------------------------------------------------------------------------------------


def _stl_problem(raw: bytes) -> str | None:
    """Why `raw` is not an STL file, or None if it looks like one."""
    if raw[:5].lower() == b"solid" and b"facet" in raw[:4096] and b"vertex" in raw[:4096]:
        return None  # ASCII STL
    if len(raw) < 84:
        return f"it has {len(raw)} bytes, fewer than a binary STL's 84-byte header"
    n_tri = int.from_bytes(raw[80:84], "little")
    if len(raw) != 84 + 50 * n_tri:
        return (f"as binary STL its header announces {n_tri} triangles "
                f"({84 + 50 * n_tri} bytes) but the file has {len(raw)} bytes, and it is not "
                "ASCII STL text either")
    return None


def read_mesh(path):
    """Reads a triangle mesh file (OBJ, STL, PLY, OFF, glTF) with trimesh, with clear errors.

    Args:
      path: the mesh file.

    Returns:
      trimesh.Trimesh as read (several bodies concatenated), not yet repaired.

    Raises:
      ValueError: naming the file, when it is missing, empty, truncated, not a mesh file, or
        holds no triangles.
    """
    import trimesh

    path = str(path)
    if not os.path.isfile(path):
        raise ValueError(f"mesh file {path} does not exist")
    suffix = os.path.splitext(path)[1].lower()
    if suffix not in MESH_SUFFIXES:
        raise ValueError(f"mesh file {path}: unknown extension {suffix!r}; use one of "
                         f"{', '.join(MESH_SUFFIXES)}")
    with open(path, "rb") as f:
        raw = f.read()
    if not raw.strip():
        raise ValueError(f"mesh file {path} is empty")
    problem = _stl_problem(raw) if suffix == ".stl" else None
    if problem is None:
        try:
            m = trimesh.load(path, force="mesh", process=True)
        except Exception as err:  # trimesh raises many types for bad files
            # Undecodable bytes in a text format surface as encoding errors (or, when trimesh
            # tries to guess the encoding, as a missing optional module): say what they mean.
            text_failure = isinstance(err, (UnicodeDecodeError, ImportError))
            problem = ("it is not text in the format its extension names (damaged, or not a "
                       "mesh file)" if text_failure else f"trimesh could not parse it ({err})")
    if problem is None and (not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0):
        problem = "it holds no triangles (damaged, empty, or only points / lines)"
    if problem is not None:
        raise ValueError(
            f"could not read mesh file {path}: {problem}. Export the object again as an "
            "OBJ, STL or PLY triangle mesh (binary STL and PLY are safest)."
        )
    return m


def _weld(vertices: np.ndarray, faces: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Merges vertices within `tol` of each other (transitively); returns (vertices, faces)."""
    from scipy import sparse
    from scipy.sparse import csgraph
    from scipy.spatial import cKDTree

    pairs = cKDTree(vertices).query_pairs(tol, output_type="ndarray")
    n = len(vertices)
    graph = sparse.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, label = csgraph.connected_components(graph, directed=False)
    first = np.full(label.max() + 1, n)
    np.minimum.at(first, label, np.arange(n))
    return vertices[first], label[faces]


def _edge_counts(faces: np.ndarray) -> np.ndarray:
    """How many triangles share each undirected edge (one count per distinct edge)."""
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    return np.unique(edges, axis=0, return_counts=True)[1]


def _drop_degenerate(v: np.ndarray, f: np.ndarray, diag: float) -> np.ndarray:
    """Faces without repeated vertices, zero area or a duplicate (same vertices, any order)."""
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])]
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    f = f[area > (1e-12 * diag) ** 2]
    return f[np.sort(np.unique(np.sort(f, axis=1), axis=0, return_index=True)[1])]


def _winding_numbers(points: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Generalised winding number of each point (P, 3) w.r.t. triangles (F, 3, 3): ~1 inside a
    consistently oriented closed surface, ~0 outside (solid angles, Van Oosterom-Strackee)."""
    out = np.zeros(len(points))
    for i0 in range(0, len(tris), 4096):  # chunks bound the (P, chunk, 3, 3) temporary
        r = tris[None, i0:i0 + 4096] - points[:, None, None, :]
        a, b, c = r[..., 0, :], r[..., 1, :], r[..., 2, :]
        la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
        det = np.einsum("pfi,pfi->pf", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("pfi,pfi->pf", a, b) * lc
               + np.einsum("pfi,pfi->pf", b, c) * la + np.einsum("pfi,pfi->pf", c, a) * lb)
        out += 2.0 * np.arctan2(det, den).sum(1)
    return out / (4 * np.pi)


def _drop_internal_sheets(v: np.ndarray, f: np.ndarray, diag: float) -> np.ndarray:
    """Removes internal walls: pieces of surface with the object's inside on both sides.

    The faces are split into sheets (connected across edges that exactly two faces share); a
    sheet is dropped when points just off both of its sides lie inside the rest of the mesh
    (|winding number| > 0.5). Only meshes with edges shared by more than two faces are touched.
    """
    edges = np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, inv, counts = np.unique(edges, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    if not np.any(counts > 2):
        return f
    from scipy import sparse
    from scipy.sparse import csgraph

    face_of_slot = np.repeat(np.arange(len(f)), 3)  # slot = (face, one of its 3 edges)
    slots = np.argsort(inv, kind="stable")  # slots grouped by edge id
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])  # each edge's first slot in `slots`
    two = np.nonzero(counts == 2)[0]
    fa, fb = face_of_slot[slots[first[two]]], face_of_slot[slots[first[two] + 1]]
    n = len(f)
    graph = sparse.coo_matrix((np.ones(len(two)), (fa, fb)), shape=(n, n))
    n_sheets, sheet = csgraph.connected_components(graph, directed=False)
    if n_sheets > 64:
        return f
    tri = v[f]  # (F, 3, 3)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area2 = np.linalg.norm(normal, axis=1)
    normal = normal / np.maximum(area2, 1e-300)[:, None]
    drop = np.zeros(n, bool)
    for s in range(n_sheets):
        members = np.nonzero(sheet == s)[0]
        probe = members[np.argsort(-area2[members])[:8]]
        centre = tri[probe].mean(1)
        step = 1e-4 * diag * normal[probe]
        pts = np.concatenate([centre + step, centre - step])
        rest = tri[(sheet != s) & ~drop]
        if len(rest) and np.all(np.abs(_winding_numbers(pts, rest)) > 0.5):
            drop[members] = True
    return f[~drop]


def _n_edges(n: int) -> str:
    return "1 edge" if n == 1 else f"{n} edges"


def repair_mesh(m, path="mesh", max_fill_fraction: float = MAX_FILL_FRACTION):
    """Welds seams, drops degenerate triangles and internal walls, caps small holes, orients.

    Vertices are welded (within WELD_TOL_REL of the bounding-box diagonal) only when the mesh as
    read is not closed: texture and normal seams split vertices, but a mesh of separate closed
    parts that merely touch is valid as it is.

    Args:
      m: trimesh.Trimesh (e.g. from `read_mesh`).
      path: named in error messages.
      max_fill_fraction: see `load_mesh_instance`.

    Returns:
      A watertight trimesh.Trimesh with outward normals (positive volume).

    Raises:
      ValueError: with a distinct message for a degenerate, non-manifold or open mesh.
    """
    import trimesh

    v = np.asarray(m.vertices, np.float64)
    if not np.all(np.isfinite(v)):
        raise ValueError(f"mesh {path!s} is degenerate: it has non-finite vertex coordinates; "
                         "export it again")
    diag = float(np.linalg.norm(v.max(0) - v.min(0)))
    n_in = len(m.faces)
    f = _drop_degenerate(v, np.asarray(m.faces), diag)
    if len(f) == 0 or np.any(_edge_counts(f) != 2):
        # Not closed as read: weld seams. A mesh that is closed as read is left unwelded, so
        # separate closed parts that touch (e.g. convex collision pieces) stay separate.
        v, f = _weld(v, np.asarray(m.faces), WELD_TOL_REL * diag)
        f = _drop_degenerate(v, f, diag)
    ext = np.ptp(v[np.unique(f)], axis=0) if len(f) else np.zeros(3)
    if len(f) == 0 or np.sort(ext)[1] <= 1e-9 * diag:
        raise ValueError(
            f"mesh {path!s} is degenerate: {n_in - len(f)} of its {n_in} triangles have zero "
            f"area or repeat another, and what remains "
            f"{'is nothing' if len(f) == 0 else 'is flat or a line'} (extents {np.round(ext, 6)}"
            "). Export the object as a closed solid; if the file stores it in tiny units, "
            "write more decimals (ndfjax.mesh_io.export_mesh keeps full precision)."
        )
    f = _drop_internal_sheets(v, f, diag)
    used, f = np.unique(f, return_inverse=True)  # drop vertices no triangle uses
    v, f = v[used], f.reshape(-1, 3)
    counts = _edge_counts(f)
    n_open, n_nonmanifold = int((counts == 1).sum()), int((counts > 2).sum())
    if n_nonmanifold:
        raise ValueError(
            f"mesh {path!s} is non-manifold: {_n_edges(n_nonmanifold)} shared by more than two "
            f"triangles{f' (and {_n_edges(n_open)} border only one)' if n_open else ''}, e.g. two "
            "parts that touch along an edge, a fin, or internal faces, so it has no well-defined "
            "inside. Try: join touching parts into one solid (a boolean union) or move them "
            "apart, delete internal or stray faces, or split the file into one object per part "
            "(Blender: Mesh > Clean Up, 3D-Print Toolbox 'Make Manifold'; MeshLab: 'Repair "
            "non Manifold Edges')."
        )
    m = trimesh.Trimesh(v, f, process=False)
    if n_open:
        area = m.area
        m, cap_area = _fill_holes(m)
        if m.is_watertight and cap_area > max_fill_fraction * area:
            raise ValueError(
                f"mesh {path!s} is open: closing its holes needs caps of "
                f"{100 * cap_area / area:.0f}% of its surface area, more than the "
                f"{100 * max_fill_fraction:.0f}% filled automatically: a part is "
                "missing, e.g. a cup modelled as a single sheet with no wall thickness, whose "
                "opening would be capped. Give the walls a thickness (Blender: Solidify "
                "modifier) and export again, or pass max_fill_fraction=1.0 to cap it anyway."
            )
        if not m.is_watertight:
            raise ValueError(
                f"mesh {path!s} is open: {_n_edges(n_open)} border only one triangle and the holes "
                "they form could not be closed automatically (a rim that touches itself or "
                "another hole). Close the holes in a mesh editor (Blender: select the rim, "
                "Face > Fill; MeshLab: 'Close Holes') or export the object as a closed solid."
            )
    trimesh.repair.fix_winding(m)
    if m.volume < 0:
        m.invert()
    if not m.volume > 0:
        raise ValueError(f"mesh {path!s} is degenerate: it encloses no volume; export the "
                         "object as a closed solid")
    return m


def _obj_decimals(vertices: np.ndarray, faces: np.ndarray) -> int:
    """Decimals that resolve the shortest edge to 1e-3 of its length (8 to 17)."""
    e = np.linalg.norm(vertices[faces[:, [1, 2, 0]]] - vertices[faces], axis=-1)
    e_min = float(e[e > 0].min()) if np.any(e > 0) else 1.0
    return int(np.clip(np.ceil(-np.log10(e_min * 1e-3)), 8, 17))


def export_mesh(mesh, path) -> None:
    """Writes a mesh without collapsing small edges (atomically: temporary name, then rename).

    OBJ is written with enough decimals to resolve the shortest edge to 1e-3 of its length
    (trimesh's default of 8 decimals, or a 6-decimal exporter, merges the ends of a
    sub-micrometre edge and leaves degenerate triangles); PLY with float64 coordinates; STL
    stores float32 by definition, so it is refused when that would move a vertex by more than
    1e-3 of the shortest edge (write OBJ or PLY instead).

    Args:
      mesh: trimesh.Trimesh.
      path: .obj, .ply or .stl file to write.
    """
    from trimesh.exchange import obj, stl

    path = str(path)
    v, f = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)
    suffix = os.path.splitext(path)[1].lower()
    if suffix == ".obj":
        payload = obj.export_obj(mesh, include_normals=False, include_color=False,
                                 include_texture=False, digits=_obj_decimals(v, f)).encode()
    elif suffix == ".ply":
        header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(v)}\n"
                  "property double x\nproperty double y\nproperty double z\n"
                  f"element face {len(f)}\nproperty list uchar int vertex_indices\n"
                  "end_header\n").encode()
        rows = np.zeros(len(f), [("n", "u1"), ("i", "<i4", 3)])
        rows["n"], rows["i"] = 3, f
        payload = header + v.astype("<f8").tobytes() + rows.tobytes()
    elif suffix == ".stl":
        step = float(np.spacing(np.float32(np.abs(v).max())))
        e = np.linalg.norm(v[f[:, [1, 2, 0]]] - v[f], axis=-1)
        if step > 1e-3 * e[e > 0].min():
            raise ValueError(
                f"{path}: STL stores float32 coordinates (step {step:.2g} here), too coarse for "
                f"the shortest edge ({e[e > 0].min():.2g}); write .obj or .ply instead")
        payload = stl.export_stl(mesh)
    else:
        raise ValueError(f"{path}: export_mesh writes .obj, .ply or .stl, not {suffix!r}")
    tmp = f"{path}.tmp-{os.getpid()}"
    try:
        with open(tmp, "wb") as fh:
            fh.write(payload)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


# ---------------------------------------------------------------------------------------------
# Loading an object instance
# ---------------------------------------------------------------------------------------------


def metric_scale(extent_file, category: str, size_u: float | None = None) -> tuple[float, str]:
    """Scale factor from a mesh file's units to metres that keeps the object's proportions.

    The rule: if the largest bounding-box dimension, read in metres, millimetres, centimetres or
    inches (tried in that order), lies in the category's range `SIZE_RANGES_M` the object keeps
    that native size; otherwise the whole object is scaled uniformly so that its largest
    dimension lands in the range: at `low + size_u * (high - low)` when `size_u` is given, else
    at the nearer end of the range (reading the file as metres).

    Args:
      extent_file: (3,) bounding-box extents in the file's units (after the up-axis rotation).
      category: a key of SIZE_RANGES_M.
      size_u: optional quantile in [0, 1] of the target size, used only when rescaling.

    Returns:
      (scale, how) with `how` a short note such as "native size, file in mm" or "rescaled:
      largest dimension 0.310 -> 0.200 m (range 0.10-0.20 m)".
    """
    if category not in SIZE_RANGES_M:
        raise ValueError(f"no size range for category {category!r}; known: "
                         f"{sorted(SIZE_RANGES_M)}. Pass size_m explicitly.")
    if size_u is not None and not 0.0 <= size_u <= 1.0:
        raise ValueError(f"size_u must lie in [0, 1], got {size_u}")
    lo, hi = SIZE_RANGES_M[category]
    largest = float(np.max(extent_file))
    if not (np.isfinite(largest) and largest > 0):
        raise ValueError(f"the mesh has no extent (largest dimension {largest})")
    for unit, to_m in FILE_UNITS:
        if lo <= largest * to_m <= hi:
            return to_m, f"native size, file in {unit} ({largest * to_m:.3f} m)"
    target = lo + size_u * (hi - lo) if size_u is not None else float(np.clip(largest, lo, hi))
    return target / largest, (f"rescaled: largest dimension {largest:.4g} (file units) -> "
                              f"{target:.3f} m (range {lo:.2f}-{hi:.2f} m)")


def load_mesh_instance(
    path,
    category: str,
    size_m: float | None = None,
    size_axis: str = "height",
    up_axis: str = "z",
    grid_pitch_m: float = 0.002,
    piece_pitch_m: float = 0.003,
    *,
    size_u: float | None = None,
    max_fill_fraction: float = MAX_FILL_FRACTION,
) -> MeshInstance:
    """Load a mesh file (OBJ, STL, PLY) as an object instance of `category`.

    Repair before the watertight test: vertices at the same position are welded (texture and
    normal seams keep them split in the file), degenerate and duplicate triangles are dropped,
    and holes whose caps total at most `max_fill_fraction` of the surface area are closed.

    Args:
      path: mesh file.
      category: one of CATEGORIES (used by tasks and demonstrators).
      size_m: None (default): size by `metric_scale` (native size when it lies in the category's
        range, else the largest dimension scaled into it; proportions always kept). Else the
        target size in metres along `size_axis`.
      size_axis: with size_m: "height" (extent along up), "diameter" (largest horizontal extent)
        or "max_extent" (largest extent of the bounding box).
      up_axis: which file axis points up: "x", "y", "z", "-x", "-y", "-z".
      grid_pitch_m: voxel size of the occupancy / sdf grid, metres.
      piece_pitch_m: voxel size of the box collision pieces, metres.
      size_u: with size_m None: quantile in [0, 1] of the size drawn when rescaling is needed.
      max_fill_fraction: largest total area of hole caps, as a fraction of the mesh's area, that
        is filled automatically (a larger opening is a missing part, e.g. a cup modelled as a
        single sheet, and raises).

    Returns:
      MeshInstance.

    Raises:
      ValueError: bad arguments, a missing, unreadable or empty file, or a mesh that is open,
        non-manifold or degenerate (each with its own message saying what to try).
    """
    if category not in CATEGORIES:
        raise ValueError(f"unknown category {category!r}; use one of {CATEGORIES}")
    if size_axis not in _SIZE_AXES:
        raise ValueError(f"size_axis must be one of {_SIZE_AXES}, got {size_axis!r}")
    if up_axis not in _UP_AXES:
        raise ValueError(f"up_axis must be one of {_UP_AXES}, got {up_axis!r}")
    if not ((size_m is None or size_m > 0) and grid_pitch_m > 0 and piece_pitch_m > 0):
        raise ValueError("size_m, grid_pitch_m and piece_pitch_m must be positive")
    import trimesh

    name = os.path.basename(str(path))
    m = repair_mesh(read_mesh(path), path, max_fill_fraction)

    v = m.vertices @ _up_rotation(up_axis).T
    ext = v.max(0) - v.min(0)
    if size_m is None:
        try:
            scale, sizing = metric_scale(ext, category, size_u)
        except ValueError as err:
            raise ValueError(f"mesh {path!s}: {err}") from err
    else:
        current = {"height": ext[2], "diameter": max(ext[0], ext[1]), "max_extent": ext.max()}
        if current[size_axis] <= 0:
            raise ValueError(f"mesh {path!s} has zero {size_axis}; check up_axis")
        scale = float(size_m / current[size_axis])
        sizing = f"{size_axis} set to {size_m:.3f} m"
    v = v * scale
    z0 = v[:, 2].min()
    height = v[:, 2].max() - z0
    foot = v[v[:, 2] <= z0 + 0.05 * height]
    centre_xy = 0.5 * (foot[:, :2].min(0) + foot[:, :2].max(0))
    v = v - np.array([centre_xy[0], centre_xy[1], z0])
    # process=False: the topology was repaired above, and merging again at trimesh's absolute
    # tolerance after rescaling could collapse small edges.
    mesh = trimesh.Trimesh(v, m.faces, process=False)

    grid = voxel_grid(mesh, grid_pitch_m)
    pieces = box_pieces(mesh, piece_pitch_m)
    return MeshInstance(name=name, category=category, mesh=mesh, grid=grid, pieces=pieces,
                        scale=scale, sizing=sizing)


def _fill_holes(m):
    """Closes each boundary loop with a fan of triangles around its centroid (a new vertex).

    Written here because trimesh.repair.fill_holes needs networkx. Loops through non-manifold
    vertices are left open (the caller then raises).

    Returns:
      (mesh, cap_area): the mesh with its holes capped (unchanged when a loop is not simple)
      and the total area of the caps (file units^2).
    """
    import trimesh

    directed = m.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    key = np.sort(directed, axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    boundary = directed[counts[inverse.ravel()] == 1]
    if len(boundary) == 0:
        return m, 0.0
    nxt = {}
    for a, b in boundary:
        if a in nxt:  # two boundary edges leave one vertex: not a simple hole
            return m, 0.0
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
                return m, 0.0
            v = nxt[v]
        if v != start:
            return m, 0.0
        centre = m.vertices[loop].mean(axis=0)
        verts.append(centre[None])
        faces.append(
            np.array([[loop[(i + 1) % len(loop)], loop[i], n_v] for i in range(len(loop))])
        )
        n_v += 1
    v_all, caps = np.concatenate(verts), np.concatenate(faces[1:])
    cap_area = 0.5 * np.linalg.norm(
        np.cross(v_all[caps[:, 1]] - v_all[caps[:, 0]], v_all[caps[:, 2]] - v_all[caps[:, 0]]),
        axis=1).sum()
    return trimesh.Trimesh(v_all, np.concatenate(faces), process=False), float(cap_area)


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


def greedy_boxes(occ: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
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
    for a, b in greedy_boxes(occ):
        box_lo, box_hi = lo + a * pitch_m, lo + b * pitch_m
        pieces.append(
            CollisionPiece(
                "box", 0.5 * (box_lo + box_hi), np.array([1.0, 0, 0, 0]), 0.5 * (box_hi - box_lo)
            )
        )
    return pieces
