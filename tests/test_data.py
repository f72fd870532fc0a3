"""Tests of ndfjax.data on an analytic shape (an upright capsule standing on its bottom), so that
every expected value is known in closed form; plus the same pipeline on ndfjax.shapes."""

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ndfjax import cameras, data, raycast

_SURFACE_TOL_M = 1e-3  # the task's bound for noise-free hits; the tracer is ~1 um


class CapsuleParams(NamedTuple):
    radius: jax.Array
    half_len: jax.Array
    category: jax.Array


def _capsule_sdf(params, p):
    # Object frame: origin at the centre of the bottom, axis z.
    center_z = params.half_len + params.radius
    z = jnp.clip(p[2] - center_z, -params.half_len, params.half_len)
    return jnp.linalg.norm(p - jnp.array([0.0, 0.0, center_z + z])) - params.radius


def _capsule_box(params):
    r, h = params.radius, params.half_len
    return jnp.stack([-r, -r, 0.0 * r]), jnp.stack([r, r, 2 * (r + h)])


CAPSULE = data.ShapeFns(
    sdf=_capsule_sdf,
    occupancy=lambda params, p: _capsule_sdf(params, p) < 0.0,
    bounding_box=_capsule_box,
)


def _params(radius=0.04, half_len=0.05, category=7):
    return CapsuleParams(jnp.float32(radius), jnp.float32(half_len), jnp.int32(category))


# Small sizes keep the tests fast on 2 CPU cores; the logic does not depend on them.
_CFG = data.SampleConfig(
    cloud=data.CloudConfig(n_points=256, n_rays_per_cam=256, min_valid_points=32), n_query=300
)


@pytest.fixture(scope="module")
def make_sample_jit():
    return jax.jit(data.make_sample, static_argnames=("cfg", "shape_fns"))


# One camera rig passed explicitly everywhere, so that the jitted functions compile once.
_RIG = raycast.stack_cameras(cameras.default_cameras())
_partial_cloud = jax.jit(data.partial_cloud, static_argnames=("cfg", "shape_fns"))
_sample_pose = jax.jit(data.sample_pose, static_argnames=("mode", "cfg", "shape_fns"))


def test_sample_shapes_finiteness_and_determinism(make_sample_jit):
    """Shapes and dtypes as documented, finite, and a pure function of the key."""
    params = _params()
    s1 = make_sample_jit(jax.random.key(0), params, _CFG, _RIG, shape_fns=CAPSULE)
    s2 = make_sample_jit(jax.random.key(0), params, _CFG, _RIG, shape_fns=CAPSULE)
    s3 = make_sample_jit(jax.random.key(1), params, _CFG, _RIG, shape_fns=CAPSULE)
    assert s1.cloud.shape == (256, 3) and s1.query.shape == (300, 3) and s1.occ.shape == (300,)
    assert s1.T_world_obj.shape == (4, 4) and s1.occ.dtype == jnp.float32
    assert int(s1.category) == 7 and bool(s1.valid)
    for leaf in jax.tree_util.tree_leaves(s1):
        assert np.all(np.isfinite(np.asarray(leaf)))
    for a, b in zip(jax.tree_util.tree_leaves(s1), jax.tree_util.tree_leaves(s2), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert not np.array_equal(np.asarray(s1.cloud), np.asarray(s3.cloud))


def test_cloud_on_surface_and_labels_match_occupancy(make_sample_jit):
    """Noise-free cloud points lie on the surface (|sdf| < 1 mm), labels equal the occupancy of the
    query points moved back into the object frame, and the inside fraction is sane."""
    params = _params()
    fractions = []
    for seed in range(3):
        s = make_sample_jit(jax.random.key(seed), params, _CFG, _RIG, shape_fns=CAPSULE)
        T_obj_world = np.linalg.inv(np.asarray(s.T_world_obj, np.float64))
        cloud_obj = np.asarray(s.cloud) @ T_obj_world[:3, :3].T + T_obj_world[:3, 3]
        sdf_cloud = np.asarray(
            jax.vmap(lambda p: _capsule_sdf(params, p))(jnp.asarray(cloud_obj, jnp.float32))
        )
        assert np.max(np.abs(sdf_cloud)) < _SURFACE_TOL_M
        query_obj = np.asarray(s.query) @ T_obj_world[:3, :3].T + T_obj_world[:3, 3]
        # Closed-form capsule occupancy in float64, independent of the JAX SDF.
        z = np.clip(query_obj[:, 2] - 0.09, -0.05, 0.05) + 0.09
        inside = np.linalg.norm(query_obj - np.stack([0 * z, 0 * z, z], -1), axis=1) < 0.04
        dist_to_surface = np.abs(
            np.linalg.norm(query_obj - np.stack([0 * z, 0 * z, z], -1), axis=1) - 0.04
        )
        agree = (np.asarray(s.occ) == inside) | (
            dist_to_surface < 1e-5
        )  # float32 round-off at the surface
        assert np.all(agree)
        fractions.append(float(np.mean(np.asarray(s.occ))))
    assert 0.1 < np.mean(fractions) < 0.6, fractions


def test_upright_pose_rests_on_table_and_arbitrary_is_above():
    """Upright: z axis up, origin on z = 0 within the xy range. Arbitrary: whole box above z = 0."""
    params = _params()
    cfg = _CFG
    for i in range(5):
        T = np.asarray(_sample_pose(jax.random.key(i), params, "upright", cfg, CAPSULE))
        np.testing.assert_allclose(T[:3, 2], [0, 0, 1], atol=1e-6)
        assert abs(T[2, 3]) < 1e-7 and np.all(np.abs(T[:2, 3]) <= cfg.upright_xy_range_m)
        T = np.asarray(_sample_pose(jax.random.key(i), params, "arbitrary", cfg, CAPSULE))
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-5)
        lo, hi = (np.asarray(x) for x in _capsule_box(params))
        corners = np.array([[(lo, hi)[(k >> j) & 1][j] for j in range(3)] for k in range(8)])
        z = corners @ T[2, :3] + T[2, 3]
        assert z.min() >= -1e-6 and z.min() <= cfg.arbitrary_lift_m[1] + 1e-6
    with pytest.raises(ValueError, match="mode"):
        data.sample_pose(jax.random.key(0), params, "sideways", cfg, CAPSULE)


def test_camera_subset_only_uses_chosen_cameras():
    """With one camera enabled, every cloud point lies on the side of the object facing it."""
    params = _params()
    T = jnp.eye(4)
    mask = jnp.array([False, True, False, False])
    cloud, n_valid = _partial_cloud(
        jax.random.key(3), params, T, _CFG.cloud, mask, _RIG, shape_fns=CAPSULE
    )
    assert int(n_valid) > 32
    cam = cameras.default_cameras()[1]
    # Points seen by camera 1 have their outward normal towards it; the capsule normal is radial.
    cloud = np.asarray(cloud)
    z = np.clip(cloud[:, 2] - 0.09, -0.05, 0.05) + 0.09
    normals = cloud - np.stack([0 * z, 0 * z, z], -1)
    to_cam = cam.position_world - cloud
    assert np.all(np.sum(normals * to_cam, axis=1) > 0)
    cloud_all, n_all = _partial_cloud(
        jax.random.key(3), params, T, _CFG.cloud, jnp.ones(4, bool), _RIG, shape_fns=CAPSULE
    )
    assert int(n_all) > 2 * int(n_valid)


def test_depth_noise_moves_points_off_the_surface():
    params = _params()
    cfg = dataclasses.replace(_CFG.cloud, depth_noise_std_m=0.01)
    cloud, _ = _partial_cloud(jax.random.key(4), params, jnp.eye(4), cfg, shape_fns=CAPSULE)
    sdf = np.asarray(jax.vmap(lambda p: _capsule_sdf(params, p))(cloud))
    assert 0.003 < np.std(sdf) < 0.02  # along-ray noise projected on the normal: <= 1 cm std


def test_unseen_object_is_invalid_not_nan(make_sample_jit):
    """Cameras that look away from the workspace: partial_cloud reports n_valid == 0 and a zero
    cloud; make_sample retries its poses, then returns valid=False with finite values."""
    params = _params()
    away = [
        cameras.CameraSpec(
            name=f"away{i}",
            T_world_cam=cameras.look_at(
                [0.0, 0.0, 1.0 + i], [0.0, 0.0, 5.0 + i], up_world=(1.0, 0.0, 0.0)
            ),
        )
        for i in range(4)
    ]
    rig = raycast.stack_cameras(away)
    cloud, n_valid = _partial_cloud(
        jax.random.key(5), params, jnp.eye(4), _CFG.cloud, jnp.ones(4, bool), rig, shape_fns=CAPSULE
    )
    assert int(n_valid) == 0 and np.all(np.asarray(cloud) == 0.0)
    s = make_sample_jit(jax.random.key(5), params, _CFG, rig, shape_fns=CAPSULE)
    assert not bool(s.valid)
    for leaf in jax.tree_util.tree_leaves(s):
        assert np.all(np.isfinite(np.asarray(leaf)))


def test_config_errors():
    with pytest.raises(ValueError, match="pose_mode"):
        data.SampleConfig(pose_mode="upside")
    with pytest.raises(ValueError, match="n_cams"):
        data.SampleConfig(n_cams_min=3, n_cams_max=2)
    with pytest.raises(ValueError, match="n_rays_per_cam"):
        data.partial_cloud(
            jax.random.key(0),
            _params(),
            jnp.eye(4),
            data.CloudConfig(n_points=5000, n_rays_per_cam=100),
            shape_fns=CAPSULE,
        )


def test_procedural_shapes_samples():
    """make_batch on ndfjax.shapes (a bank of one instance per category): valid clouds on
    the surface, labels equal shapes.occupancy, and an inside fraction in a sane range."""
    shapes = pytest.importorskip("ndfjax.shapes", reason="ndfjax/shapes.py not written yet")
    bank = shapes.stack_params([shapes.sample_params(c, 1_000_000) for c in shapes.CATEGORIES])
    cfg = dataclasses.replace(_CFG, pose_mode="mixed", n_cams_min=1)
    batch = jax.jit(data.make_batch, static_argnames=("cfg", "batch_size"))(
        jax.random.key(0), bank, cfg, 4
    )
    assert batch.cloud.shape == (4, 256, 3) and batch.occ.shape == (4, 300)
    assert np.all(np.asarray(batch.valid))
    assert len(set(np.asarray(batch.category).tolist())) >= 2, "instances of a bank mix in a batch"
    for b in range(4):
        params = jax.tree_util.tree_map(lambda x, b=b: x[int(batch.category[b])], bank)
        T_obj_world = np.linalg.inv(np.asarray(batch.T_world_obj[b], np.float64))
        cloud_obj = np.asarray(batch.cloud[b]) @ T_obj_world[:3, :3].T + T_obj_world[:3, 3]
        assert np.max(np.abs(shapes.sdf_np(params, cloud_obj))) < _SURFACE_TOL_M
        query_obj = np.asarray(batch.query[b]) @ T_obj_world[:3, :3].T + T_obj_world[:3, 3]
        sdf_q = shapes.sdf_np(params, query_obj)
        agree = (np.asarray(batch.occ[b]) == (sdf_q < 0)) | (np.abs(sdf_q) < 1e-5)
        assert np.all(agree)
        assert 0.02 < float(np.mean(np.asarray(batch.occ[b]))) < 0.6
