"""Task "mug": hang a mug on the rack's peg by its handle (the reference's mug task).

Place pose (`mug_place_pose`): the handle's hole (`shapes.semantic_frames` T_obj_handle) centred
on the peg axis, the hole axis along the peg, the mug turned about the peg so that its centre of
mass hangs straight below the hole (the equilibrium, so the mug barely swings when released).
Pre-place: back out along the peg beyond its tip, so that the straight place motion threads the
handle onto the peg. Expert: rim grasps from above at the rim point that is straight above the
mug's axis once it hangs (see `expert_plans`). Success: touching the rack, the centre of mass
not below the peg base by more than 0.15 m; no upright condition. Approach variants for the
simulated approach search (`approach_variants`, envs/approach_search.py): shorter and longer
offsets along the peg, the line tilted up, down and sideways, from slightly above, and the
release moved deeper along the peg or lower.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from envs import scene as scene_lib
from envs.tasks import fixtures, grasps, keypoints
from envs.tasks.protocol import ApproachVariant, CameraView, Task
from ndfjax import shapes

# Where the mug's hole centre sits on the peg: distance along the peg axis from the pole axis (m).
# The peg sticks out 0.15 m from the pole surface (0.175 m from its axis); 0.11 m leaves the
# handle ring clear of both the pole and the tip.
MUG_HOLE_ALONG_PEG_M = 0.11
# Pre-place offset of the mug: back out along the peg, beyond the tip, so that the straight
# place motion threads the handle onto the peg.
MUG_PREPLACE_ALONG_PEG_M = 0.12
# Approach variants (`approach_variants`): other offset lengths along the peg (9 cm still starts
# the hole ~2.5 cm beyond the tip), the line tilted by this angle, a start this much higher, and
# the release this much deeper along the peg or lower (the handle's top then rests nearer the peg
# top, so the mug drops less when released).
MUG_VARIANT_LENGTHS_M = (0.09, 0.15)
MUG_VARIANT_TILT_DEG = 20.0
MUG_VARIANT_ABOVE_M = 0.02
MUG_VARIANT_DEEPER_M = 0.008
MUG_VARIANT_LOWER_M = 0.004
# When the place line is blocked (the handle met the peg short of the place pose), come in again
# from these approach variants in turn (envs.motions.place). Chosen on development seed 0:
# replaying the 95 upright-mug trials of results/eval_v3_seed0 (docs/POLICY.md, "Retrying a
# blocked place").
MUG_PLACE_RETRIES = ("tilt_left_20deg", "tilt_down_20deg", "above_2cm")


def mug_place_pose(params: shapes.ShapeParams, com_obj: np.ndarray | None = None,
                   rack_pos_world: Sequence[float] = scene_lib.RACK_POS_WORLD,
                   hole_along_peg_m: float = MUG_HOLE_ALONG_PEG_M) -> np.ndarray:
    """T_world_obj (4, 4) of a mug hung on the peg: handle hole centred on the peg axis.

    The handle frame's z (the hole axis) points along the peg toward the pole, its origin (the
    hole centre) lies on the peg axis `hole_along_peg_m` from the pole axis, and the mug is turned
    about the peg so that its centre of mass lies straight below the hole (in the plane across the
    peg), where gravity exerts no torque about the peg.

    Args:
      params: a mug's ShapeParams.
      com_obj: (3,) centre of mass in the object frame; None computes it from shapes.mesh.
      rack_pos_world: (3,) rack base centre, metres.
      hole_along_peg_m: hole centre's distance from the pole axis along the peg, metres.
    """
    if shapes.category_name(params) != "mug":
        raise ValueError(f"mug_place_pose needs a mug, got a {shapes.category_name(params)}")
    frames = shapes.semantic_frames(params)
    T_obj_handle = frames["T_obj_handle"]
    if com_obj is None:
        com_obj = np.asarray(shapes.mesh(params).center_mass)
    origin, d = fixtures.peg_axis_world(rack_pos_world)
    up = np.array([0.0, 0.0, 1.0])
    u = up - np.dot(up, d) * d  # world up, projected across the peg
    u /= np.linalg.norm(u)
    # Base frame B: x = u (from the mug body toward the handle = up), z = -d (hole axis).
    z_b = -d
    x_b = u
    R_world_b = np.stack([x_b, np.cross(z_b, x_b), z_b], axis=1)
    # Centre of mass relative to the hole, in the handle frame; turn about z by alpha so that its
    # component across the hole axis points along -x_B (straight down across the peg).
    c_h = T_obj_handle[:3, :3].T @ (np.asarray(com_obj, np.float64) - T_obj_handle[:3, 3])
    alpha = np.pi - np.arctan2(c_h[1], c_h[0])
    ca, sa = np.cos(alpha), np.sin(alpha)
    Rz = np.array([[ca, -sa, 0.0], [sa, ca, 0.0], [0.0, 0.0, 1.0]])
    T_world_handle = np.eye(4)
    T_world_handle[:3, :3] = R_world_b @ Rz
    T_world_handle[:3, 3] = origin + hole_along_peg_m * d
    return T_world_handle @ np.linalg.inv(T_obj_handle)


def preplace_offset_world(scene_cfg: scene_lib.SceneConfig) -> np.ndarray:
    """(3,) world offset of the pre-place pose: MUG_PREPLACE_ALONG_PEG_M out along the peg."""
    _, d = fixtures.peg_axis_world(scene_cfg.rack_pos_world)
    return MUG_PREPLACE_ALONG_PEG_M * d


def peg_frame(scene_cfg: scene_lib.SceneConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(d, u, s): unit vectors, world: out along the peg, world up made perpendicular to the peg,
    and sideways (d x u)."""
    _, d = fixtures.peg_axis_world(scene_cfg.rack_pos_world)
    u = np.array([0.0, 0.0, 1.0]) - d[2] * d
    u /= np.linalg.norm(u)
    return d, u, np.cross(d, u)


def approach_variants(scene_cfg: scene_lib.SceneConfig) -> tuple[ApproachVariant, ...]:
    """The mug's approach variants, the nominal first (constants above): the pre-place offset
    along the peg at MUG_VARIANT_LENGTHS_M; at MUG_PREPLACE_ALONG_PEG_M with the line turned by
    MUG_VARIANT_TILT_DEG up (towards u), down, and to either side (towards +-s); the nominal offset
    plus MUG_VARIANT_ABOVE_M of world z; and the nominal approach with the release moved
    MUG_VARIANT_DEEPER_M along the peg towards the pole, or MUG_VARIANT_LOWER_M down (world z)."""
    d, u, s = peg_frame(scene_cfg)
    L, zero = MUG_PREPLACE_ALONG_PEG_M, np.zeros(3)
    c, si = np.cos(np.deg2rad(MUG_VARIANT_TILT_DEG)), np.sin(np.deg2rad(MUG_VARIANT_TILT_DEG))
    t = f"{MUG_VARIANT_TILT_DEG:g}deg"
    out = [ApproachVariant("nominal", preplace_offset_world(scene_cfg), zero)]
    out += [ApproachVariant(f"along_{1e2 * m:g}cm", m * d, zero) for m in MUG_VARIANT_LENGTHS_M]
    out += [ApproachVariant(f"tilt_{name}_{t}", L * (c * d + si * v), zero)
            for name, v in (("up", u), ("down", -u), ("left", s), ("right", -s))]
    out.append(ApproachVariant(f"above_{1e2 * MUG_VARIANT_ABOVE_M:g}cm",
                               L * d + [0.0, 0.0, MUG_VARIANT_ABOVE_M], zero))
    out.append(ApproachVariant(f"release_deeper_{1e3 * MUG_VARIANT_DEEPER_M:g}mm", L * d,
                               -MUG_VARIANT_DEEPER_M * d))
    out.append(ApproachVariant(f"release_lower_{1e3 * MUG_VARIANT_LOWER_M:g}mm", L * d,
                               np.array([0.0, 0.0, -MUG_VARIANT_LOWER_M])))
    return tuple(out)


def expert_plans(params: shapes.ShapeParams, T_world_obj_start: np.ndarray,
                 scene_cfg: scene_lib.SceneConfig, com_obj: np.ndarray | None = None
                 ) -> list[grasps.Plan]:
    """Rim grasps at the rim point above the hung mug's axis (and +-20 degrees), both finger
    orders, each with the hung place pose."""
    T_place = mug_place_pose(params, com_obj, scene_cfg.rack_pos_world)
    off = preplace_offset_world(scene_cfg)
    # The rim point that is straight above the mug's axis once it hangs: there the closing
    # line is vertical at the place, the centre of mass hangs below the pinch and gravity
    # cannot roll the thin wall between the pads (it does at 90 degrees from the handle,
    # where the pinch axis is 40 degrees from vertical). It lies ~50 degrees from the handle.
    up_obj = T_place[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    phi_up = float(np.arctan2(up_obj[1], up_obj[0]))
    plans = []
    for dphi in (0.0, 0.35, -0.35):
        phi = phi_up + dphi
        if abs(np.angle(np.exp(1j * phi))) < np.deg2rad(
                grasps.MUG_MIN_GRASP_ANGLE_FROM_HANDLE_DEG):
            continue
        e = np.array([np.cos(phi), np.sin(phi), 0.0])
        gs, half = grasps.rim_grasps(params, T_world_obj_start, [e])
        for i, T_g in enumerate(gs):
            plans.append(grasps.Plan(T_g, T_place, off, half + grasps.PRECLOSE_GAP_M,
                                     f"rim{np.rad2deg(phi):+.0f}deg_flip{i}"))
    return plans


TASK = Task(
    name="mug", category="mug", fixture=fixtures.RACK, upright_required=False,
    # A hung mug's centre of mass is at most ~0.1 m below the hole, which is above the peg base.
    min_height_margin_m=0.15,
    # The meshes of ndfjax.shapes are the material volume (thin walls): glazed ceramic.
    density_kg_m3=2000.0,
    expert_plans=expert_plans, preplace_offset_world=preplace_offset_world,
    view=CameraView(lookat_above_fixture_m=0.2, azimuth_deg=200.0),
    start_spin_in_arbitrary=True, keypoints=keypoints.mug_keypoints,
    approach_variants=approach_variants, place_retries=MUG_PLACE_RETRIES)
