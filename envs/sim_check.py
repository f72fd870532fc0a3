"""Check place candidates in simulation, on the shape the network reconstructs (issue 16, item 3).

Before the robot executes a place, each candidate (the solve's `T_rel` of every place start) is
tried in a small MuJoCo model: the task's fixture, the table and floor (the known static scene,
built by the same `Fixture.build` as the scene), and the object as the robot knows it: a free
body of box geoms from the occupancy field of the OBSERVED cloud (`ndfjax.reconstruct`:
`occupancy_grid` and `box_pieces`), with the cells that hold observed points added
(`with_cloud`: the network loses most of a mug's handle, the cloud shows it), mass from the
task's nominal material density (`Task.density_kg_m3`; MuJoCo computes mass and inertia from
the boxes). Nothing of the true
object (mesh, parameters, pose) goes in.

Frames: the body frame of the reconstruction is world-aligned with its origin at the centre of
its boxes as observed (`SimObject.T_world_body`), so a candidate's object pose is
`T_rel @ T_world_body` (T_rel moves the observed cloud to its place, as in envs/selection.py).

One candidate's simulation (`simulate_c`, C MuJoCo, one MjData per candidate; `simulate_mjx`,
the same physics vmapped in MJX): with `approach_m` > 0 the body starts `approach_m` back along
the task's pre-place direction and is carried in a straight line to the place pose in
`approach_s` by a weld to a mocap body (the hand's last straight move: a mug's handle threading
the peg), then released; with 0 it is released at the place pose at rest. Then `settle_s` of
physics. Optional (`SimCheckConfig.carry` "rigid", C backend; off by default: measured not to
predict the physical outcome better, docs/SIM_CHECK.md "Carry models"): the body's pose is set
on the line every step instead (`carry_rigid`), stopped and released at rest where the object
would penetrate the static scene deeper than `block_depth_m` (the hand blocked).
The candidate passes when the task's place criterion holds at the end
(`envs.tasks.checks.place_reason`, the physical check's: touching the fixture, the centre of mass
above `checks.min_com_height`, touching neither table nor floor, and, where the task requires
it, upright). Upright is judged against the candidate's own orientation (the world z carried by
the body's rotation since release, within `UPRIGHT_MAX_TILT_DEG`): the check cannot know the true
object's axis, and the policy's place pose is meant to be upright.

`check_candidates` runs it for the lowest-energy finite candidates and returns a rank per
candidate (0 passed, 1 not simulated, 2 failed) that `envs.selection.select_candidates` sorts by
before energy (`place_rank`): failing candidates go after the others, never dropped, so the
check cannot make an episode fail by itself (the reconstruction is approximate: a mug's handle
is mostly lost at occupancy 0.5, docs/SIM_CHECK.md).

Box count: MJX's cost and compile time grow with the geoms, and one compile should serve every
trial of a task, so the reconstruction is coarsened (voxel grown by 25% at a time) until it has
at most `max_boxes` boxes, and MJX pads the body to exactly `max_boxes` with tiny massless boxes
inside the first box (`pad_pieces`). Commands and measurements: docs/SIM_CHECK.md.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import NamedTuple

import mujoco
import numpy as np

from envs import scene as scene_lib
from envs import tasks
from envs.tasks import checks
from ndfjax import reconstruct, shapes

_BACKENDS = ("c", "mjx")
_CARRIES = ("weld", "rigid")
# Piece kinds build_model takes: the reconstruction's boxes; the others for diagnostics on a
# known shape (experiments/carry_agreement.py --true-shape; MJX pads boxes only).
_KINDS = {"box": mujoco.mjtGeom.mjGEOM_BOX, "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE,
          "sphere": mujoco.mjtGeom.mjGEOM_SPHERE, "mesh": mujoco.mjtGeom.mjGEOM_MESH}
RANK_PASSED, RANK_UNCHECKED, RANK_FAILED = 0, 1, 2


@dataclasses.dataclass(frozen=True)
class SimCheckConfig:
    """Settings of the simulated candidate check.

    Attributes:
      enabled: run the check in the selection (off by default, so earlier results compare).
      level: occupancy probability of "inside" for the boxes, in (0, 1); below 0.5 keeps more of
        a mug's thin handle (docs/SIM_CHECK.md).
      cloud_min_points: grid cells holding at least this many observed cloud points count as
        occupied whatever the network says (the observed surface is there; the network loses
        most of a mug's handle, which the cloud shows); 0 = the network's occupancy only.
      voxel_m: starting voxel side of the boxes, metres.
      resolution: occupancy grid cells along the cloud box's longest side.
      max_boxes: at most this many boxes (the voxel grows until they fit).
      settle_s: physics after the release, seconds.
      approach_m: straight carried approach before the release along the task's pre-place
        direction, metres (0: released at the place pose).
      approach_s: duration of that approach, seconds.
      max_candidates: simulate at most this many finite candidates, lowest energy first.
      robust_m: with > 0, each candidate is also simulated moved by +-robust_m along each world
        axis (the hand's and the in-hand pose's error), and passes only if all 7 runs pass.
      timestep: physics timestep, seconds (the scene's).
      backend: "c" (C MuJoCo, one MjData per candidate) or "mjx" (vmapped MJX).
      approach_search: simulate every candidate with each of the task's approach variants
        (`Task.variants`: pre-place offset and release shift; envs/approach_search.py) and
        execute the chosen one; each variant's carried line is its whole pre-place offset at
        the speed approach_m / approach_s. Off: the nominal approach only (as before).
      search_robust_m: with approach_search, each (candidate, variant) is also simulated moved by
        +-search_robust_m along each world axis; the variant that passes most of these runs is
        chosen (0: the first that passes). robust_m must then be 0.
      carry: how the carried approach moves the object: "weld" (a compliant weld to a mocap
        carrier: the object gives way to the fixture and may slide around or through it) or
        "rigid" (the free body's pose is set on the line at every step, as an object held
        rigidly by the hand, then released at rest; C backend only). docs/SIM_CHECK.md "Carry
        models".
      block_depth_m: with carry "rigid" and > 0, the carry stops at the last step before the
        object penetrates the static scene (fixture, table, floor) deeper than this and releases
        the object there, as the policy's hand does when its place line is blocked
        (`motions.place`, release_when_blocked); 0: never blocked.
    """

    enabled: bool = False
    level: float = 0.2
    cloud_min_points: int = 1
    voxel_m: float = 0.006
    resolution: int = 48
    max_boxes: int = 300
    settle_s: float = 1.5
    approach_m: float = 0.04
    approach_s: float = 0.2
    max_candidates: int = 8
    robust_m: float = 0.0
    timestep: float = 0.002
    backend: str = "c"
    approach_search: bool = False
    search_robust_m: float = 0.005
    carry: str = "weld"
    block_depth_m: float = 0.0

    def __post_init__(self):
        if not 0.0 < self.level < 1.0:
            raise ValueError(f"SimCheckConfig.level must be in (0, 1), got {self.level}")
        for name in ("voxel_m", "settle_s", "approach_s", "timestep"):
            if not getattr(self, name) > 0:
                raise ValueError(f"SimCheckConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.approach_m < 0 or self.robust_m < 0:
            raise ValueError("SimCheckConfig.approach_m and robust_m must be >= 0, got "
                             f"{self.approach_m}, {self.robust_m}")
        if self.cloud_min_points < 0:
            raise ValueError("SimCheckConfig.cloud_min_points must be >= 0, got "
                             f"{self.cloud_min_points}")
        if self.max_boxes < 1 or self.max_candidates < 1 or self.resolution < 8:
            raise ValueError("SimCheckConfig: max_boxes and max_candidates must be >= 1 and "
                             f"resolution >= 8, got {self.max_boxes}, {self.max_candidates}, "
                             f"{self.resolution}")
        if self.search_robust_m < 0:
            raise ValueError("SimCheckConfig.search_robust_m must be >= 0, got "
                             f"{self.search_robust_m}")
        if self.approach_search and (self.approach_m <= 0 or self.robust_m > 0):
            raise ValueError("SimCheckConfig.approach_search needs approach_m > 0 (its speed "
                             "reference) and robust_m == 0 (search_robust_m replaces it), got "
                             f"approach_m={self.approach_m}, robust_m={self.robust_m}")
        if self.carry not in _CARRIES or self.block_depth_m < 0:
            raise ValueError(f"SimCheckConfig.carry={self.carry!r} (choose one of {_CARRIES}) "
                             f"and block_depth_m={self.block_depth_m} (must be >= 0)")
        if self.block_depth_m > 0 and self.carry != "rigid":
            raise ValueError("SimCheckConfig.block_depth_m needs carry='rigid' (the weld carry "
                             "gives way to the fixture instead of being blocked)")
        if self.carry == "rigid" and self.backend != "c":
            raise ValueError("SimCheckConfig.carry='rigid' runs on the C backend only; use "
                             "backend='c'")
        if self.backend not in _BACKENDS:
            raise ValueError(f"SimCheckConfig.backend={self.backend!r}; choose one of "
                             f"{_BACKENDS}")


class SimObject(NamedTuple):
    """The object as the check simulates it.

    Attributes:
      pieces: box CollisionPieces in the body frame (world-aligned axes, origin at their centre).
      T_world_body: (4, 4) the body frame at observation (identity rotation).
      voxel_m: the voxel side the boxes were made at (after coarsening).
    """

    pieces: tuple[shapes.CollisionPiece, ...]
    T_world_body: np.ndarray
    voxel_m: float


class CheckModel(NamedTuple):
    """A compiled check model and the ids its evaluation needs."""

    model: mujoco.MjModel
    qpos_adr: int
    body: int
    weld: int
    mocap: int
    object_geoms: np.ndarray
    fixture_geoms: np.ndarray
    table_geoms: np.ndarray
    floor_geom: int


class Outcome(NamedTuple):
    """One simulated candidate: passed, reason ("" when passed), final (4, 4) body pose."""

    success: bool
    reason: str
    T_world_body_final: np.ndarray


# ----------------------------------------------------------------------------------------------
# The object


def object_from_grid(grid: reconstruct.Grid, cfg: SimCheckConfig) -> SimObject:
    """Box pieces of an occupancy grid at cfg.level, coarsened to at most cfg.max_boxes.

    Raises:
      ValueError: no cell reaches cfg.level (nothing to simulate).
    """
    voxel = cfg.voxel_m
    while True:
        boxes = reconstruct.box_pieces(grid, cfg.level, voxel)
        if not boxes:
            raise ValueError(f"no occupancy >= {cfg.level} in the grid (max "
                             f"{float(grid.occ.max()):.3f}): nothing to simulate")
        if len(boxes) <= cfg.max_boxes:
            break
        voxel *= 1.25
    return object_from_pieces(boxes, voxel)


def object_from_pieces(boxes_world: Sequence[shapes.CollisionPiece], voxel_m: float = 0.0
                       ) -> SimObject:
    """A SimObject of world-frame box pieces: the body origin at the mean of their centres."""
    origin = np.mean([np.asarray(b.pos, np.float64) for b in boxes_world], axis=0)
    pieces = tuple(dataclasses.replace(b, pos=np.asarray(b.pos, np.float64) - origin)
                   for b in boxes_world)
    T = np.eye(4)
    T[:3, 3] = origin
    return SimObject(pieces, T, float(voxel_m))


def network_grid(params: dict, net_cfg, cloud_world: np.ndarray,
                 cfg: SimCheckConfig) -> reconstruct.Grid:
    """The network's occupancy on a grid around an observed cloud
    (`ndfjax.reconstruct.occupancy_grid`, cfg.resolution cells along the longest side)."""
    import jax.numpy as jnp

    from ndfjax import occnet

    rcfg = reconstruct.ReconConfig(resolution=cfg.resolution, level=cfg.level,
                                   piece_voxel_m=cfg.voxel_m)
    latent = occnet.encode(params, net_cfg, jnp.asarray(cloud_world, jnp.float32))
    lo, spacing, shape = reconstruct.grid_box(cloud_world, rcfg)
    return reconstruct.occupancy_grid(params, net_cfg, latent, lo, spacing, shape, rcfg.chunk)


def with_cloud(grid: reconstruct.Grid, cloud_world: np.ndarray, min_points: int
               ) -> reconstruct.Grid:
    """The grid with every cell that holds at least `min_points` cloud points set to occupancy
    1 (min_points 0: unchanged). Points outside the grid are ignored."""
    if min_points <= 0:
        return grid
    idx = np.rint((np.asarray(cloud_world, np.float64) - grid.lo) / grid.spacing).astype(int)
    inside = np.all((idx >= 0) & (idx < np.array(grid.occ.shape)), axis=1)
    counts = np.zeros(grid.occ.shape, np.int64)
    np.add.at(counts, tuple(idx[inside].T), 1)
    return grid._replace(occ=np.where(counts >= min_points, np.float32(1.0), grid.occ))


def reconstruct_object(params: dict, net_cfg, cloud_world: np.ndarray,
                       cfg: SimCheckConfig) -> SimObject:
    """The SimObject of an observed cloud: `network_grid`, `with_cloud`, `object_from_grid`."""
    grid = network_grid(params, net_cfg, cloud_world, cfg)
    return object_from_grid(with_cloud(grid, cloud_world, cfg.cloud_min_points), cfg)


def pad_pieces(pieces: Sequence[shapes.CollisionPiece], n: int) -> tuple:
    """`pieces` padded to exactly n with 0.1 mm boxes at the first piece's centre (inside the
    object: they touch something only where that box does); their mass is zeroed in
    `build_model` (geom density 0)."""
    if len(pieces) > n:
        raise ValueError(f"{len(pieces)} pieces do not fit in {n}; raise max_boxes")
    tiny = shapes.CollisionPiece("box", np.asarray(pieces[0].pos, np.float64),
                                 np.array([1.0, 0.0, 0.0, 0.0]), np.full(3, 1e-4))
    return tuple(pieces) + (tiny,) * (n - len(pieces))


# ----------------------------------------------------------------------------------------------
# The model


def build_model(scene_cfg: scene_lib.SceneConfig, task: str | tasks.Task, obj: SimObject,
                cfg: SimCheckConfig, n_pieces: int | None = None) -> CheckModel:
    """Floor, table top, the task's fixture (its `Fixture.build`, as in the scene) and the object
    as a free body of boxes (density: the task's), with a weld to a mocap carrier (inactive).

    Args:
      scene_cfg: the trial's scene settings (fixture positions).
      task: the task.
      obj: the simulated object.
      cfg: check settings (timestep).
      n_pieces: pad the body to this many boxes (`pad_pieces`; None: as many as obj has).
    """
    spec_task = tasks.get(task)
    density = (spec_task.density_kg_m3 if scene_cfg.object_density_kg_m3 is None
               else float(scene_cfg.object_density_kg_m3))
    spec = mujoco.MjSpec()
    spec.option.timestep = cfg.timestep
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = (mujoco.mjtCone.mjCONE_ELLIPTIC if scene_cfg.cone == "elliptic"
                        else mujoco.mjtCone.mjCONE_PYRAMIDAL)
    spec.option.impratio = scene_cfg.impratio
    spec.add_material(name="fixture_mat")  # Fixture.build refers to it
    wb = spec.worldbody
    wb.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[3.0, 3.0, 0.05],
                pos=[0.0, 0.0, -scene_lib.TABLE_HEIGHT])
    sx, sy = 0.5 * scene_lib.TABLE_SIZE_XY[0], 0.5 * scene_lib.TABLE_SIZE_XY[1]
    wb.add_geom(name="table_top", type=mujoco.mjtGeom.mjGEOM_BOX,
                size=[sx, sy, 0.5 * scene_lib.TABLE_THICKNESS],
                pos=[0.0, 0.0, -0.5 * scene_lib.TABLE_THICKNESS], friction=[0.8, 0.005, 0.0001])
    spec_task.fixture.build(spec, scene_cfg)
    pieces = obj.pieces if n_pieces is None else pad_pieces(obj.pieces, n_pieces)
    body = wb.add_body(name="object")
    body.add_freejoint(name="object_free")
    for i, p in enumerate(pieces):
        if p.kind not in _KINDS or (p.kind != "box" and n_pieces is not None):
            raise ValueError(f"sim_check simulates box pieces (capsule, sphere and mesh pieces "
                             f"only unpadded, C backend); piece {i} is a {p.kind!r}")
        real = i < len(obj.pieces)
        kw = {}
        if p.kind == "mesh":
            spec.add_mesh(name=f"object_piece{i}_mesh",
                          uservert=np.asarray(p.vertices, float).reshape(-1).tolist())
            kw["meshname"] = f"object_piece{i}_mesh"
        body.add_geom(name=f"object_piece{i}", type=_KINDS[p.kind],
                      pos=np.asarray(p.pos, float).tolist(), quat=np.asarray(p.quat).tolist(),
                      size=np.asarray(p.size, float).tolist(), density=density if real else 0.0,
                      friction=list(scene_lib.OBJECT_FRICTION), **kw)
    carrier = wb.add_body(name="carrier", mocap=True)
    carrier.add_site(name="carrier_site", size=[0.005, 0, 0])
    # Weld data: anchor (3), relative pose (position 3, quaternion 4), torque scale, and one
    # spare slot; the identity relative pose makes the body follow the carrier's pose exactly.
    spec.add_equality(name="carry", type=mujoco.mjtEq.mjEQ_WELD, name1="object",
                      name2="carrier", objtype=mujoco.mjtObj.mjOBJ_BODY, active=False,
                      data=[0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 1, 0],
                      solref=[scene_cfg.hold_solref_timeconst, 1.0])
    model = spec.compile()

    def ids(prefix):
        return np.array([g for g in range(model.ngeom)
                         if (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
                             ).startswith(prefix)], np.int64)

    bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "object")
    jnt = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "object_free")
    return CheckModel(model, int(model.jnt_qposadr[jnt]), int(bid),
                      int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_EQUALITY, "carry")),
                      int(model.body_mocapid[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY,
                                                               "carrier")]),
                      ids("object_piece"), ids(f"{spec_task.fixture.name}_"), ids("table_"),
                      int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "floor")))


def _pose_qpos(T: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(T[:3, :3], np.float64).reshape(9))
    return np.concatenate([T[:3, 3], q])


def _qpos_pose(qpos7: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, np.asarray(qpos7[3:7], np.float64))
    T[:3, :3] = R.reshape(3, 3)
    T[:3, 3] = qpos7[:3]
    return T


def _steps(cfg: SimCheckConfig, offsets_world: np.ndarray | None = None) -> tuple[int, int]:
    """(approach steps, total steps). With per-run offsets, the longest is carried at the speed
    approach_m / approach_s (every run in the same number of steps)."""
    if offsets_world is None:
        n_app = int(round(cfg.approach_s / cfg.timestep)) if cfg.approach_m > 0 else 0
    else:
        longest = float(np.max(np.linalg.norm(offsets_world, axis=-1)))
        n_app = int(round(cfg.approach_s * longest / cfg.approach_m / cfg.timestep))
    return n_app, n_app + int(round(cfg.settle_s / cfg.timestep))


def _start_poses(T_world_body_place: np.ndarray, approach_dir_world, cfg: SimCheckConfig,
                 offsets_world: np.ndarray | None = None):
    """(K, 4, 4) start poses: back by approach_m along the unit approach direction, or by each
    run's own (K, 3) offset."""
    T0 = np.array(T_world_body_place, np.float64)
    if offsets_world is not None:
        T0[:, :3, 3] += np.asarray(offsets_world, np.float64)
    elif cfg.approach_m > 0:
        d = np.asarray(approach_dir_world, np.float64)
        T0[:, :3, 3] += cfg.approach_m * d / np.linalg.norm(d)
    return T0


# ----------------------------------------------------------------------------------------------
# Simulation backends: final body qpos (K, 7) of every candidate


def simulate_c(cm: CheckModel, T_world_body_place: np.ndarray, approach_dir_world,
               cfg: SimCheckConfig, offsets_world: np.ndarray | None = None) -> np.ndarray:
    """C MuJoCo, one MjData per candidate (module docstring). Returns (K, 7) final qpos.
    offsets_world: (K, 3) each run's own carried approach (None: approach_m along the
    direction)."""
    m = cm.model
    n_app, n_total = _steps(cfg, offsets_world)
    starts = _start_poses(T_world_body_place, approach_dir_world, cfg, offsets_world)
    out = np.zeros((len(starts), 7))
    for k, (T_start, T_place) in enumerate(zip(starts, T_world_body_place, strict=True)):
        d = mujoco.MjData(m)
        q_start, q_place = _pose_qpos(T_start), _pose_qpos(T_place)
        if cfg.carry == "rigid":
            carry_rigid(cm, d, q_start, q_place, n_app, cfg.block_depth_m)
            for _ in range(n_total - n_app):
                mujoco.mj_step(m, d)
            out[k] = d.qpos[cm.qpos_adr:cm.qpos_adr + 7]
            continue
        d.qpos[cm.qpos_adr:cm.qpos_adr + 7] = q_start
        d.mocap_pos[cm.mocap], d.mocap_quat[cm.mocap] = q_start[:3], q_start[3:]
        d.eq_active[cm.weld] = n_app > 0
        for i in range(n_total):
            if i < n_app:
                s = (i + 1) / n_app
                d.mocap_pos[cm.mocap] = (1 - s) * q_start[:3] + s * q_place[:3]
            elif i == n_app and n_app > 0:
                d.eq_active[cm.weld] = 0
            mujoco.mj_step(m, d)
        out[k] = d.qpos[cm.qpos_adr:cm.qpos_adr + 7]
    return out


def static_depth(cm: CheckModel, d: mujoco.MjData) -> float:
    """The object's deepest penetration into the static scene (fixture, table, floor) among the
    contacts of d (after mj_forward), metres; 0 when it touches nothing. The object is the only
    moving body with geoms, so each of its contacts is with the static scene."""
    n = d.ncon
    if n == 0:
        return 0.0
    mine = np.isin(d.contact.geom1[:n], cm.object_geoms) | np.isin(d.contact.geom2[:n],
                                                                   cm.object_geoms)
    return float(max(0.0, np.max(-d.contact.dist[:n][mine], initial=0.0)))


def carry_rigid(cm: CheckModel, d: mujoco.MjData, q_start: np.ndarray, q_place: np.ndarray,
                n_app: int, block_depth_m: float = 0.0) -> int:
    """The rigid carry (`SimCheckConfig.carry` "rigid"): the body's pose set on the straight line
    from q_start to q_place (qpos 7, the orientation q_place's) in n_app steps, with zero
    velocity (released at rest, as the hand stops before it opens). With block_depth_m > 0 it
    stops at the last pose before the object would penetrate the static scene deeper than that
    (`static_depth`). Returns the steps carried (n_app when not blocked); d holds the release
    pose."""
    a = cm.qpos_adr
    d.qpos[a:a + 7] = q_place
    d.qvel[:] = 0.0
    if block_depth_m <= 0 or n_app == 0:
        return n_app
    for i in range(n_app):
        s = (i + 1) / n_app
        d.qpos[a:a + 3] = (1 - s) * q_start[:3] + s * q_place[:3]
        mujoco.mj_forward(cm.model, d)
        if static_depth(cm, d) > block_depth_m:
            d.qpos[a:a + 3] = (1 - i / n_app) * q_start[:3] + i / n_app * q_place[:3]
            return i
    return n_app


def simulate_mjx(cm: CheckModel, T_world_body_place: np.ndarray, approach_dir_world,
                 cfg: SimCheckConfig, offsets_world: np.ndarray | None = None) -> np.ndarray:
    """The same physics in MJX, jitted and vmapped over the candidates (and, with offsets_world,
    their variants: more rows). Returns (K, 7)."""
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    n_app, n_total = _steps(cfg, offsets_world)
    starts = _start_poses(T_world_body_place, approach_dir_world, cfg, offsets_world)
    q_start = np.stack([_pose_qpos(T) for T in starts])
    q_place = np.stack([_pose_qpos(T) for T in T_world_body_place])
    mx = mjx.put_model(cm.model)
    run = _mjx_rollout(n_app, n_total, cm.qpos_adr, cm.mocap, cm.weld)
    out = run(mx, jnp.asarray(q_start), jnp.asarray(q_place))
    return np.asarray(jax.device_get(out), np.float64)


def _mjx_rollout(n_app: int, n_total: int, qadr: int, mocap: int, weld: int):
    """A jitted, candidate-vmapped rollout (one compile per model size and step counts)."""
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    def one(mx, q0, q1):  # q0, q1: (7,) start and place pose of one candidate
        d = mjx.make_data(mx)
        d = d.replace(qpos=d.qpos.at[qadr:qadr + 7].set(q0),
                      mocap_pos=d.mocap_pos.at[mocap].set(q0[:3]),
                      mocap_quat=d.mocap_quat.at[mocap].set(q0[3:]))

        def step(i, d):
            s = jnp.minimum((i + 1) / max(n_app, 1), 1.0)
            d = d.replace(mocap_pos=d.mocap_pos.at[mocap].set((1 - s) * q0[:3] + s * q1[:3]),
                          eq_active=d.eq_active.at[weld].set(i < n_app))
            return mjx.step(mx, d)

        return jax.lax.fori_loop(0, n_total, step, d).qpos[qadr:qadr + 7]

    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0)))


# ----------------------------------------------------------------------------------------------
# Outcome and the candidate ranking


def outcome(cm: CheckModel, qpos7: np.ndarray, T_world_body_place: np.ndarray,
            scene_cfg: scene_lib.SceneConfig, task: str | tasks.Task) -> Outcome:
    """The task's place criterion (`checks.place_reason`, require_free as the physical check)
    for a final body pose, evaluated with C MuJoCo contacts (module docstring: upright)."""
    m = cm.model
    d = mujoco.MjData(m)
    d.qpos[cm.qpos_adr:cm.qpos_adr + 7] = qpos7
    mujoco.mj_forward(m, d)
    g1, g2 = d.contact.geom1, d.contact.geom2

    def touches(b):
        a = cm.object_geoms
        return bool(np.any((np.isin(g1, a) & np.isin(g2, b)) | (np.isin(g1, b) & np.isin(g2, a))))

    T_final = _qpos_pose(qpos7)
    z_carried = T_final[:3, :3] @ np.asarray(T_world_body_place)[:3, :3].T @ np.array([0, 0, 1.0])
    tilt = np.rad2deg(np.arccos(np.clip(z_carried[2], -1.0, 1.0)))
    height_ok = float(d.xipos[cm.body][2]) >= checks.min_com_height(scene_cfg, task)
    reason = checks.place_reason(
        touches(cm.fixture_geoms), height_ok, touches(cm.table_geoms),
        touches(np.array([cm.floor_geom])), False, tilt <= checks.UPRIGHT_MAX_TILT_DEG,
        tasks.get(task).upright_required, require_free=True)
    return Outcome(reason == "", reason, T_final)


def simulate(cm: CheckModel, T_world_body_place: np.ndarray, approach_dir_world,
             scene_cfg: scene_lib.SceneConfig, task: str | tasks.Task,
             cfg: SimCheckConfig, offsets_world: np.ndarray | None = None) -> list[Outcome]:
    """Every candidate's Outcome with cfg.backend (the final poses judged by `outcome`);
    offsets_world: (K, 3) each run's own carried approach (None: approach_m along
    approach_dir_world)."""
    sim = simulate_mjx if cfg.backend == "mjx" else simulate_c
    q = sim(cm, np.asarray(T_world_body_place, np.float64), approach_dir_world, cfg,
            offsets_world)
    return [outcome(cm, qk, Tk, scene_cfg, task) for qk, Tk in zip(q, T_world_body_place,
                                                                   strict=True)]


def check_candidates(scene_cfg: scene_lib.SceneConfig, task: str | tasks.Task, obj: SimObject,
                     T_rel_all: np.ndarray, place_energy: np.ndarray,
                     cfg: SimCheckConfig) -> tuple[np.ndarray, dict]:
    """Simulated place check of the lowest-energy finite candidates.

    Args:
      scene_cfg: the trial's scene settings (fixture positions).
      task: the task (fixture, criterion, pre-place direction).
      obj: the reconstructed object (`reconstruct_object`).
      T_rel_all: (Mp, 4, 4) the place starts' motions of the observed object.
      place_energy: (Mp,) their energies.
      cfg: check settings.

    Returns:
      (rank (Mp,) int: RANK_PASSED / RANK_UNCHECKED / RANK_FAILED, a JSON-ready summary:
       {"simulated", "passed", "reasons": {candidate index: reason}, "n_boxes", "voxel_m"}).
    """
    chosen = simulated_candidates(T_rel_all, place_energy, cfg.max_candidates)
    rank = np.full(len(place_energy), RANK_UNCHECKED, np.int64)
    summary = {"simulated": len(chosen), "passed": 0, "reasons": {},
               "n_boxes": len(obj.pieces), "voxel_m": obj.voxel_m}
    if not chosen:
        return rank, summary
    n_pieces = cfg.max_boxes if cfg.backend == "mjx" else None
    cm = build_model(scene_cfg, task, obj, cfg, n_pieces)
    T_place = np.stack([np.asarray(T_rel_all[i], np.float64) @ obj.T_world_body
                        for i in chosen])
    approach = tasks.get(task).preplace_offset_world(scene_cfg)
    shifts = robust_shifts(cfg.robust_m)  # (S, 3)
    T_runs = np.repeat(T_place, len(shifts), axis=0)
    T_runs[:, :3, 3] += np.tile(shifts, (len(chosen), 1))
    outs = simulate(cm, T_runs, approach, scene_cfg, task, cfg)
    for j, i in enumerate(chosen):
        runs = outs[j * len(shifts):(j + 1) * len(shifts)]
        failed = [o.reason for o in runs if not o.success]
        rank[i] = RANK_FAILED if failed else RANK_PASSED
        summary["reasons"][str(i)] = failed[0] if failed else ""
        summary["passed"] += int(not failed)
    return rank, summary


def simulated_candidates(T_rel_all: np.ndarray, place_energy: np.ndarray, n: int) -> list[int]:
    """Indices of the at most n lowest-energy candidates with finite energy and pose."""
    pe = np.where(np.isfinite(place_energy), place_energy, np.inf)
    finite = [int(i) for i in np.argsort(pe, kind="stable")
              if np.isfinite(pe[i]) and np.all(np.isfinite(T_rel_all[i]))]
    return finite[:n]


def robust_shifts(robust_m: float) -> np.ndarray:
    """(1, 3) zero, or (7, 3): zero and +-robust_m along each world axis, metres."""
    if robust_m <= 0:
        return np.zeros((1, 3))
    return np.concatenate([np.zeros((1, 3)), robust_m * np.eye(3), -robust_m * np.eye(3)])
