"""Procedural mugs, bowls and bottles: parameters, exact SDF in JAX, meshes, collision pieces.

Two families (FAMILIES): "v1", described below (the default; the shipped weights and every
recorded number use it), and "rich" (`shapes_rich.py`, many more kinds of each category; see
docs/TRAINING.md). `sample_params(category, seed, family="v1")` picks one; every other public
function (sdf, occupancy, sdf_np, bounding_box, mesh, volume, collision_pieces,
semantic_frames) takes either family's params and dispatches on their type (`family_of`).

Every object is a closed 2-D profile polygon in the (r, z) half-plane revolved about the object z
axis, plus (mugs only) a handle: a tube of elliptical cross-section swept along a circular arc in
the x-z plane, then scaled along the arc's chord. The same `ShapeParams` structure serves every
category, so batches of mixed categories stack with `stack_params` and vmap through `sdf`.

Object frame: origin at the centre of the bottom (z = 0 is the lowest point, the upright resting
plane), z up along the axis of revolution, the mug handle points along +x. Metres throughout.

Parameter distributions of `sample_params` (v1): see `ndfjax/shapes_sample.py`.

SDF accuracy: the revolved profile's SDF is exact (2-D signed distance to the polygon in the
(r, z) half-plane). The handle's value is a conservative bound (|value| <= true distance): the
elliptical cross-section uses (|q / semi_axes| - 1) * min(semi_axes) and the chord scaling is
undone by dividing by its Lipschitz constant max(1, 1 / handle_scale). The union is the min.
Sphere tracing on `sdf` therefore never overshoots.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

CATEGORIES = ("mug", "bowl", "bottle")
FAMILIES = ("v1", "rich")  # v1: this module's family (the shipped weights'); rich: shapes_rich.py
MAX_VERTICES = 24  # P: profile polygon capacity (padded by repeating vertex 0)
TRAIN_SEED_RANGE = (0, 1_000_000)
TEST_SEED_RANGE = (1_000_000, 2_000_000)
PEG_RADIUS_M = 0.01  # the mug rack's peg radius, as in the reference task (the one definition)
HOLE_CLEARANCE_M = 0.0015  # required free space around that peg in the handle hole
MAX_CHORD_ERROR_M = 2e-4  # mesh tessellation tolerance
_MUG_WALL_LEVELS = 8
_BOWL_WALL_LEVELS = 8
_AXIS_EPS = 1e-7


class ShapeParams(NamedTuple):
    """One procedural object; every field is a fixed-shape array, the same for every category.

    Attributes:
      category: () int32, index into CATEGORIES.
      profile: (P, 2) float32, closed polygon in the (r, z) half-plane, metres; vertices after
        `n_vertices` repeat vertex 0 (degenerate edges that change nothing).
      n_vertices: () int32, number of valid profile vertices.
      wall_start: () int32, hollow objects: index of the first outer wall vertex; the
        `n_wall` outer wall vertices follow, then the paired inner ones in reverse order
        (inner_i = profile[wall_start + 2 n_wall - 1 - i]). Bottles: 0.
      n_wall: () int32, number of paired outer/inner wall levels (0 for bottles).
      has_handle: () float32, 1 for mugs, 0 otherwise.
      handle_origin: (2,) float32, (x, z) of the chord midpoint between the handle ends.
      handle_tilt: () float32, radians; the chord direction is (sin tilt, 0, cos tilt).
      handle_major_radius: () float32, arc radius before chord scaling, metres.
      handle_half_angle: () float32, radians, half of the swept arc angle.
      handle_semi_axes: (2,) float32, cross-section semi-axes (in the arc plane, along y), metres,
        before chord scaling.
      handle_scale: () float32, scale along the chord direction (vertical scale).
    """

    category: np.ndarray
    profile: np.ndarray
    n_vertices: np.ndarray
    wall_start: np.ndarray
    n_wall: np.ndarray
    has_handle: np.ndarray
    handle_origin: np.ndarray
    handle_tilt: np.ndarray
    handle_major_radius: np.ndarray
    handle_half_angle: np.ndarray
    handle_semi_axes: np.ndarray
    handle_scale: np.ndarray


@dataclasses.dataclass(frozen=True)
class CollisionPiece:
    """One convex collision primitive in the object frame (MuJoCo semantics).

    Attributes:
      kind: "box" | "capsule" | "sphere" | "mesh".
      pos: (3,) position in the object frame, metres.
      quat: (4,) orientation (w, x, y, z) in the object frame.
      size: (3,) box: half-extents; capsule: (radius, half-length along local z, 0);
        sphere: (radius, 0, 0); mesh: zeros.
      vertices: (V, 3) for "mesh": vertices of a convex piece in the piece frame (pos/quat are
        identity for the meshes made here, so these are object-frame coordinates); None otherwise.
    """

    kind: str
    pos: np.ndarray
    quat: np.ndarray
    size: np.ndarray
    vertices: np.ndarray | None = None


# ----------------------------------------------------------------------------------------------
# Seeds and splits


def split_seeds(split: str, n: int, start: int = 0) -> list[int]:
    """`n` seeds of a split: "train" from [0, 1e6), "test" from [1e6, 2e6), offset by `start`."""
    ranges = {"train": TRAIN_SEED_RANGE, "test": TEST_SEED_RANGE}
    if split not in ranges:
        raise ValueError(f"split must be 'train' or 'test', got {split!r}")
    lo, hi = ranges[split]
    if n < 0 or start < 0 or lo + start + n > hi:
        raise ValueError(f"split_seeds: start={start}, n={n} leave the {split} range [{lo}, {hi})")
    return list(range(lo + start, lo + start + n))


def split_of(seed: int) -> str:
    """The split ("train" or "test") a seed belongs to."""
    for name, (lo, hi) in (("train", TRAIN_SEED_RANGE), ("test", TEST_SEED_RANGE)):
        if lo <= seed < hi:
            return name
    raise ValueError(f"seed {seed} lies in neither split ([0, 2_000_000))")


def category_name(params: ShapeParams) -> str:
    """Name of the (unbatched) params' category."""
    return CATEGORIES[int(np.asarray(params.category))]


def _rich():
    from ndfjax import shapes_rich  # imported lazily: shapes_rich builds on this module

    return shapes_rich


def _is_rich(params) -> bool:
    # The name test first: v1 calls need not import the rich module.
    return type(params).__name__ == "RichShapeParams" and isinstance(
        params, _rich().RichShapeParams
    )


def family_of(params) -> str:
    """The family ("v1" or "rich") that params (batched or not) belong to."""
    return "rich" if _is_rich(params) else "v1"


def stack_params(params_list) -> ShapeParams:
    """Stack a list of ShapeParams (any categories) along a new leading batch axis."""
    return jax.tree.map(lambda *xs: np.stack(xs), *params_list)


# ----------------------------------------------------------------------------------------------
# Signed distance (written once over an array module so the host checks reuse the JAX math)


def _safe_sqrt(xp, x):
    # Double-where: sqrt has an infinite derivative at 0; keep the gradient finite there.
    pos = x > 0
    return xp.where(pos, xp.sqrt(xp.where(pos, x, 1.0)), 0.0)


def _polygon_sdf(xp, verts, q, skip_axis=True):
    """Signed distance from points q (N, 2) to the closed polygon verts (P, 2); negative inside.

    Edges lying on the axis r = 0 are not surface when revolved, so they are skipped for distance
    (kept for the inside test) when `skip_axis`.
    """
    a = verts  # (P, 2)
    b = xp.roll(verts, -1, axis=0)
    e = b - a
    w = q[:, None, :] - a[None]  # (N, P, 2)
    ee = xp.sum(e * e, axis=-1)  # (P,)
    ee_safe = xp.where(ee > 0, ee, 1.0)
    h = xp.clip(xp.sum(w * e[None], axis=-1) / ee_safe, 0.0, 1.0)
    diff = w - e[None] * h[..., None]
    d2 = xp.sum(diff * diff, axis=-1)  # (N, P)
    if skip_axis:
        on_axis = (xp.abs(a[:, 0]) < _AXIS_EPS) & (xp.abs(b[:, 0]) < _AXIS_EPS)
        d2 = xp.where(on_axis[None], 1e6, d2)
    dist = _safe_sqrt(xp, xp.min(d2, axis=-1))
    qr, qz = q[:, 0:1], q[:, 1:2]
    cond = (a[None, :, 1] <= qz) != (b[None, :, 1] <= qz)
    dz = b[:, 1] - a[:, 1]
    dz_safe = xp.where(dz != 0, dz, 1.0)
    r_cross = a[None, :, 0] + (qz - a[None, :, 1]) * (e[None, :, 0] / dz_safe[None])
    crossings = xp.sum(cond & (qr < r_cross), axis=-1)
    inside = (crossings % 2) == 1
    return xp.where(inside, -dist, dist)


def _handle_frame(xp, params):
    tilt = params.handle_tilt
    e_up = xp.stack([xp.sin(tilt), 0.0 * tilt, xp.cos(tilt)])
    e_out = xp.stack([xp.cos(tilt), 0.0 * tilt, -xp.sin(tilt)])
    origin = xp.stack([params.handle_origin[0], 0.0 * tilt, params.handle_origin[1]])
    return origin, e_out, e_up


def _handle_sdf(xp, params, p):
    """Conservative signed-distance bound to the handle for points p (N, 3)."""
    origin, e_out, e_up = _handle_frame(xp, params)
    rel = p - origin[None]
    phi = params.handle_half_angle
    rm = params.handle_major_radius
    sa, sb = params.handle_semi_axes[0], params.handle_semi_axes[1]
    sz = params.handle_scale
    u = rel @ e_out + rm * xp.cos(phi)  # relative to the arc centre
    w = (rel @ e_up) / sz
    v = rel[:, 1]
    rho = _safe_sqrt(xp, u * u + w * w) - rm
    k = _safe_sqrt(xp, (rho / sa) ** 2 + (v / sb) ** 2)
    d_tube = (k - 1.0) * xp.minimum(sa, sb)
    # Sector |angle(u, w)| < phi (phi may exceed 90 degrees): exact 2-D distance to its two rays.
    wa = xp.abs(w)
    cphi, sphi = xp.cos(phi), xp.sin(phi)
    t = xp.maximum(u * cphi + wa * sphi, 0.0)
    du, dw = u - t * cphi, wa - t * sphi
    d_ray = _safe_sqrt(xp, du * du + dw * dw)
    inside_sector = (cphi * wa - sphi * u) < 0
    d_sector = xp.where(inside_sector, -d_ray, d_ray)
    lipschitz = xp.maximum(1.0, 1.0 / sz)
    return xp.maximum(d_tube, d_sector) / lipschitz


def _sdf_points(xp, params, p):
    """SDF for points p (N, 3) of one object (numpy or jax.numpy)."""
    r = _safe_sqrt(xp, p[:, 0] ** 2 + p[:, 1] ** 2)
    q = xp.stack([r, p[:, 2]], axis=-1)
    d_body = _polygon_sdf(xp, params.profile, q)
    d_handle = _handle_sdf(xp, params, p)
    return xp.where(params.has_handle > 0.5, xp.minimum(d_body, d_handle), d_body)


def sdf(params: ShapeParams, p_obj: jax.Array) -> jax.Array:
    """Signed distance (metres, negative inside) of one point (3,) in the object frame.

    Exact for bowls and bottles, a conservative bound (|value| <= true distance) near the mug
    handle. Jittable and vmappable over params and points; the gradient is finite everywhere.
    """
    if _is_rich(params):
        return _rich().sdf(params, p_obj)
    params = jax.tree.map(jnp.asarray, params)
    return _sdf_points(jnp, params, jnp.asarray(p_obj, jnp.float32)[None])[0]


def occupancy(params: ShapeParams, p_obj: jax.Array) -> jax.Array:
    """True where the point (3,) lies inside the object (sdf < 0)."""
    return sdf(params, p_obj) < 0


sdf_grad = jax.grad(sdf, argnums=1)


def sdf_np(params: ShapeParams, points_obj: np.ndarray) -> np.ndarray:
    """Host (NumPy float64) version of `sdf` for points (N, 3); the same formulas."""
    if _is_rich(params):
        return _rich().sdf_np(params, points_obj)
    params = jax.tree.map(lambda x: np.asarray(x, np.float64), params)
    return _sdf_points(np, params, np.asarray(points_obj, np.float64).reshape(-1, 3))


def bounding_box(params: ShapeParams):
    """Conservative axis-aligned box (lo (3,), hi (3,)) of the object in its frame, metres.

    Written in jax.numpy: works on host arrays and inside jit/vmap (e.g. for ray casting).
    """
    if _is_rich(params):
        return _rich().bounding_box(params)
    prof = jnp.asarray(params.profile)
    r_max = jnp.max(prof[:, 0])
    z_max = jnp.max(prof[:, 1])
    origin, e_out, e_up = _handle_frame(jnp, jax.tree.map(jnp.asarray, params))
    phi = params.handle_half_angle
    rm = params.handle_major_radius
    ang = jnp.linspace(-1.0, 1.0, 65) * phi
    u = rm * jnp.cos(ang) - rm * jnp.cos(phi)
    w = params.handle_scale * rm * jnp.sin(ang)
    centre = origin[None] + u[:, None] * e_out[None] + w[:, None] * e_up[None]  # (65, 3)
    pad = (
        jnp.maximum(
            params.handle_semi_axes[0] * jnp.maximum(1.0, params.handle_scale),
            params.handle_semi_axes[1],
        )
        + 1e-3
    )
    has = params.has_handle > 0.5
    x_hi = jnp.where(has, jnp.maximum(r_max, jnp.max(centre[:, 0]) + pad), r_max)
    margin = 1e-3
    lo = jnp.stack([-r_max, -r_max, 0.0 * r_max]) - margin
    hi = jnp.stack([x_hi, r_max, z_max]) + margin
    return lo, hi


# ----------------------------------------------------------------------------------------------
# Builders (validated; raise ValueError on degenerate input)


def _pad_profile(verts: np.ndarray) -> tuple[np.ndarray, int]:
    verts = np.asarray(verts, np.float64)
    n = len(verts)
    if n > MAX_VERTICES:
        raise ValueError(f"profile has {n} vertices, more than MAX_VERTICES={MAX_VERTICES}")
    out = np.repeat(verts[:1], MAX_VERTICES, axis=0)
    out[:n] = verts
    return out.astype(np.float32), n


def _segments_intersect(p1, p2, p3, p4) -> bool:
    def orient(a, b, c):
        return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])

    d1, d2 = orient(p3, p4, p1), orient(p3, p4, p2)
    d3, d4 = orient(p1, p2, p3), orient(p1, p2, p4)
    return (d1 * d2 < 0) and (d3 * d4 < 0)


def _check_profile(verts: np.ndarray, what: str) -> None:
    verts = np.asarray(verts, np.float64)
    if not np.all(np.isfinite(verts)):
        raise ValueError(f"{what}: profile has non-finite vertices")
    if np.any(verts[:, 0] < -1e-9):
        raise ValueError(f"{what}: profile has negative radii; use r >= 0")
    if abs(verts[:, 1].min()) > 1e-9:
        raise ValueError(f"{what}: the profile's lowest point must be at z = 0")
    n = len(verts)
    seg = [(verts[i], verts[(i + 1) % n]) for i in range(n)]
    for i in range(n):
        if np.linalg.norm(seg[i][1] - seg[i][0]) < 1e-6:
            raise ValueError(f"{what}: profile has a zero-length edge at vertex {i}")
        for j in range(i + 2, n):
            if i == 0 and j == n - 1:
                continue
            if _segments_intersect(*seg[i], *seg[j]):
                raise ValueError(f"{what}: profile edges {i} and {j} cross (degenerate dimensions)")


def _make_params(category: str, verts, wall_start=0, n_wall=0, handle=None) -> ShapeParams:
    profile, n = _pad_profile(verts)
    h = handle or {}
    f32 = np.float32
    return ShapeParams(
        category=np.int32(CATEGORIES.index(category)),
        profile=profile,
        n_vertices=np.int32(n),
        wall_start=np.int32(wall_start),
        n_wall=np.int32(n_wall),
        has_handle=f32(1.0 if handle else 0.0),
        handle_origin=np.asarray(h.get("origin", (0.0, 0.0)), f32),
        handle_tilt=f32(h.get("tilt", 0.0)),
        handle_major_radius=f32(h.get("major_radius", 0.03)),
        handle_half_angle=f32(h.get("half_angle", np.pi / 2)),
        handle_semi_axes=np.asarray(h.get("semi_axes", (0.004, 0.004)), f32),
        handle_scale=f32(h.get("scale", 1.0)),
    )


def _mug_wall(height, r_bottom, r_top, bulge, thickness, z_levels):
    """Outer radius, inner radius at heights z (the inner offset keeps the normal thickness)."""
    s = z_levels / height
    r_out = r_bottom + (r_top - r_bottom) * s + bulge * np.sin(np.pi * s)
    slope = (r_top - r_bottom) / height + bulge * np.pi / height * np.cos(np.pi * s)
    r_in = r_out - thickness * np.sqrt(1.0 + slope**2)
    return r_out, r_in


def mug_params(
    height,
    radius_bottom,
    radius_top,
    bulge,
    wall,
    bottom,
    chamfer,
    handle_chord,
    handle_center_z,
    handle_protrusion,
    handle_half_angle_deg,
    handle_thickness,
    handle_width,
) -> ShapeParams:
    """A mug (metres, degrees); raises ValueError if the dimensions are degenerate.

    Args:
      height: total height. radius_bottom, radius_top: outer radii. bulge: outward bulge at
        mid-height. wall: wall thickness. bottom: bottom thickness. chamfer: bottom edge chamfer.
      handle_chord: distance between the two handle attachment heights (along the wall).
      handle_center_z: height of the midpoint between them. handle_protrusion: how far the
        handle centreline stands out from the wall mid-surface. handle_half_angle_deg: half arc
        angle (90: a half circle). handle_thickness: in-plane half-thickness of the tube.
        handle_width: half-width of the tube along y.
    """
    what = "mug_params"
    vals = dict(
        height=height,
        radius_bottom=radius_bottom,
        radius_top=radius_top,
        wall=wall,
        bottom=bottom,
        handle_chord=handle_chord,
        handle_protrusion=handle_protrusion,
        handle_thickness=handle_thickness,
        handle_width=handle_width,
    )
    for k, v in vals.items():
        if not v > 0:
            raise ValueError(f"{what}: {k} must be positive, got {v}")
    if chamfer < 0 or bulge < 0:
        raise ValueError(f"{what}: chamfer and bulge must be >= 0")
    if bottom >= height * 0.5:
        raise ValueError(f"{what}: bottom thickness {bottom} too large for height {height}")
    z = np.linspace(bottom, height, _MUG_WALL_LEVELS)
    r_out, r_in = _mug_wall(height, radius_bottom, radius_top, bulge, wall, z)
    if np.any(r_in < 0.01):
        raise ValueError(f"{what}: wall {wall} leaves an inner radius below 1 cm; thin the wall")
    r0 = radius_bottom
    if chamfer >= min(bottom, r0 * 0.5):
        raise ValueError(f"{what}: chamfer {chamfer} must be below the bottom thickness")
    verts = (
        [(0.0, 0.0), (r0 - chamfer, 0.0)]
        + list(zip(r_out, z, strict=True))
        + list(zip(r_in[::-1], z[::-1], strict=True))
        + [(0.0, bottom)]
    )
    verts = np.asarray(verts)
    _check_profile(verts, what)

    # Handle: ends on the wall mid-surface at z_lo, z_hi; the arc bulges out along e_out.
    z_lo, z_hi = handle_center_z - handle_chord / 2, handle_center_z + handle_chord / 2
    ends_out, ends_in = _mug_wall(
        height, radius_bottom, radius_top, bulge, wall, np.array([z_lo, z_hi])
    )
    r_mid = 0.5 * (ends_out + ends_in)
    chord = np.array([r_mid[1] - r_mid[0], z_hi - z_lo])
    tilt = float(np.arctan2(chord[0], chord[1]))
    half_chord = 0.5 * float(np.linalg.norm(chord))
    phi = np.deg2rad(handle_half_angle_deg)
    if not (np.deg2rad(30) < phi < np.deg2rad(150)):
        raise ValueError(f"{what}: handle half angle must lie in (30, 150) degrees")
    rm = handle_protrusion / (1.0 - np.cos(phi))
    scale = half_chord / (rm * np.sin(phi))
    if not 0.5 <= scale <= 2.0:
        raise ValueError(
            f"{what}: handle chord/protrusion ratio gives scale {scale:.2f} outside "
            "[0.5, 2]; change handle_chord or handle_protrusion"
        )
    handle = dict(
        origin=(0.5 * (r_mid[0] + r_mid[1]), handle_center_z),
        tilt=tilt,
        major_radius=rm,
        half_angle=phi,
        semi_axes=(handle_thickness / np.sqrt(scale), handle_width),
        scale=scale,
    )
    params = _make_params("mug", verts, wall_start=2, n_wall=_MUG_WALL_LEVELS, handle=handle)
    _check_handle(params, what)
    return params


def _cavity_polygon(params: ShapeParams) -> np.ndarray:
    """(r, z) polygon of the open cavity of a hollow object, closed well above the rim."""
    inner = _inner_wall(params)
    top = float(np.max(params.profile[:, 1])) + 0.05
    return np.concatenate([[(0.0, inner[0, 1])], inner, [(inner[-1, 0], top), (0.0, top)]])


def _outer_wall(params):
    s, m = int(params.wall_start), int(params.n_wall)
    return np.asarray(params.profile[s : s + m], np.float64)


def _inner_wall(params):
    s, m = int(params.wall_start), int(params.n_wall)
    return np.asarray(params.profile[s + m : s + 2 * m][::-1], np.float64)


def _handle_centreline(params, n=33, ang=None):
    """Handle centreline points (n, 3) and the arc angles, object frame."""
    p = jax.tree.map(lambda x: np.asarray(x, np.float64), params)
    origin, e_out, e_up = _handle_frame(np, p)
    phi, rm, sz = float(p.handle_half_angle), float(p.handle_major_radius), float(p.handle_scale)
    if ang is None:
        ang = np.linspace(-phi, phi, n)
    u = rm * np.cos(ang) - rm * np.cos(phi)
    w = sz * rm * np.sin(ang)
    return origin[None] + u[:, None] * e_out[None] + w[:, None] * e_up[None], ang


def _handle_surface_points(params, n_arc=64, n_sec=24):
    """Points on the handle tube's surface (object frame), including the end caps' rims."""
    p = jax.tree.map(lambda x: np.asarray(x, np.float64), params)
    origin, e_out, e_up = _handle_frame(np, p)
    phi, rm, sz = float(p.handle_half_angle), float(p.handle_major_radius), float(p.handle_scale)
    sa, sb = p.handle_semi_axes
    ang = np.linspace(-phi, phi, n_arc)[:, None]
    sec = np.linspace(0, 2 * np.pi, n_sec, endpoint=False)[None]
    rad = rm + sa * np.cos(sec)  # (n_arc, n_sec)
    u = rad * np.cos(ang) - rm * np.cos(phi)
    w = sz * rad * np.sin(ang)
    v = sb * np.sin(sec) * np.ones_like(ang)
    pts = (
        origin
        + u[..., None] * e_out
        + w[..., None] * e_up
        + v[..., None] * np.array([0.0, 1.0, 0.0])
    )
    # The flat end caps: ellipse interiors at the two ends.
    fr = np.linspace(0, 1, 4)[:, None]
    caps = []
    for a_end in (-phi, phi):
        rad_c = rm + fr * sa * np.cos(sec)
        uc = rad_c * np.cos(a_end) - rm * np.cos(phi)
        wc = sz * rad_c * np.sin(a_end)
        vc = fr * sb * np.sin(sec)
        caps.append(
            origin
            + uc[..., None] * e_out
            + wc[..., None] * e_up
            + vc[..., None] * np.array([0.0, 1.0, 0.0])
        )
    return pts.reshape(-1, 3), np.concatenate([c.reshape(-1, 3) for c in caps])


def _check_handle(params: ShapeParams, what: str) -> None:
    """The handle must sink into the wall, keep out of the cavity, and clear a 1 cm peg."""
    body = params._replace(has_handle=np.float32(0.0))
    surf, caps = _handle_surface_points(params)
    height = float(np.max(params.profile[:, 1]))
    if sdf_np(body, caps).max() > -1e-4:
        raise ValueError(
            f"{what}: the handle ends do not sink into the wall; move the handle "
            "attachment heights inside the body or reduce the handle thickness"
        )
    cav = _cavity_polygon(params)
    allp = np.concatenate([surf, caps])
    q = np.stack([np.hypot(allp[:, 0], allp[:, 1]), allp[:, 2]], -1)
    if _polygon_sdf(np, cav, q, skip_axis=False).min() < 2e-4:
        raise ValueError(
            f"{what}: the handle reaches into the cavity; thin the handle or thicken the wall"
        )
    if allp[:, 2].min() < 2e-3 or allp[:, 2].max() > height - 2e-3:
        raise ValueError(f"{what}: the handle extends beyond the mug's height; shorten the chord")
    info = _handle_hole(params)
    if info["clearance"] < PEG_RADIUS_M + HOLE_CLEARANCE_M:
        raise ValueError(
            f"{what}: the handle hole clears only {info['clearance'] * 100:.2f} cm "
            f"around its centre; a {PEG_RADIUS_M * 100:.0f} cm peg needs "
            f"{(PEG_RADIUS_M + HOLE_CLEARANCE_M) * 100:.2f} cm: enlarge the handle"
        )


def _free_run(d, i0):
    """Indices [i, j] of the run of d > 0 containing i0."""
    if d[i0] <= 0:
        return i0, i0
    i = i0
    while i > 0 and d[i - 1] > 0:
        i -= 1
    j = i0
    while j < len(d) - 1 and d[j + 1] > 0:
        j += 1
    return i, j


def _handle_hole(params: ShapeParams) -> dict:
    """Hole centre, extents along the handle's out and chord axes, and clearance (metres)."""
    p64 = jax.tree.map(lambda x: np.asarray(x, np.float64), params)
    origin, e_out, e_up = _handle_frame(np, p64)
    prot = float(p64.handle_major_radius * (1 - np.cos(p64.handle_half_angle)))
    s = np.linspace(0.0, prot, 321)
    d = sdf_np(params, origin[None] + s[:, None] * e_out[None])
    i, j = _free_run(d, int(np.argmax(d)))
    depth = s[j] - s[i] if d[i] > 0 else 0.0
    centre = origin + 0.5 * (s[i] + s[j]) * e_out
    t = np.linspace(-0.08, 0.08, 641)  # 0.25 mm steps
    d2 = sdf_np(params, centre[None] + t[:, None] * e_up[None])
    a, b = _free_run(d2, 320)
    height = t[b] - t[a] if d2[320] > 0 else 0.0
    centre = centre + 0.5 * (t[a] + t[b]) * e_up
    clearance = float(sdf_np(params, centre[None])[0])
    return dict(
        centre=centre,
        depth=float(depth),
        height=float(height),
        clearance=clearance,
        e_out=e_out,
        e_up=e_up,
    )


def bowl_params(
    radius,
    height,
    bottom_radius,
    rim_angle_deg,
    wall,
    foot_height=0.0,
    foot_radius=0.0,
    foot_width=0.0,
) -> ShapeParams:
    """A bowl (metres, degrees); foot_height = 0 for none. Raises ValueError if degenerate.

    The outer profile is a quarter-ellipse arc from (bottom_radius, foot_height) to
    (radius, height), whose tangent at the rim makes `rim_angle_deg` with the horizontal; the
    inner surface is its inward normal offset by `wall`.
    """
    what = "bowl_params"
    for k, v in dict(radius=radius, height=height, bottom_radius=bottom_radius, wall=wall).items():
        if not v > 0:
            raise ValueError(f"{what}: {k} must be positive, got {v}")
    if not bottom_radius < radius - 2 * wall:
        raise ValueError(f"{what}: bottom_radius must be smaller than radius - 2 wall")
    if not 30.0 <= rim_angle_deg <= 90.0:
        raise ValueError(f"{what}: rim angle must lie in [30, 90] degrees")
    if foot_height < 0 or (foot_height > 0 and not (0 < foot_width < foot_radius <= bottom_radius)):
        raise ValueError(f"{what}: foot needs 0 < foot_width < foot_radius <= bottom_radius")
    zf = foot_height
    if height - zf < 3 * wall:
        raise ValueError(f"{what}: height {height} too small for the wall and foot")
    tmax = np.deg2rad(rim_angle_deg)
    th = np.linspace(0.0, tmax, _BOWL_WALL_LEVELS)
    A = (radius - bottom_radius) / np.sin(tmax)
    B = (height - zf) / (1.0 - np.cos(tmax))
    outer = np.stack([bottom_radius + A * np.sin(th), zf + B * (1 - np.cos(th))], -1)
    tang = np.stack([A * np.cos(th), B * np.sin(th)], -1)
    tang /= np.linalg.norm(tang, axis=-1, keepdims=True)
    normal_in = np.stack([-tang[:, 1], tang[:, 0]], -1)
    inner = outer + wall * normal_in
    if np.any(inner[:, 0] <= 0.005):
        raise ValueError(f"{what}: the wall is too thick for the bowl's size")
    if zf > 0:
        pre = [
            (0.0, zf),
            (foot_radius - foot_width, zf),
            (foot_radius - foot_width, 0.0),
            (foot_radius, 0.0),
        ]
    else:
        pre = [(0.0, 0.0)]
    verts = np.concatenate([pre, outer, inner[::-1], [(0.0, inner[0, 1])]])
    _check_profile(verts, what)
    return _make_params("bowl", verts, wall_start=len(pre), n_wall=_BOWL_WALL_LEVELS)


def bottle_params(
    height,
    body_radius,
    bottom_radius,
    body_height,
    neck_radius,
    neck_height,
    lip_radius,
    lip_height,
    shoulder_exponent,
    chamfer,
) -> ShapeParams:
    """A closed bottle (metres); raises ValueError if the dimensions are degenerate."""
    what = "bottle_params"
    for k, v in dict(
        height=height,
        body_radius=body_radius,
        bottom_radius=bottom_radius,
        body_height=body_height,
        neck_radius=neck_radius,
        neck_height=neck_height,
        lip_radius=lip_radius,
        lip_height=lip_height,
        shoulder_exponent=shoulder_exponent,
    ).items():
        if not v > 0:
            raise ValueError(f"{what}: {k} must be positive, got {v}")
    shoulder = height - body_height - neck_height - lip_height
    if shoulder < 0.01:
        raise ValueError(
            f"{what}: body + neck + lip heights leave a shoulder of {shoulder:.4f} m; "
            "need at least 0.01 m"
        )
    if not neck_radius < lip_radius < body_radius - 0.005:
        raise ValueError(f"{what}: need neck_radius < lip_radius < body_radius - 5 mm")
    if not 0 <= chamfer < min(bottom_radius, body_height) * 0.3:
        raise ValueError(f"{what}: chamfer {chamfer} out of range")
    s = np.linspace(0.0, 1.0, 6)[1:-1]
    k = shoulder_exponent
    sh = [
        (
            neck_radius + (body_radius - neck_radius) * (1 - si**k) ** (1 / k),
            body_height + shoulder * si,
        )
        for si in s
    ]
    z_neck = body_height + shoulder
    z_lip = height - lip_height
    bevel = min(0.001, 0.3 * lip_height)
    verts = (
        [
            (0.0, 0.0),
            (bottom_radius - chamfer, 0.0),
            (bottom_radius, chamfer),
            (body_radius, body_height),
        ]
        + sh
        + [
            (neck_radius, z_neck),
            (neck_radius, z_lip),
            (lip_radius, z_lip),
            (lip_radius, height - bevel),
            (lip_radius - bevel, height),
            (0.0, height),
        ]
    )
    if chamfer == 0:
        verts.pop(2)
    verts = np.asarray(verts)
    _check_profile(verts, what)
    return _make_params("bottle", verts)


def sample_params(category: str, seed: int, family: str = "v1"):
    """Draw one object of `category` from `family`'s distribution, deterministic in `seed`.

    family "v1" (default; the shipped weights and every recorded number use it) draws from this
    module's documented distribution and returns ShapeParams; "rich" draws from
    `shapes_rich_sample.py` and returns `shapes_rich.RichShapeParams`. The other functions of
    this module take either and dispatch on the type. The train/test seed split is the same.
    """
    if family not in FAMILIES:
        raise ValueError(f"unknown shape family {family!r}; use one of {FAMILIES}")
    if family == "rich":
        from ndfjax import shapes_rich_sample

        return shapes_rich_sample.sample_params(category, seed)
    if category not in CATEGORIES:
        raise ValueError(f"unknown category {category!r}; use one of {CATEGORIES}")
    from ndfjax import shapes_sample  # imported lazily: shapes_sample builds on this module

    rng = np.random.default_rng(seed)
    last = None
    for _ in range(200):
        try:
            return shapes_sample.draw(category, rng)
        except ValueError as err:  # a draw outside the constraints: redraw
            last = err
    raise RuntimeError(f"sample_params({category!r}, {seed}) found no valid draw: {last}")


# ----------------------------------------------------------------------------------------------
# Host side (meshes, volume, collision pieces, semantic frames) lives in ndfjax/shapes_host.py

_HOST_NAMES = ("mesh", "volume", "collision_pieces", "point_in_piece", "points_in_pieces",
               "semantic_frames", "RING_TOL_M")


def __getattr__(name: str):
    # shapes.mesh(...), shapes.semantic_frames(...) etc. keep working for envs/ and experiments/;
    # imported lazily because shapes_host builds on this module.
    if name in _HOST_NAMES:
        from ndfjax import shapes_host

        return getattr(shapes_host, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
