"""The Panda robot, by stage: one import for the names the rest of `envs` uses.

This module only re-exports. Each name lives in the module of its stage (host-side NumPy, MuJoCo C
and mink; nothing is jitted):

  envs/robot_model.py  names and addresses of the arm (the naming contract of `mjcf/panda.xml`):
                       ARM_JOINTS, ARM_ACTUATORS, FINGER_JOINTS, GRIPPER_ACTUATOR, HAND_BODIES,
                       FINGER_PAD_GEOMS, TCP_SITE, HOME_KEY, HOME_Q, PANDA_VMAX, GRIPPER_OPEN_M,
                       RobotIndex, robot_index, hand_geom_ids, tcp_pose, site_pose, pose_error,
                       check_pose, velocity_limits
  envs/ik.py           IK of the TCP as lists of mink tasks and limits: IKSolver (held by the
                       caller), default_tasks, default_limits, arm_only_constraints, IKConfig,
                       IKResult, ik_config_for_scene; the model-keyed
                       form solve_ik (a solver per call)
  envs/trajectory.py   joint paths and their timing, straight TCP lines, entry plans, the log:
                       JointTrajectory, time_parametrize, sample_trajectory, interpolate_poses,
                       CartesianPath, cartesian_line, entry_plan (given an IKSolver),
                       plan_cartesian_line, plan_entry (their model-keyed forms),
                       TrajectoryLog, trajectory_samples
  envs/executor.py     the physics executor of one episode: Executor
  envs/motions.py      pick-and-place phases: MotionConfig, PhaseResult, grasp_waypoints,
                       place_waypoints, offset_along_z, move_line, grasp, lift, place,
                       MotionResult, execute_pick_place

docs/ROBOT.md describes the stages and what a new robot would need.
"""

from envs.executor import Executor
from envs.ik import (
    IKConfig,
    IKResult,
    IKSolver,
    arm_only_constraints,
    default_limits,
    default_tasks,
    ik_config_for_scene,
    solve_ik,
)
from envs.motions import (
    MotionConfig,
    MotionResult,
    PhaseResult,
    execute_pick_place,
    grasp,
    grasp_waypoints,
    lift,
    move_line,
    offset_along_z,
    place,
    place_waypoints,
)
from envs.robot_model import (
    ARM_ACTUATORS,
    ARM_JOINTS,
    FINGER_JOINTS,
    FINGER_PAD_GEOMS,
    GRIPPER_ACTUATOR,
    GRIPPER_OPEN_M,
    HAND_BODIES,
    HOME_KEY,
    HOME_Q,
    PANDA_VMAX,
    TCP_SITE,
    RobotIndex,
    check_pose,
    hand_geom_ids,
    pose_error,
    robot_index,
    site_pose,
    tcp_pose,
    velocity_limits,
)
from envs.trajectory import (
    CartesianPath,
    JointTrajectory,
    TrajectoryLog,
    cartesian_line,
    entry_plan,
    interpolate_poses,
    plan_cartesian_line,
    plan_entry,
    sample_trajectory,
    time_parametrize,
    trajectory_samples,
)

__all__ = [
    "ARM_ACTUATORS",
    "ARM_JOINTS",
    "FINGER_JOINTS",
    "FINGER_PAD_GEOMS",
    "GRIPPER_ACTUATOR",
    "GRIPPER_OPEN_M",
    "HAND_BODIES",
    "HOME_KEY",
    "HOME_Q",
    "PANDA_VMAX",
    "TCP_SITE",
    "CartesianPath",
    "Executor",
    "IKConfig",
    "IKResult",
    "IKSolver",
    "JointTrajectory",
    "MotionConfig",
    "MotionResult",
    "PhaseResult",
    "RobotIndex",
    "TrajectoryLog",
    "arm_only_constraints",
    "cartesian_line",
    "default_limits",
    "default_tasks",
    "entry_plan",
    "check_pose",
    "execute_pick_place",
    "grasp",
    "grasp_waypoints",
    "hand_geom_ids",
    "ik_config_for_scene",
    "interpolate_poses",
    "lift",
    "move_line",
    "offset_along_z",
    "place",
    "place_waypoints",
    "plan_cartesian_line",
    "plan_entry",
    "pose_error",
    "robot_index",
    "sample_trajectory",
    "site_pose",
    "solve_ik",
    "tcp_pose",
    "time_parametrize",
    "trajectory_samples",
    "velocity_limits",
]
