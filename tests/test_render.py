"""Tests of envs/render.py: depth back-projection against the known geometry of a box and against
mujoco.mj_ray, segmentation, the GL and ray-casting backends agreeing, crops, subsampling, and
the named failure when the object is out of view; the colour camera of the episode logs."""

import dataclasses
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import pytest

from envs import render as render_lib
from envs import scene as scene_lib
from ndfjax import cameras as cameras_lib

HALF = np.array([0.04, 0.03, 0.05])  # box half extents, m
_SURFACE_TOL_M = 1e-3  # depth buffer + pixel back-projection; the spec asks for 1 mm
_RAY_TOL_M = 1e-4  # one pixel centre, rendered depth vs analytic ray distance


def _box_sdf_world(points_world, T_world_obj):
    p = (points_world - T_world_obj[:3, 3]) @ T_world_obj[:3, :3]
    q = np.abs(p - np.array([0, 0, HALF[2]])) - HALF
    return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)


@pytest.fixture(scope="module")
def scene():
    sc = scene_lib.build_scene(scene_lib.SceneConfig(task="mug"), scene_lib.box_asset(HALF))
    scene_lib.set_object_pose(sc, scene_lib.object_on_table_pose(0.3, (0.02, -0.03)))
    return sc


@pytest.fixture(scope="module")
def gl_cams(scene):
    cams = render_lib.DepthCameras(scene, render_lib.RenderConfig(downscale=2))
    yield cams
    cams.close()


def test_points_on_box_surface_and_match_mj_ray(scene, gl_cams):
    """Every segmented, back-projected point lies within 1 mm of the box surface, points cover at
    least two faces, and one pixel's depth equals mj_ray's distance."""
    T = scene_lib.get_object_pose(scene)
    imgs = gl_cams.render()
    for img in imgs:
        mask = img.geom_id == scene.object_visual_geom
        assert mask.sum() > 100
        pts = cameras_lib.depth_to_points_world(img.camera, img.depth_m, mask)
        assert np.max(np.abs(_box_sdf_world(pts, T))) < _SURFACE_TOL_M
        p_obj = (pts - T[:3, 3]) @ T[:3, :3]
        on_top = np.abs(p_obj[:, 2] - 2 * HALF[2]) < _SURFACE_TOL_M
        on_side = np.any(np.abs(np.abs(p_obj[:, :2]) - HALF[:2]) < _SURFACE_TOL_M, axis=1)
        assert on_top.sum() > 10 and on_side.sum() > 10
    img = imgs[0]
    rows, cols = np.nonzero(img.geom_id == scene.object_visual_geom)
    r, c = rows[len(rows) // 2], cols[len(cols) // 2]
    d_cam = cameras_lib.pixel_directions_cam(img.camera, np.array([c, r]))
    vec = d_cam @ img.camera.R_world_cam.T
    geomid = np.array([-1], np.int32)
    dist = mujoco.mj_ray(scene.model, scene.data, img.camera.position_world, vec,
                         np.array([1, 1, 1, 0, 0, 0], np.uint8), 1, -1, geomid)
    assert geomid[0] == scene.object_visual_geom
    assert img.depth_m[r, c] == pytest.approx(dist, abs=_RAY_TOL_M)  # |d_cam_z| = 1: dist = depth


def test_cloud_is_segmented_cropped_subsampled(scene, gl_cams):
    """object_cloud returns n_points object points (none of the table), deterministic per seed."""
    oc = render_lib.object_cloud(gl_cams, np.random.default_rng(0))
    assert oc.points_world.shape == (1000, 3) and np.all(np.isfinite(oc.points_world))
    assert not oc.with_replacement and oc.n_points_cropped >= 1000
    assert np.max(np.abs(_box_sdf_world(oc.points_world, scene_lib.get_object_pose(scene)))) < 1e-3
    assert len(oc.images) == 4 and all(v > 0 for v in oc.n_object_pixels.values())
    assert oc.images[0].depth_m.shape == (240, 320)
    again = render_lib.object_cloud(gl_cams, np.random.default_rng(0))
    np.testing.assert_array_equal(oc.points_world, again.points_world)
    other = render_lib.object_cloud(gl_cams, np.random.default_rng(1))
    assert not np.array_equal(oc.points_world, other.points_world)


def test_crop_and_subsample():
    """The box crop, then the 0.2 m ball around the mean; subsampling sizes and replacement."""
    cfg = render_lib.RenderConfig()
    rng = np.random.default_rng(0)
    cluster = rng.normal(0, 0.01, (500, 3)) + (0, 0, 0.1)
    outliers = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, -0.3], [0.35, 0.0, 0.1]])
    kept = render_lib.crop_cloud(np.concatenate([cluster, outliers]), cfg)
    assert kept.shape == (500, 3)
    sub, rep = render_lib.subsample(kept, 100, rng)
    assert sub.shape == (100, 3) and not rep and len(np.unique(sub, axis=0)) == 100
    sub, rep = render_lib.subsample(kept, 800, rng)
    assert sub.shape == (800, 3) and rep


def test_gl_and_raycast_agree(scene):
    """Both backends see the same object pixels (IoU > 0.97) at the same depths (< 1 mm)."""
    cfg = render_lib.RenderConfig(downscale=4, camera_names=("cam0", "cam2"))
    with render_lib.DepthCameras(scene, cfg) as gl:
        a = gl.render()
    b = render_lib.DepthCameras(scene, dataclasses.replace(cfg, backend="raycast")).render()
    for ia, ib in zip(a, b, strict=True):
        ma = ia.geom_id == scene.object_visual_geom
        mb = ib.geom_id == scene.object_visual_geom
        assert (ma & mb).sum() / (ma | mb).sum() > 0.97
        both = ma & mb
        assert np.max(np.abs(ia.depth_m[both] - ib.depth_m[both])) < 1e-3


def test_object_out_of_view_raises(scene):
    """An object nobody sees gives ObjectNotVisible, naming the blind cameras."""
    T_before = scene_lib.get_object_pose(scene)
    T = np.eye(4)
    T[:3, 3] = (0.0, 0.0, -0.5)  # under the table top, hidden from every camera
    scene_lib.set_object_pose(scene, T)
    try:
        with render_lib.DepthCameras(scene, render_lib.RenderConfig(downscale=4)) as cams:
            with pytest.raises(render_lib.ObjectNotVisible, match="cam0"):
                render_lib.object_cloud(cams, np.random.default_rng(0))
    finally:
        scene_lib.set_object_pose(scene, T_before)


def test_require_all_cameras(scene):
    """At the table corner (0.6, 0.45) cam0 and cam3 (at +x, looking back over the object) do not
    see the object: by default they are reported with zero pixels, with require_all_cameras the
    call raises ObjectNotVisible naming them."""
    T_before = scene_lib.get_object_pose(scene)
    scene_lib.set_object_pose(scene, scene_lib.object_on_table_pose(0.0, (0.6, 0.45)))
    try:
        cfg = render_lib.RenderConfig(downscale=4, min_points=1)
        with render_lib.DepthCameras(scene, cfg) as cams:
            counts = render_lib.object_cloud(cams, np.random.default_rng(0)).n_object_pixels
        assert counts["cam0"] == 0 and counts["cam3"] == 0
        assert counts["cam1"] > 0 and counts["cam2"] > 0
        strict = render_lib.RenderConfig(downscale=4, min_points=1, require_all_cameras=True)
        with render_lib.DepthCameras(scene, strict) as cams:
            with pytest.raises(render_lib.ObjectNotVisible, match="cam0"):
                render_lib.object_cloud(cams, np.random.default_rng(0))
    finally:
        scene_lib.set_object_pose(scene, T_before)


def test_bad_config():
    with pytest.raises(ValueError, match="backend"):
        render_lib.RenderConfig(backend="vulkan")
    with pytest.raises(ValueError, match="downscale"):
        render_lib.RenderConfig(downscale=0)


def test_viewer_camera_renders_what_its_spec_says(scene):
    """The free camera's OpenGL pose (the mean of the two eyes) is the CameraSpec's."""
    with render_lib.ColorCamera(scene.model) as cam:
        cam.render(scene.data.qpos)
        gl = cam._renderer.scene.camera
        pos = 0.5 * (np.array(gl[0].pos) + np.array(gl[1].pos))
        _GL_TOL = 1e-6  # mjvGLCamera holds float32
        np.testing.assert_allclose(pos, cam.spec.position_world, atol=_GL_TOL)
        np.testing.assert_allclose(gl[0].forward, -cam.spec.R_world_cam[:, 2], atol=_GL_TOL)
        np.testing.assert_allclose(gl[0].up, cam.spec.R_world_cam[:, 1], atol=_GL_TOL)
    assert cam.spec.fovy_deg == scene.model.vis.global_.fovy


def test_color_camera_poses_its_own_data_not_the_scene(scene):
    m, d = scene.model, scene.data
    qpos0, time0, xpos0 = d.qpos.copy(), float(d.time), d.xpos.copy()
    q_moved = qpos0.copy()
    q_moved[:7] += 0.4  # the arm's joints
    with render_lib.ColorCamera(m, render_lib.viewer_camera(m, 64, 48)) as cam:
        a = cam.render(qpos0)
        b = cam.render(q_moved)
        a2 = cam.render(qpos0)
    assert a.shape == (48, 64, 3) and a.dtype == np.uint8
    np.testing.assert_array_equal(a, a2)  # the same state gives the same image
    assert np.abs(a.astype(int) - b).mean() > 1  # the arm moved in the picture
    np.testing.assert_array_equal(d.qpos, qpos0)  # the simulation's state is untouched
    np.testing.assert_array_equal(d.xpos, xpos0)
    assert d.time == time0
    with pytest.raises(ValueError, match="qpos must have shape"):
        with render_lib.ColorCamera(m, render_lib.viewer_camera(m, 8, 6)) as cam:
            cam.render(np.zeros(3))
    odd = cameras_lib.CameraSpec("elsewhere", np.eye(4), width=8, height=6, fovy_deg=10.0)
    with pytest.raises(ValueError, match="viewer_camera"):
        render_lib.ColorCamera(m, odd)
