"""Scripted expert for every task, and the demonstration file format.

The expert knows each training instance's true geometry (ndfjax.shapes.semantic_frames, the
shape's SDF) and the object's true start pose (upright, random yaw, near the table centre). Its
candidates come from the task (`Task.expert_plans`, envs/tasks/<task>.py, built from the grasp
geometry of envs/tasks/grasps.py): each a grasp pose T_world_tcp (tcp: z = approach, y = the
fingers' closing line, origin between the pad centres), e.g. on a mug's or bowl's rim from above
or across a bottle's neck from the side, and a place pose T_world_obj (a mug hung by its handle
on the peg; an object upright on the shelf), with the rigid transform T_place_rel =
T_world_obj_place @ inv(T_world_obj_start) that carries object and gripper from grasp to place.
The expert runs the shared episode pipeline (envs/pipeline.py): observe, propose (the task's
candidates, `candidate_plans`), select (`select_plan`: the first candidate whose grasp,
pre-grasp, lifted, place, pre-place and retreat poses all have IK solutions), then the teleport
check and `pipeline.execute` with EXPERT_RULES (grasp with a two-stage close, lift, place). A
demonstration is kept only when the grasp check and the physical place check (envs.tasks)
succeed; the teleport place check is run and recorded too. Failure names: envs/failures.py.

Demonstration file (`save_demo`, `load_demo`; docs/DEMOS.md documents every field): a compressed
.npz with the object cloud the cameras saw at the start, the grasp and place poses, the fixture
pose, the gripper and fixture query points, the instance's ShapeParams, seed, task, success flags
and FORMAT_VERSION.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import tempfile
import zipfile

import mujoco
import numpy as np

from envs import failures, pipeline, query_points, robot, tasks
from envs import render as render_lib
from envs import scene as scene_lib
from envs.pipeline import EMPTY_CLOSE_M  # noqa: F401  (the expert's and the policy's)
from envs.query_points import (  # noqa: F401  (one definition, envs/query_points.py)
    N_QUERY_POINTS,
    QUERY_SEED,
    fixture_query_points,
    gripper_query_points,
    hand_bounding_box_tcp,
)
from envs.tasks.grasps import (  # noqa: F401  (the expert's grasp geometry, used to live here)
    BOTTLE_MAX_BODY_DIAMETER_M,
    BOTTLE_MIN_NECK_M,
    FINGER_TIP_BEYOND_TCP_M,
    MUG_MIN_GRASP_ANGLE_FROM_HANDLE_DEG,
    PAD_HALF_HEIGHT_M,
    PRECLOSE_GAP_M,
    RIM_GRASP_DEPTH_M,
    Plan,
    bottle_grasp_height,
    rim_grasps,
    side_grasp,
    wall_radii,
)
from envs.timing import Stopwatch
from ndfjax import shapes, validate

FORMAT_VERSION = 1
START_XY_HALF_RANGE_M = 0.05  # object start: uniform in a 10 x 10 cm square at the table centre


class DemoFormatError(ValueError):
    """A demonstration file is missing, corrupt, of another version, or lacks a field."""


@dataclasses.dataclass(frozen=True)
class DemoConfig:
    """Settings of one scripted episode.

    Attributes:
      task: a registered task name (envs.tasks.TASKS).
      render: camera and cloud settings (envs.render.RenderConfig; 4 cameras, 1000 points).
      start_xy_half_range_m: the object starts uniformly within +-this of the table centre.
      check_ik: check the IK of each candidate's key poses before executing it.
      settle_s: physics after release before the physical place check (seconds).
      teleport_s: physics of the teleport place check (seconds).
      n_query_points: query points per frame.
      query_seed: seed of the query points (the same for every demo).
      render_final_rgb: also render an RGB image of the final state (EpisodeResult.final_rgb).
    """

    task: str = "mug"
    render: render_lib.RenderConfig = dataclasses.field(default_factory=render_lib.RenderConfig)
    start_xy_half_range_m: float = START_XY_HALF_RANGE_M
    check_ik: bool = True
    settle_s: float = tasks.PHYSICAL_SETTLE_S
    teleport_s: float = tasks.TELEPORT_DURATION_S
    n_query_points: int = N_QUERY_POINTS
    query_seed: int = QUERY_SEED
    render_final_rgb: bool = False

    def __post_init__(self):
        tasks.get(self.task)


@dataclasses.dataclass(frozen=True)
class Demo:
    """One demonstration. Frames: world (origin at the table-top centre, z up), tcp (z approach,
    y closing line), fixture (the rack or shelf body frame); metres.

    Attributes:
      format_version: FORMAT_VERSION of the file.
      task, category, fixture: task name, shapes category, the task's fixture name.
      seed: the episode seed (shape instance = shapes.sample_params(category, seed)).
      cloud_world: (N, 3) float32, the fused object cloud the cameras saw at the start.
      T_world_obj_start: (4, 4) object pose at the start.
      T_world_tcp_grasp: (4, 4) gripper (tcp) pose at the grasp.
      T_world_obj_place: (4, 4) the place pose the expert aimed for.
      T_place_rel: (4, 4) T_world_obj_place @ inv(T_world_obj_start) (world frame, moves the
        object and the grasping gripper rigidly: T_world_tcp_place = T_place_rel @ grasp).
      T_world_fixture: (4, 4) rack or shelf pose.
      T_world_obj_final: (4, 4) the object's pose after the physical place and settling.
      query_pts_gripper_tcp: (Q, 3) float32, uniform in the hand's bounding box, tcp frame.
      query_pts_fixture: (Q, 3) float32, uniform in the fixture's bounding box, fixture frame.
      params: the instance's ShapeParams.
      grasp_success, place_success_teleport, place_success_physical: check outcomes.
    """

    format_version: int
    task: str
    category: str
    fixture: str
    seed: int
    cloud_world: np.ndarray
    T_world_obj_start: np.ndarray
    T_world_tcp_grasp: np.ndarray
    T_world_obj_place: np.ndarray
    T_place_rel: np.ndarray
    T_world_fixture: np.ndarray
    T_world_obj_final: np.ndarray
    query_pts_gripper_tcp: np.ndarray
    query_pts_fixture: np.ndarray
    params: shapes.ShapeParams
    grasp_success: bool
    place_success_teleport: bool
    place_success_physical: bool

    @property
    def T_world_tcp_place(self) -> np.ndarray:
        """(4, 4) gripper pose at the place: T_place_rel @ T_world_tcp_grasp."""
        return self.T_place_rel @ self.T_world_tcp_grasp


@dataclasses.dataclass(frozen=True)
class EpisodeResult:
    """Outcome of `run_episode`.

    Attributes:
      task, seed: what ran.
      success: grasp check and physical place check both succeeded (a demo was made).
      grasp_success, place_success_teleport, place_success_physical: the checks (False when not
        reached).
      reason: "" on success, else the first failure ("no_grasp_candidate", "ik_infeasible", a
        motion phase reason of envs.robot, "grasp_<GraspCheck.reason>",
        "place_<PlaceCheck.reason>").
      wall_s: wall time of the episode, seconds.
      timing: envs.robot timing of the motion (ik_s, physics_s, sim_s, ...).
      demo: the Demo (also for failures once the motion ran, with the flags False), or None.
      final_rgb: (H, W, 3) uint8 image of the final state (DemoConfig.render_final_rgb), or None.
    """

    task: str
    seed: int
    success: bool
    grasp_success: bool
    place_success_teleport: bool
    place_success_physical: bool
    reason: str
    wall_s: float
    timing: dict
    demo: Demo | None
    final_rgb: np.ndarray | None = None


# ----------------------------------------------------------------------------------------------
# Geometry of the expert


def start_pose(seed: int, xy_half_range_m: float = START_XY_HALF_RANGE_M) -> np.ndarray:
    """T_world_obj (4, 4) of an upright start: yaw U[-pi, pi], xy uniform near the table centre.

    Drawn from its own stream of the episode seed (independent of the shape's draw).
    """
    rng = np.random.default_rng([int(seed), 1])
    yaw = rng.uniform(-np.pi, np.pi)
    xy = rng.uniform(-xy_half_range_m, xy_half_range_m, size=2)
    return scene_lib.object_on_table_pose(yaw, xy)


def candidate_plans(task: str | tasks.Task, params: shapes.ShapeParams,
                    T_world_obj_start: np.ndarray, scene_cfg: scene_lib.SceneConfig,
                    com_obj: np.ndarray | None = None) -> list[Plan]:
    """The expert's candidates in order of preference (empty when no grasp fits the object):
    the task's `expert_plans` (envs/tasks/<task>.py)."""
    spec = tasks.get(task)
    if shapes.category_name(params) != spec.category:
        raise ValueError(f"task {spec.name!r} needs a {spec.category}, got a "
                         f"{shapes.category_name(params)}")
    return spec.expert_plans(params, T_world_obj_start, scene_cfg, com_obj)


def plan_is_feasible(scene: scene_lib.Scene, plan: Plan, T_world_obj_start: np.ndarray,
                     motion: robot.MotionConfig) -> bool:
    """Whether the grasp, pre-grasp, lifted, place, pre-place and retreat tcp poses all have IK
    solutions (collision-free against table, rack and shelf)."""
    q0 = robot.robot_index(scene.model).q_home
    T_g = plan.T_world_tcp_grasp
    T_pre = T_g.copy()
    T_pre[:3, 3] -= motion.pregrasp_offset_m * T_g[:3, 2]
    T_lift = T_g.copy()
    T_lift[2, 3] += motion.lift_height_m
    T_p = plan.T_world_tcp_place(T_world_obj_start)
    T_pp = T_p.copy()
    T_pp[:3, 3] += plan.preplace_offset_world
    T_ret = T_p.copy()
    T_ret[:3, 3] -= motion.retreat_offset_m * T_p[:3, 2]
    for T in (T_g, T_pre, T_lift, T_p, T_pp, T_ret):
        if not robot.solve_ik(scene.model, T, q0, motion.ik).success:
            return False
    return True


# ----------------------------------------------------------------------------------------------
# The episode: observe -> propose (the task's expert_plans) -> select (first feasible plan) ->
# check_teleport, execute (envs/pipeline.py, EXPERT_RULES) -> the demo


def select_plan(scene: scene_lib.Scene, plans: list[Plan], T_world_obj_start: np.ndarray,
                motion: robot.MotionConfig, check_ik: bool = True) -> Plan | None:
    """The expert's select: the first plan whose key poses all have IK solutions
    (`plan_is_feasible`; with check_ik False, the first plan), or None."""
    for plan in plans:
        if not check_ik or plan_is_feasible(scene, plan, T_world_obj_start, motion):
            return plan
    return None


def plan_choice(plan: Plan, T_world_obj_start: np.ndarray) -> pipeline.Choice:
    """The pipeline's Choice of an expert plan."""
    return pipeline.Choice(plan.T_world_tcp_grasp, plan.T_world_tcp_place(T_world_obj_start),
                           plan.T_world_obj_place, plan.preclose_m, plan.preplace_offset_world)


def expert_reason(run: pipeline.Execution) -> str:
    """The expert's name of an execution's outcome ("" on success; envs/failures.py): the first
    failed motion phase's own reason, or the failed check's, prefixed by its check."""
    if not run.grasp_motion.success:
        return run.grasp_motion.reason
    if not run.grasp_check.success:
        return failures.grasp_reason(run.grasp_check.reason)
    if not run.place_motion.success:
        return run.place_motion.reason
    if not run.place_check.success:
        return failures.place_reason(run.place_check.reason)
    return ""


def _observe(scene: scene_lib.Scene, cfg: DemoConfig, seed: int) -> np.ndarray:
    """(N, 3) float32 start cloud (`pipeline.observe`, render draw [seed, 2]).

    Raises:
      envs.render.ObjectNotVisible: the cameras do not see the object.
    """
    obs, why = pipeline.observe(scene, cfg.render, np.random.default_rng([int(seed), 2]))
    if obs is None:
        raise render_lib.ObjectNotVisible(why)
    return obs.points_world.astype(np.float32)


def run_episode(seed: int, cfg: DemoConfig) -> EpisodeResult:
    """One scripted demonstration on the training instance `seed` of the task's category.

    Builds the scene, poses the object upright (start_pose(seed)), records the cloud, chooses
    the first feasible candidate plan, grasps and lifts (grasp check), places, settles and runs
    the physical place check; the teleport check runs on the chosen place pose before the motion.
    All randomness comes from `seed`.
    """
    watch = Stopwatch()
    task = cfg.task
    spec = tasks.get(task)
    if shapes.split_of(seed) != "train":
        raise ValueError(f"seed {seed} is a test instance; demonstrations use training seeds "
                         f"(shapes.split_seeds('train', n))")
    params = shapes.sample_params(spec.category, seed)
    scene_cfg = scene_lib.SceneConfig(task=task)
    scene = scene_lib.build_scene(scene_cfg, scene_lib.object_asset_from_shape(params))
    T_start = start_pose(seed, cfg.start_xy_half_range_m)
    scene_lib.reset_to_home(scene, T_start)

    def result(reason, grasp_ok=False, tele_ok=False, phys_ok=False, timing=None, demo=None):
        return EpisodeResult(task, int(seed), reason == "", grasp_ok, tele_ok, phys_ok, reason,
                             watch.elapsed(), timing or {}, demo)

    cloud = _observe(scene, cfg, seed)
    query_gripper = gripper_query_points(scene.model, cfg.n_query_points, cfg.query_seed)
    query_fixture = fixture_query_points(scene, task, cfg.n_query_points, cfg.query_seed,
                                         box=query_points.FIXTURE_BOX_WHOLE)
    motion = pipeline.motion_config(scene, pipeline.EXPERT_MOTION)
    plans = candidate_plans(task, params, T_start, scene_cfg,
                            com_obj=scene.model.body_ipos[scene.object_body])
    if not plans:
        return result(failures.NO_GRASP_CANDIDATE)
    chosen = select_plan(scene, plans, T_start, motion, cfg.check_ik)
    if chosen is None:
        return result(failures.IK_INFEASIBLE)
    tele = pipeline.check_teleport(scene, task, chosen.T_world_obj_place, cfg.teleport_s)
    run = pipeline.execute(scene, task, plan_choice(chosen, T_start), T_start, motion,
                           pipeline.EXPERT_RULES, settle_s=cfg.settle_s)
    timing = {**pipeline.motion_timings(run.executor, scene), "plan": chosen.label}
    grasp_ok = run.grasp_check is not None and run.grasp_check.success
    phys_ok = run.place_check is not None and run.place_check.success
    demo = Demo(
        format_version=FORMAT_VERSION, task=task, category=spec.category,
        fixture=spec.fixture.name, seed=int(seed), cloud_world=cloud,
        T_world_obj_start=T_start, T_world_tcp_grasp=chosen.T_world_tcp_grasp,
        T_world_obj_place=chosen.T_world_obj_place, T_place_rel=chosen.T_place_rel(T_start),
        T_world_fixture=tasks.T_world_fixture(scene, task),
        T_world_obj_final=scene_lib.get_object_pose(scene),
        query_pts_gripper_tcp=query_gripper, query_pts_fixture=query_fixture,
        params=params, grasp_success=grasp_ok, place_success_teleport=tele.success,
        place_success_physical=phys_ok)
    rgb = render_rgb(scene, task) if cfg.render_final_rgb else None
    return dataclasses.replace(
        result(expert_reason(run), grasp_ok, tele.success, phys_ok, timing, demo),
        final_rgb=rgb)


def render_rgb(scene: scene_lib.Scene, task: str | tasks.Task, width: int = 640, height: int = 480
               ) -> np.ndarray:
    """(H, W, 3) uint8 RGB of the scene from the task's free camera (Task.view)."""
    view = tasks.get(task).view
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    T = tasks.T_world_fixture(scene, task)
    cam.lookat[:] = T[:3, 3] + np.array([0.0, 0.0, view.lookat_above_fixture_m])
    cam.distance = view.distance_m
    cam.azimuth = view.azimuth_deg
    cam.elevation = view.elevation_deg
    with mujoco.Renderer(scene.model, height=height, width=width) as renderer:
        renderer.update_scene(scene.data, camera=cam)
        return renderer.render().copy()


# ----------------------------------------------------------------------------------------------
# File format


_POSE_FIELDS = ("T_world_obj_start", "T_world_tcp_grasp", "T_world_obj_place", "T_place_rel",
                "T_world_fixture", "T_world_obj_final")
_FLAG_FIELDS = ("grasp_success", "place_success_teleport", "place_success_physical")
_STR_FIELDS = ("task", "category", "fixture")
_PARAM_PREFIX = "params_"


def _demo_arrays(demo: Demo) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {
        "format_version": np.asarray(demo.format_version, np.int32),
        "seed": np.asarray(demo.seed, np.int64),
        "cloud_world": np.asarray(demo.cloud_world, np.float32),
        "query_pts_gripper_tcp": np.asarray(demo.query_pts_gripper_tcp, np.float32),
        "query_pts_fixture": np.asarray(demo.query_pts_fixture, np.float32),
    }
    for k in _STR_FIELDS:
        out[k] = np.asarray(getattr(demo, k))
    for k in _POSE_FIELDS:
        out[k] = np.asarray(getattr(demo, k), np.float64)
    for k in _FLAG_FIELDS:
        out[k] = np.asarray(bool(getattr(demo, k)))
    for k, v in demo.params._asdict().items():
        out[_PARAM_PREFIX + k] = np.asarray(v)
    return out


def save_demo(path: str | os.PathLike, demo: Demo) -> pathlib.Path:
    """Write a demo to `path` (.npz, compressed), atomically: a temp file renamed into place."""
    path = pathlib.Path(path)
    if path.suffix != ".npz":
        raise ValueError(f"demo files end in .npz, got {path}")
    _validate(demo, str(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.stem + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez_compressed(f, **_demo_arrays(demo))
        os.chmod(tmp, 0o644)  # mkstemp makes it private; demos are shared files
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    return path


def _expected_keys() -> set[str]:
    return ({"format_version", "seed", "cloud_world", "query_pts_gripper_tcp",
             "query_pts_fixture"} | set(_STR_FIELDS) | set(_POSE_FIELDS) | set(_FLAG_FIELDS)
            | {_PARAM_PREFIX + k for k in shapes.ShapeParams._fields})


# T_place_rel is stored next to the start and place poses it is computed from (float64).
_PLACE_REL_TOL = 1e-6


def _validate(demo: Demo, where: str) -> None:
    """The file-level rules (docs/DEMOS.md "Validation"): a known task with its category and
    fixture, a metric (N, 3) cloud, finite query points, rigid metric poses, and T_place_rel =
    T_world_obj_place @ inv(T_world_obj_start)."""
    def bad(msg):
        raise DemoFormatError(f"{where}: {msg}")

    if demo.task not in tasks.TASKS:
        bad(f"task {demo.task!r} is not one of {tasks.names()}")
    spec = tasks.get(demo.task)
    if (demo.category, demo.fixture) != (spec.category, spec.fixture.name):
        bad(f"category {demo.category!r} and fixture {demo.fixture!r} do not match task "
            f"{demo.task!r} ({spec.category!r}, {spec.fixture.name!r})")
    try:
        validate.point_cloud(demo.cloud_world, where="cloud_world")
        for k in ("query_pts_gripper_tcp", "query_pts_fixture"):
            validate.query_points(getattr(demo, k), where=k)
        for k in _POSE_FIELDS:
            validate.rigid_transform(getattr(demo, k), where=k,
                                     max_translation_m=validate.MAX_TRANSLATION_M)
    except ValueError as err:
        bad(f"{err} Re-record it with python -m experiments.collect_demos.")
    T_rel = np.asarray(demo.T_world_obj_place) @ np.linalg.inv(demo.T_world_obj_start)
    err = float(np.max(np.abs(T_rel - demo.T_place_rel)))
    if err > _PLACE_REL_TOL:
        bad(f"T_place_rel differs from T_world_obj_place @ inv(T_world_obj_start) by {err:.3g} "
            f"(> {_PLACE_REL_TOL}); the file is inconsistent, re-record it")


def load_demo(path: str | os.PathLike) -> Demo:
    """Read a demo written by `save_demo`.

    Raises:
      DemoFormatError: the file is missing or not a readable .npz, was written by another
        FORMAT_VERSION, lacks a field, or holds fields of the wrong shape.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise DemoFormatError(f"{path}: no such demo file")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, OSError, ValueError, EOFError, KeyError) as e:
        raise DemoFormatError(f"{path}: not a readable demo .npz (corrupt or truncated?): "
                              f"{e!r}; re-run experiments.collect_demos") from e
    if "format_version" not in arrays:
        raise DemoFormatError(f"{path}: no format_version field; not a demo file")
    version = int(arrays["format_version"])
    if version != FORMAT_VERSION:
        raise DemoFormatError(f"{path}: format version {version}, this code reads "
                              f"{FORMAT_VERSION}; re-run experiments.collect_demos")
    missing = sorted(_expected_keys() - set(arrays))
    if missing:
        raise DemoFormatError(f"{path}: missing fields {missing}")
    params = shapes.ShapeParams(**{k: arrays[_PARAM_PREFIX + k]
                                   for k in shapes.ShapeParams._fields})
    demo = Demo(
        format_version=version, task=str(arrays["task"]), category=str(arrays["category"]),
        fixture=str(arrays["fixture"]), seed=int(arrays["seed"]),
        cloud_world=arrays["cloud_world"],
        **{k: arrays[k] for k in _POSE_FIELDS},
        query_pts_gripper_tcp=arrays["query_pts_gripper_tcp"],
        query_pts_fixture=arrays["query_pts_fixture"], params=params,
        **{k: bool(arrays[k]) for k in _FLAG_FIELDS})
    _validate(demo, str(path))
    return demo


def load_demos(folder: str | os.PathLike, task: str | None = None,
               require_success: bool = True) -> list[Demo]:
    """All demo_*.npz files of a folder, sorted by name, as one task's demonstration set.

    Every file records its task: with `task`, each must be of it; without, they must all be of
    the same task (a bowl demo does not load into a mug set). With `require_success`, each must
    be a kept demonstration (grasp and physical place checks True): the policy learns only from
    successes.

    Raises:
      DemoFormatError: the folder holds no demo files, or one is unreadable, invalid, of another
        task or marked failed; the message names the files.
    """
    folder = pathlib.Path(folder)
    if task is not None and task not in tasks.TASKS:
        raise DemoFormatError(f"unknown task {task!r}; choose one of {tasks.names()}")
    files = sorted(folder.glob("demo_*.npz"))
    if not files:
        raise DemoFormatError(f"{folder}: no demo_*.npz files; run "
                              f"python -m experiments.collect_demos --task TASK --out {folder}")
    demos = [load_demo(f) for f in files]
    expected = task if task is not None else demos[0].task
    wrong = [f"{f.name} ({d.task})" for f, d in zip(files, demos, strict=True)
             if d.task != expected]
    if wrong:
        what = (f"are not {task!r} demos" if task is not None else
                f"are of another task than {files[0].name} ({expected!r}); one folder holds one "
                "task's demos")
        raise DemoFormatError(f"{folder}: files {wrong} {what}")
    if require_success:
        failed = [f.name for f, d in zip(files, demos, strict=True)
                  if not (d.grasp_success and d.place_success_physical)]
        if failed:
            raise DemoFormatError(f"{folder}: files {failed} are marked failed (grasp_success or "
                                  "place_success_physical False); the policy learns from "
                                  "successful demonstrations only: remove them")
    return demos
