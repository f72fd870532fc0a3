"""Evaluation harness: trials, three phases (observe | batched solve | execute), statistics.

Phases (so that 100 trials are cheap):
  1. Worker processes ("spawn") build each trial's scene and render its cloud (`observe_trial`).
  2. The main process runs the jitted batched solve for all trials at once
     (`ndfjax.policy.solve_trials`, vmapped over trials, in fixed-size chunks).
  3. Worker processes run selection, IK, execution and the checks (`execute_trial`).
Every random draw comes from the trial's own seeds (instance seed, pose rng, render rng, solve
key), so the records do not depend on the number of workers. Workers run no JAX computation;
they do import JAX as a side effect of `ndfjax.shapes` (imported by envs/tasks/), which
initialises no backend.

Randomisation (the reference's, in metric units):
  * Instances: the test split (`ndfjax.shapes.split_seeds("test", ...)`), disjoint from the
    training instances that demos and network training use. The reference scales normalised
    meshes isotropically (mug 0.175-0.35, bowl 0.15-0.325, bottle 0.2-0.35 of the mesh); our
    shape distributions are already metric (mug height 7-13 cm, bowl 10-20 cm across, bottle
    height 15-30 cm, see ndfjax/shapes.py), which is the role those scale ranges play. External
    meshes (`--mesh`) keep their native size when it lies in the category's range of the largest
    dimension (`ndfjax.mesh_io.SIZE_RANGES_M`), else are scaled uniformly into it (proportions
    kept).
  * Position: the object's origin uniform in a 0.2 x 0.2 m square around the table centre
    (x, y in [-0.1, 0.1] m), in front of the robot, between the rack (+y) and shelf (-y).
  * Upright: a random yaw in [-pi, pi), standing on the table.
  * Arbitrary: mug roll, pitch, yaw each U[-pi/3, pi/3] then a random yaw about world z; bowl and
    bottle roll and pitch U[-pi/3, pi/3] then a random yaw. The object is held in the air, its
    lowest point U[0.02, 0.06] m above the table (the reference also holds it until grasped).
  * Any (ours; neither the paper nor its code evaluates it): orientation uniform on SO(3), the
    lowest point ANY_DROP_M above the table, then the object is released and falls onto the
    table, where it comes to rest in a stable pose (on its side, upside down, upright):
    `envs.scene.settle_object`, at most ANY_SETTLE_MAX_S of physics. Only then is it observed
    and grasped. Demonstrations stay upright, as in the paper.

Statistics (`summarise`, Wilson intervals) are envs/eval_stats.py and the result files
(`write_results`, `read_results`, ...) envs/eval_results.py; both are re-exported here.

Seeds (docs/EVALUATION.md): seed 0 is the development seed (replays, tuning, ablations); test
seeds 1, 2 and 3 are for reporting only. Each (cell, seed) run writes its own JSON; the report
(`experiments.eval_report`) pools seeds.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
import pathlib
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from envs.eval_results import (  # noqa: F401  (re-exported: the result files)
    check_writable,
    config_of,
    gz_path,
    read_results,
    result_path,
    row_label,
    write_atomic,
    write_results,
)
from envs.eval_stats import (  # noqa: F401  (re-exported: the statistics)
    METRICS,
    object_key,
    summarise,
    wilson_interval,
)
from envs.policy_overrides import policy_overrides  # noqa: F401  (re-exported)
from envs.timing import StageTimer, Stopwatch
from ndfjax import se3

POSE_MODES = ("upright", "arbitrary", "any")
METHODS = ("ndf", "don")  # NDF, and the paper's Dense Object Nets baseline (envs/don_policy.py)
DEV_SEED = 0
TEST_SEEDS = (1, 2, 3)
TABLE_XY_HALF_M = 0.10
ARBITRARY_LIFT_M = (0.02, 0.06)
ANY_DROP_M = 0.02  # lowest point above the table when the object is let go ("any" poses)
ANY_SETTLE_MAX_S = 4.0  # at most this much physics for it to come to rest


# ----------------------------------------------------------------------------------------------
# Trials
# ----------------------------------------------------------------------------------------------


class TrialSpec(NamedTuple):
    """One trial, as plain data (picklable without JAX).

    Attributes:
      index: trial index (0..trials-1).
      task: a registered task name (envs.tasks.TASKS).
      pose_mode: one of POSE_MODES.
      seed: the evaluation seed.
      instance_seed: ndfjax.shapes seed of the instance (-1 for an external mesh).
      mesh_path: external mesh file, or "".
      up_axis: which axis of the mesh file points up.
    """

    index: int
    task: str
    pose_mode: str
    seed: int
    instance_seed: int
    mesh_path: str
    up_axis: str = "z"


def expand_meshes(paths: Sequence[str]) -> tuple[str, ...]:
    """Mesh files from files, folders (their mesh files, recursively) and glob patterns,
    sorted within each argument, duplicates removed.

    Raises:
      ValueError: an argument names nothing, or a folder/pattern holds no mesh file.
    """
    import glob

    from ndfjax.mesh_io import MESH_SUFFIXES

    out: list[str] = []
    for p in paths:
        if os.path.isfile(p):
            found = [p]
        elif os.path.isdir(p):
            found = sorted(str(f) for f in pathlib.Path(p).rglob("*")
                           if f.is_file() and f.suffix.lower() in MESH_SUFFIXES)
            if not found:
                raise ValueError(f"folder {p!r} holds no mesh file ({', '.join(MESH_SUFFIXES)})")
        elif any(c in p for c in "*?["):
            found = sorted(f for f in glob.glob(p, recursive=True)
                           if os.path.isfile(f) and pathlib.Path(f).suffix.lower()
                           in MESH_SUFFIXES)
            if not found:
                raise ValueError(f"pattern {p!r} matches no mesh file")
        else:
            raise ValueError(f"mesh {p!r} is neither a file, a folder nor a glob pattern")
        out.extend(f for f in found if f not in out)
    return tuple(out)


def make_trials(task: str, pose_mode: str, n: int, seed: int,
                meshes: Sequence[str] = (), up_axis: str = "z") -> list[TrialSpec]:
    """n trials: test-split instances (or the given mesh files, in turn).

    Seed s draws its own block of test instances (disjoint blocks for seeds 0-3 at n <= 10,000).
    """
    from envs import tasks

    tasks.get(task)  # ValueError naming the registered tasks
    if pose_mode not in POSE_MODES:
        raise ValueError(f"unknown pose {pose_mode!r}; choose one of {POSE_MODES}")
    if n < 1:
        raise ValueError(f"trials must be >= 1, got {n}")
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    for m in meshes:
        if not os.path.isfile(m):
            raise ValueError(f"mesh file {m!r} does not exist")
    if meshes:
        return [TrialSpec(i, task, pose_mode, seed, -1, str(meshes[i % len(meshes)]), up_axis)
                for i in range(n)]
    from ndfjax import shapes

    start = (seed * 10_007) % (shapes.TEST_SEED_RANGE[1] - shapes.TEST_SEED_RANGE[0] - n)
    seeds = shapes.split_seeds("test", n, start=start)
    return [TrialSpec(i, task, pose_mode, seed, s, "") for i, s in enumerate(seeds)]


def _task(spec: TrialSpec):
    """The envs.tasks.Task of a trial."""
    from envs import tasks

    return tasks.get(spec.task)


def _rng(spec: TrialSpec, stream: int) -> np.random.Generator:
    # Independent streams per (seed, trial, purpose): no dependence on order or workers.
    return np.random.default_rng([spec.seed, spec.index, stream])


def trial_asset(spec: TrialSpec):
    """(ObjectAsset, object name) of a trial."""
    from envs import scene as scene_lib

    if spec.mesh_path:
        from ndfjax import mesh_io

        # Proportions kept: native size when it lies in the category's range, else the
        # largest dimension drawn in the range (mesh_io.metric_scale).
        inst = mesh_io.load_mesh_instance(spec.mesh_path, _task(spec).category,
                                          up_axis=spec.up_axis,
                                          size_u=float(_rng(spec, 3).uniform()))
        asset = scene_lib.ObjectAsset(np.asarray(inst.mesh.vertices, np.float64),
                                      np.asarray(inst.mesh.faces, np.int32), tuple(inst.pieces),
                                      name=inst.name)
        largest = float(np.max(inst.mesh.extents))
        return asset, f"{inst.name}@{largest:.3f}m"
    from ndfjax import shapes

    params = shapes.sample_params(_task(spec).category, spec.instance_seed)
    return scene_lib.object_asset_from_shape(params), f"test-{spec.instance_seed}"


def uniform_rotation(rng: np.random.Generator) -> np.ndarray:
    """(3, 3) rotation uniform on SO(3) (a normalised 4-d Gaussian is a uniform unit
    quaternion; `ndfjax.se3.quat_to_mat`)."""
    return se3.quat_to_mat(rng.normal(size=4), xp=np)


def sample_start_pose(spec: TrialSpec, vertices_obj: np.ndarray) -> np.ndarray:
    """T_world_obj (4, 4) of a trial's start (see the module docstring); for "any" poses the
    pose the object is dropped from (`build_trial_scene` lets it come to rest)."""
    rng = _rng(spec, 0)
    xy = rng.uniform(-TABLE_XY_HALF_M, TABLE_XY_HALF_M, 2)
    T = np.eye(4)
    if spec.pose_mode == "upright":
        T[:3, :3] = se3.rot_z(rng.uniform(-np.pi, np.pi), xp=np)
        T[:2, 3] = xy
        return T
    if spec.pose_mode == "any":
        R = uniform_rotation(rng)
        T[:3, :3] = R
        T[:2, 3] = xy
        T[2, 3] = ANY_DROP_M - float(np.min(vertices_obj @ R[2]))
        return T
    lim = np.pi / 3
    roll, pitch = rng.uniform(-lim, lim, 2)
    yaw0 = rng.uniform(-lim, lim) if _task(spec).start_spin_in_arbitrary else 0.0
    R = (se3.rot_z(rng.uniform(-np.pi, np.pi), xp=np) @ se3.rot_z(yaw0, xp=np)
         @ se3.rot_y(pitch, xp=np) @ se3.rot_x(roll, xp=np))
    z_low = float(np.min(vertices_obj @ R[2]))
    T[:3, :3] = R
    T[:2, 3] = xy
    T[2, 3] = rng.uniform(*ARBITRARY_LIFT_M) - z_low
    return T


def build_trial_scene(spec: TrialSpec):
    """(scene, T_world_obj_start, object name): the scene reset with the object held at its
    start pose ("any": where it came to rest after the drop; deterministic on one machine)."""
    from envs import scene as scene_lib

    asset, name = trial_asset(spec)
    T = sample_start_pose(spec, asset.vertices)
    scene = scene_lib.build_scene(scene_lib.SceneConfig(task=spec.task), asset)
    scene_lib.reset_to_home(scene, T)
    if spec.pose_mode == "any":
        T = scene_lib.settle_object(scene, ANY_SETTLE_MAX_S)
        scene_lib.reset_to_home(scene, T)
    return scene, T, name


# ----------------------------------------------------------------------------------------------
# Phase 1 and phase 3 (workers)
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class WorkerConfig:
    """What workers need to know (plain data).

    Attributes:
      n_cloud_points: points of each rendered cloud.
      render_backend: "gl" or "raycast" (gl falls back to raycast when no GL context exists).
      render_downscale: image downscale factor (1 = 640x480).
      keep_images: return depth images (for MCAP logs).
      select: fields of envs.policy_env.SelectConfig.
      physical: run the full execution (False: teleport check only).
      mcap_dir: write one MCAP per trial there ("" = none).
      views_downscale: also render the cameras' colour, depth and mask images at this downscale
        (envs.don_data.render_views; for methods that solve from images); 0 = none.
      reobserve: re-observe the object in the hand after the lift and correct the place
        (envs/reobserve.py, default settings).
      sim_check: fields of envs.sim_check.SimCheckConfig; {} = the check off.
      place_retry: retry a blocked place line from the task's retry approaches
        (envs.policy_env.EpisodeConfig.place_retry).
    """

    n_cloud_points: int = 1500
    render_backend: str = "gl"
    render_downscale: int = 1
    keep_images: bool = False
    select: dict = dataclasses.field(default_factory=dict)
    physical: bool = True
    mcap_dir: str = ""
    views_downscale: int = 0
    reobserve: bool = False
    sim_check: dict = dataclasses.field(default_factory=dict)
    place_retry: bool = True


def _sim_check_fields(cfg) -> dict:
    """WorkerConfig.sim_check of an EvalConfig: {} (off), or the SimCheckConfig fields set."""
    if not cfg.sim_check:
        return {}
    return {"enabled": True, **({"approach_search": True} if cfg.approach_search else {})}


def _render_cfg(wcfg: WorkerConfig):
    from envs import render

    return render.RenderConfig(n_points=wcfg.n_cloud_points, backend=wcfg.render_backend,
                               downscale=wcfg.render_downscale)


def observe_trial(args) -> dict:
    """Phase 1: build the trial's scene and render its cloud.

    Returns:
      {"index", "T_world_obj_start", "object_name", "cloud" (N, 3) or None, "reason",
       "images" (list of (camera, depth)) or None, "render_s"}.
    """
    spec, wcfg = args
    from envs import policy_env

    watch = Stopwatch()
    try:
        scene, T, name = build_trial_scene(spec)
        obs, why = policy_env.observe(scene, _render_cfg(wcfg), _render_seed(spec))
    except Exception as err:  # one broken trial (e.g. an unloadable mesh) must not end the run
        return {"index": spec.index, "T_world_obj_start": np.full((4, 4), np.nan),
                "object_name": spec.mesh_path or f"test-{spec.instance_seed}", "cloud": None,
                "reason": f"error: {type(err).__name__}: {err}", "images": None,
                "render_s": watch.elapsed()}
    out = {"index": spec.index, "T_world_obj_start": T, "object_name": name,
           "cloud": None if obs is None else np.asarray(obs.points_world, np.float32),
           "reason": why, "images": None, "render_s": watch.elapsed()}
    if obs is not None and wcfg.keep_images:
        out["images"] = list(obs.images)
    if obs is not None and wcfg.views_downscale:
        from envs import don_data

        try:
            out["views"] = don_data.render_views(scene, wcfg.views_downscale)
        except Exception as err:  # e.g. no OpenGL context for colour: this trial is an error
            out["cloud"], out["reason"] = None, f"error: {type(err).__name__}: {err}"
    return out


def _render_seed(spec: TrialSpec) -> int:
    from envs import policy_env

    return policy_env.render_seed(spec.seed, spec.index)


def execute_trial(args) -> dict:
    """Phase 3: selection, execution and checks of one solved trial; returns the record dict."""
    spec, wcfg, obs, sol, targets = args
    from envs import policy_env

    rec = policy_env.EpisodeRecord(trial=spec.index, seed=spec.seed, task=spec.task,
                                   pose_mode=spec.pose_mode, object_name=obs["object_name"],
                                   instance_seed=spec.instance_seed, mesh_path=spec.mesh_path)
    rec.timings["render"] = float(obs["render_s"])
    if obs["reason"].startswith("error:"):
        rec.failure_stage, rec.detail = "error", obs["reason"]
        return rec.to_dict()
    try:
        return _execute(spec, wcfg, obs, sol, targets, rec)
    except Exception as err:  # recorded, so that one trial's crash does not end the run
        rec.failure_stage, rec.detail = "error", f"error: {type(err).__name__}: {err}"
        return rec.to_dict()


def _execute(spec: TrialSpec, wcfg: WorkerConfig, obs: dict, sol, targets, rec) -> dict:
    from envs import policy_env

    scene, T, name = build_trial_scene(spec)
    if obs["cloud"] is None:
        rec.failure_stage, rec.detail = "no_cloud", obs["reason"]
    from envs import reobserve

    ecfg = policy_env.EpisodeConfig(select=policy_env.SelectConfig(**wcfg.select),
                                    physical=wcfg.physical,
                                    reobserve=reobserve.ReobserveConfig() if wcfg.reobserve
                                    else None, place_retry=wcfg.place_retry)
    inputs = policy_env.EpisodeInputs(
        obs["cloud"], *(None if sol is None else (sol["T_world_tcp_grasp"], sol["grasp_energy"],
                                                  sol["T_rel"], sol["place_energy"])))
    if sol is not None:
        rec.timings["solve"] = float(sol["solve_s"])
    sim_summary = _sim_check(spec, wcfg, scene, sol, rec)
    approach = None
    if sim_summary is not None:
        inputs = inputs._replace(place_rank=sim_summary.pop("rank"))
        approach = sim_summary.pop("approach", None)
    if approach is not None:  # each place start with its chosen approach and release
        inputs = inputs._replace(T_rel=approach.T_rel,
                                 preplace_offsets_world=approach.preplace_offsets_world)
    writer = None
    if wcfg.mcap_dir:
        writer = policy_env.open_writer(
            pathlib.Path(wcfg.mcap_dir) / f"{spec.task}_{spec.pose_mode}_{spec.index:04d}.mcap",
            rec)
    try:
        if writer is not None:
            policy_env.log_observation(writer, scene, obs.get("images"), obs["cloud"])
            if sol is not None and targets is not None:
                policy_env.log_stages(writer, _Obj(targets), _Obj(sol))
        policy_env.run_host_episode(scene, spec.task, inputs, rec, ecfg, T, writer,
                                    _render_cfg(wcfg))
        if sim_summary is not None and rec.selection:
            rec.selection["sim_check"] = sim_summary
        if approach is not None and rec.selection:
            rec.selection["approach_variant"] = approach.name(rec.place_index)
        if writer is not None:
            writer.log_outcome(policy_env.outcome_dict(rec))
            writer.close()
    except BaseException as err:
        if writer is not None:
            writer.abort(err)
        raise
    return rec.to_dict()


def _sim_check(spec: TrialSpec, wcfg: WorkerConfig, scene, sol, rec) -> dict | None:
    """The simulated place check of a solved trial (envs/sim_check.py) when wcfg.sim_check is
    on and the solve phase reconstructed the object: its summary with the candidates' "rank"
    (and, with the approach search, envs/approach_search.py, its ApproachChoice "approach")."""
    if not wcfg.sim_check or sol is None or sol.get("sim_object") is None:
        return None
    from envs import approach_search, sim_check

    watch = Stopwatch()
    scfg = sim_check.SimCheckConfig(**wcfg.sim_check)
    args = (scene.cfg, spec.task, sol["sim_object"], np.asarray(sol["T_rel"]),
            np.asarray(sol["place_energy"]), scfg)
    extra = {}
    if scfg.approach_search:
        rank, summary, extra["approach"] = approach_search.check_candidates(*args)
    else:
        rank, summary = sim_check.check_candidates(*args)
    rec.timings["sim_check"] = watch.elapsed()
    rec.timings["sim_reconstruct"] = float(sol["sim_reconstruct_s"])
    return {**summary, "rank": rank, **extra}


def sim_objects_phase(observations: list[dict], sols: list[dict | None], params, net_cfg,
                      sim_cfg: dict) -> None:
    """Phase 2b of the simulated place check: each solved trial's object reconstructed from its
    observed cloud (`envs.sim_check.reconstruct_object`), added to its solution dict as
    "sim_object" (None when nothing reaches the occupancy level) with "sim_reconstruct_s"."""
    from envs import sim_check

    scfg = sim_check.SimCheckConfig(**sim_cfg)
    for o, sol in zip(observations, sols, strict=True):
        if sol is None or o["cloud"] is None:
            continue
        watch = Stopwatch()
        try:
            sol["sim_object"] = sim_check.reconstruct_object(params, net_cfg, o["cloud"], scfg)
        except ValueError:  # no occupancy at the level: the trial goes on unchecked
            sol["sim_object"] = None
        sol["sim_reconstruct_s"] = watch.elapsed()


class _Obj:
    """Attribute access to a dict (targets and solutions travel to workers as plain dicts)."""

    def __init__(self, d: dict):
        self.__dict__.update(d)


def worker_pool(workers: int):
    """A pool of `workers` spawned processes for phases 1 and 3 (None for workers <= 1).

    Pass it to `evaluate` to share the workers' start-up (imports) between several runs; close
    it with `pool.close(); pool.join()` or use it as a context manager.
    """
    if workers <= 1:
        return None
    return multiprocessing.get_context("spawn").Pool(workers)


def _map(fn, items: list, workers: int, desc: str, pool=None) -> list:
    """Ordered map over items with a progress bar: in `pool`, else in `workers` spawned
    processes (1: here)."""
    from tqdm import tqdm

    if pool is not None:
        return list(tqdm(pool.imap(fn, items), total=len(items), desc=desc))
    if workers <= 1:
        return [fn(x) for x in tqdm(items, desc=desc)]
    with worker_pool(min(workers, len(items))) as own:
        return list(tqdm(own.imap(fn, items), total=len(items), desc=desc))


# ----------------------------------------------------------------------------------------------
# The whole evaluation
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """An evaluation run.

    Attributes:
      task, pose: what to evaluate.
      trials: number of trials.
      seed: evaluation seed (instances, poses, renders, solves): DEV_SEED for development,
        TEST_SEEDS for reported numbers (docs/EVALUATION.md).
      workers: processes for phases 1 and 3.
      preset: ndfjax.policy preset (`policy.PRESETS`: "gpu", "cpu-bf16", "cpu", "cpu-fast",
        "reference").
      select: candidate selection on (False: lowest energy, the reference's rule).
      grasp_refine: the grasp post-process (None: the preset's default).
      physical: run the full execution (False: teleport place check only).
      meshes: external mesh files used as test objects of the task's category.
      demos: demo folder (default demos/<task>).
      weights: weights folder (default ndfjax/weights/occnet).
      log_mcap: folder for one MCAP per trial ("" = none).
      out_dir: results folder.
      tag: suffix of the result files and table row label (e.g. "noselect").
      render_backend, render_downscale: see WorkerConfig.
      solve_chunk: trials per jitted call (None: the preset's).
      max_ik_checks: IK feasibility checks allowed per episode in the selection (24, as the
        main job: with 16 surviving place starts, 12 were often used up by the first grasp).
      place_frame: PolicyConfig.place_frame override (None: the preset's).
      up_axis: which axis of the external mesh files points up ("z", "y", "-x", ...).
      method: who supplies the candidates, one of METHODS: "ndf" (the NDF solve) or "don" (the
        Dense Object Nets baseline, envs/don_policy.py; same trials, selection and checks).
      don_weights: the DON networks (a run of experiments.train_don, or a folder of one run
        per category), for method "don"; "" = the shipped ones (ndfjax/weights/don/).
      layers, query_scale, n_demos: PolicyConfig overrides of the paper's ablations (None: the
        preset's): descriptor layers ("all", "first", "last"), query-point box scale, number of
        demos used (the first n).
      random_weights: the network with freshly initialised weights (key 0) in place of the
        trained ones (the paper's "random weights" row).
      policy_set: further PolicyConfig overrides as "field=value" or "grasp_opt.field=value" /
        "place_opt.field=value" strings (`policy_overrides`), e.g. for tuning a preset's starts
        and iterations on the development seed.
      reobserve: after the lift, re-observe the object in the hand and correct the place for
        how it moved there (envs/reobserve.py; issue 16). Off by default, so that earlier
        result files stay comparable.
      energy: how the solve computes pose energies, a key of `ndfjax.fused_energy.VARIANTS`
        ("reference", "fused", "fused-bf16"; None: the preset's, the reference).
      sim_check: the simulated place check on the reconstructed shape (envs/sim_check.py,
        SimCheckConfig's defaults) orders the place starts in the selection (off: energy only).
      approach_search: with sim_check, every place start is also simulated with each of the
        task's approach variants and executed with the chosen one's pre-place offset and
        release (envs/approach_search.py); off by default (the nominal approach).
      place_retry: when the place line is blocked, back out and come in again from the task's
        retry approaches before releasing where it stopped (envs.motions.place; tasks without
        `place_retries` are unaffected). On by default since session 12 (chosen on the
        development seed, docs/POLICY.md); result files written before this option existed ran
        without it, and `config_of` reads them so.
      grasp_tilt: when no grasp start passes the selection as solved, try their copies tilted
        about the closing line (`envs.selection.GRASP_TILTS_DEG`); on by default since session
        13 (files that predate it ran without: `config_of`).
    """

    task: str = "mug"
    pose: str = "upright"
    trials: int = 100
    seed: int = 0
    workers: int = 1
    preset: str = "gpu"
    select: bool = True
    grasp_refine: bool | None = None
    physical: bool = True
    meshes: tuple[str, ...] = ()
    demos: str = ""
    weights: str = ""
    log_mcap: str = ""
    out_dir: str = "results"
    tag: str = ""
    render_backend: str = "gl"
    render_downscale: int = 1
    solve_chunk: int | None = None
    max_ik_checks: int = 24
    place_frame: str | None = None
    up_axis: str = "z"
    method: str = "ndf"
    don_weights: str = ""
    layers: str | None = None
    query_scale: float | None = None
    n_demos: int | None = None
    random_weights: bool = False
    policy_set: tuple[str, ...] = ()
    reobserve: bool = False
    energy: str | None = None
    sim_check: bool = False
    approach_search: bool = False
    place_retry: bool = True
    grasp_tilt: bool = True

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"EvalConfig.method={self.method!r}; choose one of {METHODS}")
        from ndfjax import fused_energy

        if self.energy is not None and self.energy not in fused_energy.VARIANTS:
            raise ValueError(f"EvalConfig.energy={self.energy!r}; choose one of "
                             f"{sorted(fused_energy.VARIANTS)}")
        object.__setattr__(self, "policy_set", tuple(self.policy_set))
        if self.sim_check and self.method != "ndf":
            raise ValueError("EvalConfig.sim_check reconstructs the object with the NDF "
                             f"network; method {self.method!r} has none (use method='ndf')")
        if self.approach_search and not self.sim_check:
            raise ValueError("EvalConfig.approach_search chooses among the candidates that the "
                             "simulated place check confirms: it needs sim_check=True "
                             "(experiments.evaluate --sim-check on)")


def solve_memory_hint(policy_cfg, error: str) -> str:
    """What to change when the batched solve runs out of memory (the error's first line kept)."""
    return (f"the batched solve ran out of memory ({error.splitlines()[0][:200]}) solving "
            f"{policy_cfg.solve_chunk} trials per call: pass a smaller --solve-chunk (e.g. "
            f"{max(1, policy_cfg.solve_chunk // 4)}), or on a CPU --preset auto (the default "
            "preset, gpu, is the tables' and is sized for a GPU's memory)")


def solve_phase(observations: list[dict], params, net_cfg, policy_cfg, targets, T_world_fixture,
                seed: int) -> list[dict | None]:
    """Phase 2: the batched jitted solve of every trial with a cloud (None for the others)."""
    from tqdm import tqdm

    from ndfjax import policy

    for o in observations:  # one bad cloud must not stop the batch: that trial is no_cloud
        if o["cloud"] is not None:
            try:
                policy.check_solve_inputs(net_cfg, o["cloud"], T_world_fixture,
                                          where=f"trial {o['index']}'s cloud")
            except ValueError as err:
                o["cloud"], o["reason"] = None, f"cloud rejected: {err}"
    have = [o for o in observations if o["cloud"] is not None]
    out: list[dict | None] = [None] * len(observations)
    if not have:
        return out
    clouds = np.stack([o["cloud"] for o in have])
    keys = policy.trial_keys(seed, [o["index"] for o in have])
    bar = tqdm(total=len(have), desc="solve")
    watch = Stopwatch()
    try:
        sol = policy.solve_trials(params, net_cfg, policy_cfg, targets, clouds, T_world_fixture,
                                  keys, progress=lambda n: bar.update(n - bar.n))
    except Exception as err:  # XLA's out-of-memory error names bytes, not what to change
        if "RESOURCE_EXHAUSTED" not in str(err):
            raise
        raise MemoryError(solve_memory_hint(policy_cfg, str(err))) from err
    finally:
        bar.close()
    per_trial = watch.elapsed() / len(have)
    pos = {o["index"]: j for j, o in enumerate(have)}
    for i, o in enumerate(observations):
        if o["index"] in pos:
            d = {k: (None if v is None else np.asarray(v)[pos[o["index"]]])
                 for k, v in sol._asdict().items()}
            d["solve_s"] = per_trial
            out[i] = d
    return out


def load_policy(cfg: EvalConfig):
    """(params, net_cfg, policy_cfg) of an evaluation (shipped weights, preset). For method
    "don" only the preset's PolicyConfig (the cloud size, the same for both methods) and no
    NDF network: the DON networks are per category (`method_targets`)."""
    from ndfjax import policy, pretrained

    if cfg.method == "don":
        return None, None, policy.PolicyConfig.preset(cfg.preset)
    net_cfg, params = pretrained.load_pretrained(cfg.weights or None)
    if cfg.random_weights:
        import jax

        from ndfjax import occnet

        params = occnet.init(jax.random.key(0), net_cfg)
    over = {k: getattr(cfg, k) for k in ("layers", "query_scale", "n_demos")
            if getattr(cfg, k) is not None}
    if cfg.grasp_refine is not None:
        over["grasp_refine"] = cfg.grasp_refine
    if cfg.solve_chunk is not None:
        over["solve_chunk"] = cfg.solve_chunk
    if cfg.place_frame is not None:
        over["place_frame"] = cfg.place_frame
    if cfg.energy is not None:
        from ndfjax import fused_energy

        over["energy"] = fused_energy.VARIANTS[cfg.energy]
    policy_cfg = policy_overrides(policy.PolicyConfig.preset(cfg.preset, **over), cfg.policy_set)
    # With MCAP logs, record the energy of every start at every iteration (for the plots).
    return params, net_cfg, policy_cfg.with_trajectory(bool(cfg.log_mcap))


def demos_folder(task: str, demos_dir: str = "") -> str:
    """The demo folder of a task: `demos_dir`, or the shipped demos/<task>/."""
    return demos_dir or str(pathlib.Path(__file__).resolve().parent.parent / "demos" / task)


def task_targets(task: str, demos_dir: str, params, net_cfg, policy_cfg):
    """(targets, T_world_fixture) from a demo folder, with an object-free scene of the task."""
    from envs import policy_env, tasks
    from envs import scene as scene_lib

    demos = policy_env.load_demo_set(demos_folder(task, demos_dir), task)
    scene = scene_lib.build_scene(scene_lib.SceneConfig(task=task))
    import mujoco

    mujoco.mj_forward(scene.model, scene.data)
    targets = policy_env.targets_from_demos(params, net_cfg, policy_cfg, demos, scene, task)
    return targets, tasks.T_world_fixture(scene, task)


def method_targets(cfg: EvalConfig, params, net_cfg, policy_cfg):
    """(targets, T_world_fixture) of cfg's method: `task_targets` for NDF,
    `envs.don_policy.task_targets` (demo keypoints and the category's network) for DON."""
    if cfg.method == "don":
        from envs import don_policy

        return don_policy.task_targets(cfg.task, cfg.demos, cfg.don_weights)
    return task_targets(cfg.task, cfg.demos, params, net_cfg, policy_cfg)


def worker_config(cfg: EvalConfig, policy_cfg, targets) -> WorkerConfig:
    """The workers' settings of a run (phases 1 and 3)."""
    from envs.selection import run_select_fields

    return WorkerConfig(
        n_cloud_points=policy_cfg.n_cloud_points, render_backend=cfg.render_backend,
        render_downscale=cfg.render_downscale, keep_images=bool(cfg.log_mcap),
        select=run_select_fields(cfg.select, cfg.max_ik_checks, cfg.grasp_tilt),
        physical=cfg.physical, mcap_dir=cfg.log_mcap,
        views_downscale=targets.downscale if cfg.method == "don" else 0,
        reobserve=cfg.reobserve, sim_check=_sim_check_fields(cfg), place_retry=cfg.place_retry)


def solve_cell(cfg: EvalConfig, wcfg: WorkerConfig, params, net_cfg, policy_cfg, targets,
               T_world_fixture, pool=None, timer=None) -> tuple[list[TrialSpec], list[dict], list]:
    """Phases 1 and 2 of a run with its `worker_config` (and the simulated check's
    reconstruction): (trials, observations, solutions), what `execute_cell` executes; `timer` a
    StageTimer or None."""
    timer = timer or StageTimer({})
    trials = make_trials(cfg.task, cfg.pose, cfg.trials, cfg.seed, cfg.meshes, cfg.up_axis)
    with timer("observe"):
        obs = _map(observe_trial, [(s, wcfg) for s in trials], cfg.workers, "observe", pool)
    with timer("solve"):
        if cfg.method == "don":
            from envs import don_policy

            sols = don_policy.solve_phase(obs, targets)
        else:
            sols = solve_phase(obs, params, net_cfg, policy_cfg, targets, T_world_fixture,
                               cfg.seed)
    if cfg.sim_check:
        with timer("sim_reconstruct"):
            sim_objects_phase(obs, sols, params, net_cfg, wcfg.sim_check)
    return trials, obs, sols


def execute_cell(cfg: EvalConfig, wcfg: WorkerConfig, trials, obs, sols, targets,
                 pool=None) -> list[dict]:
    """Phase 3 of a run: every trial's record (`solve_cell`'s outputs executed with `wcfg`)."""
    tgt = ({k: np.asarray(v) for k, v in targets._asdict().items()}
           if cfg.log_mcap and cfg.method == "ndf" else None)
    return _map(execute_trial, [(s, wcfg, o, p, tgt)
                                for s, o, p in zip(trials, obs, sols, strict=True)],
                cfg.workers, "execute", pool)


def evaluate(cfg: EvalConfig, params=None, net_cfg=None, policy_cfg=None, targets=None,
             T_world_fixture=None, pool=None) -> tuple[list[dict], dict, dict]:
    """Runs the three phases.

    Args:
      cfg: the run.
      params, net_cfg, policy_cfg: the network and policy (None: `load_policy(cfg)`).
      targets, T_world_fixture: (None: `method_targets` from cfg.demos).
      pool: a `worker_pool` to use instead of starting cfg.workers processes for each phase.

    Returns:
      (records, summary, phase wall times in seconds).
    """
    times = {}
    timer = StageTimer(times)
    with timer("setup"):
        if params is None:
            params, net_cfg, policy_cfg = load_policy(cfg)
        if targets is None:
            targets, T_world_fixture = method_targets(cfg, params, net_cfg, policy_cfg)
    wcfg = worker_config(cfg, policy_cfg, targets)
    trials, obs, sols = solve_cell(cfg, wcfg, params, net_cfg, policy_cfg, targets,
                                   T_world_fixture, pool, timer)
    with timer("execute"):
        records = execute_cell(cfg, wcfg, trials, obs, sols, targets, pool)
    return records, summarise(records), times
