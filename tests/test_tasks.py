"""Tests of envs/tasks.py: the success checks on poses with a known answer.

A mug posed by hand with its handle hole around the peg (computed here from the rack's peg sites
in the compiled model and shapes.semantic_frames, independently of tasks.mug_place_pose) must
count as hung in both place checks; one beside the rack must not. A bowl or bottle set upright on
the shelf counts; upside down on the shelf it fails the upright condition; beside the shelf it
fails. The grasp check fails for an object standing untouched on the table.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import pytest

from envs import scene as scene_lib
from envs import tasks
from ndfjax import shapes

_SEED = 3  # a training instance; any seed works, fixed for reproducibility


@pytest.fixture(scope="module")
def scenes():
    out = {}
    for task in tasks.TASKS:
        params = shapes.sample_params(tasks.get(task).category, _SEED)
        sc = scene_lib.build_scene(scene_lib.SceneConfig(task=task),
                                   scene_lib.object_asset_from_shape(params))
        out[task] = (sc, params)
    return out


def _site(scene, name):
    return scene.data.site_xpos[mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_SITE, name)]


def _mug_on_peg_by_hand(scene, params):
    """T_world_obj with the handle hole centred on the peg axis, 6 cm out from the pole along the
    peg, the hole axis along the peg, the handle above the body (from the model's peg sites)."""
    base, tip = _site(scene, "rack_peg_base"), _site(scene, "rack_peg_tip")
    d = (tip - base) / np.linalg.norm(tip - base)
    up = np.array([0.0, 0.0, 1.0])
    x_h = up - np.dot(up, d) * d
    x_h /= np.linalg.norm(x_h)
    z_h = -d
    T_world_handle = np.eye(4)
    T_world_handle[:3, :3] = np.stack([x_h, np.cross(z_h, x_h), z_h], axis=1)
    T_world_handle[:3, 3] = base + 0.06 * d
    return T_world_handle @ np.linalg.inv(shapes.semantic_frames(params)["T_obj_handle"])


def _release_at(scene, T):
    scene_lib.reset_to_home(scene, T)
    scene_lib.hold_object(scene, False)


def test_mug_on_peg_by_hand_counts_as_hung_in_both_checks(scenes):
    sc, params = scenes["mug"]
    T = _mug_on_peg_by_hand(sc, params)
    scene_lib.reset_to_home(sc)
    tele = tasks.check_place_teleport(sc, "mug", T)
    assert tele.success, tele
    _release_at(sc, T)
    phys = tasks.check_place_physical(sc, "mug")
    assert phys.success, phys
    assert not phys.touches_table and not phys.touches_floor


def test_mug_place_pose_puts_the_hole_on_the_peg_and_hangs(scenes):
    """tasks.mug_place_pose agrees with the hand-made pose's geometry: hole centre on the peg axis
    (model sites), hole axis along the peg; and it passes both checks."""
    sc, params = scenes["mug"]
    T = tasks.mug_place_pose(params, com_obj=sc.model.body_ipos[sc.object_body])
    T_h = T @ shapes.semantic_frames(params)["T_obj_handle"]
    base, tip = _site(sc, "rack_peg_base"), _site(sc, "rack_peg_tip")
    d = (tip - base) / np.linalg.norm(tip - base)
    off = T_h[:3, 3] - base
    assert np.linalg.norm(off - np.dot(off, d) * d) < 1e-9  # on the axis
    assert abs(abs(np.dot(T_h[:3, 2], d)) - 1.0) < 1e-9  # hole axis along the peg
    scene_lib.reset_to_home(sc)
    assert tasks.check_place_teleport(sc, "mug", T).success
    _release_at(sc, T)
    assert tasks.check_place_physical(sc, "mug").success


def test_mug_beside_the_rack_is_not_hung(scenes):
    sc, params = scenes["mug"]
    T = _mug_on_peg_by_hand(sc, params)
    T[0, 3] += 0.15  # same height, 15 cm beside the peg: nothing threads the handle
    scene_lib.reset_to_home(sc)
    tele = tasks.check_place_teleport(sc, "mug", T)
    assert not tele.success and tele.reason == "not_on_fixture", tele
    _release_at(sc, T)
    phys = tasks.check_place_physical(sc, "mug")
    assert not phys.success, phys


def test_teleport_check_restores_the_scene(scenes):
    sc, params = scenes["mug"]
    scene_lib.reset_to_home(sc)
    qpos0 = sc.data.qpos.copy()
    contype0 = sc.model.geom_contype.copy()
    tasks.check_place_teleport(sc, "mug", _mug_on_peg_by_hand(sc, params))
    np.testing.assert_array_equal(sc.data.qpos, qpos0)
    np.testing.assert_array_equal(sc.model.geom_contype, contype0)
    assert scene_lib.is_held(sc)


def _upside_down_on_shelf(params):
    T = tasks.shelf_place_pose(params)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # turned over about x
    T[2, 3] += float(shapes.semantic_frames(params)["height"])  # the top now rests on the plate
    return T


@pytest.mark.parametrize("task", ["bowl", "bottle"])
def test_upright_on_the_shelf_counts(scenes, task):
    sc, params = scenes[task]
    T = tasks.shelf_place_pose(params, yaw_rad=0.7)
    scene_lib.reset_to_home(sc)
    tele = tasks.check_place_teleport(sc, task, T)
    assert tele.success and tele.success_lax and tele.upright, tele
    _release_at(sc, T)
    phys = tasks.check_place_physical(sc, task)
    assert phys.success and phys.success_lax, phys
    assert phys.tilt_deg < 5.0


@pytest.mark.parametrize("task", ["bowl", "bottle"])
def test_upside_down_on_the_shelf_fails_the_upright_check(scenes, task):
    # Both checks fail it for the upright condition alone: the lax (reference) criterion, which
    # has no upright condition, passes it, so the object really rests on the shelf.
    sc, params = scenes[task]
    T = _upside_down_on_shelf(params)
    scene_lib.reset_to_home(sc)
    tele = tasks.check_place_teleport(sc, task, T)
    assert not tele.success and tele.reason == "not_upright", tele
    assert tele.success_lax and tele.tilt_deg > 90.0, tele
    _release_at(sc, T)
    phys = tasks.check_place_physical(sc, task)
    assert not phys.success and phys.reason == "not_upright"
    assert not phys.upright and phys.tilt_deg > 90.0, phys


@pytest.mark.parametrize("task", ["bowl", "bottle"])
def test_dropped_beside_the_shelf_fails(scenes, task):
    sc, params = scenes[task]
    T = tasks.shelf_place_pose(params)
    T[1, 3] += 0.25  # in front of the shelf, in the air at plate height
    scene_lib.reset_to_home(sc)
    tele = tasks.check_place_teleport(sc, task, T)
    assert not tele.success and not tele.touches_fixture, tele
    _release_at(sc, T)
    phys = tasks.check_place_physical(sc, task)
    assert not phys.success and phys.touches_table, phys


def test_grasp_check_fails_for_an_untouched_object(scenes):
    sc, _ = scenes["bottle"]
    scene_lib.reset_to_home(sc)
    T0 = scene_lib.get_object_pose(sc)
    with pytest.raises(ValueError, match="still held"):
        tasks.check_grasp(sc, T0)
    scene_lib.hold_object(sc, False)
    res = tasks.check_grasp(sc, T0)
    assert not res.success and res.reason == "pad_left" and res.pad_dist_m.min() > 0.01


def test_unknown_task_is_a_clear_error():
    with pytest.raises(ValueError, match="choose one of"):
        tasks.task_spec("cup")
