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

Parameter distributions of `sample_params` (U[a, b] uniform; every length in metres, angles in
degrees; a draw that violates a constraint is redrawn from the same generator, so the result is
still a deterministic function of the seed):

  mug
    height H                      U[0.07, 0.13]
    outer radius at the bottom    U[0.035, 0.048]
    top radius - bottom radius    U[-0.004, 0.010]   (taper; negative: narrower at the top)
    bulge (round body)            U[0, 0.005] added as bulge * sin(pi * z / H)
    wall thickness t              U[0.003, 0.006]    (normal to the wall)
    bottom thickness              U[0.004, 0.008]
    bottom chamfer                U[0.001, 0.003]
    handle chord length           U[0.040, min(0.085, H - 0.026)] between the two attachment points
    handle chord centre height    U[0.013 + L/2, H - 0.013 - L/2]
    handle protrusion             U[0.034, 0.046]    centreline distance from the chord
    handle arc half-angle         U[85, 105]
    handle cross-section          in-plane half-thickness U[0.0035, 0.0055], width half-axis
                                  U[0.004, 0.008]
    Derived: the handle ends sit at the wall mid-surface (the chord between them follows the wall's
    taper), the arc is scaled along the chord by handle_scale = (L / 2) / (R sin(half-angle)),
    which must lie in [0.5, 2] (observed 0.63-1.49 over 200 seeds); the in-plane half-thickness is
    divided by sqrt(handle_scale) before scaling. A draw is rejected unless the handle ends sink
    into the wall (cap points inside the wall solid), no handle point enters the cavity, the
    handle stays 2 mm below the rim and above the table, and the hole's centre is at least
    1 cm + 1.5 mm from every surface (a 1 cm peg passes along +y with 1.5 mm clearance).
  bowl
    outer rim radius R            U[0.05, 0.10]      (10-20 cm across)
    height                        R * U[0.35, 0.70]
    flat bottom radius            R * U[0.30, 0.55]
    rim angle (profile slope)     U[60, 90]          (90: vertical at the rim; smaller: flared)
    wall thickness                U[0.003, 0.006]
    foot ring (probability 0.5)   height U[0.004, 0.008], outer radius bottom radius *
                                  U[0.85, 1.0], ring width U[0.003, 0.006]
    The outer profile is an elliptical arc from the flat bottom (tangent horizontal) to the rim
    (tangent at the rim angle); the inner surface is its inward normal offset by the wall.
  bottle (a closed solid)
    height H                      U[0.15, 0.30]
    body radius                   U[0.030, 0.045]    (bottom radius = body radius * U[0.95, 1])
    body height                   H * U[0.45, 0.62]
    neck radius                   U[0.011, 0.018]
    neck height                   H * U[0.12, 0.25]
    lip radius - neck radius      U[0.001, 0.003], lip height U[0.004, 0.008]
    shoulder exponent k           U[1.0, 2.5]        (1: conical, larger: rounder shoulder)
    bottom chamfer                U[0.002, 0.006]
    shoulder height = H - body - neck - lip, at least 0.01 (redrawn otherwise).
    Body diameters are 6-9 cm (a Panda hand opens 8 cm); the neck and lip (diameter <= 4.2 cm)
    are always graspable.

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
PEG_RADIUS_M = 0.01  # the mug rack's peg, as in the reference task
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
    rng = np.random.default_rng(seed)
    last = None
    for _ in range(200):
        try:
            return _draw(category, rng)
        except ValueError as err:  # a draw outside the constraints: redraw
            last = err
    raise RuntimeError(f"sample_params({category!r}, {seed}) found no valid draw: {last}")


def _draw(category, rng) -> ShapeParams:
    U = rng.uniform
    if category == "mug":
        h = U(0.07, 0.13)
        rb = U(0.035, 0.048)
        rt = rb + U(-0.004, 0.010)
        chord = U(0.040, max(0.0401, min(0.085, h - 0.026)))
        zc = U(0.013 + chord / 2, max(0.0131 + chord / 2, h - 0.013 - chord / 2))
        return mug_params(
            height=h,
            radius_bottom=rb,
            radius_top=rt,
            bulge=U(0.0, 0.005),
            wall=U(0.003, 0.006),
            bottom=U(0.004, 0.008),
            chamfer=U(0.001, 0.003),
            handle_chord=chord,
            handle_center_z=zc,
            handle_protrusion=U(0.034, 0.046),
            handle_half_angle_deg=U(85, 105),
            handle_thickness=U(0.0035, 0.0055),
            handle_width=U(0.004, 0.008),
        )
    if category == "bowl":
        r = U(0.05, 0.10)
        foot = rng.uniform() < 0.5
        rb = r * U(0.30, 0.55)
        kw = {}
        if foot:
            kw = dict(
                foot_height=U(0.004, 0.008),
                foot_radius=rb * U(0.85, 1.0),
                foot_width=U(0.003, 0.006),
            )
        return bowl_params(
            radius=r,
            height=r * U(0.35, 0.70),
            bottom_radius=rb,
            rim_angle_deg=U(60, 90),
            wall=U(0.003, 0.006),
            **kw,
        )
    h = U(0.15, 0.30)
    rbody = U(0.030, 0.045)
    rn = U(0.011, 0.018)
    lip_h = U(0.004, 0.008)
    return bottle_params(
        height=h,
        body_radius=rbody,
        bottom_radius=rbody * U(0.95, 1.0),
        body_height=h * U(0.45, 0.62),
        neck_radius=rn,
        neck_height=h * U(0.12, 0.25),
        lip_radius=rn + U(0.001, 0.003),
        lip_height=lip_h,
        shoulder_exponent=U(1.0, 2.5),
        chamfer=U(0.002, 0.006),
    )


# ----------------------------------------------------------------------------------------------
# Host side: meshes, frames, volume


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

_MUG_SECTORS = 16
_BOWL_SECTORS = 16
_BOTTLE_SECTORS = 24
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
    if cat == "mug":
        return _hollow_pieces(params, _MUG_SECTORS, RING_TOL_M["mug"]) + _handle_pieces(params)
    if cat == "bowl":
        return _hollow_pieces(params, _BOWL_SECTORS, RING_TOL_M["bowl"])
    return _solid_pieces(params, _BOTTLE_SECTORS)


def _quat_to_mat(q):
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def point_in_piece(piece: CollisionPiece, points_obj: np.ndarray, tol: float = 0.0) -> np.ndarray:
    """(N,) bool: which points (N, 3), object frame, lie inside the piece (grown by tol metres)."""
    pts = np.asarray(points_obj, np.float64).reshape(-1, 3)
    local = (pts - piece.pos) @ _quat_to_mat(piece.quat)  # R^T (p - pos), row form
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
    cat = category_name(params)
    prof = np.asarray(params.profile[: int(params.n_vertices)], np.float64)
    height = float(prof[:, 1].max())
    out = {"height": np.float64(height)}
    if cat in ("mug", "bowl"):
        outer, inner = _outer_wall(params), _inner_wall(params)
        rim_z = float(max(outer[-1, 1], inner[-1, 1]))
        r_o, r_i = float(outer[-1, 0]), float(inner[-1, 0])
        out.update(
            rim_center=np.array([0.0, 0.0, rim_z]),
            rim_radius=np.float64(r_o),
            rim_inner_radius=np.float64(r_i),
        )
        r_mid = 0.5 * (r_o + r_i)
        if cat == "mug":
            out["rim_grasp_point"] = np.array([-r_mid, 0.0, rim_z])
            out["rim_grasp_point_side"] = np.array([0.0, r_mid, rim_z])
            hole = _handle_hole(params)
            z_ax = np.array([0.0, 1.0, 0.0])
            x_ax = hole["e_out"]
            y_ax = np.cross(z_ax, x_ax)
            T = np.eye(4)
            T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x_ax, y_ax, z_ax, hole["centre"]
            out["T_obj_handle"] = T
            out["handle_hole_size"] = np.array([hole["depth"], hole["height"]])
            out["handle_hole_clearance"] = np.float64(hole["clearance"])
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
