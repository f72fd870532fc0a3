"""Task "bowl": put a bowl upright on the shelf (the reference's bowl task).

Place pose: standing on the shelf plate, centred (`fixtures.shelf_place_pose`), with the start's
yaw (the object moves by a pure translation). Pre-place: 10 cm above. Expert: rim grasps from
above at the rim point nearest the robot, then the farthest. Success: touching the shelf, the
centre of mass above the plate top, upright.
"""

from __future__ import annotations

import numpy as np

from envs import scene as scene_lib
from envs.tasks import fixtures, grasps, keypoints
from envs.tasks.protocol import CameraView, Task
from ndfjax import shapes


def expert_plans(params: shapes.ShapeParams, T_world_obj_start: np.ndarray,
                 scene_cfg: scene_lib.SceneConfig, com_obj: np.ndarray | None = None
                 ) -> list[grasps.Plan]:
    """Rim grasps nearest the robot, then farthest, both finger orders."""
    T_place = fixtures.shelf_place_pose(params, grasps.yaw_of(T_world_obj_start),
                                        scene_cfg.shelf_pos_world)
    R = T_world_obj_start[:3, :3]
    toward_robot = R.T @ np.array([-1.0, 0.0, 0.0])
    gs, half = grasps.rim_grasps(params, T_world_obj_start, [toward_robot, -toward_robot])
    return [grasps.Plan(T_g, T_place, fixtures.from_above_offset(scene_cfg),
                        half + grasps.PRECLOSE_GAP_M, f"rim{('near', 'far')[i // 2]}_flip{i % 2}")
            for i, T_g in enumerate(gs)]


TASK = Task(
    name="bowl", category="bowl", fixture=fixtures.SHELF, upright_required=True,
    min_height_margin_m=0.0,  # an object standing on the plate has its centre above the plate top
    density_kg_m3=2000.0,  # thin-walled material volume: glazed ceramic
    expert_plans=expert_plans, preplace_offset_world=fixtures.from_above_offset,
    view=CameraView(lookat_above_fixture_m=0.15, azimuth_deg=160.0),
    start_spin_in_arbitrary=False, keypoints=keypoints.bowl_keypoints)
