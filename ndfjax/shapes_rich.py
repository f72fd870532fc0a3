"""The "rich" procedural family: many kinds of mugs, bowls and bottles, drawn from real objects.

`ndfjax.shapes` serves both families; pick this one with `shapes.sample_params(category, seed,
family="rich")`. Every other function of `ndfjax.shapes` (sdf, occupancy, bounding_box, mesh,
collision_pieces, semantic_frames, sdf_np, volume) sees from the params' type which family they
belong to. This module holds the parameters, the JAX SDF and the builders; the host side (mesh,
collision pieces, semantic frames) is in `shapes_rich_host.py`, the distributions in
`shapes_rich_sample.py`.

Geometry (pre-scale frame, metres; origin at the bottom centre, z up, handle towards +x):
  * Body: a closed profile polygon in the (rho, z) half-plane (up to MAX_VERTICES vertices),
    swept not about the z axis alone but about a rectangle ("core") of half-extents c(z):
    a point p lies at profile coordinates (rho, z) with rho = distance from (p_x, p_y) to the
    rectangle [-c_x, c_x] x [-c_y, c_y]. c = 0 gives a solid of revolution; a constant c > 0
    gives a rounded-rectangle cross-section (square mugs, rectangular bottles); c(z) is constant
    below core_z[0], linear between core_z[0] and core_z[1], constant above (a rectangular bottle
    body that becomes a round neck over its shoulder).
  * Handle (mugs): a polyline centreline in the x-z plane (up to MAX_HANDLE_POINTS points) swept
    with a rounded-rectangle cross-section (half-thickness a in the plane, half-width b along y,
    corner radius handle_round): one flat-ended prism per segment and a round "puck" (the
    cross-section revolved about the y axis) at each interior point, so the bends are round. The
    two end segments run along the wall normal from the wall's mid-surface outwards, so their
    flat ends sit inside the wall.
  * Anisotropic scaling: the whole object is finally scaled by (scale_xy[0], scale_xy[1], 1)
    (oval cross-sections).

SDF accuracy: the profile's 2-D polygon distance is exact; the map p -> (rho, z) is 1-Lipschitz
when c is constant, and has Lipschitz constant L(k) (k = |dc/dz| on the ramp, see `_core_lipschitz`)
otherwise, so the body value is divided by L; inside the core (rho = 0) the value underestimates
the depth. The handle's prisms and pucks have exact SDFs; their union (min) and the union with
the body are exact outside and conservative inside. The scale is undone by multiplying by
min(scale_x, scale_y, 1). So |sdf| <= the true distance everywhere (sphere tracing never
overshoots), and sdf is exact for unscaled objects of revolution outside the handle's joints.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ndfjax import shapes as _v1

MAX_VERTICES = 32  # P: profile polygon capacity (the sampler uses at most 32: footed bowls)
MAX_HANDLE_POINTS = 14  # H: handle centreline capacity (padded by repeating the last point)
N_LANDMARKS = 6
_FAR = 1.0  # distance of a masked-out primitive, metres


class RichShapeParams(NamedTuple):
    """One object of the rich family; fixed-shape arrays, the same structure for every category.

    Attributes:
      category: () int32, index into shapes.CATEGORIES.
      profile: (P, 2) float32 (rho, z) polygon, pre-scale metres; padded by repeating vertex 0.
      n_vertices: () int32 valid profile vertices. Vertex 0 and vertex n-1 lie on the axis.
      wall_start: () int32, hollow objects: index of the first outer wall level.
      n_wall: () int32 paired outer/inner wall levels (0 for bottles).
      n_rim: () int32 vertices of the rim cap between the top outer and the top inner level;
        inner level i is profile[wall_start + 2 n_wall + n_rim - 1 - i].
      core_z: (2,) float32 heights where the core starts and ends its ramp (z0 <= z1).
      core_half: (2, 2) float32 core half-extents (c_x, c_y) at core_z[0] and core_z[1].
      scale_xy: (2,) float32 final scale along x and y.
      has_handle: () float32, 1 for mugs.
      handle_path: (H, 2) float32 (x, z) centreline points, pre-scale; padded with the last one.
      handle_n: () int32 valid centreline points.
      handle_half: (2,) float32 cross-section half-thickness a (in the x-z plane) and
        half-width b (along y).
      handle_round: () float32 corner radius of the cross-section (<= min(a, b)).
      landmarks: (N_LANDMARKS,) float32 pre-scale heights and radii for semantic frames
        (bottle: neck bottom z, neck top z, neck radius, lip radius, body radius, shoulder z).
    """

    category: np.ndarray
    profile: np.ndarray
    n_vertices: np.ndarray
    wall_start: np.ndarray
    n_wall: np.ndarray
    n_rim: np.ndarray
    core_z: np.ndarray
    core_half: np.ndarray
    scale_xy: np.ndarray
    has_handle: np.ndarray
    handle_path: np.ndarray
    handle_n: np.ndarray
    handle_half: np.ndarray
    handle_round: np.ndarray
    landmarks: np.ndarray


# ----------------------------------------------------------------------------------------------
# Signed distance (array-module generic: numpy on the host, jax.numpy in jit)


def _core_at(xp, params, z):
    """(N, 2) core half-extents at heights z (N,)."""
    z0, z1 = params.core_z[0], params.core_z[1]
    span = z1 - z0
    t = xp.clip((z - z0) / xp.where(span > 0, span, 1.0), 0.0, 1.0)
    t = xp.where(span > 0, t, 0.0)
    c0, c1 = params.core_half[0], params.core_half[1]
    return c0[None] + (c1 - c0)[None] * t[:, None]


def _core_lipschitz(xp, params):
    """Lipschitz constant of p -> (rho, z): largest singular value of [[1, k], [0, 1]]."""
    span = params.core_z[1] - params.core_z[0]
    dc = params.core_half[1] - params.core_half[0]
    k = _v1._safe_sqrt(xp, xp.sum(dc * dc)) / xp.where(span > 0, span, 1.0)
    k = xp.where(span > 0, k, 0.0)
    return xp.sqrt(0.5 * (2.0 + k * k + xp.sqrt(k**4 + 4.0 * k * k)))


def _rounded_rect(xp, u, v, half, rc):
    """2-D SDF of the rounded rectangle |u| <= a, |v| <= b (corner radius rc) at (u, v)."""
    qx = xp.abs(u) - half[0] + rc
    qy = xp.abs(v) - half[1] + rc
    out = _v1._safe_sqrt(xp, xp.maximum(qx, 0.0) ** 2 + xp.maximum(qy, 0.0) ** 2)
    return out + xp.minimum(xp.maximum(qx, qy), 0.0) - rc


def _handle_sdf(xp, params, q):
    """SDF of the swept handle (union of prisms and pucks) at pre-scale points q (N, 3)."""
    path = params.handle_path  # (H, 2)
    n = params.handle_n
    a_pt, b_pt = path[:-1], path[1:]  # (H-1, 2)
    e = b_pt - a_pt
    seg_len = _v1._safe_sqrt(xp, xp.sum(e * e, axis=-1))  # (H-1,)
    ok_len = seg_len > 1e-6
    e_hat = e / xp.where(ok_len, seg_len, 1.0)[:, None]
    n_hat = xp.stack([-e_hat[:, 1], e_hat[:, 0]], axis=-1)
    q_xz = xp.stack([q[:, 0], q[:, 2]], axis=-1)  # (N, 2)
    y = q[:, 1:2]
    rel = q_xz[:, None, :] - a_pt[None]  # (N, H-1, 2)
    s = xp.sum(rel * e_hat[None], axis=-1)
    v = xp.sum(rel * n_hat[None], axis=-1)
    d_cs = _rounded_rect(xp, v, y, params.handle_half, params.handle_round)
    w2 = xp.abs(s - 0.5 * seg_len[None]) - 0.5 * seg_len[None]
    d_prism = _v1._safe_sqrt(xp, xp.maximum(d_cs, 0.0) ** 2 + xp.maximum(w2, 0.0) ** 2)
    d_prism = d_prism + xp.minimum(xp.maximum(d_cs, w2), 0.0)
    idx = xp.arange(path.shape[0])
    seg_ok = (idx[:-1] < n - 1) & ok_len
    d_prism = xp.where(seg_ok[None], d_prism, _FAR)
    dp = q_xz[:, None, :] - path[None]  # (N, H, 2)
    rho = _v1._safe_sqrt(xp, xp.sum(dp * dp, axis=-1))
    d_puck = _rounded_rect(xp, rho, y, params.handle_half, params.handle_round)
    puck_ok = (idx >= 1) & (idx <= n - 2)
    d_puck = xp.where(puck_ok[None], d_puck, _FAR)
    return xp.minimum(xp.min(d_prism, axis=-1), xp.min(d_puck, axis=-1))


def body_rho_z(xp, params, q):
    """(N, 2) profile coordinates (rho, z) of pre-scale points q (N, 3)."""
    c = _core_at(xp, params, q[:, 2])
    dx = xp.maximum(xp.abs(q[:, 0]) - c[:, 0], 0.0)
    dy = xp.maximum(xp.abs(q[:, 1]) - c[:, 1], 0.0)
    return xp.stack([_v1._safe_sqrt(xp, dx * dx + dy * dy), q[:, 2]], axis=-1)


def _sdf_points(xp, params, p, with_handle=True):
    """SDF for points p (N, 3) of one rich object (numpy or jax.numpy)."""
    sx, sy = params.scale_xy[0], params.scale_xy[1]
    q = p / xp.stack([sx, sy, 1.0 + 0.0 * sx])[None]
    d = _v1._polygon_sdf(xp, params.profile, body_rho_z(xp, params, q)) / _core_lipschitz(
        xp, params
    )
    if with_handle:
        d = xp.where(params.has_handle > 0.5, xp.minimum(d, _handle_sdf(xp, params, q)), d)
    return d * xp.minimum(xp.minimum(sx, sy), 1.0)


def sdf(params: RichShapeParams, p_obj: jax.Array) -> jax.Array:
    """Signed distance bound (metres, negative inside) at one object-frame point (3,)."""
    params = jax.tree.map(jnp.asarray, params)
    return _sdf_points(jnp, params, jnp.asarray(p_obj, jnp.float32)[None])[0]


def sdf_np(params: RichShapeParams, points_obj: np.ndarray, with_handle: bool = True) -> np.ndarray:
    """Host (NumPy float64) `sdf` for points (N, 3); `with_handle=False` gives the body alone."""
    params = jax.tree.map(lambda x: np.asarray(x, np.float64), params)
    pts = np.asarray(points_obj, np.float64).reshape(-1, 3)
    return _sdf_points(np, params, pts, with_handle)


def bounding_box(params: RichShapeParams):
    """Conservative object-frame box (lo (3,), hi (3,)), metres; jax.numpy, jit/vmap-safe."""
    params = jax.tree.map(jnp.asarray, params)
    prof = params.profile
    c_max = jnp.max(params.core_half, axis=0)  # (2,)
    r_max = jnp.max(prof[:, 0])
    z_max = jnp.max(prof[:, 1])
    has = params.has_handle > 0.5
    pad = jnp.max(params.handle_half)
    hx = jnp.max(params.handle_path[:, 0]) + pad
    hz = jnp.max(params.handle_path[:, 1]) + pad
    hy = params.handle_half[1]
    x_hi = jnp.where(has, jnp.maximum(r_max + c_max[0], hx), r_max + c_max[0])
    y_hi = jnp.where(has, jnp.maximum(r_max + c_max[1], hy), r_max + c_max[1])
    z_hi = jnp.where(has, jnp.maximum(z_max, hz), z_max)
    sx, sy = params.scale_xy[0], params.scale_xy[1]
    margin = 1e-3
    lo = jnp.stack([-(r_max + c_max[0]) * sx, -y_hi * sy, 0.0 * sx]) - margin
    hi = jnp.stack([x_hi * sx, y_hi * sy, z_hi]) + margin
    return lo, hi


# ----------------------------------------------------------------------------------------------
# Builders (validated; raise ValueError on degenerate input)


def _pad(arr: np.ndarray, capacity: int, what: str, repeat_first: bool) -> tuple[np.ndarray, int]:
    arr = np.asarray(arr, np.float64)
    n = len(arr)
    if n > capacity:
        raise ValueError(f"{what}: {n} points, more than the capacity {capacity}")
    out = np.repeat(arr[:1] if repeat_first else arr[-1:], capacity, axis=0)
    out[:n] = arr
    return out.astype(np.float32), n


def refine_at_heights(verts: np.ndarray, heights) -> np.ndarray:
    """Insert a vertex wherever a profile edge crosses one of `heights` strictly inside it.

    The mesh is built from rings at the profile vertices, so the core's ramp knots must be
    vertices of every edge they cross for the mesh and the SDF to describe the same surface.
    """
    verts = np.asarray(verts, np.float64)
    out = []
    n = len(verts)
    for i in range(n):
        a, b = verts[i], verts[(i + 1) % n]
        out.append(a)
        if i == n - 1:  # the closing edge lies on the axis: not surface
            break
        cuts = [h for h in heights if min(a[1], b[1]) + 1e-7 < h < max(a[1], b[1]) - 1e-7]
        cuts.sort(reverse=bool(a[1] > b[1]))
        for h in cuts:
            t = (h - a[1]) / (b[1] - a[1])
            out.append(a + t * (b - a))
    return np.asarray(out)


def make_params(
    category: str,
    verts,
    *,
    wall_start: int = 0,
    n_wall: int = 0,
    n_rim: int = 0,
    core_z=(0.0, 0.0),
    core_half=((0.0, 0.0), (0.0, 0.0)),
    scale_xy=(1.0, 1.0),
    handle=None,
    landmarks=None,
) -> RichShapeParams:
    """Validated RichShapeParams (metres); raises ValueError if degenerate.

    Args:
      category: one of shapes.CATEGORIES.
      verts: (n, 2) closed profile (rho, z), vertex 0 and n-1 on the axis, lowest z = 0.
      wall_start, n_wall, n_rim: hollow layout (see RichShapeParams).
      core_z, core_half: the core (see the module docstring); a core must be at least 0.5 mm on
        both axes where it is used, and the axis vertices' neighbours must lie at their height.
      scale_xy: final (x, y) scale.
      handle: None, or dict(path=(m, 2) centreline, half=(a, b), round=rc).
      landmarks: (<= N_LANDMARKS,) category-specific values (see RichShapeParams).
    """
    what = f"shapes_rich.make_params({category})"
    if category not in _v1.CATEGORIES:
        raise ValueError(f"{what}: unknown category; use one of {_v1.CATEGORIES}")
    core_half = np.asarray(core_half, np.float64)
    core_z = np.asarray(core_z, np.float64)
    if core_half.shape != (2, 2) or core_z.shape != (2,) or core_z[1] < core_z[0]:
        raise ValueError(f"{what}: core_half must be (2, 2) and core_z (z0 <= z1)")
    has_core = bool(np.any(core_half > 0))
    if has_core:
        if np.any(core_half < 5e-4):
            raise ValueError(f"{what}: a core needs half-extents >= 0.5 mm on both axes")
        if core_z[1] == core_z[0] and not np.allclose(core_half[0], core_half[1]):
            raise ValueError(f"{what}: a core ramp needs core_z[1] > core_z[0]")
        verts = refine_at_heights(verts, core_z)
    verts = np.asarray(verts, np.float64)
    _v1._check_profile(verts, what)
    if verts[0, 0] > 1e-9 or verts[-1, 0] > 1e-9:
        raise ValueError(f"{what}: the first and last profile vertices must lie on the axis")
    if np.any(verts[1:-1, 0] < 1e-6):
        raise ValueError(f"{what}: only the first and last profile vertices may lie on the axis")
    flat_ends = abs(verts[1, 1] - verts[0, 1]) < 1e-9 and abs(verts[-2, 1] - verts[-1, 1]) < 1e-9
    if has_core and not flat_ends:
        raise ValueError(f"{what}: with a core, the axis vertices need horizontal neighbour edges")
    scale_xy = np.asarray(scale_xy, np.float64)
    if scale_xy.shape != (2,) or np.any(scale_xy <= 0):
        raise ValueError(f"{what}: scale_xy must be two positive numbers")
    profile, n = _pad(verts, MAX_VERTICES, what, repeat_first=True)
    h = handle or {}
    path = np.asarray(h.get("path", np.zeros((2, 2))), np.float64)
    half = np.asarray(h.get("half", (0.004, 0.004)), np.float64)
    rc = float(h.get("round", 0.002))
    if handle is not None:
        if len(path) < 3:
            raise ValueError(f"{what}: a handle path needs at least 3 points")
        if np.any(np.linalg.norm(np.diff(path, axis=0), axis=1) < 1e-5):
            raise ValueError(f"{what}: the handle path has a zero-length segment")
        if np.any(half <= 0) or not 0 <= rc <= half.min():
            raise ValueError(f"{what}: handle half sizes must be > 0 and 0 <= round <= min(half)")
    path_p, n_path = _pad(path, MAX_HANDLE_POINTS, what + " handle", repeat_first=False)
    lm = np.zeros(N_LANDMARKS)
    if landmarks is not None:
        lm[: len(landmarks)] = landmarks
    f32 = np.float32
    return RichShapeParams(
        category=np.int32(_v1.CATEGORIES.index(category)),
        profile=profile,
        n_vertices=np.int32(n),
        wall_start=np.int32(wall_start),
        n_wall=np.int32(n_wall),
        n_rim=np.int32(n_rim),
        core_z=core_z.astype(f32),
        core_half=core_half.astype(f32),
        scale_xy=scale_xy.astype(f32),
        has_handle=f32(1.0 if handle is not None else 0.0),
        handle_path=path_p,
        handle_n=np.int32(n_path if handle is not None else 2),
        handle_half=half.astype(f32),
        handle_round=f32(rc),
        landmarks=lm.astype(f32),
    )


def outer_wall(params: RichShapeParams) -> np.ndarray:
    """(n_wall, 2) outer wall levels (rho, z), bottom to top (hollow objects)."""
    s, m = int(params.wall_start), int(params.n_wall)
    return np.asarray(params.profile[s : s + m], np.float64)


def inner_wall(params: RichShapeParams) -> np.ndarray:
    """(n_wall, 2) inner wall levels (rho, z), bottom to top, paired with `outer_wall`."""
    s, m, k = int(params.wall_start), int(params.n_wall), int(params.n_rim)
    return np.asarray(params.profile[s + m + k : s + 2 * m + k][::-1], np.float64)


def rim_cap(params: RichShapeParams) -> np.ndarray:
    """(n_rim, 2) rim cap vertices from the outer to the inner side."""
    s, m, k = int(params.wall_start), int(params.n_wall), int(params.n_rim)
    return np.asarray(params.profile[s + m : s + m + k], np.float64)


def cavity_polygon(params: RichShapeParams) -> np.ndarray:
    """(rho, z) polygon of the open cavity of a hollow object, closed 5 cm above the top."""
    inner = inner_wall(params)
    top = float(np.max(params.profile[:, 1])) + 0.05
    return np.concatenate([[(0.0, inner[0, 1])], inner, [(inner[-1, 0], top), (0.0, top)]])


def cavity_sdf_np(params: RichShapeParams, points_obj: np.ndarray) -> np.ndarray:
    """Signed distance bound to the open cavity (negative inside it) at object-frame points
    (N, 3); the checks that keep handles and collision pieces out of the cavity use it."""
    p64 = jax.tree.map(lambda x: np.asarray(x, np.float64), params)
    pts = np.asarray(points_obj, np.float64).reshape(-1, 3)
    q = pts / np.array([p64.scale_xy[0], p64.scale_xy[1], 1.0])
    d = _v1._polygon_sdf(np, cavity_polygon(params), body_rho_z(np, p64, q), skip_axis=False)
    return d / _core_lipschitz(np, p64) * min(float(p64.scale_xy.min()), 1.0)
