"""Success checks of every task: the grasp check and the two place checks.

Written to be physically honest (each reads MuJoCo contacts and poses, nothing is assumed from
the commanded motion). `task` arguments are a registered name or an envs.tasks.Task; what the
checks need of it is its fixture (geoms, reference height) and its rules (`upright_required`,
`min_height_margin_m`).
  * `check_grasp`: after closing and lifting with the hold released, the object is within
    GRASP_PAD_TOL_M (2 mm, as in the reference) of BOTH finger pads, touches no table geom and
    has risen at least GRASP_MIN_RAISE_M above its start.
  * `check_place_teleport` (the reference's place check): every contact off except object vs
    fixture, the object reset to the predicted place pose with zero velocity,
    TELEPORT_DURATION_S (1 s) of physics; success if the object then touches the fixture and is
    still near it (its centre of mass above the fixture's reference height minus the task's
    margin, so a mug that slid off and came to rest on the rack's floor plate does not count)
    and, where the task requires it, is upright (the same UPRIGHT_MAX_TILT_DEG as the physical
    check: an upside-down bottle resting on the shelf fails). The scene's state is restored
    afterwards. The reference's own check has no upright condition; `PlaceCheck.success_lax` is
    that check, reported beside ours.
  * `check_place_physical`: the full execution's check, after release: PHYSICAL_SETTLE_S (4 s) of
    physics with every contact on; success if the object touches the fixture, touches neither
    table, floor nor robot, is still near the fixture, and, where the task requires it, is
    upright: the object z axis within UPRIGHT_MAX_TILT_DEG (25 degrees) of world z.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from envs import scene as scene_lib
from envs.tasks.protocol import Task
from envs.tasks.registry import get

GRASP_PAD_TOL_M = 0.002  # object within 2 mm of a pad counts as touching it, as in the reference
GRASP_MIN_RAISE_M = 0.05  # the lift is 0.15 m; a grasped object rises with it
TELEPORT_DURATION_S = 1.0  # as in the reference
PHYSICAL_SETTLE_S = 4.0  # as in the reference's physical execution log
UPRIGHT_MAX_TILT_DEG = 25.0


def fixture_geoms(scene: scene_lib.Scene, task: str | Task) -> frozenset[int]:
    """Geom ids of the task's fixture in the scene."""
    spec = get(task)
    geoms = spec.fixture.geoms(scene)
    if not geoms:
        raise ValueError(f"the scene has no {spec.fixture.name}; build it with SceneConfig(task="
                         f"{spec.name!r}) or include_rack_and_shelf=True")
    return geoms


def T_world_fixture(scene: scene_lib.Scene, task: str | Task) -> np.ndarray:
    """(4, 4) pose of the task's fixture body in the world.

    The rack frame is at the centre of its base on the table; the shelf frame is on the table
    below the plate centre (the plate top is SceneConfig.shelf_pos_world[2] above it); both have
    world-aligned axes.
    """
    name = get(task).fixture.name
    body = mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_BODY, name)
    if body < 0:
        raise ValueError(f"the scene has no body {name!r}")
    T = np.eye(4)
    T[:3, :3] = scene.data.xmat[body].reshape(3, 3)
    T[:3, 3] = scene.data.xpos[body]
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


def place_reason(touches_fixture: bool, height_ok: bool, touches_table: bool,
                 touches_floor: bool, touches_robot: bool, upright: bool, require_upright: bool,
                 require_free: bool) -> str:
    """The place criterion on its facts: "" when it holds, else the first failed condition
    ("not_on_fixture", "fell_below_fixture", "touches_table", "touches_floor", "touches_robot",
    "not_upright"). Shared by `evaluate_place` and the simulated candidate check
    (envs/sim_check.py)."""
    if not touches_fixture:
        return "not_on_fixture"
    if not height_ok:
        return "fell_below_fixture"
    if require_free and touches_table:
        return "touches_table"
    if require_free and touches_floor:
        return "touches_floor"
    if require_free and touches_robot:
        return "touches_robot"
    if require_upright and not upright:
        return "not_upright"
    return ""


def min_com_height(scene_cfg, task: str | Task) -> float:
    """The lowest world height (m) of a placed object's centre of mass that still counts as
    near the fixture: the fixture's reference height minus the task's margin."""
    spec = get(task)
    return spec.fixture.reference_height_m(scene_cfg) - spec.min_height_margin_m


def evaluate_place(scene: scene_lib.Scene, task: str | Task, require_upright: bool,
                   require_free: bool) -> PlaceCheck:
    """Place criterion on the scene's current state (runs mj_forward; does not step).

    Args:
      scene: the scene.
      task: a registered task name or Task.
      require_upright: the object must be upright (Task.upright_required).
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
    height_ok = com_z >= min_com_height(scene.cfg, task)
    tilt = _tilt_deg(T)
    upright = tilt <= UPRIGHT_MAX_TILT_DEG
    reason = place_reason(touches_fixture, height_ok, touches_table, touches_floor,
                          touches_robot, upright, require_upright, require_free)
    return PlaceCheck(reason == "", touches_fixture, touches_table, touches_floor, touches_robot,
                      height_ok, com_z, tilt, upright, T, reason,
                      success_lax=reason in ("", "not_upright"))


def _step(scene: scene_lib.Scene, duration_s: float, on_step=None) -> None:
    for _ in range(int(round(duration_s / scene.model.opt.timestep))):
        mujoco.mj_step(scene.model, scene.data)
        if on_step is not None:
            on_step(scene)


def check_place_teleport(scene: scene_lib.Scene, task: str | Task, T_world_obj_place: np.ndarray,
                         duration_s: float = TELEPORT_DURATION_S) -> PlaceCheck:
    """The reference's place check, made honest: only object-fixture contacts, object reset to
    the predicted place pose (zero velocity, hold released), `duration_s` of physics, then
    touching the fixture, still near it and, where the task requires it
    (Task.upright_required), upright as in the physical check. `success_lax` is the reference's
    criterion (no upright condition). The scene's state (physics, contacts, hold) is restored
    afterwards.

    Args:
      scene: the scene (any state).
      task: a registered task name or Task.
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
        return evaluate_place(scene, task, require_upright=get(task).upright_required,
                              require_free=False)
    finally:
        m.geom_contype[:] = saved_contype
        m.geom_conaffinity[:] = saved_conaff
        m.eq_data[scene.object_hold_eq] = saved_eq
        mujoco.mj_setState(m, d, saved, spec_state)
        mujoco.mj_forward(m, d)


def check_place_physical(scene: scene_lib.Scene, task: str | Task,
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
    return evaluate_place(scene, task, require_upright=get(task).upright_required,
                          require_free=True)
