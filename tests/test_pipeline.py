"""The shared episode pipeline (envs/pipeline.py) and its one-definition modules: stage timing,
query points, motion settings, failure names (fast: no physics)."""

from __future__ import annotations

import time
import types

import mujoco
import numpy as np
import pytest

from envs import (
    demonstrator,
    failures,
    hand_geometry,
    pipeline,
    policy_env,
    query_points,
    robot,
    tasks,
)
from envs import scene as scene_lib
from envs.timing import StageTimer, Stopwatch

# Points are float32 draws inside float64 box bounds: rounding moves a coordinate by at most
# half a float32 ulp at ~0.5 m (3e-8 m); 1e-6 m is far above that and far below any geom size.
_BOX_TOL_M = 1e-6


def test_stage_timer_records_completed_stages_and_keeps_the_dict():
    timings = {"render": 1.0}
    timer = StageTimer(timings)
    with timer("solve"):
        time.sleep(0.01)
    with pytest.raises(RuntimeError), timer("select"):
        raise RuntimeError("boom")
    assert timer.timings is timings
    assert set(timings) == {"render", "solve"}  # a stage that raised records nothing
    assert 0.01 <= timings["solve"] < 5.0
    watch = Stopwatch()
    first = watch.elapsed()
    assert 0.0 <= first <= watch.elapsed()


def test_expert_and_policy_share_one_definition_of_each_concept():
    for name in ("gripper_query_points", "fixture_query_points", "hand_bounding_box_tcp",
                 "N_QUERY_POINTS", "QUERY_SEED"):
        assert getattr(demonstrator, name) is getattr(query_points, name)
    assert policy_env.gripper_query_points is query_points.gripper_query_points
    assert demonstrator.EMPTY_CLOSE_M == policy_env.EMPTY_CLOSE_M == pipeline.EMPTY_CLOSE_M
    assert policy_env.FAILURE_STAGES is failures.FAILURE_STAGES
    assert policy_env.hand_boxes is hand_geometry.hand_boxes


def test_motion_profiles_differ_only_where_documented():
    scene = scene_lib.build_scene(scene_lib.SceneConfig(task="mug"))
    expert = pipeline.motion_config(scene, pipeline.EXPERT_MOTION)
    pol = policy_env.EpisodeConfig().motion(scene)
    default = robot.MotionConfig()
    assert expert.empty_close_m == pol.empty_close_m == pipeline.EMPTY_CLOSE_M
    assert expert.ik == pol.ik == robot.ik_config_for_scene(scene)
    assert expert.speed_scale == default.speed_scale
    assert expert.release_when_blocked == default.release_when_blocked
    assert pol.speed_scale == pipeline.POLICY_SPEED_SCALE and pol.release_when_blocked
    over = policy_env.EpisodeConfig(motion_overrides=(("speed_scale", 0.5),)).motion(scene)
    assert over.speed_scale == 0.5  # overrides come last


@pytest.mark.parametrize("task", ["mug", "bowl"])
def test_fixture_query_boxes(task):
    scene = scene_lib.build_scene(scene_lib.SceneConfig(task=task))
    mujoco.mj_forward(scene.model, scene.data)
    T = tasks.T_world_fixture(scene, task)
    fixture = tasks.get(task).fixture
    # Independent bounds: every fixture geom's box corners in the fixture frame.
    corners = np.concatenate([hand_geometry.geom_box_corners(scene.model, scene.data, g)
                              for g in tasks.fixture_geoms(scene, task)])
    c_fix = (corners - T[:3, 3]) @ T[:3, :3]
    whole = query_points.fixture_query_points(scene, task, 400, box="whole")
    assert whole.shape == (400, 3) and whole.dtype == np.float32
    assert np.all(whole >= c_fix.min(0) - _BOX_TOL_M) and np.all(whole <= c_fix.max(0) + _BOX_TOL_M)
    # The functional box: Fixture.query_box of the query geoms' world box.
    ids = [mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_GEOM, n) for n in fixture.query_geoms]
    cq = np.concatenate([hand_geometry.geom_box_corners(scene.model, scene.data, g) for g in ids])
    lo, hi = fixture.query_box(cq.min(0), cq.max(0), scene.cfg)
    func = query_points.fixture_query_points(scene, task, 400, box="functional")
    func_world = func.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    assert np.all(func_world >= lo - _BOX_TOL_M) and np.all(func_world <= hi + _BOX_TOL_M)
    np.testing.assert_array_equal(func, policy_env.fixture_query_points(scene, task, 400))
    assert not np.array_equal(whole, func)  # two boxes and two draws, both kept (docstring)
    with pytest.raises(ValueError, match="whole"):
        query_points.fixture_query_points(scene, task, box="peg")


def _ok(reason=""):
    return types.SimpleNamespace(success=not reason, reason=reason, success_lax=not reason)


def _execution(grasp="", grasp_check=None, place=None, place_check=None):
    return pipeline.Execution(None, robot.PhaseResult(not grasp, grasp), grasp_check,
                              None if place is None else robot.PhaseResult(not place, place),
                              place_check)


def _policy_names(run, physical=True):
    rec = policy_env.EpisodeRecord(trial=0, seed=0, task="mug", pose_mode="upright",
                                   object_name="x", place_success_teleport=True)
    policy_env._record_outcome(rec, run, "", physical)
    return rec.failure_stage, rec.detail, rec.success_physical


def test_each_caller_names_the_same_execution_in_its_vocabulary():
    no_ik = _execution("ik_pregrasp")
    assert demonstrator.expert_reason(no_ik) == "ik_pregrasp"
    assert _policy_names(no_ik) == (failures.IK, "ik_pregrasp", False)
    slipped = _execution("lift_dropped", _ok("not_raised"))  # POLICY_RULES ran the check
    assert _policy_names(slipped) == (failures.GRASP_SLIP, "lift_dropped", False)
    empty = _execution("", _ok("pad_left"))
    assert demonstrator.expert_reason(empty) == failures.grasp_reason("pad_left")
    assert _policy_names(empty) == (failures.GRASP_MISS, "pad_left", False)
    blocked = _execution("", _ok(), "preplace_blocked")
    assert demonstrator.expert_reason(blocked) == "preplace_blocked"
    assert _policy_names(blocked) == (failures.PLACE_BLOCKED, "preplace_blocked", False)
    missed = _execution("", _ok(), "place_blocked_released", _ok("not_on_fixture"))
    assert _policy_names(missed) == (failures.PLACE_MISS,
                                     "not_on_fixture (place_blocked_released)", False)
    placed = _execution("", _ok(), "", _ok())
    assert demonstrator.expert_reason(placed) == ""
    assert _policy_names(placed) == ("", "", True)
    assert _policy_names(_execution("", _ok()), physical=False) == ("", "", False)
