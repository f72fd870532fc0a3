"""Candidate selection: which of the solve's grasp and place starts the robot executes.

The rule (docs/POLICY.md "Selection rule"): grasp starts in order of increasing energy, the
first that passes (a) no hand box (palm, fingers, open) at the grasp or the pre-grasp pose inside
the table, rack or shelf (expanded by `collision_margin_m`); (b) at most `max_cloud_in_hand`
observed cloud points inside the palm or finger boxes at the grasp pose (points BETWEEN the
fingers are the grasp and are allowed), and at least `min_cloud_between_pads` points between the
pads (something to close on); (c) the grasp motion is planned as execution will (pre-grasp,
straight approach, straight lift; IK at the poses only without motion settings); then, for that
grasp, place starts in order of energy, the first that passes (d) the observed cloud moved by
T_rel stays above the table (no point below z = -`table_penetration_m`) and has at most
`max_points_in_fixture` points deeper than `fixture_penetration_m` inside a fixture geom; (c) the
place motion is planned (pre-place from the lift's end, straight place line, retreat). If no
place start passes for a grasp, the next grasp is tried. If no grasp start passes as solved, a
second pass tries each start's tilted copies (`grasp_variants`: the hand turned about its
closing line, pinching the same two points; `approach_tilts_deg`, `--grasp-tilt on|off`; the
first pass is unchanged by them). If no pair
passes, the lowest-energy pair is used (`fallback` in the record), so selection never makes an
episode fail by itself.
With selection off, the lowest-energy start of each stage is used, as in the reference. With
the simulated place check on (envs/sim_check.py, `place_rank`), place starts are ordered by its
rank (passed, not simulated, failed) before energy; with its approach search
(envs/approach_search.py) each place start also has its own pre-place offset
(`preplace_offsets_world`), which the motion check plans with and the Selection carries to the
execution.

The geometric tests (a, b, d) are `grasp_rejection` and `place_rejection`; the IK and motion
tests (c) run through `_Planner`, which counts them against `max_ik_checks`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from envs import hand_geometry, robot, tasks
from envs import scene as scene_lib
from envs.hand_geometry import HandBox, Primitive
from ndfjax import se3

# The second pass's tilts about the closing line (degrees; `grasp_variants`), on by default:
# chosen on the development seed, mug "any" poses (docs/POLICY.md "Tilted grasps").
GRASP_TILTS_DEG = (-30.0, 30.0, -60.0, 60.0)

_REJECTION_REASONS = ("nonfinite", "hand_env", "hand_cloud", "hand_empty", "ik_grasp",
                      "place_table", "place_fixture", "ik_place")


@dataclasses.dataclass(frozen=True)
class SelectConfig:
    """Candidate selection settings.

    Attributes:
      enabled: False takes the lowest-energy start of each stage (the reference's rule).
      collision_margin_m: hand boxes closer than this to table/rack/shelf count as colliding.
      max_cloud_in_hand: cloud points allowed inside the palm/finger boxes (sensor noise).
      min_cloud_between_pads: fewer observed points than this between the pads
        (`cloud_points_between_pads`) reject the grasp: nothing to close on.
      between_pads_margin_m: how far inside each open pad face those points must be.
      hand_cloud_tolerance_m: the boxes are shrunk by this for the cloud test, so that finger
        tips touching a surface (a shallow bowl's floor, measured 1.4 mm deep in two expert
        demos that succeeded) are not rejected.
      check_ik: require IK solutions of pre-grasp, grasp and place poses.
      check_motion: with check_ik and the episode's motion settings given, plan the motions as
        execution will (`envs.robot.plan_entry`): pre-grasp, then straight lines to the grasp and
        up by the lift height; pre-place (from the end of that lift), then straight lines to the
        place and back by the retreat. A candidate passes only if every line is found.
      table_penetration_m: a placed cloud point below z = -this rejects the place.
      fixture_penetration_m: depth inside a fixture geom that counts as "deep".
      max_points_in_fixture: deep points allowed (noise, contact).
      max_ik_checks: at most this many IK feasibility checks per episode (bounds time).
      ik_restarts: random IK restarts in the checks (the deterministic seeds are always tried).
      approach_tilts_deg: tilts of a grasp about its closing line (tcp y, through the tcp) that
        the second pass tries (`grasp_variants`). The pads pinch the same two points of a thin
        feature (a rim, a handle, a neck) and only the approach direction changes, so that a
        grasp whose hand would meet the table (a mug lying on its side, grasped by the rim
        point the upright demonstrations chose) can come in at a slant instead. () turns
        the second pass off.
    """

    enabled: bool = True
    collision_margin_m: float = 0.003
    max_cloud_in_hand: int = 2
    min_cloud_between_pads: int = 3
    between_pads_margin_m: float = 0.01
    hand_cloud_tolerance_m: float = 0.003
    check_ik: bool = True
    check_motion: bool = True
    table_penetration_m: float = 0.005
    fixture_penetration_m: float = 0.01
    max_points_in_fixture: int = 5
    max_ik_checks: int = 12
    ik_restarts: int = 0
    approach_tilts_deg: tuple[float, ...] = GRASP_TILTS_DEG


class Selection(NamedTuple):
    """Chosen candidates and why others were rejected.

    Attributes:
      grasp_index, place_index: chosen starts.
      T_world_tcp_grasp, T_world_tcp_place, T_rel, T_world_obj_place: (4, 4) chosen poses.
      fallback: no pair passed every check; the lowest-energy pair was used.
      rejected: counts by reason ("hand_env", "hand_cloud", "hand_empty", "ik_grasp", "place_table",
        "place_fixture", "ik_place", "nonfinite").
      ik_checks: IK checks run.
      preplace_offset_world: (3,) the chosen place start's own pre-place offset (world, m) when
        the place starts have their own (`preplace_offsets_world`), else None (the task's).
      grasp_variant: "" for the grasp start as solved, else the name of its tilted copy that
        was chosen (`grasp_variants`, e.g. "tilt-30").
    """

    grasp_index: int
    place_index: int
    T_world_tcp_grasp: np.ndarray
    T_world_tcp_place: np.ndarray
    T_rel: np.ndarray
    T_world_obj_place: np.ndarray
    fallback: bool
    rejected: dict
    ik_checks: int
    preplace_offset_world: np.ndarray | None = None
    grasp_variant: str = ""


def grasp_variants(T_world_tcp: np.ndarray, cfg: SelectConfig) -> list[tuple[str, np.ndarray]]:
    """[(name, (4, 4) T_world_tcp)] of the grasp's tilted copies that the second pass tries:
    the grasp turned by each of `cfg.approach_tilts_deg` about its closing line (tcp y) through
    the tcp (the point between the pads). The pads' centres stay where they were, so each copy
    pinches what the grasp pinched; only the approach direction (tcp z) turns."""
    T = np.asarray(T_world_tcp, np.float64)
    out = []
    for tilt in cfg.approach_tilts_deg:
        if tilt:
            V = T.copy()
            V[:3, :3] = T[:3, :3] @ se3.rot_y(np.deg2rad(tilt), xp=np)
            out.append((f"tilt{tilt:+.0f}", V))
    return out


def run_select_fields(enabled: bool, max_ik_checks: int, grasp_tilt: bool) -> dict:
    """The SelectConfig fields of a run's flags (`experiments.evaluate`'s workers,
    `experiments.pick_place`): selection on or off, its IK budget, the tilted pass on or off."""
    return {"enabled": enabled, "max_ik_checks": max_ik_checks,
            "approach_tilts_deg": GRASP_TILTS_DEG if grasp_tilt else ()}


def pregrasp_pose(T_world_tcp_grasp: np.ndarray, offset_m: float) -> np.ndarray:
    """The grasp pose moved back by offset_m along its approach axis (tcp z)."""
    T = np.array(T_world_tcp_grasp, np.float64)
    T[:3, 3] -= offset_m * T[:3, 2]
    return T


def _orthonormal(T: np.ndarray) -> np.ndarray:
    """T with its rotation re-orthonormalised (float32 solve outputs drift by ~1e-7)."""
    T = np.array(T, np.float64)
    u, _, vt = np.linalg.svd(T[:3, :3])
    R = u @ vt
    if np.linalg.det(R) < 0:
        u[:, -1] *= -1
        R = u @ vt
    T[:3, :3] = R
    T[3] = (0, 0, 0, 1)
    return T



def grasp_rejection(T_world_tcp: np.ndarray, T_world_tcp_pre: np.ndarray,
                    cloud_world: np.ndarray, boxes: Sequence[HandBox],
                    env: Sequence[Primitive], cfg: SelectConfig) -> str:
    """Why a grasp fails the geometric tests (a) and (b), or "" when it passes.

    Returns:
      "hand_env" (a hand box in the table, rack or shelf at the grasp or pre-grasp pose),
      "hand_cloud" (cloud points inside the palm or fingers), "hand_empty" (nothing between the
      pads) or "".
    """
    if (hand_geometry.hand_hits_environment(T_world_tcp, boxes, env, cfg.collision_margin_m)
            or hand_geometry.hand_hits_environment(T_world_tcp_pre, boxes, env,
                                                   cfg.collision_margin_m)):
        return "hand_env"
    if (hand_geometry.cloud_points_in_hand(T_world_tcp, cloud_world, boxes,
                                           cfg.hand_cloud_tolerance_m) > cfg.max_cloud_in_hand):
        return "hand_cloud"
    if (hand_geometry.cloud_points_between_pads(T_world_tcp, cloud_world, boxes,
                                                cfg.between_pads_margin_m)
            < cfg.min_cloud_between_pads):
        return "hand_empty"
    return ""


def place_rejection(T_rel: np.ndarray, energy: float, cloud_world: np.ndarray,
                    fixture: Sequence[Primitive], cfg: SelectConfig) -> str:
    """Why a place start fails the geometric test (d), or "" when it passes.

    Returns:
      "nonfinite" (energy or pose not finite), "place_table" (the moved cloud goes below the
      table), "place_fixture" (too many moved points deep inside a fixture geom) or "".
    """
    if not np.isfinite(energy) or not np.all(np.isfinite(T_rel)):
        return "nonfinite"
    Tr = _orthonormal(T_rel)
    moved = cloud_world @ Tr[:3, :3].T + Tr[:3, 3]
    if np.min(moved[:, 2]) < -cfg.table_penetration_m:
        return "place_table"
    deep = np.zeros(len(moved), bool)
    for prim in fixture:
        deep |= hand_geometry.points_in_primitive(prim, moved, -cfg.fixture_penetration_m)
    if int(deep.sum()) > cfg.max_points_in_fixture:
        return "place_fixture"
    return ""


class _Planner:
    """The IK and motion checks (c) of one selection, counted against cfg.max_ik_checks.

    With cfg.check_motion and the episode's motion settings, the grasp and place motions are
    planned as execution will (`envs.robot.plan_entry`); otherwise IK at the poses only.
    """

    def __init__(self, scene: scene_lib.Scene, cfg: SelectConfig, ik_cfg: robot.IKConfig,
                 motion: robot.MotionConfig | None, preplace_offset_world: np.ndarray | None):
        self.model = scene.model
        self.q_home = robot.robot_index(scene.model).q_home
        self.ik = robot.IKSolver(scene.model, dataclasses.replace(
            ik_cfg, n_random_restarts=cfg.ik_restarts))  # held by this selection
        self.motion = motion if cfg.check_motion else None
        if self.motion is not None:
            self.plan_ik = robot.IKSolver(scene.model, dataclasses.replace(
                motion.ik, n_random_restarts=cfg.ik_restarts))
        self.preplace_offset_world = preplace_offset_world
        self.max_checks = cfg.max_ik_checks
        self.n = 0  # checks run

    @property
    def grasp_cost(self) -> int:
        """Checks one grasp takes: one motion plan, or IK at the pre-grasp and the grasp."""
        return 1 if self.motion is not None else 2

    def exhausted(self, need: int) -> bool:
        """Whether `need` more checks would exceed the budget."""
        return self.n + need > self.max_checks

    def _reachable(self, T: np.ndarray) -> bool:
        self.n += 1
        return self.ik.solve(T, self.q_home).success

    def grasp(self, T_grasp: np.ndarray, T_pre: np.ndarray, cloud_world: np.ndarray,
              boxes: Sequence[HandBox]):
        """(feasible, arm configuration after the lift, finger opening for the place plan);
        the last two are None without motion planning."""
        if self.motion is None:
            return self._reachable(T_pre) and self._reachable(T_grasp), None, None
        self.n += 1
        T_start, lines = robot.grasp_waypoints(T_grasp, self.motion)
        q, paths, n_ok, _ = robot.entry_plan(self.plan_ik, T_start, lines, self.q_home,
                                             robot.GRIPPER_OPEN_M,
                                             self.motion.n_entry_candidates)
        ok = q is not None and n_ok == 2
        finger_m = min(robot.GRIPPER_OPEN_M, hand_geometry.preclose_opening(
            T_grasp, cloud_world, boxes) if ok else 0.0)
        return ok, (paths[-1].q_knots[-1] if n_ok == 2 else None), finger_m

    def place(self, T_place: np.ndarray, q_lifted, finger_m,
              preplace_offset_world: np.ndarray | None = None) -> bool:
        """Whether the place pose is reachable (its motion planned from the lift's end, with
        this pre-place offset; None: the selection's)."""
        if self.motion is None:
            return self._reachable(T_place)
        self.n += 1
        off = self.preplace_offset_world if preplace_offset_world is None \
            else preplace_offset_world
        T_start, lines = robot.place_waypoints(T_place, self.motion, off)
        q, _, n_ok, _ = robot.entry_plan(self.plan_ik, T_start, lines, q_lifted, finger_m,
                                         self.motion.n_entry_candidates)
        return q is not None and n_ok == 2


def _first_feasible_pair(grasps, ge, T_rel_all, places, cloud_world, boxes, env,
                         cfg: SelectConfig, planner: _Planner | None, pregrasp_offset_m: float,
                         rejected: dict, preplace_offsets=None):
    """(grasp index, place index, grasp pose as given, variant name) of the first pair passing
    every test, or None (counts the rejections in `rejected`).

    `grasps`: (index, variant name, T_world_tcp) in the order to try."""
    for gi, name, T in grasps:
        if not np.isfinite(ge[gi]) or not np.all(np.isfinite(T)):
            rejected["nonfinite"] += 1
            continue
        Tg = _orthonormal(T)
        T_pre = pregrasp_pose(Tg, pregrasp_offset_m)
        why = grasp_rejection(Tg, T_pre, cloud_world, boxes, env, cfg)
        if why:
            rejected[why] += 1
            continue
        q_lifted = finger_m = None
        if cfg.check_ik:
            if planner.exhausted(planner.grasp_cost):
                return None
            ok, q_lifted, finger_m = planner.grasp(Tg, T_pre, cloud_world, boxes)
            if not ok:
                rejected["ik_grasp"] += 1
                continue
        for pi in places:
            if not cfg.check_ik:
                return gi, pi, T, name
            if planner.exhausted(1):
                break
            if planner.place(_orthonormal(_orthonormal(T_rel_all[pi]) @ Tg), q_lifted, finger_m,
                             None if preplace_offsets is None else preplace_offsets[pi]):
                return gi, pi, T, name
            rejected["ik_place"] += 1
        if cfg.check_ik and planner.n >= cfg.max_ik_checks:
            return None
    return None


def select_candidates(
    scene: scene_lib.Scene,
    task: str,
    T_world_tcp_grasp_all: np.ndarray,
    grasp_energy: np.ndarray,
    T_rel_all: np.ndarray,
    place_energy: np.ndarray,
    cloud_world: np.ndarray,
    T_world_obj_now: np.ndarray,
    cfg: SelectConfig,
    ik_cfg: robot.IKConfig,
    pregrasp_offset_m: float = 0.10,
    motion: robot.MotionConfig | None = None,
    preplace_offset_world: np.ndarray | None = None,
    place_rank: np.ndarray | None = None,
    preplace_offsets_world: np.ndarray | None = None,
) -> Selection:
    """Chooses a grasp and a place start (the rule is in the module docstring).

    Args:
      scene: the scene (for the environment geoms and IK).
      task: a registered task name (tasks.TASKS).
      T_world_tcp_grasp_all: (Mg, 4, 4) grasp starts' poses.
      grasp_energy: (Mg,).
      T_rel_all: (Mp, 4, 4) place starts' object motions.
      place_energy: (Mp,).
      cloud_world: (N, 3) the observed cloud.
      T_world_obj_now: (4, 4) the object's pose (for the object place pose).
      cfg: selection settings.
      ik_cfg: IK settings of the checks.
      pregrasp_offset_m: pre-grasp distance back along the approach (as the motion routine).
      motion: the episode's motion settings; with cfg.check_motion, the checks plan the grasp
        and place motions with them (None: IK at the poses only).
      preplace_offset_world: (3,) pre-place offset of the place motion (None: motion's).
      place_rank: (Mp,) ints sorted by before energy (None: energy only): the simulated place
        check's ranks (envs/sim_check.py: passed, not simulated, failed), so that candidates
        the simulation rejects are tried after the others.
      preplace_offsets_world: (Mp, 3) each place start's own pre-place offset (the approach
        search's, envs/approach_search.py), used by the motion check and returned with the
        chosen start (None: `preplace_offset_world` for all).

    Returns:
      Selection.
    """
    ge = np.where(np.isfinite(grasp_energy), grasp_energy, np.inf)
    pe = np.where(np.isfinite(place_energy), place_energy, np.inf)
    g_order, p_order = np.argsort(ge, kind="stable"), np.argsort(pe, kind="stable")
    if place_rank is not None:
        p_order = np.lexsort((pe, np.asarray(place_rank)))  # rank first, then energy
    rejected = {k: 0 for k in _REJECTION_REASONS}

    def result(gi, pi, fallback, n_ik, T_grasp=None, variant=""):
        Tg = _orthonormal(T_world_tcp_grasp_all[gi] if T_grasp is None else T_grasp)
        Tr = _orthonormal(T_rel_all[pi])
        off = (None if preplace_offsets_world is None
               else np.asarray(preplace_offsets_world[pi], np.float64))
        return Selection(int(gi), int(pi), Tg, _orthonormal(Tr @ Tg), Tr,
                         _orthonormal(Tr @ T_world_obj_now), fallback, rejected, n_ik, off,
                         variant)

    if not cfg.enabled:
        return result(g_order[0], p_order[0], False, 0)
    boxes = hand_geometry.hand_boxes(scene.model)
    env = hand_geometry.env_primitives(scene, scene.env_geoms)
    fixture = hand_geometry.env_primitives(scene, tasks.fixture_geoms(scene, task))
    planner = _Planner(scene, cfg, ik_cfg, motion, preplace_offset_world)
    # Place starts that pass the cheap geometric test (d), in energy order: grasp-independent.
    places = []
    for pi in p_order:
        why = place_rejection(T_rel_all[pi], pe[pi], cloud_world, fixture, cfg)
        if why:
            rejected[why] += 1
        else:
            places.append(pi)
    as_solved = [(gi, "", T_world_tcp_grasp_all[gi]) for gi in g_order]
    tilted = ((gi, name, T) for gi in g_order  # built only if the first pass finds nothing
              if np.all(np.isfinite(T_world_tcp_grasp_all[gi]))
              for name, T in grasp_variants(T_world_tcp_grasp_all[gi], cfg))
    for grasps in (as_solved, tilted):
        pair = _first_feasible_pair(grasps, ge, T_rel_all, places, cloud_world, boxes, env, cfg,
                                    planner, pregrasp_offset_m, rejected,
                                    preplace_offsets_world)
        if pair is not None:
            gi, pi, T, name = pair
            return result(gi, pi, False, planner.n, T, name)
        if cfg.check_ik and planner.exhausted(planner.grasp_cost):
            break
    return result(g_order[0], p_order[0], True, planner.n)
