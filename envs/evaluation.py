"""Evaluation harness: trials, three phases (observe | batched solve | execute), statistics.

Phases (so that 100 trials are cheap):
  1. Worker processes ("spawn") build each trial's scene and render its cloud (`observe_trial`).
  2. The main process runs the jitted batched solve for all trials at once
     (`ndfjax.policy.solve_trials`, vmapped over trials, in fixed-size chunks).
  3. Worker processes run selection, IK, execution and the checks (`execute_trial`).
Every random draw comes from the trial's own seeds (instance seed, pose rng, render rng, solve
key), so the records do not depend on the number of workers. Workers run no JAX computation;
they do import JAX as a side effect of `ndfjax.shapes` (imported by envs/tasks.py), which
initialises no backend.

Randomisation (the reference's, in metric units):
  * Instances: the test split (`ndfjax.shapes.split_seeds("test", ...)`), disjoint from the
    training instances that demos and network training use. The reference scales normalised
    meshes isotropically (mug 0.175-0.35, bowl 0.15-0.325, bottle 0.2-0.35 of the mesh); our
    shape distributions are already metric (mug height 7-13 cm, bowl 10-20 cm across, bottle
    height 15-30 cm, see ndfjax/shapes.py), which is the role those scale ranges play. External
    meshes (`--mesh`) are scaled to a size drawn from the same metric ranges (mug height, bowl
    diameter, bottle height).
  * Position: the object's origin uniform in a 0.2 x 0.2 m square around the table centre
    (x, y in [-0.1, 0.1] m), in front of the robot, between the rack (+y) and shelf (-y).
  * Upright: a random yaw in [-pi, pi), standing on the table.
  * Arbitrary: mug roll, pitch, yaw each U[-pi/3, pi/3] then a random yaw about world z; bowl and
    bottle roll and pitch U[-pi/3, pi/3] then a random yaw. The object is held in the air, its
    lowest point U[0.02, 0.06] m above the table (the reference also holds it until grasped).
"""

from __future__ import annotations

import dataclasses
import json
import math
import multiprocessing
import os
import pathlib
import time
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np

POSE_MODES = ("upright", "arbitrary")
METRICS = ("grasp", "place_teleport", "place_physical", "overall_teleport", "overall_physical")
TABLE_XY_HALF_M = 0.10
ARBITRARY_LIFT_M = (0.02, 0.06)
# Metric size ranges of external meshes per category: (size_axis, low, high) in metres.
MESH_SIZE_RANGES = {"mug": ("height", 0.07, 0.13), "bowl": ("diameter", 0.10, 0.20),
                    "bottle": ("height", 0.15, 0.30)}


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


def summarise(records: Sequence[dict]) -> dict:
    """Success rates with 95% Wilson intervals and failure counts of episode records.

    Every rate is over all trials (a stage not reached counts as a failure).

    Returns:
      {"n": n, metric: {"k", "rate", "ci95"}, "failures": {stage: count}}.
    """
    n = len(records)
    flags = {
        "grasp": [bool(r["grasp_success"]) for r in records],
        "place_teleport": [bool(r["place_success_teleport"]) for r in records],
        "place_physical": [bool(r["place_success_physical"]) for r in records],
        "overall_teleport": [bool(r["success_teleport"]) for r in records],
        "overall_physical": [bool(r["success_physical"]) for r in records],
    }
    out: dict[str, Any] = {"n": n}
    for m in METRICS:
        k = int(sum(flags[m]))
        out[m] = {"k": k, "rate": (k / n) if n else None, "ci95": list(wilson_interval(k, n))}
    failures: dict[str, int] = {}
    for r in records:
        if r["failure_stage"]:
            failures[r["failure_stage"]] = failures.get(r["failure_stage"], 0) + 1
    out["failures"] = dict(sorted(failures.items()))
    tele = {}
    for r in records:
        if r["place_success_teleport"] is False and r["teleport_reason"]:
            tele[r["teleport_reason"]] = tele.get(r["teleport_reason"], 0) + 1
    out["teleport_failures"] = dict(sorted(tele.items()))
    return out


# ----------------------------------------------------------------------------------------------
# Trials
# ----------------------------------------------------------------------------------------------


class TrialSpec(NamedTuple):
    """One trial, as plain data (picklable without JAX).

    Attributes:
      index: trial index (0..trials-1).
      task: "mug", "bowl" or "bottle".
      pose_mode: "upright" or "arbitrary".
      seed: the evaluation seed.
      instance_seed: ndfjax.shapes seed of the instance (-1 for an external mesh).
      mesh_path: external mesh file, or "".
    """

    index: int
    task: str
    pose_mode: str
    seed: int
    instance_seed: int
    mesh_path: str


def make_trials(task: str, pose_mode: str, n: int, seed: int,
                meshes: Sequence[str] = ()) -> list[TrialSpec]:
    """n trials: test-split instances (or the given mesh files, in turn)."""
    from envs.scene import TASKS

    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; choose one of {TASKS}")
    if pose_mode not in POSE_MODES:
        raise ValueError(f"unknown pose {pose_mode!r}; choose one of {POSE_MODES}")
    if n < 1:
        raise ValueError(f"trials must be >= 1, got {n}")
    for m in meshes:
        if not os.path.isfile(m):
            raise ValueError(f"mesh file {m!r} does not exist")
    if meshes:
        return [TrialSpec(i, task, pose_mode, seed, -1, str(meshes[i % len(meshes)]))
                for i in range(n)]
    from ndfjax import shapes

    start = (seed * 10_007) % (shapes.TEST_SEED_RANGE[1] - shapes.TEST_SEED_RANGE[0] - n)
    seeds = shapes.split_seeds("test", n, start=start)
    return [TrialSpec(i, task, pose_mode, seed, s, "") for i, s in enumerate(seeds)]


def _rng(spec: TrialSpec, stream: int) -> np.random.Generator:
    # Independent streams per (seed, trial, purpose): no dependence on order or workers.
    return np.random.default_rng([spec.seed, spec.index, stream])


def trial_asset(spec: TrialSpec):
    """(ObjectAsset, object name) of a trial."""
    from envs import scene as scene_lib

    if spec.mesh_path:
        from ndfjax import mesh_io

        axis, lo, hi = MESH_SIZE_RANGES[spec.task]
        size = float(_rng(spec, 3).uniform(lo, hi))
        inst = mesh_io.load_mesh_instance(spec.mesh_path, spec.task, size, size_axis=axis)
        asset = scene_lib.ObjectAsset(np.asarray(inst.mesh.vertices, np.float64),
                                      np.asarray(inst.mesh.faces, np.int32), tuple(inst.pieces),
                                      name=inst.name)
        return asset, f"{inst.name}@{size:.3f}m"
    from ndfjax import shapes

    params = shapes.sample_params(spec.task, spec.instance_seed)
    return scene_lib.object_asset_from_shape(params), f"test-{spec.instance_seed}"


def _rot(axis: int, a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    i, j = [(1, 2), (0, 2), (0, 1)][axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    if axis == 1:
        R[0, 2], R[2, 0] = s, -s
    return R


def sample_start_pose(spec: TrialSpec, vertices_obj: np.ndarray) -> np.ndarray:
    """T_world_obj (4, 4) of a trial's start (see the module docstring)."""
    rng = _rng(spec, 0)
    xy = rng.uniform(-TABLE_XY_HALF_M, TABLE_XY_HALF_M, 2)
    T = np.eye(4)
    if spec.pose_mode == "upright":
        T[:3, :3] = _rot(2, rng.uniform(-np.pi, np.pi))
        T[:2, 3] = xy
        return T
    lim = np.pi / 3
    roll, pitch = rng.uniform(-lim, lim, 2)
    yaw0 = rng.uniform(-lim, lim) if spec.task == "mug" else 0.0
    R = _rot(2, rng.uniform(-np.pi, np.pi)) @ _rot(2, yaw0) @ _rot(1, pitch) @ _rot(0, roll)
    z_low = float(np.min(vertices_obj @ R[2]))
    T[:3, :3] = R
    T[:2, 3] = xy
    T[2, 3] = rng.uniform(*ARBITRARY_LIFT_M) - z_low
    return T


def build_trial_scene(spec: TrialSpec):
    """(scene, T_world_obj_start, object name): the scene reset with the object held."""
    from envs import scene as scene_lib

    asset, name = trial_asset(spec)
    T = sample_start_pose(spec, asset.vertices)
    scene = scene_lib.build_scene(scene_lib.SceneConfig(task=spec.task), asset)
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
    """

    n_cloud_points: int = 1500
    render_backend: str = "gl"
    render_downscale: int = 1
    keep_images: bool = False
    select: dict = dataclasses.field(default_factory=dict)
    physical: bool = True
    mcap_dir: str = ""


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

    t0 = time.perf_counter()
    try:
        scene, T, name = build_trial_scene(spec)
        obs, why = policy_env.observe(scene, _render_cfg(wcfg), _render_seed(spec))
    except Exception as err:  # one broken trial (e.g. an unloadable mesh) must not end the run
        return {"index": spec.index, "T_world_obj_start": np.full((4, 4), np.nan),
                "object_name": spec.mesh_path or f"test-{spec.instance_seed}", "cloud": None,
                "reason": f"error: {type(err).__name__}: {err}", "images": None,
                "render_s": time.perf_counter() - t0}
    out = {"index": spec.index, "T_world_obj_start": T, "object_name": name,
           "cloud": None if obs is None else np.asarray(obs.points_world, np.float32),
           "reason": why, "images": None, "render_s": time.perf_counter() - t0}
    if obs is not None and wcfg.keep_images:
        out["images"] = list(obs.images)
    return out


def _render_seed(spec: TrialSpec) -> int:
    return int(np.random.SeedSequence([spec.seed, spec.index, 1]).generate_state(1)[0])


def execute_trial(args) -> dict:
    """Phase 3: selection, execution and checks of one solved trial; returns the record dict."""
    spec, wcfg, obs, sol, targets = args
    from envs import policy_env

    rec = policy_env.EpisodeRecord(trial=spec.index, seed=spec.seed, task=spec.task,
                                   pose_mode=spec.pose_mode, object_name=obs["object_name"])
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
        writer = episode_log.EpisodeWriter(path, task=spec.task, seed=spec.seed,
                                           metadata={"trial": spec.index, "object": name,
                                                     "object_category": spec.task,
                                                     "pose_mode": spec.pose_mode})
    try:
        if writer is not None:
            policy_env.log_observation(writer, scene, obs.get("images"), obs["cloud"])
            if sol is not None:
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
      seed: evaluation seed (instances, poses, renders, solves).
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


def solve_phase(observations: list[dict], params, net_cfg, policy_cfg, targets, T_world_fixture,
                seed: int) -> list[dict | None]:
    """Phase 2: the batched jitted solve of every trial with a cloud (None for the others)."""
    from tqdm import tqdm

    from ndfjax import policy

    have = [o for o in observations if o["cloud"] is not None]
    out: list[dict | None] = [None] * len(observations)
    if not have:
        return out
    clouds = np.stack([o["cloud"] for o in have])
    keys = policy.trial_keys(seed, [o["index"] for o in have])
    bar = tqdm(total=len(have), desc="solve")
    t0 = time.perf_counter()
    sol = policy.solve_trials(params, net_cfg, policy_cfg, targets, clouds, T_world_fixture,
                              keys, progress=lambda n: bar.update(n - bar.n))
    bar.close()
    per_trial = (time.perf_counter() - t0) / len(have)
    pos = {o["index"]: j for j, o in enumerate(have)}
    for i, o in enumerate(observations):
        if o["index"] in pos:
            d = {k: (None if v is None else np.asarray(v)[pos[o["index"]]])
                 for k, v in sol._asdict().items()}
            d["solve_s"] = per_trial
            out[i] = d
    return out


def load_policy(cfg: EvalConfig):
    """(params, net_cfg, policy_cfg) of an evaluation (shipped weights, preset)."""
    from ndfjax import policy, pretrained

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


def evaluate(cfg: EvalConfig, params=None, net_cfg=None, policy_cfg=None, targets=None,
             T_world_fixture=None, pool=None) -> tuple[list[dict], dict, dict]:
    """Runs the three phases.

    Args:
      cfg: the run.
      params, net_cfg, policy_cfg: the network and policy (None: `load_policy(cfg)`).
      targets, T_world_fixture: (None: `task_targets` from cfg.demos).
      pool: a `worker_pool` to use instead of starting cfg.workers processes for each phase.

    Returns:
      (records, summary, phase wall times in seconds).
    """
    times = {}
    t0 = time.perf_counter()
    if params is None:
        params, net_cfg, policy_cfg = load_policy(cfg)
    if targets is None:
        targets, T_world_fixture = task_targets(cfg.task, cfg.demos, params, net_cfg, policy_cfg)
    times["setup"] = time.perf_counter() - t0
    trials = make_trials(cfg.task, cfg.pose, cfg.trials, cfg.seed, cfg.meshes)
    wcfg = WorkerConfig(n_cloud_points=policy_cfg.n_cloud_points,
                        render_backend=cfg.render_backend,
                        render_downscale=cfg.render_downscale, keep_images=bool(cfg.log_mcap),
                        select={"enabled": cfg.select, "max_ik_checks": cfg.max_ik_checks},
                        physical=cfg.physical,
                        mcap_dir=cfg.log_mcap)

    t0 = time.perf_counter()
    obs = _map(observe_trial, [(s, wcfg) for s in trials], cfg.workers, "observe", pool)
    times["observe"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    sols = solve_phase(obs, params, net_cfg, policy_cfg, targets, T_world_fixture, cfg.seed)
    times["solve"] = time.perf_counter() - t0

    tgt = ({k: np.asarray(v) for k, v in targets._asdict().items()} if cfg.log_mcap else None)
    t0 = time.perf_counter()
    records = _map(execute_trial, [(s, wcfg, o, p, tgt) for s, o, p in zip(trials, obs, sols,
                                                                           strict=True)],
                   cfg.workers, "execute", pool)
    times["execute"] = time.perf_counter() - t0
    return records, summarise(records), times


# ----------------------------------------------------------------------------------------------
# Writing
# ----------------------------------------------------------------------------------------------


def _row_label(cfg: EvalConfig) -> str:
    parts = [cfg.task, cfg.pose, cfg.preset, "select" if cfg.select else "noselect"]
    if cfg.grasp_refine:
        parts.append("refine")
    if cfg.place_frame:
        parts.append(f"{cfg.place_frame}-frame")
    if cfg.meshes:
        parts.append("meshes")
    if cfg.tag and cfg.tag not in parts and f"{cfg.tag}-frame" not in parts:
        parts.append(cfg.tag)
    return " ".join(parts)


def _fmt(m: dict) -> str:
    lo, hi = m["ci95"]
    return f"{m['rate']:.2f} [{lo:.2f}, {hi:.2f}]" if m["rate"] is not None else "-"


TABLE_HEADER = ("| run | n | grasp | place (teleport) | overall (teleport) | place (physical) | "
                "overall (physical) | failures |\n|---|---|---|---|---|---|---|---|\n")


def write_results(cfg: EvalConfig, records: list[dict], summary: dict, times: dict,
                  out_dir: str | pathlib.Path | None = None) -> tuple[pathlib.Path, pathlib.Path]:
    """Writes results/eval_<task>_<pose>[_<tag>].json and updates results/RESULTS_TABLE.md.

    The Markdown table has one row per run label (task, pose, preset, selection, tag); a rerun
    replaces its row.

    Returns:
      (json path, table path).
    """
    out = pathlib.Path(out_dir if out_dir is not None else cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    name = f"eval_{cfg.task}_{cfg.pose}" + (f"_{cfg.tag}" if cfg.tag else "")
    js = out / f"{name}.json"
    payload = {"config": dataclasses.asdict(cfg), "summary": summary, "phase_wall_s": times,
               "records": records}
    _write_atomic(js, json.dumps(payload, indent=1, default=_json_default))
    label = _row_label(cfg)
    fails = ", ".join(f"{k} {v}" for k, v in summary["failures"].items()) or "-"
    row = (f"| {label} | {summary['n']} | {_fmt(summary['grasp'])} | "
           f"{_fmt(summary['place_teleport'])} | {_fmt(summary['overall_teleport'])} | "
           f"{_fmt(summary['place_physical'])} | {_fmt(summary['overall_physical'])} | "
           f"{fails} |\n")
    table = out / "RESULTS_TABLE.md"
    rows = []
    if table.is_file():
        for line in table.read_text().splitlines(keepends=True):
            if line.startswith("| ") and not line.startswith("| run ") and \
                    line.split("|")[1].strip() != label:
                rows.append(line)
    rows.append(row)
    _write_atomic(table, "# Evaluation results\n\nRates with 95% Wilson intervals; "
                  "see docs/POLICY.md.\n\n" + TABLE_HEADER + "".join(sorted(rows)))
    return js, table


def _write_atomic(path: pathlib.Path, text: str) -> None:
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
