"""Distributions of the rich family (`shapes_rich.py`): `sample_params(category, seed)`.

U[a, b] uniform, lengths in metres. A draw that violates a constraint is redrawn from the same
generator, so the result is a deterministic function of the seed. Every object is finally
scaled by (s_x, s_y, 1) (anisotropic scaling).

  mug (kind: straight 0.2, tapered 0.2, barrel 0.2, conical 0.15, stein 0.1, square 0.15)
    height H U[0.07, 0.14] (stein U[0.10, 0.14]); width / height U[0.6, min(1.5, 0.115 / H)]
    (width = the body's largest diameter after scaling, at most 11.5 cm; stein U[0.6, 0.8]);
    taper top/bottom radius: tapered U[1.05, 1.25] or
    U[0.82, 0.95], conical U[1.3, 1.7] or U[0.65, 0.8], barrel bulge U[0.06, 0.14] x radius,
    stein: base band U[0.05, 0.12] x radius over the lowest U[6, 12] % of the height; square:
    rounded-square cross-section, corner radius U[0.35, 0.8] x half-width.
    wall thickness U[0.0025, 0.008]; bottom U[0.005, 0.012]; rim rounded (0.7) or flat;
    foot ring (0.3): height U[0.002, 0.005], width U[0.003, 0.006]; s_x, s_y U[0.92, 1.08].
    handle (kind: C 0.3, D 0.2, square 0.15, ring 0.1, angular 0.25): attached at heights
    z_top = H - U[0.008, 0.035] and z_bottom = z_top - chord, chord U[0.035, 0.85 H]; it leaves
    the wall along the wall normal, protrudes U[0.018, 0.042] beyond its exit points;
    half-thickness U[0.003, 0.007] in its plane, half-width U[0.004, 0.011], cross-section
    corner radius U[0.4, 1] x the smaller half size. C, D and square are superellipse halves of
    exponent 2, U[3, 4.5] and U[6, 9] whose centre lies U[-0.15, 0.1] of their half-width
    beyond the attachment chord; ring: a superellipse (exponent U[2, 2.6]) whose centre
    lies U[0.2, 0.55] of its half-width beyond the attachment chord (more than half a loop);
    angular: one or two straight corners. Kept only if the handle ends sink into the wall, no
    handle point enters the cavity, the handle stays within 2 mm of the top and the table, and
    a 1 cm peg passes the hole with 1.5 mm clearance (as the v1 family).
  bowl (kind: round 0.3, conical 0.15, flat 0.25, ramekin 0.15, deep 0.15)
    diameter U[0.08, 0.22] (ramekin U[0.08, 0.12]); height / radius: round U[0.45, 0.8],
    conical U[0.4, 0.75], flat U[0.3, 0.55], ramekin U[0.8, 1.15], deep U[0.85, 1.1];
    flat bottom radius / radius: round U[0.2, 0.45], conical U[0.25, 0.45], flat U[0.45, 0.7],
    ramekin U[0.82, 0.92], deep U[0.3, 0.5]; outer curve a superellipse quarter of exponent
    round U[1.8, 2.4], conical 1, flat U[2.5, 4], ramekin U[4, 6], deep U[1.8, 3], its rim end
    at U[60, 90] degrees (ramekin 90); wall U[0.0025, 0.007] (ramekin U[0.005, 0.009]); rim
    thickness U[1, 2.2] x wall over the top quarter; rim rounded (0.7) or flat; foot ring
    (0.45, not ramekins): height U[0.003, 0.015], outer radius U[0.85, 1] x bottom radius, ring
    width U[0.003, 0.008]; s_x, s_y U[0.94, 1.06]; the diameter drawn is the scaled one.
  bottle (closed solids; kind: wine 0.2, beer 0.2, water 0.2, sauce 0.2, squeeze 0.2)
    wine: H U[0.26, 0.32], radius U[0.034, 0.042], body U[0.52, 0.62] H, round shoulder, long
      neck, lip bead, punt (0.7); beer: H U[0.18, 0.25], radius U[0.028, 0.034]; water: H
      U[0.16, 0.30], radius U[0.030, 0.037], 0-3 grooves, short dome shoulder, neck ring and
      screw cap; sauce: H U[0.12, 0.24], rectangular (0.7; half-extents U[0.022, 0.036] and
      U[0.5, 0.85] of that) or round body, flip cap U[0.014, 0.022] radius, U[0.02, 0.035]
      tall; squeeze: H U[0.10, 0.22], radius U[0.022, 0.034], cap and conical nozzle.
    Oval (s_y U[0.65, 0.9]) with probability 0.3 for water, round sauce and squeeze bottles, else
    s_x, s_y U[0.96, 1.04]. Neck and cap diameters stay below 5 cm (graspable).
"""

from __future__ import annotations

import numpy as np

from ndfjax import shapes as _v1
from ndfjax import shapes_rich as rich
from ndfjax import shapes_rich_host as host

_MUG_LEVELS = 10
_BOWL_LEVELS = 12
_MUG_MAX_WIDTH_M = 0.115  # the widest real mugs; width / height 1.5 applies to short mugs
PEG_CLEARANCE_M = _v1.PEG_RADIUS_M + _v1.HOLE_CLEARANCE_M


def _pick(rng, table: dict) -> str:
    names = list(table)
    weights = np.asarray(list(table.values()), np.float64)
    return names[int(rng.choice(len(names), p=weights / weights.sum()))]


def _resample(curve: np.ndarray, n: int) -> np.ndarray:
    """n points at equal arclength along a polyline (n, 2)."""
    seg = np.linalg.norm(np.diff(curve, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.linspace(0.0, s[-1], n)
    return np.column_stack([np.interp(t, s, curve[:, 0]), np.interp(t, s, curve[:, 1])])


def _simplify(curve: np.ndarray, k: int) -> np.ndarray:
    """k points of a fine polyline, keeping the ends, added where the deviation is largest."""
    keep = [0, len(curve) - 1]
    while len(keep) < k:
        keep.sort()
        best, best_d = None, -1.0
        for a, b in zip(keep[:-1], keep[1:], strict=True):
            if b - a < 2:
                continue
            e = curve[b] - curve[a]
            w = curve[a + 1 : b] - curve[a]
            d = np.abs(w[:, 0] * e[1] - w[:, 1] * e[0]) / max(np.linalg.norm(e), 1e-12)
            i = int(np.argmax(d))
            if d[i] > best_d:
                best, best_d = a + 1 + i, d[i]
        if best is None:
            break
        keep.append(best)
    return curve[sorted(keep)]


def _normals(curve: np.ndarray) -> np.ndarray:
    """Unit left normals (pointing into the solid for a wall drawn bottom to top) of a polyline."""
    t = np.gradient(curve, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    return np.column_stack([-t[:, 1], t[:, 0]])


def _rim(outer_top, inner_top, rounded: bool) -> list:
    if not rounded:
        return []
    c = 0.5 * (outer_top + inner_top)
    u = outer_top - c
    w = np.linalg.norm(u)
    v = np.array([-u[1], u[0]]) / w
    if v[1] < 0:
        v = -v
    return [c + w * (np.cos(a) * u / w + np.sin(a) * v) for a in np.deg2rad([45.0, 90.0, 135.0])]


def _hollow(category, pre, outer, inner, rim, **kw):
    verts = np.concatenate([pre, outer, np.reshape(rim, (-1, 2)), inner[::-1],
                            [(0.0, inner[0, 1])]])
    return rich.make_params(category, verts, wall_start=len(pre), n_wall=len(outer),
                            n_rim=len(rim), **kw)


# ----------------------------------------------------------------------------------------------
# Mugs


def _mug_radius(rng, kind: str, r0: float):
    """Outer radius r(s) of the body (s = z / H in [0, 1]) and a decorative band deco(s)."""
    U = rng.uniform
    if kind == "tapered":
        r1 = r0 * (U(1.05, 1.25) if rng.uniform() < 0.7 else U(0.82, 0.95))
    elif kind == "conical":
        r1 = r0 * (U(1.3, 1.7) if rng.uniform() < 0.7 else U(0.65, 0.8))
    else:
        r1 = r0 * U(0.97, 1.03)
    bulge = r0 * U(0.06, 0.14) if kind == "barrel" else 0.0
    band = r0 * U(0.05, 0.12) if kind == "stein" else 0.0
    s_band = U(0.06, 0.12)

    def body(s):
        return r0 + (r1 - r0) * s + bulge * np.sin(np.pi * s)

    def deco(s):
        return band * np.where(s < s_band, 0.5 * (1 + np.cos(np.pi * s / s_band)), 0.0)

    return body, deco


def _mug_body(rng, kind: str):
    U = rng.uniform
    h = U(0.10, 0.14) if kind == "stein" else U(0.07, 0.14)
    ratio = U(0.6, 0.8) if kind == "stein" else U(0.6, max(0.61, min(1.5, _MUG_MAX_WIDTH_M / h)))
    wall = U(0.0025, 0.008)
    bottom = U(0.005, 0.012)
    core = np.zeros(2)
    half_width = 0.5 * ratio * h
    body, deco = _mug_radius(rng, kind, 1.0)
    s = 0.5 * (1 - np.cos(np.linspace(0, np.pi, _MUG_LEVELS)))  # denser at the ends
    r_unit = body(s) + deco(s)
    r0 = half_width / r_unit.max()
    if kind == "square":
        rho_max = half_width * U(0.35, 0.8)
        core = np.full(2, half_width - rho_max)
        r0 = rho_max / r_unit.max()
    rounded = rng.uniform() < 0.7
    cap = 0.5 * wall if rounded else 0.0
    z = bottom + s * (h - cap - bottom)
    zs = z / h
    r_body = r0 * body(zs)
    r_out = r_body + r0 * deco(zs)
    slope = np.gradient(r_body, z)
    r_in = r_body - wall * np.sqrt(1 + slope**2)
    if np.any(r_in < 0.012):
        raise ValueError("mug: inner radius below 1.2 cm")
    outer, inner = np.column_stack([r_out, z]), np.column_stack([r_in, z])
    chamfer = U(0.001, 0.003)
    r_base = r0 * (body(0.0) + deco(0.0))
    if rng.uniform() < 0.3:
        fh, fw = U(0.002, 0.005), U(0.003, 0.006)
        if fh >= bottom - 0.002:
            raise ValueError("mug: foot taller than the bottom")
        rf = r_base - chamfer
        pre = [(0.0, fh), (rf - fw, fh), (rf - fw, 0.0), (rf, 0.0)]
    else:
        pre = [(0.0, 0.0), (r_base - chamfer, 0.0)]
    rim = _rim(outer[-1], inner[-1], rounded)
    return dict(pre=np.asarray(pre), outer=outer, inner=inner, rim=rim, core=core, wall=wall,
                height=h)


def _handle_curve(rng, kind: str, chord: float, prot: float) -> np.ndarray:
    """Fine (u, w) curve from (0, 0) to (0, chord), u out of the wall, w along the chord."""
    U = rng.uniform
    if kind == "angular":
        if rng.uniform() < 0.5:
            pts = [(0, 0), (prot, chord * U(0.2, 0.8)), (0, chord)]
        else:
            pts = [(0, 0), (prot * U(0.75, 1.0), chord * U(-0.05, 0.3)),
                   (prot * U(0.75, 1.0), chord * U(0.7, 1.05)), (0, chord)]
        pts = np.asarray(pts, np.float64)
        return np.concatenate([np.linspace(a, b, 40, endpoint=False) for a, b in
                               zip(pts[:-1], pts[1:], strict=True)] + [pts[-1:]])
    n = {"C": 2.0, "D": U(3.0, 4.5), "square": U(6.0, 9.0), "ring": U(2.0, 2.6)}[kind]
    lam = U(0.2, 0.55) if kind == "ring" else U(-0.15, 0.1)
    a_u = prot / (1 + lam)
    if abs(lam) >= 1:
        raise ValueError("handle: bad loop offset")
    a_w = 0.5 * chord / (1 - abs(lam) ** n) ** (1 / n)
    cs = -np.sign(lam) * abs(lam) ** (n / 2)
    phi = np.linspace(-np.arccos(cs), np.arccos(cs), 400)
    c, s = np.cos(phi), np.sin(phi)
    u = lam * a_u + a_u * np.sign(c) * np.abs(c) ** (2 / n)
    w = 0.5 * chord + a_w * np.sign(s) * np.abs(s) ** (2 / n)
    return np.column_stack([u - u[0], w - w[0] + 0.0])


def _wall_at(outer: np.ndarray, inner: np.ndarray, z: float):
    """Outer and inner radius and the outward unit normal (r, z) of the wall at height z."""
    r_o = np.interp(z, outer[:, 1], outer[:, 0])
    r_i = np.interp(z, inner[:, 1], inner[:, 0])
    dz = 1e-3
    slope = (np.interp(z + dz, outer[:, 1], outer[:, 0]) - np.interp(z - dz, outer[:, 1],
                                                                      outer[:, 0])) / (2 * dz)
    nrm = np.array([1.0, -slope]) / np.hypot(1.0, slope)
    return r_o, r_i, nrm


def _mug_handle(rng, b: dict) -> dict:
    U = rng.uniform
    h = b["height"]
    kind = _pick(rng, {"C": 0.3, "D": 0.2, "square": 0.15, "ring": 0.1, "angular": 0.25})
    a, w = U(0.003, 0.007), U(0.004, 0.011)
    rc = min(a, w) * U(0.4, 1.0)
    z_top = h - U(0.008, 0.035)
    chord = U(0.035, max(0.0351, 0.85 * h))
    z_bot = z_top - chord
    cx = float(b["core"][0])
    ends = []
    for z in (z_bot, z_top):
        r_o, r_i, nrm = _wall_at(b["outer"], b["inner"], z)
        mid = np.array([0.5 * (r_o + r_i) + cx, z])
        exit_pt = mid + nrm * (0.5 * (r_o - r_i) + a + 5e-4)
        ends.append((mid, exit_pt))
    (m_b, x_b), (m_t, x_t) = ends
    ch = x_t - x_b
    length = np.linalg.norm(ch)
    e_w = ch / length
    e_u = np.array([e_w[1], -e_w[0]])
    prot = U(0.018, 0.042)
    curve = _handle_curve(rng, kind, length, prot)
    curve = x_b[None] + curve[:, :1] * e_u[None] + curve[:, 1:] * e_w[None]
    k = rich.MAX_HANDLE_POINTS - 2
    path = np.concatenate([[m_b], _simplify(curve, k), [m_t]])
    return dict(path=path, half=(a, w), round=rc, kind=kind)


def check_mug_handle(params) -> None:
    """Raise ValueError unless the handle sinks into the wall, keeps out of the cavity and the
    table and top margins, and leaves a hole a 1 cm peg passes with 1.5 mm clearance."""
    prisms, pucks = host.handle_pieces_points(params)
    pts = host._scaled(params, np.concatenate(prisms + pucks))
    if np.min(rich.cavity_sdf_np(params, pts)) < 3e-4:
        raise ValueError("mug handle: reaches into the cavity")
    height = float(np.max(params.profile[:, 1]))
    if pts[:, 2].min() < 2e-3 or pts[:, 2].max() > height - 2e-3:
        raise ValueError("mug handle: beyond the mug's height")
    ends = host._scaled(params, np.concatenate([prisms[0][: len(prisms[0]) // 2],
                                                prisms[-1][len(prisms[-1]) // 2 :]]))
    if np.max(rich.sdf_np(params, ends, with_handle=False)) > -1e-4:
        raise ValueError("mug handle: the ends do not sink into the wall")
    hole = host.handle_hole(params)
    if hole["clearance"] < PEG_CLEARANCE_M:
        raise ValueError(f"mug handle: hole clearance {hole['clearance']:.4f} m")


def mug(rng) -> rich.RichShapeParams:
    kind = _pick(rng, {"straight": 0.2, "tapered": 0.2, "barrel": 0.2, "conical": 0.15,
                       "stein": 0.1, "square": 0.15})
    b = _mug_body(rng, kind)
    handle = _mug_handle(rng, b)
    scale = rng.uniform(0.92, 1.08, 2)
    core = np.stack([b["core"], b["core"]])
    p = _hollow("mug", b["pre"], b["outer"], b["inner"], b["rim"], core_half=core,
                scale_xy=scale, handle={k: handle[k] for k in ("path", "half", "round")})
    r_top = float(b["outer"][:, 0].max())
    width = 2 * max((r_top + b["core"][0]) * scale[0], (r_top + b["core"][1]) * scale[1])
    if not 0.6 <= width / b["height"] <= 1.5:
        raise ValueError(f"mug: width / height {width / b['height']:.2f} outside [0.6, 1.5]")
    check_mug_handle(p)
    return p


# ----------------------------------------------------------------------------------------------
# Bowls


def bowl(rng) -> rich.RichShapeParams:
    U = rng.uniform
    kind = _pick(rng, {"round": 0.3, "conical": 0.15, "flat": 0.25, "ramekin": 0.15,
                       "deep": 0.15})
    spec = {  # height/radius, bottom/radius, exponent, wall
        "round": ((0.45, 0.8), (0.2, 0.45), (1.8, 2.4), (0.0025, 0.007)),
        "conical": ((0.4, 0.75), (0.25, 0.45), (1.0, 1.0), (0.0025, 0.007)),
        "flat": ((0.3, 0.55), (0.45, 0.7), (2.5, 4.0), (0.0025, 0.007)),
        "ramekin": ((0.8, 1.15), (0.82, 0.92), (4.0, 6.0), (0.005, 0.009)),
        "deep": ((0.85, 1.1), (0.3, 0.5), (1.8, 3.0), (0.0025, 0.007)),
    }[kind]
    scale = rng.uniform(0.94, 1.06, 2)
    # The drawn diameter is the final (scaled) largest one.
    radius = 0.5 * (U(0.08, 0.12) if kind == "ramekin" else U(0.08, 0.22)) / float(scale.max())
    height = radius * U(*spec[0])
    r_b = radius * U(*spec[1])
    n = U(*spec[2])
    wall = U(*spec[3])
    th_max = np.pi / 2 if kind == "ramekin" else np.deg2rad(U(60, 90))
    foot = kind != "ramekin" and rng.uniform() < 0.45
    zf = U(0.003, 0.015) if foot else 0.0
    th = np.linspace(0.0, th_max, 300)
    x = np.sin(th) ** (2 / n)
    y = 1 - np.cos(th) ** (2 / n)
    fine = np.column_stack([r_b + (radius - r_b) * x / x[-1], zf + (height - zf) * y / y[-1]])
    rounded = rng.uniform() < 0.7
    t_rim = wall * U(1.0, 2.2)
    outer = _resample(fine, _BOWL_LEVELS)
    s = np.linspace(0, 1, _BOWL_LEVELS)
    t = wall + (t_rim - wall) * np.clip((s - 0.75) / 0.25, 0, 1) ** 2
    inner = outer + t[:, None] * _normals(outer)
    if rounded:  # the cap's half-thickness on top of the levels keeps the height
        drop = 0.5 * t_rim
        outer[-1, 1] -= drop
        inner[-1, 1] -= drop
        inner[-1, 1] = min(inner[-1, 1], outer[-1, 1])
    if np.any(inner[:, 0] < 0.005) or np.any(np.diff(inner[:, 1]) <= 0):
        raise ValueError("bowl: wall too thick for its shape")
    if foot:
        rf = r_b * U(0.85, 1.0)
        fw = U(0.003, 0.008)
        pre = [(0.0, zf), (rf - fw, zf), (rf - fw, 0.0), (rf, 0.0)]
    else:
        pre = [(0.0, 0.0)]
    rim = _rim(outer[-1], inner[-1], rounded)
    return _hollow("bowl", np.asarray(pre), outer, inner, rim, scale_xy=scale)


# ----------------------------------------------------------------------------------------------
# Bottles


def _shoulder(r_body, r_neck, z0, z1, k, n=5):
    s = np.linspace(0, 1, n + 2)[1:-1]
    return [(r_neck + (r_body - r_neck) * (1 - si**k) ** (1 / k), z0 + (z1 - z0) * si) for si in s]


def bottle(rng) -> rich.RichShapeParams:
    U = rng.uniform
    kind = _pick(rng, {"wine": 0.2, "beer": 0.2, "water": 0.2, "sauce": 0.2, "squeeze": 0.2})
    core = np.zeros(2)
    bev = 0.001
    if kind == "wine":
        H, R = U(0.26, 0.32), U(0.034, 0.042)
        z_body, sh = H * U(0.52, 0.62), H * U(0.10, 0.16)
        r_n, k = U(0.013, 0.016), U(1.5, 3.0)
        top = ("lip", r_n + U(0.002, 0.004), U(0.008, 0.012))
    elif kind == "beer":
        H, R = U(0.18, 0.25), U(0.028, 0.034)
        z_body, sh = H * U(0.45, 0.55), H * U(0.12, 0.2)
        r_n, k = U(0.011, 0.014), U(1.0, 2.0)
        top = ("lip", r_n + U(0.002, 0.003), U(0.005, 0.008))
    elif kind == "water":
        H, R = U(0.16, 0.30), U(0.030, 0.037)
        z_body, sh = H * U(0.62, 0.75), H * U(0.08, 0.14)
        r_n, k = U(0.012, 0.0145), U(1.2, 2.5)
        top = ("cap", r_n + U(0.0015, 0.003), U(0.012, 0.02))
    elif kind == "sauce":
        H = U(0.12, 0.24)
        if rng.uniform() < 0.7:
            hx = U(0.022, 0.036)
            hy = hx * U(0.5, 0.85)
            R = min(hx, hy) * U(0.45, 0.85)
            core = np.array([hx - R, hy - R])
        else:
            R = U(0.024, 0.034)
        z_body, sh = H * U(0.55, 0.7), H * U(0.08, 0.15)
        r_n, k = U(0.011, 0.016), U(1.0, 2.0)
        r_cap = min(U(0.014, 0.022), R + float(core.min()) + 0.004)
        top = ("cap", max(r_cap, r_n + 0.0015), U(0.02, 0.035))
    else:
        H, R = U(0.10, 0.22), U(0.022, 0.034)
        z_body, sh = H * U(0.6, 0.72), H * U(0.05, 0.1)
        r_n, k = U(0.010, 0.013), U(1.0, 1.6)
        top = ("nozzle", r_n + U(0.002, 0.005), U(0.012, 0.02))
    z_neck = z_body + sh
    top_kind, r_top, h_top = top
    z_top0 = H - h_top - (U(0.012, 0.025) if top_kind == "nozzle" else 0.0)
    neck_len = z_top0 - z_neck
    if neck_len < 0.004:
        raise ValueError("bottle: no room for a neck")
    r_bot = R * U(0.93, 1.0)
    ch = U(0.002, 0.006)
    if np.any(core > 0) and np.any(core < 5e-4):
        core = np.maximum(core, 5e-4)
    verts = []
    if kind == "wine" and rng.uniform() < 0.7:
        pd = U(0.01, 0.03)
        verts += [(0.0, pd), (0.45 * r_bot, 0.6 * pd), (r_bot - ch - 0.003, 0.0)]
    else:
        verts += [(0.0, 0.0)]
    verts += [(r_bot - ch, 0.0), (r_bot, ch)]
    if kind == "water":
        for zg in np.sort(U(0.2, 0.85, int(rng.integers(0, 4))) * z_body):
            d, w = U(0.0015, 0.003), U(0.002, 0.004)
            r_g = r_bot + (R - r_bot) * zg / z_body
            if zg - w > verts[-1][1] + 0.003:
                verts += [(r_g, zg - w), (r_g - d, zg), (r_g, zg + w)]
    verts += [(R, z_body)] + _shoulder(R, r_n, z_body, z_neck, k) + [(r_n, z_neck)]
    if kind == "water" and neck_len > 0.008:
        zr = z_neck + 0.5 * neck_len
        verts += [(r_n, zr), (r_n + 0.003, zr), (r_n + 0.003, zr + 0.0015), (r_n, zr + 0.0015)]
    if top_kind == "lip":
        verts += [(r_n, z_top0), (r_top, z_top0 + bev), (r_top, H - bev), (r_top - bev, H)]
    elif top_kind == "cap":
        verts += [(r_n, z_top0), (r_top, z_top0), (r_top, H - bev), (r_top - bev, H)]
    else:
        z_c1 = z_top0 + h_top
        r_tip = U(0.002, 0.004)
        verts += [(r_n, z_top0), (r_top, z_top0), (r_top, z_c1), (0.6 * r_top, z_c1),
                  (r_tip, H)]
    verts += [(0.0, H)]
    oval = kind in ("water", "sauce", "squeeze") and not np.any(core > 0) and rng.uniform() < 0.3
    scale = np.array([1.0, U(0.65, 0.9)]) if oval else U(0.96, 1.04, 2)
    has_core = bool(np.any(core > 0))
    core_half = np.stack([core, np.full(2, 5e-4)]) if has_core else np.zeros((2, 2))
    body_r = R + float(core.max())
    landmarks = (z_neck, z_top0, r_n, r_top, body_r, z_body)
    return rich.make_params("bottle", np.asarray(verts),
                            core_z=(z_body, z_neck) if has_core else (0.0, 0.0),
                            core_half=core_half, scale_xy=scale, landmarks=landmarks)


_DRAW = {"mug": mug, "bowl": bowl, "bottle": bottle}


def sample_params(category: str, seed: int) -> rich.RichShapeParams:
    """One rich-family object of `category`, deterministic in `seed`."""
    if category not in _v1.CATEGORIES:
        raise ValueError(f"unknown category {category!r}; use one of {_v1.CATEGORIES}")
    rng = np.random.default_rng([seed, 0x51C4])  # a stream of its own, unlike v1's
    last = None
    for _ in range(300):
        try:
            return _DRAW[category](rng)
        except ValueError as err:  # a draw outside the constraints: redraw
            last = err
    raise RuntimeError(f"sample_params({category!r}, {seed}, family='rich') found no valid "
                       f"draw: {last}")
