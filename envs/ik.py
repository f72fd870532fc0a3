"""IK of the Panda TCP with mink: lists of tasks and limits, iterated to convergence, restarts.

The IK is composed as mink composes it: a list of tasks and a list of limits, each built and
configured on its own, handed to an `IKSolver` built once per model and held by the caller (the
`envs.executor.Executor` holds one per episode). The default lists (`default_tasks`,
`default_limits`, from an `IKConfig`) are
  - a FrameTask on the `tcp` site (position and orientation), whose target each solve sets,
  - a low-weight PostureTask toward the `home` keyframe (nullspace regularisation, faded out
    near the goal),
  - ConfigurationLimit, VelocityLimit (datasheet joint speeds) and, when the config names hand
    and environment geoms, a CollisionAvoidanceLimit between them;
every non-arm DoF (fingers, object free joints) is frozen by a DofFreezingTask equality
(`arm_only_constraints`). A solve iterates mink's differential IK from `q_init` until the TCP error
is within tolerance; when an attempt stalls (against a joint limit, in a local minimum) it
restarts from a small deterministic set of diverse seeds and then seeded random configurations,
keeping the best. A converged pose is re-checked for penetration against the pairs of every
CollisionAvoidanceLimit in the list (the limit itself is linearised).

    solver = IKSolver(model, cfg)                                    # the default lists
    solver = IKSolver(model, cfg, tasks=default_tasks(model, cfg) + [my_task],
                      limits=[lim for lim in default_limits(model, cfg) if ...])
    res = solver.solve(T_world_tcp, q_init)

`solve_ik(model, T, q_init, cfg)` (and `plan_cartesian_line`, `plan_entry` in envs/trajectory.py)
are the model-keyed conveniences for a one-off call: each builds an `IKSolver` (default lists)
for that call (about 1.7 ms) and keeps nothing; there is no module-level state. The selection,
the expert and the executor hold their solvers.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Iterator, Sequence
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
# every restart round is home rotated about joint 1 toward the target (`IKSolver._restart_seeds`).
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
    """Settings of the IK: the iteration, and the costs and limits of the default lists.

    The fields from `position_cost` to `posture_cost`, `lm_damping` and `finger_opening_m` (the
    posture target) build `default_tasks`; `velocity_limits`, the collision geoms and the
    `collision_*` fields (with `dt`) build `default_limits`. An `IKSolver` given its own lists
    ignores them; the other fields steer every solve.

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
        posture_off_score: the faded tasks (by default the posture task) are switched off once
            the error is below this many tolerances, so that they do not bias the converged pose.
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
    """Result of `IKSolver.solve` (and `solve_ik`).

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


def default_tasks(model: mujoco.MjModel, cfg: IKConfig) -> list[mink.Task]:
    """[FrameTask on the `tcp` site, PostureTask toward `home`] with the config's costs.

    The posture task weighs the arm DoFs only (`cfg.posture_cost`); its target is the `home` arm
    q with each finger at `cfg.finger_opening_m` and everything else at `qpos0`.
    """
    idx = robot_index(model)
    frame = mink.FrameTask(
        TCP_SITE,
        "site",
        position_cost=cfg.position_cost,
        orientation_cost=cfg.orientation_cost,
        lm_damping=cfg.lm_damping,
    )
    cost = np.zeros(model.nv)
    cost[idx.arm_dof] = cfg.posture_cost
    posture = mink.PostureTask(model, cost=cost)
    posture.set_target(_home_qpos(model, cfg.finger_opening_m))
    return [frame, posture]


def default_limits(model: mujoco.MjModel, cfg: IKConfig) -> list[mink.Limit]:
    """[ConfigurationLimit, VelocityLimit, CollisionAvoidanceLimit (when the config names hand
    and environment geoms)] with the config's settings."""
    vmax = velocity_limits(model, cfg.velocity_limits)
    limits: list[mink.Limit] = [
        mink.ConfigurationLimit(model),
        mink.VelocityLimit(model, dict(zip(ARM_JOINTS, vmax, strict=True))),
    ]
    if cfg.robot_collision_geoms and cfg.env_collision_geoms:
        limits.append(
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
    return limits


def arm_only_constraints(model: mujoco.MjModel) -> list[mink.Task]:
    """[DofFreezingTask on every DoF that is not an arm joint] (none when there is no such DoF)."""
    arm = {int(d) for d in robot_index(model).arm_dof}
    frozen = sorted(set(range(model.nv)) - arm)
    return [mink.DofFreezingTask(model, frozen)] if frozen else []


def _home_qpos(model: mujoco.MjModel, finger_m: float) -> np.ndarray:
    idx = robot_index(model)
    q = model.qpos0.copy()
    q[idx.arm_qpos] = idx.q_home
    q[idx.finger_qpos] = finger_m
    return q


def _tcp_frame_task(tasks: Sequence[mink.Task]) -> mink.FrameTask:
    for t in tasks:
        if isinstance(t, mink.FrameTask) and t.frame_name == TCP_SITE and t.frame_type == "site":
            return t
    raise ValueError(
        f"the IK tasks must include a mink.FrameTask on the {TCP_SITE!r} site (the target of "
        "every solve); start from envs.ik.default_tasks(model, cfg) or add "
        f"mink.FrameTask({TCP_SITE!r}, 'site', position_cost=..., orientation_cost=...)"
    )


class _Attempt(NamedTuple):
    q: np.ndarray
    pos_err: float
    rot_err: float
    iters: int
    reason: str
    score: float  # error in tolerances (<= 1 converged), + 1e6 when converged into collision


class IKSolver:
    """IK of the TCP on one model: mink tasks and limits built once, solved many times.

    Holds mutable mink state (a Configuration, the task targets and costs), reset at the start
    of every attempt, so a result does not depend on what the solver solved before; share a
    solver between calls in one thread, not between threads.

    Args:
        model: a MuJoCo model with the Panda (naming contract of `mjcf/panda.xml`).
        cfg: iteration settings, and the settings of the default lists (None: `IKConfig()`).
        tasks: mink tasks; must include a FrameTask on the `tcp` site, whose target each solve
            sets and whose error decides convergence. None: `default_tasks(model, cfg)`.
        limits: mink limits. None: `default_limits(model, cfg)`.
        fade_out: tasks of `tasks` switched off (cost 0) once the error is below
            `cfg.posture_off_score` tolerances and restored at each attempt: they shape the path
            and the choice among solutions, not the accuracy of the converged pose; "on" is each
            task's cost when the solver is built. None: every mink.PostureTask in `tasks`.
        constraints: mink equality tasks. None: `arm_only_constraints(model)` (only the arm moves).
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        cfg: IKConfig | None = None,
        tasks: Sequence[mink.Task] | None = None,
        limits: Sequence[mink.Limit] | None = None,
        fade_out: Sequence[mink.Task] | None = None,
        constraints: Sequence[mink.Task] | None = None,
    ):
        self.model = model
        self.cfg = IKConfig() if cfg is None else cfg
        self.idx = robot_index(model)
        self.tasks = list(default_tasks(model, self.cfg) if tasks is None else tasks)
        self.limits = list(default_limits(model, self.cfg) if limits is None else limits)
        self.constraints = list(arm_only_constraints(model) if constraints is None else constraints)
        self.target_task = _tcp_frame_task(self.tasks)
        if fade_out is None:
            fade_out = [t for t in self.tasks if isinstance(t, mink.PostureTask)]
        if any(all(f is not t for t in self.tasks) for f in fade_out):
            raise ValueError("every task in fade_out must be one of the solver's tasks")
        self._fade = [(t, t.cost.copy()) for t in fade_out]  # (task, its cost when on)
        self.collision_pairs = [
            p for lim in self.limits if isinstance(lim, mink.CollisionAvoidanceLimit)
            for p in lim.geom_id_pairs
        ]
        self.configuration = mink.Configuration(model)
        self._q_full_template = _home_qpos(model, self.cfg.finger_opening_m)
        self._check_data = mujoco.MjData(model)  # scratch data for collision checks

    def solve(
        self,
        T_world_tcp_target: np.ndarray,
        q_init: np.ndarray,
        finger_opening_m: float | None = None,
        restarts: bool = True,
    ) -> IKResult:
        """Solves IK of the `tcp` site to a target pose, with restarts when an attempt stalls.

        Args:
            T_world_tcp_target: (4, 4) target pose of the TCP in the world frame.
            q_init: (7,) arm joint positions to start from (rad); clipped into the joint limits.
            finger_opening_m: opening of each finger (m) assumed for collision avoidance; None
                takes `cfg.finger_opening_m`. Pass the actual opening when the hand holds an object.
            restarts: False: one attempt from `q_init` (as `cfg.without_restarts()`).

        Returns:
            `IKResult`: the first converged attempt, or the best attempt (smallest error measured
            in tolerances) when none converged, with `success=False` and the reason.

        Raises:
            ValueError: if the target is not a finite rigid transform or `q_init` is not (7,)
                finite.
        """
        T_target, q_init, finger_m = self._check(T_world_tcp_target, q_init, finger_opening_m)
        self.target_task.set_target(mink.SE3.from_matrix(T_target))
        first = self._attempt(T_target, q_init, finger_m)
        reason, best, total_iters, attempts = first.reason, first, first.iters, 1
        if reason != "converged":
            for seed in self._restart_seeds(T_target) if restarts else []:
                a = self._attempt(T_target, seed, finger_m)
                total_iters += a.iters
                attempts += 1
                if a.score < best.score:
                    best = a
                if a.reason == "converged":
                    reason = "converged"
                    break
        success = reason == "converged"
        if not success:
            reason = (
                f"not converged after {attempts} attempt(s) (first: {reason}); best pos_err "
                f"{best.pos_err * 1e3:.1f} mm, rot_err {best.rot_err:.3f} rad"
            )
        return IKResult(best.q, success, best.pos_err, best.rot_err, total_iters, reason, attempts)

    def solutions(
        self,
        T_world_tcp_target: np.ndarray,
        q_init: np.ndarray,
        finger_opening_m: float | None = None,
        distinct_rad: float = 0.3,
    ) -> Iterator[np.ndarray]:
        """Yields distinct converged IK solutions lazily: from q_init first, then the restart seeds.

        Used where the first solution is not enough, e.g. a pre-grasp pose from which the
        straight approach and lift must also be feasible; the caller stops consuming when
        satisfied, and may solve other targets with this solver in between.

        Args:
            T_world_tcp_target, q_init, finger_opening_m: as in `solve`.
            distinct_rad: solutions closer than this (max abs joint difference) to an earlier one
                are skipped.

        Yields:
            (7,) arm configurations (rad), within the joint limits.
        """
        T_target, q_init, finger_m = self._check(T_world_tcp_target, q_init, finger_opening_m)
        found: list[np.ndarray] = []
        for seed in [q_init, *self._restart_seeds(T_target)]:
            # Set the target every time: the caller may have solved other targets in between.
            self.target_task.set_target(mink.SE3.from_matrix(T_target))
            a = self._attempt(T_target, seed, finger_m)
            if a.reason == "converged" and all(np.max(np.abs(a.q - k)) > distinct_rad
                                               for k in found):
                found.append(a.q)
                yield a.q

    def _check(self, T, q_init, finger_opening_m) -> tuple[np.ndarray, np.ndarray, float]:
        T_target = check_pose(T, "T_world_tcp_target")
        q_init = np.asarray(q_init, dtype=np.float64)
        if q_init.shape != (7,) or not np.all(np.isfinite(q_init)):
            raise ValueError(f"q_init must be a finite (7,) arm configuration, got {q_init.shape}")
        f = self.cfg.finger_opening_m if finger_opening_m is None else float(finger_opening_m)
        return T_target, q_init, f

    def _set_faded(self, on: bool) -> None:
        for task, cost in self._fade:
            task.cost[:] = cost if on else 0.0 * cost

    def _attempt(self, T_target: np.ndarray, q0: np.ndarray, finger_m: float) -> _Attempt:
        """One IK attempt from q0; its best iterate."""
        cfg, conf, idx = self.cfg, self.configuration, self.idx
        q_full = self._q_full_template.copy()
        q_full[idx.arm_qpos] = np.clip(q0, idx.arm_lower, idx.arm_upper)
        q_full[idx.finger_qpos] = finger_m
        conf.update(q_full)
        self._set_faded(True)
        faded_on = True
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
                if self.collision_pairs and self._penetrates_more(q_full):
                    reason = "in_collision"
                    best = (1e6 + score, conf.data.qpos[idx.arm_qpos].copy(), pos_err, rot_err)
                else:
                    reason = "converged"
                break
            if faded_on and score < cfg.posture_off_score:
                # A posture pull biases the converged pose by ~mm; drop it for the final steps.
                self._set_faded(False)
                faded_on = False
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
                v = mink.solve_ik(conf, self.tasks, cfg.dt, cfg.solver, damping=cfg.damping,
                                  limits=self.limits, constraints=self.constraints)
            except mink.NoSolutionFound:
                reason = "qp_infeasible"
                break
            conf.integrate_inplace(v, cfg.dt)
        score_best, q_best, pos_best, rot_best = best
        q_best = np.clip(q_best, idx.arm_lower, idx.arm_upper)
        return _Attempt(q_best, pos_best, rot_best, it, reason, score_best)

    def _penetrates_more(self, q_full_start: np.ndarray, tol_m: float = 1e-3) -> bool:
        """Whether the current IK pose penetrates the environment deeper than the start did.

        A start already touching (e.g. fingers opened against a shelf wall) may stay as deep, no
        deeper.
        """
        d_now = _min_collision_distance(self.model, self.configuration.data, self.collision_pairs)
        if d_now >= -tol_m:
            return False
        data = self._check_data
        data.qpos[:] = q_full_start
        mujoco.mj_kinematics(self.model, data)
        d_start = _min_collision_distance(self.model, data, self.collision_pairs)
        return d_now < min(0.0, d_start) - tol_m

    def _restart_seeds(self, T_target: np.ndarray) -> list[np.ndarray]:
        cfg, idx = self.cfg, self.idx
        seeds: list[np.ndarray] = []
        if cfg.use_fixed_seeds:
            # Home turned about joint 1 toward the target's azimuth around the base: the cheapest
            # escape from the far-left/right stalls of a solve started at home.
            base_xy = self.configuration.data.xpos[
                mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "panda_link0")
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


def _min_collision_distance(model: mujoco.MjModel, data: mujoco.MjData, pairs) -> float:
    """Smallest distance (m) between the geom pairs in data (capped at 0.05 m)."""
    fromto = np.zeros(6)
    dmin = 0.05
    for g1, g2 in pairs:
        dmin = min(dmin, mujoco.mj_geomDistance(model, data, g1, g2, 0.05, fromto))
    return float(dmin)


# ----------------------------------------------------------------------------------------------
# The model-keyed forms, for callers that hold no solver
# ----------------------------------------------------------------------------------------------

def solve_ik(
    model: mujoco.MjModel,
    T_world_tcp_target: np.ndarray,
    q_init: np.ndarray,
    cfg: IKConfig,
    finger_opening_m: float | None = None,
) -> IKResult:
    """`IKSolver(model, cfg).solve`: the default task and limit lists, built for this one call
    (about 1.7 ms; code that solves repeatedly holds an `IKSolver`, as the selection, the
    expert and the executor do). No state is kept between calls.

    Restarts follow `cfg` (`cfg.without_restarts()` for one attempt).
    """
    return IKSolver(model, cfg).solve(T_world_tcp_target, q_init, finger_opening_m)


def ik_config_for_scene(
    scene: Any, env_geoms: Iterable[int] | None = None, **overrides: Any
) -> IKConfig:
    """IKConfig with collision avoidance between the hand/fingers and the scene's static geoms.

    Args:
        scene: an `envs.scene.Scene` (uses `model`, and `env_geoms` when `env_geoms` is None).
        env_geoms: geom ids the hand and fingers keep away from; None takes the scene's
            `env_geoms` (the table and every fixture placed, whatever the fixtures are).
        **overrides: other IKConfig fields.
    """
    if env_geoms is None:
        env_geoms = scene.env_geoms
    return IKConfig(
        robot_collision_geoms=hand_geom_ids(scene.model),
        env_collision_geoms=tuple(sorted({int(g) for g in env_geoms})),
        **overrides,
    )
