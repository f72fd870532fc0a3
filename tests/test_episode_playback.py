"""Tests for envs/episode_playback.py and its use in policy_env.run_host_episode: the episode log
carries colour frames, link poses and events, and logging changes no physics.

One short bowl episode (expert candidates, no network) is executed three times on fresh scenes:
without a writer, with a writer, and directly through execute_and_check with an independent
trajectory log that copies MuJoCo's data.xpos/xquat, the reference for the logged link poses.
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from mcap.reader import make_reader

from envs import demonstrator, episode_log, episode_playback, policy_env, robot
from envs import render as render_lib
from envs import scene as scene_lib
from ndfjax import shapes

_POSE_TOL = 1e-12  # float64 pose -> (x, y, z, w) quaternion in JSON -> matrix: ~1e-16 per entry
_SEED = shapes.split_seeds("train", 1)[0]


def _fresh_scene():
    params = shapes.sample_params("bowl", _SEED)
    scene = scene_lib.build_scene(scene_lib.SceneConfig(task="bowl"),
                                  scene_lib.object_asset_from_shape(params))
    T0 = demonstrator.start_pose(_SEED)
    scene_lib.reset_to_home(scene, T0)
    return scene, T0, params


@pytest.fixture(scope="module")
def inputs():
    return expert_inputs()


def expert_inputs():
    """The episode's inputs: the expert's first three candidates as the "solution", and the
    cloud (skips the test without an OpenGL context). Also used by tests/test_reobserve.py."""
    scene, T0, params = _fresh_scene()
    plans = demonstrator.candidate_plans("bowl", params, T0, scene.cfg,
                                         com_obj=scene.model.body_ipos[scene.object_body])
    assert plans, "the expert found no candidate for the test bowl"
    cfg = render_lib.RenderConfig(downscale=4, n_points=500)
    try:
        cams = render_lib.DepthCameras(scene, cfg)
    except RuntimeError:
        pytest.skip("no OpenGL context (set MUJOCO_GL=egl): colour frames cannot be rendered")
    with cams:
        cloud = render_lib.object_cloud(cams, np.random.default_rng(0)).points_world
    plans = plans[:3]
    energies = np.linspace(1.0, 2.0, len(plans))
    return policy_env.EpisodeInputs(
        cloud, np.stack([p.T_world_tcp_grasp for p in plans]), energies,
        np.stack([p.T_place_rel(T0) for p in plans]), energies.copy())


def _record():
    return policy_env.EpisodeRecord(trial=0, seed=_SEED, task="bowl", pose_mode="upright",
                                    object_name="test")


@pytest.fixture(scope="module")
def runs(inputs, tmp_path_factory):
    """(record without writer, record with writer, Episode read back, mcap path)."""
    cfg = policy_env.EpisodeConfig()
    scene, T0, _ = _fresh_scene()
    plain = policy_env.run_host_episode(scene, "bowl", inputs, _record(), cfg, T0)
    path = tmp_path_factory.mktemp("playback") / "bowl.mcap"
    scene, T0, _ = _fresh_scene()
    with episode_log.EpisodeWriter(path, task="bowl", seed=_SEED) as w:
        logged = policy_env.run_host_episode(scene, "bowl", inputs, _record(), cfg, T0, w)
        w.log_outcome(policy_env.outcome_dict(logged))
    return plain, logged, episode_log.read_episode(path), path


def test_logging_changes_no_physics(runs):
    plain, logged, _, _ = runs
    assert plain.grasp_index >= 0, plain.failure_stage
    np.testing.assert_array_equal(logged.poses["T_world_obj_final"],
                                  plain.poses["T_world_obj_final"])  # bitwise
    assert (logged.grasp_success, logged.place_success_physical, logged.failure_stage) == (
        plain.grasp_success, plain.place_success_physical, plain.failure_stage)
    assert logged.timings["log_playback"] > 0 and "log_playback" not in plain.timings


def test_the_settling_after_the_release_is_logged(runs):
    # The physical check's PHYSICAL_SETTLE_S of physics are sampled at the log rate (50 Hz), so
    # the object's fall or swing after the release plays back; one sample of slack per end.
    from envs import tasks

    _, logged, ep, _ = runs
    assert logged.place_success_physical is not None, logged.failure_stage
    t0, t1 = ep.events["place"], ep.events["settled"]
    assert t1 - t0 == pytest.approx(tasks.PHYSICAL_SETTLE_S, abs=0.05)
    inside = np.sum((ep.joint_t > t0) & (ep.joint_t <= t1))
    assert inside >= tasks.PHYSICAL_SETTLE_S * 50 - 2, inside


def test_colour_frames_decode_at_the_stated_size_and_rate(runs):
    _, logged, ep, _ = runs
    rgb = ep.rgb["viewer"]
    w, h = episode_playback.FRAME_WH
    assert rgb.images.shape[1:] == (h, w, 3) and rgb.images.dtype == np.uint8
    assert rgb.format == "jpeg" and np.all(np.diff(rgb.t) > 0)
    assert rgb.images.std() > 5  # a scene, not a blank image
    # Frames every 1/FRAME_HZ s of sim time over the executed trajectory (the last joint state
    # is the end state after the settling, which is not stepped by the Executor), plus one per
    # event.
    span = ep.joint_t[-2] - ep.joint_t[0]
    n_expected = span * episode_playback.FRAME_HZ
    assert n_expected - 1 <= rgb.images.shape[0] <= n_expected + 2 + len(ep.events)
    assert ep.events["grasp"] in rgb.t and ep.events["final"] == rgb.t[-1]
    assert ep.events["final"] == pytest.approx(logged.timings["sim"])
    np.testing.assert_allclose(rgb.K[0, 0], 0.5 * h / np.tan(np.deg2rad(22.5)), rtol=1e-12)
    assert rgb.T_world_cam is not None


def test_link_poses_match_mujoco_xpos_xquat(runs, inputs):
    """Reference: an independent log of data.xpos/xquat while re-executing the same selection."""
    _, logged, ep, _ = runs

    class XposLog(robot.TrajectoryLog):
        def __init__(self):
            super().__init__()
            self.ref = []

        def maybe_record(self, scene, idx):
            n = len(self.t)
            super().maybe_record(scene, idx)
            if len(self.t) > n:
                self.ref.append((scene.data.xpos.copy(), scene.data.xquat.copy()))

    scene, T0, _ = _fresh_scene()
    P = {k: np.asarray(v) for k, v in logged.poses.items()}
    sel = policy_env.Selection(logged.grasp_index, logged.place_index, P["T_world_tcp_grasp"],
                               P["T_world_tcp_place"], P["T_world_obj_place"] @ np.linalg.inv(T0),
                               P["T_world_obj_place"], False, {}, 0)
    log = XposLog()
    rec = _record()
    policy_env.execute_and_check(scene, "bowl", rec, sel, policy_env.EpisodeConfig(), T0,
                                 inputs.cloud_world, log,
                                 preclose_m=logged.selection["preclose_m"])
    np.testing.assert_array_equal(rec.poses["T_world_obj_final"],
                                  logged.poses["T_world_obj_final"])
    m = scene.model
    ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n) for n in ep.link_names]
    assert "panda_link7" in ep.link_names and "panda_left_finger" in ep.link_names
    assert len(ep.link_t) == len(log.t) + 1  # + the end state after settling
    np.testing.assert_array_equal(ep.link_t[:-1], np.round(np.asarray(log.t) * 1e9) / 1e9)
    np.testing.assert_array_equal(ep.link_t, ep.joint_t)
    for k, (xpos, xquat) in enumerate(log.ref):
        for b, body in enumerate(ids):
            T = ep.T_world_links[k, b]
            np.testing.assert_allclose(T[:3, 3], xpos[body], atol=_POSE_TOL)
            R = np.zeros(9)
            mujoco.mju_quat2Mat(R, xquat[body])
            np.testing.assert_allclose(T[:3, :3], R.reshape(3, 3), atol=_POSE_TOL)


def test_link_entities_are_attached_to_their_frames(runs):
    _, _, ep, _ = runs
    by_id = {e["id"]: e for e in ep.links}
    assert set(ep.link_names) | {"object"} == set(by_id)
    for name, ent in by_id.items():
        assert ent["frame_id"] == name and ent["frame_locked"] is True
    assert by_id["object"]["triangles"], "the object's visual mesh is missing"
    tri = by_id["object"]["triangles"][0]
    assert len(tri["indices"]) % 3 == 0 and max(tri["indices"]) < len(tri["points"])
    assert by_id["panda_link3"]["cylinders"] and by_id["panda_link3"]["spheres"]  # capsules


def test_outcome_carries_the_executed_indices_and_channels_are_complete(runs):
    _, logged, ep, path = runs
    assert ep.executed_index("grasp") == logged.grasp_index
    assert ep.executed_index("place") == logged.place_index
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    topics = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    counts = {summary.channels[i].topic: n
              for i, n in summary.statistics.channel_message_counts.items()}
    assert topics["/camera/viewer/rgb"] == "foxglove.CompressedImage"
    assert topics["/robot/tf"] == "foxglove.FrameTransforms"
    assert topics["/robot/links"] == "foxglove.SceneUpdate"
    assert topics["/episode/events"] == "ndfjax.Event"
    assert counts["/robot/tf"] == counts["/robot/joint_states"] == len(ep.joint_t)
    assert counts["/camera/viewer/rgb"] == len(ep.rgb["viewer"].t)
    assert counts["/robot/links"] == 1 and counts["/camera/viewer/calibration"] == 1
