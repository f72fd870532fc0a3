"""Tests of ndfjax.raycast: sphere-traced depth against geometry with a known answer and against
MuJoCo (an independent renderer and ray caster), including the pixel-centre convention."""

import dataclasses
import os
import tempfile

os.environ.setdefault("MUJOCO_GL", "egl")

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ndfjax import cameras, raycast

_FACE_TOL_M = 1e-3  # the task's bound; the tracer's bracket is ~1 um, float32 at ~1 m is ~0.1 um
_MJ_MEDIAN_TOL_M = 1.5e-3  # mesh tessellation of the SDF surface vs the exact SDF
_MJ_PRIMITIVE_TOL_M = (
    1e-3  # MuJoCo draws primitives tessellated (measured median 0.26 mm); mj_ray is exact
)
_MIN_IOU = 0.95  # silhouettes differ by the tessellation and by pixels on the boundary

_BOX_CENTER = np.array([0.01, -0.02, 0.06])
_BOX_HALF = np.array([0.05, 0.04, 0.06])


def _box_sdf(p):
    q = jnp.abs(p - jnp.asarray(_BOX_CENTER, jnp.float32)) - jnp.asarray(_BOX_HALF, jnp.float32)
    return jnp.linalg.norm(jnp.maximum(q, 0.0)) + jnp.minimum(jnp.max(q), 0.0)


def _box_bounds():
    return (
        jnp.asarray(_BOX_CENTER - _BOX_HALF, jnp.float32),
        jnp.asarray(_BOX_CENTER + _BOX_HALF, jnp.float32),
    )


def _small_camera(spec, width=160, height=120):
    # Same vertical field of view, fewer pixels: keeps the tests fast.
    return dataclasses.replace(spec, width=width, height=height)


def _pose(yaw, t):
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = t
    return T


def test_pixel_directions_match_numpy_camera():
    """The jnp rays equal cameras.pixel_directions_cam rotated into the world."""
    cam = cameras.default_cameras()[1]
    uv = np.array([[0, 0], [639, 479], [320.0, 240.0], [17.25, 401.5]])
    expected = cameras.pixel_directions_cam(cam, uv) @ cam.R_world_cam.T
    got = np.asarray(raycast.pixel_directions_world(cam, jnp.asarray(uv)))
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-6)
    uv_back, depth = raycast.project_points(
        cam, jnp.asarray(cam.position_world + 0.7 * expected, jnp.float32)
    )
    np.testing.assert_allclose(np.asarray(uv_back), uv, atol=2e-3)
    np.testing.assert_allclose(np.asarray(depth), 0.7, atol=1e-5)


def test_box_faces_back_project_onto_their_planes():
    """Depth of a posed box, back-projected with cameras.depth_to_points_world, lies on the box
    faces within 1 mm: checks ray directions, z-depth and tracing together."""
    T_world_obj = _pose(0.4, [0.02, -0.01, 0.0])
    T_obj_world = np.linalg.inv(T_world_obj)
    for spec in cameras.default_cameras()[:2]:
        cam = _small_camera(spec)
        depth, hit = jax.jit(
            lambda T, cam=cam: raycast.render_depth(_box_sdf, T, cam, None, _box_bounds())
        )(jnp.asarray(T_world_obj, jnp.float32))
        depth, hit = np.asarray(depth), np.asarray(hit)
        assert hit.sum() > 100, "the box should cover many pixels"
        assert np.all(depth[~hit] == cam.far_m)
        points_world = cameras.depth_to_points_world(cam, depth, hit)
        points_obj = points_world @ T_obj_world[:3, :3].T + T_obj_world[:3, 3]
        # Distance to the nearest face plane, for points that belong to the box's surface.
        rel = np.abs(points_obj - _BOX_CENTER) - _BOX_HALF  # (K, 3) <= 0 inside, 0 on a face
        dist_to_face = np.min(np.abs(rel), axis=1)
        assert np.all(rel < _FACE_TOL_M), "a point lies outside the box"
        assert np.max(dist_to_face) < _FACE_TOL_M, f"max distance to a face {np.max(dist_to_face)}"


def test_bounding_box_clipping_changes_nothing():
    """Tracing from the box entry gives the same depth as tracing from the near plane."""
    cam = _small_camera(cameras.default_cameras()[2], 80, 60)
    T = jnp.asarray(_pose(-1.0, [0.0, 0.03, 0.02]), jnp.float32)
    d_box, h_box = raycast.render_depth(_box_sdf, T, cam, None, _box_bounds())
    d_free, h_free = raycast.render_depth(_box_sdf, T, cam, None, None, n_steps=160)
    assert np.array_equal(np.asarray(h_box), np.asarray(h_free))
    np.testing.assert_allclose(np.asarray(d_box), np.asarray(d_free), atol=1e-5)


def test_conservative_sdf_still_converges():
    """An SDF scaled by 0.5 (a conservative bound) gives the same depth (the refinement works)."""
    cam = _small_camera(cameras.default_cameras()[0], 80, 60)
    T = jnp.eye(4)
    d_exact, h_exact = raycast.render_depth(_box_sdf, T, cam, None, _box_bounds())
    d_half, h_half = raycast.render_depth(lambda p: 0.5 * _box_sdf(p), T, cam, None, _box_bounds())
    assert np.array_equal(np.asarray(h_exact), np.asarray(h_half))
    np.testing.assert_allclose(np.asarray(d_half), np.asarray(d_exact), atol=1e-5)


def test_sphere_trace_vmaps_and_reports_misses():
    """A single-ray function batched with vmap; a ray that passes by reports no hit and t_max."""
    sphere = lambda p: jnp.linalg.norm(p) - 0.1  # noqa: E731
    origins = jnp.array([[0.0, 0.0, 1.0], [0.5, 0.0, 1.0]])
    dirs = jnp.array([[0.0, 0.0, -2.0], [0.0, 0.0, -1.0]])
    t, hit = jax.vmap(lambda o, d: raycast.sphere_trace(sphere, o, d, 0.0, 3.0))(origins, dirs)
    assert bool(hit[0]) and not bool(hit[1])
    np.testing.assert_allclose(float(t[0]), 0.9, atol=1e-5)
    assert float(t[1]) == 3.0


def test_render_depth_full_image_needs_camera_spec():
    cam = raycast.camera_arrays(cameras.default_cameras()[0])
    with pytest.raises(ValueError, match="CameraSpec"):
        raycast.render_depth(_box_sdf, jnp.eye(4), cam)


# ----- MuJoCo as the independent reference -----


def _mujoco_or_skip():
    mujoco = pytest.importorskip("mujoco")
    try:
        model = mujoco.MjModel.from_xml_string("<mujoco><worldbody/></mujoco>")
        renderer = mujoco.Renderer(model, 8, 8)
        renderer.close()
    except Exception as exc:  # no EGL / OSMesa context on this machine
        pytest.skip(
            f"MuJoCo cannot create an OpenGL context "
            f"(MUJOCO_GL={os.environ.get('MUJOCO_GL')}): {exc}"
        )
    return mujoco


def _camera_xml(cam):
    pos = " ".join(f"{x:.9f}" for x in cam.position_world)
    xyaxes = " ".join(
        f"{x:.9f}" for x in np.concatenate([cam.T_world_cam[:3, 0], cam.T_world_cam[:3, 1]])
    )
    return f'<camera name="{cam.name}" pos="{pos}" xyaxes="{xyaxes}" fovy="{cam.fovy_deg}"/>'


def _mj_model(mujoco, cam, geom_xml, asset_xml=""):
    # extent = 1 so that znear/zfar are the camera's metres (MuJoCo scales them by the extent).
    xml = f"""
    <mujoco>
      <statistic extent="1" center="0 0 0"/>
      <visual><map znear="{cam.near_m}" zfar="{cam.far_m}"/></visual>
      <asset><material name="grey" rgba="0.7 0.7 0.7 1"/>{asset_xml}</asset>
      <worldbody>
        <light pos="0 0 2" dir="0 0 -1"/>
        {_camera_xml(cam)}
        {geom_xml}
      </worldbody>
    </mujoco>"""
    return mujoco.MjModel.from_xml_string(xml)


def _mj_depth(mujoco, model, cam):
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    renderer = mujoco.Renderer(model, cam.height, cam.width)
    renderer.enable_depth_rendering()
    renderer.update_scene(data, camera=cam.name)
    depth = renderer.render().copy()
    renderer.close()
    return depth, data


def _quat_wxyz(R):
    w = np.sqrt(max(1e-12, 1.0 + np.trace(R))) / 2.0
    return np.array(
        [
            w,
            (R[2, 1] - R[1, 2]) / (4 * w),
            (R[0, 2] - R[2, 0]) / (4 * w),
            (R[1, 0] - R[0, 1]) / (4 * w),
        ]
    )


def _compare(depth_mj, depth_ours, hit_ours, far_m):
    hit_mj = depth_mj < 0.999 * far_m
    both = hit_mj & hit_ours
    iou = both.sum() / max(1, (hit_mj | hit_ours).sum())
    diff = np.abs(depth_mj[both] - depth_ours[both])
    return iou, np.median(diff), np.percentile(diff, 90), int(both.sum())


def test_capsule_depth_matches_mujoco_and_mj_ray():
    """A MuJoCo capsule primitive (exact) against the sphere-traced capsule SDF: the depth images
    agree, and mj_ray along our pixel rays gives our depth (checks the pixel-centre convention)."""
    mujoco = _mujoco_or_skip()
    cam = _small_camera(cameras.default_cameras()[0])
    radius, half_len = 0.04, 0.06
    T_world_obj = _pose(0.0, [0.02, 0.01, 0.1])
    R_tilt = np.array([[1, 0, 0], [0, np.cos(0.7), -np.sin(0.7)], [0, np.sin(0.7), np.cos(0.7)]])
    T_world_obj[:3, :3] = R_tilt @ _pose(0.5, [0, 0, 0])[:3, :3]

    def capsule_sdf(p):
        return (
            jnp.linalg.norm(p - jnp.array([0.0, 0.0, jnp.clip(p[2], -half_len, half_len)])) - radius
        )

    box = (
        jnp.array([-radius, -radius, -half_len - radius]),
        jnp.array([radius, radius, half_len + radius]),
    )
    pos = " ".join(map(str, T_world_obj[:3, 3]))
    quat = " ".join(map(str, _quat_wxyz(T_world_obj[:3, :3])))
    model = _mj_model(
        mujoco,
        cam,
        f'<geom type="capsule" size="{radius} {half_len}" pos="{pos}" '
        f'quat="{quat}" material="grey"/>',
    )
    depth_mj, data = _mj_depth(mujoco, model, cam)
    depth, hit = raycast.render_depth(
        capsule_sdf, jnp.asarray(T_world_obj, jnp.float32), cam, None, box
    )
    depth, hit = np.asarray(depth), np.asarray(hit)
    iou, med, p90, n = _compare(depth_mj, depth, hit, cam.far_m)
    print(
        f"capsule vs MuJoCo render: IoU {iou:.4f}, median |diff| {med * 1e3:.4f} mm, "
        f"p90 {p90 * 1e3:.4f} mm, {n} px"
    )
    assert n > 200
    assert iou > 0.97
    assert med < _MJ_PRIMITIVE_TOL_M

    rows, cols = np.nonzero(hit)
    pick = np.linspace(0, len(rows) - 1, 12).astype(int)
    uv = np.stack([cols[pick], rows[pick]], axis=-1)
    dirs = cameras.pixel_directions_cam(cam, uv) @ cam.R_world_cam.T  # z-depth scaled
    geomid = np.zeros(1, np.int32)
    for (u, v), d in zip(uv, dirs, strict=True):
        dist = mujoco.mj_ray(model, data, cam.position_world, d, None, 1, -1, geomid)
        assert abs(dist - depth[v, u]) < 1e-4, f"pixel {(u, v)}: mj_ray {dist}, ours {depth[v, u]}"


def _shape_vs_mujoco(category, seed, yaw):
    mujoco = _mujoco_or_skip()
    shapes = pytest.importorskip("ndfjax.shapes", reason="ndfjax/shapes.py not written yet")
    params = shapes.sample_params(category, seed)
    mesh = shapes.mesh(params)
    cam = _small_camera(cameras.default_cameras()[0], 320, 240)
    T_world_obj = _pose(yaw, [0.0, 0.0, 0.0])
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "obj.stl")
        mesh.export(path)
        # Geom at the identity in a posed body: MuJoCo compensates its mesh re-centring in the geom.
        pos = " ".join(map(str, T_world_obj[:3, 3]))
        quat = " ".join(map(str, _quat_wxyz(T_world_obj[:3, :3])))
        model = _mj_model(
            mujoco,
            cam,
            f'<body pos="{pos}" quat="{quat}"><geom type="mesh" mesh="obj" '
            'material="grey"/></body>',
            f'<mesh name="obj" file="{path}"/>',
        )
    depth_mj, _ = _mj_depth(mujoco, model, cam)
    lo, hi = (np.asarray(x, np.float64) for x in shapes.bounding_box(params))
    # Trace only the pixels inside the projected bounding box (the rest cannot hit): keeps it fast.
    corners_obj = np.array([[(lo, hi)[(k >> j) & 1][j] for j in range(3)] for k in range(8)])
    uv_corners, _ = cameras.project_world(
        cam, corners_obj @ T_world_obj[:3, :3].T + T_world_obj[:3, 3]
    )
    u0, v0 = np.maximum(np.floor(uv_corners.min(axis=0)).astype(int) - 1, 0)
    u1, v1 = np.minimum(
        np.ceil(uv_corners.max(axis=0)).astype(int) + 1, [cam.width - 1, cam.height - 1]
    )
    rows, cols = np.meshgrid(np.arange(v0, v1 + 1), np.arange(u0, u1 + 1), indexing="ij")
    uv = np.stack([cols.ravel(), rows.ravel()], axis=-1)
    depth_crop, hit_crop = jax.jit(
        lambda T, uv: raycast.render_depth(
            lambda p: shapes.sdf(params, p),
            T,
            cam,
            uv,
            (jnp.asarray(lo, jnp.float32), jnp.asarray(hi, jnp.float32)),
        )
    )(jnp.asarray(T_world_obj, jnp.float32), jnp.asarray(uv))
    depth = np.full((cam.height, cam.width), cam.far_m, np.float32)
    hit = np.zeros((cam.height, cam.width), bool)
    depth[uv[:, 1], uv[:, 0]], hit[uv[:, 1], uv[:, 0]] = (
        np.asarray(depth_crop),
        np.asarray(hit_crop),
    )
    iou, med, p90, n = _compare(depth_mj, depth, hit, cam.far_m)
    print(
        f"{category} vs MuJoCo mesh render: IoU {iou:.4f}, median |diff| {med * 1e3:.3f} mm, "
        f"p90 {p90 * 1e3:.3f} mm, {n} px"
    )
    assert n > 500
    assert iou > _MIN_IOU
    assert med <= _MJ_MEDIAN_TOL_M


def test_mug_depth_matches_mujoco_mesh():
    """Mug at a yaw that shows the handle to camera 0 (yaw 20 deg): SDF tracing vs MuJoCo's
    render of shapes.mesh."""
    _shape_vs_mujoco("mug", 0, np.deg2rad(20.0) + 0.3)


def test_bottle_depth_matches_mujoco_mesh():
    _shape_vs_mujoco("bottle", 0, 0.0)
