"""One episode pipeline for the scripted expert and the NDF policy: observe -> propose -> select ->
execute -> check, each stage a function that returns a value.

    scene --observe--> cloud --propose--> candidates --select--> Choice
          --check_teleport--> PlaceCheck      (the predicted place pose, state restored)
          --execute--> Execution              (grasp, lift, grasp check, [re-observe], place,
                                               physical check)

* observe (`observe`): the fused object cloud of the four depth cameras (envs.render).
* propose: the caller's. The expert's candidates are its task's `expert_plans`
  (envs/demonstrator.py `candidate_plans`); the policy's are every start of the NDF solve
  (envs/policy_env.py, `ndfjax.policy.solve_trial`; or the DON baseline's registrations).
* select: the caller's. The expert takes the first plan whose key poses have IK solutions
  (`demonstrator.plan_is_feasible`); the policy's rule is envs/selection.py. Both end in a
  `Choice`: the grasp and place poses, the first closing stage and the pre-place approach.
* re-observe (optional, `execute`'s `reobserve`): after the lift, a stage may look at the held
  object again and return the Choice to place with (envs/reobserve.py: the policy's in-hand
  re-observation; off by default, and never used by the expert).
* execute and check (`check_teleport`, `execute`): shared. `execute` runs envs.robot's phases
  (grasp with a two-stage close, lift, place with release) and the task's checks
  (envs.tasks.check_grasp, check_place_physical) and returns what each produced; each caller
  names the outcome in its own vocabulary (envs/failures.py). The two callers differ in two
  rules, selected by `ExecutionRules` (EXPERT_RULES, POLICY_RULES) so that recorded demos and
  trials replay identically:
    - after a lift that dropped the object, the policy still runs the grasp check (its record
      then says grasp_slip with the check's flags); the expert stops at the motion's reason;
    - after a place whose retreat failed or that released where the line was blocked, the policy
      still runs the physical check (the object may hang anyway); the expert keeps only clean
      places.
  The motion settings differ too (`motion_config`, EXPERT_MOTION, POLICY_MOTION).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import mujoco
import numpy as np

from envs import robot, tasks
from envs import scene as scene_lib

# A finger opening above this after closing counts as something grasped: a mug or bowl rim is
# 3-6 mm thick, so each finger stops 1.5-3 mm from closed, below envs.robot's default 2 mm (with
# 2 mm every thin-rim bowl grasp read as empty). The expert and the policy use the same value.
EMPTY_CLOSE_M = 0.0005

# Free moves at 0.3 of the joint speed limits (envs.robot's default 0.6): replaying the 9 physical
# place misses of bottles (upright, second GPU evaluation) at 0.3, 4 succeeded (the bottle had
# turned or slipped in the hand during the fast transport); 16 of 16 successful bottle and 16 of
# 16 successful mug trials still succeeded. No gain on bowls (2 of 14 either way).
POLICY_SPEED_SCALE = 0.3

# The expert's motions: envs.robot's defaults (with the scene's collision IK and EMPTY_CLOSE_M).
EXPERT_MOTION: Mapping[str, Any] = {}
# The policy's: slower free moves, and release where the place line is blocked (a mug's handle
# meets the peg before the predicted pose; replaying the 20 upright-mug `place_blocked` trials
# of the second GPU evaluation, 5 then hung on the peg; the physical check decides).
POLICY_MOTION: Mapping[str, Any] = {"release_when_blocked": True,
                                    "speed_scale": POLICY_SPEED_SCALE}


def motion_config(scene: scene_lib.Scene, profile: Mapping[str, Any] = EXPERT_MOTION,
                  overrides: tuple[tuple[str, Any], ...] = ()) -> robot.MotionConfig:
    """The motion settings of an episode: envs.robot's defaults with the scene's
    hand-vs-environment collision IK and EMPTY_CLOSE_M, then `profile` (EXPERT_MOTION or
    POLICY_MOTION), then `overrides` ((field, value) pairs of robot.MotionConfig)."""
    kw = {"ik": robot.ik_config_for_scene(scene), "empty_close_m": EMPTY_CLOSE_M, **profile}
    kw.update(dict(overrides))
    return robot.MotionConfig(**kw)


# ----------------------------------------------------------------------------------------------
# observe


def observe(scene: scene_lib.Scene, render_cfg, rng: np.random.Generator):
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
            return render.object_cloud(cams, rng), ""
        except render.ObjectNotVisible as err:
            return None, str(err)


# ----------------------------------------------------------------------------------------------
# select's result, execute and check


class Choice(NamedTuple):
    """What the robot executes: the selected candidate.

    Attributes:
      T_world_tcp_grasp: (4, 4) gripper pose at the grasp.
      T_world_tcp_place: (4, 4) gripper pose at the place.
      T_world_obj_place: (4, 4) the object pose the place aims for (the teleport check's).
      preclose_m: each finger's opening of the first closing stage, metres.
      preplace_offset_world: (3,) pre-place offset from the place pose, world metres.
      place_retries: (name, (3,) pre-place offset) pairs to come in again from when the place
        line is blocked (envs.motions.place's `retries`; the task's `retry_approaches`); ()
        for none.
    """

    T_world_tcp_grasp: np.ndarray
    T_world_tcp_place: np.ndarray
    T_world_obj_place: np.ndarray
    preclose_m: float
    preplace_offset_world: np.ndarray
    place_retries: tuple[tuple[str, np.ndarray], ...] = ()


class ExecutionRules(NamedTuple):
    """Where the expert's and the policy's executions differ (module docstring).

    Attributes:
      grasp_check_after_drop: run the grasp check after a lift that dropped the object.
      place_check_after_unclean_place: run the physical check after a place whose retreat failed
        or that released where the line was blocked.
    """

    grasp_check_after_drop: bool
    place_check_after_unclean_place: bool


EXPERT_RULES = ExecutionRules(grasp_check_after_drop=False, place_check_after_unclean_place=False)
POLICY_RULES = ExecutionRules(grasp_check_after_drop=True, place_check_after_unclean_place=True)
_UNCLEAN_PLACE = ("ik_retreat", "retreat_blocked", "place_blocked_released")


class Execution(NamedTuple):
    """What `execute` produced (None: that step was not reached).

    Attributes:
      executor: the envs.robot Executor (its log holds the trajectory; ik_s, physics_s).
      grasp_motion: the grasp phase's result, or the lift's when the grasp succeeded.
      grasp_check: envs.tasks.GraspCheck after the lift.
      place_motion: the place phase's result (approach, place, release, retreat).
      place_check: envs.tasks.PlaceCheck of the physical check.
      reobservation: what the re-observe stage returned besides its Choice (None: not run).
    """

    executor: robot.Executor
    grasp_motion: robot.PhaseResult
    grasp_check: tasks.GraspCheck | None = None
    place_motion: robot.PhaseResult | None = None
    place_check: tasks.PlaceCheck | None = None
    reobservation: Any = None

    @property
    def released_where_blocked(self) -> bool:
        """The place line was blocked and the object was released there."""
        return self.place_motion is not None and \
            self.place_motion.reason == "place_blocked_released"


def check_teleport(scene: scene_lib.Scene, task: str | tasks.Task, T_world_obj_place: np.ndarray,
                   duration_s: float = tasks.TELEPORT_DURATION_S) -> tasks.PlaceCheck:
    """The teleport place check (the reference's) of the predicted object place pose, state
    restored afterwards: evaluated before the motion, whether or not the grasp works."""
    return tasks.check_place_teleport(scene, task, T_world_obj_place, duration_s)


def execute(scene: scene_lib.Scene, task: str | tasks.Task, choice: Choice,
            T_world_obj_start: np.ndarray, motion: robot.MotionConfig, rules: ExecutionRules,
            *, physical: bool = True, settle_s: float = tasks.PHYSICAL_SETTLE_S,
            log: robot.TrajectoryLog | None = None,
            on_phase: Callable[[str, scene_lib.Scene], None] | None = None,
            reobserve: Callable[[robot.Executor, Choice], tuple[Choice, Any]] | None = None,
            ) -> Execution:
    """Grasp (two-stage close), lift, grasp check; with `physical`, [re-observe,] place,
    release and the physical place check after `settle_s` of physics (logged like the motions;
    read-only).

    Args:
      scene: the scene, reset with the object held at T_world_obj_start.
      task: the task (its checks).
      choice: the selected candidate.
      T_world_obj_start: (4, 4) (the grasp check's reference).
      motion: motion settings (`motion_config`).
      rules: EXPERT_RULES or POLICY_RULES.
      physical: run the place and the physical check (False: stop after the grasp check).
      settle_s: physics before the physical place check, seconds.
      log: the Executor's trajectory log (None: a new envs.robot.TrajectoryLog).
      on_phase: called as on_phase(name, scene) after each phase that ran: "grasp", "lift",
        "reobserve", "place" (released, retreated), "settled" (after the physical check's
        physics).
      reobserve: the re-observe stage, (executor, choice) -> (the Choice to place with, what it
        saw), run after a successful grasp check when `physical` (None: skipped).

    Returns:
      Execution.
    """
    def phase_done(name):
        if on_phase is not None:
            on_phase(name, scene)

    ex = robot.Executor(scene, motion, log)
    ex.log.next_t = float(scene.data.time)
    r = robot.grasp(ex, choice.T_world_tcp_grasp, choice.preclose_m)  # two-stage: holds rims
    phase_done("grasp")
    if r.success:
        r = robot.lift(ex)
        phase_done("lift")
    dropped = rules.grasp_check_after_drop and r.reason == "lift_dropped"
    if not r.success and not dropped:
        return Execution(ex, r)
    grasp_chk = tasks.check_grasp(scene, T_world_obj_start)
    if not grasp_chk.success or not physical:
        return Execution(ex, r, grasp_chk)
    seen = None
    if reobserve is not None:
        choice, seen = reobserve(ex, choice)
        phase_done("reobserve")
    p = robot.place(ex, choice.T_world_tcp_place, choice.preplace_offset_world,
                    choice.place_retries)
    phase_done("place")
    unclean = rules.place_check_after_unclean_place and p.reason in _UNCLEAN_PLACE
    if not p.success and not unclean:
        return Execution(ex, r, grasp_chk, p, reobservation=seen)
    if scene_lib.is_held(scene):
        scene_lib.hold_object(scene, False)
    idx = robot.robot_index(scene.model)
    phys = tasks.check_place_physical(scene, task, settle_s,
                                      on_step=lambda sc: ex.log.maybe_record(sc, idx))
    phase_done("settled")
    return Execution(ex, r, grasp_chk, p, phys, seen)


def motion_timings(ex: robot.Executor, scene: scene_lib.Scene) -> dict:
    """The Executor's own timing: IK and physics wall seconds, simulated seconds, steps."""
    return {"ik_s": ex.ik_s, "physics_s": ex.physics_s, "sim_s": float(scene.data.time),
            "physics_steps": float(ex.physics_steps)}
