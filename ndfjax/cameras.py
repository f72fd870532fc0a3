"""The four depth cameras: one definition, shared by the training data and the MuJoCo scene.

Geometry follows the reference system: four cameras look at a focus point above the table centre
from 0.9 m away, at yaws 20, 160, 210 and 330 degrees and a pitch of -25 degrees, 640x480 pixels
with a 60-degree vertical field of view, near/far planes 0.01/10 m.

Frames and conventions (used everywhere in ndfjax):
  * World: origin at the centre of the table top, z up, metres. The robot stands at -x.
  * Camera frame (MuJoCo's): the camera looks along its local -z axis, +y is image up, +x is
    image right. `T_world_cam` maps camera-frame coordinates into the world frame.
  * Pixels: (u, v) = (column, row), row 0 at the top of the image, pixel centres at +0.5.
  * Depth: metric z-depth, the distance along the viewing axis (MuJoCo's depth renderer gives this).
"""

from __future__ import annotations

import dataclasses

import numpy as np

# As in the reference: focus point above the table centre, 0.9 m distance, pitch -25 degrees.
FOCUS_POINT_WORLD = (0.0, 0.0, 0.1)
DISTANCE_M = 0.9
YAWS_DEG = (20.0, 160.0, 210.0, 330.0)
PITCH_DEG = -25.0
WIDTH, HEIGHT = 640, 480
FOVY_DEG = 60.0
NEAR_M, FAR_M = 0.01, 10.0


@dataclasses.dataclass(frozen=True)
class CameraSpec:
    """A pinhole depth camera.

    Attributes:
      name: unique name, also the MuJoCo camera name.
      T_world_cam: (4, 4) pose of the camera frame (MuJoCo convention, looks along -z) in the world.
      width, height: image size in pixels.
      fovy_deg: vertical field of view in degrees (square pixels).
      near_m, far_m: clipping planes in metres.
    """

    name: str
    T_world_cam: np.ndarray
    width: int = WIDTH
    height: int = HEIGHT
    fovy_deg: float = FOVY_DEG
    near_m: float = NEAR_M
    far_m: float = FAR_M

    @property
    def focal_px(self) -> float:
        """Focal length in pixels, the same along both image axes."""
        return 0.5 * self.height / np.tan(0.5 * np.deg2rad(self.fovy_deg))

    @property
    def position_world(self) -> np.ndarray:
        return self.T_world_cam[:3, 3]

    @property
    def R_world_cam(self) -> np.ndarray:
        return self.T_world_cam[:3, :3]


def look_at(eye_world, target_world, up_world=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Pose (4, 4) of a MuJoCo-convention camera at `eye_world` looking at `target_world`."""
    eye = np.asarray(eye_world, np.float64)
    forward = np.asarray(target_world, np.float64) - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, np.asarray(up_world, np.float64))
    if np.linalg.norm(right) < 1e-9:
        raise ValueError("look_at: viewing direction is parallel to the up vector; pick another up")
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = right, up, -forward, eye
    return T


def orbit_camera(
    name: str,
    yaw_deg: float,
    pitch_deg: float = PITCH_DEG,
    distance_m: float = DISTANCE_M,
    focus_world=FOCUS_POINT_WORLD,
    **kwargs,
) -> CameraSpec:
    """A camera on a sphere around `focus_world`: yaw about z from +x; pitch < 0 looks down."""
    yaw, pitch = np.deg2rad(yaw_deg), np.deg2rad(pitch_deg)
    offset = distance_m * np.array(
        [np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), -np.sin(pitch)]
    )
    eye = np.asarray(focus_world, np.float64) + offset
    return CameraSpec(name=name, T_world_cam=look_at(eye, focus_world), **kwargs)


def default_cameras() -> tuple[CameraSpec, ...]:
    """The four scene cameras of the reference setup, named cam0..cam3."""
    return tuple(orbit_camera(f"cam{i}", yaw) for i, yaw in enumerate(YAWS_DEG))


def pixel_directions_cam(cam: CameraSpec, uv: np.ndarray) -> np.ndarray:
    """Viewing rays in the camera frame, scaled so that their z component is -1.

    Args:
      cam: the camera.
      uv: (..., 2) pixel coordinates (column, row); integer pixel indices hit the pixel centre.

    Returns:
      (..., 3) directions d with d_z = -1, so a pixel of z-depth `depth_m` sees `depth_m * d`.
    """
    uv = np.asarray(uv, np.float64)
    f = cam.focal_px
    x = (uv[..., 0] + 0.5 - 0.5 * cam.width) / f
    y = -(uv[..., 1] + 0.5 - 0.5 * cam.height) / f
    return np.stack([x, y, -np.ones_like(x)], axis=-1)


def depth_to_points_world(
    cam: CameraSpec, depth_m: np.ndarray, mask: np.ndarray | None = None
) -> np.ndarray:
    """Back-project a z-depth image to world points.

    Args:
      cam: the camera that took the image.
      depth_m: (H, W) metric z-depth.
      mask: optional (H, W) bool; only these pixels are returned. Pixels at or beyond the far
        plane are always dropped.

    Returns:
      (K, 3) world points, float64.
    """
    depth_m = np.asarray(depth_m)
    if depth_m.shape != (cam.height, cam.width):
        raise ValueError(
            f"depth image has shape {depth_m.shape}, camera {cam.name!r} is "
            f"{cam.height}x{cam.width}"
        )
    keep = np.isfinite(depth_m) & (depth_m > cam.near_m) & (depth_m < 0.999 * cam.far_m)
    if mask is not None:
        keep &= np.asarray(mask, bool)
    rows, cols = np.nonzero(keep)
    dirs = pixel_directions_cam(cam, np.stack([cols, rows], axis=-1))
    points_cam = dirs * depth_m[rows, cols][:, None]
    return points_cam @ cam.R_world_cam.T + cam.position_world


def project_world(cam: CameraSpec, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project world points to pixels.

    Returns:
      uv: (..., 2) continuous pixel coordinates (column, row) of the pixel-centre convention above.
      depth_m: (...,) z-depth; negative means behind the camera.
    """
    p_cam = (np.asarray(points_world) - cam.position_world) @ cam.R_world_cam
    depth = -p_cam[..., 2]
    f = cam.focal_px
    u = f * p_cam[..., 0] / depth + 0.5 * cam.width - 0.5
    v = -f * p_cam[..., 1] / depth + 0.5 * cam.height - 0.5
    return np.stack([u, v], axis=-1), depth
