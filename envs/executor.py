"""The physics executor: commands the Panda's position actuators and steps C MuJoCo.

An `Executor` is the mutable context of one episode (scene, model addresses, the trajectory log,
time accounting). Its primitives are bounded: `follow` a timed joint trajectory then settle,
`move_joints` through knots, `gripper` to an opening, `line` (plan a straight TCP line from the
current state) and `plan_entry` (with the executor's IK solver), `object_in_hand`. The motions
built from them (grasp, lift, place) are in `envs/motions.py`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np

from envs.ik import IKSolver
from envs.robot_model import (
    FINGER_PAD_GEOMS,
    GRIPPER_OPEN_M,
    robot_index,
    site_pose,
    tcp_pose,
    velocity_limits,
)
from envs.timing import StageTotals
from envs.trajectory import (
    CartesianPath,
    JointTrajectory,
    TrajectoryLog,
    cartesian_line,
    entry_plan,
    sample_trajectory,
    time_parametrize,
)

if TYPE_CHECKING:  # motions imports this module; the config is only an annotation here
    from envs.motions import MotionConfig


class Executor:
    """Mutable execution context of one episode: scene, indices, IK, log and time accounting.

    Args:
        scene: an `envs.scene.Scene` (model, data, object_geoms).
        cfg: motion settings (`cfg.ik` gives the joint speed limits of the trajectories).
        log: the trajectory log to append to (None: a new one at `cfg.log_hz`).
        ik: the IK solver of the motions (None: `IKSolver(scene.model, cfg.ik)`, the default task
            and limit lists, built here); pass one to reuse it across the episodes of a scene or
            to plan with other tasks or limits.
    """

    def __init__(self, scene: Any, cfg: MotionConfig, log: TrajectoryLog | None = None,
                 ik: IKSolver | None = None):
        self.scene = scene
        self.cfg = cfg
        self.ik = IKSolver(scene.model, cfg.ik) if ik is None else ik
        self.idx = robot_index(scene.model)
        self.vmax = velocity_limits(scene.model, cfg.ik.velocity_limits)
        self.log = log if log is not None else TrajectoryLog(cfg.log_hz)
        self.gripper_ctrl = float(scene.data.ctrl[self.idx.gripper_ctrl])
        self.clock = StageTotals()  # "ik" and "physics"
        self.physics_steps = 0
        self.ik_iters = 0

    # -- state ----------------------------------------------------------------------------------
    def q_arm(self) -> np.ndarray:
        return self.scene.data.qpos[self.idx.arm_qpos].copy()

    def finger_opening(self) -> float:
        """Current opening of each finger (m), the mean of the two slides."""
        return float(np.mean(self.scene.data.qpos[self.idx.finger_qpos]))

    @property
    def ik_s(self) -> float:
        """Wall seconds spent in IK and line planning so far."""
        return self.clock.wall.get("ik", 0.0)

    @property
    def ik_cpu_s(self) -> float:
        return self.clock.cpu.get("ik", 0.0)

    @property
    def physics_s(self) -> float:
        """Wall seconds spent in mj_step so far."""
        return self.clock.wall.get("physics", 0.0)

    @property
    def physics_cpu_s(self) -> float:
        return self.clock.cpu.get("physics", 0.0)

    def T_world_tcp(self) -> np.ndarray:
        return site_pose(self.scene.data, self.idx.tcp_site)

    # -- primitives -----------------------------------------------------------------------------
    def line(self, T_goal: np.ndarray) -> CartesianPath:
        with self.clock("ik"):
            # Start the line from the commanded pose of the current joint state.
            q0 = self.q_arm()
            f = self.finger_opening()
            path = cartesian_line(self.ik, q0, tcp_pose(self.scene.model, q0, f), T_goal,
                                  finger_opening_m=f)
        self.ik_iters += path.iters
        return path

    def plan_entry(
        self, T_start: np.ndarray, T_line_goals: Sequence[np.ndarray], finger_m: float
    ) -> tuple[np.ndarray | None, list[CartesianPath], int]:
        """`plan_entry` from the current arm configuration with this executor's settings.

        Returns:
            (q_start, paths, n_ok) as `plan_entry`.
        """
        with self.clock("ik"):
            q_start, paths, n_ok, iters = entry_plan(
                self.ik, T_start, T_line_goals, self.q_arm(), finger_m,
                self.cfg.n_entry_candidates)
        self.ik_iters += iters
        return q_start, paths, n_ok

    def _step(self, q_cmd: np.ndarray) -> None:
        d = self.scene.data
        d.ctrl[self.idx.arm_ctrl] = q_cmd
        d.ctrl[self.idx.gripper_ctrl] = self.gripper_ctrl
        with self.clock("physics"):
            mujoco.mj_step(self.scene.model, d)
        self.physics_steps += 1
        self.log.maybe_record(self.scene, self.idx)

    def follow(self, traj: JointTrajectory) -> float:
        """Executes a trajectory then settles (bounded). Returns the final max joint error (rad)."""
        dt = self.scene.model.opt.timestep
        n = int(np.ceil(traj.duration / dt))
        q_cmd = sample_trajectory(traj, dt * np.arange(1, n + 1))  # (n, 7)
        for k in range(n):
            self._step(q_cmd[k])
        q_goal = traj.q_knots[-1]
        for _ in range(int(np.ceil(self.cfg.settle_max_s / dt))):
            if np.max(np.abs(self.q_arm() - q_goal)) < self.cfg.settle_tol_rad:
                break
            self._step(q_goal)
        return float(np.max(np.abs(self.q_arm() - q_goal)))

    def move_joints(self, q_knots: np.ndarray, speed_scale: float) -> float:
        q_knots = np.vstack([self.q_arm()[None], np.atleast_2d(q_knots)])
        traj = time_parametrize(q_knots, self.vmax, speed_scale)
        return self.follow(traj)

    def gripper(self, opening_m: float) -> np.ndarray:
        """Commands each finger's opening (m) and steps until the fingers stop (bounded).

        Returns:
            (2,) finger positions (m) at the end.
        """
        self.gripper_ctrl = float(np.clip(opening_m, 0.0, GRIPPER_OPEN_M))
        d = self.scene.data
        dt = self.scene.model.opt.timestep
        q_hold = d.ctrl[self.idx.arm_ctrl].copy()
        still = 0
        min_steps = int(np.ceil(0.1 / dt))
        for k in range(int(np.ceil(self.cfg.gripper_max_s / dt))):
            self._step(q_hold)
            speed = np.max(np.abs(d.qvel[self.idx.finger_dof]))
            still = still + 1 if speed < self.cfg.gripper_still_mps else 0
            if k >= min_steps and still >= 25:
                break
        return d.qpos[self.idx.finger_qpos].copy()

    def object_in_hand(self) -> bool:
        """True when an object geom is within `in_hand_tol_m` of a finger pad."""
        m, d = self.scene.model, self.scene.data
        pads = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n) for n in FINGER_PAD_GEOMS]
        obj = list(getattr(self.scene, "object_geoms", ()) or ())
        fromto = np.zeros(6)
        tol = self.cfg.in_hand_tol_m
        for p in pads:
            for g in obj:
                if mujoco.mj_geomDistance(m, d, p, int(g), 0.05, fromto) <= tol:
                    return True
        return False
