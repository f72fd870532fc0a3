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

Seeds (docs/EVALUATION.md): seed 0 is the development seed (replays, tuning, ablations); test
seeds 1, 2 and 3 are for reporting only. Each (cell, seed) run writes its own JSON; the report
(`experiments.eval_report`) pools seeds.
"""

from __future__ import annotations

import dataclasses
import json
import math
import multiprocessing
import os
import pathlib
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np

from envs.timing import StageTimer, Stopwatch

POSE_MODES = ("upright", "arbitrary", "any")
METHODS = ("ndf", "don")  # NDF, and the paper's Dense Object Nets baseline (envs/don_policy.py)
METRICS = ("grasp", "place_teleport", "place_physical", "overall_teleport", "overall_physical",
           "place_teleport_lax", "overall_teleport_lax")
DEV_SEED = 0
TEST_SEEDS = (1, 2, 3)
TABLE_XY_HALF_M = 0.10
ARBITRARY_LIFT_M = (0.02, 0.06)
ANY_DROP_M = 0.02  # lowest point above the table when the object is let go ("any" poses)
ANY_SETTLE_MAX_S = 4.0  # at most this much physics for it to come to rest


# ----------------------------------------------------------------------------------------------
# Statistics
# ----------------------------------------------------------------------------------------------


def wilson_interval(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95% for the default z).

    Args:
      k: successes.
      n: trials (0 gives (0, 1)).
      z: standard normal quantile.

    Returns:
      (low, high) in [0, 1].
    """
    if n < 0 or k < 0 or k > n:
        raise ValueError(f"need 0 <= k <= n, got k={k}, n={n}")
    if n == 0:
        return 0.0, 1.0
    p = k / n
    den = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


_FLAG_OF_METRIC = {
    "grasp": "grasp_success", "place_teleport": "place_success_teleport",
    "place_physical": "place_success_physical", "overall_teleport": "success_teleport",
    "overall_physical": "success_physical", "place_teleport_lax": "place_success_teleport_lax",
    "overall_teleport_lax": "success_teleport_lax",
}


def _rates(records: Sequence[dict]) -> dict:
    n = len(records)
    out: dict[str, Any] = {"n": n}
    for m in METRICS:
        field = _FLAG_OF_METRIC[m]
        if records and not all(field in r for r in records):
            # Records written before this field existed: not measured (None), not a failure.
            out[m] = {"k": None, "rate": None, "ci95": [0.0, 1.0]}
            continue
        k = int(sum(bool(r[field]) for r in records))
        out[m] = {"k": k, "rate": (k / n) if n else None, "ci95": list(wilson_interval(k, n))}
    return out


def _count(values) -> dict[str, int]:
    out: dict[str, int] = {}
    for v in values:
        if v:
            out[v] = out.get(v, 0) + 1
    return dict(sorted(out.items()))


def object_key(record: dict) -> str:
    """The object a record is about: the mesh file, else `test-<procedural seed>`."""
    if record.get("mesh_path"):
        return str(record["mesh_path"])
    return str(record.get("object_name", "?")).split("@")[0]


def summarise(records: Sequence[dict]) -> dict:
    """Success rates with 95% Wilson intervals, failure counts and breakdowns of records.

    Every rate is over all trials (a stage not reached counts as a failure). Records of several
    seeds are pooled (the intervals count every trial); `per_seed` gives each seed's rates, so
    the spread between seeds shows.

    Returns:
      {"n": n, metric: {"k", "rate", "ci95"}, "failures": {stage: count},
       "teleport_failures": {reason: count}, "seeds": [...],
       "per_seed": {seed: {"n", metric: {...}}}, "per_object": {object: {"n", metric: {...},
       "failures": {...}}}, "errors": n, "first_error": str}.
    """
    out = _rates(records)
    out["failures"] = _count(r["failure_stage"] for r in records)
    out["teleport_failures"] = _count(r["teleport_reason"] for r in records
                                      if r["place_success_teleport"] is False)
    seeds = sorted({int(r["seed"]) for r in records})
    out["seeds"] = seeds
    out["per_seed"] = {str(sd): _rates([r for r in records if int(r["seed"]) == sd])
                       for sd in seeds}
    groups: dict[str, list] = {}
    for r in records:
        groups.setdefault(object_key(r), []).append(r)
    out["per_object"] = {k: {**_rates(v), "failures": _count(r["failure_stage"] for r in v)}
                         for k, v in sorted(groups.items())}
    errors = [r for r in records if r["failure_stage"] == "error"]
    out["errors"] = len(errors)
    out["first_error"] = errors[0]["detail"] if errors else ""
    return out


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


def _rot(axis: int, a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    i, j = [(1, 2), (0, 2), (0, 1)][axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    if axis == 1:
        R[0, 2], R[2, 0] = s, -s
    return R


def uniform_rotation(rng: np.random.Generator) -> np.ndarray:
    """(3, 3) rotation uniform on SO(3) (a normalised 4-d Gaussian is a uniform unit
    quaternion)."""
    w, x, y, z = (q := rng.normal(size=4)) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def sample_start_pose(spec: TrialSpec, vertices_obj: np.ndarray) -> np.ndarray:
    """T_world_obj (4, 4) of a trial's start (see the module docstring); for "any" poses the
    pose the object is dropped from (`build_trial_scene` lets it come to rest)."""
    rng = _rng(spec, 0)
    xy = rng.uniform(-TABLE_XY_HALF_M, TABLE_XY_HALF_M, 2)
    T = np.eye(4)
    if spec.pose_mode == "upright":
        T[:3, :3] = _rot(2, rng.uniform(-np.pi, np.pi))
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
    R = _rot(2, rng.uniform(-np.pi, np.pi)) @ _rot(2, yaw0) @ _rot(1, pitch) @ _rot(0, roll)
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
    """

    n_cloud_points: int = 1500
    render_backend: str = "gl"
    render_downscale: int = 1
    keep_images: bool = False
    select: dict = dataclasses.field(default_factory=dict)
    physical: bool = True
    mcap_dir: str = ""
    views_downscale: int = 0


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
    return int(np.random.SeedSequence([spec.seed, spec.index, 1]).generate_state(1)[0])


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
    ecfg = policy_env.EpisodeConfig(select=policy_env.SelectConfig(**wcfg.select),
                                    physical=wcfg.physical)
    inputs = policy_env.EpisodeInputs(
        obs["cloud"], *(None if sol is None else (sol["T_world_tcp_grasp"], sol["grasp_energy"],
                                                  sol["T_rel"], sol["place_energy"])))
    if sol is not None:
        rec.timings["solve"] = float(sol["solve_s"])
    writer = None
    if wcfg.mcap_dir:
        from envs import episode_log

        path = policy_env.ensure_parent(
            pathlib.Path(wcfg.mcap_dir) / f"{spec.task}_{spec.pose_mode}_{spec.index:04d}.mcap")
        meta = {"trial": spec.index, "object": name, "object_category": _task(spec).category,
                "pose_mode": spec.pose_mode}
        writer = episode_log.EpisodeWriter(path, task=spec.task, seed=spec.seed, metadata=meta)
    try:
        if writer is not None:
            policy_env.log_observation(writer, scene, obs.get("images"), obs["cloud"])
            if sol is not None and targets is not None:
                policy_env.log_stages(writer, _Obj(targets), _Obj(sol))
        policy_env.run_host_episode(scene, spec.task, inputs, rec, ecfg, T, writer)
        if writer is not None:
            writer.log_outcome(policy_env.outcome_dict(rec))
            writer.close()
    except BaseException as err:
        if writer is not None:
            writer.abort(err)
        raise
    return rec.to_dict()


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
      preset: ndfjax.policy preset, "gpu" or "cpu".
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
        per category), for method "don".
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

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"EvalConfig.method={self.method!r}; choose one of {METHODS}")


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
    sol = policy.solve_trials(params, net_cfg, policy_cfg, targets, clouds, T_world_fixture,
                              keys, progress=lambda n: bar.update(n - bar.n))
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
    over = {}
    if cfg.grasp_refine is not None:
        over["grasp_refine"] = cfg.grasp_refine
    if cfg.solve_chunk is not None:
        over["solve_chunk"] = cfg.solve_chunk
    if cfg.place_frame is not None:
        over["place_frame"] = cfg.place_frame
    policy_cfg = policy.PolicyConfig.preset(cfg.preset, **over)
    # With MCAP logs, record the energy of every start at every iteration (for the plots).
    return params, net_cfg, policy_cfg.with_trajectory(bool(cfg.log_mcap))


def task_targets(task: str, demos_dir: str, params, net_cfg, policy_cfg):
    """(targets, T_world_fixture) from a demo folder, with an object-free scene of the task."""
    from envs import policy_env, tasks
    from envs import scene as scene_lib

    folder = demos_dir or str(pathlib.Path(__file__).resolve().parent.parent / "demos" / task)
    demos = policy_env.load_demo_set(folder, task)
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
    trials = make_trials(cfg.task, cfg.pose, cfg.trials, cfg.seed, cfg.meshes, cfg.up_axis)
    wcfg = WorkerConfig(n_cloud_points=policy_cfg.n_cloud_points,
                        render_backend=cfg.render_backend,
                        render_downscale=cfg.render_downscale, keep_images=bool(cfg.log_mcap),
                        select={"enabled": cfg.select, "max_ik_checks": cfg.max_ik_checks},
                        physical=cfg.physical,
                        mcap_dir=cfg.log_mcap,
                        views_downscale=targets.downscale if cfg.method == "don" else 0)
    with timer("observe"):
        obs = _map(observe_trial, [(s, wcfg) for s in trials], cfg.workers, "observe", pool)
    with timer("solve"):
        if cfg.method == "don":
            from envs import don_policy

            sols = don_policy.solve_phase(obs, targets)
        else:
            sols = solve_phase(obs, params, net_cfg, policy_cfg, targets, T_world_fixture,
                               cfg.seed)
    tgt = ({k: np.asarray(v) for k, v in targets._asdict().items()}
           if cfg.log_mcap and cfg.method == "ndf" else None)
    with timer("execute"):
        records = _map(execute_trial, [(s, wcfg, o, p, tgt)
                                       for s, o, p in zip(trials, obs, sols, strict=True)],
                       cfg.workers, "execute", pool)
    return records, summarise(records), times


# ----------------------------------------------------------------------------------------------
# Writing
# ----------------------------------------------------------------------------------------------


def row_label(cfg: dict) -> str:
    """The table label of a run (its config as a dict): the method (when not NDF), task, pose,
    preset, selection, options and tag, without the seed (runs that differ only in their seed
    are pooled)."""
    method = cfg.get("method", "ndf")
    parts = ([] if method == "ndf" else [method]) + [
        cfg["task"], cfg["pose"], cfg["preset"], "select" if cfg["select"] else "noselect"]
    if cfg.get("grasp_refine"):
        parts.append("refine")
    if cfg.get("place_frame"):
        parts.append(f"{cfg['place_frame']}-frame")
    if cfg.get("meshes"):
        parts.append("meshes")
    tag = cfg.get("tag", "")
    if tag and tag not in parts and f"{tag}-frame" not in parts:
        parts.append(tag)
    return " ".join(parts)


def result_path(cfg: EvalConfig, out_dir: str | pathlib.Path | None = None) -> pathlib.Path:
    """results/eval_<task>_<pose>[_<method>][_<tag>]_s<seed>.json of a run (no method part for
    NDF)."""
    out = pathlib.Path(out_dir if out_dir is not None else cfg.out_dir)
    name = (f"eval_{cfg.task}_{cfg.pose}" + ("" if cfg.method == "ndf" else f"_{cfg.method}")
            + (f"_{cfg.tag}" if cfg.tag else "") + f"_s{cfg.seed}")
    return out / f"{name}.json"


def check_writable(cfg: EvalConfig, out_dir: str | pathlib.Path | None = None,
                   overwrite: bool = False) -> pathlib.Path:
    """The run's result path, after checking that writing it destroys nothing: an existing file
    of the same run is replaced only with `overwrite` (`--force`), one of another run never.
    Call it before the run, so that a refusal costs no computation.

    Raises:
      ValueError: the file exists (and overwrite is off) or holds another run.
    """
    js = result_path(cfg, out_dir)
    for f in (js, gz_path(js)):
        if not f.is_file():
            continue
        try:
            old = row_label(read_results(f)["config"])
        except (ValueError, KeyError, OSError):
            old = None
        if old is not None and old != row_label(dataclasses.asdict(cfg)):
            raise ValueError(f"{f} holds another run ({old}); give this one a --tag so that it "
                             "does not overwrite it")
        if f != js:  # a compressed copy would be pooled with the new file: never both
            raise ValueError(f"{f} exists (results of this run, seed {cfg.seed}, compressed); "
                             "move it away first, or --out-dir another folder")
        if not overwrite:
            raise ValueError(f"{js} exists (results of this run, seed {cfg.seed}); pass --force "
                             "to replace it, or --out-dir another folder")
    return js


def gz_path(js: str | pathlib.Path) -> pathlib.Path:
    """The gzip-compressed name of a results file (`x.json` -> `x.json.gz`): the committed
    results are kept compressed (`gzip results/eval_*.json`); every reader takes both."""
    return pathlib.Path(f"{js}.gz")


def read_results(path: str | pathlib.Path) -> dict:
    """One results file as written by `write_results`, plain (`.json`) or gzip-compressed
    (`.json.gz`).

    Raises:
      ValueError: the file is not valid JSON (or not valid gzip), naming it.
    """
    import gzip

    path = pathlib.Path(path)
    try:
        raw = gzip.decompress(path.read_bytes()) if path.suffix == ".gz" else path.read_bytes()
        return json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError, gzip.BadGzipFile, EOFError) as err:
        raise ValueError(f"{path} is not a valid results file ({err}); rerun that evaluation "
                         "or move the file away") from None


def write_results(cfg: EvalConfig, records: list[dict], summary: dict, times: dict,
                  out_dir: str | pathlib.Path | None = None,
                  overwrite: bool = True) -> pathlib.Path:
    """Writes one run's results/eval_<task>_<pose>[_<tag>]_s<seed>.json (config, summary, phase
    wall times, every record), atomically. `experiments.eval_report` pools runs into tables
    and figures. `overwrite=False` refuses to replace an existing file (`check_writable`).

    Returns:
      The JSON path.
    """
    js = check_writable(cfg, out_dir, overwrite)  # another run's file is never replaced
    js.parent.mkdir(parents=True, exist_ok=True)
    payload = {"config": dataclasses.asdict(cfg), "summary": summary, "phase_wall_s": times,
               "records": records}
    write_atomic(js, json.dumps(payload, indent=1, default=_json_default))
    return js


def write_atomic(path: pathlib.Path, text: str) -> None:
    """Writes a temporary file beside `path` and renames it (no half-written results)."""
    tmp = path.with_name(f".{path.name}.partial")
    tmp.write_text(text)
    os.replace(tmp, path)


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
