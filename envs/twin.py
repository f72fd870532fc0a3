"""The policy's own execution simulated on the object it reconstructed (issue 16, item 3).

The simulated place check (envs/sim_check.py) moves the reconstructed object by a weld or a
rigid carrier; the real place holds it between the finger pads of an arm that tracks its joints
under position control, counts its line as blocked past a tracking error and releases there, and
lets the object turn and slide in the hand on the way (docs/SIM_CHECK.md, "Carry models": no
carrier model tried predicts the physical outcome). The twin drops the carrier: it runs the
executor itself (`envs.pipeline.execute`: two-stage close, lift, grasp check, place with its
blocking rule, release, the physical check after settling) in the known static scene with the
robot, whose object is the reconstruction:

* collision: the reconstruction's boxes (`sim_check.object_from_grid`, the check's pieces);
* mass and inertia: the `level` iso-surface of the same occupancy grid
  (`ndfjax.reconstruct.mesh_from_grid`, PyMCubes) at the task's density; where that surface is
  not watertight, the union of the boxes (trimesh with manifold3d) instead;
* the object frame: the boxes' body frame at observation (world-aligned, at their centre), so
  the physical check's upright condition (bowl, bottle) means something only for objects
  observed upright.

Nothing of the true object is used: the grid comes from the observed cloud, the poses are the
policy's (gripper poses, the object motion it predicted, the pre-place offset, the first
closing stage's opening). One twin execution costs what a physical one does (about a second of
CPU); it is a diagnostic (`experiments.carry_agreement --twin`), not a stage of the episode.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from envs import pipeline, policy_env, sim_check
from envs import scene as scene_lib


class Twin(NamedTuple):
    """A reconstruction as a scene object.

    Attributes:
      asset: the ObjectAsset (surface mesh for mass and inertia, box pieces for contact), in the
        twin's object frame.
      T_world_obj: (4, 4) the twin's object frame at observation (identity rotation).
      mass_from: "surface" (the iso-surface) or "boxes" (their union).
    """

    asset: scene_lib.ObjectAsset
    T_world_obj: np.ndarray
    mass_from: str


class TwinOutcome(NamedTuple):
    """One twin execution: success (the physical check passed), the failure stage ("" when it
    passed: grasp, grasp_check, place, place_check), its reason, and the place motion's own
    reason ("" when the place ran cleanly or was not reached; e.g. "place_blocked_released":
    the line was blocked and the object released there, then checked)."""

    success: bool
    stage: str
    reason: str
    place_reason: str = ""


def _box_union(pieces) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    boxes = []
    for p in pieces:
        T = np.eye(4)
        T[:3, 3] = np.asarray(p.pos, np.float64)
        boxes.append(trimesh.creation.box(extents=2.0 * np.asarray(p.size, np.float64),
                                          transform=T))
    mesh = trimesh.boolean.union(boxes, engine="manifold")
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)


def twin_from_grid(grid, obj: sim_check.SimObject, level: float) -> Twin:
    """The Twin of a reconstruction: obj's boxes (sim_check.object_from_grid of this grid) for
    contact; the grid's `level` iso-surface for mass and inertia (the boxes' union where the
    surface is not a closed volume).

    Raises:
      ValueError: no cell of the grid reaches `level`.
    """
    import trimesh

    from ndfjax import reconstruct

    origin = np.asarray(obj.T_world_body, np.float64)[:3, 3]
    verts, faces = reconstruct.mesh_from_grid(grid, level)
    mesh = trimesh.Trimesh(verts - origin, faces, process=True)
    mass_from = "surface"
    if mesh.is_watertight and mesh.volume < 0:
        mesh.invert()
    if not mesh.is_watertight or mesh.volume <= 0:
        v, f = _box_union(obj.pieces)
        mesh, mass_from = trimesh.Trimesh(v, f, process=True), "boxes"
    asset = scene_lib.ObjectAsset(np.asarray(mesh.vertices, np.float64),
                                  np.asarray(mesh.faces, np.int32), tuple(obj.pieces),
                                  name="twin")
    T = np.eye(4)
    T[:3, 3] = origin
    return Twin(asset, T, mass_from)


def build(scene_cfg: scene_lib.SceneConfig, twin: Twin) -> scene_lib.Scene:
    """The known static scene and the robot with the twin as its object (reset by `execute`)."""
    return scene_lib.build_scene(scene_cfg, twin.asset)


def execute(scene: scene_lib.Scene, task: str, twin: Twin, choice: pipeline.Choice,
            motion_overrides: tuple = ()) -> TwinOutcome:
    """Runs the policy's execution of `choice` on the twin (scene from `build`, reset here to
    the robot's home and the twin at observation) and returns its outcome.

    `choice.T_world_obj_place` is not used (the twin's teleport check is not run); its gripper
    poses, pre-place offset, opening and retries are executed as the physical episode would.
    """
    scene_lib.reset_to_home(scene, twin.T_world_obj)
    motion = policy_env.EpisodeConfig(motion_overrides=motion_overrides).motion(scene)
    run = pipeline.execute(scene, task, choice, twin.T_world_obj, motion, pipeline.POLICY_RULES)
    if run.grasp_check is None:
        return TwinOutcome(False, "grasp", run.grasp_motion.reason)
    if not run.grasp_check.success:
        return TwinOutcome(False, "grasp_check", run.grasp_check.reason)
    place_reason = run.place_motion.reason if run.place_motion is not None else ""
    if run.place_check is None:
        return TwinOutcome(False, "place", place_reason, place_reason)
    ok = bool(run.place_check.success)
    return TwinOutcome(ok, "" if ok else "place_check", run.place_check.reason, place_reason)
