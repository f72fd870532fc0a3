"""Tests of envs/demonstrator.py: the expert's grasp geometry, the demo file format (round trip,
corrupt / truncated / wrong-version / incomplete files fail with DemoFormatError), the shipped
demos under demos/<task>/ (if present) and one scripted episode run end to end."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pathlib

import numpy as np
import pytest

from envs import demo_file, tasks
from envs import demonstrator as demo_lib
from envs import scene as scene_lib
from ndfjax import shapes

_DEMOS = pathlib.Path(__file__).resolve().parents[1] / "demos"
_POSE_TOL = 1e-9  # float64 poses stored as float64


def _synthetic_demo(task="bowl", seed=4) -> demo_lib.Demo:
    rng = np.random.default_rng(seed)
    spec = tasks.task_spec(task)
    T = demo_lib.start_pose(seed)
    T_place = tasks.shelf_place_pose(shapes.sample_params(spec.category, seed))
    return demo_lib.Demo(
        format_version=demo_lib.FORMAT_VERSION, task=task, category=spec.category,
        fixture=spec.fixture.name, seed=seed,
        cloud_world=(rng.normal(size=(1000, 3)) * 0.05).astype(np.float32),  # metres
        T_world_obj_start=T, T_world_tcp_grasp=T @ T, T_world_obj_place=T_place,
        T_place_rel=T_place @ np.linalg.inv(T), T_world_fixture=np.eye(4),
        T_world_obj_final=T_place,
        query_pts_gripper_tcp=rng.uniform(size=(500, 3)).astype(np.float32),
        query_pts_fixture=rng.uniform(size=(500, 3)).astype(np.float32),
        params=shapes.sample_params(spec.category, seed), grasp_success=True,
        place_success_teleport=False, place_success_physical=True)


def _assert_demos_equal(a: demo_lib.Demo, b: demo_lib.Demo):
    for f in ("format_version", "task", "category", "fixture", "seed", "grasp_success",
              "place_success_teleport", "place_success_physical"):
        assert getattr(a, f) == getattr(b, f), f
    for f in ("cloud_world", "query_pts_gripper_tcp", "query_pts_fixture"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    for f in demo_file._POSE_FIELDS:
        np.testing.assert_allclose(getattr(a, f), getattr(b, f), atol=_POSE_TOL)
    for x, y in zip(a.params, b.params, strict=True):
        np.testing.assert_array_equal(x, y)


def test_save_load_round_trip_is_exact_and_small(tmp_path):
    demo = _synthetic_demo()
    path = demo_lib.save_demo(tmp_path / "demo_00.npz", demo)
    _assert_demos_equal(demo, demo_lib.load_demo(path))
    assert path.stat().st_size < 60_000
    assert [p.name for p in tmp_path.iterdir()] == ["demo_00.npz"]  # no temp file left behind
    (loaded,) = demo_lib.load_demos(tmp_path, task="bowl")
    np.testing.assert_allclose(loaded.T_world_tcp_place,
                               loaded.T_place_rel @ loaded.T_world_tcp_grasp)


def test_corrupt_and_truncated_files_raise_a_clear_error(tmp_path):
    bad = tmp_path / "demo_00.npz"
    bad.write_bytes(b"this is not a zip file")
    with pytest.raises(demo_lib.DemoFormatError, match="corrupt"):
        demo_lib.load_demo(bad)
    good = demo_lib.save_demo(tmp_path / "demo_01.npz", _synthetic_demo())
    data = good.read_bytes()
    good.write_bytes(data[: len(data) // 2])
    with pytest.raises(demo_lib.DemoFormatError, match="corrupt"):
        demo_lib.load_demo(good)
    with pytest.raises(demo_lib.DemoFormatError, match="no such"):
        demo_lib.load_demo(tmp_path / "missing.npz")


def test_wrong_version_and_missing_field_raise(tmp_path):
    arrays = demo_file._demo_arrays(_synthetic_demo())
    np.savez(tmp_path / "v.npz", **{**arrays, "format_version": np.int32(99)})
    with pytest.raises(demo_lib.DemoFormatError, match="format version 99"):
        demo_lib.load_demo(tmp_path / "v.npz")
    del arrays["T_place_rel"]
    np.savez(tmp_path / "m.npz", **arrays)
    with pytest.raises(demo_lib.DemoFormatError, match="T_place_rel"):
        demo_lib.load_demo(tmp_path / "m.npz")
    with pytest.raises(demo_lib.DemoFormatError, match="no demo_"):
        demo_lib.load_demos(tmp_path / "empty")


def test_start_pose_is_upright_seeded_and_near_the_centre():
    a, b, c = demo_lib.start_pose(5), demo_lib.start_pose(5), demo_lib.start_pose(6)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    for T in (a, c):
        assert T[2, 2] == 1.0 and T[2, 3] == 0.0
        assert np.all(np.abs(T[:2, 3]) <= demo_lib.START_XY_HALF_RANGE_M)


def test_rim_grasps_put_the_tcp_inside_the_wall_away_from_the_handle():
    """Mug rim grasps: the tcp (pad centre) lies inside the wall material (SDF < 0), the approach
    points straight down, the closing line is radial, and the grasp point is >= 35 degrees from
    the handle (+x)."""
    params = shapes.sample_params("mug", 7)
    T0 = demo_lib.start_pose(7)
    plans = demo_lib.candidate_plans("mug", params, T0, scene_lib.SceneConfig(task="mug"))
    assert plans
    for plan in plans:
        T_obj_tcp = np.linalg.inv(T0) @ plan.T_world_tcp_grasp
        p = T_obj_tcp[:3, 3]
        assert shapes.sdf_np(params, p[None])[0] < 0
        np.testing.assert_allclose(T_obj_tcp[:3, 2], [0, 0, -1], atol=1e-12)
        radial = p[:2] / np.linalg.norm(p[:2])
        assert abs(abs(np.dot(T_obj_tcp[:2, 1], radial)) - 1) < 1e-9
        assert np.degrees(np.arccos(radial[0])) >= demo_lib.MUG_MIN_GRASP_ANGLE_FROM_HANDLE_DEG


def test_bottle_side_grasp_closes_horizontally_across_the_axis():
    params = shapes.sample_params("bottle", 2)
    T0 = demo_lib.start_pose(2)
    for plan in demo_lib.candidate_plans("bottle", params, T0,
                                         scene_lib.SceneConfig(task="bottle")):
        T = plan.T_world_tcp_grasp
        assert abs(T[2, 1]) < 1e-12  # closing line horizontal
        np.testing.assert_allclose(T[:2, 3], T0[:2, 3], atol=1e-12)  # on the bottle's axis
        # The relative transform keeps the bottle upright.
        np.testing.assert_allclose(plan.T_place_rel(T0)[2, :3], [0, 0, 1], atol=1e-12)


def test_query_points_are_fixed_and_inside_their_boxes():
    sc = scene_lib.build_scene(scene_lib.SceneConfig(task="mug"))
    q1 = demo_lib.gripper_query_points(sc.model)
    q2 = demo_lib.gripper_query_points(sc.model)
    np.testing.assert_array_equal(q1, q2)
    lo, hi = demo_lib.hand_bounding_box_tcp(sc.model)
    assert q1.shape == (500, 3) and q1.dtype == np.float32
    assert np.all(q1 >= lo - 1e-6) and np.all(q1 <= hi + 1e-6)
    # The open hand spans the 8 cm opening plus the fingers along the closing line (tcp y).
    assert hi[1] - lo[1] > 0.1
    qf = demo_lib.fixture_query_points(sc, "mug")
    assert qf.shape == (500, 3) and qf[:, 2].max() > 0.3  # up to the pole top in the rack frame


@pytest.mark.parametrize("task", tasks.TASKS)
def test_shipped_demos_load_with_documented_shapes(task):
    folder = _DEMOS / task
    if not any(folder.glob("demo_*.npz")):
        pytest.skip(f"no shipped demos in {folder}")
    demos = demo_lib.load_demos(folder, task=task)
    assert len(demos) == 10
    for d in demos:
        assert d.cloud_world.shape == (1000, 3) and d.cloud_world.dtype == np.float32
        assert d.query_pts_gripper_tcp.shape == (500, 3)
        assert d.query_pts_fixture.shape == (500, 3)
        assert shapes.split_of(d.seed) == "train"
        assert d.grasp_success and d.place_success_physical
        np.testing.assert_allclose(d.T_place_rel @ d.T_world_obj_start, d.T_world_obj_place,
                                   atol=1e-9)
        np.testing.assert_array_equal(d.query_pts_gripper_tcp, demos[0].query_pts_gripper_tcp)
        # The cloud is the object at its start pose: its points lie near the object's surface.
        pts_obj = (d.cloud_world - d.T_world_obj_start[:3, 3]) @ d.T_world_obj_start[:3, :3]
        assert np.median(np.abs(shapes.sdf_np(d.params, pts_obj))) < 0.003
    assert len({d.seed for d in demos}) == 10


def test_one_scripted_episode_runs_end_to_end(tmp_path):
    """Bottle, training seed 1: grasp, lift, place on the shelf; all three checks succeed and
    the demo round-trips through the file format."""
    cfg = demo_lib.DemoConfig(task="bottle")
    res = demo_lib.run_episode(1, cfg)
    assert res.success, res.reason
    assert res.grasp_success and res.place_success_physical and res.place_success_teleport
    final = res.demo.T_world_obj_final
    assert abs(final[2, 3] - scene_lib.SHELF_POS_WORLD[2]) < 0.005  # standing on the plate
    path = demo_lib.save_demo(tmp_path / "demo_00.npz", res.demo)
    _assert_demos_equal(res.demo, demo_lib.load_demo(path))


def test_test_split_seed_is_refused():
    with pytest.raises(ValueError, match="test instance"):
        demo_lib.run_episode(shapes.split_seeds("test", 1)[0], demo_lib.DemoConfig(task="mug"))
