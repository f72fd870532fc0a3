"""Pick-and-place motions of the Panda: grasp, lift, place, and the whole `execute_pick_place`.

Each phase plans with IK (`envs/ik.py`) and straight TCP lines (`envs/trajectory.py`), then runs
on an `envs.executor.Executor` in C MuJoCo physics. Each phase has a bounded number of physics
steps and a named failure reason (`PhaseResult.reason`). `grasp_waypoints` and `place_waypoints`
give the poses a phase moves through, so that candidate selection can plan exactly what execution
will do.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np

from envs import scene as scene_lib
from envs.executor import Executor
from envs.ik import IKConfig
from envs.robot_model import GRIPPER_OPEN_M, check_pose
from envs.timing import Stopwatch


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


class PhaseResult(NamedTuple):
    """Outcome of one motion phase: success, the named failure reason ("" on success) and, for
    a place with retries, each retry's (approach name, outcome) in order (`place`)."""

    success: bool
    reason: str
    attempts: tuple[tuple[str, str], ...] = ()


_OK = PhaseResult(True, "")


def offset_along_z(T: np.ndarray, dist_m: float) -> np.ndarray:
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
    return offset_along_z(T_grasp, -cfg.pregrasp_offset_m), [T_grasp, T_lifted]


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
    return T_pre, [T_place, offset_along_z(T_place, -cfg.retreat_offset_m)]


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
    T_grasp = check_pose(T_world_tcp_grasp, "T_world_tcp_grasp")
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


def _entry_failure(n_ok: int, q_pre: np.ndarray | None) -> str:
    """The failure name of a place's `plan_entry` ("" when the pre-place pose and both lines,
    place and retreat, are feasible)."""
    if q_pre is None:
        return "ik_preplace"
    return "ik_place" if n_ok == 0 else "ik_retreat" if n_ok == 1 else ""


def _hold_arm(ex: Executor) -> None:
    """Command the arm to where it is: it stops pressing towards a goal it could not reach."""
    ex.scene.data.ctrl[ex.idx.arm_ctrl] = ex.q_arm()


def _line_blocked(ex: Executor, path) -> bool:
    """Runs a planned straight line; True when the arm stopped short (tracking error)."""
    return ex.move_joints(path.q_knots[1:], ex.cfg.line_speed_scale) > ex.cfg.track_tol_rad


def _retry(ex: Executor, T_place: np.ndarray, T_retreat: np.ndarray, T_pre: np.ndarray,
           offset_world: np.ndarray) -> tuple[bool, np.ndarray, str]:
    """After a blocked place line: plan the approach from `T_place + offset_world`, and if it is
    feasible back out along the blocked line to its pre-place pose `T_pre`, move to the new
    pre-place pose and run the new line. Returns (still blocked, the pre-place pose now in use,
    outcome): "placed", "place_blocked", "ik" (infeasible: nothing moved), "ik_backoff" /
    "backoff_blocked" / "preplace_blocked" (the arm stopped on the way; the caller releases)."""
    T_new = T_place.copy()
    T_new[:3, 3] += offset_world
    q_new, paths, n_ok = ex.plan_entry(T_new, [T_place, T_retreat], ex.finger_opening())
    if _entry_failure(n_ok, q_new):
        return True, T_pre, "ik"
    _hold_arm(ex)
    r = move_line(ex, T_pre, "ik_backoff")
    if not r.success:
        return True, T_pre, r.reason
    if ex.move_joints(q_new, ex.cfg.speed_scale) > ex.cfg.track_tol_rad:
        return True, T_new, "preplace_blocked"
    blocked = _line_blocked(ex, paths[0])
    return blocked, T_new, "place_blocked" if blocked else "placed"


def place(
    ex: Executor,
    T_world_tcp_place: np.ndarray,
    preplace_offset_world: np.ndarray | None = None,
    retries: Sequence[tuple[str, np.ndarray]] = (),
) -> PhaseResult:
    """Go to the pre-place pose, straight line into the place pose, open, retreat.

    Args:
        ex: executor.
        T_world_tcp_place: (4, 4) TCP pose at which the object is where the task wants it.
        preplace_offset_world: (3,) pre-place offset from the place pose (m, world); defaults to
            `cfg.preplace_offset_world`.
        retries: (name, (3,) pre-place offset) pairs, e.g. a task's `Task.retry_approaches`:
            when the place line is blocked (the held object met the fixture before the place
            pose), back out along it and come in again from each of these pre-place offsets in
            turn, until a line reaches the place pose. Each one tried is reported in
            `PhaseResult.attempts` with its outcome (see `_retry`); one that is infeasible
            moves nothing. Empty: no retry (the behaviour before retries existed).

    Failure reasons: "ik_preplace", "preplace_blocked", "ik_place", "place_blocked",
    "ik_retreat", "retreat_blocked"; with `cfg.release_when_blocked`, a place line still blocked
    after the retries gives "place_blocked_released" (opened where it stopped, retreated)
    instead of "place_blocked".
    """
    T_place = check_pose(T_world_tcp_place, "T_world_tcp_place")
    T_pre, (_, T_retreat) = place_waypoints(T_place, ex.cfg, preplace_offset_world)
    q_pre, paths, n_ok = ex.plan_entry(T_pre, [T_place, T_retreat], ex.finger_opening())
    fail = _entry_failure(n_ok, q_pre)
    if fail:
        return PhaseResult(False, fail)
    if ex.move_joints(q_pre, ex.cfg.speed_scale) > ex.cfg.track_tol_rad:
        return PhaseResult(False, "preplace_blocked")
    blocked = _line_blocked(ex, paths[0])
    attempts = []
    for name, off in retries:
        if not blocked:
            break
        blocked, T_pre, outcome = _retry(ex, T_place, T_retreat, T_pre, np.asarray(off))
        attempts.append((str(name), outcome))
        if outcome not in ("ik", "place_blocked"):
            break  # placed, or stopped on the way back or to the new start: release there
    attempts = tuple(attempts)
    if blocked and not ex.cfg.release_when_blocked:
        return PhaseResult(False, "place_blocked", attempts)
    if blocked:
        _hold_arm(ex)
    ex.gripper(min(GRIPPER_OPEN_M, ex.finger_opening() + ex.cfg.release_extra_m))
    r = move_line(ex, offset_along_z(ex.T_world_tcp(), -ex.cfg.retreat_offset_m), "ik_retreat")
    if blocked and r.success:
        return PhaseResult(False, "place_blocked_released", attempts)
    return PhaseResult(r.success, r.reason, attempts)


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
    watch = Stopwatch()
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
        "wall_s": watch.elapsed(),
    }
    return MotionResult(r.success, r.reason, phase, ex.log.arrays(), timing)
