"""The NDF policy's episode on the shared pipeline (envs/pipeline.py), and the policy's public API.

    observe (pipeline.observe) -> propose (ndfjax.policy.solve_trial: every start's grasp pose,
    fixture pose and energy) -> select (envs/selection.py) -> check_teleport, execute
    (pipeline.execute, POLICY_RULES) -> the record (envs/episode_record.py, failure names of
    envs/failures.py) and optionally an MCAP log (envs/policy_log.py).

The stages live in their own modules; this one composes them and re-exports the names callers
use (`policy_env.select_candidates`, `policy_env.load_demo_set`, ...):
  envs/hand_geometry.py  hand boxes, environment primitives, point tests, preclose_opening;
  envs/query_points.py   the gripper and fixture query points (shared with the demonstrator);
  envs/selection.py      SelectConfig, Selection, select_candidates;
  envs/demo_set.py       DemoSet, demo_set_from_records, load_demo_set, targets_from_demos;
  envs/episode_record.py EpisodeRecord, outcome_dict;
  envs/policy_log.py     log_observation, log_solution, log_stages, log_execution,
                         log_reobservation;
  envs/pipeline.py       observe, Choice, execute, motion settings (EMPTY_CLOSE_M, ...);
  envs/reobserve.py      the optional in-hand re-observation after the lift (EpisodeConfig).

Execution: grasp with a two-stage close (the first stage closes to the observed feature's width,
`preclose_opening`), lift (grasp check `envs.tasks.check_grasp`), place (mugs come in along the
peg) and release, then `envs.tasks.check_place_physical`. The teleport place check
(`envs.tasks.check_place_teleport`, the reference's) is run on the predicted object place pose
before execution, with the state restored afterwards, so it is evaluated whether or not the grasp
works. `run_episode` returns an `EpisodeRecord` (JSON-ready).
"""

from __future__ import annotations

import dataclasses
import pathlib
from typing import Any, NamedTuple

import numpy as np

from envs import failures, pipeline, query_points, reobserve, robot, tasks
from envs import scene as scene_lib
from envs.demo_set import (  # noqa: F401  (re-exported: the policy's public API)
    DemoSet,
    FallbackQueryPointsWarning,
    demo_set_from_records,
    load_demo_set,
    targets_from_demos,
)
from envs.episode_record import EpisodeRecord, array_digest, outcome_dict  # noqa: F401
from envs.failures import FAILURE_STAGES  # noqa: F401
from envs.hand_geometry import (  # noqa: F401
    HandBox,
    Primitive,
    cloud_points_between_pads,
    cloud_points_in_hand,
    env_primitives,
    hand_boxes,
    hand_hits_environment,
    points_in_primitive,
    preclose_opening,
)
from envs.pipeline import EMPTY_CLOSE_M, POLICY_SPEED_SCALE  # noqa: F401
from envs.policy_log import (  # noqa: F401
    ensure_parent,
    log_execution,
    log_observation,
    log_reobservation,
    log_solution,
    log_stages,
    open_writer,
)
from envs.query_points import gripper_query_points  # noqa: F401
from envs.selection import (  # noqa: F401
    GRASP_TILTS_DEG,
    SelectConfig,
    Selection,
    grasp_variants,
    pregrasp_pose,
    select_candidates,
)
from envs.timing import StageTimer


@dataclasses.dataclass(frozen=True)
class EpisodeConfig:
    """Settings of one episode's host side.

    Attributes:
      select: candidate selection.
      physical: run the place motion and the physical check; False stops after the grasp check
        (the reference's protocol: physical grasp, teleport place check), and failure_stage then
        describes the teleport pipeline.
      motion_overrides: fields of envs.robot.MotionConfig to override (the IK config always gets
        the scene's collision geoms).
      reobserve: the in-hand re-observation after the lift (envs/reobserve.py; physical
        episodes only); None: off, the place is executed as planned.
      place_retry: when the place line is blocked, back out and come in again from the task's
        retry approaches (`Task.retry_approaches`, envs.motions.place) before releasing where
        it stopped (the default; docs/POLICY.md); False: release where it stopped.
    """

    select: SelectConfig = dataclasses.field(default_factory=SelectConfig)
    physical: bool = True
    motion_overrides: tuple[tuple[str, Any], ...] = ()
    reobserve: reobserve.ReobserveConfig | None = None
    place_retry: bool = True

    def motion(self, scene: scene_lib.Scene) -> robot.MotionConfig:
        """The episode's motion settings: `pipeline.motion_config` with POLICY_MOTION, then
        motion_overrides."""
        return pipeline.motion_config(scene, pipeline.POLICY_MOTION, self.motion_overrides)


def preplace_offset(scene: scene_lib.Scene, task: str) -> np.ndarray:
    """(3,) pre-place offset from the place pose, world metres: the task's approach
    (Task.preplace_offset_world, as the demonstrator's; a mug comes in along the peg, threading
    the handle, others from above)."""
    return tasks.get(task).preplace_offset_world(scene.cfg)


class EpisodeInputs(NamedTuple):
    """What one episode's host side needs besides the scene: observe's and propose's values.

    Attributes:
      cloud_world: (N, 3) observed cloud, or None when there was none (no_cloud).
      T_world_tcp_grasp: (Mg, 4, 4) all grasp starts (from the solve).
      grasp_energy: (Mg,).
      T_rel: (Mp, 4, 4) all place starts' object motions.
      place_energy: (Mp,).
      place_rank: (Mp,) the simulated place check's ranks (envs/sim_check.py), or None.
      preplace_offsets_world: (Mp, 3) each place start's own pre-place offset (the approach
        search's, envs/approach_search.py), or None (the task's for all).
    """

    cloud_world: np.ndarray | None
    T_world_tcp_grasp: np.ndarray | None
    grasp_energy: np.ndarray | None
    T_rel: np.ndarray | None
    place_energy: np.ndarray | None
    place_rank: np.ndarray | None = None
    preplace_offsets_world: np.ndarray | None = None


def fixture_query_points(scene: scene_lib.Scene, task: str, n: int = query_points.N_QUERY_POINTS,
                         seed: int = query_points.QUERY_SEED) -> np.ndarray:
    """The policy's fallback fixture query points (for demos without their own):
    `query_points.fixture_query_points` with FIXTURE_BOX_FUNCTIONAL. (n, 3) float32, fixture
    frame."""
    return query_points.fixture_query_points(scene, task, n, seed,
                                             box=query_points.FIXTURE_BOX_FUNCTIONAL)


def render_seed(seed: int, trial: int) -> int:
    """The render draw's seed of trial `trial` of seed `seed`: one definition for the main job
    (`run_episode`) and the evaluation (`evaluation.observe_trial`), so that both sample the
    same cloud from the same scene (and, with the same key, solve the same poses)."""
    return int(np.random.SeedSequence([int(seed), int(trial), 1]).generate_state(1)[0])


def observe(scene: scene_lib.Scene, render_cfg, seed: int):
    """`pipeline.observe` with the render draw `np.random.default_rng(seed)`: (ObjectCloud, "")
    or (None, why)."""
    return pipeline.observe(scene, render_cfg, np.random.default_rng(seed))


def execute_and_check(scene: scene_lib.Scene, task: str, record: EpisodeRecord,
                      sel: Selection, cfg: EpisodeConfig, T_world_obj_start: np.ndarray,
                      cloud_world: np.ndarray, log: robot.TrajectoryLog | None = None,
                      on_phase=None, preclose_m: float | None = None,
                      render_cfg=None, place_alternatives: np.ndarray = ()
                      ) -> pipeline.Execution:
    """Teleport check, then grasp, lift (grasp check), [re-observe,] place, release and the
    physical check (the last three only with cfg.physical): `pipeline.check_teleport` and
    `pipeline.execute`.

    Fills `record` in place and returns the Execution (its executor's log holds the trajectory).
    `on_phase(name, scene)`, if given, is called after each phase that ran: "grasp", "lift",
    "reobserve", "place" (released, retreated) and "settled" (after the physical check's
    physics). `preclose_m` overrides the first closing stage's opening (default: from the
    cloud). `render_cfg` (envs.render.RenderConfig) renders the in-hand cloud when
    cfg.reobserve is on (default: the first cloud's size, GL falling back to ray casting);
    `place_alternatives` ((K, 4, 4) object motions) are the place starts it may fall back on.
    """
    timer = StageTimer(record.timings)
    with timer("teleport"):
        tele = pipeline.check_teleport(scene, task, sel.T_world_obj_place)
        record.place_success_teleport = bool(tele.success)
        record.place_success_teleport_lax = bool(tele.success_lax)
        record.teleport_reason = tele.reason
    with timer("execute"):
        motion = cfg.motion(scene)
        preclose = (preclose_opening(sel.T_world_tcp_grasp, cloud_world, hand_boxes(scene.model))
                    if preclose_m is None else float(preclose_m))
        record.selection["preclose_m"] = preclose
        retries = tasks.get(task).retry_approaches(scene.cfg) if cfg.place_retry else ()
        choice = pipeline.Choice(sel.T_world_tcp_grasp, sel.T_world_tcp_place,
                                 sel.T_world_obj_place, preclose, _preplace(scene, task, sel),
                                 retries)
        stage, truth = None, {}
        if cfg.reobserve is not None and cfg.physical:
            stage = reobserve.stage(cfg.reobserve, cloud_world,
                                    _in_hand_observer(record, cloud_world, render_cfg),
                                    place_alternatives)
            on_phase = _measuring(on_phase, truth)
        run = pipeline.execute(scene, task, choice, T_world_obj_start, motion,
                               pipeline.POLICY_RULES, physical=cfg.physical, log=log,
                               on_phase=on_phase, reobserve=stage)
        _record_outcome(record, run, tele.reason, cfg.physical)
    if run.reobservation is not None:
        _record_reobservation(record, run.reobservation, sel, T_world_obj_start, truth)
    record.poses["T_world_obj_final"] = scene_lib.get_object_pose(scene).tolist()
    record.timings["ik"] = run.executor.ik_s
    record.timings["physics"] = run.executor.physics_s
    record.timings["sim"] = float(scene.data.time)
    return run


def _preplace(scene: scene_lib.Scene, task: str, sel: Selection) -> np.ndarray:
    """The executed pre-place offset: the chosen start's own (approach search), else the
    task's."""
    if sel.preplace_offset_world is not None:
        return np.asarray(sel.preplace_offset_world, np.float64)
    return preplace_offset(scene, task)


def _in_hand_observer(record: EpisodeRecord, cloud_world: np.ndarray, render_cfg):
    """scene -> `pipeline.observe` of the held object, with the trial's own render draw
    (stream 4 of (seed, trial): independent of the first observation's)."""
    if render_cfg is None:
        from envs import render

        render_cfg = render.RenderConfig(n_points=len(cloud_world))
    rng = np.random.default_rng([int(record.seed), int(record.trial), 4])
    return lambda scene: pipeline.observe(scene, render_cfg, rng)


def _measuring(on_phase, truth: dict):
    """`on_phase` that also keeps the object's TRUE pose at the re-observation in `truth`
    (measurement for the record only; the stage never sees it)."""
    def phase(name, scene):
        if name == "reobserve":
            truth["T_world_obj"] = scene_lib.get_object_pose(scene)
        if on_phase is not None:
            on_phase(name, scene)
    return phase


def _record_reobservation(record: EpisodeRecord, seen: reobserve.Reobservation, sel: Selection,
                          T_world_obj_start: np.ndarray, truth: dict) -> None:
    """selection["reobserve"] (what the stage saw and decided, and the measured in-hand pose
    errors without and with it) and the re-observation's poses."""
    summary = seen.summary()
    if "T_world_obj" in truth:
        summary["measured"] = reobserve.place_errors(T_world_obj_start, sel.T_world_tcp_grasp,
                                                     seen, truth["T_world_obj"])
        record.poses["T_world_obj_reobserve_true"] = truth["T_world_obj"].tolist()
    record.selection["reobserve"] = summary
    record.timings["reobserve"] = float(seen.wall_s)
    record.poses["T_world_tcp_reobserve"] = seen.T_world_tcp.tolist()
    record.poses["T_world_tcp_place_reobserved"] = seen.T_world_tcp_place.tolist()
    if seen.T_motion_world is not None:
        record.poses["T_motion_reobserved"] = seen.T_motion_world.tolist()


def _record_outcome(record: EpisodeRecord, run: pipeline.Execution, teleport_reason: str,
                    physical: bool) -> None:
    """Names an execution's outcome in the policy's vocabulary (envs/failures.py)."""
    r, g = run.grasp_motion, run.grasp_check
    if g is None:
        record.failure_stage = failures.stage_of_motion(r.reason, failures.IK)
        record.detail = r.reason
    else:
        record.grasp_success = bool(g.success)
        if not g.success:
            record.failure_stage = (failures.GRASP_SLIP if r.reason == "lift_dropped"
                                    else failures.GRASP_MISS)
            record.detail = r.reason or g.reason
        elif not physical:
            if not record.place_success_teleport:
                record.failure_stage, record.detail = failures.PLACE_MISS, teleport_reason
        elif run.place_check is None:
            record.failure_stage = failures.stage_of_motion(run.place_motion.reason,
                                                            failures.IK_PLACE)
            record.detail = run.place_motion.reason
            record.place_success_physical = False
        else:
            phys, released = run.place_check, run.released_where_blocked
            record.place_success_physical = bool(phys.success)
            record.place_success_physical_lax = bool(phys.success_lax)
            record.physical_reason = phys.reason
            if released:
                record.detail = "place_blocked_released"
            if not phys.success:
                record.failure_stage = failures.PLACE_MISS
                record.detail = phys.reason + (" (place_blocked_released)" if released else "")
    if run.place_motion is not None and run.place_motion.attempts:  # the place's retries
        record.selection["place_attempts"] = [list(a) for a in run.place_motion.attempts]
    record.success_teleport = bool(record.grasp_success and record.place_success_teleport)
    record.success_teleport_lax = bool(record.grasp_success and
                                       record.place_success_teleport_lax)
    record.success_physical = bool(record.grasp_success and record.place_success_physical)


def run_host_episode(scene: scene_lib.Scene, task: str, inputs: EpisodeInputs,
                     record: EpisodeRecord, cfg: EpisodeConfig, T_world_obj_start: np.ndarray,
                     writer=None, render_cfg=None) -> EpisodeRecord:
    """Selection, execution and checks for a solved trial (the evaluation's phase 3).

    Args:
      scene: the trial's scene, reset with the object held at T_world_obj_start.
      task: a registered task name (tasks.TASKS).
      inputs: cloud and solve outputs (None fields: the earlier stage failed, recorded already).
      record: the record to fill (its failure_stage may already be set, e.g. "no_cloud").
      cfg: episode settings.
      T_world_obj_start: (4, 4).
      writer: optional EpisodeWriter (already opened); poses, trajectory and outcome are logged
        (and, with cfg.reobserve, the in-hand cloud and the corrected place).
      render_cfg: the in-hand re-observation's render settings (`execute_and_check`).

    Returns:
      The record.
    """
    if record.failure_stage:
        return record
    record.digests = {"cloud": array_digest(inputs.cloud_world),
                      "solve": array_digest(inputs.T_world_tcp_grasp, inputs.grasp_energy,
                                            inputs.T_rel, inputs.place_energy)}
    ge = np.asarray(inputs.grasp_energy, np.float64)
    pe = np.asarray(inputs.place_energy, np.float64)
    if not (np.any(np.isfinite(ge)) and np.any(np.isfinite(pe))):
        record.failure_stage = failures.OPTIMISATION
        record.detail = "every start's energy is NaN/inf"
        return record
    with StageTimer(record.timings)("select"):
        motion = cfg.motion(scene)
        sel = select_candidates(scene, task, np.asarray(inputs.T_world_tcp_grasp), ge,
                                np.asarray(inputs.T_rel), pe, np.asarray(inputs.cloud_world),
                                T_world_obj_start, cfg.select, motion.ik,
                                motion.pregrasp_offset_m, motion=motion,
                                preplace_offset_world=preplace_offset(scene, task),
                                place_rank=inputs.place_rank,
                                preplace_offsets_world=inputs.preplace_offsets_world)
    _record_selection(record, sel, ge, pe, cfg, T_world_obj_start)
    playback = None
    if writer is not None:
        from envs import episode_playback

        writer.log_pose("grasp", sel.T_world_tcp_grasp)
        writer.log_pose("place", sel.T_world_tcp_place)
        playback = episode_playback.PlaybackRecorder(scene.model, motion.log_hz)
    alternatives = ()
    if cfg.reobserve is not None:  # recorded, so that a replay falls back on the same starts
        alternatives = _place_alternatives(scene, task, inputs, sel, cfg, pe)
        record.poses["T_rel_place_alternatives"] = alternatives.tolist()
    run = execute_and_check(scene, task, record, sel, cfg, T_world_obj_start,
                            np.asarray(inputs.cloud_world), log=playback,
                            on_phase=None if playback is None else playback.on_phase,
                            render_cfg=render_cfg, place_alternatives=alternatives)
    if writer is not None:
        log_execution(writer, scene, record, playback)
        log_reobservation(writer, run.reobservation)
    return record


def _place_alternatives(scene: scene_lib.Scene, task: str, inputs: EpisodeInputs,
                        sel: Selection, cfg: EpisodeConfig, pe: np.ndarray) -> np.ndarray:
    """(K, 4, 4) the place starts other than the chosen one that pass the selection's geometric
    test (envs/selection.py `place_rejection`), in energy order, at most
    cfg.reobserve.max_alternatives: what the re-observation falls back on."""
    from envs import hand_geometry, selection

    fixture = hand_geometry.env_primitives(scene, tasks.fixture_geoms(scene, task))
    cloud = np.asarray(inputs.cloud_world)
    T_rel_all = np.asarray(inputs.T_rel)
    out = []
    for i in np.argsort(np.where(np.isfinite(pe), pe, np.inf), kind="stable"):
        if len(out) >= cfg.reobserve.max_alternatives:
            break
        if i != sel.place_index and not selection.place_rejection(T_rel_all[i], pe[i], cloud,
                                                                  fixture, cfg.select):
            out.append(np.asarray(T_rel_all[i], np.float64))
    return np.asarray(out, np.float64).reshape(-1, 4, 4)


def _record_selection(record: EpisodeRecord, sel: Selection, ge: np.ndarray, pe: np.ndarray,
                      cfg: EpisodeConfig, T_world_obj_start: np.ndarray) -> None:
    """The chosen starts, their energies, the selection's statistics and the chosen poses."""
    record.grasp_index, record.place_index = sel.grasp_index, sel.place_index
    record.grasp_energy = float(ge[sel.grasp_index])
    record.place_energy = float(pe[sel.place_index])
    record.selection = {"enabled": cfg.select.enabled, "fallback": sel.fallback,
                        "rejected": dict(sel.rejected), "ik_checks": sel.ik_checks}
    record.poses.update({"T_world_obj_start": np.asarray(T_world_obj_start).tolist(),
                         "T_world_tcp_grasp": sel.T_world_tcp_grasp.tolist(),
                         "T_world_tcp_place": sel.T_world_tcp_place.tolist(),
                         "T_world_obj_place": sel.T_world_obj_place.tolist()})
    if sel.preplace_offset_world is not None:
        record.selection["preplace_offset_world"] = np.asarray(sel.preplace_offset_world
                                                               ).tolist()
    if sel.grasp_variant:  # absent: the grasp start as solved
        record.selection["grasp_variant"] = sel.grasp_variant


def run_episode(scene: scene_lib.Scene, task: str, params, net_cfg, policy_cfg, targets,
                T_world_obj_start: np.ndarray, key, *, record: EpisodeRecord,
                episode_cfg: EpisodeConfig | None = None, render_cfg=None,
                mcap_path: str | pathlib.Path | None = None) -> EpisodeRecord:
    """One whole episode in-process: observe, solve, select, execute, check, log.

    The solve is `ndfjax.policy.solve_trial`, i.e. the evaluation's `solve_trials` with one
    trial: for the same cloud, key and policy config the poses equal the evaluation's. The
    cloud is sampled with `render_seed(record.seed, record.trial)`, the evaluation's draw, so an
    episode of the scene and key of an evaluation trial observes that trial's cloud.

    Args:
      scene: the scene, reset with the object held at T_world_obj_start.
      task: a registered task name (tasks.TASKS).
      params, net_cfg: the network.
      policy_cfg: ndfjax.policy.PolicyConfig.
      targets: ndfjax.policy.Targets.
      T_world_obj_start: (4, 4).
      key: the solve's PRNG key.
      record: a fresh EpisodeRecord (trial, seed, task, ...).
      episode_cfg: host-side settings (default EpisodeConfig()).
      render_cfg: envs.render.RenderConfig (default: n_points = policy_cfg.n_cloud_points).
      mcap_path: write the episode log there.

    Returns:
      The filled record.
    """
    from envs import render

    episode_cfg = EpisodeConfig() if episode_cfg is None else episode_cfg
    if render_cfg is None:
        render_cfg = render.RenderConfig(n_points=policy_cfg.n_cloud_points)
    writer = None if mcap_path is None else open_writer(mcap_path, record)
    try:
        _observe_solve_execute(scene, task, params, net_cfg, policy_cfg, targets,
                               T_world_obj_start, key, record, episode_cfg, render_cfg, writer)
        if writer is not None:
            writer.log_outcome(outcome_dict(record))
            writer.close()
    except BaseException as err:
        if writer is not None:
            writer.abort(err)
        raise
    return record


def _observe_solve_execute(scene, task, params, net_cfg, policy_cfg, targets, T_world_obj_start,
                           key, record: EpisodeRecord, episode_cfg: EpisodeConfig, render_cfg,
                           writer) -> None:
    """run_episode's stages: observe, propose (the NDF solve), then `run_host_episode`."""
    from ndfjax import policy

    timer = StageTimer(record.timings)
    with timer("render"):
        obs, why = observe(scene, render_cfg, render_seed(record.seed, record.trial))
    cloud = None if obs is None else obs.points_world
    if writer is not None:
        log_observation(writer, scene, None if obs is None else obs.images, cloud)
    if obs is None:
        record.failure_stage, record.detail = failures.NO_CLOUD, why
        return
    with timer("solve"):
        T_fix = tasks.T_world_fixture(scene, task)
        # The evaluation's function (policy.solve_trials), so both return the same poses.
        sol = policy.solve_trial(params, net_cfg, policy_cfg, targets, cloud, T_fix, key)
    if writer is not None:
        log_stages(writer, targets, sol)
    inputs = EpisodeInputs(cloud, sol.T_world_tcp_grasp, sol.grasp_energy, sol.T_rel,
                           sol.place_energy)
    run_host_episode(scene, task, inputs, record, episode_cfg, T_world_obj_start, writer,
                     render_cfg)
