"""Tests of envs/scene.py: compilation per task, cameras equal to ndfjax.cameras, object insertion,
pose round trip, the hold weld and free fall onto the table, and contact switching."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import pytest

from envs import scene as scene_lib
from envs import tasks
from ndfjax import cameras as cameras_lib

_POSE_TOL = 1e-9  # qpos round trip through a quaternion, float64
_HOLD_TOL_M = 1e-4  # the stiff weld sags ~2 um under gravity; 0.1 mm is "does not move"
_HOLD_TOL_RAD = 1e-4


def _tilted_pose():
    """An arbitrary tilted pose in the air, above the table centre."""
    axis = np.array([0.3, -0.8, 0.5])
    axis /= np.linalg.norm(axis)
    angle = 1.1
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    T = np.eye(4)
    T[:3, :3] = np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K
    T[:3, 3] = (0.08, -0.05, 0.3)
    return T


def _rot_angle(R):
    return float(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))


@pytest.fixture(scope="module")
def box_scene():
    return scene_lib.build_scene(scene_lib.SceneConfig(task="mug"),
                                 scene_lib.box_asset((0.03, 0.02, 0.05)))


@pytest.mark.parametrize("task", tasks.TASKS)
def test_compiles_per_task_with_fixtures_and_names(task):
    """Each task compiles with its own fixture only (mug: the rack, bowl/bottle: the shelf);
    named geom sets are filled."""
    sc = scene_lib.build_scene(scene_lib.SceneConfig(task=task))
    for fixture in tasks.FIXTURES:
        assert bool(fixture.geoms(sc)) == (fixture is tasks.get(task).fixture), fixture.name
    assert sc.fixture_geoms == frozenset().union(*(f.geoms(sc) for f in tasks.FIXTURES))
    assert len(sc.robot_geoms) > 10 and sc.finger_pad_geoms <= sc.finger_geoms <= sc.robot_geoms
    assert len(sc.table_geoms) == 5 and sc.floor_geom >= 0
    assert not sc.has_object and sc.model.nmat >= 1
    assert sc.model.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    base = mujoco.mj_name2id(sc.model, mujoco.mjtObj.mjOBJ_BODY, "panda_link0")
    np.testing.assert_allclose(sc.data.xpos[base], scene_lib.ROBOT_BASE_WORLD)
    # The robot at home does not touch anything.
    assert sc.data.ncon == 0
    both = scene_lib.build_scene(scene_lib.SceneConfig(task=task, include_rack_and_shelf=True))
    assert tasks.RACK.geoms(both) and tasks.SHELF.geoms(both)


def test_cameras_match_shared_definition(box_scene):
    """Camera positions, orientations and fovy in the model equal ndfjax.cameras (same names)."""
    m, d = box_scene.model, box_scene.data
    for cam in cameras_lib.default_cameras():
        c = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, cam.name)
        assert c >= 0
        np.testing.assert_allclose(d.cam_xpos[c], cam.position_world, atol=1e-9)
        np.testing.assert_allclose(d.cam_xmat[c].reshape(3, 3), cam.R_world_cam, atol=1e-9)
        assert m.cam_fovy[c] == pytest.approx(cam.fovy_deg)
    assert m.vis.map.znear * m.stat.extent == pytest.approx(cameras_lib.NEAR_M, rel=1e-6)
    assert m.vis.map.zfar * m.stat.extent == pytest.approx(cameras_lib.FAR_M, rel=1e-6)


def test_rack_and_shelf_geometry():
    """Rack and shelf dimensions as specified, at the configured positions."""
    cfg = scene_lib.SceneConfig(task="mug", include_rack_and_shelf=True,
                                rack_pos_world=(0.1, 0.3, 0.0), shelf_pos_world=(0.0, -0.3, 0.2))
    sc = scene_lib.build_scene(cfg)
    m, d = sc.model, sc.data
    g = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)  # noqa: E731
    assert m.geom_size[g("rack_pole"), 0] == pytest.approx(0.025)
    pole_top = d.geom_xpos[g("rack_pole"), 2] + m.geom_size[g("rack_pole"), 1] + 0.025
    assert pole_top == pytest.approx(0.38)
    peg_axis = d.geom_xmat[g("rack_peg")].reshape(3, 3)[:, 2]
    elevation = np.degrees(np.arcsin(abs(peg_axis[2])))
    assert elevation == pytest.approx(50.0, abs=1e-6)
    np.testing.assert_allclose(d.xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "rack")],
                               (0.1, 0.3, 0.0))
    plate = g("shelf_plate")
    np.testing.assert_allclose(2 * m.geom_size[plate, :2], (0.30, 0.14))
    assert d.geom_xpos[plate, 2] + m.geom_size[plate, 2] == pytest.approx(0.2)


def test_object_insertion_and_pose_round_trip(box_scene):
    """The stand-in box gets mass = volume x density, and set/get pose round-trips."""
    sc = box_scene
    vol = 0.06 * 0.04 * 0.10
    assert sc.object_mass_kg == pytest.approx(vol * tasks.get("mug").density_kg_m3)
    assert sc.model.body_mass[sc.object_body] == pytest.approx(sc.object_mass_kg)
    assert len(sc.object_geoms) == 1 and sc.object_visual_geom not in sc.object_geoms
    assert sc.model.geom_group[sc.object_visual_geom] <= 2
    assert all(sc.model.geom_group[g] == 3 for g in sc.object_geoms)
    T = _tilted_pose()
    scene_lib.set_object_pose(sc, T)
    np.testing.assert_allclose(scene_lib.get_object_pose(sc), T, atol=_POSE_TOL)
    np.testing.assert_allclose(sc.data.xpos[sc.object_body], T[:3, 3], atol=_POSE_TOL)
    with pytest.raises(ValueError, match="rotation"):
        scene_lib.set_object_pose(sc, np.diag([1.0, 1.0, -1.0, 1.0]))


def test_held_object_stays_then_falls_and_rests_on_table(box_scene):
    """Held in a tilted pose in the air for 1 s it stays (< 0.1 mm, < 0.1 mrad); released it falls
    and comes to rest on the table (touching it, bottom face near z = 0, velocity ~0)."""
    sc = box_scene
    scene_lib.reset_to_home(sc)
    T = _tilted_pose()
    scene_lib.set_object_pose(sc, T)
    scene_lib.hold_object(sc, True)
    for _ in range(int(1.0 / sc.model.opt.timestep)):
        mujoco.mj_step(sc.model, sc.data)
    T1 = scene_lib.get_object_pose(sc)
    assert np.linalg.norm(T1[:3, 3] - T[:3, 3]) < _HOLD_TOL_M
    assert _rot_angle(T1[:3, :3].T @ T[:3, :3]) < _HOLD_TOL_RAD
    scene_lib.hold_object(sc, False)
    assert not scene_lib.is_held(sc)
    for _ in range(int(1.5 / sc.model.opt.timestep)):
        mujoco.mj_step(sc.model, sc.data)
    T2 = scene_lib.get_object_pose(sc)
    assert T2[2, 3] < 0.1  # it fell from 0.3 m
    assert scene_lib.contacting_geoms(sc, sc.object_geoms, sc.table_geoms)
    v = sc.data.qvel[sc.object_qvel_adr:sc.object_qvel_adr + 6]
    assert np.max(np.abs(v)) < 1e-2
    # Lowest box corner at the table plane (soft contact: within 2 mm).
    corners = np.array([[x, y, z] for x in (-0.03, 0.03) for y in (-0.02, 0.02) for z in (0, 0.1)])
    z = (corners @ T2[:3, :3].T + T2[:3, 3])[:, 2]
    assert abs(z.min()) < 2e-3


def test_resting_pose_is_stable(box_scene):
    """object_on_table_pose puts the upright object on the table: released, it barely moves."""
    sc = box_scene
    scene_lib.reset_to_home(sc)
    T = scene_lib.object_on_table_pose(0.7, (0.05, -0.1))
    scene_lib.set_object_pose(sc, T)
    scene_lib.hold_object(sc, False)
    for _ in range(250):
        mujoco.mj_step(sc.model, sc.data)
    T1 = scene_lib.get_object_pose(sc)
    assert np.linalg.norm(T1[:3, 3] - T[:3, 3]) < 1e-3
    assert _rot_angle(T1[:3, :3].T @ T[:3, :3]) < 1e-2


def test_contacts_switch_and_restore(box_scene):
    """With the object's and table's contacts off the released object falls through the table;
    contacts_only keeps just the chosen pairs; restore_contacts gives the built values back."""
    sc = box_scene
    scene_lib.reset_to_home(sc)
    scene_lib.set_contacts(sc, sc.object_geoms, False)
    assert all(sc.model.geom_contype[g] == 0 for g in sc.object_geoms)
    scene_lib.hold_object(sc, False)
    for _ in range(250):
        mujoco.mj_step(sc.model, sc.data)
    assert scene_lib.get_object_pose(sc)[2, 3] < -0.05
    rack = tasks.RACK.geoms(sc)
    scene_lib.contacts_only(sc, sc.object_geoms | rack)
    assert sc.model.geom_contype[next(iter(sc.table_geoms))] == 0
    assert all(sc.model.geom_conaffinity[g] == 1 for g in rack)
    scene_lib.restore_contacts(sc)
    np.testing.assert_array_equal(sc.model.geom_contype, sc.default_contype)
    np.testing.assert_array_equal(sc.model.geom_conaffinity, sc.default_conaffinity)


def test_bad_config_raises():
    with pytest.raises(ValueError, match="task"):
        scene_lib.SceneConfig(task="cup")
    with pytest.raises(ValueError, match="half_extents"):
        scene_lib.box_asset((0.1, -0.1, 0.1))


def _shapes_ready():
    try:
        from ndfjax import shapes
    except ImportError:
        return False
    return all(hasattr(shapes, n) for n in ("mesh", "collision_pieces", "sample_params"))


@pytest.mark.skipif(not _shapes_ready(), reason="ndfjax.shapes has no mesh/collision_pieces yet")
@pytest.mark.parametrize("task", tasks.TASKS)
def test_shape_instances_insert_hold_and_rest(task):
    """A shapes.py instance of each category inserts, is held, and rests upright when released."""
    from ndfjax import shapes

    params = shapes.sample_params(tasks.get(task).category, 0)
    sc = scene_lib.build_scene(scene_lib.SceneConfig(task=task),
                               scene_lib.object_asset_from_shape(params))
    assert sc.object_mass_kg > 0 and len(sc.object_geoms) >= 1
    T = scene_lib.object_on_table_pose(0.4, (0.0, 0.0))
    scene_lib.set_object_pose(sc, T)
    scene_lib.hold_object(sc, False)
    for _ in range(500):
        mujoco.mj_step(sc.model, sc.data)
    T1 = scene_lib.get_object_pose(sc)
    assert np.linalg.norm(T1[:3, 3] - T[:3, 3]) < 3e-3
    assert _rot_angle(T1[:3, :3].T @ T[:3, :3]) < 3e-2


def test_pinch_grasp_holds_box_against_gravity():
    """Closing the gripper on a 5 cm box (0.6 kg, off-centre grasp) at home and releasing the hold:
    the box stays between the pads (touching them) and moves < 3 mm in 1 s."""
    sc = scene_lib.build_scene(scene_lib.SceneConfig(task="bottle"),
                               scene_lib.box_asset((0.025, 0.025, 0.06)))
    m, d = sc.model, sc.data
    tcp = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tcp")
    R_tcp, p_tcp = d.site_xmat[tcp].reshape(3, 3), d.site_xpos[tcp].copy()
    T = np.eye(4)
    T[:3, :3] = np.stack([R_tcp[:, 1], R_tcp[:, 2], R_tcp[:, 0]], axis=1)  # box z along tcp x
    T[:3, 3] = p_tcp - T[:3, 2] * 0.04  # grasped 2 cm off its centre of mass
    scene_lib.set_object_pose(sc, T)
    d.ctrl[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, "panda_gripper")] = 0.0
    for _ in range(250):
        mujoco.mj_step(m, d)
    scene_lib.hold_object(sc, False)
    T0 = scene_lib.get_object_pose(sc)
    for _ in range(500):
        mujoco.mj_step(m, d)
    assert np.linalg.norm(scene_lib.get_object_pose(sc)[:3, 3] - T0[:3, 3]) < 3e-3
    assert scene_lib.contacting_geoms(sc, sc.object_geoms, sc.finger_pad_geoms)
