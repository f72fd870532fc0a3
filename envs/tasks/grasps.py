"""The scripted expert's grasp geometry, shared by the task modules' `expert_plans`.

The expert knows each training instance's true geometry (ndfjax.shapes.semantic_frames, the
shape's SDF). Grasp poses are T_world_tcp (tcp: z = approach, y = the fingers' closing line, origin
between the pad centres):
  * `rim_grasps`: top-down on the rim of a mug or bowl, one finger in the cavity and one outside,
    closing radially, the pads centred on the wall;
  * `side_grasp` at `bottle_grasp_height`: from the side, closing horizontally across a bottle's
    neck when the neck is tall enough for the pads (2.2 cm), else across the upper body when it
    fits the gripper's 8 cm opening (diameter <= 7 cm), else no grasp.
A `Plan` is one candidate: the grasp, the object's place pose, the pre-place offset and the
first closing stage's opening; envs.demonstrator checks its IK and executes it.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ndfjax import shapes

RIM_GRASP_DEPTH_M = 0.012  # tcp (pad centre) below the rim top for rim grasps
PAD_HALF_HEIGHT_M = 0.009  # the pads' half extent along the approach axis (mjcf/panda.xml)
FINGER_TIP_BEYOND_TCP_M = 0.009  # the finger tips reach this far past the tcp along the approach
BOTTLE_MIN_NECK_M = 0.022  # neck height that fits the pads (18 mm) with 2 mm to spare each side
BOTTLE_MAX_BODY_DIAMETER_M = 0.07  # a body grasp leaves >= 5 mm per finger of the 8 cm opening
# Closing in one go drives the pads at ~0.7 m/s into a 3-6 mm rim; on sloped bowl walls they then
# tunnel through the thin convex wall pieces (seen in 8 of 18 bowl episodes). The expert first
# closes to this gap from the surface, then squeezes.
PRECLOSE_GAP_M = 0.003
MUG_MIN_GRASP_ANGLE_FROM_HANDLE_DEG = 35.0  # keep the hand clear of the handle


def wall_radii(params: shapes.ShapeParams, z_obj: float, step_m: float = 2.5e-4):
    """(inner, outer) radius of the outermost material interval at height z, object frame.

    Read along the object's +y direction (never the mug handle's side) from the shape's SDF.

    Raises:
      ValueError: no material at that height.
    """
    r = np.arange(0.0, 0.15, step_m)
    pts = np.stack([np.zeros_like(r), r, np.full_like(r, z_obj)], -1)
    inside = shapes.sdf_np(params, pts) < 0
    if not inside.any():
        raise ValueError(f"no material at height {z_obj:.4f} m of this object")
    i_out = int(np.nonzero(inside)[0][-1])
    i_in = i_out
    while i_in > 0 and inside[i_in - 1]:
        i_in -= 1
    return float(r[i_in]), float(r[i_out])


def _tcp_frame(z_world: np.ndarray, y_world: np.ndarray, p_world: np.ndarray) -> np.ndarray:
    z = z_world / np.linalg.norm(z_world)
    y = y_world - np.dot(y_world, z) * z
    y /= np.linalg.norm(y)
    T = np.eye(4)
    T[:3, :3] = np.stack([np.cross(y, z), y, z], axis=1)
    T[:3, 3] = p_world
    return T


def rim_grasps(params: shapes.ShapeParams, T_world_obj: np.ndarray,
               radial_dirs_obj: list[np.ndarray]) -> tuple[list[np.ndarray], float]:
    """Top-down rim grasps (4, 4) T_world_tcp, one per radial direction and finger order, and
    the wall's half thickness at the tcp height (m).

    The tcp sits RIM_GRASP_DEPTH_M below the rim (less for shallow objects, keeping the finger
    tips 4 mm above the table) at the middle of the wall at that height; z = -object z,
    y = +-radial direction.

    Args:
      params: a mug or bowl.
      T_world_obj: (4, 4) object pose (upright).
      radial_dirs_obj: unit horizontal directions (3,) from the axis to the grasp points, object
        frame.

    Returns:
      (grasps, wall_half_thickness_m).
    """
    rim_z = float(shapes.semantic_frames(params)["rim_center"][2])
    depth = float(np.clip(rim_z - FINGER_TIP_BEYOND_TCP_M - 0.004, 0.004, RIM_GRASP_DEPTH_M))
    z_tcp = rim_z - depth
    r_in, r_out = wall_radii(params, z_tcp)
    r_mid = 0.5 * (r_in + r_out)
    R, t = T_world_obj[:3, :3], T_world_obj[:3, 3]
    out = []
    for e in radial_dirs_obj:
        e = np.asarray(e, np.float64) / np.linalg.norm(e)
        p_world = R @ np.array([r_mid * e[0], r_mid * e[1], z_tcp]) + t
        for sign in (1.0, -1.0):
            out.append(_tcp_frame(-R[:, 2], sign * (R @ e), p_world))
    return out, 0.5 * (r_out - r_in)


def bottle_grasp_height(params: shapes.ShapeParams) -> float | None:
    """Height (object frame, m) of a horizontal side grasp of a bottle, or None if none fits."""
    f = shapes.semantic_frames(params)
    nb, nt = float(f["neck_bottom_height"]), float(f["neck_top_height"])
    if nt - nb >= BOTTLE_MIN_NECK_M:
        return 0.5 * (nb + nt)
    if 2.0 * float(f["body_radius"]) <= BOTTLE_MAX_BODY_DIAMETER_M:
        return float(f["shoulder_height"]) - 0.015
    return None


def side_grasp(T_world_obj: np.ndarray, z_obj: float, approach_yaw_rad: float,
               pitch_rad: float = 0.0) -> np.ndarray:
    """Side grasp T_world_tcp across the object's axis at height z_obj, closing horizontally.

    Approach (tcp z) along world (cos yaw cos pitch, sin yaw cos pitch, -sin pitch) (pitch > 0
    tilts it downward), closing line (tcp y) horizontal, tcp x pointing down.
    """
    c = np.cos(pitch_rad)
    a = np.array([np.cos(approach_yaw_rad) * c, np.sin(approach_yaw_rad) * c, -np.sin(pitch_rad)])
    p = T_world_obj[:3, :3] @ np.array([0.0, 0.0, z_obj]) + T_world_obj[:3, 3]
    return _tcp_frame(a, np.cross(np.array([0.0, 0.0, 1.0]), a), p)


@dataclasses.dataclass(frozen=True)
class Plan:
    """One candidate of the expert.

    Attributes:
      T_world_tcp_grasp: (4, 4) grasp pose.
      T_world_obj_place: (4, 4) the object's place pose.
      preplace_offset_world: (3,) pre-place offset from the place pose (world, m).
      preclose_m: each finger's opening for the first, gentle closing stage: PRECLOSE_GAP_M
        beyond the half width of what the pads will pinch.
      label: a name for logs.
    """

    T_world_tcp_grasp: np.ndarray
    T_world_obj_place: np.ndarray
    preplace_offset_world: np.ndarray
    preclose_m: float
    label: str

    def T_place_rel(self, T_world_obj_start: np.ndarray) -> np.ndarray:
        return self.T_world_obj_place @ np.linalg.inv(T_world_obj_start)

    def T_world_tcp_place(self, T_world_obj_start: np.ndarray) -> np.ndarray:
        return self.T_place_rel(T_world_obj_start) @ self.T_world_tcp_grasp


def yaw_of(T: np.ndarray) -> float:
    """Rotation of a pose about world z, radians (of its x axis' horizontal part)."""
    return float(np.arctan2(T[1, 0], T[0, 0]))
