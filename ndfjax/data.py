"""Training data made on the fly: object poses, partial point clouds as the cameras see them, and
labelled occupancy query points. Pure JAX; jittable and vmappable over (key, params).

A sample is built in four steps:
  1. Pose (`sample_pose`). "upright": a random yaw in [-pi, pi), the object resting on the table
     plane z = 0 (the object frame's origin is the centre of its bottom) at a random (x, y) within
     `upright_xy_range_m` of the table centre. "arbitrary": a rotation uniform on SO(3); the object
     is held in the air, never intersecting the table: the lowest corner of its posed bounding box
     is placed at a height drawn from `arbitrary_lift_m` above z = 0 (the box is conservative, so
     the object itself is at or above that height), and the centre of its box at a random (x, y)
     within `arbitrary_xy_range_m` of the table centre. Both ranges lie well inside the region the
     four cameras cover (at the focus point 0.9 m away a 60-degree view spans about +-0.5 m).
     "mixed" picks "arbitrary" with probability `p_arbitrary`, else "upright".
  2. Partial cloud (`partial_cloud`). The object's bounding box is projected into each camera and
     `n_rays_per_cam` random pixels are drawn inside the projected 2-D box; their rays are sphere
     traced against the SDF (`raycast`). The object is the only thing traced, so the hits are the
     segmented object pixels, as in the reference's "1000 random segmented pixels per camera".
     Hits of the chosen cameras are fused, optionally cropped to `crop_radius_m` around their mean
     (the reference's 0.2 m crop), and `n_points` of them are drawn uniformly at random, without
     replacement when there are enough valid hits, with replacement otherwise. Depth noise, if
     any, is Gaussian along each pixel ray with std `depth_noise_std_m` (the reference added 0.1 in
     scaled units, i.e. 1 cm).
  3. Occupancy queries (`query_points`), in the object frame, then posed: a fraction
     `1 - near_fraction` uniform in the object's bounding box padded by `uniform_pad_m` (the box is
     the object's own, posed with it, as the reference's grid over the mesh box is), and
     `near_fraction` near the surface: uniform box points projected onto the surface along the SDF
     gradient (`p - sdf(p) * grad`, a few times, since the SDF may be conservative), then moved by
     isotropic Gaussian offsets, half with std `near_std_small_m` and half with `near_std_large_m`.
     Labels come from the exact `occupancy` of the shape. A shape source may instead supply its
     own labelled points (`ShapeFns.sample_queries`; the mesh datasets of `ndfjax.mesh_dataset`
     draw them from a bank labelled exactly against the mesh); they are posed the same way.
  4. Validity. A sample whose cloud has fewer than `min_valid_points` valid hits is marked
     invalid; `make_sample` resamples the pose up to `max_pose_tries` times first (a bounded
     `lax.while_loop`). Invalid clouds are all zeros, never NaN.

The shape is given by `ShapeFns` (sdf, occupancy, bounding_box over a params pytree); by default
the functions of `ndfjax.shapes`. Cameras default to `cameras.default_cameras()`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from ndfjax import cameras as cameras_lib
from ndfjax import raycast, se3, validate

POSE_MODES = ("upright", "arbitrary", "mixed")


class ShapeFns(NamedTuple):
    """The shape functions the pipeline needs; all take a params pytree first.

    Attributes:
      sdf: (params, p_obj (3,)) -> () signed distance in metres, negative inside; exact or
        conservative (never larger than the true distance).
      occupancy: (params, p_obj (3,)) -> () bool, True inside.
      bounding_box: params -> (lo (3,), hi (3,)) object-frame box containing the object (JAX).
      sample_queries: optional (key, params, SampleConfig) -> (query_obj (Q, 3) metres,
        occ (Q,) in {0, 1}): labelled object-frame query points that replace the SDF-projected
        ones and their `occupancy` labels (None: the mix of the module docstring).
    """

    sdf: Callable[[Any, jax.Array], jax.Array]
    occupancy: Callable[[Any, jax.Array], jax.Array]
    bounding_box: Callable[[Any], tuple[jax.Array, jax.Array]]
    sample_queries: Callable[[jax.Array, Any, Any], tuple[jax.Array, jax.Array]] | None = None


def default_shape_fns() -> ShapeFns:
    """The procedural shapes of `ndfjax.shapes` (either family: the functions dispatch on the
    params' type, so a bank of `shapes.sample_params(..., family="rich")` works as it is)."""
    from ndfjax import shapes  # imported here so that the pipeline also runs on user SDFs alone

    return ShapeFns(sdf=shapes.sdf, occupancy=shapes.occupancy, bounding_box=shapes.bounding_box)


@dataclasses.dataclass(frozen=True)
class CloudConfig:
    """Settings of a partial point cloud.

    Attributes:
      n_points: points in the output cloud (1000, as in the reference).
      n_rays_per_cam: random pixels inside the object's projected box, per camera.
      depth_noise_std_m: std of Gaussian noise along each pixel ray, metres (0 for evaluation).
      crop_radius_m: keep only hits within this distance of their mean (reference: 0.2), or None.
      drop_below_table: drop hits with z < 0 (under the table top, which a real camera cannot see).
      min_valid_points: fewer valid hits than this makes the cloud invalid.
      n_steps, hit_eps_m, n_refine: sphere-tracing settings (`raycast.sphere_trace`).
    """

    n_points: int = 1000
    n_rays_per_cam: int = 2048
    depth_noise_std_m: float = 0.0
    crop_radius_m: float | None = None
    drop_below_table: bool = True
    min_valid_points: int = 100
    n_steps: int = 48
    hit_eps_m: float = 1e-3
    n_refine: int = 10

    def __post_init__(self):
        validate.positive("CloudConfig", n_points=self.n_points,
                          n_rays_per_cam=self.n_rays_per_cam,
                          min_valid_points=self.min_valid_points, n_steps=self.n_steps,
                          hit_eps_m=self.hit_eps_m)
        validate.non_negative("CloudConfig", depth_noise_std_m=self.depth_noise_std_m,
                              n_refine=self.n_refine)
        if self.crop_radius_m is not None:
            validate.positive("CloudConfig", crop_radius_m=self.crop_radius_m)


@dataclasses.dataclass(frozen=True)
class SampleConfig:
    """Every setting of a training sample (hashable: pass it as a static argument to `jax.jit`).

    Attributes:
      cloud: partial-cloud settings.
      n_query: occupancy query points per sample (1500, as in the reference).
      near_fraction: fraction of query points near the surface; the rest are uniform in the box.
      near_std_small_m, near_std_large_m: Gaussian offsets of the near-surface points (half each).
      uniform_pad_m: padding of the object box for the uniform query points, metres.
      n_project_iters: gradient projections of near-surface seeds onto the surface.
      pose_mode: "upright", "arbitrary" or "mixed".
      p_arbitrary: probability of an arbitrary pose in "mixed" mode.
      upright_xy_range_m: upright objects stand at x, y uniform in +-this.
      arbitrary_xy_range_m: arbitrary-pose box centres at x, y uniform in +-this.
      arbitrary_lift_m: (min, max) height of the lowest box corner above the table, metres.
      n_cams_min, n_cams_max: each sample uses a random subset of this many cameras (inclusive).
      max_pose_tries: poses tried before a sample whose cloud is too small is marked invalid.
    """

    cloud: CloudConfig = dataclasses.field(default_factory=CloudConfig)
    n_query: int = 1500
    near_fraction: float = 0.5
    near_std_small_m: float = 0.005
    near_std_large_m: float = 0.02
    uniform_pad_m: float = 0.02
    n_project_iters: int = 3
    pose_mode: str = "upright"
    p_arbitrary: float = 0.5
    upright_xy_range_m: float = 0.05
    arbitrary_xy_range_m: float = 0.10
    arbitrary_lift_m: tuple[float, float] = (0.0, 0.15)
    n_cams_min: int = 4
    n_cams_max: int = 4
    max_pose_tries: int = 3

    def __post_init__(self):
        validate.positive("SampleConfig", n_query=self.n_query,
                          near_std_small_m=self.near_std_small_m,
                          near_std_large_m=self.near_std_large_m)
        validate.non_negative("SampleConfig", uniform_pad_m=self.uniform_pad_m,
                              n_project_iters=self.n_project_iters,
                              upright_xy_range_m=self.upright_xy_range_m,
                              arbitrary_xy_range_m=self.arbitrary_xy_range_m)
        validate.in_range("SampleConfig", "p_arbitrary", self.p_arbitrary, 0.0, 1.0)
        if self.pose_mode not in POSE_MODES:
            raise ValueError(f"SampleConfig.pose_mode={self.pose_mode!r}; use one of {POSE_MODES}")
        if not 1 <= self.n_cams_min <= self.n_cams_max:
            raise ValueError(
                f"SampleConfig needs 1 <= n_cams_min <= n_cams_max, got "
                f"{self.n_cams_min}, {self.n_cams_max}"
            )
        if not 0.0 <= self.near_fraction <= 1.0:
            raise ValueError(f"SampleConfig.near_fraction={self.near_fraction} must lie in [0, 1]")
        if self.max_pose_tries < 1:
            raise ValueError("SampleConfig.max_pose_tries must be at least 1")
        if self.arbitrary_lift_m[0] < 0.0 or self.arbitrary_lift_m[1] < self.arbitrary_lift_m[0]:
            raise ValueError(
                f"SampleConfig.arbitrary_lift_m={self.arbitrary_lift_m} must be "
                "(min, max) with 0 <= min <= max"
            )


class Sample(NamedTuple):
    """One training sample (world frame, metres).

    Attributes:
      cloud: (N, 3) partial point cloud; zeros if invalid.
      query: (Q, 3) occupancy query points.
      occ: (Q,) float32 in {0, 1}, 1 inside the object.
      T_world_obj: (4, 4) object pose.
      category: () int32, the params' category index (-1 if the params carry none).
      valid: () bool, False if no pose in `max_pose_tries` gave enough visible points.
    """

    cloud: jax.Array
    query: jax.Array
    occ: jax.Array
    T_world_obj: jax.Array
    category: jax.Array
    valid: jax.Array


def _box_corners(lo: jax.Array, hi: jax.Array) -> jax.Array:
    """(8, 3) corners of an axis-aligned box."""
    bits = jnp.array([[(i >> k) & 1 for k in range(3)] for i in range(8)], jnp.float32)
    return lo + bits * (hi - lo)


def _get_box(shape_fns: ShapeFns, params) -> tuple[jax.Array, jax.Array]:
    lo, hi = shape_fns.bounding_box(params)
    return jnp.asarray(lo, jnp.float32), jnp.asarray(hi, jnp.float32)


def sample_pose(
    key: jax.Array,
    params,
    mode: str,
    cfg: SampleConfig | None = None,
    shape_fns: ShapeFns | None = None,
) -> jax.Array:
    """A random object pose on or above the table (see the module docstring for the modes).

    Args:
      key: PRNG key.
      params: shape parameters (pytree) for `shape_fns.bounding_box`.
      mode: "upright", "arbitrary" or "mixed" (static).
      cfg: ranges; default `SampleConfig()` (only its pose fields are used).
      shape_fns: default `default_shape_fns()`.

    Returns:
      (4, 4) T_world_obj.
    """
    cfg = SampleConfig() if cfg is None else cfg
    shape_fns = default_shape_fns() if shape_fns is None else shape_fns
    if mode not in POSE_MODES:
        raise ValueError(f"sample_pose: mode={mode!r}; use one of {POSE_MODES}")
    key_up, key_arb, key_mode = jax.random.split(key, 3)

    k_yaw, k_xy = jax.random.split(key_up)
    yaw = jax.random.uniform(k_yaw, (), minval=-jnp.pi, maxval=jnp.pi)
    xy = jax.random.uniform(
        k_xy, (2,), minval=-cfg.upright_xy_range_m, maxval=cfg.upright_xy_range_m
    )
    T_upright = se3.make_T(se3.rot_z(yaw), jnp.concatenate([xy, jnp.zeros(1)]))
    if mode == "upright":
        return T_upright

    k_rot, k_xy, k_lift = jax.random.split(key_arb, 3)
    R = se3.random_rotation(k_rot)
    lo, hi = _get_box(shape_fns, params)
    corners_rot = _box_corners(lo, hi) @ R.T  # (8, 3) rotated, not yet translated
    center_rot = 0.5 * (lo + hi) @ R.T
    xy = jax.random.uniform(
        k_xy, (2,), minval=-cfg.arbitrary_xy_range_m, maxval=cfg.arbitrary_xy_range_m
    )
    lift = jax.random.uniform(
        k_lift, (), minval=cfg.arbitrary_lift_m[0], maxval=cfg.arbitrary_lift_m[1]
    )
    t = jnp.concatenate([xy - center_rot[:2], (lift - jnp.min(corners_rot[:, 2]))[None]])
    T_arbitrary = se3.make_T(R, t)
    if mode == "arbitrary":
        return T_arbitrary
    use_arbitrary = jax.random.bernoulli(key_mode, cfg.p_arbitrary)
    return jnp.where(use_arbitrary, T_arbitrary, T_upright)


def camera_hits(
    key: jax.Array,
    params,
    T_world_obj: jax.Array,
    cam: raycast.Camera,
    cfg: CloudConfig,
    shape_fns: ShapeFns,
) -> tuple[jax.Array, jax.Array]:
    """Ray-cast random pixels of one camera inside the object's projected bounding box.

    Args:
      key: PRNG key.
      params: shape parameters.
      T_world_obj: (4, 4) object pose.
      cam: one `raycast.Camera`.
      cfg: cloud settings.
      shape_fns: shape functions.

    Returns:
      points_world: (R, 3) hit points (noisy if `cfg.depth_noise_std_m > 0`), R = n_rays_per_cam;
        finite everywhere (misses lie at the far plane).
      valid: (R,) bool, a hit (and above the table if `cfg.drop_below_table`).
    """
    key_u, key_v, key_noise = jax.random.split(key, 3)
    lo, hi = _get_box(shape_fns, params)
    corners_world = se3.transform_points(T_world_obj, _box_corners(lo, hi))
    uv_corners, depth_corners = raycast.project_points(cam, corners_world)  # (8, 2), (8,)
    in_front = jnp.all(depth_corners > cam.near_m)
    # Pixel index i covers [i - 0.5, i + 0.5); a box partly behind the camera gets the full image.
    u_lo = jnp.where(in_front, jnp.round(jnp.min(uv_corners[:, 0])), 0.0)
    u_hi = jnp.where(in_front, jnp.round(jnp.max(uv_corners[:, 0])), cam.width - 1)
    v_lo = jnp.where(in_front, jnp.round(jnp.min(uv_corners[:, 1])), 0.0)
    v_hi = jnp.where(in_front, jnp.round(jnp.max(uv_corners[:, 1])), cam.height - 1)
    u_lo, v_lo = jnp.maximum(u_lo, 0.0), jnp.maximum(v_lo, 0.0)
    u_hi, v_hi = jnp.minimum(u_hi, cam.width - 1), jnp.minimum(v_hi, cam.height - 1)
    visible = (u_lo <= u_hi) & (v_lo <= v_hi)
    n = cfg.n_rays_per_cam
    u = jnp.clip(u_lo + jnp.floor(jax.random.uniform(key_u, (n,)) * (u_hi - u_lo + 1)), u_lo, u_hi)
    v = jnp.clip(v_lo + jnp.floor(jax.random.uniform(key_v, (n,)) * (v_hi - v_lo + 1)), v_lo, v_hi)
    uv = jnp.stack([u, v], axis=-1)  # (R, 2) integer pixel indices as float

    dirs_world = raycast.pixel_directions_world(cam, uv)  # (R, 3), z-depth scaled
    scale = jnp.linalg.norm(dirs_world, axis=-1)
    origin = cam.T_world_cam[:3, 3]

    def sdf_obj(p):
        return shape_fns.sdf(params, p)

    def trace(d, s):
        return raycast.trace_rays_posed(
            sdf_obj,
            T_world_obj,
            origin,
            d,
            (lo, hi),
            cam.near_m * s,
            cam.far_m * s,
            cfg.n_steps,
            cfg.hit_eps_m,
            cfg.n_refine,
        )

    t, hit = jax.vmap(trace)(dirs_world, scale)  # metres along the unit rays
    t = t + cfg.depth_noise_std_m * jax.random.normal(key_noise, t.shape)
    points_world = origin + (t / scale)[:, None] * dirs_world
    valid = hit & visible
    if cfg.drop_below_table:
        valid &= points_world[:, 2] >= 0.0
    return points_world, valid


def _choose_points(key: jax.Array, points: jax.Array, valid: jax.Array, n: int) -> jax.Array:
    """n of the valid points, uniformly; without replacement if there are at least n."""
    key_perm, key_repl = jax.random.split(key)
    n_valid = jnp.sum(valid)
    scores = jnp.where(valid, jax.random.uniform(key_perm, valid.shape), -1.0)
    _, idx_without = jax.lax.top_k(scores, n)
    # Guard the all-invalid case so the probabilities stay finite (the result is zeroed anyway).
    p = jnp.where(n_valid > 0, valid / jnp.maximum(n_valid, 1), 1.0 / valid.shape[0])
    idx_with = jax.random.choice(key_repl, valid.shape[0], (n,), replace=True, p=p)
    idx = jnp.where(n_valid >= n, idx_without, idx_with)
    return jnp.where(n_valid > 0, points[idx], 0.0)


def partial_cloud(
    key: jax.Array,
    params,
    T_world_obj: jax.Array,
    cfg: CloudConfig | None = None,
    cam_mask: jax.Array | None = None,
    rig: raycast.Camera | None = None,
    shape_fns: ShapeFns | None = None,
) -> tuple[jax.Array, jax.Array]:
    """A fused partial point cloud of a posed object, as the cameras see it.

    Args:
      key: PRNG key.
      params: shape parameters.
      T_world_obj: (4, 4) object pose.
      cfg: cloud settings; default `CloudConfig()`.
      cam_mask: (C,) bool, the cameras to use; default all.
      rig: stacked cameras (`raycast.stack_cameras`); default `cameras.default_cameras()`.
      shape_fns: default `default_shape_fns()`.

    Returns:
      cloud_world: (N, 3) points; all zeros when n_valid == 0 (check it: a cloud nobody sees).
      n_valid: () int32, valid hits (after the crop) the N points were drawn from.
    """
    cfg = CloudConfig() if cfg is None else cfg
    rig = raycast.stack_cameras(cameras_lib.default_cameras()) if rig is None else rig
    shape_fns = default_shape_fns() if shape_fns is None else shape_fns
    n_cams = rig.T_world_cam.shape[0]
    if cfg.n_points > n_cams * cfg.n_rays_per_cam:
        raise ValueError(
            f"CloudConfig asks for n_points={cfg.n_points} from only "
            f"{n_cams} x {cfg.n_rays_per_cam} rays; raise n_rays_per_cam"
        )
    key_rays, key_choose = jax.random.split(key)
    keys = jax.random.split(key_rays, n_cams)
    points, valid = jax.vmap(lambda k, c: camera_hits(k, params, T_world_obj, c, cfg, shape_fns))(
        keys, rig
    )
    if cam_mask is not None:
        valid &= jnp.asarray(cam_mask, bool)[:, None]
    points, valid = points.reshape(-1, 3), valid.reshape(-1)  # (C * R, 3), (C * R,)
    if cfg.crop_radius_m is not None:
        n = jnp.maximum(jnp.sum(valid), 1)
        mean = jnp.sum(jnp.where(valid[:, None], points, 0.0), axis=0) / n
        valid &= jnp.linalg.norm(points - mean, axis=-1) <= cfg.crop_radius_m
    cloud = _choose_points(key_choose, points, valid, cfg.n_points)
    return cloud, jnp.sum(valid).astype(jnp.int32)


def _unit(v: jax.Array) -> jax.Array:
    # Double-where: the norm's gradient is NaN at zero; a zero SDF gradient occurs on medial points.
    sq = jnp.sum(v * v)
    safe = jnp.where(sq > 1e-20, sq, 1.0)
    return jnp.where(sq > 1e-20, v / jnp.sqrt(safe), jnp.zeros_like(v))


def query_points(
    key: jax.Array, params, T_world_obj: jax.Array, cfg: SampleConfig, shape_fns: ShapeFns
) -> tuple[jax.Array, jax.Array]:
    """Occupancy query points and their labels (see the module docstring for the mix).

    Returns:
      query_world: (Q, 3) points.
      occ: (Q,) float32 in {0, 1}.
    """
    if shape_fns.sample_queries is not None:
        query_obj, occ = shape_fns.sample_queries(key, params, cfg)
        return se3.transform_points(T_world_obj, query_obj), jnp.asarray(occ, jnp.float32)
    key_unif, key_seed, key_small, key_large = jax.random.split(key, 4)
    q = cfg.n_query
    n_near = int(round(q * cfg.near_fraction))
    n_small = n_near // 2
    n_large = n_near - n_small
    n_unif = q - n_near
    lo, hi = _get_box(shape_fns, params)
    pad = cfg.uniform_pad_m
    unif_obj = jax.random.uniform(key_unif, (n_unif, 3), minval=lo - pad, maxval=hi + pad)

    def sdf_obj(p):
        return shape_fns.sdf(params, p)

    grad_sdf = jax.grad(sdf_obj)

    def project(p):
        for _ in range(cfg.n_project_iters):
            p = p - sdf_obj(p) * _unit(grad_sdf(p))
        return p

    seeds_obj = jax.random.uniform(key_seed, (n_near, 3), minval=lo, maxval=hi)
    surface_obj = jax.vmap(project)(seeds_obj)  # (n_near, 3)
    std = jnp.concatenate(
        [jnp.full((n_small, 1), cfg.near_std_small_m), jnp.full((n_large, 1), cfg.near_std_large_m)]
    )
    offsets = jnp.concatenate(
        [jax.random.normal(key_small, (n_small, 3)), jax.random.normal(key_large, (n_large, 3))]
    )
    near_obj = surface_obj + std * offsets
    query_obj = jnp.concatenate([unif_obj, near_obj])  # (Q, 3)
    occ = jax.vmap(lambda p: shape_fns.occupancy(params, p))(query_obj).astype(jnp.float32)
    return se3.transform_points(T_world_obj, query_obj), occ


def _category(params) -> jax.Array:
    return jnp.asarray(getattr(params, "category", -1), jnp.int32).reshape(())


def _camera_subset(key: jax.Array, n_cams: int, cfg: SampleConfig) -> jax.Array:
    """(C,) bool mask of a random subset of between n_cams_min and n_cams_max cameras."""
    if cfg.n_cams_max > n_cams:
        raise ValueError(
            f"SampleConfig.n_cams_max={cfg.n_cams_max} but the rig has {n_cams} cameras"
        )
    key_n, key_perm = jax.random.split(key)
    k = jax.random.randint(key_n, (), cfg.n_cams_min, cfg.n_cams_max + 1)
    rank = jax.random.permutation(key_perm, n_cams)
    return rank < k


def _labelled_sample(key_query, params, T_world_obj, cloud, n_valid, cfg, shape_fns) -> Sample:
    """Adds the labelled occupancy queries to a posed object's cloud."""
    query, occ = query_points(key_query, params, T_world_obj, cfg, shape_fns)
    return Sample(
        cloud=cloud,
        query=query,
        occ=occ,
        T_world_obj=T_world_obj,
        category=_category(params),
        valid=n_valid >= cfg.cloud.min_valid_points,
    )


def sample_at_pose(
    key: jax.Array,
    params,
    T_world_obj: jax.Array,
    cfg: SampleConfig,
    cam_mask: jax.Array | None = None,
    rig: raycast.Camera | None = None,
    shape_fns: ShapeFns | None = None,
) -> Sample:
    """A sample of an object at a given pose (no pose retries).

    Args:
      key: PRNG key.
      params: shape parameters.
      T_world_obj: (4, 4) object pose.
      cfg: settings.
      cam_mask: (C,) bool cameras to use; default a random subset per `cfg.n_cams_min/max`.
      rig, shape_fns: as in `partial_cloud`.

    Returns:
      A `Sample`; `valid` is False if fewer than `cfg.cloud.min_valid_points` points were seen.
    """
    rig = raycast.stack_cameras(cameras_lib.default_cameras()) if rig is None else rig
    shape_fns = default_shape_fns() if shape_fns is None else shape_fns
    key_cams, key_cloud, key_query = jax.random.split(key, 3)
    if cam_mask is None:
        cam_mask = _camera_subset(key_cams, rig.T_world_cam.shape[0], cfg)
    cloud, n_valid = partial_cloud(
        key_cloud, params, T_world_obj, cfg.cloud, cam_mask, rig, shape_fns
    )
    return _labelled_sample(key_query, params, T_world_obj, cloud, n_valid, cfg, shape_fns)


def make_sample(
    key: jax.Array,
    params,
    cfg: SampleConfig,
    rig: raycast.Camera | None = None,
    shape_fns: ShapeFns | None = None,
) -> Sample:
    """A random training sample: pose, partial cloud, occupancy queries and labels.

    Jittable (with `cfg` and `shape_fns` static) and vmappable over (key, params). If the cloud of a
    pose has too few points, up to `cfg.max_pose_tries - 1` new poses are drawn; if all fail the
    sample is returned with `valid=False` (finite values, zero cloud).

    Args:
      key: PRNG key.
      params: shape parameters (pytree of arrays).
      cfg: settings.
      rig: stacked cameras; default `cameras.default_cameras()`.
      shape_fns: default `default_shape_fns()`.

    Returns:
      A `Sample`.
    """
    rig = raycast.stack_cameras(cameras_lib.default_cameras()) if rig is None else rig
    shape_fns = default_shape_fns() if shape_fns is None else shape_fns
    key_pose, key_cams, key_cloud, key_query = jax.random.split(key, 4)
    cam_mask = _camera_subset(key_cams, rig.T_world_cam.shape[0], cfg)

    def attempt(i):
        k_pose, k_cloud = jax.random.split(jax.random.fold_in(key_pose, i))
        T = sample_pose(k_pose, params, cfg.pose_mode, cfg, shape_fns)
        cloud, n_valid = partial_cloud(k_cloud, params, T, cfg.cloud, cam_mask, rig, shape_fns)
        return T, cloud, n_valid

    def cond(state):
        i, _, _, n_valid = state
        return (n_valid < cfg.cloud.min_valid_points) & (i < cfg.max_pose_tries)

    def body(state):
        i = state[0]
        return (i + 1, *attempt(i))

    _, T_world_obj, cloud, n_valid = jax.lax.while_loop(cond, body, (jnp.int32(1), *attempt(0)))
    return _labelled_sample(key_query, params, T_world_obj, cloud, n_valid, cfg, shape_fns)


def make_batch(
    key: jax.Array,
    params_bank,
    cfg: SampleConfig,
    batch_size: int,
    rig: raycast.Camera | None = None,
    shape_fns: ShapeFns | None = None,
) -> Sample:
    """A batch of samples of random instances drawn from a bank (so categories mix in a batch).

    Args:
      key: PRNG key.
      params_bank: shape parameters of M instances stacked along a leading axis.
      cfg: settings (static under jit).
      batch_size: B (static under jit).
      rig, shape_fns: as in `make_sample`.

    Returns:
      A `Sample` whose fields have a leading batch axis B.
    """
    leaves = jax.tree_util.tree_leaves(params_bank)
    if not leaves:
        raise ValueError("make_batch: params_bank has no arrays; stack ShapeParams of M instances")
    n_bank = leaves[0].shape[0]
    key_pick, key_samples = jax.random.split(key)
    idx = jax.random.randint(key_pick, (batch_size,), 0, n_bank)
    params_b = jax.tree_util.tree_map(lambda x: x[idx], params_bank)
    keys = jax.random.split(key_samples, batch_size)
    return jax.vmap(lambda k, p: make_sample(k, p, cfg, rig, shape_fns))(keys, params_b)
