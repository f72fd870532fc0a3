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

Demonstration file (`Demo`, `save_demo`, `load_demo`, `load_demos`: envs/demo_file.py,
re-exported here; docs/DEMOS.md documents every field).
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from envs import failures, pipeline, query_points, robot, tasks
from envs import render as render_lib
from envs import scene as scene_lib
from envs.demo_file import (  # noqa: F401  (re-exported: the file format, envs/demo_file.py)
    FORMAT_VERSION,
    Demo,
    DemoFormatError,
    load_demo,
    load_demos,
    save_demo,
)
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
from ndfjax import shapes

START_XY_HALF_RANGE_M = 0.05  # object start: uniform in a 10 x 10 cm square at the table centre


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
    ik = robot.IKSolver(scene.model, motion.ik)
    for T in (T_g, T_pre, T_lift, T_p, T_pp, T_ret):
        if not ik.solve(T, q0).success:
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
