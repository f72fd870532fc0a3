"""Host side of the NDF policy: observation -> solve -> candidate selection -> execution -> checks.

The pure-JAX part (targets, the batched solve, the place inversion) is `ndfjax.policy`; this module
runs it in the MuJoCo scene of `envs.scene` and executes the result with `envs.robot`:

1. Observation: the fused object cloud of the four depth cameras (`envs.render`).
2. Solve: `ndfjax.policy.solve` returns every start's final grasp pose, fixture pose and energy.
3. Selection (`select_candidates`): grasp starts in order of increasing energy, the first that
   passes (a) no hand box (palm, fingers, open) at the grasp or the pre-grasp pose inside the
   table, rack or shelf (expanded by `collision_margin_m`); (b) at most `max_cloud_in_hand`
   observed cloud points inside the palm or finger boxes at the grasp pose (points BETWEEN the
   fingers are the grasp and are allowed), and at least `min_cloud_between_pads` points between
   the pads (something to close on); (c) the grasp motion is planned as execution will
   (pre-grasp, straight approach, straight lift; IK at the poses only without motion settings);
   then, for that grasp, place starts in order of energy, the first that passes (d) the observed
   cloud moved by T_rel stays above the table (no point below z = -`table_penetration_m`) and has
   at most `max_points_in_fixture` points deeper than `fixture_penetration_m` inside a fixture
   geom; (c) the place motion is planned (pre-place from the lift's end, straight place line,
   retreat). If no place start passes for a grasp, the next
   grasp is tried. If no pair passes, the lowest-energy pair is used (`fallback` in the record),
   so selection never makes an episode fail by itself. With selection off, the lowest-energy
   start of each stage is used, as in the reference.
4. Execution: grasp with a two-stage close (`envs.robot.grasp` with `preclose_m`; the first
   stage closes to the observed feature's width, `preclose_opening`), `envs.robot` lift (grasp
   check `envs.tasks.check_grasp`), place (mugs come in along the peg) and release, then
   `envs.tasks.check_place_physical`. The teleport place check
   (`envs.tasks.check_place_teleport`, the reference's) is run on the predicted object place
   pose before execution, with the state restored afterwards, so it is evaluated whether or not
   the grasp works.

`run_episode` returns an `EpisodeRecord` (JSON-ready) and optionally writes an MCAP log with
`envs.episode_log.EpisodeWriter`.
"""

from __future__ import annotations

import dataclasses
import pathlib
import time
from collections.abc import Sequence
from typing import Any, NamedTuple

import mujoco
import numpy as np

from envs import robot, tasks
from envs import scene as scene_lib
from ndfjax import validate

# Failure stages of an episode, in pipeline order ("" = success of the physical pipeline).
# "error": an exception in a trial (recorded by envs/evaluation.py, which goes on).
FAILURE_STAGES = ("no_cloud", "optimisation", "ik", "blocked", "grasp_miss", "grasp_slip",
                  "ik_place", "place_blocked", "place_miss", "error")


# ----------------------------------------------------------------------------------------------
# Geometry: hand boxes, environment primitives, point tests
# ----------------------------------------------------------------------------------------------


class HandBox(NamedTuple):
    """One box of the open hand in the TCP frame.

    Attributes:
      name: the geom it bounds.
      T_tcp_box: (4, 4) box frame in the TCP frame.
      half_m: (3,) half extents, metres.
    """

    name: str
    T_tcp_box: np.ndarray
    half_m: np.ndarray


def _geom_half_extents(model: mujoco.MjModel, g: int) -> np.ndarray:
    """Half extents of a box bounding geom g in its own frame."""
    size = np.asarray(model.geom_size[g], np.float64)
    t = int(model.geom_type[g])
    G = mujoco.mjtGeom
    if t == G.mjGEOM_BOX:
        return size.copy()
    if t == G.mjGEOM_CAPSULE:
        return np.array([size[0], size[0], size[1] + size[0]])
    if t == G.mjGEOM_CYLINDER:
        return np.array([size[0], size[0], size[1]])
    if t == G.mjGEOM_SPHERE:
        return np.full(3, size[0])
    # Meshes and others: the model's bounding box (geom_aabb: centre offset, half sizes).
    return np.asarray(model.geom_aabb[g][3:], np.float64)


def hand_boxes(model: mujoco.MjModel, finger_opening_m: float = robot.GRIPPER_OPEN_M
               ) -> list[HandBox]:
    """Boxes bounding the hand's collision geoms (palm, fingers, pads) in the TCP frame.

    Computed from the model's forward kinematics with the fingers at `finger_opening_m`, so they
    follow mjcf/panda.xml.
    """
    idx = robot.robot_index(model)
    data = mujoco.MjData(model)
    data.qpos[:] = model.qpos0
    data.qpos[idx.arm_qpos] = idx.q_home
    data.qpos[idx.finger_qpos] = finger_opening_m
    mujoco.mj_kinematics(model, data)
    T_world_tcp = np.eye(4)
    T_world_tcp[:3, :3] = data.site_xmat[idx.tcp_site].reshape(3, 3)
    T_world_tcp[:3, 3] = data.site_xpos[idx.tcp_site]
    T_tcp_world = np.linalg.inv(T_world_tcp)
    out = []
    for g in robot.hand_geom_ids(model):
        T_world_g = np.eye(4)
        T_world_g[:3, :3] = data.geom_xmat[g].reshape(3, 3)
        T_world_g[:3, 3] = data.geom_xpos[g]
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or f"geom{g}"
        out.append(HandBox(name, T_tcp_world @ T_world_g, _geom_half_extents(model, g)))
    return out


def gripper_query_points(model: mujoco.MjModel, n: int = 500, seed: int = 0) -> np.ndarray:
    """n points uniform in the oriented bounding box of the open hand, in the TCP frame.

    As in the reference (500 points in the hand mesh's bounding box), from our hand's geoms.

    Returns:
      (n, 3) float32 metres.
    """
    corners = []
    for b in hand_boxes(model):
        s = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], float)
        corners.append((s * b.half_m) @ b.T_tcp_box[:3, :3].T + b.T_tcp_box[:3, 3])
    c = np.concatenate(corners)
    lo, hi = c.min(0), c.max(0)
    return np.random.default_rng(seed).uniform(lo, hi, (n, 3)).astype(np.float32)


class Primitive(NamedTuple):
    """A collision geom of the environment at its world pose.

    Attributes:
      geom: geom id.
      kind: "box", "capsule", "cylinder" or "sphere".
      T_world_geom: (4, 4).
      size: (3,) MuJoCo size semantics.
    """

    geom: int
    kind: str
    T_world_geom: np.ndarray
    size: np.ndarray


_KINDS = {int(mujoco.mjtGeom.mjGEOM_BOX): "box", int(mujoco.mjtGeom.mjGEOM_CAPSULE): "capsule",
          int(mujoco.mjtGeom.mjGEOM_CYLINDER): "cylinder",
          int(mujoco.mjtGeom.mjGEOM_SPHERE): "sphere"}


def env_primitives(scene: scene_lib.Scene, geom_ids) -> list[Primitive]:
    """World-posed primitives of the given geoms (boxes, capsules, cylinders, spheres)."""
    out = []
    for g in sorted(int(x) for x in geom_ids):
        kind = _KINDS.get(int(scene.model.geom_type[g]))
        if kind is None:
            continue
        T = np.eye(4)
        T[:3, :3] = scene.data.geom_xmat[g].reshape(3, 3)
        T[:3, 3] = scene.data.geom_xpos[g]
        out.append(Primitive(g, kind, T, np.asarray(scene.model.geom_size[g], np.float64)))
    return out


def points_in_primitive(prim: Primitive, points_world: np.ndarray, margin_m: float = 0.0
                        ) -> np.ndarray:
    """Which points lie inside the primitive grown by margin_m (negative: shrunk).

    Args:
      prim: the primitive.
      points_world: (N, 3) metres.
      margin_m: growth of the primitive, metres.

    Returns:
      (N,) bool.
    """
    R, t = prim.T_world_geom[:3, :3], prim.T_world_geom[:3, 3]
    p = (np.asarray(points_world, np.float64) - t) @ R  # (N, 3) geom frame
    s = prim.size
    if prim.kind == "box":
        return np.all(np.abs(p) <= s + margin_m, axis=1)
    if prim.kind == "sphere":
        return np.linalg.norm(p, axis=1) <= s[0] + margin_m
    if prim.kind == "cylinder":
        return (np.linalg.norm(p[:, :2], axis=1) <= s[0] + margin_m) & (
            np.abs(p[:, 2]) <= s[1] + margin_m)
    z = np.clip(p[:, 2], -s[1], s[1])  # capsule: distance to its axis segment
    return np.linalg.norm(p - np.stack([0 * z, 0 * z, z], 1), axis=1) <= s[0] + margin_m


def _box_sample_points(box: HandBox, n_per_axis: int = 5) -> np.ndarray:
    """A grid of points filling a hand box (surface and interior), in the TCP frame."""
    u = np.linspace(-1.0, 1.0, n_per_axis)
    g = np.stack(np.meshgrid(u, u, u, indexing="ij"), -1).reshape(-1, 3) * box.half_m
    return g @ box.T_tcp_box[:3, :3].T + box.T_tcp_box[:3, 3]


def hand_hits_environment(T_world_tcp: np.ndarray, boxes: Sequence[HandBox],
                          prims: Sequence[Primitive], margin_m: float) -> bool:
    """Whether any hand box (sampled on a grid) at T_world_tcp lies in an environment geom."""
    pts_tcp = np.concatenate([_box_sample_points(b) for b in boxes])
    pts = pts_tcp @ T_world_tcp[:3, :3].T + T_world_tcp[:3, 3]
    return any(bool(np.any(points_in_primitive(p, pts, margin_m))) for p in prims)


def cloud_points_in_hand(T_world_tcp: np.ndarray, cloud_world: np.ndarray,
                         boxes: Sequence[HandBox], tolerance_m: float = 0.0) -> int:
    """Number of cloud points inside a palm/finger box at T_world_tcp (the gap between the
    fingers is not a box, so points there do not count).

    Args:
      T_world_tcp: (4, 4) hand pose.
      cloud_world: (N, 3) metres.
      boxes: `hand_boxes(model)`.
      tolerance_m: the boxes are shrunk by this much (points within it of a box face, e.g. a
        surface the finger tips just touch, do not count).
    """
    p_tcp = _in_tcp(T_world_tcp, cloud_world)
    inside = np.zeros(len(p_tcp), bool)
    for b in boxes:
        p = (p_tcp - b.T_tcp_box[:3, 3]) @ b.T_tcp_box[:3, :3]
        inside |= np.all(np.abs(p) <= b.half_m - tolerance_m, axis=1)
    return int(inside.sum())


class _PadGap(NamedTuple):
    """The space between the open pads, tcp frame: |x| <= half_x, |z| <= half_z, |y| < inner."""

    half_x: float
    half_z: float
    inner: float


def _pad_gap(boxes: Sequence[HandBox]) -> _PadGap | None:
    """The open pads' gap (None: no pad boxes)."""
    pads = [b for b in boxes if b.name.endswith("pad")]
    if not pads:
        return None
    return _PadGap(max(b.half_m[0] for b in pads), max(b.half_m[2] for b in pads),
                   min(abs(b.T_tcp_box[1, 3]) - b.half_m[1] for b in pads))


def _in_tcp(T_world_tcp: np.ndarray, cloud_world: np.ndarray) -> np.ndarray:
    """(N, 3) cloud points in the TCP frame."""
    T_tcp_world = np.linalg.inv(T_world_tcp)
    return cloud_world @ T_tcp_world[:3, :3].T + T_tcp_world[:3, 3]


def cloud_points_between_pads(T_world_tcp: np.ndarray, cloud_world: np.ndarray,
                              boxes: Sequence[HandBox], margin_m: float = 0.01) -> int:
    """Observed cloud points between the open pads that the closing fingers will meet.

    Points within the pads' width (tcp x) and height (tcp z) and more than `margin_m` inside
    each open pad face along the closing axis (tcp y). Zero means the fingers close on air
    (measured: 7 of 18 empty mug grasps of the first GPU evaluation had no point there, or only
    points at one pad face).
    """
    gap = _pad_gap(boxes)
    if gap is None:
        return 0
    p = _in_tcp(T_world_tcp, cloud_world)
    m = ((np.abs(p[:, 0]) <= gap.half_x) & (np.abs(p[:, 2]) <= gap.half_z)
         & (np.abs(p[:, 1]) < gap.inner - margin_m))
    return int(m.sum())


def preclose_opening(T_world_tcp: np.ndarray, cloud_world: np.ndarray, boxes: Sequence[HandBox],
                     gap_m: float = 0.003, slab_m: float = 0.003) -> float:
    """Each finger's opening for a gentle first closing stage, from the observed cloud.

    The cloud points between the open fingers (within the pads' width along x) near the TCP
    height (|z| <= slab_m; if there are none, within the pads' height; then the fingers' whole
    length) give the grasped feature's half extent along the closing axis y; the fingers first
    close to it plus `gap_m`, then squeeze. Closing at once from fully open lets the 70 N pads
    tunnel through a thin (3-6 mm) bowl rim in MuJoCo (measured on expert bowl grasps of 3 test
    instances: 3 of 3 read as empty with one stage; envs/demonstrator.py closes in two stages
    too). Only points near the TCP height count because a flared wall below the TCP would
    otherwise widen the estimate (18 mm instead of 6 mm measured), and a long second stage
    tunnels again.

    Returns:
      opening per finger, metres, in [0, GRIPPER_OPEN_M] (GRIPPER_OPEN_M: nothing between the
      pads, so the first stage does nothing).
    """
    gap = _pad_gap(boxes)
    if gap is None:
        return robot.GRIPPER_OPEN_M
    fingers = [b for b in boxes if "finger" in b.name or b.name.endswith("pad")]
    z_lo = min(b.T_tcp_box[2, 3] - b.half_m[2] for b in fingers)  # the fingers' extent along z
    z_hi = max(b.T_tcp_box[2, 3] + b.half_m[2] for b in fingers)
    p = _in_tcp(T_world_tcp, cloud_world)
    between = (np.abs(p[:, 0]) <= gap.half_x) & (np.abs(p[:, 1]) < gap.inner)
    for lo, hi in ((-slab_m, slab_m), (-gap.half_z, gap.half_z), (z_lo, z_hi)):
        m = between & (p[:, 2] >= lo) & (p[:, 2] <= hi)
        if np.any(m):
            return float(np.clip(np.max(np.abs(p[m, 1])) + gap_m, 0.0, robot.GRIPPER_OPEN_M))
    return robot.GRIPPER_OPEN_M


# ----------------------------------------------------------------------------------------------
# Selection
# ----------------------------------------------------------------------------------------------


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


class Selection(NamedTuple):
    """Chosen candidates and why others were rejected.

    Attributes:
      grasp_index, place_index: chosen starts.
      T_world_tcp_grasp, T_world_tcp_place, T_rel, T_world_obj_place: (4, 4) chosen poses.
      fallback: no pair passed every check; the lowest-energy pair was used.
      rejected: counts by reason ("hand_env", "hand_cloud", "hand_empty", "ik_grasp", "place_table",
        "place_fixture", "ik_place", "nonfinite").
      ik_checks: IK checks run.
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

    Returns:
      Selection.
    """
    ge = np.where(np.isfinite(grasp_energy), grasp_energy, np.inf)
    pe = np.where(np.isfinite(place_energy), place_energy, np.inf)
    g_order, p_order = np.argsort(ge, kind="stable"), np.argsort(pe, kind="stable")
    rejected = {k: 0 for k in ("nonfinite", "hand_env", "hand_cloud", "hand_empty", "ik_grasp",
                               "place_table", "place_fixture", "ik_place")}

    def result(gi, pi, fallback, n_ik):
        Tg = _orthonormal(T_world_tcp_grasp_all[gi])
        Tr = _orthonormal(T_rel_all[pi])
        return Selection(int(gi), int(pi), Tg, _orthonormal(Tr @ Tg), Tr,
                         _orthonormal(Tr @ T_world_obj_now), fallback, rejected, n_ik)

    if not cfg.enabled:
        return result(g_order[0], p_order[0], False, 0)

    boxes = hand_boxes(scene.model)
    env = env_primitives(scene, scene.table_geoms | scene.rack_geoms | scene.shelf_geoms)
    fixture = env_primitives(scene, tasks.fixture_geoms(scene, task))
    ik_check_cfg = dataclasses.replace(ik_cfg, n_random_restarts=cfg.ik_restarts)
    q_home = robot.robot_index(scene.model).q_home
    n_ik = 0

    plan = cfg.check_motion and motion is not None
    if plan:
        plan_cfg = dataclasses.replace(motion.ik, n_random_restarts=cfg.ik_restarts)

    def reachable(T):
        nonlocal n_ik
        n_ik += 1
        return robot.solve_ik(scene.model, T, q_home, ik_check_cfg).success

    def grasp_motion(Tg):
        """(feasible, arm configuration after the lift) of the grasp motion."""
        nonlocal n_ik
        n_ik += 1
        T_pre, lines = robot.grasp_waypoints(Tg, motion)
        q, paths, n_ok, _ = robot.plan_entry(scene.model, T_pre, lines, q_home, plan_cfg,
                                             robot.GRIPPER_OPEN_M, motion.n_entry_candidates)
        return q is not None and n_ok == 2, (paths[-1].q_knots[-1] if n_ok == 2 else None)

    def place_motion(Tp, q_lifted, finger_m):
        nonlocal n_ik
        n_ik += 1
        T_pre, lines = robot.place_waypoints(Tp, motion, preplace_offset_world)
        q, _, n_ok, _ = robot.plan_entry(scene.model, T_pre, lines, q_lifted, plan_cfg,
                                         finger_m, motion.n_entry_candidates)
        return q is not None and n_ok == 2

    # Place starts that pass the cheap geometric test (d), in energy order: grasp-independent.
    places = []
    for pi in p_order:
        if not np.isfinite(pe[pi]) or not np.all(np.isfinite(T_rel_all[pi])):
            rejected["nonfinite"] += 1
            continue
        Tr = _orthonormal(T_rel_all[pi])
        moved = cloud_world @ Tr[:3, :3].T + Tr[:3, 3]
        if np.min(moved[:, 2]) < -cfg.table_penetration_m:
            rejected["place_table"] += 1
            continue
        deep = np.zeros(len(moved), bool)
        for prim in fixture:
            deep |= points_in_primitive(prim, moved, -cfg.fixture_penetration_m)
        if int(deep.sum()) > cfg.max_points_in_fixture:
            rejected["place_fixture"] += 1
            continue
        places.append(pi)

    for gi in g_order:
        if not np.isfinite(ge[gi]) or not np.all(np.isfinite(T_world_tcp_grasp_all[gi])):
            rejected["nonfinite"] += 1
            continue
        Tg = _orthonormal(T_world_tcp_grasp_all[gi])
        T_pre = pregrasp_pose(Tg, pregrasp_offset_m)
        if (hand_hits_environment(Tg, boxes, env, cfg.collision_margin_m)
                or hand_hits_environment(T_pre, boxes, env, cfg.collision_margin_m)):
            rejected["hand_env"] += 1
            continue
        if (cloud_points_in_hand(Tg, cloud_world, boxes, cfg.hand_cloud_tolerance_m)
                > cfg.max_cloud_in_hand):
            rejected["hand_cloud"] += 1
            continue
        if (cloud_points_between_pads(Tg, cloud_world, boxes, cfg.between_pads_margin_m)
                < cfg.min_cloud_between_pads):
            rejected["hand_empty"] += 1
            continue
        if cfg.check_ik:
            if n_ik + (1 if plan else 2) > cfg.max_ik_checks:
                break
            if plan:
                ok, q_lifted = grasp_motion(Tg)
                finger_m = min(robot.GRIPPER_OPEN_M,
                               preclose_opening(Tg, cloud_world, boxes) if ok else 0.0)
            else:
                ok = reachable(T_pre) and reachable(Tg)
            if not ok:
                rejected["ik_grasp"] += 1
                continue
        for pi in places:
            if not cfg.check_ik:
                return result(gi, pi, False, n_ik)
            if n_ik + 1 > cfg.max_ik_checks:
                break
            Tp = _orthonormal(_orthonormal(T_rel_all[pi]) @ Tg)
            if place_motion(Tp, q_lifted, finger_m) if plan else reachable(Tp):
                return result(gi, pi, False, n_ik)
            rejected["ik_place"] += 1
        if cfg.check_ik and n_ik >= cfg.max_ik_checks:
            break
    return result(g_order[0], p_order[0], True, n_ik)


# ----------------------------------------------------------------------------------------------
# Episode
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass
class EpisodeRecord:
    """Outcome of one episode (JSON-ready via `to_dict`).

    Attributes:
      trial: trial index; seed: the evaluation seed; task; pose_mode (evaluation.POSE_MODES);
      object_name: instance label (e.g. "test-1000003" or a mesh file name).
      instance_seed: ndfjax.shapes seed of a procedural object (-1: an external mesh).
      mesh_path: the external mesh file ("" for a procedural object).
      grasp_success: the grasp check after lifting.
      place_success_teleport: the teleport check, upright where the task requires it (None: not
        evaluated).
      place_success_teleport_lax: the reference's teleport check (no upright condition).
      place_success_physical: the full execution's check (None: not reached).
      place_success_physical_lax: the same without the upright condition.
      success_teleport: grasp AND teleport place. success_physical: grasp AND physical place.
      success_teleport_lax: grasp AND the reference's teleport place.
      failure_stage: "" when the physical pipeline succeeded, else one of FAILURE_STAGES.
      detail: the failing step's own reason (motion phase reason, check reason, error).
      grasp_index, place_index: chosen starts (-1: none). grasp_energy, place_energy: theirs.
      selection: {"enabled", "fallback", "rejected" {reason: n}, "ik_checks"}.
      teleport_reason, physical_reason: the place checks' reasons ("" on success).
      timings: seconds per step ("render", "solve", "select", "teleport", "execute", ...).
      poses: 4x4 nested lists, world frame: "T_world_obj_start", the chosen "T_world_tcp_grasp",
        "T_world_tcp_place" and "T_world_obj_place", and the object's pose at the end of the
        episode, "T_world_obj_final" (enough to replay the execution:
        `python -m experiments.replay_trial`).
    """

    trial: int
    seed: int
    task: str
    pose_mode: str
    object_name: str
    instance_seed: int = -1
    mesh_path: str = ""
    grasp_success: bool = False
    place_success_teleport: bool | None = None
    place_success_teleport_lax: bool | None = None
    place_success_physical: bool | None = None
    place_success_physical_lax: bool | None = None
    success_teleport: bool = False
    success_teleport_lax: bool = False
    success_physical: bool = False
    failure_stage: str = ""
    detail: str = ""
    grasp_index: int = -1
    place_index: int = -1
    grasp_energy: float | None = None
    place_energy: float | None = None
    selection: dict = dataclasses.field(default_factory=dict)
    teleport_reason: str = ""
    physical_reason: str = ""
    timings: dict = dataclasses.field(default_factory=dict)
    poses: dict = dataclasses.field(default_factory=dict)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class EpisodeConfig:
    """Settings of one episode's host side.

    Attributes:
      select: candidate selection.
      physical: run the place motion and the physical check; False stops after the grasp check
        (the reference's protocol: physical grasp, teleport place check), and failure_stage then
        describes the teleport pipeline.
      motion_overrides: fields of envs.robot.MotionConfig to override (the IK config always gets
        the scene's collision geoms).
    """

    select: SelectConfig = dataclasses.field(default_factory=SelectConfig)
    physical: bool = True
    motion_overrides: tuple[tuple[str, Any], ...] = ()


# A finger opening above this after closing counts as something grasped: a mug or bowl rim is
# 3-6 mm thick, so each finger stops 1.5-3 mm from closed, below envs.robot's default 2 mm
# (the same value as envs/demonstrator.py; with 2 mm every thin-rim bowl grasp read as empty).
EMPTY_CLOSE_M = 0.0005


# Free moves at 0.3 of the joint speed limits (envs.robot's default 0.6): replaying the 9 physical
# place misses of bottles (upright, second GPU evaluation) at 0.3, 4 succeeded (the bottle had
# turned or slipped in the hand during the fast transport); 16 of 16 successful bottle and 16 of
# 16 successful mug trials still succeeded. No gain on bowls (2 of 14 either way).
POLICY_SPEED_SCALE = 0.3


def motion_config(scene: scene_lib.Scene, cfg: EpisodeConfig) -> robot.MotionConfig:
    """The motion settings of an episode: defaults with hand-vs-environment collision IK,
    EMPTY_CLOSE_M, POLICY_SPEED_SCALE, and release where the place line is blocked (a mug's
    handle meets the peg before the predicted pose; replaying the 20 upright-mug `place_blocked`
    trials of the second GPU evaluation, 5 then hung on the peg; the physical check decides),
    then cfg.motion_overrides."""
    kw = {"ik": robot.ik_config_for_scene(scene), "empty_close_m": EMPTY_CLOSE_M,
          "release_when_blocked": True, "speed_scale": POLICY_SPEED_SCALE}
    kw.update(dict(cfg.motion_overrides))
    return robot.MotionConfig(**kw)


def preplace_offset(scene: scene_lib.Scene, task: str) -> np.ndarray:
    """(3,) pre-place offset from the place pose, world metres: the task's approach
    (Task.preplace_offset_world, as the demonstrator's; a mug comes in along the peg, threading
    the handle, others from above)."""
    return tasks.get(task).preplace_offset_world(scene.cfg)


class EpisodeInputs(NamedTuple):
    """What one episode's host side needs besides the scene.

    Attributes:
      cloud_world: (N, 3) observed cloud, or None when there was none (no_cloud).
      T_world_tcp_grasp: (Mg, 4, 4) all grasp starts (from the solve).
      grasp_energy: (Mg,).
      T_rel: (Mp, 4, 4) all place starts' object motions.
      place_energy: (Mp,).
    """

    cloud_world: np.ndarray | None
    T_world_tcp_grasp: np.ndarray | None
    grasp_energy: np.ndarray | None
    T_rel: np.ndarray | None
    place_energy: np.ndarray | None


_MOTION_STAGE = {
    "ik_pregrasp": "ik", "ik_grasp": "ik", "ik_lift": "ik", "pregrasp_blocked": "blocked",
    "grasp_blocked": "blocked", "lift_blocked": "blocked", "grasp_empty": "grasp_miss",
    "lift_dropped": "grasp_slip", "ik_preplace": "ik_place", "ik_place": "ik_place",
    "ik_retreat": "ik_place", "preplace_blocked": "place_blocked",
    "place_blocked": "place_blocked", "retreat_blocked": "place_blocked",
}


def execute_and_check(scene: scene_lib.Scene, task: str, record: EpisodeRecord,
                      sel: Selection, cfg: EpisodeConfig, T_world_obj_start: np.ndarray,
                      cloud_world: np.ndarray, log: robot.TrajectoryLog | None = None,
                      on_phase=None, preclose_m: float | None = None) -> robot.Executor:
    """Teleport check, then grasp, lift (grasp check), place, release and the physical check
    (the last two only with cfg.physical).

    Fills `record` in place and returns the Executor (its log holds the trajectory).
    `on_phase(name, scene)`, if given, is called after each phase that ran: "grasp", "lift",
    "place" (released, retreated) and "settled" (after the physical check's physics).
    `preclose_m` overrides the first closing stage's opening (default: from the cloud).
    """
    def phase_done(name):
        if on_phase is not None:
            on_phase(name, scene)

    t0 = time.perf_counter()
    tele = tasks.check_place_teleport(scene, task, sel.T_world_obj_place)
    record.place_success_teleport = bool(tele.success)
    record.place_success_teleport_lax = bool(tele.success_lax)
    record.teleport_reason = tele.reason
    record.timings["teleport"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    mcfg = motion_config(scene, cfg)
    ex = robot.Executor(scene, mcfg, log)
    ex.log.next_t = float(scene.data.time)
    preclose = (preclose_opening(sel.T_world_tcp_grasp, cloud_world, hand_boxes(scene.model))
                if preclose_m is None else float(preclose_m))
    record.selection["preclose_m"] = preclose
    r = robot.grasp(ex, sel.T_world_tcp_grasp, preclose)  # two-stage close: holds thin rims
    phase_done("grasp")
    if r.success:
        r = robot.lift(ex)
        phase_done("lift")
    if not r.success and r.reason != "lift_dropped":
        record.failure_stage = _MOTION_STAGE.get(r.reason, "ik")
        record.detail = r.reason
    else:
        g = tasks.check_grasp(scene, T_world_obj_start)
        record.grasp_success = bool(g.success)
        if not g.success:
            record.failure_stage = "grasp_slip" if r.reason == "lift_dropped" else "grasp_miss"
            record.detail = r.reason or g.reason
        elif not cfg.physical:
            if not record.place_success_teleport:
                record.failure_stage, record.detail = "place_miss", tele.reason
        else:
            p = robot.place(ex, sel.T_world_tcp_place, preplace_offset(scene, task))
            phase_done("place")
            released = p.reason == "place_blocked_released"
            if not p.success and p.reason not in ("ik_retreat", "retreat_blocked") and \
                    not released:
                record.failure_stage = _MOTION_STAGE.get(p.reason, "ik_place")
                record.detail = p.reason
                record.place_success_physical = False
            else:
                if scene_lib.is_held(scene):
                    scene_lib.hold_object(scene, False)
                # The settling is logged like the motions (read-only: physics unchanged).
                idx = robot.robot_index(scene.model)
                phys = tasks.check_place_physical(
                    scene, task, on_step=lambda sc: ex.log.maybe_record(sc, idx))
                phase_done("settled")
                record.place_success_physical = bool(phys.success)
                record.place_success_physical_lax = bool(phys.success_lax)
                record.physical_reason = phys.reason
                if released:
                    record.detail = "place_blocked_released"
                if not phys.success:
                    record.failure_stage = "place_miss"
                    record.detail = phys.reason + (" (place_blocked_released)" if released
                                                   else "")
    record.success_teleport = bool(record.grasp_success and record.place_success_teleport)
    record.success_teleport_lax = bool(record.grasp_success and
                                       record.place_success_teleport_lax)
    record.success_physical = bool(record.grasp_success and record.place_success_physical)
    record.timings["execute"] = time.perf_counter() - t0
    record.poses["T_world_obj_final"] = scene_lib.get_object_pose(scene).tolist()
    record.timings["ik"] = ex.ik_s
    record.timings["physics"] = ex.physics_s
    record.timings["sim"] = float(scene.data.time)
    return ex


def run_host_episode(scene: scene_lib.Scene, task: str, inputs: EpisodeInputs,
                     record: EpisodeRecord, cfg: EpisodeConfig, T_world_obj_start: np.ndarray,
                     writer=None) -> EpisodeRecord:
    """Selection, execution and checks for a solved trial (the evaluation's phase 3).

    Args:
      scene: the trial's scene, reset with the object held at T_world_obj_start.
      task: a registered task name (tasks.TASKS).
      inputs: cloud and solve outputs (None fields: the earlier stage failed, recorded already).
      record: the record to fill (its failure_stage may already be set, e.g. "no_cloud").
      cfg: episode settings.
      T_world_obj_start: (4, 4).
      writer: optional EpisodeWriter (already opened); poses, trajectory and outcome are logged.

    Returns:
      The record.
    """
    if record.failure_stage:
        return record
    ge = np.asarray(inputs.grasp_energy, np.float64)
    pe = np.asarray(inputs.place_energy, np.float64)
    if not (np.any(np.isfinite(ge)) and np.any(np.isfinite(pe))):
        record.failure_stage = "optimisation"
        record.detail = "every start's energy is NaN/inf"
        return record
    t0 = time.perf_counter()
    mcfg = motion_config(scene, cfg)
    sel = select_candidates(scene, task, np.asarray(inputs.T_world_tcp_grasp), ge,
                            np.asarray(inputs.T_rel), pe, np.asarray(inputs.cloud_world),
                            T_world_obj_start, cfg.select, mcfg.ik, mcfg.pregrasp_offset_m,
                            motion=mcfg, preplace_offset_world=preplace_offset(scene, task))
    record.timings["select"] = time.perf_counter() - t0
    record.grasp_index, record.place_index = sel.grasp_index, sel.place_index
    record.grasp_energy = float(ge[sel.grasp_index])
    record.place_energy = float(pe[sel.place_index])
    record.selection = {"enabled": cfg.select.enabled, "fallback": sel.fallback,
                        "rejected": dict(sel.rejected), "ik_checks": sel.ik_checks}
    record.poses.update({"T_world_obj_start": np.asarray(T_world_obj_start).tolist(),
                         "T_world_tcp_grasp": sel.T_world_tcp_grasp.tolist(),
                         "T_world_tcp_place": sel.T_world_tcp_place.tolist(),
                         "T_world_obj_place": sel.T_world_obj_place.tolist()})
    playback = None
    if writer is not None:
        from envs import episode_playback

        writer.log_pose("grasp", sel.T_world_tcp_grasp)
        writer.log_pose("place", sel.T_world_tcp_place)
        playback = episode_playback.PlaybackRecorder(scene.model, mcfg.log_hz)
    execute_and_check(scene, task, record, sel, cfg, T_world_obj_start,
                      np.asarray(inputs.cloud_world), log=playback,
                      on_phase=None if playback is None else playback.on_phase)
    if writer is not None:
        log_execution(writer, scene, record, playback)
    return record


# ----------------------------------------------------------------------------------------------
# MCAP logging helpers
# ----------------------------------------------------------------------------------------------


def log_observation(writer, scene: scene_lib.Scene, images, cloud_world) -> None:
    """Scene primitives, depth images (CameraImages) and the cloud at sim time 0."""
    from envs import episode_log

    mujoco.mj_forward(scene.model, scene.data)
    geoms = scene.table_geoms | scene.rack_geoms | scene.shelf_geoms
    writer.log_scene(episode_log.scene_primitives_from_mujoco(scene.model, scene.data, geoms))
    for img in images or ():
        writer.log_depth(img.camera, img.depth_m)
    if cloud_world is not None:
        writer.log_cloud("/cloud/object", np.asarray(cloud_world, np.float64))


def log_solution(writer, stage: str, query_pts_q: np.ndarray, T_all: np.ndarray,
                 energies: np.ndarray, target_pts_world: np.ndarray,
                 energy_traj: np.ndarray | None = None) -> None:
    """Every start's final query points and energy (and the target points) of one stage.

    Args:
      stage: "grasp" or "place".
      query_pts_q: (Q, 3) query points in their frame.
      T_all: (M, 4, 4) each start's final pose of that frame.
      energies: (M,).
      target_pts_world: (Q, 3) the target's query points (demo 0's, moved to the test cloud).
      energy_traj: optional (M, n_iters).
    """
    q = np.asarray(query_pts_q, np.float64)
    T = np.asarray(T_all, np.float64)
    starts = np.einsum("mij,qj->mqi", T[:, :3, :3], q) + T[:, None, :3, 3]  # (M, Q, 3)
    writer.log_query_points(stage, np.asarray(target_pts_world, np.float64), starts,
                            np.asarray(energies, np.float64),
                            energy_traj=None if energy_traj is None else np.asarray(energy_traj))


def log_execution(writer, scene: scene_lib.Scene, record: EpisodeRecord, playback) -> None:
    """The executed trajectory, and what a viewer needs to play it back (link poses, events,
    colour frames: envs/episode_playback.py), from an `episode_playback.PlaybackRecorder` that
    served as the Executor's log. The wall time taken goes to record.timings["log_playback"];
    colour frames that cannot be rendered (no OpenGL) are left out with a warning."""
    import warnings

    from envs import episode_playback

    t0 = time.perf_counter()
    playback.finish(scene)
    if playback.t:
        writer.log_trajectory(playback.samples(), joint_names=robot.ARM_JOINTS,
                              finger_names=robot.FINGER_JOINTS)
    why = episode_playback.log_playback(writer, scene, playback)
    if why:
        warnings.warn(f"{writer.path}: {why}", RuntimeWarning, stacklevel=2)
    record.timings["log_playback"] = time.perf_counter() - t0


def outcome_dict(record: EpisodeRecord) -> dict:
    """The EpisodeWriter outcome of a record."""
    timings = {k: float(v) for k, v in record.timings.items() if v is not None}
    return {"grasp_success": bool(record.grasp_success),
            "place_success_teleport": record.place_success_teleport,
            "place_success_physical": record.place_success_physical,
            "failure_reason": (record.failure_stage + (f": {record.detail}" if record.detail
                                                       else "")) if record.failure_stage else "",
            "grasp_index": record.grasp_index, "place_index": record.place_index,  # executed
            "timings": timings,
            "metadata": {"object": record.object_name, "pose_mode": record.pose_mode,
                         "grasp_index": record.grasp_index, "place_index": record.place_index,
                         "selection": record.selection,
                         "success_teleport": record.success_teleport,
                         "success_physical": record.success_physical,
                         "teleport_reason": record.teleport_reason,
                         "physical_reason": record.physical_reason,
                         "detail": record.detail}}


def ensure_parent(path: str | pathlib.Path) -> pathlib.Path:
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


# ----------------------------------------------------------------------------------------------
# Demonstrations and query points
# ----------------------------------------------------------------------------------------------


def fixture_query_points(scene: scene_lib.Scene, task: str, n: int = 500, seed: int = 0
                         ) -> np.ndarray:
    """n points uniform in a box around the fixture's functional part, in the fixture frame.

    The box is the joint bounding box of the fixture's `query_geoms`, adjusted by its
    `query_box` (envs/tasks/fixtures.py). Rack: the peg's box, grown by 2 cm (the handle must go
    around it). Shelf: the plate and the back wall, from 2 cm below the plate top up to the wall
    top (where an object stands). The reference samples its query points in the rack or shelf
    mesh's bounding box; our rack's pole and base are far from where the mug hangs, so the box
    is restricted to the peg.

    Returns:
      (n, 3) float32 metres in the frame of tasks.T_world_fixture.
    """
    mujoco.mj_forward(scene.model, scene.data)
    T_fix = tasks.T_world_fixture(scene, task)
    fixture = tasks.get(task).fixture
    corners = []
    for name in fixture.query_geoms:
        g = mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_GEOM, name)
        if g < 0:
            raise ValueError(f"the scene has no geom {name!r} for task {task!r}")
        prim = env_primitives(scene, [g])[0]
        h = _geom_half_extents(scene.model, g)
        s = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], float)
        corners.append((s * h) @ prim.T_world_geom[:3, :3].T + prim.T_world_geom[:3, 3])
    c = np.concatenate(corners)
    lo, hi = fixture.query_box(c.min(0), c.max(0), scene.cfg)
    pts_world = np.random.default_rng(seed).uniform(lo, hi, (n, 3))
    T_fix_world = np.linalg.inv(T_fix)
    return (pts_world @ T_fix_world[:3, :3].T + T_fix_world[:3, 3]).astype(np.float32)


class DemoSet(NamedTuple):
    """K demonstrations of one task, as the policy needs them.

    Attributes:
      clouds_world: K arrays (N_k, 3): the object cloud at its start pose.
      T_world_tcp_grasp: (K, 4, 4) demonstrated grasp poses.
      T_place_rel: (K, 4, 4) object motions start -> place.
      T_world_fixture: (K, 4, 4) fixture poses.
      query_pts_gripper: (Q, 3) TCP frame, or None (use `gripper_query_points`).
      query_pts_fixture: (Q, 3) fixture frame, or None (use `fixture_query_points`).
      task: the task the demos record, or None when the records do not say.
      source: where the demos came from (a folder), named in error messages; "" if in memory.
    """

    clouds_world: list
    T_world_tcp_grasp: np.ndarray
    T_place_rel: np.ndarray
    T_world_fixture: np.ndarray
    query_pts_gripper: np.ndarray | None = None
    query_pts_fixture: np.ndarray | None = None
    task: str | None = None
    source: str = ""


def _field(obj, names: Sequence[str], what: str, where: str, required: bool = True):
    for n in names:
        v = obj.get(n) if isinstance(obj, dict) else getattr(obj, n, None)
        if v is not None:
            return v
    if required:
        raise ValueError(f"{where} has no {what} (looked for {list(names)}); re-record it "
                         "with python -m experiments.collect_demos")
    return None


def _record_task(d, where: str, task: str | None) -> str | None:
    """The record's task (checked against `task` when both are known)."""
    rec_task = _field(d, ("task",), "task", where, required=False)
    if rec_task is not None:
        rec_task = str(rec_task)
        if rec_task not in tasks.TASKS:
            raise ValueError(f"{where}: task {rec_task!r} is not one of {tasks.names()}")
        if task is not None and rec_task != task:
            raise ValueError(f"{where} is a {rec_task!r} demonstration, not {task!r}; one demo "
                             "set holds one task's demonstrations")
    return rec_task


def demo_set_from_records(demos: Sequence[Any], task: str | None = None,
                          source: str = "") -> DemoSet:
    """A DemoSet from demonstration records (objects or dicts with the fields of
    envs.demonstrator's demos: the start cloud, T_world_tcp_grasp, T_world_obj_start,
    T_world_obj_place and T_world_fixture; optional query points, task and success flags).

    Checked (docs/DEMOS.md "Validation"): metric (N, 3) clouds, rigid metric transforms, success
    flags True where recorded, and one task for all records (`task`, else the first record's).

    Args:
      demos: the records.
      task: the task they must be of (None: whatever the records say, the same for all).
      source: named in error messages (e.g. the folder).

    Raises:
      ValueError: naming the record (and `source`) and what is wrong.
    """
    if len(demos) == 0:
        raise ValueError(f"no demonstrations given{' in ' + source if source else ''}; record "
                         "some with python -m experiments.collect_demos")
    if task is not None and task not in tasks.TASKS:
        raise ValueError(f"unknown task {task!r}; choose one of {tasks.names()}")
    clouds, Tg, Trel, Tf = [], [], [], []
    for i, d in enumerate(demos):
        where = f"{source + ': ' if source else ''}demonstration {i}"
        task = _record_task(d, where, task) or task
        for flag in ("grasp_success", "place_success_physical"):
            v = _field(d, (flag,), flag, where, required=False)
            if v is not None and not bool(v):
                raise ValueError(f"{where} is marked failed ({flag} False); the policy learns "
                                 "from successful demonstrations only")
        cloud = _field(d, ("cloud_world", "cloud", "points_world"), "start cloud", where)
        clouds.append(validate.point_cloud(cloud, where=f"{where} cloud"))
        Tg.append(_field(d, ("T_world_tcp_grasp", "T_world_grasp"), "grasp pose", where))
        T_rel = _field(d, ("T_place_rel",), "place motion", where, required=False)
        if T_rel is None:
            T0 = validate.rigid_transform(
                _field(d, ("T_world_obj_start", "T_world_obj"), "object start pose", where),
                where=f"{where} T_world_obj_start")
            T1 = validate.rigid_transform(
                _field(d, ("T_world_obj_place",), "object place pose", where),
                where=f"{where} T_world_obj_place")
            T_rel = T1 @ np.linalg.inv(T0)
        Trel.append(T_rel)
        Tf.append(_field(d, ("T_world_fixture",), "fixture pose", where))
        for name, stack in (("T_world_tcp_grasp", Tg), ("T_place_rel", Trel),
                            ("T_world_fixture", Tf)):
            stack[-1] = validate.rigid_transform(stack[-1], where=f"{where} {name}",
                                                 max_translation_m=validate.MAX_TRANSLATION_M)
    where0 = f"{source + ': ' if source else ''}demonstration 0"
    qg = _field(demos[0], ("query_pts_gripper_tcp", "query_pts_gripper"), "gripper query points",
                where0, required=False)
    qf = _field(demos[0], ("query_pts_fixture",), "fixture query points", where0, required=False)
    if qg is not None:
        qg = validate.query_points(qg, where=f"{where0} query_pts_gripper_tcp")
    if qf is not None:
        qf = validate.query_points(qf, where=f"{where0} query_pts_fixture")
    return DemoSet(clouds, np.stack(Tg), np.stack(Trel), np.stack(Tf), qg, qf, task, source)


def load_demo_set(folder: str | pathlib.Path, task: str | None = None) -> DemoSet:
    """The demonstrations in `folder` (envs.demonstrator.load_demos) as a DemoSet.

    Every file records its task: with `task`, each must be of it; without, all must be of one
    task. Files marked failed are refused.
    """
    from envs import demonstrator  # written by another engineer; imported when demos are used

    if task is not None and task not in tasks.TASKS:
        raise ValueError(f"unknown task {task!r}; choose one of {tasks.names()}")
    folder = pathlib.Path(folder)
    if not folder.is_dir():
        raise ValueError(f"demo folder {folder} does not exist; record demos with "
                         "python -m experiments.collect_demos (shipped ones live in "
                         "demos/<task>/)")
    return demo_set_from_records(demonstrator.load_demos(folder, task), task, str(folder))


def targets_from_demos(params, net_cfg, policy_cfg, demos: DemoSet, scene: scene_lib.Scene,
                       task: str):
    """ndfjax.policy.Targets of a DemoSet (query points from the demos, else the defaults).

    Raises:
      ValueError: the demos are of another task than `task`, or `policy.build_targets` rejects
        them (the message names `demos.source`).
    """
    from ndfjax import policy  # JAX: imported here so that evaluation workers stay JAX-free

    where = demos.source or "the demonstrations"
    if demos.task is not None and demos.task != task:
        raise ValueError(f"{where} are {demos.task!r} demonstrations, not {task!r}")
    qg = demos.query_pts_gripper
    qf = demos.query_pts_fixture
    if qg is None:
        qg = gripper_query_points(scene.model, policy_cfg.n_query_points)
    if qf is None:
        qf = fixture_query_points(scene, task, policy_cfg.n_query_points)
    try:
        return policy.build_targets(params, net_cfg, policy_cfg, demos.clouds_world,
                                    demos.T_world_tcp_grasp, qg, demos.T_place_rel,
                                    demos.T_world_fixture, qf)
    except ValueError as err:
        raise ValueError(f"{where}: {err}") from err


# ----------------------------------------------------------------------------------------------
# One full episode (observation, solve, host side, log)
# ----------------------------------------------------------------------------------------------


def observe(scene: scene_lib.Scene, render_cfg, seed: int):
    """(envs.render.ObjectCloud, "") of the scene, or (None, why) when the object is not seen.

    The "gl" backend falls back to "raycast" (same images, slower) when no GL context exists.
    """
    from envs import render

    mujoco.mj_forward(scene.model, scene.data)
    try:
        cams = render.DepthCameras(scene, render_cfg)
    except RuntimeError:  # no OpenGL context (MUJOCO_GL unset on a headless machine): rays
        cams = render.DepthCameras(scene, dataclasses.replace(render_cfg, backend="raycast"))
    with cams:
        try:
            return render.object_cloud(cams, np.random.default_rng(seed)), ""
        except render.ObjectNotVisible as err:
            return None, str(err)


def run_episode(scene: scene_lib.Scene, task: str, params, net_cfg, policy_cfg, targets,
                T_world_obj_start: np.ndarray, key, *, record: EpisodeRecord,
                episode_cfg: EpisodeConfig | None = None, render_cfg=None,
                mcap_path: str | pathlib.Path | None = None) -> EpisodeRecord:
    """One whole episode in-process: observe, solve, select, execute, check, log.

    The solve is `ndfjax.policy.solve_trial`, i.e. the evaluation's `solve_trials` with one
    trial: for the same cloud, key and policy config the poses equal the evaluation's.

    Args:
      scene: the scene, reset with the object held at T_world_obj_start.
      task: a registered task name (tasks.TASKS).
      params, net_cfg: the network.
      policy_cfg: ndfjax.policy.PolicyConfig.
      targets: ndfjax.policy.Targets.
      T_world_obj_start: (4, 4).
      key: the solve's PRNG key.
      record: a fresh EpisodeRecord (trial, seed, task, ...).
      episode_cfg: host-side settings (default EpisodeConfig()).
      render_cfg: envs.render.RenderConfig (default: n_points = policy_cfg.n_cloud_points).
      mcap_path: write the episode log there.

    Returns:
      The filled record.
    """
    from envs import episode_log, render
    from ndfjax import policy

    episode_cfg = EpisodeConfig() if episode_cfg is None else episode_cfg
    if render_cfg is None:
        render_cfg = render.RenderConfig(n_points=policy_cfg.n_cloud_points)
    writer = None
    if mcap_path is not None:
        writer = episode_log.EpisodeWriter(
            ensure_parent(mcap_path), task=task, seed=int(record.seed),
            metadata={"trial": record.trial, "object": record.object_name,
                      "object_category": tasks.get(task).category,
                      "pose_mode": record.pose_mode})
    try:
        t0 = time.perf_counter()
        obs, why = observe(scene, render_cfg, int(record.seed) * 100_003 + int(record.trial))
        record.timings["render"] = time.perf_counter() - t0
        cloud = None if obs is None else obs.points_world
        if writer is not None:
            log_observation(writer, scene, None if obs is None else obs.images, cloud)
        if obs is None:
            record.failure_stage, record.detail = "no_cloud", why
        else:
            t0 = time.perf_counter()
            T_fix = tasks.T_world_fixture(scene, task)
            # The evaluation's function (policy.solve_trials), so both return the same poses.
            sol = policy.solve_trial(params, net_cfg, policy_cfg, targets, cloud, T_fix, key)
            record.timings["solve"] = time.perf_counter() - t0
            if writer is not None:
                log_stages(writer, targets, sol)
            inputs = EpisodeInputs(cloud, sol.T_world_tcp_grasp, sol.grasp_energy, sol.T_rel,
                                   sol.place_energy)
            run_host_episode(scene, task, inputs, record, episode_cfg, T_world_obj_start, writer)
        if writer is not None:
            writer.log_outcome(outcome_dict(record))
            writer.close()
    except BaseException as err:
        if writer is not None:
            writer.abort(err)
        raise
    return record


def log_stages(writer, targets, sol) -> None:
    """Both stages' starts and targets (the target drawn at the test cloud's mean)."""
    c = np.asarray(sol.center_world, np.float64)
    T_p = np.asarray(sol.T_world_fixture_hat) @ np.asarray(targets.T_fixture_p, np.float64)
    log_solution(writer, "grasp", np.asarray(targets.grasp_query_pts), sol.T_world_tcp_grasp,
                 sol.grasp_energy, np.asarray(targets.grasp_demo_pts) + c, sol.grasp_traj)
    log_solution(writer, "place", np.asarray(targets.place_query_pts), T_p, sol.place_energy,
                 np.asarray(targets.place_demo_pts) + c, sol.place_traj)
