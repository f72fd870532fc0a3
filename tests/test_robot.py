"""Tests of the robot modules through the envs.robot facade (robot_model, ik, trajectory, executor,
motions): mink IK of the Panda TCP, restarts, trajectories, physical grasps and pick-and-place.

IK targets are forward kinematics of random joint configurations, so they are reachable by
construction; the returned configurations are checked by an independent forward kinematics pass.
"""

import pathlib
import time

import mujoco
import numpy as np
import pytest

from envs import robot

_PANDA_XML = pathlib.Path(__file__).resolve().parents[1] / "mjcf" / "panda.xml"
_POS_TOL = 1e-3  # m, the IK convergence threshold
_ROT_TOL = 1e-2  # rad
_LIMIT_TOL = 1e-9  # rad: solutions are clipped into the limits, so only rounding is allowed


@pytest.fixture(scope="module")
def model():
    return mujoco.MjModel.from_xml_path(str(_PANDA_XML))


@pytest.fixture(scope="module")
def idx(model):
    return robot.robot_index(model)


def _reachable_targets(model, idx, n, seed):
    """(T_world_tcp, q_source) pairs from FK of random configurations, TCP above the base plate."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        q = rng.uniform(idx.arm_lower, idx.arm_upper)
        T = robot.tcp_pose(model, q)
        if T[2, 3] > 0.05 and np.linalg.norm(T[:2, 3]) > 0.25:
            out.append((T, q))
    return out


def _assert_within_limits(idx, q):
    assert np.all(q >= idx.arm_lower - _LIMIT_TOL) and np.all(q <= idx.arm_upper + _LIMIT_TOL), q


def test_ik_reaches_fk_targets_within_tolerance(model, idx):
    """Every FK-generated target is reached from home to < 1 mm and < 0.01 rad, within limits."""
    cfg = robot.IKConfig()
    for T, _ in _reachable_targets(model, idx, 15, seed=1):
        res = robot.solve_ik(model, T, idx.q_home, cfg)
        assert res.success, res.reason
        pos_err, rot_err = robot.pose_error(robot.tcp_pose(model, res.q), T)
        assert pos_err < _POS_TOL and rot_err < _ROT_TOL, (pos_err, rot_err)
        assert abs(pos_err - res.pos_err_m) < 1e-6  # the reported error is the true one
        _assert_within_limits(idx, res.q)


def test_ik_unreachable_target_fails_with_reason_in_bounded_time(model, idx):
    """A target 2 m from the base: success=False, a reason, limits kept, under a time bound."""
    T = robot.tcp_pose(model, idx.q_home)
    T[:3, 3] = (2.0, 0.0, 0.5)
    t0 = time.perf_counter()
    res = robot.solve_ik(model, T, idx.q_home, robot.IKConfig())
    elapsed = time.perf_counter() - t0
    assert not res.success
    assert "not converged" in res.reason
    assert res.pos_err_m > 0.5  # the arm reaches ~0.85 m
    assert res.attempts > 1  # restarts were tried
    _assert_within_limits(idx, res.q)
    # Bounded: attempts x max_iters steps; 10 s leaves room for a loaded shared machine.
    assert elapsed < 10.0, elapsed


def test_restarts_rescue_a_solve_that_stalls_from_home(model, idx):
    """Some reachable targets stall from home without restarts; with restarts they converge."""
    cfg = robot.IKConfig()
    rescued = 0
    for T, _ in _reachable_targets(model, idx, 40, seed=0):
        plain = robot.solve_ik(model, T, idx.q_home, cfg.without_restarts())
        assert plain.attempts == 1
        if plain.success:
            continue
        res = robot.solve_ik(model, T, idx.q_home, cfg)
        assert res.attempts > 1
        assert res.success, res.reason
        _assert_within_limits(idx, res.q)
        rescued += 1
    assert rescued >= 1, "no target stalled from home: the restart path was not exercised"


def test_ik_rejects_bad_input(model, idx):
    cfg = robot.IKConfig()
    with pytest.raises(ValueError, match="rotation"):
        robot.solve_ik(model, np.diag([2.0, 1.0, 1.0, 1.0]), idx.q_home, cfg)
    with pytest.raises(ValueError, match="q_init"):
        robot.solve_ik(model, np.eye(4), np.zeros(6), cfg)


def test_time_parametrisation_respects_velocity_limits(idx):
    """Finite-difference joint speeds stay below speed_scale * v_max; ends are the knots."""
    rng = np.random.default_rng(3)
    knots = rng.uniform(idx.arm_lower, idx.arm_upper, size=(5, 7)) * 0.5
    scale = 0.5
    traj = robot.time_parametrize(knots, robot.PANDA_VMAX, speed_scale=scale)
    ts = np.linspace(0.0, traj.duration, 4001)
    qs = np.array([robot.sample_trajectory(traj, t) for t in ts])
    speed = np.abs(np.diff(qs, axis=0)) / np.diff(ts)[:, None]
    assert np.all(speed <= scale * np.asarray(robot.PANDA_VMAX) * 1.01)  # 1%: finite differences
    np.testing.assert_allclose(qs[0], knots[0], atol=1e-12)
    np.testing.assert_allclose(qs[-1], knots[-1], atol=1e-12)


def test_cartesian_line_stays_on_the_line(model, idx):
    """Joint waypoints of a 10 cm approach put the TCP on the straight segment (< 1 mm)."""
    T_a = robot.tcp_pose(model, idx.q_home)
    T_b = T_a.copy()
    T_b[:3, 3] += T_a[:3, 2] * 0.10
    path = robot.plan_cartesian_line(model, idx.q_home, T_a, T_b, robot.IKConfig())
    assert path.success, path.reason
    a, b = T_a[:3, 3], T_b[:3, 3]
    for q in path.q_knots:
        p = robot.tcp_pose(model, q)[:3, 3]
        u = np.clip(np.dot(p - a, b - a) / np.dot(b - a, b - a), 0.0, 1.0)
        assert np.linalg.norm(p - (a + u * (b - a))) < _POS_TOL
    assert np.max(np.abs(np.diff(path.q_knots, axis=0))) < 0.25


# ------------------------------------------------------------------------------------------------
# Physics on the real scene
# ------------------------------------------------------------------------------------------------


_BOX_HALF = (0.02, 0.02, 0.06)  # a 4 x 4 x 12 cm box stand-in: fits the 8 cm finger opening


@pytest.fixture(scope="module")
def box_scene():
    from envs import scene as scene_mod

    return scene_mod.build_scene(
        scene_mod.SceneConfig(task="bottle"), scene_mod.box_asset(_BOX_HALF)
    )


def _top_grasp(T_world_obj, height_m):
    """TCP pose straight down over the object's origin at height_m above it, fingers along y."""
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # tcp z (approach) = world -z
    T[:3, 3] = T_world_obj[:3, 3] + np.array([0.0, 0.0, height_m])
    return T


def _side_grasp(T_world_obj, height_m):
    """TCP pose approaching along world +x (from the robot) at height_m, fingers along world y."""
    T = np.eye(4)
    # Columns: tcp x, y, z in the world. z = +x (approach), y = world y (closing), x = y cross z.
    T[:3, :3] = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    T[:3, 3] = T_world_obj[:3, 3] + np.array([0.0, 0.0, height_m])
    return T


@pytest.mark.parametrize("kind", ["top", "side"])
def test_scripted_grasp_lifts_the_object(box_scene, kind):
    """A scripted top/side grasp of the box lifts it > 5 cm, and it stays between the pads."""
    from envs import scene as scene_mod

    scene_mod.reset_to_home(box_scene)
    T_obj0 = scene_mod.get_object_pose(box_scene)
    T_grasp = _top_grasp(T_obj0, 0.10) if kind == "top" else _side_grasp(T_obj0, 0.06)
    cfg = robot.MotionConfig(ik=robot.ik_config_for_scene(box_scene))
    ex = robot.Executor(box_scene, cfg)
    r = robot.grasp(ex, T_grasp)
    assert r.success, r.reason
    assert not scene_mod.is_held(box_scene)  # the hold was released after closing
    r = robot.lift(ex)
    assert r.success, r.reason
    T_obj1 = scene_mod.get_object_pose(box_scene)
    assert T_obj1[2, 3] - T_obj0[2, 3] > 0.05
    assert ex.object_in_hand()
    # Between the pads: the box centre lies between the two pad centres along the closing line.
    m, d = box_scene.model, box_scene.data
    p_l = d.geom_xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "left_pad")]
    p_r = d.geom_xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "right_pad")]
    c = T_obj1[:3, :3] @ np.array([0.0, 0.0, _BOX_HALF[2]]) + T_obj1[:3, 3]
    u = np.dot(c - p_r, p_l - p_r) / np.dot(p_l - p_r, p_l - p_r)
    assert 0.0 < u < 1.0, u
    log = ex.log.arrays()
    assert log["t"].shape[0] == log["q_arm"].shape[0] == log["T_world_obj"].shape[0] > 10
    assert np.all(np.diff(log["t"]) > 0)


def test_top_grasp_lifts_a_shapes_bottle():
    """A top grasp just below the rim of a procedural bottle (ndfjax.shapes) lifts it > 5 cm."""
    from envs import scene as scene_mod
    from ndfjax import shapes

    params = shapes.sample_params("bottle", 0)
    top_z = float(shapes.mesh(params).bounds[1, 2])
    scene = scene_mod.build_scene(
        scene_mod.SceneConfig(task="bottle"), scene_mod.object_asset_from_shape(params)
    )
    T_obj0 = scene_mod.get_object_pose(scene)
    ex = robot.Executor(scene, robot.MotionConfig(ik=robot.ik_config_for_scene(scene)))
    r = robot.grasp(ex, _top_grasp(T_obj0, top_z - 0.015))
    assert r.success, r.reason
    r = robot.lift(ex)
    assert r.success, r.reason
    assert scene_mod.get_object_pose(scene)[2, 3] - T_obj0[2, 3] > 0.05
    assert ex.object_in_hand()


def test_closing_on_nothing_reports_grasp_empty(box_scene):
    """A grasp 25 cm beside the object closes the fingers fully: the named failure grasp_empty."""
    from envs import scene as scene_mod

    scene_mod.reset_to_home(box_scene)
    T_obj = scene_mod.get_object_pose(box_scene)
    T_obj[1, 3] += 0.25
    cfg = robot.MotionConfig(ik=robot.ik_config_for_scene(box_scene))
    res = robot.execute_pick_place(box_scene, _top_grasp(T_obj, 0.10), _top_grasp(T_obj, 0.2), cfg)
    assert not res.success and res.reason == "grasp_empty" and res.phase == "grasp"


def test_unreachable_grasp_reports_ik_pregrasp(box_scene):
    """A grasp 2 m away fails at the first phase with ik_pregrasp and no physics steps."""
    from envs import scene as scene_mod

    scene_mod.reset_to_home(box_scene)
    T = _top_grasp(np.eye(4), 0.10)
    T[0, 3] = 2.0
    cfg = robot.MotionConfig(ik=robot.ik_config_for_scene(box_scene))
    res = robot.execute_pick_place(box_scene, T, T, cfg)
    assert not res.success and res.reason == "ik_pregrasp"
    assert res.timing["physics_steps"] == 0


def test_pick_and_place_onto_the_shelf(box_scene, tmp_path):
    """Full routine: the box ends on the shelf plate (bottom within 1 cm of the plate top), and the
    trajectory log is accepted by the episode writer."""
    from envs import scene as scene_mod

    scene_mod.reset_to_home(box_scene)
    T_obj = scene_mod.get_object_pose(box_scene)
    T_grasp = _top_grasp(T_obj, 0.10)
    T_obj_place = np.eye(4)
    T_obj_place[:3, 3] = scene_mod.SHELF_POS_WORLD
    T_place = T_obj_place @ np.linalg.inv(T_obj) @ T_grasp
    cfg = robot.MotionConfig(ik=robot.ik_config_for_scene(box_scene))
    res = robot.execute_pick_place(box_scene, T_grasp, T_place, cfg)
    assert res.success, res.reason
    T_end = scene_mod.get_object_pose(box_scene)
    assert abs(T_end[2, 3] - scene_mod.SHELF_POS_WORLD[2]) < 0.01
    assert np.linalg.norm(T_end[:2, 3] - np.asarray(scene_mod.SHELF_POS_WORLD[:2])) < 0.03
    assert res.timing["sim_s"] < 15.0  # bounded phases
    from envs import episode_log

    with episode_log.EpisodeWriter(tmp_path / "ep.mcap", task="bottle_on_shelf", seed=0) as w:
        w.log_trajectory(
            robot.trajectory_samples(res.log),
            joint_names=robot.ARM_JOINTS,
            finger_names=robot.FINGER_JOINTS,
        )


def test_collision_limit_keeps_the_hand_above_the_table(box_scene):
    """A TCP target at the table surface needs the pads inside the table: with the collision
    limit IK fails and its best q keeps every hand geom >= the minimum distance from the table;
    without it, the same target is reached (so the limit, not reach, is what stops it)."""
    from envs import scene as scene_mod

    scene_mod.reset_to_home(box_scene)
    m = box_scene.model
    idx = robot.robot_index(m)
    T = _top_grasp(np.eye(4), 0.0)
    T[:3, 3] = (0.1, 0.2, 0.0)
    cfg = robot.ik_config_for_scene(box_scene)
    res = robot.solve_ik(m, T, idx.q_home, cfg)
    assert not res.success
    d = mujoco.MjData(m)
    d.qpos[:] = m.qpos0
    d.qpos[idx.arm_qpos] = res.q
    d.qpos[idx.finger_qpos] = cfg.finger_opening_m
    mujoco.mj_kinematics(m, d)
    fromto = np.zeros(6)
    for a in cfg.robot_collision_geoms:
        for b in box_scene.table_geoms:
            dist = mujoco.mj_geomDistance(m, d, int(a), int(b), 0.1, fromto)
            assert dist > 0.0, (a, b, dist)
    assert robot.solve_ik(m, T, idx.q_home, robot.IKConfig()).success


def _held_box_at_shelf(box_scene, release_when_blocked=True):
    """The box grasped from the top and lifted, and the TCP pose that sets it on the shelf."""
    from envs import scene as scene_mod

    scene_mod.reset_to_home(box_scene)
    T_obj = scene_mod.get_object_pose(box_scene)
    T_grasp = _top_grasp(T_obj, 0.10)
    T_obj_place = np.eye(4)
    T_obj_place[:3, 3] = scene_mod.SHELF_POS_WORLD
    cfg = robot.MotionConfig(ik=robot.ik_config_for_scene(box_scene),
                             release_when_blocked=release_when_blocked)
    ex = robot.Executor(box_scene, cfg)
    assert robot.grasp(ex, T_grasp).success
    assert robot.lift(ex).success
    return ex, T_obj_place @ np.linalg.inv(T_obj) @ T_grasp


class _ScriptedExecutor:
    """The executor interface `robot.place` uses, with scripted outcomes: `blocked_lines[k]` says
    whether the k-th straight line stops short (tracking error); plans always succeed unless
    their pre-place pose is in `infeasible`. Records every line's goal and every free move."""

    def __init__(self, blocked_lines, infeasible=()):
        self.cfg = robot.MotionConfig(release_when_blocked=True)
        self.blocked = list(blocked_lines)
        self.infeasible = [np.asarray(p) for p in infeasible]
        self.calls = []
        self.scene = type("S", (), {"data": type("D", (), {"ctrl": np.zeros(9)})()})()
        self.idx = type("I", (), {"arm_ctrl": np.arange(7)})()

    def plan_entry(self, T_start, goals, finger_m):
        if any(np.allclose(T_start[:3, 3], p) for p in self.infeasible):
            return None, [], 0
        self.calls.append(("plan", T_start[:3, 3].round(3).tolist()))
        path = type("P", (), {"q_knots": np.zeros((2, 7)), "success": True})()
        return np.zeros(7), [path, path], 2

    def line(self, T_goal):
        self.calls.append(("line_to", T_goal[:3, 3].round(3).tolist()))
        # three knots, so that move_joints tells these lines (back-off, retreat) from the
        # planned place lines (two knots)
        return type("P", (), {"q_knots": np.zeros((3, 7)), "success": True})()

    def move_joints(self, q_knots, speed_scale):
        if speed_scale == self.cfg.line_speed_scale and len(np.atleast_2d(q_knots)) == 1 \
                and self.blocked:
            return 1.0 if self.blocked.pop(0) else 0.0  # a planned place line
        return 0.0

    def q_arm(self):
        return np.zeros(7)

    def finger_opening(self):
        return 0.01

    def gripper(self, opening_m):
        self.calls.append(("open", round(opening_m, 3)))

    def T_world_tcp(self):
        return np.eye(4)


def test_place_retries_back_out_along_the_blocked_line_and_stop_at_the_first_that_places():
    """Control flow of the retries on a scripted executor (exact: no physics): a blocked line
    backs out to the pre-place pose it came from, the next retry is planned and run from its own
    pre-place pose, infeasible retries move nothing, and the first line that gets through ends
    the retries; with every line blocked the object is released where the last one stopped."""
    T_place = np.eye(4)
    a, b, c = np.array([0.1, 0, 0]), np.array([0, 0.1, 0]), np.array([0, 0, 0.1])
    retries = (("a", a), ("b", b), ("c", c))
    ex = _ScriptedExecutor([True, True, False], infeasible=[a])
    r = robot.place(ex, T_place, np.array([0.0, 0.0, 0.2]), retries)
    assert (r.success, r.attempts) == (True, (("a", "ik"), ("b", "place_blocked"),
                                              ("c", "placed")))
    lines = [x[1] for x in ex.calls if x[0] == "line_to"]
    # back out to the nominal pre-place (0, 0, 0.2), then from b's, then the retreat
    assert lines[:2] == [[0.0, 0.0, 0.2], [0.0, 0.1, 0.0]], ex.calls
    ex = _ScriptedExecutor([True] * 4)
    r = robot.place(ex, T_place, np.array([0.0, 0.0, 0.2]), retries)
    assert (r.reason, [x[1] for x in r.attempts]) == ("place_blocked_released",
                                                      ["place_blocked"] * 3)
    ex = _ScriptedExecutor([True])
    r = robot.place(ex, T_place, np.array([0.0, 0.0, 0.2]))
    assert (r.reason, r.attempts) == ("place_blocked_released", ())


def test_an_unblocked_place_tries_no_retry(box_scene):
    """A place line that reaches its pose (the box on the shelf, from 10 cm above) tries none of
    the retries it is given and reports no attempts."""
    ex, T_place = _held_box_at_shelf(box_scene)
    retries = (("from_side", np.array([0.0, 0.1, 0.1])),)
    r = robot.place(ex, T_place, np.array([0.0, 0.0, 0.10]), retries)
    assert (r.success, r.attempts) == (True, ())
