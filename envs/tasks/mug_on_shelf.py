"""Task "mug_on_shelf": put a mug upright on the shelf (ours, not the reference's: the fourth
task, written in this one file to show that a task needs no edit elsewhere).

Place pose: standing on the shelf plate, centred (`fixtures.shelf_place_pose`: the body's
largest radius clears the back wall), turned so that the handle points along the shelf (+-x) or
out of its open side (+y), never into the wall; the heading nearest the start's comes first (the
least turn of the hand). Pre-place: 10 cm above. Expert: rim grasps from above, as for the bowl,
at the rim points nearest and farthest from the robot and at +-90 degrees from the handle,
skipping those within grasps.MUG_MIN_GRASP_ANGLE_FROM_HANDLE_DEG of it. Success: touching the
shelf, the centre of mass above the plate top, upright (tilt <= 25 degrees).
"""

from __future__ import annotations

import numpy as np

from envs import scene as scene_lib
from envs.tasks import fixtures, grasps, keypoints
from envs.tasks.protocol import CameraView, Task
from ndfjax import shapes

# World headings (radians about z) of the placed mug's handle (object +x): along the shelf or
# out of its open side; the back wall is at -y.
HANDLE_HEADINGS_RAD = (0.5 * np.pi, 0.0, np.pi)


def _angle(a: float) -> float:
    return float(abs(np.angle(np.exp(1j * a))))


def expert_plans(params: shapes.ShapeParams, T_world_obj_start: np.ndarray,
                 scene_cfg: scene_lib.SceneConfig, com_obj: np.ndarray | None = None
                 ) -> list[grasps.Plan]:
    """Place headings nearest the start's first; for each, rim grasps nearest the robot,
    farthest, then at +-90 degrees from the handle, both finger orders."""
    yaw0 = grasps.yaw_of(T_world_obj_start)
    toward_robot = T_world_obj_start[:3, :3].T @ np.array([-1.0, 0.0, 0.0])
    dirs = [("near", toward_robot), ("far", -toward_robot),
            ("side+", np.array([0.0, 1.0, 0.0])), ("side-", np.array([0.0, -1.0, 0.0]))]
    min_from_handle = np.deg2rad(grasps.MUG_MIN_GRASP_ANGLE_FROM_HANDLE_DEG)
    dirs = [(k, e) for k, e in dirs if _angle(np.arctan2(e[1], e[0])) >= min_from_handle]
    off = fixtures.from_above_offset(scene_cfg)
    plans = []
    for heading in sorted(HANDLE_HEADINGS_RAD, key=lambda h: _angle(h - yaw0)):
        T_place = fixtures.shelf_place_pose(params, heading, scene_cfg.shelf_pos_world)
        for label, e in dirs:
            gs, half = grasps.rim_grasps(params, T_world_obj_start, [e])
            plans += [grasps.Plan(T_g, T_place, off, half + grasps.PRECLOSE_GAP_M,
                                  f"rim{label}_flip{i}_handle{np.rad2deg(heading):+.0f}deg")
                      for i, T_g in enumerate(gs)]
    return plans


TASK = Task(
    name="mug_on_shelf", category="mug", fixture=fixtures.SHELF, upright_required=True,
    min_height_margin_m=0.0,  # an object standing on the plate has its centre above the plate top
    density_kg_m3=2000.0,  # thin-walled material volume: glazed ceramic, as the mug task
    expert_plans=expert_plans, preplace_offset_world=fixtures.from_above_offset,
    view=CameraView(lookat_above_fixture_m=0.15, azimuth_deg=160.0),
    start_spin_in_arbitrary=True,  # the handle makes the mug's yaw matter, as in the mug task
    keypoints=keypoints.mug_keypoints)
