"""Joint trajectories: time parametrisation, sampling, straight TCP lines, entry plans, the log.

Motions interpolate between IK solutions in joint space, or along straight Cartesian lines (IK on
interpolated TCP poses with warm starts and a continuity check: `cartesian_line`), and are
timed with a minimum-jerk profile within the joint speed limits (`time_parametrize`).
`entry_plan` finds a start configuration from which a chain of straight lines works (the
pre-grasp -> grasp -> lift and pre-place -> place -> retreat motions). `TrajectoryLog` records
what the physics executed, at a fixed rate, for the episode log. The planners take an
`envs.ik.IKSolver`; `plan_cartesian_line` and `plan_entry` are their model-keyed forms.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import Any, NamedTuple

import mink
import mujoco
import numpy as np

from envs import scene as scene_lib
from envs.ik import IKConfig, IKSolver
from envs.robot_model import PANDA_VMAX, RobotIndex, pose_error, site_pose, tcp_pose


class JointTrajectory(NamedTuple):
    """A joint path with a minimum-jerk timing along its length.

    Attributes:
        q_knots: (K, 7) waypoints (rad), K >= 2.
        s_knots: (K,) cumulative path parameter: time at full speed to reach each knot (s).
        duration: total time (s).
    """

    q_knots: np.ndarray
    s_knots: np.ndarray
    duration: float


def time_parametrize(
    q_knots: np.ndarray,
    v_max: Sequence[float] = PANDA_VMAX,
    speed_scale: float = 0.5,
    min_duration: float = 0.2,
) -> JointTrajectory:
    """Times a piecewise-linear joint path within the joint speed limits.

    The path parameter advances with a quintic (minimum-jerk) profile whose peak rate is
    `speed_scale`, and the path is parametrised so that every joint's speed is at most
    `v_max * speed_scale`, with zero velocity and acceleration at both ends.

    Args:
        q_knots: (K, 7) waypoints (rad), K >= 1.
        v_max: (7,) joint speed limits (rad/s).
        speed_scale: fraction of the limits used at peak, in (0, 1].
        min_duration: shortest duration (s).

    Returns:
        A `JointTrajectory`.
    """
    q_knots = np.atleast_2d(np.asarray(q_knots, dtype=np.float64))
    if q_knots.ndim != 2 or q_knots.shape[1] != 7:
        raise ValueError(f"q_knots must be (K, 7), got {q_knots.shape}")
    if not 0.0 < speed_scale <= 1.0:
        raise ValueError(f"speed_scale must be in (0, 1], got {speed_scale}")
    if len(q_knots) == 1:
        q_knots = np.vstack([q_knots, q_knots])
    seg = np.max(np.abs(np.diff(q_knots, axis=0)) / np.asarray(v_max), axis=1)  # (K-1,)
    s_knots = np.concatenate([[0.0], np.cumsum(seg)])
    # Peak rate of the quintic 10u^3 - 15u^4 + 6u^5 is 1.875 times its mean rate.
    duration = max(min_duration, 1.875 * s_knots[-1] / speed_scale)
    return JointTrajectory(q_knots, s_knots, float(duration))


def sample_trajectory(traj: JointTrajectory, t: float | np.ndarray) -> np.ndarray:
    """Arm q of a trajectory at time(s) t (s), clamped to [0, duration].

    Args:
        traj: the trajectory.
        t: a time () or times (n,), seconds.

    Returns:
        (7,) for a scalar t, else (n, 7), radians.
    """
    t_arr = np.atleast_1d(np.asarray(t, dtype=np.float64))
    u = np.clip(t_arr / traj.duration, 0.0, 1.0)
    s_total = traj.s_knots[-1]
    if s_total <= 0.0:
        q = np.repeat(traj.q_knots[-1][None], len(t_arr), axis=0)
    else:
        s = s_total * (10 * u**3 - 15 * u**4 + 6 * u**5)  # (n,)
        q = np.stack([np.interp(s, traj.s_knots, traj.q_knots[:, j]) for j in range(7)], axis=1)
    return q[0] if np.ndim(t) == 0 else q


def interpolate_poses(T_a: np.ndarray, T_b: np.ndarray, n: int) -> np.ndarray:
    """n poses from T_a to T_b (inclusive): linear in position, geodesic in rotation.

    Returns:
        (n, 4, 4).
    """
    R_ab = T_a[:3, :3].T @ T_b[:3, :3]
    omega = mink.SO3.from_matrix(R_ab).log()
    out = np.tile(np.eye(4), (n, 1, 1))
    for i, u in enumerate(np.linspace(0.0, 1.0, n)):
        out[i, :3, :3] = T_a[:3, :3] @ mink.SO3.exp(u * omega).as_matrix()
        out[i, :3, 3] = (1 - u) * T_a[:3, 3] + u * T_b[:3, 3]
    return out


class CartesianPath(NamedTuple):
    """Joint waypoints of a straight TCP line, or why it failed.

    Attributes:
        q_knots: (K, 7) joint waypoints (rad); the part solved so far when it failed.
        success: every waypoint converged and consecutive waypoints are continuous.
        reason: "ok", "ik" (a waypoint did not converge) or "discontinuous".
        iters: IK steps taken.
    """

    q_knots: np.ndarray
    success: bool
    reason: str
    iters: int


def cartesian_line(
    solver: IKSolver,
    q_start: np.ndarray,
    T_world_tcp_start: np.ndarray,
    T_world_tcp_goal: np.ndarray,
    step_m: float = 0.01,
    step_rad: float = 0.05,
    max_joint_jump_rad: float = 0.25,
    finger_opening_m: float | None = None,
) -> CartesianPath:
    """IK along a straight TCP line, warm-starting each waypoint from the previous one.

    Args:
        solver: the IK; restarts are not used along the line (a restart would jump).
        q_start: (7,) arm q at the start of the line (rad).
        T_world_tcp_start, T_world_tcp_goal: (4, 4) ends of the line.
        step_m, step_rad: waypoint spacing in translation (m) and rotation (rad).
        max_joint_jump_rad: largest allowed joint change between consecutive waypoints.
        finger_opening_m: finger opening for collision avoidance (see `IKSolver.solve`).

    Returns:
        `CartesianPath`.
    """
    dist_m, dist_rad = pose_error(T_world_tcp_start, T_world_tcp_goal)
    n = int(max(2, np.ceil(max(dist_m / step_m, dist_rad / step_rad)) + 1))
    poses = interpolate_poses(T_world_tcp_start, T_world_tcp_goal, n)
    knots = [np.asarray(q_start, dtype=np.float64)]
    iters = 0
    for T in poses[1:]:
        res = solver.solve(T, knots[-1], finger_opening_m, restarts=False)
        iters += res.iters
        if not res.success:
            return CartesianPath(np.array(knots), False, "ik", iters)
        if np.max(np.abs(res.q - knots[-1])) > max_joint_jump_rad:
            return CartesianPath(np.array(knots), False, "discontinuous", iters)
        knots.append(res.q)
    return CartesianPath(np.array(knots), True, "ok", iters)


def entry_plan(
    solver: IKSolver,
    T_start: np.ndarray,
    T_line_goals: Sequence[np.ndarray],
    q_from: np.ndarray,
    finger_m: float,
    n_candidates: int,
) -> tuple[np.ndarray | None, list[CartesianPath], int, int]:
    """Finds an IK solution of T_start from which straight lines through T_line_goals work.

    Tries up to `n_candidates` distinct IK solutions of T_start (`IKSolver.solutions` from
    q_from first) and plans the lines from each in turn. The motion routines (`grasp`, `place`)
    and the policy's candidate selection both use it, so a selected candidate is one whose motion
    execution will find.

    Returns:
        (q_start, paths, n_ok, ik_iters): q_start None when T_start has no IK solution; paths
        the line plans of the best start; n_ok the number of lines that succeeded for it
        (== len(T_line_goals) on success); ik_iters the IK steps spent on lines.
    """
    cands = itertools.islice(solver.solutions(T_start, q_from, finger_m), n_candidates)
    best: tuple[np.ndarray | None, list[CartesianPath], int] = (None, [], -1)
    iters = 0
    for q_start in cands:
        paths: list[CartesianPath] = []
        q, T = q_start, tcp_pose(solver.model, q_start, finger_m)
        for T_goal in T_line_goals:
            path = cartesian_line(solver, q, T, T_goal, finger_opening_m=finger_m)
            iters += path.iters
            if not path.success:
                break
            paths.append(path)
            q, T = path.q_knots[-1], T_goal
        if len(paths) > best[2]:
            best = (q_start, paths, len(paths))
        if len(paths) == len(T_line_goals):
            break
    return best[0], best[1], max(best[2], 0), iters


def plan_cartesian_line(
    model: mujoco.MjModel,
    q_start: np.ndarray,
    T_world_tcp_start: np.ndarray,
    T_world_tcp_goal: np.ndarray,
    cfg: IKConfig,
    step_m: float = 0.01,
    step_rad: float = 0.05,
    max_joint_jump_rad: float = 0.25,
    finger_opening_m: float | None = None,
) -> CartesianPath:
    """`cartesian_line` with a solver of the default IK lists of (model, cfg), built per call."""
    return cartesian_line(IKSolver(model, cfg), q_start, T_world_tcp_start, T_world_tcp_goal,
                          step_m, step_rad, max_joint_jump_rad, finger_opening_m)


def plan_entry(
    model: mujoco.MjModel,
    T_start: np.ndarray,
    T_line_goals: Sequence[np.ndarray],
    q_from: np.ndarray,
    ik_cfg: IKConfig,
    finger_m: float,
    n_candidates: int,
) -> tuple[np.ndarray | None, list[CartesianPath], int, int]:
    """`entry_plan` with a solver of the default IK lists of (model, ik_cfg), built per call."""
    return entry_plan(IKSolver(model, ik_cfg), T_start, T_line_goals, q_from, finger_m,
                      n_candidates)


class TrajectoryLog:
    """Accumulates (sim time, arm q, finger q, object pose) at a fixed rate for the episode log.

    `arrays()` returns a dict: t (T,) s, q_arm (T, 7) rad, q_fingers (T, 2) m,
    T_world_obj (T, 4, 4) (NaN when the scene has no object), T_world_tcp (T, 4, 4).
    `samples()` gives the same as (t, q, fingers, T_world_obj, T_world_tcp) tuples, the order of
    `envs.episode_log.TrajectorySample`, for `EpisodeWriter.log_trajectory(...,
    joint_names=ARM_JOINTS, finger_names=FINGER_JOINTS)`.
    """

    def __init__(self, hz: float = 50.0):
        self.period = 1.0 / hz
        self.next_t = 0.0
        self.t: list[float] = []
        self.q_arm: list[np.ndarray] = []
        self.q_fingers: list[np.ndarray] = []
        self.T_world_obj: list[np.ndarray] = []
        self.T_world_tcp: list[np.ndarray] = []

    def maybe_record(self, scene: Any, idx: RobotIndex) -> None:
        d = scene.data
        if d.time + 1e-9 < self.next_t:
            return
        self.next_t = d.time + self.period
        self.t.append(float(d.time))
        self.q_arm.append(d.qpos[idx.arm_qpos].copy())
        self.q_fingers.append(d.qpos[idx.finger_qpos].copy())
        self.T_world_obj.append(object_pose_or_nan(scene))
        self.T_world_tcp.append(site_pose(d, idx.tcp_site))

    def arrays(self) -> dict[str, np.ndarray]:
        return {
            "t": np.asarray(self.t),
            "q_arm": np.asarray(self.q_arm).reshape(-1, 7),
            "q_fingers": np.asarray(self.q_fingers).reshape(-1, 2),
            "T_world_obj": np.asarray(self.T_world_obj).reshape(-1, 4, 4),
            "T_world_tcp": np.asarray(self.T_world_tcp).reshape(-1, 4, 4),
        }

    def samples(self) -> list[tuple]:
        return list(
            zip(self.t, self.q_arm, self.q_fingers, self.T_world_obj, self.T_world_tcp, strict=True)
        )


def trajectory_samples(log: dict[str, np.ndarray]) -> list[tuple]:
    """(t, q, fingers, T_world_obj, T_world_tcp) tuples of a `TrajectoryLog.arrays()` dict."""
    return list(
        zip(
            log["t"],
            log["q_arm"],
            log["q_fingers"],
            log["T_world_obj"],
            log["T_world_tcp"],
            strict=True,
        )
    )


def object_pose_or_nan(scene: Any) -> np.ndarray:
    """The scene's object pose (4, 4), all NaN when the scene has no object."""
    if not getattr(scene, "has_object", True):
        return np.full((4, 4), np.nan)
    return scene_lib.get_object_pose(scene)
