"""The demonstration file format: `Demo`, `save_demo`, `load_demo`, `load_demos` (docs/DEMOS.md
documents every field and the validation rules).

A demo is a compressed .npz with the object cloud the cameras saw at the start, the grasp and
place poses, the fixture pose, the gripper and fixture query points, the instance's ShapeParams,
seed, task, success flags and FORMAT_VERSION. Written by the scripted expert
(envs/demonstrator.py, `experiments.collect_demos`), read by the policy (envs/demo_set.py) and
the DON baseline (envs/don_policy.py). envs.demonstrator re-exports these names.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import tempfile
import zipfile

import numpy as np

from envs import tasks
from ndfjax import shapes, validate

FORMAT_VERSION = 1


class DemoFormatError(ValueError):
    """A demonstration file is missing, corrupt, of another version, or lacks a field."""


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
