"""Host side of the rich family (`shapes_rich.py`): watertight meshes, collision pieces, frames.

Mesh: the body is meshed directly as rings of the swept profile (one ring per profile vertex:
the boundary of core(z) grown by rho, with corner arcs fine enough for a chord error below
shapes.MAX_CHORD_ERROR_M; the axis vertices become fan centres), the handle as convex hulls of
its prisms and pucks (manifold3d `hull_points`); manifold3d unions them (exact, watertight), then
the (x, y) scale is applied. Vertices lie on the SDF's zero set, so mesh containment and the SDF's
sign disagree only within the tessellation error (0.2 mm) of the surface.

Collision pieces (convex, MuJoCo "mesh" geoms, object frame): hollow bodies as wedges between
the outer and inner wall over sectors of the cross-section (corner arcs in sectors of at most
2 pi / 16, each flat side one sector; the points at the sector ends pushed out so that the
wedges' chords stay out of the cavity and cover the outer surface), grouped into rings of wall
levels as in `shapes.collision_pieces`, plus a bottom plate; solid bodies (bottles) as hulls of
ring points between the profile's concave corners; each handle segment as the hull of its prism
and the pucks at its ends.
"""

from __future__ import annotations

import jax
import numpy as np

from ndfjax import shapes as _v1
from ndfjax import shapes_host as _v1_host
from ndfjax import shapes_rich as rich

_SECTORS = 16  # wedges per full turn (v1 uses 16 for mugs and bowls)
_PUCK_SEGMENTS = 24
_CORNER_SEGMENTS = 4  # per quarter of the handle cross-section's rounded corner


def _p64(params):
    return jax.tree.map(lambda x: np.asarray(x, np.float64), params)


def _core_np(params, z):
    return rich._core_at(np, _p64(params), np.atleast_1d(np.asarray(z, np.float64)))


def _has_core(params) -> bool:
    return bool(np.any(np.asarray(params.core_half) > 0))


def _profile(params) -> np.ndarray:
    return np.asarray(params.profile[: int(params.n_vertices)], np.float64)


def _ring_count(params) -> int:
    """Points per quarter turn so that corner arcs of the largest rho keep the chord error."""
    r = float(np.max(_profile(params)[:, 0])) * float(np.max(np.asarray(params.scale_xy)))
    return int(np.ceil(_v1_host._segments_for(r) / 4))


def _ring_xy(rho: float, core: np.ndarray, m: int, grow: float = 1.0) -> np.ndarray:
    """(4 (m + 1), 2) or (4 m, 2) boundary points of core grown by rho, counter-clockwise."""
    if np.all(core <= 0):
        th = np.linspace(0, 2 * np.pi, 4 * m, endpoint=False)
        return rho * grow * np.stack([np.cos(th), np.sin(th)], -1)
    out = []
    for k, (sx, sy) in enumerate(((1, 1), (-1, 1), (-1, -1), (1, -1))):
        th = np.linspace(k * np.pi / 2, (k + 1) * np.pi / 2, m + 1)
        centre = np.array([sx * core[0], sy * core[1]])
        out.append(centre + rho * grow * np.stack([np.cos(th), np.sin(th)], -1))
    return np.concatenate(out)


def body_mesh_arrays(params) -> tuple[np.ndarray, np.ndarray]:
    """Pre-scale vertices (V, 3) and outward triangles (F, 3) of the swept body."""
    prof = _profile(params)
    m = _ring_count(params)
    verts, rings = [], []
    for rho, z in prof:
        if rho < 1e-9:
            rings.append(None)
            continue
        xy = _ring_xy(rho, _core_np(params, z)[0], m)
        rings.append(np.arange(len(verts), len(verts) + len(xy)))
        verts.extend(np.column_stack([xy, np.full(len(xy), z)]))
    n_ring = len(next(r for r in rings if r is not None))
    for i, r in enumerate(rings):
        if r is None:  # an axis vertex: one fan centre
            rings[i] = np.full(n_ring, len(verts))
            verts.append(np.array([0.0, 0.0, prof[i, 1]]))
    faces = []
    n = len(prof)
    for i in range(n - 1):  # edge n-1 -> 0 lies on the axis: not surface
        a, b = rings[i], rings[i + 1]
        a1, b1 = np.roll(a, -1), np.roll(b, -1)
        faces.append(np.stack([a, a1, b1], -1))
        faces.append(np.stack([a, b1, b], -1))
    faces = np.concatenate(faces)
    faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2])
                  & (faces[:, 0] != faces[:, 2])]
    verts = np.asarray(verts)
    # Orientation: outward iff the signed volume is positive.
    v0, v1, v2 = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    if np.sum(np.einsum("ij,ij->i", v0, np.cross(v1, v2))) < 0:
        faces = faces[:, ::-1]
    return verts, faces


def _cross_section(params, grow: float = 1.0) -> np.ndarray:
    """(K, 2) rounded-rectangle cross-section (v, y) of the handle, counter-clockwise."""
    a, b = (float(x) for x in np.asarray(params.handle_half, np.float64))
    rc = float(params.handle_round)
    pts = []
    for k, (sx, sy) in enumerate(((1, 1), (-1, 1), (-1, -1), (1, -1))):
        th = np.linspace(k * np.pi / 2, (k + 1) * np.pi / 2, _CORNER_SEGMENTS + 1)
        c = np.array([sx * (a - rc), sy * (b - rc)])
        pts.append(c + rc * grow * np.stack([np.cos(th), np.sin(th)], -1))
    return np.unique(np.round(np.concatenate(pts), 12), axis=0)


def handle_pieces_points(params, grow: float = 1.0) -> tuple[list, list]:
    """Pre-scale point clouds whose hulls are the handle's prisms and pucks.

    Returns:
      (prisms, pucks): prisms[i] (2K, 3) for segment i; pucks[j] for interior point j + 1.
    """
    path = np.asarray(params.handle_path[: int(params.handle_n)], np.float64)
    cs = _cross_section(params, grow)
    prisms = []
    for a, b in zip(path[:-1], path[1:], strict=True):
        e = (b - a) / np.linalg.norm(b - a)
        nrm = np.array([-e[1], e[0]])
        pts = []
        for end in (a, b):
            xz = end[None] + cs[:, :1] * nrm[None]
            pts.append(np.column_stack([xz[:, 0], cs[:, 1], xz[:, 1]]))
        prisms.append(np.concatenate(pts))
    ang = np.linspace(0, 2 * np.pi, _PUCK_SEGMENTS, endpoint=False)
    g = 1.0 / np.cos(np.pi / _PUCK_SEGMENTS) if grow > 1.0 else 1.0
    half = cs[cs[:, 0] >= -1e-12]  # rho >= 0 half of the cross-section
    pucks = []
    for v in path[1:-1]:
        rho, y = half[:, 0] * g, half[:, 1]
        x = v[0] + rho[:, None] * np.cos(ang)[None]
        z = v[1] + rho[:, None] * np.sin(ang)[None]
        pucks.append(np.column_stack([x.ravel(), np.repeat(y, len(ang)), z.ravel()]))
    return prisms, pucks


def mesh(params):
    """Watertight trimesh.Trimesh of a rich object in its frame (metres), via manifold3d."""
    import manifold3d
    import trimesh

    verts, faces = body_mesh_arrays(params)
    body = manifold3d.Manifold(
        manifold3d.Mesh(vert_properties=verts.astype(np.float32), tri_verts=faces.astype(np.uint32))
    )
    if body.is_empty():
        raise RuntimeError(f"shapes_rich_host.mesh: body mesh not manifold ({body.status()})")
    parts = [body]
    if float(params.has_handle) > 0.5:
        prisms, pucks = handle_pieces_points(params)
        parts += [manifold3d.Manifold.hull_points(p.astype(np.float64)) for p in prisms + pucks]
    solid = manifold3d.Manifold.batch_boolean(parts, manifold3d.OpType.Add)
    sx, sy = (float(s) for s in np.asarray(params.scale_xy))
    solid = solid.scale((sx, sy, 1.0))
    m = solid.to_mesh()
    # process=False: trimesh's vertex merging could join distinct nearby vertices of the union.
    out = trimesh.Trimesh(np.asarray(m.vert_properties)[:, :3], np.asarray(m.tri_verts),
                          process=False)
    if not out.is_watertight or out.volume <= 0:
        raise RuntimeError("shapes_rich_host.mesh: manifold3d gave a non-watertight mesh (a bug)")
    return out


# ----------------------------------------------------------------------------------------------
# Collision pieces


def _sectors(core: np.ndarray) -> list[tuple]:
    """Sector ends [(centre_a, theta_a, centre_b, theta_b, grow)] of a (rounded) cross-section."""
    out = []
    has = bool(np.all(core > 0))
    per_quarter = _SECTORS // 4
    signs = ((1, 1), (-1, 1), (-1, -1), (1, -1))
    for k, (sx, sy) in enumerate(signs):
        c = np.array([sx * core[0], sy * core[1]]) if has else np.zeros(2)
        th = np.linspace(k * np.pi / 2, (k + 1) * np.pi / 2, per_quarter + 1)
        g = 1.0 / np.cos(np.pi / _SECTORS)
        out += [(c, th[j], c, th[j + 1], g) for j in range(per_quarter)]
        if has:  # the flat side to the next corner
            nx, ny = signs[(k + 1) % 4]
            out.append((c, th[-1], np.array([nx * core[0], ny * core[1]]), th[-1], 1.0))
    return out


def _sector_points(rz: np.ndarray, sector) -> np.ndarray:
    """Points of (rho, z) levels at a sector's two ends (hollow bodies have a constant core)."""
    ca, ta, cb, tb, g = sector
    pts = []
    for rho, z in rz:
        for c, t in ((ca, ta), (cb, tb)):
            pts.append((*(c + rho * g * np.array([np.cos(t), np.sin(t)])), z))
    return np.asarray(pts)


def _full_ring_points(rz: np.ndarray, params) -> np.ndarray:
    out = []
    for rho, z in rz:
        core = _core_np(params, z)[0]
        if rho < 1e-9 and np.all(core <= 0):
            out.append(np.array([[0.0, 0.0, z]]))
            continue
        xy = _ring_xy(rho, core, _SECTORS // 4, grow=1.0 / np.cos(np.pi / _SECTORS))
        out.append(np.column_stack([xy, np.full(len(xy), z)]))
    return np.concatenate(out)


def _scaled(params, pts: np.ndarray) -> np.ndarray:
    s = np.asarray(params.scale_xy, np.float64)
    return np.asarray(pts) * np.array([s[0], s[1], 1.0])


def _hollow_pieces(params) -> list:
    outer, inner = rich.outer_wall(params), rich.inner_wall(params)
    rim = rich.rim_cap(params)
    tol = _v1_host.RING_TOL_M[_v1.category_name(params)]
    core = _core_np(params, 0.0)[0]
    rings = _v1_host._adaptive_rings(inner, tol)
    pieces = []
    for r_idx, (j0, j1) in enumerate(rings):
        rz = np.concatenate([outer[j0 : j1 + 1], inner[j0 : j1 + 1]])
        if r_idx == len(rings) - 1 and len(rim):
            rz = np.concatenate([rz, rim])
        for sec in _sectors(core):
            pieces.append(_v1_host._mesh_piece(_scaled(params, _sector_points(rz, sec))))
    s, prof = int(params.wall_start), _profile(params)
    bottom = np.concatenate([prof[: s + 1], inner[:1], prof[-1:]])
    pieces.append(_v1_host._mesh_piece(_scaled(params, _full_ring_points(bottom, params))))
    return pieces


def _solid_pieces(params) -> list:
    """Convex pieces of a solid body: greedy chunks of the outer chain with a convex (rho, z)
    polygon (as `shapes_host._solid_pieces`), each the hull of its circumscribed rings."""
    prof = _profile(params)
    chain = prof[1:-1]
    pieces, i = [], 0
    while i < len(chain) - 1:
        j = i + 1
        while j + 1 < len(chain):
            cand = np.concatenate(
                [[(0.0, chain[i, 1])], chain[i : j + 2], [(0.0, chain[j + 1, 1])]]
            )
            if not _v1_host._convex_rz(_v1_host._dedupe(cand)):
                break
            j += 1
        rz = np.concatenate([[(0.0, chain[i, 1])], chain[i : j + 1], [(0.0, chain[j, 1])]])
        if i == 0:
            rz = np.concatenate([prof[:1], rz])
        if j == len(chain) - 1:
            rz = np.concatenate([rz, prof[-1:]])
        pieces.append(_v1_host._mesh_piece(_scaled(params, _full_ring_points(rz, params))))
        i = j
    return pieces


def _handle_collision(params) -> list:
    prisms, pucks = handle_pieces_points(params, grow=1.0 + 1e-9)
    out = []
    for i, pr in enumerate(prisms):
        pts = [pr]
        if i >= 1:
            pts.append(pucks[i - 1])
        if i < len(pucks):
            pts.append(pucks[i])
        out.append(_v1_host._mesh_piece(_scaled(params, np.concatenate(pts))))
    return out


def collision_pieces(params) -> list:
    """Convex pieces (object frame) whose union covers the object and keeps its concavities."""
    if not _v1_host.is_hollow(params):
        return _solid_pieces(params)
    pieces = _hollow_pieces(params)
    if float(params.has_handle) > 0.5:
        pieces += _handle_collision(params)
    return pieces


# ----------------------------------------------------------------------------------------------
# Handle hole and semantic frames


def handle_path_obj(params) -> np.ndarray:
    """(n, 3) handle centreline points in the object frame (scaled; y = 0)."""
    path = np.asarray(params.handle_path[: int(params.handle_n)], np.float64)
    sx = float(np.asarray(params.scale_xy, np.float64)[0])
    return np.column_stack([path[:, 0] * sx, np.zeros(len(path)), path[:, 1]])


def _max_sdf_in_loop(params, loop_xz: np.ndarray, step: float, lo, hi):
    xs = np.arange(lo[0], hi[0] + step, step)
    zs = np.arange(lo[1], hi[1] + step, step)
    gx, gz = np.meshgrid(xs, zs, indexing="ij")
    q = np.column_stack([gx.ravel(), gz.ravel()])
    inside = _v1._polygon_sdf(np, loop_xz, q, skip_axis=False) < 0
    if not inside.any():
        return None, -np.inf
    q = q[inside]
    d = rich.sdf_np(params, np.column_stack([q[:, 0], np.zeros(len(q)), q[:, 1]]))
    k = int(np.argmax(d))
    return q[k], float(d[k])


def handle_hole(params) -> dict:
    """Hole centre (the free point farthest from every surface inside the handle loop), its
    extents along the handle's out and chord axes, and its clearance (metres, object frame)."""
    path = handle_path_obj(params)
    xz = path[:, [0, 2]]
    chord = xz[-2] - xz[1]
    e_up2 = chord / np.linalg.norm(chord)
    e_up = np.array([e_up2[0], 0.0, e_up2[1]])
    e_out = np.array([e_up2[1], 0.0, -e_up2[0]])
    lo, hi = xz.min(axis=0), xz.max(axis=0)
    best, _ = _max_sdf_in_loop(params, xz, 1e-3, lo, hi)
    if best is None:
        return dict(centre=np.zeros(3), depth=0.0, height=0.0, clearance=-1.0, e_out=e_out,
                    e_up=e_up)
    best, clearance = _max_sdf_in_loop(params, xz, 2e-4, best - 1.2e-3, best + 1.2e-3)
    centre = np.array([best[0], 0.0, best[1]])
    runs = {}
    for name, axis in (("depth", e_out), ("height", e_up)):
        t = np.linspace(-0.06, 0.06, 481)  # 0.25 mm steps
        d = rich.sdf_np(params, centre[None] + t[:, None] * axis[None])
        a, b = _v1._free_run(d, 240)
        runs[name] = float(t[b] - t[a]) if d[240] > 0 else 0.0
    return dict(centre=centre, depth=runs["depth"], height=runs["height"],
                clearance=float(clearance), e_out=e_out, e_up=e_up)


def semantic_frames(params) -> dict:
    """Named points, sizes and frames (object frame, metres): the keys of
    `shapes.semantic_frames` for each category. Radii are along x (rim_radius,
    rim_inner_radius: the -x grasp side) or, for bottles, the largest horizontal half-extent
    (neck, lip, body: what a gripper must span)."""
    p = _p64(params)
    prof = _profile(params)
    height = float(prof[:, 1].max())
    sx, sy = float(p.scale_xy[0]), float(p.scale_xy[1])
    out = {"height": np.float64(height)}
    if _v1_host.is_hollow(params):
        outer, inner = rich.outer_wall(params), rich.inner_wall(params)
        cx, cy = _core_np(params, height)[0]
        rim_z = height
        r_o, r_i = float(outer[-1, 0]), float(inner[-1, 0])
        out.update(
            rim_center=np.array([0.0, 0.0, rim_z]),
            rim_radius=np.float64((r_o + cx) * sx),
            rim_inner_radius=np.float64((r_i + cx) * sx),
        )
        r_mid = 0.5 * (r_o + r_i)
        if _v1_host.has_handle(params):
            out["rim_grasp_point"] = np.array([-(r_mid + cx) * sx, 0.0, rim_z])
            out["rim_grasp_point_side"] = np.array([0.0, (r_mid + cy) * sy, rim_z])
            hole = handle_hole(params)
            out.update(_v1_host.handle_hole_frames(hole))
            path = handle_path_obj(params)
            out["handle_grasp_point"] = path[int(np.argmax(path @ hole["e_out"]))]
        else:
            z_floor = float(inner[0, 1])
            out.update(
                rim_height=np.float64(rim_z),
                bottom_center=np.array([0.0, 0.0, z_floor]),
                bottom_inner_z=np.float64(z_floor),
            )
        return out
    nb, nt, r_neck, r_lip, r_body, z_sh = (float(v) for v in p.landmarks)
    s_max = max(sx, sy)
    out.update(
        top_center=np.array([0.0, 0.0, height]),
        top_height=np.float64(height),
        neck_radius=np.float64(r_neck * s_max),
        neck_bottom_height=np.float64(nb),
        neck_top_height=np.float64(nt),
        lip_radius=np.float64(r_lip * s_max),
        body_radius=np.float64(r_body * s_max),
        shoulder_height=np.float64(z_sh),
        grasp_point_body=np.array([0.0, 0.0, 0.5 * z_sh]),
        grasp_point_neck=np.array([0.0, 0.0, 0.5 * (nb + nt)]),
    )
    return out
