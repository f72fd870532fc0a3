"""Tests of envs/ik.py: the IK as lists of mink tasks and limits held by an IKSolver.

The default lists must reproduce the model-keyed `solve_ik` bit for bit (the behaviour every
recorded trial was made with; scripts/ik_check.py compares it with the pre-split code), a solver
must not remember earlier solves, and a changed list must change what the IK returns: without the
collision limit the hand may enter the table, an extra posture task picks another solution of a
redundant target. Returned configurations are checked by an independent forward kinematics pass.
"""

import pathlib

import mink
import mujoco
import numpy as np
import pytest

from envs import ik
from envs import robot_model as rm

_PANDA_XML = pathlib.Path(__file__).resolve().parents[1] / "mjcf" / "panda.xml"
_POS_TOL = 1e-3  # m, the IK convergence threshold
_ROT_TOL = 1e-2  # rad


@pytest.fixture(scope="module")
def model():
    return mujoco.MjModel.from_xml_path(str(_PANDA_XML))


@pytest.fixture(scope="module")
def box_scene():
    from envs import scene as scene_lib

    return scene_lib.build_scene(
        scene_lib.SceneConfig(task="bottle"), scene_lib.box_asset((0.02, 0.02, 0.06))
    )


def _fk_targets(model, n, seed):
    idx = rm.robot_index(model)
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        T = rm.tcp_pose(model, rng.uniform(idx.arm_lower, idx.arm_upper))
        if T[2, 3] > 0.05 and np.linalg.norm(T[:2, 3]) > 0.25:
            out.append(T)
    return out


def _same(a, b):
    """Bitwise equality of two IKResults (same code path on the same machine: no tolerance)."""
    assert np.array_equal(a.q, b.q) and (a.success, a.iters, a.attempts, a.reason) == (
        b.success, b.iters, b.attempts, b.reason)


def test_default_lists_reproduce_solve_ik_and_a_solver_keeps_no_state(model):
    """Explicit default lists == implicit defaults == solve_ik, bitwise, in any solve order;
    the targets include ones that need restarts (attempts > 1)."""
    cfg = ik.IKConfig()
    q_home = rm.robot_index(model).q_home
    targets = _fk_targets(model, 12, seed=0)
    ref = [ik.solve_ik(model, T, q_home, cfg) for T in targets]
    assert any(r.attempts > 1 for r in ref), "no target needed a restart: pick other seeds"
    explicit = ik.IKSolver(model, cfg, tasks=ik.default_tasks(model, cfg),
                           limits=ik.default_limits(model, cfg))
    for i in reversed(range(len(targets))):
        _same(explicit.solve(targets[i], q_home), ref[i])
    fresh = ik.IKSolver(model, cfg)
    _same(fresh.solve(targets[3], q_home, restarts=False),
          ik.solve_ik(model, targets[3], q_home, cfg.without_restarts()))


def test_dropping_the_collision_limit_lets_the_hand_into_the_table(box_scene):
    """A TCP target at the table surface: with the scene's default limits no solution is
    accepted; with the same config but the CollisionAvoidanceLimit left out of the list the IK
    converges, and the accepted pose puts a hand geom inside the table."""
    m = box_scene.model
    idx = rm.robot_index(m)
    cfg = ik.ik_config_for_scene(box_scene)
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # pointing down
    T[:3, 3] = (0.1, 0.2, 0.0)
    limits = ik.default_limits(m, cfg)
    assert any(isinstance(lim, mink.CollisionAvoidanceLimit) for lim in limits)
    assert not ik.IKSolver(m, cfg, limits=limits).solve(T, idx.q_home).success
    free = [lim for lim in limits if not isinstance(lim, mink.CollisionAvoidanceLimit)]
    res = ik.IKSolver(m, cfg, limits=free).solve(T, idx.q_home)
    assert res.success, res.reason
    d = mujoco.MjData(m)
    d.qpos[idx.arm_qpos] = res.q
    d.qpos[idx.finger_qpos] = cfg.finger_opening_m
    mujoco.mj_kinematics(m, d)
    fromto = np.zeros(6)
    depth = min(mujoco.mj_geomDistance(m, d, int(a), int(b), 0.1, fromto)
                for a in cfg.robot_collision_geoms for b in box_scene.table_geoms)
    assert depth < 0.0, depth


@pytest.mark.parametrize("q3_target", [0.9, -0.9])
def test_an_extra_posture_task_picks_another_solution(model, q3_target):
    """The Panda is redundant: a weak posture task pulling joint 3 toward q3_target moves the
    solution's joint 3 that way (the default one keeps it at home, 0), and the TCP still reaches
    the target within tolerance (the task is faded out near the goal, as the default posture)."""
    idx = rm.robot_index(model)
    cfg = ik.IKConfig()
    T = rm.tcp_pose(model, idx.q_home)
    T[:3, 3] += (0.08, 0.0, -0.10)
    q_default = ik.IKSolver(model, cfg).solve(T, idx.q_home)
    assert q_default.success and abs(q_default.q[2]) < 0.05, q_default.q
    target = model.qpos0.copy()
    target[idx.arm_qpos] = idx.q_home
    target[idx.arm_qpos[2]] = q3_target
    cost = np.zeros(model.nv)
    cost[idx.arm_dof[2]] = 0.05  # weak: a nullspace preference, not a competing goal
    posture = mink.PostureTask(model, cost=cost)
    posture.set_target(target)
    res = ik.IKSolver(model, cfg, tasks=[*ik.default_tasks(model, cfg), posture]).solve(
        T, idx.q_home)
    assert res.success, res.reason
    pos_err, rot_err = rm.pose_error(rm.tcp_pose(model, res.q), T)
    assert pos_err < _POS_TOL and rot_err < _ROT_TOL, (pos_err, rot_err)
    assert np.sign(res.q[2]) == np.sign(q3_target) and abs(res.q[2]) > 0.2, res.q


def test_bad_lists_are_refused(model):
    cfg = ik.IKConfig()
    with pytest.raises(ValueError, match="FrameTask on the 'tcp' site"):
        ik.IKSolver(model, cfg, tasks=ik.default_tasks(model, cfg)[1:])
    other = mink.PostureTask(model, cost=0.1)
    with pytest.raises(ValueError, match="fade_out"):
        ik.IKSolver(model, cfg, fade_out=[other])


def test_scene_env_geoms_come_from_the_caller(box_scene):
    """ik_config_for_scene keeps the hand from the geoms it is given; none given: the scene's
    table, rack and shelf (the behaviour before the parameter existed)."""
    only_table = ik.ik_config_for_scene(box_scene, env_geoms=box_scene.table_geoms)
    assert only_table.env_collision_geoms == tuple(sorted(box_scene.table_geoms))
    default = ik.ik_config_for_scene(box_scene)
    from envs import tasks

    every = box_scene.table_geoms | tasks.RACK.geoms(box_scene) | tasks.SHELF.geoms(box_scene)
    assert default.env_collision_geoms == tuple(sorted(every))
    assert set(default.robot_collision_geoms) == set(rm.hand_geom_ids(box_scene.model))
