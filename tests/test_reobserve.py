"""The in-hand re-observation (envs/reobserve.py) and its registration (ndfjax/registration.py):
Kabsch against exact pairs, ICP and the multi-start on a known rigid motion of a procedural mug's
surface, the corrected place (unchanged when the object did not move; recovering a known
in-hand turn), the stage's fallbacks, and the flag's recording in configs, labels and the CLI.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from envs import eval_results, evaluation, reobserve
from envs import scene as scene_lib
from ndfjax import registration, se3, shapes, shapes_host

# Exact correspondences in float64: Kabsch / the pose algebra are exact up to ~1e-15 per entry;
# 1e-9 leaves room for the SVD and a few products.
_EXACT_TOL = 1e-9
# Two different random samples of one surface (1000-2000 points, ~2-3 mm apart) registered by
# ICP: the dev-seed re-observations (docs/POLICY.md) measured 0.1-3.3 mm and 0.3-2.2 deg of
# error on mugs; 3 mm and 3 deg separate "recovered" from the 20-degree turn to recover.
_REG_TOL_MM, _REG_TOL_DEG = 3.0, 3.0
# The synthetic clouds: random samples of the whole surface (inner walls included, no view), 3000
# points (1000 leave ~5 mm between points, where the score's 5 mm truncation sees nothing).
# Such a cloud leaves part of a turn about the body's axis unresolved: 4.8 deg of the 20 deg turn
# measured; the uncorrected place is off by the whole turn.
_N_SYN = 3000
_TURN_TOL_DEG = 6.0


def _rigid(angle_rad, axis, t):
    axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    return se3.make_T(se3.exp_so3(angle_rad * axis, xp=np), np.asarray(t, np.float64), xp=np)


def _err(T_a, T_b):
    return (float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]) * 1e3),
            float(np.degrees(se3.geodesic_distance(T_a[:3, :3], T_b[:3, :3], xp=np))))


def _apply(T, p):
    return p @ T[:3, :3].T + T[:3, 3]


@pytest.fixture(scope="module")
def mug_surface():
    """(mesh of a training-split mug with a handle, its object-frame surface samples)."""
    params = shapes.sample_params("mug", shapes.split_seeds("train", 1)[0])
    assert shapes_host.has_handle(params)
    mesh = shapes_host.mesh(params)
    return mesh, params


def _sample(mesh, n, seed):
    import trimesh

    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.asarray(pts, np.float64)


def test_kabsch_recovers_exact_pairs_and_never_reflects():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(50, 3))
    for T in (_rigid(2.0, (1, 2, 3), (0.1, -0.2, 0.3)), _rigid(np.pi - 1e-6, (0, 0, 1), (1, 0, 0)),
              np.eye(4)):
        np.testing.assert_allclose(registration.kabsch(src, _apply(T, src)), T, atol=_EXACT_TOL)
    mirrored = src * np.array([1.0, 1.0, -1.0])  # the best orthogonal map is a reflection
    R = registration.kabsch(src, mirrored)[:3, :3]
    assert np.linalg.det(R) == pytest.approx(1.0, abs=_EXACT_TOL)


def test_icp_recovers_a_known_motion_of_the_same_points(mug_surface):
    mesh, _ = mug_surface
    pts = _sample(mesh, 1500, 0)
    T = _rigid(np.radians(8.0), (0.3, -0.2, 1.0), (0.01, -0.005, 0.008))
    res = registration.icp(pts, _apply(T, pts), cfg=registration.ICPConfig(trim_fraction=1.0))
    mm, deg = _err(res.T_target_source, T)
    assert mm < 0.05 and deg < 0.05, (mm, deg)  # the same points: converges to the exact motion
    assert res.rmse_m < 1e-3 and res.iterations < registration.ICPConfig().iterations


def test_bad_clouds_are_refused_with_the_argument_named():
    with pytest.raises(ValueError, match="source_points"):
        registration.icp(np.zeros((2, 3)), np.zeros((5, 3)))
    with pytest.raises(ValueError, match="target_points"):
        registration.icp(np.zeros((5, 3)), np.full((5, 3), np.nan))
    with pytest.raises(ValueError, match="T_inits"):
        registration.icp_multistart(np.zeros((5, 3)), np.zeros((5, 3)), np.eye(4))
    with pytest.raises(ValueError, match="trim_fraction"):
        registration.ICPConfig(trim_fraction=0.0)


def test_the_place_is_unchanged_when_the_object_did_not_move():
    T_grasp = _rigid(2.5, (1, 0, 0.2), (0.1, 0.05, 0.12))
    T_now = T_grasp.copy()
    T_now[2, 3] += 0.15  # the lift
    T_place = _rigid(1.0, (0.2, 1, 0), (-0.3, 0.4, 0.3))
    M = reobserve.hand_motion(T_grasp, T_now)  # held rigidly
    np.testing.assert_allclose(reobserve.corrected_place(T_place, T_grasp, M, T_now), T_place,
                               atol=_EXACT_TOL)
    mm, deg = reobserve.in_hand_motion_tcp(T_grasp, M, T_now)
    assert mm < 1e-9 and deg < 1e-6


def _scenario(mesh, turn_deg):
    """A mug held at its rim opposite the handle (the handle points along object +x, the body
    is centred on the z axis), lifted 15 cm, turned in the hand by `turn_deg` about the vertical
    through the TCP and shifted 3 mm: (before cloud, after cloud, T_world_obj, T_grasp, T_now,
    true world motion M)."""
    T_obj = _rigid(0.4, (0, 0, 1), (0.05, -0.02, 0.0))
    rim = _apply(T_obj, np.array([[float(mesh.bounds[0, 0]) + 0.003, 0.0,
                                   float(mesh.bounds[1, 2]) - 0.01]]))[0]
    T_grasp = se3.make_T(se3.rot_x(np.pi, xp=np), rim, xp=np)  # pointing down at the rim
    T_now = T_grasp.copy()
    T_now[2, 3] += 0.15
    D_tcp = _rigid(np.radians(turn_deg), (0, 0, 1), (0.003, 0.0, 0.0))  # in the TCP frame
    M = T_now @ D_tcp @ np.linalg.inv(T_grasp)
    before = _apply(T_obj, _sample(mesh, _N_SYN, 1))
    before = before[before[:, 2] > 0.004]  # the table hides the bottom
    after = _apply(M @ T_obj, _sample(mesh, _N_SYN, 2))
    after = after[np.linalg.norm(after - T_now[:3, 3], axis=1) > 0.025]  # the fingers hide this
    return before, after, T_obj, T_grasp, T_now, M


@pytest.mark.parametrize("turn_deg", [0.0, 20.0])
def test_the_correction_recovers_a_known_in_hand_motion(mug_surface, turn_deg):
    mesh, _ = mug_surface
    before, after, T_obj, T_grasp, T_now, M_true = _scenario(mesh, turn_deg)
    cfg = reobserve.ReobserveConfig()
    M, res, score = reobserve.estimate_object_motion(before, after, T_grasp, T_now, cfg)
    mm, deg = _err(M @ T_obj, M_true @ T_obj)  # the object's estimated pose now
    assert mm < _REG_TOL_MM and deg < (_TURN_TOL_DEG if turn_deg else _REG_TOL_DEG), (mm, deg)
    # The corrected place brings the object, as it truly sits in the hand, to the planned pose.
    T_rel = _rigid(1.2, (0.1, 0.3, 1.0), (-0.2, 0.5, 0.25))
    T_place = T_rel @ T_grasp
    T_place_new = reobserve.corrected_place(T_place, T_grasp, M, T_now)
    T_tcp_obj_true = np.linalg.inv(T_now) @ M_true @ T_obj
    mm_p, deg_p = _err(T_place_new @ T_tcp_obj_true, T_rel @ T_obj)
    assert mm_p < _REG_TOL_MM and deg_p == pytest.approx(deg, abs=1e-6), (mm_p, deg_p)
    seen_mm, seen_deg = reobserve.in_hand_motion_tcp(T_grasp, M, T_now)
    assert seen_deg == pytest.approx(turn_deg, abs=_TURN_TOL_DEG)
    if turn_deg:  # the uncorrected place would miss by the turn; the single-start ICP too
        mm0, deg0 = _err(T_place @ T_tcp_obj_true, T_rel @ T_obj)
        assert deg0 > 15.0
        single = dataclasses.replace(cfg, start_angles_deg=())
        M1, _, _ = reobserve.estimate_object_motion(before, after, T_grasp, T_now, single)
        assert _err(M1 @ T_obj, M_true @ T_obj)[1] > _REG_TOL_DEG


class _Obs:
    def __init__(self, points):
        self.points_world = points


def _held_scene():
    scene = scene_lib.build_scene(scene_lib.SceneConfig(task="mug"))
    import mujoco

    mujoco.mj_forward(scene.model, scene.data)
    return scene


def test_the_stage_keeps_the_planned_place_when_it_cannot_do_better(mug_surface):
    from envs import robot

    mesh, _ = mug_surface
    scene = _held_scene()
    T_now = robot.site_pose(scene.data, robot.robot_index(scene.model).tcp_site)
    T_grasp = T_now.copy()
    T_grasp[2, 3] -= 0.15
    T_place = _rigid(0.5, (0, 0, 1), (0.0, 0.3, 0.3)) @ T_grasp
    cloud = _apply(se3.make_T(np.eye(3), T_grasp[:3, 3] - [0, 0, 0.05], xp=np),
                   _sample(mesh, 800, 3))
    moved = _apply(reobserve.hand_motion(T_grasp, T_now), cloud)
    cfg = reobserve.ReobserveConfig()

    T_rel_other = _rigid(-0.5, (0, 0, 1), (0.0, 0.3, 0.3))

    def run(observed, feasible=True, alternatives=()):
        check = feasible if callable(feasible) else (lambda T: feasible)
        return reobserve.reobserve_place(scene, T_grasp, T_place, cloud,
                                         lambda sc: observed, cfg, check, alternatives)

    blind = run((None, "no camera sees it"))
    assert not blind.used and blind.reason.startswith("not_visible") and blind.cloud_world is None
    np.testing.assert_array_equal(blind.T_world_tcp_place, T_place)
    ok = run((_Obs(moved), ""))
    assert ok.used and ok.reason == "" and ok.correction_mm < 1.0 and ok.wall_s > 0
    np.testing.assert_allclose(ok.T_world_tcp_place, T_place, atol=1e-3)
    assert ok.place_rank == 0
    no_plan = run((_Obs(moved), ""), feasible=False, alternatives=[T_rel_other])
    assert not no_plan.used and no_plan.reason == "infeasible" and no_plan.place_rank == -1
    np.testing.assert_array_equal(no_plan.T_world_tcp_place, T_place)
    # The chosen start's corrected place does not plan, the first alternative's does.
    second = run((_Obs(moved), ""), feasible=lambda T: not np.allclose(T, ok.T_world_tcp_place),
                 alternatives=[T_rel_other, T_rel_other])
    assert second.used and second.place_rank == 1
    np.testing.assert_allclose(second.T_world_tcp_place, T_rel_other @ T_grasp, atol=1e-3)
    far = run((_Obs(moved + [0.0, 0.0, 0.2]), ""))  # 20 cm: not a motion in the hand
    assert not far.used and far.reason == "implausible"
    assert set(ok.summary()) == {"used", "reason", "place_rank", "correction_mm",
                                 "correction_deg", "score", "rmse_m", "n_points"}


def test_the_flag_is_recorded_labelled_and_parsed(tmp_path):
    from experiments import evaluate

    # place_retry and grasp_tilt off: their own label words ("retry", a mug's default, and
    # "tilt") would sit between these
    off = evaluation.EvalConfig(task="mug", pose="upright", seed=0, preset="cpu",
                                place_retry=False, grasp_tilt=False)
    on = dataclasses.replace(off, reobserve=True, tag="reobs")
    assert not off.reobserve  # off by default: earlier result files stay comparable
    assert "reobserve" not in eval_results.row_label(dataclasses.asdict(off))
    assert eval_results.row_label(dataclasses.asdict(on)).split()[-2:] == ["reobserve", "reobs"]
    old = {k: v for k, v in dataclasses.asdict(off).items() if k != "reobserve"}
    assert eval_results.row_label(old) == eval_results.row_label(dataclasses.asdict(off))
    cfgs = evaluate.parse_args(["--task", "mug", "--seeds", "0", "--reobserve", "on",
                                "--out-dir", str(tmp_path)])
    assert [c.reobserve for c in cfgs] == [True]
    assert not evaluate.parse_args(["--seeds", "0", "--out-dir", str(tmp_path)])[0].reobserve
    with pytest.raises(SystemExit):
        evaluate.parse_args(["--reobserve", "yes", "--out-dir", str(tmp_path)])


def test_an_episode_with_the_stage_records_and_logs_it(tmp_path):
    """One short bowl episode (expert candidates, no network; tests/test_episode_playback.py's
    scene and inputs) with the stage on, logged: the record carries the stage's summary, its
    poses and the measured in-hand errors, and the MCAP log the in-hand cloud. The registered
    object position must be within 1 cm of the truth (a frame mix-up is off by centimetres)."""
    from mcap.reader import make_reader

    from envs import episode_log, policy_env
    from envs import render as render_lib
    from tests import test_episode_playback as tep

    inputs = tep.expert_inputs()
    render_cfg = render_lib.RenderConfig(downscale=4, n_points=500)
    cfg = policy_env.EpisodeConfig(reobserve=reobserve.ReobserveConfig())
    path = tmp_path / "bowl.mcap"
    scene, T0, _ = tep._fresh_scene()
    with episode_log.EpisodeWriter(path, task="bowl", seed=tep._SEED) as w:
        rec = policy_env.run_host_episode(scene, "bowl", inputs, tep._record(), cfg, T0, w,
                                          render_cfg)
        w.log_outcome(policy_env.outcome_dict(rec))
    assert rec.grasp_success, rec.failure_stage
    s = rec.selection["reobserve"]
    assert s["n_points"] == 500 and np.isfinite(s["score"]), s
    assert s["used"] == (s["reason"] == ""), s
    assert s["measured"]["after_mm"] < 10.0, s
    for k in ("T_world_tcp_reobserve", "T_world_tcp_place_reobserved", "T_motion_reobserved",
              "T_world_obj_reobserve_true"):
        assert np.asarray(rec.poses[k]).shape == (4, 4)
    alts = np.asarray(rec.poses["T_rel_place_alternatives"]).reshape(-1, 4, 4)
    assert len(alts) <= cfg.reobserve.max_alternatives
    with open(path, "rb") as f:
        topics = {c.topic for c in make_reader(f).get_summary().channels.values()}
    assert {"/cloud/object_in_hand", "/pose/place_reobserved"} <= topics


def test_a_symmetric_object_keeps_the_hands_turn():
    """A cylinder (a bottle's body) fits equally well after any turn about its axis: the turn
    cost keeps the hand motion's own result (a spurious spin would turn the gripper about the
    placed object). Tolerance: _REG_TOL_DEG, as for the mug."""
    rng = np.random.default_rng(0)

    def cylinder(n):
        a, z = rng.uniform(0, 2 * np.pi, n), rng.uniform(0.0, 0.2, n)
        return np.stack([0.035 * np.cos(a), 0.035 * np.sin(a), z], 1)

    T_grasp = se3.make_T(se3.rot_y(np.pi / 2, xp=np), np.array([0.0, -0.035, 0.15]), xp=np)
    T_now = T_grasp.copy()
    T_now[2, 3] += 0.15
    M_true = T_now @ _rigid(0.0, (0, 0, 1), (0.0, 0.0, 0.004)) @ np.linalg.inv(T_grasp)
    before, after = cylinder(1500), _apply(M_true, cylinder(1500))
    cfg = reobserve.ReobserveConfig()
    assert cfg.turn_cost > 0
    M, _, _ = reobserve.estimate_object_motion(before, after, T_grasp, T_now, cfg)
    assert _err(M, M_true)[1] < _REG_TOL_DEG
