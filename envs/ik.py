"""IK of the Panda TCP with mink: differential IK iterated to convergence, with restarts.

`solve_ik` iterates mink's differential IK to convergence on the `tcp` site:
  - a FrameTask on the `tcp` site (position and orientation),
  - a low-weight PostureTask toward the `home` keyframe (nullspace regularisation),
  - ConfigurationLimit, VelocityLimit (datasheet joint speeds) and an optional
    CollisionAvoidanceLimit between the hand/finger geoms and the environment geoms,
  - every non-arm DoF (fingers, object free joints) frozen by a DofFreezingTask equality.
When an attempt stalls (against a joint limit, in a local minimum) it restarts from a small
deterministic set of diverse seeds and then seeded random configurations, keeping the best.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Iterator
from typing import Any, NamedTuple

import mink
import mujoco
import numpy as np

from envs.robot_model import (
    ARM_JOINTS,
    GRIPPER_OPEN_M,
    HOME_Q,
    TCP_SITE,
    check_pose,
    hand_geom_ids,
    robot_index,
    rotation_angle,
    velocity_limits,
)

# Deterministic restart seeds (arm q, radians): diverse elbow/shoulder postures. The first seed of
# every restart round is home rotated about joint 1 toward the target (see `_restart_seeds`).
_FIXED_SEEDS = (
    HOME_Q,
    (0.0, 0.3, 0.0, -1.8, 0.0, 2.1, 0.785),  # reaching forward and low
    (0.0, -0.3, 0.0, -2.6, 0.0, 2.4, 0.785),  # tucked, hand low near the base
    (1.2, -0.4, 0.0, -2.0, 0.0, 1.6, 0.785),  # left
    (-1.2, -0.4, 0.0, -2.0, 0.0, 1.6, 0.785),  # right
    (0.0, -0.5, 0.0, -2.0, 1.571, 1.571, 0.0),  # wrist rolled (side grasps)
    (0.0, -0.5, 0.0, -2.0, -1.571, 1.571, 0.0),
    (0.0, 0.3, 0.0, -2.2, 0.0, 3.6, 0.785),  # hand pointing forward, low (side grasps along +x)
    (0.0, -0.6, 0.0, -2.8, 0.0, 3.3, 0.785),  # hand pointing forward, high
)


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
        vmax = velocity_limits(model, cfg.velocity_limits)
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
        rot_err = rotation_angle(T_target[:3, :3].T @ R)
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
    T_target = check_pose(T_world_tcp_target, "T_world_tcp_target")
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
    T_target = check_pose(T_world_tcp_target, "T_world_tcp_target")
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


# The scene fields whose geoms `ik_config_for_scene` keeps the hand away from when the caller
# passes none: the table and every fixture the scene may hold (today's behaviour, kept for the
# callers that pass nothing; a caller that knows its task passes the geoms instead).
SCENE_ENV_GEOM_FIELDS = ("table_geoms", "rack_geoms", "shelf_geoms")


def ik_config_for_scene(
    scene: Any, env_geoms: Iterable[int] | None = None, **overrides: Any
) -> IKConfig:
    """IKConfig with collision avoidance between the hand/fingers and the scene's static geoms.

    Args:
        scene: an `envs.scene.Scene` (uses `model`, and the fields of `SCENE_ENV_GEOM_FIELDS`
            when `env_geoms` is None).
        env_geoms: geom ids the hand and fingers keep away from (table and fixtures); None takes
            the union of the scene's `SCENE_ENV_GEOM_FIELDS` (table, rack and shelf).
        **overrides: other IKConfig fields.
    """
    if env_geoms is None:
        env_geoms = [g for name in SCENE_ENV_GEOM_FIELDS for g in getattr(scene, name, ()) or ()]
    return IKConfig(
        robot_collision_geoms=hand_geom_ids(scene.model),
        env_collision_geoms=tuple(sorted({int(g) for g in env_geoms})),
        **overrides,
    )
