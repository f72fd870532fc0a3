"""Tests of mjcf/panda.xml: the numbers of the published specification, kinematics against an
independent Craig-DH implementation, and actuator behaviour under gravity."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pathlib

import mujoco
import numpy as np
import pytest

PANDA_XML = pathlib.Path(__file__).resolve().parent.parent / "mjcf" / "panda.xml"

# Franka documentation (Craig / modified DH), flange and TCP offsets.
DH_A = (0.0, 0.0, 0.0, 0.0825, -0.0825, 0.0, 0.088)
DH_D = (0.333, 0.0, 0.316, 0.0, 0.384, 0.0, 0.0)
DH_ALPHA = (0.0, -np.pi / 2, np.pi / 2, np.pi / 2, -np.pi / 2, np.pi / 2, np.pi / 2)
FLANGE_D, TCP_FROM_FLANGE = 0.107, 0.1034
HOME_Q = (0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785)
JOINT_LIMITS = [(-2.8973, 2.8973), (-1.7628, 1.7628), (-2.8973, 2.8973), (-3.0718, -0.0698),
                (-2.8973, 2.8973), (-0.0175, 3.7525), (-2.8973, 2.8973)]
TORQUE_LIMITS = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)
LINK_MASSES = (4.970684, 0.646926, 3.228604, 3.587895, 1.225946, 1.666555, 0.735522)
_FK_TOL = 1e-9  # both sides are float64 products of 9 transforms


def _rot_x(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def _rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def _trans(x, y, z):
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def dh_T_base_tcp(q):
    """Craig DH: T_{i-1,i} = Rx(alpha) Tx(a) Rz(theta) Tz(d); then flange, -45 deg hand, TCP."""
    T = np.eye(4)
    for a, d, alpha, theta in zip(DH_A, DH_D, DH_ALPHA, q, strict=True):
        T = T @ _rot_x(alpha) @ _trans(a, 0, 0) @ _rot_z(theta) @ _trans(0, 0, d)
    return T @ _trans(0, 0, FLANGE_D) @ _rot_z(-np.pi / 4) @ _trans(0, 0, TCP_FROM_FLANGE)


@pytest.fixture(scope="module")
def model():
    return mujoco.MjModel.from_xml_path(str(PANDA_XML))


def _home(model):
    return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY, "home")


def _jnt(model, name):
    return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)


def _act(model, name):
    return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, name)


def _set_arm(model, data, q, fingers=0.04):
    for i, qi in enumerate(q):
        data.qpos[model.jnt_qposadr[_jnt(model, f"panda_joint{i + 1}")]] = qi
    for n in ("panda_finger_joint1", "panda_finger_joint2"):
        data.qpos[model.jnt_qposadr[_jnt(model, n)]] = fingers


def _arm_q(model, data):
    return np.array([data.qpos[model.jnt_qposadr[_jnt(model, f"panda_joint{i}")]]
                     for i in range(1, 8)])


def test_names_limits_forces_masses(model):
    """The naming contract and the datasheet numbers, read back from the compiled model."""
    for i, (lo, hi) in enumerate(JOINT_LIMITS):
        j = _jnt(model, f"panda_joint{i + 1}")
        assert j >= 0 and model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE
        np.testing.assert_allclose(model.jnt_range[j], (lo, hi))
        a = _act(model, f"panda_act{i + 1}")
        assert a >= 0 and model.actuator_trnid[a, 0] == j
        tau = TORQUE_LIMITS[i]
        np.testing.assert_allclose(model.actuator_forcerange[a], (-tau, tau))
        assert model.actuator_forcelimited[a]
        np.testing.assert_allclose(model.actuator_ctrlrange[a], (lo, hi))
    for n in ("panda_finger_joint1", "panda_finger_joint2"):
        j = _jnt(model, n)
        assert model.jnt_type[j] == mujoco.mjtJoint.mjJNT_SLIDE
        np.testing.assert_allclose(model.jnt_range[j], (0.0, 0.04))
    g = _act(model, "panda_gripper")
    np.testing.assert_allclose(model.actuator_ctrlrange[g], (0.0, 0.04))
    # Tendon coefficients 0.5: the 140 N actuator limit is 70 N per finger.
    assert np.max(np.abs(model.actuator_forcerange[g])) * 0.5 == pytest.approx(70.0)
    for i, m in enumerate(LINK_MASSES):
        b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"panda_link{i + 1}")
        assert model.body_mass[b] == pytest.approx(m, rel=1e-6)
    hand = sum(model.body_mass[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n)]
               for n in ("panda_hand", "panda_left_finger", "panda_right_finger"))
    assert hand == pytest.approx(0.73, abs=0.01)
    for n in ("left_pad", "right_pad"):
        gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, n)
        assert model.geom_type[gid] == mujoco.mjtGeom.mjGEOM_BOX
        assert 1.5 <= model.geom_friction[gid, 0] <= 2.0 and model.geom_condim[gid] in (4, 6)
        np.testing.assert_allclose(2 * model.geom_size[gid][[0, 2]], (0.02, 0.018))
    allowed = {mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_BOX,
               mujoco.mjtGeom.mjGEOM_SPHERE}
    assert set(int(t) for t in model.geom_type) <= set(int(t) for t in allowed)
    vel = model.numeric("panda_velocity_limits").data
    np.testing.assert_allclose(vel, (2.175,) * 4 + (2.61,) * 3)


_OTHER_Q = (0.3, 0.5, -0.4, -1.8, 0.7, 2.0, -1.0)


@pytest.mark.parametrize("q", [np.zeros(7), np.array(HOME_Q), np.array(_OTHER_Q)])
def test_tcp_matches_dh_forward_kinematics(model, q):
    """MuJoCo's tcp site pose equals the DH chain of the Franka documentation."""
    data = mujoco.MjData(model)
    _set_arm(model, data, q)
    mujoco.mj_kinematics(model, data)
    s = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "tcp")
    T = dh_T_base_tcp(q)
    np.testing.assert_allclose(data.site_xpos[s], T[:3, 3], atol=_FK_TOL)
    np.testing.assert_allclose(data.site_xmat[s].reshape(3, 3), T[:3, :3], atol=_FK_TOL)
    if np.all(q == 0):
        # Independent check of the documented zero pose: TCP at x = 0.088, z = 0.333+0.316+0.384
        # -0.107-0.1034 (the flange points down), fingers along +-45 deg in the xy plane.
        np.testing.assert_allclose(data.site_xpos[s], (0.088, 0, 1.033 - 0.107 - 0.1034), atol=1e-9)


def test_home_holds_under_gravity_and_tracks(model):
    """Actuators hold the home keyframe for 2 s within 2 mrad, then track a slow ramp without
    oscillation (final error below 10 mrad, no overshoot beyond the ramp end)."""
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, _home(model))
    np.testing.assert_allclose(_arm_q(model, data), HOME_Q)
    n = int(2.0 / model.opt.timestep)
    for _ in range(n):
        mujoco.mj_step(model, data)
    assert np.max(np.abs(_arm_q(model, data) - HOME_Q)) < 2e-3
    # 0.3 rad ramp over 1 s on joints 1, 4, 6, then hold 0.5 s.
    acts = [_act(model, f"panda_act{i}") for i in (1, 4, 6)]
    start = data.ctrl[acts].copy()
    target = start + 0.3
    peak = -np.inf
    for k in range(int(1.5 / model.opt.timestep)):
        s = min(1.0, k * model.opt.timestep / 1.0)
        data.ctrl[acts] = start + s * 0.3
        mujoco.mj_step(model, data)
        peak = max(peak, float(np.max(_arm_q(model, data)[[0, 3, 5]] - target)))
    assert np.max(np.abs(_arm_q(model, data)[[0, 3, 5]] - target)) < 1e-2
    assert peak < 5e-3


def test_gripper_opens_closes_coupled(model):
    """The gripper reaches 0 and 0.04 m per finger, and the two fingers stay within 1 mm."""
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, _home(model))
    g = _act(model, "panda_gripper")
    f1 = model.jnt_qposadr[_jnt(model, "panda_finger_joint1")]
    f2 = model.jnt_qposadr[_jnt(model, "panda_finger_joint2")]
    for target in (0.0, 0.04, 0.02):
        data.ctrl[g] = target
        gap = 0.0
        for _ in range(int(1.0 / model.opt.timestep)):
            mujoco.mj_step(model, data)
            gap = max(gap, abs(data.qpos[f1] - data.qpos[f2]))
        assert gap < 1e-3
        assert data.qpos[f1] == pytest.approx(target, abs=1e-3)
        assert data.qpos[f2] == pytest.approx(target, abs=1e-3)
