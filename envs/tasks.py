"""The three ndfjax tasks, their place targets and their success checks.

Tasks (as in the reference system):
  mug     hang a mug on the rack's peg by its handle;
  bowl    put a bowl upright on the shelf;
  bottle  put a bottle upright on the shelf.

Success checks, written to be physically honest (each reads MuJoCo contacts and poses, nothing
is assumed from the commanded motion):
  * `check_grasp`: after closing and lifting with the hold released, the object is within
    GRASP_PAD_TOL_M (2 mm, as in the reference) of BOTH finger pads, touches no table geom and
    has risen at least GRASP_MIN_RAISE_M above its start.
  * `check_place_teleport` (the reference's place check): every contact off except object vs
    fixture (rack or shelf), the object reset to the predicted place pose with zero velocity,
    TELEPORT_DURATION_S (1 s) of physics; success if the object then touches the fixture and is
    still near it (its height above `TaskSpec.min_height_m`, so an object that slid off and came
    to rest on the rack's floor plate does not count) and, for bowl and bottle, is upright (the
    same UPRIGHT_MAX_TILT_DEG as the physical check: an upside-down bottle resting on the shelf
    fails). The scene's state is restored afterwards. The reference's own check has no upright
    condition; `PlaceCheck.success_lax` is that check, reported beside ours.
  * `check_place_physical`: the full execution's check, after release: PHYSICAL_SETTLE_S (4 s) of
    physics with every contact on; success if the object touches the fixture, touches neither
    table, floor nor robot, is still near the fixture, and, for bowl and bottle, is upright: the
    object z axis within UPRIGHT_MAX_TILT_DEG (25 degrees) of world z.

Place geometry: the mug's handle hole (`shapes.semantic_frames` T_obj_handle) is centred on the
peg axis, the hole axis along the peg, the mug turned about the peg so that its centre of mass
hangs straight below the hole (the equilibrium, so the mug barely swings when released). Bowl
and bottle stand upright on the shelf plate, centred along x and as close to the middle of the
free depth in front of the back wall as their radius allows.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import mujoco
import numpy as np

from envs import scene as scene_lib
from ndfjax import shapes

TASKS = scene_lib.TASKS

GRASP_PAD_TOL_M = 0.002  # object within 2 mm of a pad counts as touching it, as in the reference
GRASP_MIN_RAISE_M = 0.05  # the lift is 0.15 m; a grasped object rises with it
TELEPORT_DURATION_S = 1.0  # as in the reference
PHYSICAL_SETTLE_S = 4.0  # as in the reference's physical execution log
UPRIGHT_MAX_TILT_DEG = 25.0
# Where the mug's hole centre sits on the peg: distance along the peg axis from the pole axis (m).
# The peg sticks out 0.15 m from the pole surface (0.175 m from its axis); 0.11 m leaves the
# handle ring clear of both the pole and the tip.
MUG_HOLE_ALONG_PEG_M = 0.11
# Pre-place offset of the mug: back out along the peg, beyond the tip, so that the straight
# place motion threads the handle onto the peg.
MUG_PREPLACE_ALONG_PEG_M = 0.12
SHELF_WALL_CLEARANCE_M = 0.008  # gap between a placed object and the shelf's back wall
PLACE_DROP_M = 0.001  # objects are placed this far above the shelf plate


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """What a task is.

    Attributes:
      name: one of TASKS.
      category: ndfjax.shapes category of its objects.
      fixture: "rack" or "shelf".
      upright_required: both place checks (teleport and physical) require an upright object.
      min_height_margin_m: the object's centre of mass must stay above the fixture's reference
        height (rack: the peg's height at the pole; shelf: the plate top) minus this margin.
    """

    name: str
    category: str
    fixture: str
    upright_required: bool
    min_height_margin_m: float


TASK_SPECS = {
    # A hung mug's centre of mass is at most ~0.1 m below the hole, which is above the peg base.
    "mug": TaskSpec("mug", "mug", "rack", upright_required=False, min_height_margin_m=0.15),
    # An object standing on the plate has its centre of mass above the plate top.
    "bowl": TaskSpec("bowl", "bowl", "shelf", upright_required=True, min_height_margin_m=0.0),
    "bottle": TaskSpec("bottle", "bottle", "shelf", upright_required=True, min_height_margin_m=0.0),
}


def task_spec(task: str) -> TaskSpec:
    """The TaskSpec of a task name; ValueError naming the choices otherwise."""
    if task not in TASK_SPECS:
        raise ValueError(f"unknown task {task!r}; choose one of {TASKS}")
    return TASK_SPECS[task]


# ----------------------------------------------------------------------------------------------
# Fixtures and place targets


def fixture_geoms(scene: scene_lib.Scene, task: str) -> frozenset[int]:
    """Geom ids of the task's fixture (rack or shelf) in the scene."""
    spec = task_spec(task)
    geoms = scene.rack_geoms if spec.fixture == "rack" else scene.shelf_geoms
    if not geoms:
        raise ValueError(f"the scene has no {spec.fixture}; build it with SceneConfig(task="
                         f"{task!r}) or include_rack_and_shelf=True")
    return geoms


def T_world_fixture(scene: scene_lib.Scene, task: str) -> np.ndarray:
    """(4, 4) pose of the fixture body ("rack" or "shelf") in the world.

    The rack frame is at the centre of its base on the table; the shelf frame is on the table
    below the plate centre (the plate top is SceneConfig.shelf_pos_world[2] above it); both have
    world-aligned axes.
    """
    name = task_spec(task).fixture
    body = mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_BODY, name)
    if body < 0:
        raise ValueError(f"the scene has no body {name!r}")
    T = np.eye(4)
    T[:3, :3] = scene.data.xmat[body].reshape(3, 3)
    T[:3, 3] = scene.data.xpos[body]
    return T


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


def mug_place_pose(params: shapes.ShapeParams, com_obj: np.ndarray | None = None,
                   rack_pos_world: Sequence[float] = scene_lib.RACK_POS_WORLD,
                   hole_along_peg_m: float = MUG_HOLE_ALONG_PEG_M) -> np.ndarray:
    """T_world_obj (4, 4) of a mug hung on the peg: handle hole centred on the peg axis.

    The handle frame's z (the hole axis) points along the peg toward the pole, its origin (the
    hole centre) lies on the peg axis `hole_along_peg_m` from the pole axis, and the mug is turned
    about the peg so that its centre of mass lies straight below the hole (in the plane across the
    peg), where gravity exerts no torque about the peg.

    Args:
      params: a mug's ShapeParams.
      com_obj: (3,) centre of mass in the object frame; None computes it from shapes.mesh.
      rack_pos_world: (3,) rack base centre, metres.
      hole_along_peg_m: hole centre's distance from the pole axis along the peg, metres.
    """
    if shapes.category_name(params) != "mug":
        raise ValueError(f"mug_place_pose needs a mug, got a {shapes.category_name(params)}")
    frames = shapes.semantic_frames(params)
    T_obj_handle = frames["T_obj_handle"]
    if com_obj is None:
        com_obj = np.asarray(shapes.mesh(params).center_mass)
    origin, d = peg_axis_world(rack_pos_world)
    up = np.array([0.0, 0.0, 1.0])
    u = up - np.dot(up, d) * d  # world up, projected across the peg
    u /= np.linalg.norm(u)
    # Base frame B: x = u (from the mug body toward the handle = up), z = -d (hole axis).
    z_b = -d
    x_b = u
    R_world_b = np.stack([x_b, np.cross(z_b, x_b), z_b], axis=1)
    # Centre of mass relative to the hole, in the handle frame; turn about z by alpha so that its
    # component across the hole axis points along -x_B (straight down across the peg).
    c_h = T_obj_handle[:3, :3].T @ (np.asarray(com_obj, np.float64) - T_obj_handle[:3, 3])
    alpha = np.pi - np.arctan2(c_h[1], c_h[0])
    ca, sa = np.cos(alpha), np.sin(alpha)
    Rz = np.array([[ca, -sa, 0.0], [sa, ca, 0.0], [0.0, 0.0, 1.0]])
    T_world_handle = np.eye(4)
    T_world_handle[:3, :3] = R_world_b @ Rz
    T_world_handle[:3, 3] = origin + hole_along_peg_m * d
    return T_world_handle @ np.linalg.inv(T_obj_handle)


def shelf_place_pose(params: shapes.ShapeParams, yaw_rad: float = 0.0,
                     shelf_pos_world: Sequence[float] = scene_lib.SHELF_POS_WORLD) -> np.ndarray:
    """T_world_obj (4, 4) of an object standing upright on the shelf plate, centred.

    Centred along x on the plate; along y in the middle of the free depth between the back wall
    and the front edge, moved forward where needed so that the object's radius clears the wall
    by SHELF_WALL_CLEARANCE_M (a wide bowl then overhangs the front edge, its centre of mass
    still on the plate). The bottom is PLACE_DROP_M above the plate.

    Args:
      params: ShapeParams of a bowl or bottle (any revolved object).
      yaw_rad: rotation about world z, radians (irrelevant to the shape, which is revolved, but it
        fixes where the grasped gripper ends up).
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


# ----------------------------------------------------------------------------------------------
# Success checks


@dataclasses.dataclass(frozen=True)
class GraspCheck:
    """Outcome of `check_grasp`.

    Attributes:
      success: held between both pads, off the table, raised.
      pad_dist_m: (2,) smallest distance from the left / right pad to the object's collision
        pieces, metres (negative: penetration).
      touches_table: an object-table contact exists.
      raise_m: rise of the object's origin above its start, metres.
      reason: "" on success, else what failed ("pad_left", "pad_right", "table", "not_raised").
    """

    success: bool
    pad_dist_m: np.ndarray
    touches_table: bool
    raise_m: float
    reason: str


@dataclasses.dataclass(frozen=True)
class PlaceCheck:
    """Outcome of a place check.

    Attributes:
      success: the task's place criterion holds.
      touches_fixture, touches_table, touches_floor, touches_robot: contacts of the object's
        collision pieces at the end (table/floor/robot are always False in the teleport check,
        where their contacts are off).
      height_ok: the centre of mass is above the task's minimum height near the fixture.
      com_z_m: world height of the object's centre of mass, metres.
      tilt_deg: angle between the object's z axis and world z, degrees.
      upright: tilt_deg <= UPRIGHT_MAX_TILT_DEG.
      T_world_obj_final: (4, 4) object pose at the end.
      reason: "" on success, else the first failed condition.
      success_lax: the same criterion without the upright condition (the reference's lax
        check: for the teleport check, touching the fixture and still near it).
    """

    success: bool
    touches_fixture: bool
    touches_table: bool
    touches_floor: bool
    touches_robot: bool
    height_ok: bool
    com_z_m: float
    tilt_deg: float
    upright: bool
    T_world_obj_final: np.ndarray
    reason: str
    success_lax: bool


def _require_object(scene: scene_lib.Scene) -> None:
    if not scene.has_object:
        raise ValueError("this scene has no object; build it with build_scene(cfg, obj=...)")


def _pad_distances(scene: scene_lib.Scene, distmax: float = 0.05) -> np.ndarray:
    m, d = scene.model, scene.data
    fromto = np.zeros(6)
    out = []
    for name in ("left_pad", "right_pad"):
        pad = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)
        out.append(min(mujoco.mj_geomDistance(m, d, pad, int(g), distmax, fromto)
                       for g in scene.object_geoms))
    return np.asarray(out)


def check_grasp(scene: scene_lib.Scene, T_world_obj_start: np.ndarray,
                pad_tol_m: float = GRASP_PAD_TOL_M,
                min_raise_m: float = GRASP_MIN_RAISE_M) -> GraspCheck:
    """Whether the object is held between both finger pads, off the table, raised.

    Call it after closing the fingers, releasing the hold and lifting (e.g. after
    envs.robot.grasp and envs.robot.lift). Reads the current state (runs mj_forward).

    Args:
      scene: the scene, hold released.
      T_world_obj_start: (4, 4) object pose before the grasp.
      pad_tol_m: distance to a pad that counts as touching it, metres.
      min_raise_m: smallest rise of the object's origin, metres.

    Raises:
      ValueError: the scene has no object or the hold is still on (the check would be void).
    """
    _require_object(scene)
    if scene_lib.is_held(scene):
        raise ValueError("check_grasp: the object is still held by the weld; release it first "
                         "(scene.hold_object(scene, False)) and lift")
    mujoco.mj_forward(scene.model, scene.data)
    pads = _pad_distances(scene)
    table = scene_lib.contacting_geoms(scene, scene.object_geoms, scene.table_geoms)
    raise_m = float(scene_lib.get_object_pose(scene)[2, 3] - np.asarray(T_world_obj_start)[2, 3])
    reason = ""
    if pads[0] > pad_tol_m:
        reason = "pad_left"
    elif pads[1] > pad_tol_m:
        reason = "pad_right"
    elif table:
        reason = "table"
    elif raise_m < min_raise_m:
        reason = "not_raised"
    return GraspCheck(reason == "", pads, table, raise_m, reason)


def _tilt_deg(T_world_obj: np.ndarray) -> float:
    return float(np.rad2deg(np.arccos(np.clip(T_world_obj[2, 2], -1.0, 1.0))))


def _min_com_height(scene: scene_lib.Scene, task: str) -> float:
    spec = task_spec(task)
    if spec.fixture == "rack":
        ref = scene.cfg.rack_pos_world[2] + scene_lib.RACK_PEG_HEIGHT
    else:
        ref = scene.cfg.shelf_pos_world[2]
    return ref - spec.min_height_margin_m


def evaluate_place(scene: scene_lib.Scene, task: str, require_upright: bool,
                   require_free: bool) -> PlaceCheck:
    """Place criterion on the scene's current state (runs mj_forward; does not step).

    Args:
      scene: the scene.
      task: one of TASKS.
      require_upright: the object must be upright (bowl, bottle in the physical check).
      require_free: the object must touch neither table, floor nor robot.
    """
    _require_object(scene)
    mujoco.mj_forward(scene.model, scene.data)
    obj = scene.object_geoms
    touches_fixture = scene_lib.contacting_geoms(scene, obj, fixture_geoms(scene, task))
    touches_table = scene_lib.contacting_geoms(scene, obj, scene.table_geoms)
    touches_floor = scene_lib.contacting_geoms(scene, obj, (scene.floor_geom,))
    touches_robot = scene_lib.contacting_geoms(scene, obj, scene.robot_geoms)
    T = scene_lib.get_object_pose(scene)
    com_z = float(scene.data.xipos[scene.object_body][2])
    height_ok = com_z >= _min_com_height(scene, task)
    tilt = _tilt_deg(T)
    upright = tilt <= UPRIGHT_MAX_TILT_DEG
    reason = ""
    if not touches_fixture:
        reason = "not_on_fixture"
    elif not height_ok:
        reason = "fell_below_fixture"
    elif require_free and touches_table:
        reason = "touches_table"
    elif require_free and touches_floor:
        reason = "touches_floor"
    elif require_free and touches_robot:
        reason = "touches_robot"
    elif require_upright and not upright:
        reason = "not_upright"
    return PlaceCheck(reason == "", touches_fixture, touches_table, touches_floor, touches_robot,
                      height_ok, com_z, tilt, upright, T, reason,
                      success_lax=reason in ("", "not_upright"))


def _step(scene: scene_lib.Scene, duration_s: float, on_step=None) -> None:
    for _ in range(int(round(duration_s / scene.model.opt.timestep))):
        mujoco.mj_step(scene.model, scene.data)
        if on_step is not None:
            on_step(scene)


def check_place_teleport(scene: scene_lib.Scene, task: str, T_world_obj_place: np.ndarray,
                         duration_s: float = TELEPORT_DURATION_S) -> PlaceCheck:
    """The reference's place check, made honest: only object-fixture contacts, object reset to
    the predicted place pose (zero velocity, hold released), `duration_s` of physics, then
    touching the fixture, still near it and, where the task requires it (bowl, bottle), upright
    as in the physical check. `success_lax` is the reference's criterion (no upright
    condition). The scene's state (physics, contacts, hold) is restored afterwards.

    Args:
      scene: the scene (any state).
      task: one of TASKS.
      T_world_obj_place: (4, 4) the predicted place pose of the object.
      duration_s: simulated time, seconds.
    """
    _require_object(scene)
    m, d = scene.model, scene.data
    spec_state = mujoco.mjtState.mjSTATE_INTEGRATION
    saved = np.zeros(mujoco.mj_stateSize(m, spec_state))
    mujoco.mj_getState(m, d, saved, spec_state)
    saved_eq = m.eq_data[scene.object_hold_eq].copy()
    saved_contype, saved_conaff = m.geom_contype.copy(), m.geom_conaffinity.copy()
    try:
        scene_lib.contacts_only(scene, scene.object_geoms | fixture_geoms(scene, task))
        scene_lib.set_object_pose(scene, T_world_obj_place)
        scene_lib.hold_object(scene, False)
        _step(scene, duration_s)
        return evaluate_place(scene, task, require_upright=task_spec(task).upright_required,
                              require_free=False)
    finally:
        m.geom_contype[:] = saved_contype
        m.geom_conaffinity[:] = saved_conaff
        m.eq_data[scene.object_hold_eq] = saved_eq
        mujoco.mj_setState(m, d, saved, spec_state)
        mujoco.mj_forward(m, d)


def check_place_physical(scene: scene_lib.Scene, task: str,
                         settle_s: float = PHYSICAL_SETTLE_S, on_step=None) -> PlaceCheck:
    """The full execution's place check: `settle_s` of physics from the current state (every
    contact as built, the robot holding its commanded pose), then: touches the fixture, not the
    table, floor or robot, still near the fixture, and upright where the task requires it.

    Steps the scene in place (the state is not restored). The object must have been released.
    `on_step(scene)`, if given, is called after every physics step (e.g. to log the settling);
    it must not change the simulation.

    Raises:
      ValueError: the scene has no object or the hold is still on.
    """
    _require_object(scene)
    if scene_lib.is_held(scene):
        raise ValueError("check_place_physical: the object is still held by the weld; a "
                         "placed object must stand on its own (hold_object(scene, False))")
    scene_lib.restore_contacts(scene)
    _step(scene, settle_s, on_step)
    return evaluate_place(scene, task, require_upright=task_spec(task).upright_required,
                          require_free=True)
