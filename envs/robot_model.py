"""The Panda as the rest of `envs` sees it: names, model addresses, forward kinematics of the TCP.

Joints, actuators, the TCP site and the hand bodies are addressed by name through the model (the
naming contract of `mjcf/panda.xml`), never by slice position, so the same code works whatever else
(objects, free joints) the scene adds to qpos. Everything here is host-side NumPy + MuJoCo C.

A different robot would start here: its names, its `RobotIndex` and home posture (see
docs/ROBOT.md "A new robot" for what else assumes a 7-joint arm and a parallel gripper).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import mujoco
import numpy as np

from ndfjax import se3

ARM_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
ARM_ACTUATORS = tuple(f"panda_act{i}" for i in range(1, 8))
FINGER_JOINTS = ("panda_finger_joint1", "panda_finger_joint2")
GRIPPER_ACTUATOR = "panda_gripper"
HAND_BODIES = ("panda_hand", "panda_left_finger", "panda_right_finger")
FINGER_PAD_GEOMS = ("left_pad", "right_pad")
TCP_SITE = "tcp"
HOME_KEY = "home"
# Datasheet joint speed limits of the Franka Panda (rad/s).
PANDA_VMAX = (2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61)
GRIPPER_OPEN_M = 0.04  # opening of EACH finger, fully open
# Arm q (rad) of the `home` keyframe, used when the model has no such key.
HOME_Q = (0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785)

# ----------------------------------------------------------------------------------------------
# Model index helpers (by name)
# ----------------------------------------------------------------------------------------------


class RobotIndex(NamedTuple):
    """Addresses of the Panda's joints and actuators in one model, looked up by name.

    Attributes:
        arm_qpos: (7,) qpos addresses of panda_joint1..7.
        arm_dof: (7,) dof (qvel) addresses of panda_joint1..7.
        arm_lower, arm_upper: (7,) joint limits, radians.
        arm_ctrl: (7,) actuator ids of panda_act1..7.
        finger_qpos: (2,) qpos addresses of the finger slides.
        finger_dof: (2,) dof addresses of the finger slides.
        gripper_ctrl: actuator id of panda_gripper.
        tcp_site: site id of `tcp`.
        q_home: (7,) arm q of the `home` keyframe (or the contract values if the key is missing).
    """

    arm_qpos: np.ndarray
    arm_dof: np.ndarray
    arm_lower: np.ndarray
    arm_upper: np.ndarray
    arm_ctrl: np.ndarray
    finger_qpos: np.ndarray
    finger_dof: np.ndarray
    gripper_ctrl: int
    tcp_site: int
    q_home: np.ndarray


def _require_id(model: mujoco.MjModel, obj: mujoco.mjtObj, name: str, what: str) -> int:
    idx = mujoco.mj_name2id(model, obj, name)
    if idx < 0:
        raise ValueError(
            f"the model has no {what} named {name!r}; the Panda MJCF must follow the naming "
            "contract (panda_joint1..7, panda_act1..7, panda_gripper, site tcp, key home)"
        )
    return idx


def robot_index(model: mujoco.MjModel) -> RobotIndex:
    """Looks up the Panda's joints, actuators, limits and the TCP site by name.

    Args:
        model: a MuJoCo model containing the Panda of `mjcf/panda.xml`.

    Returns:
        The `RobotIndex` for that model.

    Raises:
        ValueError: if a contract name is missing.
    """
    jids = [_require_id(model, mujoco.mjtObj.mjOBJ_JOINT, n, "joint") for n in ARM_JOINTS]
    fids = [_require_id(model, mujoco.mjtObj.mjOBJ_JOINT, n, "joint") for n in FINGER_JOINTS]
    aids = [_require_id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, n, "actuator") for n in ARM_ACTUATORS]
    gid = _require_id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, GRIPPER_ACTUATOR, "actuator")
    sid = _require_id(model, mujoco.mjtObj.mjOBJ_SITE, TCP_SITE, "site")
    arm_qpos = model.jnt_qposadr[jids].copy()
    key = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY, HOME_KEY)
    q_home = model.key_qpos[key, arm_qpos].copy() if key >= 0 else np.array(HOME_Q)
    return RobotIndex(
        arm_qpos=arm_qpos,
        arm_dof=model.jnt_dofadr[jids].copy(),
        arm_lower=model.jnt_range[jids, 0].copy(),
        arm_upper=model.jnt_range[jids, 1].copy(),
        arm_ctrl=np.asarray(aids),
        finger_qpos=model.jnt_qposadr[fids].copy(),
        finger_dof=model.jnt_dofadr[fids].copy(),
        gripper_ctrl=gid,
        tcp_site=sid,
        q_home=q_home,
    )


def hand_geom_ids(model: mujoco.MjModel) -> tuple[int, ...]:
    """Ids of the collision geoms (contype or conaffinity set) on the hand and finger bodies."""
    bodies = {_require_id(model, mujoco.mjtObj.mjOBJ_BODY, b, "body") for b in HAND_BODIES}
    collides = (model.geom_contype != 0) | (model.geom_conaffinity != 0)
    return tuple(
        int(g) for g in range(model.ngeom) if model.geom_bodyid[g] in bodies and collides[g]
    )


def tcp_pose(model: mujoco.MjModel, q_arm: np.ndarray, finger_m: float = GRIPPER_OPEN_M):
    """Forward kinematics of the TCP.

    Args:
        model: the model.
        q_arm: (7,) arm joint positions, radians.
        finger_m: opening of each finger (m).

    Returns:
        T_world_tcp: (4, 4).
    """
    idx = robot_index(model)
    data = mujoco.MjData(model)
    data.qpos[:] = model.qpos0
    data.qpos[idx.arm_qpos] = q_arm
    data.qpos[idx.finger_qpos] = finger_m
    mujoco.mj_kinematics(model, data)
    return site_pose(data, idx.tcp_site)


def site_pose(data: mujoco.MjData, site_id: int) -> np.ndarray:
    """(4, 4) world pose of a site in data (after kinematics)."""
    return se3.make_T(data.site_xmat[site_id].reshape(3, 3), data.site_xpos[site_id], xp=np)


def rotation_angle(R: np.ndarray) -> float:
    """Angle (rad) of a (3, 3) rotation (`ndfjax.se3.rotation_angle`)."""
    return float(se3.rotation_angle(np.asarray(R, np.float64), xp=np))


def pose_error(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """Position (m) and rotation (rad) distance between two (4, 4) poses."""
    return (
        float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3])),
        rotation_angle(T_a[:3, :3].T @ T_b[:3, :3]),
    )


def check_pose(T: np.ndarray, name: str) -> np.ndarray:
    """T as a float64 (4, 4) rigid transform, or a ValueError naming `name`."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"{name} must be a finite (4, 4) homogeneous transform, got {T.shape}")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-4 or np.linalg.det(R) < 0:
        raise ValueError(f"{name}[:3, :3] is not a rotation matrix (orthonormalise it first)")
    return T


def velocity_limits(model: mujoco.MjModel, override: Sequence[float] | None = None) -> np.ndarray:
    """(7,) arm joint speed limits (rad/s): `override`, else the model's custom numeric
    `panda_velocity_limits`, else the datasheet values `PANDA_VMAX`."""
    if override is not None:
        v = np.asarray(override, dtype=np.float64)
    else:
        nid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_NUMERIC, "panda_velocity_limits")
        if nid >= 0:
            adr, size = model.numeric_adr[nid], model.numeric_size[nid]
            v = np.asarray(model.numeric_data[adr : adr + size], dtype=np.float64)
        else:
            v = np.asarray(PANDA_VMAX)
    if v.shape != (7,) or np.any(v <= 0):
        raise ValueError(f"velocity limits must be 7 positive numbers (rad/s), got {v}")
    return v
