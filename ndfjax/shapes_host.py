"""Host-side geometry of the v1 shape family (NumPy float64, no JAX tracing): meshes, volume,
MuJoCo collision pieces, point-in-piece tests and the semantic frames of a scripted demonstrator.

Split from `ndfjax.shapes` (which keeps the parameters, the sampling and the jittable SDF) as
`shapes_rich_host` is split from `shapes_rich`. The public names are also reachable as
`shapes.mesh`, `shapes.volume`, `shapes.collision_pieces`, `shapes.point_in_piece`,
`shapes.points_in_pieces` and `shapes.semantic_frames`; rich-family parameters are handed to
`shapes_rich_host`. Meshes need manifold3d and trimesh (imported when first used).
"""

from __future__ import annotations

import jax
import numpy as np

from ndfjax import se3
from ndfjax.shapes import (
    _AXIS_EPS,
    MAX_CHORD_ERROR_M,
    CollisionPiece,
    ShapeParams,
    _cavity_polygon,
    _handle_centreline,
    _handle_frame,
    _handle_hole,
    _inner_wall,
    _is_rich,
    _outer_wall,
    _polygon_sdf,
    category_name,
)


def _segments_for(radius: float, degrees: float = 360.0) -> int:
    """Revolve segment count whose chord error at `radius` stays below MAX_CHORD_ERROR_M."""
    half = np.arccos(max(1.0 - MAX_CHORD_ERROR_M / max(radius, 1e-6), -1.0))
    return int(max(8, np.ceil(np.deg2rad(degrees) / (2 * half))))


def _to_trimesh(manifold):
    import trimesh

    m = manifold.to_mesh()
    return trimesh.Trimesh(
        np.asarray(m.vert_properties)[:, :3], np.asarray(m.tri_verts), process=True
    )


def _ccw(poly: np.ndarray) -> np.ndarray:
    x, y = poly[:, 0], poly[:, 1]
    area = 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)
    return poly if area > 0 else poly[::-1]


def _handle_manifold(params: ShapeParams):
    import manifold3d

    p = jax.tree.map(lambda x: np.asarray(x, np.float64), params)
    sa, sb = p.handle_semi_axes
    rm, phi, sz = float(p.handle_major_radius), float(p.handle_half_angle), float(p.handle_scale)
    n_sec = _segments_for(max(sa, sb))
    t = np.linspace(0, 2 * np.pi, n_sec, endpoint=False)
    ellipse = np.stack([rm + sa * np.cos(t), sb * np.sin(t)], -1)
    cs = manifold3d.CrossSection([_ccw(ellipse)])
    deg = float(np.rad2deg(2 * phi))
    # Revolve about the cross-section's y axis (becomes z, the handle's y direction), from +x.
    tube = manifold3d.Manifold.revolve(cs, _segments_for((rm + sa) * max(1.0, sz), 360.0), deg)
    tube = tube.rotate((0.0, 0.0, -float(np.rad2deg(phi))))  # span [-phi, phi] about +x
    origin, e_out, e_up = _handle_frame(np, p)
    # tube (X, Y, Z) = (u relative to arc centre, w before scaling, -y): object = A @ . + b.
    A = np.stack([e_out, sz * e_up, np.array([0.0, -1.0, 0.0])], axis=1)
    b = origin - rm * np.cos(phi) * e_out
    return tube.transform(np.concatenate([A, b[:, None]], axis=1))


def _body_manifold(params: ShapeParams):
    import manifold3d

    n = int(params.n_vertices)
    poly = np.asarray(params.profile[:n], np.float64)
    cs = manifold3d.CrossSection([_ccw(poly)])
    return manifold3d.Manifold.revolve(cs, _segments_for(float(poly[:, 0].max())))


def mesh(params: ShapeParams):
    """Watertight trimesh.Trimesh of the object in its frame (metres), via manifold3d.

    Chord error of the tessellation is below MAX_CHORD_ERROR_M (0.2 mm).
    """
    if _is_rich(params):
        from ndfjax import shapes_rich_host

        return shapes_rich_host.mesh(params)
    body = _body_manifold(params)
    if float(params.has_handle) > 0.5:
        body = body + _handle_manifold(params)
    out = _to_trimesh(body)
    if not out.is_watertight:
        raise RuntimeError("shapes.mesh: manifold3d returned a non-watertight mesh (a bug)")
    return out


def volume(params: ShapeParams) -> float:
    """Volume in cubic metres (from the mesh), for mass = density * volume."""
    return float(mesh(params).volume)


# ----------------------------------------------------------------------------------------------
# Collision pieces

_SECTORS = {"mug": 16, "bowl": 16, "bottle": 24}  # angular sectors of the pieces, per category
# A ring of wedges spans wall levels whose inner surface stays this close to the ring's chord: the
# most a piece cuts into the cavity (mug, bowl).
RING_TOL_M = {"mug": 1.0e-3, "bowl": 1.5e-3}
_HANDLE_CAPSULES = 8
_CAPSULE_EXTRA_M = 1.5e-3  # capsule radius may exceed the tube's in-plane half-thickness by this


def _mesh_piece(vertices) -> CollisionPiece:
    return CollisionPiece(
        "mesh",
        np.zeros(3),
        np.array([1.0, 0.0, 0.0, 0.0]),
        np.zeros(3),
        np.asarray(vertices, np.float64),
    )


def _revolved_points(rz: np.ndarray, theta0: float, theta1: float, n_sectors: int) -> np.ndarray:
    """(r, z) points placed at the two sector angles; radii enlarged so chords cover the arc."""
    grow = 1.0 / np.cos(np.pi / n_sectors)
    out = []
    for r, z in rz:
        if r < _AXIS_EPS:
            out.append((0.0, 0.0, z))
            continue
        for th in (theta0, theta1):
            out.append((r * grow * np.cos(th), r * grow * np.sin(th), z))
    return np.unique(np.round(np.asarray(out), 12), axis=0)


def _adaptive_rings(inner: np.ndarray, tol: float) -> list[tuple[int, int]]:
    """Group wall levels into rings whose inner polyline stays within `tol` of its chord."""
    rings, j0, m = [], 0, len(inner)
    while j0 < m - 1:
        j1 = j0 + 1
        while j1 + 1 < m:
            a, b = inner[j0], inner[j1 + 1]
            e = (b - a) / np.linalg.norm(b - a)
            w = inner[j0 + 1 : j1 + 1] - a
            if np.max(np.abs(w[:, 0] * e[1] - w[:, 1] * e[0])) > tol:
                break
            j1 += 1
        rings.append((j0, j1))
        j0 = j1
    return rings


def _hollow_pieces(params, n_sectors, ring_tol):
    outer, inner = _outer_wall(params), _inner_wall(params)
    pieces = []
    th = np.linspace(0, 2 * np.pi, n_sectors + 1)
    for j0, j1 in _adaptive_rings(inner, ring_tol):
        for k in range(n_sectors):
            # Inner points also sit at r / cos(pi / K): the chords then stay out of the cavity
            # (a strip of at most r (1 / cos(pi / K) - 1) next to the inner surface is left out).
            verts = _revolved_points(
                np.concatenate([outer[j0 : j1 + 1], inner[j0 : j1 + 1]]),
                th[k],
                th[k + 1],
                n_sectors,
            )
            pieces.append(_mesh_piece(verts))
    s = int(params.wall_start)
    n = int(params.n_vertices)
    prof = np.asarray(params.profile[:n], np.float64)
    bottom_rz = np.concatenate([prof[: s + 1], inner[:1], prof[n - 1 : n]])
    pieces.append(_mesh_piece(_ring_points(bottom_rz, n_sectors)))
    return pieces


def _ring_points(rz: np.ndarray, n_sectors: int) -> np.ndarray:
    """Full revolution of (r, z) points as n_sectors-gons circumscribing the circles."""
    grow = 1.0 / np.cos(np.pi / n_sectors)
    th = np.linspace(0, 2 * np.pi, n_sectors, endpoint=False)
    out = []
    for r, z in rz:
        if r < _AXIS_EPS:
            out.append(np.array([[0.0, 0.0, z]]))
        else:
            out.append(
                np.stack([r * grow * np.cos(th), r * grow * np.sin(th), np.full_like(th, z)], -1)
            )
    return np.concatenate(out)


def _convex_rz(poly: np.ndarray) -> bool:
    d = np.roll(poly, -1, axis=0) - poly
    cross = d[:, 0] * np.roll(d, -1, axis=0)[:, 1] - d[:, 1] * np.roll(d, -1, axis=0)[:, 0]
    return bool(np.all(cross >= -1e-12))


def _solid_pieces(params, n_sectors):
    """A closed revolved solid as frustum-like convex pieces (greedy over the outer chain)."""
    n = int(params.n_vertices)
    prof = np.asarray(params.profile[:n], np.float64)
    chain = prof[1 : n - 1]  # outer boundary from the bottom to the top (axis ends excluded)
    pieces, i = [], 0
    while i < len(chain) - 1:
        j = i + 1
        while j + 1 < len(chain):
            cand = np.concatenate(
                [[(0.0, chain[i, 1])], chain[i : j + 2], [(0.0, chain[j + 1, 1])]]
            )
            if not _convex_rz(_dedupe(cand)):
                break
            j += 1
        z0, z1 = chain[i, 1], chain[j, 1]
        rz = np.concatenate([[(0.0, z0)], chain[i : j + 1], [(0.0, z1)]])
        if i == 0:
            rz = np.concatenate([prof[:1], rz])
        pieces.append(_mesh_piece(_ring_points(rz, n_sectors)))
        i = j
    return pieces


def _dedupe(poly):
    keep = np.ones(len(poly), bool)
    keep[1:] = np.linalg.norm(np.diff(poly, axis=0), axis=1) > 1e-12
    if np.linalg.norm(poly[0] - poly[-1]) < 1e-12:
        keep[-1] = False
    return poly[keep]


def _quat_z_to(d: np.ndarray) -> np.ndarray:
    """Quaternion (w, x, y, z) rotating +z onto the unit vector d."""
    z = np.array([0.0, 0.0, 1.0])
    c = float(np.dot(z, d))
    if c < -1 + 1e-12:
        return np.array([0.0, 1.0, 0.0, 0.0])
    axis = np.cross(z, d)
    q = np.array([1.0 + c, *axis])
    return q / np.linalg.norm(q)


def _handle_pieces(params):
    p = jax.tree.map(lambda x: np.asarray(x, np.float64), params)
    sa, sb, sz = float(p.handle_semi_axes[0]), float(p.handle_semi_axes[1]), float(p.handle_scale)
    phi = float(p.handle_half_angle)
    cav = _cavity_polygon(params)
    ang = np.linspace(-phi, phi, 401)
    cl, _ = _handle_centreline(params, ang=ang)
    a_loc = sa * np.hypot(np.cos(ang), sz * np.sin(ang))
    r_cap = np.minimum(np.maximum(a_loc, sb), a_loc + _CAPSULE_EXTRA_M)
    q = np.stack([np.hypot(cl[:, 0], cl[:, 1]), cl[:, 2]], -1)
    d_cav = _polygon_sdf(np, cav, q, skip_axis=False)
    ok = d_cav >= r_cap + 5e-4  # a capsule end here keeps out of the cavity
    i0 = int(np.argmax(ok))
    i1 = len(ok) - 1 - int(np.argmax(ok[::-1]))
    knots = np.linspace(ang[i0], ang[i1], _HANDLE_CAPSULES + 1)
    pts, _ = _handle_centreline(params, ang=knots)
    a_k = sa * np.hypot(np.cos(knots), sz * np.sin(knots))
    pieces = []
    for k in range(_HANDLE_CAPSULES):
        a, b = pts[k], pts[k + 1]
        al = min(a_k[k], a_k[k + 1])
        radius = min(max(al, sb), al + _CAPSULE_EXTRA_M)
        seg = b - a
        half = 0.5 * float(np.linalg.norm(seg))
        pieces.append(
            CollisionPiece(
                "capsule",
                0.5 * (a + b),
                _quat_z_to(seg / (2 * half)),
                np.array([radius, half, 0.0]),
            )
        )
    return pieces


def collision_pieces(params: ShapeParams) -> list[CollisionPiece]:
    """Convex pieces (object frame) whose union approximates the object, keeping its concavities.

    Mug: 1-3 rings x 16 wall wedges ("mesh"), a bottom plate ("mesh"), 8 handle capsules trimmed
    so that they keep out of the cavity (at most 57 pieces). Bowl: 2-4 rings x 16 wedges following
    the curved wall, and a bottom plate that also fills a foot ring's recess (at most 65 pieces).
    Bottle: frustum-like convex "mesh" pieces between the profile's concave corners (body and
    shoulder, neck, lip). Wedge vertices sit at r / cos(pi / K), so the wedges cover the outer
    surface (reaching at most r (1 / cos(pi / K) - 1) beyond it, 0.9 mm for a 4.5 cm mug) and
    their inner faces keep out of the cavity except for the ring tolerance RING_TOL_M; a strip of
    at most r (1 / cos(pi / K) - 1) next to the inner surface is not covered. Handle capsules have
    radius min(max(a, b), a + 1.5 mm) for in-plane half-thickness a and half-width b.
    """
    if _is_rich(params):
        from ndfjax import shapes_rich_host

        return shapes_rich_host.collision_pieces(params)
    cat = category_name(params)
    if not is_hollow(params):
        return _solid_pieces(params, _SECTORS[cat])
    pieces = _hollow_pieces(params, _SECTORS[cat], RING_TOL_M[cat])
    return pieces + (_handle_pieces(params) if has_handle(params) else [])


def point_in_piece(piece: CollisionPiece, points_obj: np.ndarray, tol: float = 0.0) -> np.ndarray:
    """(N,) bool: which points (N, 3), object frame, lie inside the piece (grown by tol metres)."""
    pts = np.asarray(points_obj, np.float64).reshape(-1, 3)
    local = (pts - piece.pos) @ se3.quat_to_mat(piece.quat, xp=np)  # R^T (p - pos), row form
    if piece.kind == "box":
        return np.all(np.abs(local) <= np.asarray(piece.size) + tol, axis=-1)
    if piece.kind == "sphere":
        return np.linalg.norm(local, axis=-1) <= piece.size[0] + tol
    if piece.kind == "capsule":
        r, h = piece.size[0], piece.size[1]
        zc = np.clip(local[:, 2], -h, h)
        return np.hypot(np.hypot(local[:, 0], local[:, 1]), local[:, 2] - zc) <= r + tol
    if piece.kind == "mesh":
        from scipy.spatial import ConvexHull

        eq = ConvexHull(piece.vertices).equations  # (F, 4): normal . x + offset <= 0 inside
        return np.all(local @ eq[:, :3].T + eq[:, 3] <= tol, axis=-1)
    raise ValueError(f"unknown collision piece kind {piece.kind!r}")


def points_in_pieces(pieces, points_obj: np.ndarray, tol: float = 0.0) -> np.ndarray:
    """(N,) bool: inside at least one piece."""
    pts = np.asarray(points_obj, np.float64).reshape(-1, 3)
    inside = np.zeros(len(pts), bool)
    for piece in pieces:
        inside |= point_in_piece(piece, pts, tol)
    return inside


# ----------------------------------------------------------------------------------------------
# Semantic frames


def is_hollow(params) -> bool:
    """A walled shape (mug, bowl: paired outer/inner wall levels), not a solid (bottle)."""
    return int(params.n_wall) > 0


def has_handle(params) -> bool:
    return float(params.has_handle) > 0.5


def handle_hole_frames(hole: dict) -> dict:
    """The handle-hole entries of `semantic_frames` from a hole description (centre, outward
    direction e_out, depth, height, clearance; both families): T_obj_handle (x out of the
    hole, z along the hole's axis = object y), handle_hole_size, handle_hole_clearance."""
    z_ax = np.array([0.0, 1.0, 0.0])
    x_ax = hole["e_out"]
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x_ax, np.cross(z_ax, x_ax), z_ax, hole["centre"]
    return {"T_obj_handle": T, "handle_hole_size": np.array([hole["depth"], hole["height"]]),
            "handle_hole_clearance": np.float64(hole["clearance"])}


def semantic_frames(params: ShapeParams) -> dict:
    """Named points, sizes and frames (object frame, metres) for a scripted demonstrator.

    mug:
      rim_center (3,): centre of the rim's top plane. rim_radius (): outer rim radius.
      rim_inner_radius (): inner rim radius. rim_grasp_point (3,): rim top at mid-wall,
      opposite the handle (-x). rim_grasp_point_side (3,): the same beside the handle (+y).
      T_obj_handle (4, 4): origin at the hole centre, z = hole axis (the direction a peg passes
      through, +y), x = out of the wall in the handle plane, y = z cross x.
      handle_hole_size (2,): free extent of the hole along the handle x and the chord direction.
      handle_hole_clearance (): distance from the hole centre to the nearest surface.
      handle_grasp_point (3,): the handle centreline's outermost point.
      height (): total height.
    bowl:
      rim_center (3,), rim_height (), rim_radius () (outer), rim_inner_radius (),
      bottom_center (3,): centre of the inner floor. bottom_inner_z (), height ().
    bottle:
      top_center (3,), top_height (), neck_radius (), neck_bottom_height (), neck_top_height (),
      lip_radius (), body_radius (), shoulder_height () (where the body ends and the shoulder
      starts), grasp_point_body (3,) (axis at mid body height), grasp_point_neck (3,).
    Rich-family params get the same keys (`shapes_rich_host.semantic_frames`).
    """
    if _is_rich(params):
        from ndfjax import shapes_rich_host

        return shapes_rich_host.semantic_frames(params)
    prof = np.asarray(params.profile[: int(params.n_vertices)], np.float64)
    height = float(prof[:, 1].max())
    out = {"height": np.float64(height)}
    if is_hollow(params):
        outer, inner = _outer_wall(params), _inner_wall(params)
        rim_z = float(max(outer[-1, 1], inner[-1, 1]))
        r_o, r_i = float(outer[-1, 0]), float(inner[-1, 0])
        out.update(
            rim_center=np.array([0.0, 0.0, rim_z]),
            rim_radius=np.float64(r_o),
            rim_inner_radius=np.float64(r_i),
        )
        r_mid = 0.5 * (r_o + r_i)
        if has_handle(params):
            out["rim_grasp_point"] = np.array([-r_mid, 0.0, rim_z])
            out["rim_grasp_point_side"] = np.array([0.0, r_mid, rim_z])
            hole = _handle_hole(params)
            out.update(handle_hole_frames(hole))
            out["handle_grasp_point"] = _handle_centreline(params, ang=np.array([0.0]))[0][0]
        else:
            z_floor = float(inner[0, 1])
            out.update(
                rim_height=np.float64(rim_z),
                bottom_center=np.array([0.0, 0.0, z_floor]),
                bottom_inner_z=np.float64(z_floor),
            )
        return out
    # bottle: vertex layout of bottle_params, counted from the top.
    lip_r = float(prof[-3, 0])
    neck_top_z = float(prof[-5, 1])
    neck_r = float(prof[-5, 0])
    neck_bottom_z = float(prof[-6, 1])
    body_r = float(prof[:, 0].max())
    shoulder_z = float(prof[prof[:, 0] >= body_r - 1e-9, 1].max())
    out.update(
        top_center=np.array([0.0, 0.0, height]),
        top_height=np.float64(height),
        neck_radius=np.float64(neck_r),
        neck_bottom_height=np.float64(neck_bottom_z),
        neck_top_height=np.float64(neck_top_z),
        lip_radius=np.float64(lip_r),
        body_radius=np.float64(body_r),
        shoulder_height=np.float64(shoulder_z),
        grasp_point_body=np.array([0.0, 0.0, 0.5 * shoulder_z]),
        grasp_point_neck=np.array([0.0, 0.0, 0.5 * (neck_bottom_z + neck_top_z)]),
    )
    return out


# Keypoints for point transfer (experiments.point_transfer): semantic points whose true position
# on every instance follows from its semantic frames (either family).
TRANSFER_KEYPOINTS = {
    # handle: the handle centreline's outermost point; handle_hole: the hole's centre (where the
    # rack's peg passes); rim: rim top at mid-wall opposite the handle; base: centre of the bottom.
    "mug": ("handle", "handle_hole", "rim", "base"),
    # rim: rim top at mid-wall (any azimuth: the bowl is a solid of revolution); rim_center: the
    # centre of the rim's plane (free space); floor: centre of the inner floor; base: as above.
    "bowl": ("rim", "rim_center", "floor", "base"),
    # top: centre of the opening; neck: axis at mid-neck; body: axis at mid-body (inside);
    # base: centre of the bottom.
    "bottle": ("top", "neck", "body", "base"),
}
# Keypoints defined only up to a rotation about the object's axis: their error is the distance
# to the circle of all equivalent points, not to one of them.
AXIAL_KEYPOINTS = {("bowl", "rim")}


def keypoint_from_frames(category: str, name: str, frames: dict) -> np.ndarray:
    """Keypoint `name` of a `category` instance (object frame, m) from its `semantic_frames`."""
    table = {
        ("mug", "handle"): lambda f: f["handle_grasp_point"],
        ("mug", "handle_hole"): lambda f: f["T_obj_handle"][:3, 3],
        ("mug", "rim"): lambda f: f["rim_grasp_point"],
        ("bowl", "rim"): lambda f: np.array(
            [0.5 * (f["rim_radius"] + f["rim_inner_radius"]), 0.0, f["rim_center"][2]]
        ),
        ("bowl", "rim_center"): lambda f: f["rim_center"],
        ("bowl", "floor"): lambda f: f["bottom_center"],
        ("bottle", "top"): lambda f: f["top_center"],
        ("bottle", "neck"): lambda f: f["grasp_point_neck"],
        ("bottle", "body"): lambda f: f["grasp_point_body"],
    }
    if name == "base":  # the object frame's origin is the centre of the bottom (ndfjax.shapes)
        return np.zeros(3)
    if (category, name) not in table:
        raise ValueError(
            f"no keypoint {name!r} for category {category!r}; "
            f"choose from {TRANSFER_KEYPOINTS.get(category)}"
        )
    return np.asarray(table[(category, name)](frames), np.float64)
