"""Panda control: differential IK of the TCP with mink, joint trajectories, pick-and-place.

Everything here is host-side NumPy + MuJoCo C + mink; nothing is jitted. Joints and actuators are
addressed by name through the model (the naming contract of `mjcf/panda.xml`), never by slice
position, so the same code works whatever else (objects, free joints) the scene adds to qpos.

IK (`solve_ik`) iterates mink's differential IK to convergence on the `tcp` site:
  - a FrameTask on the `tcp` site (position and orientation),
  - a low-weight PostureTask toward the `home` keyframe (nullspace regularisation),
  - ConfigurationLimit, VelocityLimit (datasheet joint speeds) and an optional
    CollisionAvoidanceLimit between the hand/finger geoms and the environment geoms,
  - every non-arm DoF (fingers, object free joints) frozen by a DofFreezingTask equality.
When an attempt stalls (against a joint limit, in a local minimum) it restarts from a small
deterministic set of diverse seeds and then seeded random configurations, keeping the best.

Motions (`execute_pick_place` and its reusable phases `grasp`, `lift`, `place`) interpolate
between IK solutions in joint space, or along straight Cartesian lines (IK on interpolated TCP
poses with warm starts and a continuity check), time-parametrise them within the joint speed
limits, and execute them by setting the position actuators' ctrl and stepping `mujoco.mj_step`.
Each phase has a bounded number of physics steps and a named failure reason.
"""

from __future__ import annotations

import dataclasses
import itertools
import time
from collections.abc import Iterator, Sequence
from typing import Any, NamedTuple

import mink
import mujoco
import numpy as np

from envs import scene as scene_lib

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

# Deterministic restart seeds (arm q, radians): diverse elbow/shoulder postures. The first seed of
# every restart round is home rotated about joint 1 toward the target (see `_restart_seeds`).
_FIXED_SEEDS = (
    (0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785),  # home
    (0.0, 0.3, 0.0, -1.8, 0.0, 2.1, 0.785),  # reaching forward and low
    (0.0, -0.3, 0.0, -2.6, 0.0, 2.4, 0.785),  # tucked, hand low near the base
    (1.2, -0.4, 0.0, -2.0, 0.0, 1.6, 0.785),  # left
    (-1.2, -0.4, 0.0, -2.0, 0.0, 1.6, 0.785),  # right
    (0.0, -0.5, 0.0, -2.0, 1.571, 1.571, 0.0),  # wrist rolled (side grasps)
    (0.0, -0.5, 0.0, -2.0, -1.571, 1.571, 0.0),
    (0.0, 0.3, 0.0, -2.2, 0.0, 3.6, 0.785),  # hand pointing forward, low (side grasps along +x)
    (0.0, -0.6, 0.0, -2.8, 0.0, 3.3, 0.785),  # hand pointing forward, high
)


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
    q_home = model.key_qpos[key, arm_qpos].copy() if key >= 0 else np.array(_FIXED_SEEDS[0])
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
    return _site_T(data, idx.tcp_site)


def _site_T(data: mujoco.MjData, site_id: int) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = data.site_xmat[site_id].reshape(3, 3)
    T[:3, 3] = data.site_xpos[site_id]
    return T


def _rot_angle(R: np.ndarray) -> float:
    return float(np.arccos(np.clip((np.trace(R) - 1.0) * 0.5, -1.0, 1.0)))


def pose_error(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """Position (m) and rotation (rad) distance between two (4, 4) poses."""
    return (
        float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3])),
        _rot_angle(T_a[:3, :3].T @ T_b[:3, :3]),
    )


# ----------------------------------------------------------------------------------------------
# IK
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class IKConfig:
    """Settings of `solve_ik`.

    Attributes:
        pos_tol_m: convergence threshold on the TCP position error (m).
        rot_tol_rad: convergence threshold on the TCP rotation error (rad).
        max_iters: IK steps per attempt.
        n_random_restarts: seeded random seeds tried after the deterministic ones; 0 together with
            `use_fixed_seeds=False` disables restarts.
        use_fixed_seeds: try the deterministic diverse seeds after the first attempt fails.
        restart_seed: integer seed of the random restart configurations.
        stall_iters: an attempt stops when its error has not dropped by `stall_rel` (relative) for
            this many steps.
        stall_rel: relative improvement that counts as progress.
        dt: integration step of the differential IK (s); the velocity limit bounds a step to
            `vmax * dt` per joint.
        position_cost, orientation_cost: FrameTask costs (per m, per rad).
        posture_cost: PostureTask cost toward `home` (per rad), small: nullspace regularisation.
        posture_off_score: the posture task is switched off once both errors are below this many
            tolerances, so that it does not bias the converged pose.
        lm_damping: FrameTask Levenberg-Marquardt damping (scaled by the squared error).
        damping: global Tikhonov damping of the QP.
        solver: QP solver name for qpsolvers.
        velocity_limits: (7,) joint speed limits (rad/s) for the VelocityLimit; None reads the
            model's custom numeric `panda_velocity_limits`, else the datasheet values.
        robot_collision_geoms: geom ids or names (hand/fingers) kept away from `env_collision_geoms`
            by a CollisionAvoidanceLimit; empty disables collision avoidance.
        env_collision_geoms: geom ids or names of table, rack, shelf.
        collision_min_distance_m: minimum distance kept between those geoms (m).
        collision_detection_distance_m: distance at which the collision limit activates (m); it
            must exceed the largest TCP motion of one IK step, or a step can jump into a geom.
        collision_gain: fraction of the remaining gap (above the minimum distance) that one IK
            step may close.
        finger_opening_m: opening of each finger assumed during IK (matters for collisions).
    """

    pos_tol_m: float = 1e-3
    rot_tol_rad: float = 1e-2
    max_iters: int = 150
    n_random_restarts: int = 6
    use_fixed_seeds: bool = True
    restart_seed: int = 0
    stall_iters: int = 15
    stall_rel: float = 0.02
    dt: float = 0.1
    position_cost: float = 1.0
    orientation_cost: float = 1.0
    posture_cost: float = 1e-2
    posture_off_score: float = 20.0
    lm_damping: float = 1e-3
    damping: float = 1e-6
    solver: str = "daqp"
    velocity_limits: tuple[float, ...] | None = None
    robot_collision_geoms: tuple[int | str, ...] = ()
    env_collision_geoms: tuple[int | str, ...] = ()
    collision_min_distance_m: float = 0.002
    collision_detection_distance_m: float = 0.10
    collision_gain: float = 0.5
    finger_opening_m: float = GRIPPER_OPEN_M

    def without_restarts(self) -> IKConfig:
        """The same config with restarts disabled (one attempt from `q_init`)."""
        return dataclasses.replace(self, n_random_restarts=0, use_fixed_seeds=False)


class IKResult(NamedTuple):
    """Result of `solve_ik`.

    Attributes:
        q: (7,) arm joint positions (rad) of the best attempt; within the joint limits.
        success: both errors below tolerance.
        pos_err_m: TCP position error of `q` (m).
        rot_err_rad: TCP rotation error of `q` (rad).
        iters: IK steps taken over all attempts.
        reason: "converged", or why not ("stalled", "max_iters", "qp_infeasible",
            "in_collision": converged but a hand geom penetrates the environment), with the number
            of attempts.
        attempts: number of attempts (1 + restarts tried).
    """

    q: np.ndarray
    success: bool
    pos_err_m: float
    rot_err_rad: float
    iters: int
    reason: str
    attempts: int


def velocity_limits(model: mujoco.MjModel, cfg: IKConfig | None = None) -> np.ndarray:
    """(7,) arm joint speed limits (rad/s): cfg's, else the model's numeric, else the datasheet."""
    if cfg is not None and cfg.velocity_limits is not None:
        v = np.asarray(cfg.velocity_limits, dtype=np.float64)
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


class _IKProblem:
    """mink objects for one (model, config), built once and reused across solves."""

    def __init__(self, model: mujoco.MjModel, cfg: IKConfig):
        self.model = model
        self.idx = robot_index(model)
        self.configuration = mink.Configuration(model)
        self.frame_task = mink.FrameTask(
            TCP_SITE,
            "site",
            position_cost=cfg.position_cost,
            orientation_cost=cfg.orientation_cost,
            lm_damping=cfg.lm_damping,
        )
        posture_cost = np.zeros(model.nv)
        posture_cost[self.idx.arm_dof] = cfg.posture_cost
        self.posture_cost = posture_cost
        self.posture_task = mink.PostureTask(model, cost=posture_cost)
        q_full_home = model.qpos0.copy()
        q_full_home[self.idx.arm_qpos] = self.idx.q_home
        q_full_home[self.idx.finger_qpos] = cfg.finger_opening_m
        self.posture_task.set_target(q_full_home)
        self.q_full_template = q_full_home
        vmax = velocity_limits(model, cfg)
        self.limits: list[mink.Limit] = [
            mink.ConfigurationLimit(model),
            mink.VelocityLimit(model, dict(zip(ARM_JOINTS, vmax, strict=True))),
        ]
        if cfg.robot_collision_geoms and cfg.env_collision_geoms:
            self.limits.append(
                mink.CollisionAvoidanceLimit(
                    model,
                    [(list(cfg.robot_collision_geoms), list(cfg.env_collision_geoms))],
                    # mink bounds the per-step displacement Delta q by gain * (d - d_min) / dt,
                    # i.e. in velocity units; scaling the gain by dt makes it a displacement bound
                    # (close at most collision_gain of the remaining gap per IK step).
                    gain=cfg.collision_gain * cfg.dt,
                    minimum_distance_from_collisions=cfg.collision_min_distance_m,
                    collision_detection_distance=cfg.collision_detection_distance_m,
                )
            )
            self.collision_pairs = list(self.limits[-1].geom_id_pairs)
        else:
            self.collision_pairs = []
        frozen = sorted(set(range(model.nv)) - {int(d) for d in self.idx.arm_dof})
        self.constraints = [mink.DofFreezingTask(model, frozen)] if frozen else []
        self.tasks = [self.frame_task, self.posture_task]
        self.check_data = mujoco.MjData(model)  # scratch data for collision checks


_PROBLEM_CACHE: dict[tuple[int, IKConfig], tuple[mujoco.MjModel, _IKProblem]] = {}


def _get_problem(model: mujoco.MjModel, cfg: IKConfig) -> _IKProblem:
    key = (id(model), cfg)
    hit = _PROBLEM_CACHE.get(key)
    if hit is not None and hit[0] is model:
        return hit[1]
    if len(_PROBLEM_CACHE) > 16:
        _PROBLEM_CACHE.clear()
    prob = _IKProblem(model, cfg)
    _PROBLEM_CACHE[key] = (model, prob)
    return prob


def _check_pose(T: np.ndarray, name: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"{name} must be a finite (4, 4) homogeneous transform, got {T.shape}")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-4 or np.linalg.det(R) < 0:
        raise ValueError(f"{name}[:3, :3] is not a rotation matrix (orthonormalise it first)")
    return T


def _attempt(
    prob: _IKProblem, T_target: np.ndarray, q0: np.ndarray, cfg: IKConfig, finger_m: float
) -> tuple[np.ndarray, float, float, int, str, float]:
    """One IK attempt from q0.

    Returns:
        (q, pos_err, rot_err, iters, reason, score) of its best iterate; score is the error in
        tolerances (<= 1 converged), offset by 1e6 when the converged pose is in collision.
    """
    conf = prob.configuration
    idx = prob.idx
    q_full = prob.q_full_template.copy()
    q_full[idx.arm_qpos] = np.clip(q0, idx.arm_lower, idx.arm_upper)
    q_full[idx.finger_qpos] = finger_m
    conf.update(q_full)
    prob.posture_task.set_cost(prob.posture_cost)
    posture_on = True
    best = (np.inf, None, np.inf, np.inf)  # (score, q, pos, rot)
    last_progress_score = np.inf
    last_progress_it = 0
    reason = "max_iters"
    it = 0
    for it in range(cfg.max_iters + 1):
        pos = conf.data.site_xpos[idx.tcp_site]
        R = conf.data.site_xmat[idx.tcp_site].reshape(3, 3)
        pos_err = float(np.linalg.norm(T_target[:3, 3] - pos))
        rot_err = _rot_angle(T_target[:3, :3].T @ R)
        # Score in units of the tolerances so that both errors count equally.
        score = max(pos_err / cfg.pos_tol_m, rot_err / cfg.rot_tol_rad)
        if score < best[0]:
            best = (score, conf.data.qpos[idx.arm_qpos].copy(), pos_err, rot_err)
        if score <= 1.0:
            # The limit is linearised: verify the converged pose really is clear of collisions.
            if prob.collision_pairs and _penetrates_more(prob, q_full):
                reason = "in_collision"
                best = (1e6 + score, conf.data.qpos[idx.arm_qpos].copy(), pos_err, rot_err)
            else:
                reason = "converged"
            break
        if posture_on and score < cfg.posture_off_score:
            # The posture pull biases the converged pose by ~mm; drop it for the final steps.
            prob.posture_task.set_cost(0.0 * prob.posture_cost)
            posture_on = False
            last_progress_score = score
            last_progress_it = it
        if score < last_progress_score * (1.0 - cfg.stall_rel):
            last_progress_score = score
            last_progress_it = it
        elif it - last_progress_it >= cfg.stall_iters:
            reason = "stalled"
            break
        if it == cfg.max_iters:
            break
        try:
            v = mink.solve_ik(
                conf,
                prob.tasks,
                cfg.dt,
                cfg.solver,
                damping=cfg.damping,
                limits=prob.limits,
                constraints=prob.constraints,
            )
        except mink.NoSolutionFound:
            reason = "qp_infeasible"
            break
        conf.integrate_inplace(v, cfg.dt)
    score_best, q_best, pos_best, rot_best = best
    q_best = np.clip(q_best, idx.arm_lower, idx.arm_upper)
    return q_best, pos_best, rot_best, it, reason, score_best


def _min_collision_distance(model: mujoco.MjModel, data: mujoco.MjData, pairs) -> float:
    """Smallest distance (m) between the geom pairs in data (capped at 0.05 m)."""
    fromto = np.zeros(6)
    dmin = 0.05
    for g1, g2 in pairs:
        dmin = min(dmin, mujoco.mj_geomDistance(model, data, g1, g2, 0.05, fromto))
    return float(dmin)


def _penetrates_more(prob: _IKProblem, q_full_start: np.ndarray, tol_m: float = 1e-3) -> bool:
    """Whether the current IK pose penetrates the environment deeper than the start did.

    A start already touching (e.g. fingers opened against a shelf wall) may stay as deep, no deeper.
    """
    d_now = _min_collision_distance(prob.model, prob.configuration.data, prob.collision_pairs)
    if d_now >= -tol_m:
        return False
    data = prob.check_data
    data.qpos[:] = q_full_start
    mujoco.mj_kinematics(prob.model, data)
    d_start = _min_collision_distance(prob.model, data, prob.collision_pairs)
    return d_now < min(0.0, d_start) - tol_m


def _restart_seeds(prob: _IKProblem, T_target: np.ndarray, cfg: IKConfig) -> list[np.ndarray]:
    idx = prob.idx
    seeds: list[np.ndarray] = []
    if cfg.use_fixed_seeds:
        # Home turned about joint 1 toward the target's azimuth around the base: the cheapest
        # escape from the far-left/right stalls of a solve started at home.
        base_xy = prob.configuration.data.xpos[
            mujoco.mj_name2id(prob.model, mujoco.mjtObj.mjOBJ_BODY, "panda_link0")
        ][:2]
        d = T_target[:2, 3] - base_xy
        yaw = float(np.arctan2(d[1], d[0]))
        for k in (0, 1, 2, 7):
            base = idx.q_home if k == 0 else np.asarray(_FIXED_SEEDS[k])
            s = base.copy()
            s[0] = yaw
            seeds.append(s)
        seeds.extend(np.asarray(s, dtype=np.float64) for s in _FIXED_SEEDS)
    rng = np.random.default_rng(cfg.restart_seed)
    margin = 0.05 * (idx.arm_upper - idx.arm_lower)
    for _ in range(cfg.n_random_restarts):
        seeds.append(rng.uniform(idx.arm_lower + margin, idx.arm_upper - margin))
    return [np.clip(s, idx.arm_lower, idx.arm_upper) for s in seeds]


def solve_ik(
    model: mujoco.MjModel,
    T_world_tcp_target: np.ndarray,
    q_init: np.ndarray,
    cfg: IKConfig,
    finger_opening_m: float | None = None,
) -> IKResult:
    """Solves IK of the `tcp` site to a target pose, with restarts when an attempt stalls.

    Args:
        model: MuJoCo model with the Panda (naming contract of `mjcf/panda.xml`).
        T_world_tcp_target: (4, 4) target pose of the TCP in the world frame.
        q_init: (7,) arm joint positions to start from (rad); clipped into the joint limits.
        cfg: IK settings (collision geoms included).
        finger_opening_m: opening of each finger (m) assumed for collision avoidance; None takes
            `cfg.finger_opening_m`. Pass the actual opening when the hand holds an object.

    Returns:
        `IKResult`: the first converged attempt, or the best attempt (smallest error measured in
        tolerances) when none converged, with `success=False` and the reason.

    Raises:
        ValueError: if the target is not a finite rigid transform or `q_init` is not (7,) finite.
    """
    T_target = _check_pose(T_world_tcp_target, "T_world_tcp_target")
    q_init = np.asarray(q_init, dtype=np.float64)
    if q_init.shape != (7,) or not np.all(np.isfinite(q_init)):
        raise ValueError(f"q_init must be a finite (7,) arm configuration, got {q_init.shape}")
    finger_m = cfg.finger_opening_m if finger_opening_m is None else float(finger_opening_m)
    prob = _get_problem(model, cfg)
    prob.frame_task.set_target(mink.SE3.from_matrix(T_target))
    q, pos_err, rot_err, iters, reason, score = _attempt(prob, T_target, q_init, cfg, finger_m)
    total_iters = iters
    attempts = 1
    if reason != "converged":
        best = (score, q, pos_err, rot_err)
        for seed in _restart_seeds(prob, T_target, cfg):
            q_s, p_s, r_s, it_s, reason_s, score = _attempt(prob, T_target, seed, cfg, finger_m)
            total_iters += it_s
            attempts += 1
            if score < best[0]:
                best = (score, q_s, p_s, r_s)
            if reason_s == "converged":
                reason = "converged"
                break
        _, q, pos_err, rot_err = best
    success = reason == "converged"
    if not success:
        reason = (
            f"not converged after {attempts} attempt(s) (first: {reason}); best pos_err "
            f"{pos_err * 1e3:.1f} mm, rot_err {rot_err:.3f} rad"
        )
    return IKResult(q, success, pos_err, rot_err, total_iters, reason, attempts)


def iter_ik_solutions(
    model: mujoco.MjModel,
    T_world_tcp_target: np.ndarray,
    q_init: np.ndarray,
    cfg: IKConfig,
    finger_opening_m: float | None = None,
    distinct_rad: float = 0.3,
) -> Iterator[np.ndarray]:
    """Yields distinct converged IK solutions lazily: from q_init first, then the restart seeds.

    Used where the first solution is not enough, e.g. a pre-grasp pose from which the straight
    approach and lift must also be feasible; the caller stops consuming when satisfied.

    Args:
        model, T_world_tcp_target, q_init, cfg, finger_opening_m: as in `solve_ik`.
        distinct_rad: solutions closer than this (max abs joint difference) to an earlier one are
            skipped.

    Yields:
        (7,) arm configurations (rad), within the joint limits.
    """
    T_target = _check_pose(T_world_tcp_target, "T_world_tcp_target")
    q_init = np.asarray(q_init, dtype=np.float64)
    if q_init.shape != (7,) or not np.all(np.isfinite(q_init)):
        raise ValueError(f"q_init must be a finite (7,) arm configuration, got {q_init.shape}")
    finger_m = cfg.finger_opening_m if finger_opening_m is None else float(finger_opening_m)
    prob = _get_problem(model, cfg)
    found: list[np.ndarray] = []
    for seed in [q_init, *_restart_seeds(prob, T_target, cfg)]:
        # Set the target every time: the caller may have solved other targets in between.
        prob.frame_task.set_target(mink.SE3.from_matrix(T_target))
        q, _, _, _, reason, _ = _attempt(prob, T_target, seed, cfg, finger_m)
        if reason == "converged" and all(np.max(np.abs(q - k)) > distinct_rad for k in found):
            found.append(q)
            yield q


def ik_config_for_scene(scene: Any, **overrides: Any) -> IKConfig:
    """IKConfig with collision avoidance between the hand/fingers and table, rack and shelf.

    Args:
        scene: an `envs.scene.Scene` (uses `model`, `table_geoms`, `rack_geoms`, `shelf_geoms`).
        **overrides: other IKConfig fields.
    """
    env = []
    for name in ("table_geoms", "rack_geoms", "shelf_geoms"):
        env.extend(int(g) for g in getattr(scene, name, ()) or ())
    return IKConfig(
        robot_collision_geoms=hand_geom_ids(scene.model),
        env_collision_geoms=tuple(sorted(set(env))),
        **overrides,
    )


# ----------------------------------------------------------------------------------------------
# Trajectories
# ----------------------------------------------------------------------------------------------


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
    """IK along a straight TCP line, warm-starting each waypoint from the previous one.

    Args:
        model: the model.
        q_start: (7,) arm q at the start of the line (rad).
        T_world_tcp_start, T_world_tcp_goal: (4, 4) ends of the line.
        cfg: IK settings; restarts are disabled along the line (a restart would jump).
        step_m, step_rad: waypoint spacing in translation (m) and rotation (rad).
        max_joint_jump_rad: largest allowed joint change between consecutive waypoints.
        finger_opening_m: finger opening for collision avoidance (see `solve_ik`).

    Returns:
        `CartesianPath`.
    """
    dist_m, dist_rad = pose_error(T_world_tcp_start, T_world_tcp_goal)
    n = int(max(2, np.ceil(max(dist_m / step_m, dist_rad / step_rad)) + 1))
    poses = interpolate_poses(T_world_tcp_start, T_world_tcp_goal, n)
    cfg_line = cfg.without_restarts()
    knots = [np.asarray(q_start, dtype=np.float64)]
    iters = 0
    for T in poses[1:]:
        res = solve_ik(model, T, knots[-1], cfg_line, finger_opening_m)
        iters += res.iters
        if not res.success:
            return CartesianPath(np.array(knots), False, "ik", iters)
        if np.max(np.abs(res.q - knots[-1])) > max_joint_jump_rad:
            return CartesianPath(np.array(knots), False, "discontinuous", iters)
        knots.append(res.q)
    return CartesianPath(np.array(knots), True, "ok", iters)


# ----------------------------------------------------------------------------------------------
# Execution in physics
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class MotionConfig:
    """Settings of the motion routine.

    Attributes:
        ik: IK settings (use `ik_config_for_scene` to add collision avoidance).
        pregrasp_offset_m: pre-grasp distance back along the grasp approach axis (tcp z);
            0.10 m as in the reference.
        lift_height_m: straight lift after grasping (m, world z).
        preplace_offset_world: (3,) offset of the pre-place pose from the place pose (m, world);
            the hand moves in a straight line from there into the place pose.
        retreat_offset_m: retreat after opening, back along the place approach axis (tcp z).
        speed_scale: fraction of the joint speed limits used at peak for free moves.
        line_speed_scale: the same for straight-line (approach/lift/place) moves.
        settle_max_s: at most this long after a trajectory for the arm to reach its goal.
        settle_tol_rad: joint error counted as arrived.
        track_tol_rad: joint error after settling above which the phase fails (blocked arm).
        gripper_max_s: longest gripper open/close phase (s).
        gripper_still_mps: finger speed below which the fingers count as stopped.
        empty_close_m: a finger opening (each finger) below this after closing = nothing grasped.
        release_extra_m: at the place, each finger opens by this much beyond its grasp opening
            (not fully), so that it does not push into nearby rack or shelf geometry.
        in_hand_tol_m: the object counts as held when within this distance of a finger pad.
        n_entry_candidates: pre-grasp / pre-place IK solutions tried so that the straight lines
            that follow (approach and lift; place and retreat) are feasible from one of them.
        log_hz: rate of the trajectory log.
        release_when_blocked: when the straight place line is blocked (the held object met the
            fixture before the place pose), stop there, open and retreat instead of failing
            (`place` then returns reason "place_blocked_released"); the caller's place check
            decides whether the object ended where it should.
    """

    ik: IKConfig = dataclasses.field(default_factory=IKConfig)
    pregrasp_offset_m: float = 0.10
    lift_height_m: float = 0.15
    preplace_offset_world: tuple[float, float, float] = (0.0, 0.0, 0.10)
    retreat_offset_m: float = 0.08
    speed_scale: float = 0.6
    line_speed_scale: float = 0.3
    settle_max_s: float = 0.5
    settle_tol_rad: float = 0.01
    track_tol_rad: float = 0.05
    gripper_max_s: float = 1.0
    gripper_still_mps: float = 2e-3
    empty_close_m: float = 0.002
    release_extra_m: float = 0.015
    n_entry_candidates: int = 4
    in_hand_tol_m: float = 0.002
    log_hz: float = 50.0
    release_when_blocked: bool = False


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
        self.T_world_obj.append(_object_pose(scene))
        self.T_world_tcp.append(_site_T(d, idx.tcp_site))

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


def _object_pose(scene: Any) -> np.ndarray:
    if not getattr(scene, "has_object", True):
        return np.full((4, 4), np.nan)
    return scene_lib.get_object_pose(scene)


class Executor:
    """Mutable execution context of one episode: scene, indices, log and time accounting."""

    def __init__(self, scene: Any, cfg: MotionConfig, log: TrajectoryLog | None = None):
        self.scene = scene
        self.cfg = cfg
        self.idx = robot_index(scene.model)
        self.vmax = velocity_limits(scene.model, cfg.ik)
        self.log = log if log is not None else TrajectoryLog(cfg.log_hz)
        self.gripper_ctrl = float(scene.data.ctrl[self.idx.gripper_ctrl])
        self.ik_s = 0.0
        self.ik_cpu_s = 0.0
        self.physics_s = 0.0
        self.physics_cpu_s = 0.0
        self.physics_steps = 0
        self.ik_iters = 0

    # -- state ----------------------------------------------------------------------------------
    def q_arm(self) -> np.ndarray:
        return self.scene.data.qpos[self.idx.arm_qpos].copy()

    def finger_opening(self) -> float:
        """Current opening of each finger (m), the mean of the two slides."""
        return float(np.mean(self.scene.data.qpos[self.idx.finger_qpos]))

    def T_world_tcp(self) -> np.ndarray:
        return _site_T(self.scene.data, self.idx.tcp_site)

    # -- primitives -----------------------------------------------------------------------------
    def ik(self, T: np.ndarray, q_init: np.ndarray, cfg: IKConfig | None = None) -> IKResult:
        t0, c0 = time.perf_counter(), time.process_time()
        res = solve_ik(self.scene.model, T, q_init, cfg or self.cfg.ik, self.finger_opening())
        self.ik_s += time.perf_counter() - t0
        self.ik_cpu_s += time.process_time() - c0
        self.ik_iters += res.iters
        return res

    def line(self, T_goal: np.ndarray) -> CartesianPath:
        t0, c0 = time.perf_counter(), time.process_time()
        # Start the line from the commanded pose of the current joint state.
        q0 = self.q_arm()
        f = self.finger_opening()
        path = plan_cartesian_line(
            self.scene.model,
            q0,
            tcp_pose(self.scene.model, q0, f),
            T_goal,
            self.cfg.ik,
            finger_opening_m=f,
        )
        self.ik_s += time.perf_counter() - t0
        self.ik_cpu_s += time.process_time() - c0
        self.ik_iters += path.iters
        return path

    def plan_entry(
        self, T_start: np.ndarray, T_line_goals: Sequence[np.ndarray], finger_m: float
    ) -> tuple[np.ndarray | None, list[CartesianPath], int]:
        """`plan_entry` from the current arm configuration with this executor's settings.

        Returns:
            (q_start, paths, n_ok) as `plan_entry`.
        """
        t0, c0 = time.perf_counter(), time.process_time()
        q_start, paths, n_ok, iters = plan_entry(
            self.scene.model, T_start, T_line_goals, self.q_arm(), self.cfg.ik, finger_m,
            self.cfg.n_entry_candidates)
        self.ik_iters += iters
        self.ik_s += time.perf_counter() - t0
        self.ik_cpu_s += time.process_time() - c0
        return q_start, paths, n_ok

    def _step(self, q_cmd: np.ndarray) -> None:
        d = self.scene.data
        d.ctrl[self.idx.arm_ctrl] = q_cmd
        d.ctrl[self.idx.gripper_ctrl] = self.gripper_ctrl
        t0, c0 = time.perf_counter(), time.process_time()
        mujoco.mj_step(self.scene.model, d)
        self.physics_s += time.perf_counter() - t0
        self.physics_cpu_s += time.process_time() - c0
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


class PhaseResult(NamedTuple):
    """Outcome of one motion phase: success, and the named failure reason ("" on success)."""

    success: bool
    reason: str


_OK = PhaseResult(True, "")


def plan_entry(
    model: mujoco.MjModel,
    T_start: np.ndarray,
    T_line_goals: Sequence[np.ndarray],
    q_from: np.ndarray,
    ik_cfg: IKConfig,
    finger_m: float,
    n_candidates: int,
) -> tuple[np.ndarray | None, list[CartesianPath], int, int]:
    """Finds an IK solution of T_start from which straight lines through T_line_goals work.

    Tries up to `n_candidates` distinct IK solutions of T_start (`iter_ik_solutions` from
    q_from first) and plans the lines from each in turn. The motion routines (`grasp`, `place`)
    and the policy's candidate selection both use it, so a selected candidate is one whose motion
    execution will find.

    Returns:
        (q_start, paths, n_ok, ik_iters): q_start None when T_start has no IK solution; paths
        the line plans of the best start; n_ok the number of lines that succeeded for it
        (== len(T_line_goals) on success); ik_iters the IK steps spent on lines.
    """
    cands = itertools.islice(iter_ik_solutions(model, T_start, q_from, ik_cfg, finger_m),
                             n_candidates)
    best: tuple[np.ndarray | None, list[CartesianPath], int] = (None, [], -1)
    iters = 0
    for q_start in cands:
        paths: list[CartesianPath] = []
        q, T = q_start, tcp_pose(model, q_start, finger_m)
        for T_goal in T_line_goals:
            path = plan_cartesian_line(model, q, T, T_goal, ik_cfg, finger_opening_m=finger_m)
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


def _offset_along_z(T: np.ndarray, dist_m: float) -> np.ndarray:
    """T moved by dist_m along its own z axis (negative = back along the approach)."""
    out = T.copy()
    out[:3, 3] = T[:3, 3] + dist_m * T[:3, 2]
    return out


def grasp_waypoints(T_world_tcp_grasp: np.ndarray, cfg: MotionConfig
                    ) -> tuple[np.ndarray, list[np.ndarray]]:
    """(pre-grasp pose, [grasp pose, lifted pose]) of `grasp`'s motion: the pre-grasp
    `cfg.pregrasp_offset_m` back along the approach (tcp z), the lift `cfg.lift_height_m` up."""
    T_grasp = np.asarray(T_world_tcp_grasp, np.float64)
    T_lifted = T_grasp.copy()
    T_lifted[2, 3] += cfg.lift_height_m
    return _offset_along_z(T_grasp, -cfg.pregrasp_offset_m), [T_grasp, T_lifted]


def place_waypoints(T_world_tcp_place: np.ndarray, cfg: MotionConfig,
                    preplace_offset_world: np.ndarray | None = None
                    ) -> tuple[np.ndarray, list[np.ndarray]]:
    """(pre-place pose, [place pose, retreat pose]) of `place`'s motion: the pre-place offset
    in the world (default `cfg.preplace_offset_world`), the retreat `cfg.retreat_offset_m` back
    along tcp z."""
    T_place = np.asarray(T_world_tcp_place, np.float64)
    off = np.asarray(
        cfg.preplace_offset_world if preplace_offset_world is None else preplace_offset_world
    )
    T_pre = T_place.copy()
    T_pre[:3, 3] += off
    return T_pre, [T_place, _offset_along_z(T_place, -cfg.retreat_offset_m)]


def move_line(ex: Executor, T_world_tcp: np.ndarray, reason: str) -> PhaseResult:
    """Straight TCP line from the current pose to T_world_tcp. Fails with `reason`."""
    path = ex.line(T_world_tcp)
    if not path.success:
        return PhaseResult(False, reason)
    err = ex.move_joints(path.q_knots[1:], ex.cfg.line_speed_scale)
    if err > ex.cfg.track_tol_rad:
        return PhaseResult(False, reason.replace("ik_", "") + "_blocked")
    return _OK


def grasp(ex: Executor, T_world_tcp_grasp: np.ndarray,
          preclose_m: float | None = None) -> PhaseResult:
    """Open, go to the pre-grasp pose, approach in a straight line, close, release the hold.

    Args:
        ex: executor.
        T_world_tcp_grasp: (4, 4) grasp pose of the TCP.
        preclose_m: if given, a two-stage close: first to this opening per finger (e.g. the
            grasped feature's half-width plus a few mm), then fully (the 70 N squeeze). Closing
            at once from fully open can make the pads tunnel through a thin (3-6 mm) rim.

    Failure reasons: "ik_pregrasp", "pregrasp_blocked", "ik_grasp", "ik_lift" (the lift that
    follows would have no straight path), "grasp_blocked", "grasp_empty" (the fingers closed
    fully).
    """
    T_grasp = _check_pose(T_world_tcp_grasp, "T_world_tcp_grasp")
    ex.gripper_ctrl = GRIPPER_OPEN_M
    T_pre, (_, T_lifted) = grasp_waypoints(T_grasp, ex.cfg)
    # Choose a pre-grasp configuration from which the approach and the lift are both feasible.
    q_pre, paths, n_ok = ex.plan_entry(T_pre, [T_grasp, T_lifted], GRIPPER_OPEN_M)
    if q_pre is None:
        return PhaseResult(False, "ik_pregrasp")
    if n_ok == 0:
        return PhaseResult(False, "ik_grasp")
    if n_ok == 1:
        return PhaseResult(False, "ik_lift")
    if ex.move_joints(q_pre, ex.cfg.speed_scale) > ex.cfg.track_tol_rad:
        return PhaseResult(False, "pregrasp_blocked")
    if ex.move_joints(paths[0].q_knots[1:], ex.cfg.line_speed_scale) > ex.cfg.track_tol_rad:
        return PhaseResult(False, "grasp_blocked")
    if preclose_m is not None:
        ex.gripper(min(GRIPPER_OPEN_M, preclose_m))
    q_f = ex.gripper(0.0)
    if np.max(q_f) < ex.cfg.empty_close_m:
        return PhaseResult(False, "grasp_empty")
    scene_lib.hold_object(ex.scene, False)
    return _OK


def lift(ex: Executor, height_m: float | None = None) -> PhaseResult:
    """Straight lift of the TCP along world +z; checks that the object came along.

    Failure reasons: "ik_lift", "lift_blocked", "lift_dropped" (no object near a pad).
    """
    h = ex.cfg.lift_height_m if height_m is None else height_m
    T_up = ex.T_world_tcp()
    T_up[:3, 3] += np.array([0.0, 0.0, h])
    r = move_line(ex, T_up, "ik_lift")
    if not r.success:
        return r
    if getattr(ex.scene, "object_geoms", None) and not ex.object_in_hand():
        return PhaseResult(False, "lift_dropped")
    return _OK


def place(
    ex: Executor,
    T_world_tcp_place: np.ndarray,
    preplace_offset_world: np.ndarray | None = None,
) -> PhaseResult:
    """Go to the pre-place pose, straight line into the place pose, open, retreat.

    Args:
        ex: executor.
        T_world_tcp_place: (4, 4) TCP pose at which the object is where the task wants it.
        preplace_offset_world: (3,) pre-place offset from the place pose (m, world); defaults to
            `cfg.preplace_offset_world`.

    Failure reasons: "ik_preplace", "preplace_blocked", "ik_place", "place_blocked",
    "ik_retreat", "retreat_blocked"; with `cfg.release_when_blocked`, a blocked place line gives
    "place_blocked_released" (opened where it stopped, retreated) instead of "place_blocked".
    """
    T_place = _check_pose(T_world_tcp_place, "T_world_tcp_place")
    T_pre, (_, T_retreat) = place_waypoints(T_place, ex.cfg, preplace_offset_world)
    q_pre, paths, n_ok = ex.plan_entry(T_pre, [T_place, T_retreat], ex.finger_opening())
    if q_pre is None:
        return PhaseResult(False, "ik_preplace")
    if n_ok == 0:
        return PhaseResult(False, "ik_place")
    if n_ok == 1:
        return PhaseResult(False, "ik_retreat")
    if ex.move_joints(q_pre, ex.cfg.speed_scale) > ex.cfg.track_tol_rad:
        return PhaseResult(False, "preplace_blocked")
    blocked = (ex.move_joints(paths[0].q_knots[1:], ex.cfg.line_speed_scale)
               > ex.cfg.track_tol_rad)
    if blocked and not ex.cfg.release_when_blocked:
        return PhaseResult(False, "place_blocked")
    if blocked:  # hold the arm where it stopped instead of pressing on towards the goal
        ex.scene.data.ctrl[ex.idx.arm_ctrl] = ex.q_arm()
    ex.gripper(min(GRIPPER_OPEN_M, ex.finger_opening() + ex.cfg.release_extra_m))
    r = move_line(ex, _offset_along_z(ex.T_world_tcp(), -ex.cfg.retreat_offset_m), "ik_retreat")
    return PhaseResult(False, "place_blocked_released") if blocked and r.success else r


class MotionResult(NamedTuple):
    """Outcome of `execute_pick_place`.

    Attributes:
        success: every phase completed.
        reason: "" on success, else the failing phase's reason.
        phase: the last phase attempted ("grasp", "lift", "place", "done").
        log: trajectory log arrays (see `TrajectoryLog.arrays`).
        timing: wall seconds spent in IK ("ik_s") and physics ("physics_s"), the same in process
            CPU time ("ik_cpu_s", "physics_cpu_s"), "wall_s", "physics_steps", "ik_iters" (IK
            steps of the straight lines), "sim_s".
    """

    success: bool
    reason: str
    phase: str
    log: dict[str, np.ndarray]
    timing: dict[str, float]


def execute_pick_place(
    scene: Any,
    T_world_tcp_grasp: np.ndarray,
    T_world_tcp_place: np.ndarray,
    cfg: MotionConfig,
    preplace_offset_world: np.ndarray | None = None,
) -> MotionResult:
    """Grasps, lifts, transports and places the scene's object with C MuJoCo physics.

    Args:
        scene: an `envs.scene.Scene` (model, data, object_geoms; hold_object) in its reset state,
            the object held in place.
        T_world_tcp_grasp: (4, 4) grasp pose of the TCP.
        T_world_tcp_place: (4, 4) TCP pose at the place (the caller computes
            T_world_obj_place @ inv(T_world_obj_grasp) @ T_world_tcp_grasp).
        cfg: motion settings.
        preplace_offset_world: optional (3,) pre-place offset (m, world) overriding the config.

    Returns:
        `MotionResult`. Never hangs: every phase has a bounded number of physics steps.
    """
    t_wall = time.perf_counter()
    ex = Executor(scene, cfg)
    sim_t0 = float(scene.data.time)
    ex.log.next_t = sim_t0
    phase = "grasp"
    r = grasp(ex, T_world_tcp_grasp)
    if r.success:
        phase = "lift"
        r = lift(ex)
    if r.success:
        phase = "place"
        r = place(ex, T_world_tcp_place, preplace_offset_world)
    if r.success:
        phase = "done"
    timing = {
        "ik_s": ex.ik_s,
        "physics_s": ex.physics_s,
        "ik_cpu_s": ex.ik_cpu_s,
        "physics_cpu_s": ex.physics_cpu_s,
        "physics_steps": float(ex.physics_steps),
        "ik_iters": float(ex.ik_iters),
        "sim_s": float(scene.data.time) - sim_t0,
        "wall_s": time.perf_counter() - t_wall,
    }
    return MotionResult(r.success, r.reason, phase, ex.log.arrays(), timing)
