"""The MuJoCo world: table, Franka Panda, four depth cameras, mug rack, shelf and one object.

The scene is assembled with `mujoco.MjSpec` on top of `mjcf/panda.xml`. Frames follow
docs/DESIGN.md: the world origin is the centre of the table top, z up; the robot base stands at -x.

Holding the object: the object body has a free joint and a weld equality constraint to the world
(`object_hold`). While the weld is active the object keeps the pose it had when the hold was set,
whatever the contacts (the reference system also holds the object in place until it is grasped);
`hold_object(scene, False)` releases it. The weld is stiff (solref time constant 2 timesteps) so a
held object moves well under a millimetre under gravity. We chose a weld over kinematic tricks
(zeroing velocities every step) because it is part of the model, so it works with any stepping loop
(mj_step, MJX) and its reaction force acts on the fingers like a real fixture.

Contacts: robot geoms have contype=1 conaffinity=0 (they touch the world but not each other); all
world and object collision geoms have contype=1 conaffinity=1. `set_contacts` switches chosen geom
sets off and back to these defaults, which the tasks use for the teleport place check.

Rendering groups: robot, table, rack, shelf and the object's visual mesh are in groups 0-2 (seen by
the cameras); the object's collision pieces are in group 3 and sites in group 5 (not rendered).
"""

from __future__ import annotations

import dataclasses
import pathlib
from collections.abc import Iterable, Sequence
from typing import Any

import mujoco
import numpy as np

from ndfjax import cameras as cameras_lib
from ndfjax import shapes

PANDA_XML = pathlib.Path(__file__).resolve().parent.parent / "mjcf" / "panda.xml"

# Table: the top is the plane z = 0; 1.4 x 1.0 m so that the Panda's base plate (which reaches
# 0.15 m behind the base axis) stands fully on it at x = -0.55.
TABLE_HEIGHT = 0.75
TABLE_SIZE_XY = (1.4, 1.0)
TABLE_THICKNESS = 0.04
ROBOT_BASE_WORLD = (-0.55, 0.0, 0.0)

# Mug rack, as in the reference: a vertical pole (radius 2.5 cm, height 38 cm) on a square base,
# one peg (radius 1 cm, 15 cm out of the pole) rising 50 deg above horizontal. The rack stands at
# +y, 0.6 m in front of and 0.35 m beside the robot base: inside the Panda's comfortable reach
# (~0.7 m horizontally at the peg) and 0.35 m away from the object start region at the table
# centre, out of the cameras' central view. The peg points toward -y (toward the table centre line),
# so a mug held by its rim from above is hung by moving it along +y and down the peg.
RACK_POS_WORLD = (0.05, 0.35, 0.0)
RACK_POLE_RADIUS = 0.025
RACK_POLE_HEIGHT = 0.38
RACK_BASE_HALF = (0.08, 0.08, 0.01)
RACK_PEG_RADIUS = shapes.PEG_RADIUS_M  # one definition, shared with the procedural shapes
RACK_PEG_LENGTH = 0.15
RACK_PEG_HEIGHT = 0.28  # where the peg axis meets the pole axis, above the table
RACK_PEG_ELEVATION_DEG = 50.0
RACK_PEG_DIR_XY = (0.0, -1.0)  # horizontal component of the peg direction, in the world

# Shelf, as in the reference: a flat plate 0.30 x 0.14 m with a back wall, on two supports. It
# mirrors the rack at -y; its top at 0.15 m is reachable from above for bowls and bottles; the wall
# is on the far (-y) edge so that the open side faces the table centre.
SHELF_POS_WORLD = (0.05, -0.35, 0.15)  # x, y of the plate centre and z of its top surface
SHELF_PLATE_HALF = (0.15, 0.07, 0.01)
SHELF_WALL_HEIGHT = 0.12
SHELF_WALL_THICKNESS = 0.02

# Sliding friction of the object's collision pieces: ceramic/plastic on rubber pads; the pads (1.8)
# dominate in grasps since MuJoCo takes the larger coefficient of a pair.
OBJECT_FRICTION = (1.0, 0.005, 0.0001)

_ROBOT_BODIES_PREFIX = "panda_"
_OBJECT_BODY = "object"
_OBJECT_JOINT = "object_free"
_OBJECT_HOLD = "object_hold"
_OBJECT_VISUAL = "object_visual"
_HOME_KEY = "home"


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """How to build a scene.

    Attributes:
      task: a registered task name (envs.tasks.TASKS); the scene holds its fixture.
      include_rack_and_shelf: place every fixture of the registered tasks
        (envs.tasks.registered_fixtures()) whatever the task.
      rack_pos_world: (x, y, z) of the rack's base centre on the table, metres.
      shelf_pos_world: (x, y) of the shelf plate centre and z of its top surface, metres.
      object_density_kg_m3: density of the object; None takes the task's density_kg_m3.
      timestep: physics timestep, seconds.
      cone: "elliptic" (better grasp stability, the default) or "pyramidal".
      impratio: frictional-to-normal impedance ratio (>1 reduces slip with elliptic cones).
      noslip_iterations: MuJoCo's noslip solver iterations (0 = off, the default; MJX has no
        noslip). Measured (pads' torsional friction 0.02): a 0.66-0.93 kg bottle pinched 8 cm from
        its bottom moved 1.1-3.2 mm in 3 s with 0 and 0.4-0.5 mm with 10 iterations, at ~20-35%
        more step time; a mug held by the rim settles (2-7 mm) and then stays with either.
      hold_solref_timeconst: time constant of the weld that holds the object, seconds; 2 timesteps
        (the stiffest MuJoCo allows without instability).
    """

    task: str = "mug"
    include_rack_and_shelf: bool = False
    rack_pos_world: tuple[float, float, float] = RACK_POS_WORLD
    shelf_pos_world: tuple[float, float, float] = SHELF_POS_WORLD
    object_density_kg_m3: float | None = None
    timestep: float = 0.002
    cone: str = "elliptic"
    impratio: float = 10.0
    noslip_iterations: int = 0
    hold_solref_timeconst: float = 0.004

    def __post_init__(self):
        # envs.tasks imports this module (layout constants, contacts), so it is imported here.
        from envs import tasks

        if self.task not in tasks.TASKS:
            raise ValueError(f"SceneConfig.task={self.task!r}; choose one of {tasks.names()}")
        if self.cone not in ("elliptic", "pyramidal"):
            raise ValueError(f"SceneConfig.cone={self.cone!r}; choose 'elliptic' or 'pyramidal'")
        if self.timestep <= 0:
            raise ValueError(f"SceneConfig.timestep={self.timestep} must be positive")


@dataclasses.dataclass(frozen=True)
class ObjectPiece:
    """A collision piece with the fields of ndfjax.shapes.CollisionPiece (stand-ins use this).

    Attributes:
      kind: "box", "capsule", "sphere" or "mesh".
      pos: (3,) position in the object frame, metres.
      quat: (4,) orientation (w, x, y, z) in the object frame.
      size: (3,) MuJoCo size semantics (box half extents; capsule radius, half length; sphere
        radius).
      vertices: (V, 3) vertices for "mesh" (MuJoCo uses their convex hull), else None.
    """

    kind: str
    pos: np.ndarray
    quat: np.ndarray
    size: np.ndarray
    vertices: np.ndarray | None = None


@dataclasses.dataclass(frozen=True)
class ObjectAsset:
    """What the scene needs of an object, in its object frame (bottom centre at origin, z up).

    Attributes:
      vertices: (V, 3) watertight visual mesh vertices, metres.
      faces: (F, 3) int triangle indices.
      pieces: collision pieces (ndfjax.shapes.CollisionPiece or ObjectPiece).
      name: a label for logs.
    """

    vertices: np.ndarray
    faces: np.ndarray
    pieces: tuple[Any, ...]
    name: str = "object"


def object_asset_from_shape(params) -> ObjectAsset:
    """The ObjectAsset of an ndfjax.shapes instance (mesh and collision pieces)."""
    from ndfjax import shapes  # imported here: the scene also works without shapes.py

    tm = shapes.mesh(params)
    return ObjectAsset(vertices=np.asarray(tm.vertices, np.float64),
                       faces=np.asarray(tm.faces, np.int32),
                       pieces=tuple(shapes.collision_pieces(params)), name="shape")


def box_asset(half_extents_m: Sequence[float]) -> ObjectAsset:
    """A box object (bottom centre at the origin) with one box collision piece; a stand-in.

    Args:
      half_extents_m: (3,) half sizes along x, y, z, metres.
    """
    h = np.asarray(half_extents_m, np.float64)
    if h.shape != (3,) or np.any(h <= 0):
        raise ValueError(f"box_asset: half_extents_m must be 3 positive numbers, got {h}")
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (0, 2)], float)
    vertices = corners * h
    # Outward-facing triangles of the 8 corners indexed as (x, y, z) bits: x*4 + y*2 + z.
    faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]], np.int32)
    piece = ObjectPiece(kind="box", pos=np.array([0.0, 0.0, h[2]]), quat=np.array([1.0, 0, 0, 0]),
                        size=h.copy())
    return ObjectAsset(vertices=vertices, faces=faces, pieces=(piece,), name="box")


@dataclasses.dataclass
class Scene:
    """Host-side handle of a compiled scene; ids are looked up by name at build time.

    Attributes:
      cfg: the SceneConfig it was built from.
      model, data: the MuJoCo model and data.
      cameras: the CameraSpecs of ndfjax.cameras placed in the model (same names).
      has_object: whether an object was inserted (object fields are -1/empty otherwise).
      object_body: body id of the object.
      object_qpos_adr, object_qvel_adr: address of the object's free joint in qpos (7) / qvel (6).
      object_hold_eq: id of the weld equality that holds the object.
      object_mass_kg: mass of the object.
      robot_geoms, finger_pad_geoms, finger_geoms, table_geoms, object_geoms: frozensets of geom
        ids (object_geoms = the collision pieces).
      fixture_geoms: geom ids of every fixture placed (whatever the fixtures are); with
        `table_geoms`, what the hand keeps away from (`env_geoms`). One fixture's share of it:
        `fixture.geoms(scene)` of an `envs.tasks.Fixture` (e.g. `tasks.get(task).fixture`).
      floor_geom, object_visual_geom: geom ids.
      default_contype, default_conaffinity: (ngeom,) contact bits as built, for set_contacts.
    """

    cfg: SceneConfig
    model: mujoco.MjModel
    data: mujoco.MjData
    cameras: tuple[cameras_lib.CameraSpec, ...]
    has_object: bool
    object_body: int
    object_qpos_adr: int
    object_qvel_adr: int
    object_hold_eq: int
    object_mass_kg: float
    robot_geoms: frozenset[int]
    finger_pad_geoms: frozenset[int]
    finger_geoms: frozenset[int]
    table_geoms: frozenset[int]
    floor_geom: int
    fixture_geoms: frozenset[int]
    object_geoms: frozenset[int]
    object_visual_geom: int
    default_contype: np.ndarray
    default_conaffinity: np.ndarray

    @property
    def env_geoms(self) -> frozenset[int]:
        """The static environment the hand avoids: the table and every placed fixture."""
        return self.table_geoms | self.fixture_geoms



# ----------------------------------------------------------------------------------------------
# Building


def _mat_to_quat(R: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(R, np.float64).reshape(9))
    return q


def _add_world_geoms(spec: mujoco.MjSpec) -> None:
    tex = spec.add_texture(name="floor_tex", type=mujoco.mjtTexture.mjTEXTURE_2D,
                           builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER, width=256, height=256,
                           rgb1=[0.35, 0.37, 0.4], rgb2=[0.28, 0.3, 0.33])
    floor_mat = spec.add_material(name="floor_mat", texrepeat=[4, 4])
    floor_mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = tex.name
    # At least one material is required anyway: MJX ray casting fails on models without materials.
    spec.add_material(name="table_mat", rgba=[0.62, 0.5, 0.38, 1.0])
    spec.add_material(name="fixture_mat", rgba=[0.45, 0.55, 0.65, 1.0])

    wb = spec.worldbody
    wb.add_light(name="key_light", pos=[0.3, -0.5, 2.0], dir=[-0.15, 0.25, -1.0],
                 diffuse=[0.6, 0.6, 0.6], specular=[0.1, 0.1, 0.1], castshadow=False)
    wb.add_light(name="fill_light", pos=[-0.5, 0.6, 1.8], dir=[0.25, -0.3, -1.0],
                 diffuse=[0.4, 0.4, 0.4], specular=[0.0, 0.0, 0.0], castshadow=False)
    wb.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[3.0, 3.0, 0.05],
                pos=[0.0, 0.0, -TABLE_HEIGHT], material="floor_mat", contype=1, conaffinity=1)
    sx, sy = 0.5 * TABLE_SIZE_XY[0], 0.5 * TABLE_SIZE_XY[1]
    wb.add_geom(name="table_top", type=mujoco.mjtGeom.mjGEOM_BOX,
                size=[sx, sy, 0.5 * TABLE_THICKNESS], pos=[0.0, 0.0, -0.5 * TABLE_THICKNESS],
                material="table_mat", contype=1, conaffinity=1, friction=[0.8, 0.005, 0.0001])
    leg_half = 0.5 * (TABLE_HEIGHT - TABLE_THICKNESS)
    for i, (lx, ly) in enumerate([(1, 1), (1, -1), (-1, 1), (-1, -1)]):
        wb.add_geom(name=f"table_leg{i}", type=mujoco.mjtGeom.mjGEOM_BOX,
                    size=[0.03, 0.03, leg_half],
                    pos=[lx * (sx - 0.05), ly * (sy - 0.05), -TABLE_THICKNESS - leg_half],
                    material="table_mat", contype=1, conaffinity=1)


def _add_object(spec: mujoco.MjSpec, asset: ObjectAsset, density: float, cfg: SceneConfig) -> float:
    import trimesh  # host-side geometry only

    vertices = np.asarray(asset.vertices, np.float64)
    faces = np.asarray(asset.faces, np.int64)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"object mesh must have (V, 3) vertices and (F, 3) faces, got "
                         f"{vertices.shape} and {faces.shape}")
    tm = trimesh.Trimesh(vertices, faces, process=False)
    if not tm.is_watertight or tm.volume <= 0:
        raise ValueError("object mesh must be watertight with outward normals (positive volume) "
                         "to give its mass and inertia; check ndfjax.shapes.mesh output")
    tm.density = density
    mass = float(tm.mass)
    com = np.asarray(tm.center_mass)
    inertia = np.asarray(tm.moment_inertia)  # (3, 3) about the centre of mass, object axes

    body = spec.worldbody.add_body(name=_OBJECT_BODY)
    body.add_freejoint(name=_OBJECT_JOINT)
    # Mass and inertia from the watertight mesh x density (the collision pieces approximate the
    # shape and would give another mass).
    body.explicitinertial = True
    body.mass = mass
    body.ipos = com
    body.fullinertia = [inertia[0, 0], inertia[1, 1], inertia[2, 2],
                        inertia[0, 1], inertia[0, 2], inertia[1, 2]]
    spec.add_mesh(name="object_mesh", uservert=vertices.reshape(-1).tolist(),
                  userface=faces.reshape(-1).tolist())
    body.add_geom(name=_OBJECT_VISUAL, type=mujoco.mjtGeom.mjGEOM_MESH, meshname="object_mesh",
                  contype=0, conaffinity=0, group=2, rgba=[0.85, 0.3, 0.25, 1.0])
    kinds = {"box": mujoco.mjtGeom.mjGEOM_BOX, "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE,
             "sphere": mujoco.mjtGeom.mjGEOM_SPHERE, "mesh": mujoco.mjtGeom.mjGEOM_MESH}
    if len(asset.pieces) == 0:
        raise ValueError("object asset has no collision pieces")
    for i, piece in enumerate(asset.pieces):
        if piece.kind not in kinds:
            raise ValueError(f"collision piece {i} has kind {piece.kind!r}; expected one of "
                             f"{tuple(kinds)}")
        geom_kw = dict(name=f"object_piece{i}", type=kinds[piece.kind],
                       pos=np.asarray(piece.pos, float).tolist(),
                       quat=np.asarray(piece.quat, float).tolist(),
                       size=np.asarray(piece.size, float).tolist(), group=3, contype=1,
                       conaffinity=1, friction=list(OBJECT_FRICTION), rgba=[0.3, 0.8, 0.3, 0.5])
        if piece.kind == "mesh":
            mesh_name = f"object_piece{i}_mesh"
            spec.add_mesh(name=mesh_name,
                          uservert=np.asarray(piece.vertices, float).reshape(-1).tolist())
            geom_kw["meshname"] = mesh_name
        body.add_geom(**geom_kw)
    spec.add_equality(name=_OBJECT_HOLD, type=mujoco.mjtEq.mjEQ_WELD, name1=_OBJECT_BODY,
                      objtype=mujoco.mjtObj.mjOBJ_BODY, active=True,
                      solref=[cfg.hold_solref_timeconst, 1.0], solimp=[0.99, 0.999, 0.001, 0.5, 2])
    return mass


def build_spec(cfg: SceneConfig, obj: ObjectAsset | None = None) -> tuple[mujoco.MjSpec, float]:
    """The MjSpec of a scene (before compilation) and the object mass (0 without an object)."""
    spec = mujoco.MjSpec.from_file(str(PANDA_XML))
    spec.modelname = f"ndfjax_{cfg.task}"
    spec.option.timestep = cfg.timestep
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = (mujoco.mjtCone.mjCONE_ELLIPTIC if cfg.cone == "elliptic"
                        else mujoco.mjtCone.mjCONE_PYRAMIDAL)
    spec.option.impratio = cfg.impratio
    spec.option.noslip_iterations = cfg.noslip_iterations
    spec.body("panda_link0").pos = list(ROBOT_BASE_WORLD)

    cams = cameras_lib.default_cameras()
    # Fixed scene extent so that the renderer's clipping planes equal the cameras' near/far.
    extent = 2.0
    spec.stat.extent = extent
    spec.visual.map.znear = cams[0].near_m / extent
    spec.visual.map.zfar = cams[0].far_m / extent
    spec.visual.global_.offwidth = max(c.width for c in cams)
    spec.visual.global_.offheight = max(c.height for c in cams)
    for cam in cams:
        if (cam.near_m, cam.far_m) != (cams[0].near_m, cams[0].far_m):
            raise ValueError("all cameras must share near/far planes (MuJoCo has one pair)")
        spec.worldbody.add_camera(name=cam.name, pos=cam.position_world.tolist(),
                                  quat=_mat_to_quat(cam.R_world_cam).tolist(), fovy=cam.fovy_deg,
                                  resolution=[cam.width, cam.height])

    from envs import tasks  # imported here: envs.tasks imports this module

    task = tasks.get(cfg.task)
    _add_world_geoms(spec)
    placed = tasks.registered_fixtures() if cfg.include_rack_and_shelf else (task.fixture,)
    for fixture in placed:
        fixture.build(spec, cfg)
    mass = 0.0
    if obj is not None:
        density = (task.density_kg_m3 if cfg.object_density_kg_m3 is None
                   else float(cfg.object_density_kg_m3))
        if density <= 0:
            raise ValueError(f"object density {density} kg/m^3 must be positive")
        mass = _add_object(spec, obj, density, cfg)
    return spec, mass


def _geoms_of_bodies(model: mujoco.MjModel, pred) -> frozenset[int]:
    return frozenset(int(g) for g in range(model.ngeom)
                     if pred(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY,
                                               model.geom_bodyid[g]) or ""))


def _geoms_named(model: mujoco.MjModel, pred) -> frozenset[int]:
    return frozenset(g for g in range(model.ngeom)
                     if pred(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or ""))


def geoms_with_prefix(model: mujoco.MjModel, prefix: str) -> frozenset[int]:
    """Ids of the geoms whose names start with `prefix` (a fixture's "rack_", "shelf_")."""
    return _geoms_named(model, lambda n: n.startswith(prefix))


def build_scene(cfg: SceneConfig | None = None, obj: ObjectAsset | None = None) -> Scene:
    """Build and compile a scene; the robot is at its home keyframe, a given object at the table
    centre, upright and held.

    Args:
      cfg: scene configuration (default SceneConfig()).
      obj: the object to insert (object_asset_from_shape(params), box_asset(...)) or None.

    Returns:
      The Scene handle, forward kinematics computed.
    """
    from envs import tasks  # imported here: envs.tasks imports this module

    cfg = SceneConfig() if cfg is None else cfg
    spec, mass = build_spec(cfg, obj)
    model = spec.compile()
    data = mujoco.MjData(model)

    def gid(name):
        i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)
        if i < 0:
            raise KeyError(f"geom {name!r} missing from the compiled scene")
        return int(i)

    if obj is not None:
        body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, _OBJECT_BODY)
        jnt = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, _OBJECT_JOINT)
        qadr, vadr = int(model.jnt_qposadr[jnt]), int(model.jnt_dofadr[jnt])
        eq = int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_EQUALITY, _OBJECT_HOLD))
        visual = gid(_OBJECT_VISUAL)
        object_geoms = _geoms_named(model, lambda n: n.startswith("object_piece"))
    else:
        body = qadr = vadr = eq = visual = -1
        object_geoms = frozenset()
    finger_bodies = ("panda_left_finger", "panda_right_finger")
    scene = Scene(
        cfg=cfg, model=model, data=data, cameras=cameras_lib.default_cameras(),
        has_object=obj is not None, object_body=int(body), object_qpos_adr=qadr,
        object_qvel_adr=vadr, object_hold_eq=eq, object_mass_kg=mass,
        robot_geoms=_geoms_of_bodies(model, lambda n: n.startswith(_ROBOT_BODIES_PREFIX)),
        finger_pad_geoms=frozenset({gid("left_pad"), gid("right_pad")}),
        finger_geoms=_geoms_of_bodies(model, lambda n: n in finger_bodies),
        table_geoms=_geoms_named(model, lambda n: n.startswith("table_")),
        floor_geom=gid("floor"),
        fixture_geoms=frozenset().union(*(geoms_with_prefix(model, f"{f.name}_")
                                          for f in tasks.registered_fixtures())),
        object_geoms=object_geoms, object_visual_geom=visual,
        default_contype=model.geom_contype.copy(),
        default_conaffinity=model.geom_conaffinity.copy())
    reset_to_home(scene)
    return scene


# ----------------------------------------------------------------------------------------------
# State


def _require_object(scene: Scene) -> None:
    if not scene.has_object:
        raise ValueError("this scene has no object; build it with build_scene(cfg, obj=...)")


def object_on_table_pose(yaw_rad: float = 0.0,
                         xy_world: Sequence[float] = (0.0, 0.0)) -> np.ndarray:
    """Pose (4, 4) T_world_obj that rests an upright object on the table.

    The object frame's origin is the bottom centre of every category (docs/DESIGN.md), so the pose
    does not depend on the instance: origin on the table plane z = 0, z up, turned by yaw.

    Args:
      yaw_rad: rotation about the world z axis, radians.
      xy_world: (2,) position of the bottom centre on the table, metres.
    """
    xy = np.asarray(xy_world, np.float64)
    if xy.shape != (2,):
        raise ValueError(f"xy_world must have 2 entries, got shape {xy.shape}")
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:2, 3] = xy
    return T


def _update_hold_target(scene: Scene) -> None:
    # Weld data (MuJoCo engine semantics): anchor (3) in body2 (= world) coordinates, then a point
    # (3) in body1 (= object) coordinates that must coincide with the anchor, the relative
    # orientation quat (4) of body2 in body1, and torquescale (1). The point is the object's centre
    # of mass: there the weight has no lever arm, so the rotational compliance of the soft weld does
    # not turn into a drift of the position.
    T = get_object_pose(scene)
    R_obj_world = T[:3, :3].T
    com_obj = scene.model.body_ipos[scene.object_body]
    eq_data = scene.model.eq_data[scene.object_hold_eq]
    eq_data[0:3] = T[:3, :3] @ com_obj + T[:3, 3]
    eq_data[3:6] = com_obj
    eq_data[6:10] = _mat_to_quat(R_obj_world)


def set_object_pose(scene: Scene, T_world_obj: np.ndarray) -> None:
    """Teleport the object to a pose with zero velocity; a hold, if on, now holds it there.

    Args:
      T_world_obj: (4, 4) pose of the object frame in the world.
    """
    _require_object(scene)
    T = np.asarray(T_world_obj, np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T_world_obj must be (4, 4), got {T.shape}")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError("T_world_obj[:3, :3] is not a rotation matrix")
    a = scene.object_qpos_adr
    scene.data.qpos[a:a + 3] = T[:3, 3]
    scene.data.qpos[a + 3:a + 7] = _mat_to_quat(R)
    scene.data.qvel[scene.object_qvel_adr:scene.object_qvel_adr + 6] = 0.0
    _update_hold_target(scene)
    mujoco.mj_forward(scene.model, scene.data)


def get_object_pose(scene: Scene) -> np.ndarray:
    """Pose (4, 4) T_world_obj of the object, from qpos (valid without mj_forward)."""
    _require_object(scene)
    a = scene.object_qpos_adr
    q = scene.data.qpos[a + 3:a + 7]
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, q / np.linalg.norm(q))
    T = np.eye(4)
    T[:3, :3] = R.reshape(3, 3)
    T[:3, 3] = scene.data.qpos[a:a + 3]
    return T


def hold_object(scene: Scene, on: bool) -> None:
    """Hold the object at its current pose (weld to the world) or release it."""
    _require_object(scene)
    if on:
        _update_hold_target(scene)
        scene.data.qvel[scene.object_qvel_adr:scene.object_qvel_adr + 6] = 0.0
    scene.data.eq_active[scene.object_hold_eq] = 1 if on else 0


def is_held(scene: Scene) -> bool:
    """Whether the hold weld is active."""
    _require_object(scene)
    return bool(scene.data.eq_active[scene.object_hold_eq])


def reset_to_home(scene: Scene, T_world_obj: np.ndarray | None = None) -> None:
    """Reset the whole state: robot at the `home` keyframe (fingers open), contacts as built, and
    the object (if any) held at T_world_obj (default: upright at the table centre, yaw 0)."""
    key = mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_KEY, _HOME_KEY)
    mujoco.mj_resetDataKeyframe(scene.model, scene.data, key)
    restore_contacts(scene)
    if scene.has_object:
        set_object_pose(scene, object_on_table_pose() if T_world_obj is None else T_world_obj)
        hold_object(scene, True)
    mujoco.mj_forward(scene.model, scene.data)


def settle_object(scene: Scene, max_s: float, speed_tol: float = 0.005,
                  rest_s: float = 0.3) -> np.ndarray:
    """Release the object and let it fall and come to rest; returns its resting pose (4, 4).

    Steps the physics with the hold off (robot holding its commanded pose) until the object's
    linear speed stays below `speed_tol` m/s and its angular speed below 10 * `speed_tol` rad/s
    for `rest_s` seconds, or `max_s` seconds have passed (a slowly rolling bottle is then taken
    where it is). The scene is left in that state, the hold off.

    Args:
      scene: the scene with an object.
      max_s: most simulated time, seconds.
      speed_tol: rest threshold, m/s.
      rest_s: how long it must stay below the threshold, seconds.
    """
    _require_object(scene)
    if max_s <= 0:
        raise ValueError(f"max_s must be > 0, got {max_s}")
    hold_object(scene, False)
    m, d = scene.model, scene.data
    dt = m.opt.timestep
    v = scene.object_qvel_adr
    still = 0.0
    for _ in range(int(round(max_s / dt))):
        mujoco.mj_step(m, d)
        lin = np.linalg.norm(d.qvel[v:v + 3])
        ang = np.linalg.norm(d.qvel[v + 3:v + 6])
        still = still + dt if (lin < speed_tol and ang < 10 * speed_tol) else 0.0
        if still >= rest_s:
            break
    return get_object_pose(scene)


# ----------------------------------------------------------------------------------------------
# Contacts


def set_contacts(scene: Scene, geom_ids: Iterable[int], enabled: bool) -> None:
    """Switch contacts of the given geoms off (contype = conaffinity = 0) or back to their built
    values. Changes scene.model in place; restore_contacts undoes all changes."""
    ids = np.fromiter((int(g) for g in geom_ids), dtype=np.int64)
    if ids.size and (ids.min() < 0 or ids.max() >= scene.model.ngeom):
        raise ValueError(f"geom ids must be in [0, {scene.model.ngeom}), got {ids}")
    if enabled:
        scene.model.geom_contype[ids] = scene.default_contype[ids]
        scene.model.geom_conaffinity[ids] = scene.default_conaffinity[ids]
    else:
        scene.model.geom_contype[ids] = 0
        scene.model.geom_conaffinity[ids] = 0


def contacts_only(scene: Scene, geom_ids: Iterable[int]) -> None:
    """Switch off the contacts of every geom except `geom_ids` (which get their built values),
    e.g. contacts_only(scene, scene.object_geoms | scene.fixture_geoms) for the teleport check."""
    keep = set(int(g) for g in geom_ids)
    set_contacts(scene, [g for g in range(scene.model.ngeom) if g not in keep], False)
    set_contacts(scene, keep, True)


def restore_contacts(scene: Scene) -> None:
    """Give every geom its built contype/conaffinity back."""
    scene.model.geom_contype[:] = scene.default_contype
    scene.model.geom_conaffinity[:] = scene.default_conaffinity


def contacting_geoms(scene: Scene, geoms_a: Iterable[int], geoms_b: Iterable[int]) -> bool:
    """Whether any active contact in scene.data joins a geom of set a with one of set b."""
    a = np.fromiter((int(g) for g in geoms_a), np.int64)
    b = np.fromiter((int(g) for g in geoms_b), np.int64)
    g1, g2 = scene.data.contact.geom1, scene.data.contact.geom2  # (ncon,) each
    return bool(np.any((np.isin(g1, a) & np.isin(g2, b)) | (np.isin(g1, b) & np.isin(g2, a))))
