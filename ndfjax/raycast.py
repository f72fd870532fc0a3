"""Sphere tracing of a signed distance function from camera pixels: depth images and hit points.

Everything here is pure JAX and written for one ray or one camera; batch with `jax.vmap`.
The camera model is the one of `ndfjax/cameras.py` (MuJoCo convention: the camera looks along its
local -z axis, +y is image up; pixel (u, v) = (column, row) with centres at +0.5; depth is metric
z-depth). `Camera` holds the same numbers as `cameras.CameraSpec` as JAX arrays, so a rig of several
cameras can be stacked along a leading axis and vmapped over.

The tracer (`sphere_trace`) runs a fixed number of steps (no data-dependent Python control flow, so
it jits and vmaps). Each step advances by the SDF value, but at least by `hit_eps`, so that rays
that graze a surface or meet a conservative (under-estimating) SDF still make progress. As soon as
the SDF turns negative the surface is bracketed between the last two samples, and a bisection of
`n_refine` halvings refines it: the depth error is at most `hit_eps / 2**n_refine` plus the error of
the SDF's zero set itself (about 1 micrometre with the defaults). The price of the minimum step is
that walls thinner than `hit_eps` may be stepped through.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ndfjax import cameras as cameras_lib

SdfFn = Callable[[jax.Array], jax.Array]  # p_obj (3,) metres -> signed distance () metres

# Tracing defaults: 1 mm minimum step, bisected 10 times -> ~1 um bracket.
N_STEPS = 64
HIT_EPS_M = 1e-3
N_REFINE = 10


class Camera(NamedTuple):
    """A pinhole camera as arrays (a pytree): one camera, or a stack with a leading axis.

    Attributes:
      T_world_cam: (4, 4) camera pose (MuJoCo convention, looks along -z).
      focal_px: () focal length in pixels (square pixels).
      width: () image width in pixels, float32.
      height: () image height in pixels, float32.
      near_m: () near plane in metres.
      far_m: () far plane in metres; depth of pixels that see nothing.
    """

    T_world_cam: jax.Array
    focal_px: jax.Array
    width: jax.Array
    height: jax.Array
    near_m: jax.Array
    far_m: jax.Array


def camera_arrays(spec: cameras_lib.CameraSpec) -> Camera:
    """The arrays of one `CameraSpec` (float32)."""
    f32 = jnp.float32
    return Camera(
        T_world_cam=jnp.asarray(spec.T_world_cam, f32),
        focal_px=jnp.asarray(spec.focal_px, f32),
        width=jnp.asarray(spec.width, f32),
        height=jnp.asarray(spec.height, f32),
        near_m=jnp.asarray(spec.near_m, f32),
        far_m=jnp.asarray(spec.far_m, f32),
    )


def stack_cameras(specs: Sequence[cameras_lib.CameraSpec]) -> Camera:
    """Stack cameras along a leading axis: every field gets shape (C, ...)."""
    if len(specs) == 0:
        raise ValueError("stack_cameras: got no cameras; pass at least one CameraSpec")
    cams = [camera_arrays(s) for s in specs]
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *cams)


def _as_camera(cam: cameras_lib.CameraSpec | Camera) -> Camera:
    return camera_arrays(cam) if isinstance(cam, cameras_lib.CameraSpec) else cam


def pixel_directions_world(cam: cameras_lib.CameraSpec | Camera, uv: jax.Array) -> jax.Array:
    """World-frame viewing directions of pixels (jnp version of `cameras.pixel_directions_cam`).

    Args:
      cam: the camera (a `CameraSpec` or one `Camera`).
      uv: (..., 2) pixel coordinates (column, row); integer values hit pixel centres.

    Returns:
      (..., 3) world directions scaled so that a pixel of z-depth `depth_m` sees the world point
      `camera position + depth_m * direction` (the camera-frame direction has z = -1; not unit).
    """
    cam = _as_camera(cam)
    uv = jnp.asarray(uv, jnp.float32)
    x = (uv[..., 0] + 0.5 - 0.5 * cam.width) / cam.focal_px
    y = -(uv[..., 1] + 0.5 - 0.5 * cam.height) / cam.focal_px
    d_cam = jnp.stack([x, y, -jnp.ones_like(x)], axis=-1)  # (..., 3)
    return d_cam @ cam.T_world_cam[:3, :3].T


def project_points(
    cam: cameras_lib.CameraSpec | Camera, points_world: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Project world points to continuous pixel coordinates (jnp `cameras.project_world`).

    Returns:
      uv: (..., 2) pixel coordinates (column, row), pixel centres at integers.
      depth_m: (...,) z-depth; negative means behind the camera.
    """
    cam = _as_camera(cam)
    R, t = cam.T_world_cam[:3, :3], cam.T_world_cam[:3, 3]
    p_cam = (points_world - t) @ R
    depth = -p_cam[..., 2]
    u = cam.focal_px * p_cam[..., 0] / depth + 0.5 * cam.width - 0.5
    v = -cam.focal_px * p_cam[..., 1] / depth + 0.5 * cam.height - 0.5
    return jnp.stack([u, v], axis=-1), depth


def ray_box_interval(
    origin: jax.Array, direction: jax.Array, box_lo: jax.Array, box_hi: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Slab test of a ray against an axis-aligned box (all in the same frame).

    Args:
      origin: (3,) ray origin.
      direction: (3,) ray direction (any non-zero length; t is in units of its length).
      box_lo, box_hi: (3,) box corners.

    Returns:
      t_enter: () ray parameter where the ray enters the box (negative if the origin is inside).
      t_exit: () where it leaves.
      hits: () bool, whether the line meets the box at some t_exit >= max(t_enter, 0).
    """
    # A zero direction component would give 0 * inf = NaN on the slab boundary; nudge it instead.
    safe_dir = jnp.where(jnp.abs(direction) < 1e-12, 1e-12, direction)
    inv = 1.0 / safe_dir
    t0 = (box_lo - origin) * inv
    t1 = (box_hi - origin) * inv
    t_enter = jnp.max(jnp.minimum(t0, t1))
    t_exit = jnp.min(jnp.maximum(t0, t1))
    return t_enter, t_exit, (t_exit >= t_enter) & (t_exit >= 0.0)


def sphere_trace(
    sdf_fn: SdfFn,
    origin: jax.Array,
    direction: jax.Array,
    t_min: jax.Array | float,
    t_max: jax.Array | float,
    n_steps: int = N_STEPS,
    hit_eps: float = HIT_EPS_M,
    n_refine: int = N_REFINE,
) -> tuple[jax.Array, jax.Array]:
    """Trace one ray to the first zero crossing of an SDF.

    Args:
      sdf_fn: p (3,) metres -> () signed distance, negative inside; exact or conservative (never
        larger than the true distance). Same frame as `origin` and `direction`.
      origin: (3,) ray origin.
      direction: (3,) ray direction, any non-zero length (normalised here).
      t_min, t_max: () search interval, metres along the unit direction.
      n_steps: fixed number of marching steps.
      hit_eps: metres; the minimum step, and the SDF value below which a ray that ran out of steps
        still counts as a hit.
      n_refine: bisection halvings of the bracketing step after a sign change.

    Returns:
      t: () metres along the unit direction to the surface (t_max where there is no hit).
      hit: () bool.
    """
    origin = jnp.asarray(origin, jnp.float32)
    direction = jnp.asarray(direction, jnp.float32)
    unit = direction / jnp.linalg.norm(direction)
    t_min = jnp.asarray(t_min, jnp.float32)
    t_max = jnp.asarray(t_max, jnp.float32)

    def f(t):
        return sdf_fn(origin + t * unit)

    def march(_, state):
        t_prev, t, d, found = state
        d_new = f(t)
        crossed = (d_new < 0.0) & ~found & (t <= t_max)
        found_new = found | crossed
        step = jnp.maximum(d_new, hit_eps)
        advance = ~found_new & (t <= t_max)
        # Invariant: d == f(t_prev) >= 0, the last sample known to be outside.
        return (
            jnp.where(advance, t, t_prev),
            jnp.where(advance, t + step, t),
            jnp.where(advance, d_new, d),
            found_new,
        )

    d0 = jnp.asarray(jnp.inf, jnp.float32)
    t_prev, t, d_last, found = jax.lax.fori_loop(
        0, n_steps, march, (t_min, t_min, d0, jnp.asarray(False))
    )

    # Bisection on [t_prev, t]: f(t_prev) >= 0 > f(t) when found.
    def bisect(_, bracket):
        lo, hi = bracket
        mid = 0.5 * (lo + hi)
        inside = f(mid) < 0.0
        return jnp.where(inside, lo, mid), jnp.where(inside, mid, hi)

    lo, hi = jax.lax.fori_loop(0, n_refine, bisect, (t_prev, t))
    t_found = 0.5 * (lo + hi)
    near_miss = ~found & (d_last < hit_eps) & (t_prev <= t_max)
    hit = found | near_miss
    t_out = jnp.where(found, t_found, jnp.where(near_miss, t_prev, t_max))
    return t_out, hit


def trace_rays_posed(
    sdf_fn: SdfFn,
    T_world_obj: jax.Array,
    origin_world: jax.Array,
    direction_world: jax.Array,
    box_obj: tuple[jax.Array, jax.Array] | None,
    t_min: jax.Array | float,
    t_max: jax.Array | float,
    n_steps: int = N_STEPS,
    hit_eps: float = HIT_EPS_M,
    n_refine: int = N_REFINE,
) -> tuple[jax.Array, jax.Array]:
    """Trace one world-frame ray against an SDF defined in the object frame of a posed object.

    The ray is moved into the object frame (rigid, so distances are unchanged) and, if `box_obj` is
    given, clipped to the object's bounding box so that tracing starts at the box entry.

    Args:
      sdf_fn: p_obj (3,) -> () signed distance in the object frame.
      T_world_obj: (4, 4) object pose.
      origin_world, direction_world: (3,) ray (direction of any non-zero length).
      box_obj: (lo (3,), hi (3,)) object-frame bounding box containing the zero set, or None.
      t_min, t_max: () metres along the unit direction.

    Returns:
      t: () metres along the unit direction (t_max where no hit); hit: () bool.
    """
    R, p = T_world_obj[:3, :3], T_world_obj[:3, 3]
    origin_obj = (origin_world - p) @ R
    unit_obj = direction_world @ R
    unit_obj = unit_obj / jnp.linalg.norm(unit_obj)
    t_min = jnp.asarray(t_min, jnp.float32)
    t_max = jnp.asarray(t_max, jnp.float32)
    if box_obj is None:
        return sphere_trace(sdf_fn, origin_obj, unit_obj, t_min, t_max, n_steps, hit_eps, n_refine)
    lo, hi = box_obj
    t_enter, t_exit, in_box = ray_box_interval(origin_obj, unit_obj, lo, hi)
    t_start = jnp.maximum(t_enter, t_min)
    t_stop = jnp.minimum(t_exit, t_max)
    t, hit = sphere_trace(sdf_fn, origin_obj, unit_obj, t_start, t_stop, n_steps, hit_eps, n_refine)
    hit = hit & in_box & (t_start <= t_stop)
    return jnp.where(hit, t, t_max), hit


def render_depth(
    sdf_fn: SdfFn,
    T_world_obj: jax.Array,
    cam: cameras_lib.CameraSpec | Camera,
    uv: jax.Array | None = None,
    box_obj: tuple[jax.Array, jax.Array] | None = None,
    n_steps: int = N_STEPS,
    hit_eps: float = HIT_EPS_M,
    n_refine: int = N_REFINE,
) -> tuple[jax.Array, jax.Array]:
    """Metric z-depth of a posed SDF seen from one camera.

    Args:
      sdf_fn: p_obj (3,) -> () signed distance in the object frame.
      T_world_obj: (4, 4) object pose.
      cam: the camera. For a full image (`uv=None`) it must be a `CameraSpec` (static size).
      uv: (K, 2) pixel coordinates (column, row), or None for every pixel.
      box_obj: object-frame bounding box (lo, hi) to clip rays to (saves most steps), or None.
        Without a box, rays run from the near to the far plane, which needs many more steps.

    Returns:
      depth_m: (K,) or (H, W) z-depth; `far_m` where the ray hits nothing.
      hit: same shape, bool.
    """
    if uv is None:
        if not isinstance(cam, cameras_lib.CameraSpec):
            raise ValueError(
                "render_depth: a full image needs a CameraSpec (static width/height); "
                "pass uv (K, 2) to render selected pixels of a Camera"
            )
        rows, cols = jnp.meshgrid(jnp.arange(cam.height), jnp.arange(cam.width), indexing="ij")
        uv_flat = jnp.stack([cols.ravel(), rows.ravel()], axis=-1)
        depth, hit = render_depth(
            sdf_fn, T_world_obj, cam, uv_flat, box_obj, n_steps, hit_eps, n_refine
        )
        return depth.reshape(cam.height, cam.width), hit.reshape(cam.height, cam.width)
    camera = _as_camera(cam)
    dirs_world = pixel_directions_world(camera, uv)  # (K, 3), camera-frame z = -1
    scale = jnp.linalg.norm(dirs_world, axis=-1)  # metres along the ray per metre of z-depth
    origin = camera.T_world_cam[:3, 3]

    def one(d, s):
        t, hit = trace_rays_posed(
            sdf_fn,
            T_world_obj,
            origin,
            d,
            box_obj,
            camera.near_m * s,
            camera.far_m * s,
            n_steps,
            hit_eps,
            n_refine,
        )
        return jnp.where(hit, t / s, camera.far_m), hit

    return jax.vmap(one)(dirs_world, scale)
