"""Demonstrations as the policy needs them: a DemoSet, read from demo files or records, and the
NDF targets built from it.

`load_demo_set(folder, task)` reads the demo files (envs/demo_file.py); `demo_set_from_records`
takes in-memory records (objects or dicts with the demo fields) and checks them (docs/DEMOS.md
"Validation"). `targets_from_demos` builds `ndfjax.policy.Targets` with the demos' own query
points; a demo set without them (in-memory records that lack the fields) gets the policy's
fallback points (`envs.query_points`: the hand box, and the fixture's FIXTURE_BOX_FUNCTIONAL,
which differs from the demo files' FIXTURE_BOX_WHOLE), and a `FallbackQueryPointsWarning` says
so, naming the source.
"""

from __future__ import annotations

import pathlib
import warnings
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np

from envs import demo_file, query_points, tasks
from envs import scene as scene_lib
from ndfjax import validate


class FallbackQueryPointsWarning(UserWarning):
    """A demo set has no query points of its own, so the policy's fallback points are used."""


class DemoSet(NamedTuple):
    """K demonstrations of one task, as the policy needs them.

    Attributes:
      clouds_world: K arrays (N_k, 3): the object cloud at its start pose.
      T_world_tcp_grasp: (K, 4, 4) demonstrated grasp poses.
      T_place_rel: (K, 4, 4) object motions start -> place.
      T_world_fixture: (K, 4, 4) fixture poses.
      query_pts_gripper: (Q, 3) TCP frame, or None (use `gripper_query_points`).
      query_pts_fixture: (Q, 3) fixture frame, or None (use `fixture_query_points`).
      task: the task the demos record, or None when the records do not say.
      source: where the demos came from (a folder), named in error messages; "" if in memory.
    """

    clouds_world: list
    T_world_tcp_grasp: np.ndarray
    T_place_rel: np.ndarray
    T_world_fixture: np.ndarray
    query_pts_gripper: np.ndarray | None = None
    query_pts_fixture: np.ndarray | None = None
    task: str | None = None
    source: str = ""


def _field(obj, names: Sequence[str], what: str, where: str, required: bool = True):
    for n in names:
        v = obj.get(n) if isinstance(obj, dict) else getattr(obj, n, None)
        if v is not None:
            return v
    if required:
        raise ValueError(f"{where} has no {what} (looked for {list(names)}); re-record it "
                         "with python -m experiments.collect_demos")
    return None


def _record_task(d, where: str, task: str | None) -> str | None:
    """The record's task (checked against `task` when both are known)."""
    rec_task = _field(d, ("task",), "task", where, required=False)
    if rec_task is not None:
        rec_task = str(rec_task)
        if rec_task not in tasks.TASKS:
            raise ValueError(f"{where}: task {rec_task!r} is not one of {tasks.names()}")
        if task is not None and rec_task != task:
            raise ValueError(f"{where} is a {rec_task!r} demonstration, not {task!r}; one demo "
                             "set holds one task's demonstrations")
    return rec_task


def demo_set_from_records(demos: Sequence[Any], task: str | None = None,
                          source: str = "") -> DemoSet:
    """A DemoSet from demonstration records (objects or dicts with the fields of
    envs.demonstrator's demos: the start cloud, T_world_tcp_grasp, T_world_obj_start,
    T_world_obj_place and T_world_fixture; optional query points, task and success flags).

    Checked (docs/DEMOS.md "Validation"): metric (N, 3) clouds, rigid metric transforms, success
    flags True where recorded, and one task for all records (`task`, else the first record's).

    Args:
      demos: the records.
      task: the task they must be of (None: whatever the records say, the same for all).
      source: named in error messages (e.g. the folder).

    Raises:
      ValueError: naming the record (and `source`) and what is wrong.
    """
    if len(demos) == 0:
        raise ValueError(f"no demonstrations given{' in ' + source if source else ''}; record "
                         "some with python -m experiments.collect_demos")
    if task is not None and task not in tasks.TASKS:
        raise ValueError(f"unknown task {task!r}; choose one of {tasks.names()}")
    clouds, Tg, Trel, Tf = [], [], [], []
    for i, d in enumerate(demos):
        where = f"{source + ': ' if source else ''}demonstration {i}"
        task = _record_task(d, where, task) or task
        for flag in ("grasp_success", "place_success_physical"):
            v = _field(d, (flag,), flag, where, required=False)
            if v is not None and not bool(v):
                raise ValueError(f"{where} is marked failed ({flag} False); the policy learns "
                                 "from successful demonstrations only")
        cloud = _field(d, ("cloud_world", "cloud", "points_world"), "start cloud", where)
        clouds.append(validate.point_cloud(cloud, where=f"{where} cloud"))
        Tg.append(_field(d, ("T_world_tcp_grasp", "T_world_grasp"), "grasp pose", where))
        T_rel = _field(d, ("T_place_rel",), "place motion", where, required=False)
        if T_rel is None:
            T0 = validate.rigid_transform(
                _field(d, ("T_world_obj_start", "T_world_obj"), "object start pose", where),
                where=f"{where} T_world_obj_start")
            T1 = validate.rigid_transform(
                _field(d, ("T_world_obj_place",), "object place pose", where),
                where=f"{where} T_world_obj_place")
            T_rel = T1 @ np.linalg.inv(T0)
        Trel.append(T_rel)
        Tf.append(_field(d, ("T_world_fixture",), "fixture pose", where))
        for name, stack in (("T_world_tcp_grasp", Tg), ("T_place_rel", Trel),
                            ("T_world_fixture", Tf)):
            stack[-1] = validate.rigid_transform(stack[-1], where=f"{where} {name}",
                                                 max_translation_m=validate.MAX_TRANSLATION_M)
    where0 = f"{source + ': ' if source else ''}demonstration 0"
    qg = _field(demos[0], ("query_pts_gripper_tcp", "query_pts_gripper"), "gripper query points",
                where0, required=False)
    qf = _field(demos[0], ("query_pts_fixture",), "fixture query points", where0, required=False)
    if qg is not None:
        qg = validate.query_points(qg, where=f"{where0} query_pts_gripper_tcp")
    if qf is not None:
        qf = validate.query_points(qf, where=f"{where0} query_pts_fixture")
    return DemoSet(clouds, np.stack(Tg), np.stack(Trel), np.stack(Tf), qg, qf, task, source)


def load_demo_set(folder: str | pathlib.Path, task: str | None = None) -> DemoSet:
    """The demonstrations in `folder` (envs.demo_file.load_demos) as a DemoSet.

    Every file records its task: with `task`, each must be of it; without, all must be of one
    task. Files marked failed are refused.
    """
    if task is not None and task not in tasks.TASKS:
        raise ValueError(f"unknown task {task!r}; choose one of {tasks.names()}")
    folder = pathlib.Path(folder)
    if not folder.is_dir():
        raise ValueError(f"demo folder {folder} does not exist; record demos with "
                         "python -m experiments.collect_demos (shipped ones live in "
                         "demos/<task>/)")
    return demo_set_from_records(demo_file.load_demos(folder, task), task, str(folder))


def targets_from_demos(params, net_cfg, policy_cfg, demos: DemoSet, scene: scene_lib.Scene,
                       task: str):
    """ndfjax.policy.Targets of a DemoSet: query points from the demos, else the fallback points
    (`query_points.gripper_query_points`; `query_points.fixture_query_points` with
    FIXTURE_BOX_FUNCTIONAL), announced by a FallbackQueryPointsWarning.

    Raises:
      ValueError: the demos are of another task than `task`, or `policy.build_targets` rejects
        them (the message names `demos.source`).
    """
    from ndfjax import policy  # JAX: imported here so that evaluation workers stay JAX-free

    where = demos.source or "the demonstrations"
    if demos.task is not None and demos.task != task:
        raise ValueError(f"{where} are {demos.task!r} demonstrations, not {task!r}")
    qg = demos.query_pts_gripper
    qf = demos.query_pts_fixture
    if qg is None:
        warnings.warn(f"{where} hold no gripper query points; using the policy's fallback "
                      "(query_points.gripper_query_points)", FallbackQueryPointsWarning,
                      stacklevel=2)
        qg = query_points.gripper_query_points(scene.model, policy_cfg.n_query_points)
    if qf is None:
        warnings.warn(f"{where} hold no fixture query points; using the policy's fallback box "
                      f"({query_points.FIXTURE_BOX_FUNCTIONAL!r}, not the demo files' "
                      f"{query_points.FIXTURE_BOX_WHOLE!r})", FallbackQueryPointsWarning,
                      stacklevel=2)
        qf = query_points.fixture_query_points(scene, task, policy_cfg.n_query_points,
                                               box=query_points.FIXTURE_BOX_FUNCTIONAL)
    try:
        return policy.build_targets(params, net_cfg, policy_cfg, demos.clouds_world,
                                    demos.T_world_tcp_grasp, qg, demos.T_place_rel,
                                    demos.T_world_fixture, qf)
    except ValueError as err:
        raise ValueError(f"{where}: {err}") from err
