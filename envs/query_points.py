"""The query points of both NDF stages: one definition for the demonstrator and the policy.

NDF describes a pose by the descriptors of a fixed set of points rigidly attached to the frame
being posed (the gripper's TCP frame, the fixture's frame). As in the reference, 500 points are
drawn uniformly in a bounding box of the hand or the fixture:

* `gripper_query_points`: the open hand's bounding box (its collision geoms, TCP frame).
* `fixture_query_points`: one of two boxes around the fixture (the `box` argument):
  - FIXTURE_BOX_WHOLE ("whole", the demonstrator's): the bounding box of every collision geom of
    the fixture (the whole rack with its pole and base; the shelf plate and wall), drawn with
    `seed + 1`. Every recorded demo file stores these points (`Demo.query_pts_fixture`), and the
    policy uses the demos' points, so this is the box of the shipped demos and of every
    evaluation.
  - FIXTURE_BOX_FUNCTIONAL ("functional", the policy's fallback): the joint bounding box of the
    fixture's `query_geoms`, adjusted by its `query_box` (envs/tasks/fixtures.py): the rack's peg
    grown by 2 cm (the handle goes around it), the shelf's plate and wall from 2 cm below the
    plate top up to the wall top; drawn with `seed`. The policy uses it only for demo records
    without query points (in-memory records, e.g. in tests), and says so with a
    `FallbackQueryPointsWarning` (envs/demo_set.py).
  Both exist because changing either would change recorded results: the demos' points are in
  the shipped demo files, and the fallback's points are in earlier runs' targets.
"""

from __future__ import annotations

import mujoco
import numpy as np

from envs import hand_geometry, tasks
from envs import scene as scene_lib

N_QUERY_POINTS = 500  # query points per frame, as in the reference implementation
QUERY_SEED = 0  # one fixed set of query points shared by every demo (targets average over demos)
FIXTURE_BOX_WHOLE = "whole"
FIXTURE_BOX_FUNCTIONAL = "functional"
FIXTURE_BOXES = (FIXTURE_BOX_WHOLE, FIXTURE_BOX_FUNCTIONAL)


def _uniform_in_box(lo: np.ndarray, hi: np.ndarray, n: int, seed: int) -> np.ndarray:
    """(n, 3) float32 points uniform in [lo, hi] (drawn in float64)."""
    rng = np.random.default_rng(seed)
    return (lo + (hi - lo) * rng.uniform(size=(n, 3))).astype(np.float32)


def hand_bounding_box_tcp(model: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray]:
    """(lo (3,), hi (3,)) of the Panda hand with open fingers, TCP frame, metres: the bounding
    box of `hand_geometry.hand_boxes`."""
    c = np.concatenate([hand_geometry.box_corners_tcp(b) for b in hand_geometry.hand_boxes(model)])
    return c.min(0), c.max(0)


def gripper_query_points(model: mujoco.MjModel, n: int = N_QUERY_POINTS,
                         seed: int = QUERY_SEED) -> np.ndarray:
    """n points uniform in the open hand's bounding box, TCP frame.

    As in the reference (500 points in the hand mesh's bounding box), from our hand's geoms.

    Returns:
      (n, 3) float32 metres.
    """
    lo, hi = hand_bounding_box_tcp(model)
    return _uniform_in_box(lo, hi, n, seed)


def fixture_query_points(scene: scene_lib.Scene, task: str | tasks.Task,
                         n: int = N_QUERY_POINTS, seed: int = QUERY_SEED,
                         box: str = FIXTURE_BOX_WHOLE) -> np.ndarray:
    """n points uniform in a box around the task's fixture, fixture frame.

    Args:
      scene: a scene of the task (geom poses as in its data).
      task: the task (its fixture).
      n: number of points.
      seed: the draw (FIXTURE_BOX_WHOLE draws with seed + 1, see the module docstring).
      box: FIXTURE_BOX_WHOLE (the demonstrator's, in every demo file) or FIXTURE_BOX_FUNCTIONAL
        (the policy's fallback for demos without query points).

    Returns:
      (n, 3) float32 metres in the frame of tasks.T_world_fixture.
    """
    if box == FIXTURE_BOX_WHOLE:
        return _whole_fixture_points(scene, task, n, seed)
    if box == FIXTURE_BOX_FUNCTIONAL:
        return _functional_fixture_points(scene, task, n, seed)
    raise ValueError(f"fixture query box {box!r}; choose one of {FIXTURE_BOXES}")


def _whole_fixture_points(scene: scene_lib.Scene, task, n: int, seed: int) -> np.ndarray:
    T = tasks.T_world_fixture(scene, task)
    pts = np.concatenate([hand_geometry.geom_box_corners(scene.model, scene.data, g)
                          for g in sorted(tasks.fixture_geoms(scene, task))])
    pts_f = (pts - T[:3, 3]) @ T[:3, :3]
    return _uniform_in_box(pts_f.min(0), pts_f.max(0), n, seed + 1)


def _functional_fixture_points(scene: scene_lib.Scene, task, n: int, seed: int) -> np.ndarray:
    mujoco.mj_forward(scene.model, scene.data)
    T_fix = tasks.T_world_fixture(scene, task)
    fixture = tasks.get(task).fixture
    corners = []
    for name in fixture.query_geoms:
        g = mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_GEOM, name)
        if g < 0:
            raise ValueError(f"the scene has no geom {name!r} for task {tasks.get(task).name!r}")
        corners.append(hand_geometry.geom_box_corners(scene.model, scene.data, g))
    c = np.concatenate(corners)
    lo, hi = fixture.query_box(c.min(0), c.max(0), scene.cfg)
    pts_world = np.random.default_rng(seed).uniform(lo, hi, (n, 3))
    T_fix_world = np.linalg.inv(T_fix)
    return (pts_world @ T_fix_world[:3, :3].T + T_fix_world[:3, 3]).astype(np.float32)
