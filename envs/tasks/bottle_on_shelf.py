"""Task "bottle": put a bottle upright on the shelf (the reference's bottle task).

Place pose: standing on the shelf plate, centred (`fixtures.shelf_place_pose`), turned so that
the hand comes from the shelf's open side. Pre-place: 10 cm above. Expert: side grasps across the
neck (or the upper body, `grasps.bottle_grasp_height`), horizontal approaches first, then tilted
20 degrees down. Success: touching the shelf, the centre of mass above the plate top, upright.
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
    """Side grasps from the robot's side x place yaws from the shelf's open side (none when no
    grasp height fits the bottle)."""
    z = grasps.bottle_grasp_height(params)
    if z is None:
        return []
    _, half = grasps.wall_radii(params, z)  # the solid's radius at the grasp height
    yaw0 = grasps.yaw_of(T_world_obj_start)
    off = fixtures.from_above_offset(scene_cfg)
    plans = []
    # Horizontal approaches first; tilted 20 degrees down when no horizontal one is feasible
    # (a horizontal hand pointing straight ahead 15 cm above the neck is out of reach).
    for pitch in (0.0, 0.35):
        for yaw_g in (0.5, -0.5, 0.0):  # approach from the robot's side
            for yaw_p in (-0.5 * np.pi, -np.pi / 3, -0.25 * np.pi):  # from the open side
                T_place = fixtures.shelf_place_pose(params, yaw0 + yaw_p - yaw_g,
                                                    scene_cfg.shelf_pos_world)
                plans.append(grasps.Plan(
                    grasps.side_grasp(T_world_obj_start, z, yaw_g, pitch), T_place, off,
                    half + grasps.PRECLOSE_GAP_M,
                    f"side_g{yaw_g:+.2f}_p{yaw_p:+.2f}_pitch{pitch:.2f}"))
    return plans


TASK = Task(
    name="bottle", category="bottle", fixture=fixtures.SHELF, upright_required=True,
    min_height_margin_m=0.0,  # an object standing on the plate has its centre above the plate top
    density_kg_m3=1000.0,  # a solid shape standing for a filled bottle: water-like
    expert_plans=expert_plans, preplace_offset_world=fixtures.from_above_offset,
    view=CameraView(lookat_above_fixture_m=0.15, azimuth_deg=160.0),
    start_spin_in_arbitrary=False, keypoints=keypoints.bottle_keypoints)
