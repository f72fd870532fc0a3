"""Hand geometry for the policy's checks: the open hand as boxes, environment primitives, tests.

The Panda hand's collision geoms (palm, fingers, pads; envs.robot.hand_geom_ids) are bounded by
boxes in the TCP frame (`hand_boxes`, from the model's forward kinematics, so they follow
mjcf/panda.xml); the table, rack and shelf geoms are world-posed primitives (`env_primitives`).
Candidate selection (envs/selection.py) asks with them whether a hand pose hits the environment,
how many observed cloud points lie inside the palm or fingers, how many between the pads, and how
far the fingers may first close (`preclose_opening`); the query points (envs/query_points.py) are
drawn in the hand's bounding box.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import mujoco
import numpy as np

from envs import robot
from envs import scene as scene_lib

# The 8 corners of a unit box, x outermost (one order for every bounding box of this module).
_CORNER_SIGNS = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], float)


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


def geom_half_extents(model: mujoco.MjModel, g: int) -> np.ndarray:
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



def geom_box_corners(model: mujoco.MjModel, data: mujoco.MjData, g: int) -> np.ndarray:
    """(8, 3) world corners of the box bounding geom g at its pose in `data`."""
    R = data.geom_xmat[g].reshape(3, 3)
    return (_CORNER_SIGNS * geom_half_extents(model, g)) @ R.T + data.geom_xpos[g]


def box_corners_tcp(box: HandBox) -> np.ndarray:
    """(8, 3) corners of a hand box in the TCP frame."""
    return (_CORNER_SIGNS * box.half_m) @ box.T_tcp_box[:3, :3].T + box.T_tcp_box[:3, 3]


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
        out.append(HandBox(name, T_tcp_world @ T_world_g, geom_half_extents(model, g)))
    return out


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


