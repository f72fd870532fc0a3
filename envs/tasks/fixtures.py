"""The fixtures that tasks place objects on: the mug rack and the shelf (`RACK`, `SHELF`).

Each is a `protocol.Fixture`: how it is built into the scene's MjSpec, its geoms, the height
that the place checks measure from and the box of the policy's fixture query points. Their
dimensions and positions are the scene's layout constants (envs/scene.py: RACK_*, SHELF_*).
Shared place geometry lives here too: `peg_axis_world` (the rack's peg) and `shelf_place_pose`
(an object standing upright on the shelf plate). `FIXTURES` lists these two; a scene with every
fixture (SceneConfig.include_rack_and_shelf) builds those of the registered tasks
(`registry.registered_fixtures()`: these two, then any a task module brings).
"""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np

from envs import scene as scene_lib
from envs.tasks.protocol import Fixture

SHELF_WALL_CLEARANCE_M = 0.008  # gap between a placed object and the shelf's back wall
PLACE_DROP_M = 0.001  # objects are placed this far above the shelf plate
QUERY_MARGIN_M = 0.02  # the query boxes reach 2 cm beyond the functional part


def add_rack(spec: mujoco.MjSpec, scene_cfg: scene_lib.SceneConfig) -> None:
    """Adds the rack (base, pole, one peg; body "rack", geoms "rack_*") at scene_cfg's place."""
    body = spec.worldbody.add_body(name="rack", pos=list(scene_cfg.rack_pos_world))
    kw = dict(material="fixture_mat", contype=1, conaffinity=1)
    body.add_geom(name="rack_base", type=mujoco.mjtGeom.mjGEOM_BOX,
                  size=list(scene_lib.RACK_BASE_HALF), pos=[0, 0, scene_lib.RACK_BASE_HALF[2]],
                  **kw)
    z0 = 2 * scene_lib.RACK_BASE_HALF[2]
    # Capsule end caps: the axis stops one radius short so that the pole top is at 38 cm.
    body.add_geom(name="rack_pole", type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                  size=[scene_lib.RACK_POLE_RADIUS, 0, 0],
                  fromto=[0, 0, z0, 0, 0, scene_lib.RACK_POLE_HEIGHT - scene_lib.RACK_POLE_RADIUS],
                  **kw)
    el = np.deg2rad(scene_lib.RACK_PEG_ELEVATION_DEG)
    dxy = (np.asarray(scene_lib.RACK_PEG_DIR_XY, float)
           / np.linalg.norm(scene_lib.RACK_PEG_DIR_XY))
    direction = np.array([dxy[0] * np.cos(el), dxy[1] * np.cos(el), np.sin(el)])
    start = np.array([0.0, 0.0, scene_lib.RACK_PEG_HEIGHT])
    # The peg starts on the pole axis; it sticks out RACK_PEG_LENGTH from the pole surface.
    end = start + direction * (scene_lib.RACK_POLE_RADIUS + scene_lib.RACK_PEG_LENGTH
                               - scene_lib.RACK_PEG_RADIUS)
    body.add_geom(name="rack_peg", type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                  size=[scene_lib.RACK_PEG_RADIUS, 0, 0], fromto=[*start, *end], **kw)
    body.add_site(name="rack_peg_base", pos=list(start + direction * scene_lib.RACK_POLE_RADIUS),
                  size=[0.005, 0, 0], group=5)
    body.add_site(name="rack_peg_tip", pos=list(end + direction * scene_lib.RACK_PEG_RADIUS),
                  size=[0.005, 0, 0], group=5)


def add_shelf(spec: mujoco.MjSpec, scene_cfg: scene_lib.SceneConfig) -> None:
    """Adds the shelf (plate, back wall, two legs; body "shelf", geoms "shelf_*")."""
    x, y, top = (float(v) for v in scene_cfg.shelf_pos_world)
    px, py, pz = scene_lib.SHELF_PLATE_HALF
    if top <= 2 * pz:
        raise ValueError(f"shelf top height {top} m must be above the plate thickness "
                         f"{2 * pz} m")
    body = spec.worldbody.add_body(name="shelf", pos=[x, y, 0.0])
    kw = dict(material="fixture_mat", contype=1, conaffinity=1)
    body.add_geom(name="shelf_plate", type=mujoco.mjtGeom.mjGEOM_BOX, size=[px, py, pz],
                  pos=[0, 0, top - pz], **kw)
    wall_half = [px, 0.5 * scene_lib.SHELF_WALL_THICKNESS, 0.5 * scene_lib.SHELF_WALL_HEIGHT]
    body.add_geom(name="shelf_wall", type=mujoco.mjtGeom.mjGEOM_BOX, size=wall_half,
                  pos=[0, -py + wall_half[1], top + wall_half[2]], **kw)
    leg_half = 0.5 * (top - 2 * pz)
    for i, sx in enumerate((-1, 1)):
        body.add_geom(name=f"shelf_leg{i}", type=mujoco.mjtGeom.mjGEOM_BOX,
                      size=[0.01, py, leg_half], pos=[sx * (px - 0.01), 0, leg_half], **kw)
    body.add_site(name="shelf_surface", pos=[0, 0, top], size=[0.005, 0, 0], group=5)


def _rack_query_box(lo, hi, scene_cfg):
    # The peg's box, grown: the handle must go around the peg.
    return lo - QUERY_MARGIN_M, hi + QUERY_MARGIN_M


def _shelf_query_box(lo, hi, scene_cfg):
    # Plate and wall, from just below the plate top (where an object stands) to the wall top.
    lo = lo.copy()
    lo[2] = scene_cfg.shelf_pos_world[2] - QUERY_MARGIN_M
    return lo, hi


# The reference samples its query points in the rack or shelf mesh's bounding box; our rack's pole
# and base are far from where the mug hangs, so its box is restricted to the peg.
RACK = Fixture(
    name="rack", build=add_rack,
    reference_height_m=lambda cfg: cfg.rack_pos_world[2] + scene_lib.RACK_PEG_HEIGHT,
    query_geoms=("rack_peg",), query_box=_rack_query_box,
    position_world=lambda cfg: cfg.rack_pos_world)
SHELF = Fixture(
    name="shelf", build=add_shelf, reference_height_m=lambda cfg: cfg.shelf_pos_world[2],
    query_geoms=("shelf_plate", "shelf_wall"), query_box=_shelf_query_box,
    position_world=lambda cfg: cfg.shelf_pos_world)
FIXTURES = (RACK, SHELF)


def peg_axis_world(rack_pos_world: Sequence[float] = scene_lib.RACK_POS_WORLD):
    """The rack peg's axis.

    Args:
      rack_pos_world: (3,) rack base centre, metres.

    Returns:
      (origin (3,), direction (3,)): where the peg axis meets the pole axis, world metres, and the
      unit direction from the pole out to the peg tip.
    """
    el = np.deg2rad(scene_lib.RACK_PEG_ELEVATION_DEG)
    dxy = np.asarray(scene_lib.RACK_PEG_DIR_XY, np.float64)
    dxy = dxy / np.linalg.norm(dxy)
    direction = np.array([dxy[0] * np.cos(el), dxy[1] * np.cos(el), np.sin(el)])
    origin = np.asarray(rack_pos_world, np.float64) + np.array(
        [0.0, 0.0, scene_lib.RACK_PEG_HEIGHT])
    return origin, direction


def shelf_place_pose(params, yaw_rad: float = 0.0,
                     shelf_pos_world: Sequence[float] = scene_lib.SHELF_POS_WORLD) -> np.ndarray:
    """T_world_obj (4, 4) of an object standing upright on the shelf plate, centred.

    Centred along x on the plate; along y in the middle of the free depth between the back wall
    and the front edge, moved forward where needed so that the object's radius clears the wall
    by SHELF_WALL_CLEARANCE_M (a wide bowl then overhangs the front edge, its centre of mass
    still on the plate). The bottom is PLACE_DROP_M above the plate.

    Args:
      params: ndfjax.shapes.ShapeParams of a revolved object (its profile's largest radius is
        the clearance; a mug's handle is not counted: turn it away from the wall with yaw_rad).
      yaw_rad: rotation about world z, radians (irrelevant to a revolved shape, but it fixes
        where the grasped gripper ends up).
      shelf_pos_world: (x, y) of the plate centre and z of its top surface, metres.
    """
    x, y, top = (float(v) for v in shelf_pos_world)
    wall_inner_y = y - scene_lib.SHELF_PLATE_HALF[1] + scene_lib.SHELF_WALL_THICKNESS
    front_y = y + scene_lib.SHELF_PLATE_HALF[1]
    radius = float(np.max(np.asarray(params.profile)[:, 0]))
    y_obj = max(0.5 * (wall_inner_y + front_y), wall_inner_y + radius + SHELF_WALL_CLEARANCE_M)
    T = scene_lib.object_on_table_pose(yaw_rad, (x, y_obj))
    T[2, 3] = top + PLACE_DROP_M
    return T


def from_above_offset(scene_cfg=None) -> np.ndarray:
    """(3,) pre-place offset straight above the place pose: 10 cm (shelf tasks)."""
    return np.array([0.0, 0.0, 0.10])
