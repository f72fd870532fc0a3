"""In-hand re-observation: after the lift, look at the held object again and correct the place.

The place is planned from the cloud seen before the grasp, assuming the object then moves rigidly
with the hand (T_world_tcp_place = T_rel @ T_world_tcp_grasp). It does not: closing and lifting
turn and shift it in the hand (results/in_hand_motion.md: mug 11.8 mm / 8.8 deg, bowl 37.2 mm /
28.4 deg on average, test seed 1). This stage, run by `pipeline.execute` between the grasp check
and the place when switched on (`EpisodeConfig.reobserve`, `experiments.evaluate --reobserve
on`), renders the four cameras again (`pipeline.observe`: depth, and segmentation by the
object's geom, so the gripper's and arm's pixels are not in the cloud; they only hide part of
the object), registers the in-hand cloud to the first cloud (`ndfjax.registration`, trimmed ICP
from several starts: the hand's own motion, and that turned by `start_angles_deg` about each TCP
axis through the TCP, since a rim-held mug pivots about the pads, while a local ICP would keep
its handle where it started; a turn away from the hand's own start must buy a proportionately
better fit, so that a bowl or bottle, which fits as well after any spin about its axis, keeps
the hand's), and re-aims the place for the object as it now sits in the hand:

    M                  the object's world motion between the views: cloud_after = M cloud_before
    T_world_obj_now    = M @ T_world_obj_before       (never needed: only M is used)
    T_world_tcp_place' = T_world_tcp_place @ inv(T_world_tcp_grasp) @ inv(M) @ T_world_tcp_now

so that the object reaches the same planned place pose (T_rel @ T_world_obj_before). When the
object did not move in the hand, M = T_world_tcp_now @ inv(T_world_tcp_grasp) and the place is
unchanged. When the corrected place cannot be planned from where the arm is (`envs.robot`
entry plan, as the place will), the next place starts of the solve (energy order, those passing
the selection's geometric test; at most `max_alternatives`) are corrected and tried in turn. The
planned place is kept (with the reason) when the object is not seen, the correction is
implausibly large (`max_shift_m`, `max_angle_deg`, at the TCP), or no corrected place plans.

Only what the robot observes goes in: the two clouds, the chosen grasp and place, and the
gripper's own pose; never the object's true pose or mesh. (The evaluation records the true pose
at the re-observation beside it, for measurement only: envs/policy_env.py.)
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from envs import robot
from envs import scene as scene_lib
from envs.timing import Stopwatch
from ndfjax import registration, se3


@dataclasses.dataclass(frozen=True)
class ReobserveConfig:
    """Settings of the in-hand re-observation.

    Attributes:
      icp: the registration's ICP (0.9 of the in-hand points paired: the view from the lifted
        pose shows some faces the first view did not).
      start_angles_deg: the extra ICP starts, turns of the hand's motion about each TCP axis
        through the TCP, degrees (the measured in-hand turns reach 20-40 degrees).
      score_tau_m: truncation distance of the score that picks among the starts, metres
        (about twice the clouds' point spacing, 2-3 mm at 1000 points).
      turn_cost, turn_scale_deg: what a start's result turned by turn_scale_deg from the hand
        motion's own costs, relative to that one's score (`registration.icp_multistart`). 0.1
        (dev seed 0, replayed trials, 20 per cell, error of the in-hand rotation, mean): mugs
        keep 1.0 deg (upright) up to 0.12, where 0.15 lets a wrong turn through; bottles (a
        spin about their axis fits as well) 9.6 -> 5.9 deg, bowls 8.4 -> 5.6.
      max_shift_m, max_angle_deg: a correction moving the TCP-frame object more than this is
        taken as a failed registration and the planned place is kept.
      max_alternatives: other place starts tried when the corrected chosen one does not plan.
    """

    icp: registration.ICPConfig = dataclasses.field(
        default_factory=lambda: registration.ICPConfig(trim_fraction=0.9))
    start_angles_deg: tuple[float, ...] = (-30.0, -15.0, 15.0, 30.0)
    score_tau_m: float = 0.005
    turn_cost: float = 0.1
    turn_scale_deg: float = 30.0
    max_shift_m: float = 0.08
    max_angle_deg: float = 60.0
    max_alternatives: int = 3


class Reobservation(NamedTuple):
    """What the stage saw and decided.

    Attributes:
      cloud_world: (N, 3) the in-hand cloud, or None (not seen).
      T_world_tcp: (4, 4) the TCP when it looked.
      T_motion_world: (4, 4) the estimated object motion M between the two observations, or None.
      T_world_tcp_place: (4, 4) the place to execute (corrected, or the planned one).
      used: the corrected place is executed.
      reason: "" when used, else why not ("not_visible: ...", "implausible", "infeasible").
      place_rank: which place was corrected and executed: 0 the chosen start, k the k-th
        alternative; -1 none (the planned place kept).
      correction_mm, correction_deg: the object's motion in the hand as observed (at the TCP).
      score: the registration's truncated Chamfer cost, metres^2 (nan without one).
      rmse_m: the registration's trimmed RMS pair distance, metres (nan without one).
      sim_time_s: the simulation time when it looked, seconds.
      wall_s: wall seconds the stage took (render, registration, plans).
    """

    cloud_world: np.ndarray | None
    T_world_tcp: np.ndarray
    T_motion_world: np.ndarray | None
    T_world_tcp_place: np.ndarray
    used: bool
    reason: str
    place_rank: int = -1
    correction_mm: float = float("nan")
    correction_deg: float = float("nan")
    score: float = float("nan")
    rmse_m: float = float("nan")
    sim_time_s: float = float("nan")
    wall_s: float = float("nan")

    def summary(self) -> dict:
        """JSON-ready scalars (the record's selection["reobserve"])."""
        return {"used": bool(self.used), "reason": self.reason,
                "place_rank": int(self.place_rank),
                "correction_mm": float(self.correction_mm),
                "correction_deg": float(self.correction_deg),
                "score": float(self.score), "rmse_m": float(self.rmse_m),
                "n_points": 0 if self.cloud_world is None else int(len(self.cloud_world))}


def hand_motion(T_world_tcp_grasp: np.ndarray, T_world_tcp_now: np.ndarray) -> np.ndarray:
    """(4, 4) the world motion of anything held rigidly by the hand between the two TCP poses."""
    return np.asarray(T_world_tcp_now, np.float64) @ np.linalg.inv(
        np.asarray(T_world_tcp_grasp, np.float64))


def motion_starts(T_world_tcp_grasp: np.ndarray, T_world_tcp_now: np.ndarray,
                  angles_deg: tuple[float, ...]) -> np.ndarray:
    """(1 + 3 len(angles_deg), 4, 4) guesses of the object's motion: the hand's own, first, then
    that followed by turns of `angles_deg` about each TCP axis through the TCP (now)."""
    M0 = hand_motion(T_world_tcp_grasp, T_world_tcp_now)
    T_now = np.asarray(T_world_tcp_now, np.float64)
    out = [M0]
    for axis in range(3):
        for a in angles_deg:
            w = np.zeros(3)
            w[axis] = np.radians(a)
            turn = T_now @ se3.make_T(se3.exp_so3(w, xp=np), np.zeros(3), xp=np) @ np.linalg.inv(
                T_now)  # about TCP axis `axis`, through the TCP
            out.append(turn @ M0)
    return np.stack(out)


def estimate_object_motion(cloud_before_world: np.ndarray, cloud_after_world: np.ndarray,
                           T_world_tcp_grasp: np.ndarray, T_world_tcp_now: np.ndarray,
                           cfg: ReobserveConfig) -> tuple[np.ndarray, registration.ICPResult,
                                                          float]:
    """The object's world motion M between two observed clouds (cloud_after ~ M cloud_before).

    The in-hand cloud is registered onto the first one (it is the more partial: the gripper
    hides part of the object), from every `motion_starts` guess; the lowest cost wins (the
    score relative to the hand motion's start, plus cfg.turn_cost for turning away from it:
    `registration.icp_multistart`).

    Args:
      cloud_before_world: (N, 3) the cloud the place was planned from, metres.
      cloud_after_world: (K, 3) the in-hand cloud, metres.
      T_world_tcp_grasp: (4, 4) the TCP at the grasp; T_world_tcp_now: (4, 4) when re-observed.
      cfg: settings.

    Returns:
      ((4, 4) M, the winning ICPResult, its score in metres^2).
    """
    starts = motion_starts(T_world_tcp_grasp, T_world_tcp_now, cfg.start_angles_deg)
    T_inits = np.stack([np.linalg.inv(M) for M in starts])  # ICP maps after -> before
    res = registration.icp_multistart(cloud_after_world, cloud_before_world, T_inits, cfg.icp,
                                      cfg.score_tau_m, cfg.turn_cost, cfg.turn_scale_deg)
    return np.linalg.inv(res.best.T_target_source), res.best, float(res.scores[res.best_index])


def corrected_place(T_world_tcp_place: np.ndarray, T_world_tcp_grasp: np.ndarray,
                    T_motion_world: np.ndarray, T_world_tcp_now: np.ndarray) -> np.ndarray:
    """(4, 4) the TCP place pose that brings the object, as it now sits in the hand, to the
    planned object place pose (module docstring):
    T_world_tcp_place @ inv(T_world_tcp_grasp) @ inv(M) @ T_world_tcp_now."""
    T = (np.asarray(T_world_tcp_place, np.float64) @ np.linalg.inv(T_world_tcp_grasp)
         @ np.linalg.inv(T_motion_world) @ np.asarray(T_world_tcp_now, np.float64))
    u, _, vt = np.linalg.svd(T[:3, :3])  # re-orthonormalise the product's round-off
    T[:3, :3] = u @ vt
    T[3] = (0.0, 0.0, 0.0, 1.0)
    return T


def in_hand_motion_tcp(T_world_tcp_grasp: np.ndarray, T_motion_world: np.ndarray,
                       T_world_tcp_now: np.ndarray) -> tuple[float, float]:
    """(mm, deg) of the object's motion relative to the hand implied by M: the transform
    inv(T_world_tcp_now) @ M @ T_world_tcp_grasp taking the object's TCP-frame coordinates at
    the grasp to those now (identity: held rigidly); mm at the TCP."""
    D = np.linalg.inv(T_world_tcp_now) @ T_motion_world @ np.asarray(T_world_tcp_grasp)
    return (float(np.linalg.norm(D[:3, 3]) * 1e3),
            float(np.degrees(se3.rotation_angle(D[:3, :3], xp=np))))


def reobserve_place(scene: scene_lib.Scene, T_world_tcp_grasp: np.ndarray,
                    T_world_tcp_place: np.ndarray, cloud_before_world: np.ndarray,
                    observe: Callable[[scene_lib.Scene], tuple], cfg: ReobserveConfig,
                    place_feasible: Callable[[np.ndarray], bool],
                    T_rel_alternatives: np.ndarray = ()) -> Reobservation:
    """The stage: observe the held object, register, correct the place (module docstring).

    Args:
      scene: the scene after the lift (the object in the hand).
      T_world_tcp_grasp, T_world_tcp_place: (4, 4) the chosen grasp and planned place.
      cloud_before_world: (N, 3) the cloud the place was planned from.
      observe: scene -> (envs.render.ObjectCloud or None, why) (`pipeline.observe` with the
        episode's render settings and draw).
      cfg: settings.
      place_feasible: T_world_tcp_place -> whether the place motion plans from here.
      T_rel_alternatives: (K, 4, 4) object motions of other place starts, in the order to try
        (the first cfg.max_alternatives are), when the corrected chosen place does not plan.

    Returns:
      Reobservation.
    """
    watch = Stopwatch()
    seen = _reobserve_place(scene, T_world_tcp_grasp, T_world_tcp_place, cloud_before_world,
                            observe, cfg, place_feasible, T_rel_alternatives)
    return seen._replace(wall_s=watch.elapsed())


def _reobserve_place(scene, T_world_tcp_grasp, T_world_tcp_place, cloud_before_world, observe,
                     cfg, place_feasible, T_rel_alternatives) -> Reobservation:
    idx = robot.robot_index(scene.model)
    T_now = robot.site_pose(scene.data, idx.tcp_site)
    t_s = float(scene.data.time)
    obs, why = observe(scene)
    if obs is None:
        return Reobservation(None, T_now, None, np.asarray(T_world_tcp_place, np.float64), False,
                             f"not_visible: {why}", sim_time_s=t_s)
    cloud = np.asarray(obs.points_world, np.float64)
    M, res, score = estimate_object_motion(cloud_before_world, cloud, T_world_tcp_grasp, T_now,
                                           cfg)
    mm, deg = in_hand_motion_tcp(T_world_tcp_grasp, M, T_now)
    T_new = corrected_place(T_world_tcp_place, T_world_tcp_grasp, M, T_now)
    seen = dict(correction_mm=mm, correction_deg=deg, score=score, rmse_m=res.rmse_m,
                sim_time_s=t_s)
    planned = np.asarray(T_world_tcp_place, np.float64)
    if mm > cfg.max_shift_m * 1e3 or deg > cfg.max_angle_deg:
        return Reobservation(cloud, T_now, M, planned, False, "implausible", **seen)
    T_grasp = np.asarray(T_world_tcp_grasp, np.float64)
    tries = [T_new] + [corrected_place(np.asarray(T_rel, np.float64) @ T_grasp, T_grasp, M, T_now)
                       for T_rel in list(T_rel_alternatives)[:cfg.max_alternatives]]
    for rank, T in enumerate(tries):
        if place_feasible(T):
            return Reobservation(cloud, T_now, M, T, True, "", rank, **seen)
    return Reobservation(cloud, T_now, M, planned, False, "infeasible", **seen)


def place_plans(ex: robot.Executor, preplace_offset_world: np.ndarray | None
                ) -> Callable[[np.ndarray], bool]:
    """T_world_tcp_place -> whether `robot.place`'s motion (pre-place, place line, retreat)
    plans from the arm's current configuration: the same entry plan the place will run."""
    def feasible(T_world_tcp_place: np.ndarray) -> bool:
        T_pre, lines = robot.place_waypoints(T_world_tcp_place, ex.cfg, preplace_offset_world)
        q_pre, _, n_ok = ex.plan_entry(T_pre, lines, ex.finger_opening())
        return q_pre is not None and n_ok == len(lines)
    return feasible


def stage(cfg: ReobserveConfig, cloud_before_world: np.ndarray,
          observe: Callable[[scene_lib.Scene], tuple], T_rel_alternatives: np.ndarray = ()):
    """The re-observe stage for `pipeline.execute(..., reobserve=...)`:
    (executor, Choice) -> (the Choice with the place to execute, Reobservation)."""
    cloud_before = np.asarray(cloud_before_world, np.float64)

    def run(ex: robot.Executor, choice):
        seen = reobserve_place(ex.scene, choice.T_world_tcp_grasp, choice.T_world_tcp_place,
                               cloud_before, observe, cfg,
                               place_plans(ex, choice.preplace_offset_world),
                               T_rel_alternatives)
        return choice._replace(T_world_tcp_place=seen.T_world_tcp_place), seen
    return run


def place_errors(T_world_obj_start: np.ndarray, T_world_tcp_grasp: np.ndarray,
                 seen: Reobservation, T_world_obj_true: np.ndarray) -> dict:
    """Measurement only (the evaluation's record; never the policy): how far the object's pose
    in the hand, as the place assumes it, is from the true one, without and with the correction.
    The place error equals it (the place moves the hand, and the object with it, rigidly).

    Args:
      T_world_obj_start: (4, 4) the true pose when first observed.
      T_world_tcp_grasp: (4, 4) the chosen grasp.
      seen: the stage's Reobservation (its T_world_tcp, T_motion_world).
      T_world_obj_true: (4, 4) the true pose when re-observed.

    Returns:
      {"before_mm", "before_deg", "after_mm", "after_deg"}: the object origin's distance (mm) and
      the rotation (deg) between assumed and true TCP-frame poses; "after_*" nan without a
      registration.
    """
    true_tcp = np.linalg.inv(seen.T_world_tcp) @ T_world_obj_true

    def err(T_tcp_obj):
        return (float(np.linalg.norm(T_tcp_obj[:3, 3] - true_tcp[:3, 3]) * 1e3),
                float(np.degrees(se3.geodesic_distance(T_tcp_obj[:3, :3], true_tcp[:3, :3],
                                                       xp=np))))

    out = dict(zip(("before_mm", "before_deg"),
                   err(np.linalg.inv(T_world_tcp_grasp) @ T_world_obj_start), strict=True))
    after = ((float("nan"), float("nan")) if seen.T_motion_world is None else
             err(np.linalg.inv(seen.T_world_tcp) @ seen.T_motion_world @ T_world_obj_start))
    out.update(zip(("after_mm", "after_deg"), after, strict=True))
    return out
