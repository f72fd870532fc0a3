"""Depth and segmentation rendering from the scene cameras, and the fused object point cloud.

Two backends give the same images:
  * "gl": `mujoco.Renderer` (OpenGL). Depth rendering gives metric z-depth, segmentation rendering
    gives (object id, object type) per pixel. Headless machines need an OpenGL context: set
    MUJOCO_GL=egl in the environment BEFORE mujoco is first imported (CI does; this module sets no
    environment variables, to stay free of import-time side effects). Debian packages:
    libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1 (or libosmesa6 with MUJOCO_GL=osmesa).
  * "raycast": `mujoco.mj_multiRay`, one ray per pixel; needs no GL, slower (~0.15 s per 640x480
    camera on one core; 1.5 s for the four cameras measured on our loaded 2-core machine). Rays
    see the geom groups the renderer draws (0, 1, 2).

Cloud pipeline (as in the reference): segment the object's visual mesh geom in each camera,
back-project with ndfjax.cameras.depth_to_points_world, fuse, crop to a workspace box above the
table, keep points within `crop_radius_m` (0.2 m) of the cloud mean, subsample to `n_points`.

Colour frames for the episode log and figures: `ColorCamera` renders RGB images (OpenGL only)
of a CameraSpec, by default `viewer_camera`, a view of the whole workspace (arm, object, fixture)
that is not one of the model's cameras. It renders from its OWN MjData, posed from a qpos vector,
so rendering never touches the simulation's state.

Failure: `object_cloud` raises ObjectNotVisible (a ValueError) when no camera sees the object (or,
with `require_all_cameras`, when any chosen camera sees none of it); per-camera pixel counts are in
the result, so a partially seen object is explicit, never silently NaN or empty.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import mujoco
import numpy as np

from envs.scene import Scene
from ndfjax import cameras as cameras_lib

BACKENDS = ("gl", "raycast")
# Workspace crop box above the table, world frame (m): the table top with a margin, up to 0.8 m.
WORKSPACE_MIN_WORLD = (-0.7, -0.5, -0.01)
WORKSPACE_MAX_WORLD = (0.7, 0.5, 0.8)
_VISIBLE_GEOMGROUPS = np.array([1, 1, 1, 0, 0, 0], np.uint8)  # mjvOption's default geom groups

_GL_HELP = ("could not create an OpenGL context for mujoco.Renderer. On a headless machine set "
            "MUJOCO_GL=egl before mujoco is imported (Debian packages: libegl1 libegl-mesa0 "
            "libgl1-mesa-dri libgbm1), or MUJOCO_GL=osmesa with libosmesa6, or use "
            "backend='raycast' (no GL).")


class ObjectNotVisible(ValueError):
    """The cameras see none (or too little) of the object."""


@dataclasses.dataclass(frozen=True)
class RenderConfig:
    """Settings of the depth cameras and the cloud.

    Attributes:
      camera_names: cameras to use (names of ndfjax.cameras.default_cameras()); None = all four.
      backend: "gl" (mujoco.Renderer) or "raycast" (mj_multiRay, no GL).
      downscale: integer factor dividing the image width and height (same field of view), for
        fast tests; 1 = the cameras' 640x480.
      n_points: points in the returned cloud (1000 as in the reference).
      crop_radius_m: keep points within this distance of the cloud mean (0.2 m as the reference).
      workspace_min_world, workspace_max_world: (3,) corners of the crop box, metres.
      depth_noise_std_m: std of additive Gaussian noise on depth, metres (0 = none).
      require_all_cameras: raise ObjectNotVisible if any chosen camera sees none of the object.
      min_points: fewest cropped object points accepted before subsampling.
    """

    camera_names: tuple[str, ...] | None = None
    backend: str = "gl"
    downscale: int = 1
    n_points: int = 1000
    crop_radius_m: float = 0.2
    workspace_min_world: tuple[float, float, float] = WORKSPACE_MIN_WORLD
    workspace_max_world: tuple[float, float, float] = WORKSPACE_MAX_WORLD
    depth_noise_std_m: float = 0.0
    require_all_cameras: bool = False
    min_points: int = 10

    def __post_init__(self):
        if self.backend not in BACKENDS:
            raise ValueError(f"RenderConfig.backend={self.backend!r}; choose one of {BACKENDS}")
        if self.downscale < 1 or int(self.downscale) != self.downscale:
            raise ValueError(f"RenderConfig.downscale={self.downscale} must be a positive integer")
        if self.n_points < 1 or self.min_points < 1:
            raise ValueError("RenderConfig.n_points and min_points must be positive")
        if self.depth_noise_std_m < 0:
            raise ValueError("RenderConfig.depth_noise_std_m must be >= 0")


@dataclasses.dataclass(frozen=True)
class CameraImages:
    """One camera's images.

    Attributes:
      camera: the CameraSpec (after downscaling).
      depth_m: (H, W) float32 metric z-depth; pixels that see nothing hold the far plane.
      geom_id: (H, W) int32 id of the geom seen per pixel, -1 where none.
    """

    camera: cameras_lib.CameraSpec
    depth_m: np.ndarray
    geom_id: np.ndarray


@dataclasses.dataclass(frozen=True)
class ObjectCloud:
    """The fused, cropped, subsampled object cloud and what it came from.

    Attributes:
      points_world: (n_points, 3) float64 world points, metres.
      images: per-camera CameraImages (depth noise, if any, included), in camera order.
      n_object_pixels: per camera, how many pixels saw the object.
      n_points_cropped: object points left after the crops, before subsampling.
      with_replacement: True when fewer cropped points than n_points were available, so the
        subsample repeats points.
    """

    points_world: np.ndarray
    images: tuple[CameraImages, ...]
    n_object_pixels: dict[str, int]
    n_points_cropped: int
    with_replacement: bool


def _chosen_cameras(scene: Scene, cfg: RenderConfig) -> tuple[cameras_lib.CameraSpec, ...]:
    by_name = {c.name: c for c in scene.cameras}
    names = tuple(by_name) if cfg.camera_names is None else tuple(cfg.camera_names)
    unknown = [n for n in names if n not in by_name]
    if unknown or not names:
        raise ValueError(f"unknown or no camera names {unknown or names}; the scene has "
                         f"{tuple(by_name)}")
    out = []
    for n in names:
        cam = by_name[n]
        if cam.width % cfg.downscale or cam.height % cfg.downscale:
            raise ValueError(f"downscale {cfg.downscale} does not divide {cam.width}x{cam.height}")
        out.append(dataclasses.replace(cam, width=cam.width // cfg.downscale,
                                       height=cam.height // cfg.downscale))
    return tuple(out)


class _OwnsRenderer:
    """A context manager that closes its `mujoco.Renderer` (`self._renderer`) on exit."""

    _renderer = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self) -> None:
        """Frees the GL context (safe to call twice)."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


class DepthCameras(_OwnsRenderer):
    """Renders depth and geom-id images of a scene's cameras.

    Holds a mujoco.Renderer for the "gl" backend (call close() or use as a context manager).
    """

    def __init__(self, scene: Scene, cfg: RenderConfig | None = None):
        self.scene = scene
        self.cfg = RenderConfig() if cfg is None else cfg
        self.cameras = _chosen_cameras(scene, self.cfg)
        self._renderer = None
        if self.cfg.backend == "gl":
            w, h = self.cameras[0].width, self.cameras[0].height
            try:
                self._renderer = mujoco.Renderer(scene.model, height=h, width=w)
            except Exception as e:  # the GL error types differ between EGL, OSMesa and GLFW
                raise RuntimeError(f"{_GL_HELP} (original error: {e!r})") from e
            self._option = mujoco.MjvOption()
            self._option.sitegroup[:] = 0  # sites are markers, not surfaces


    def render(self) -> tuple[CameraImages, ...]:
        """Depth and geom-id images of every chosen camera at the scene's current state.

        The caller must have run mj_forward (or mj_step) since the state last changed.
        """
        if self.cfg.backend == "gl":
            return tuple(self._render_gl(cam) for cam in self.cameras)
        return tuple(self._render_rays(cam) for cam in self.cameras)

    def _render_gl(self, cam: cameras_lib.CameraSpec) -> CameraImages:
        if self._renderer is None:
            raise RuntimeError("DepthCameras was closed")
        r = self._renderer
        r.update_scene(self.scene.data, camera=cam.name, scene_option=self._option)
        r.enable_depth_rendering()
        depth = np.array(r.render(), np.float32)
        r.disable_depth_rendering()
        r.enable_segmentation_rendering()
        seg = r.render()
        r.disable_segmentation_rendering()
        geom_id = np.where(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), seg[..., 0], -1)
        return CameraImages(camera=cam, depth_m=depth, geom_id=geom_id.astype(np.int32))

    def render_color(self) -> tuple[np.ndarray, ...]:
        """(H, W, 3) uint8 colour images of every chosen camera at the scene's current state
        (the "gl" backend only; ray casting has no colours). Pixel for pixel they match the
        depth and geom-id images of `render` (same renderer, camera and options)."""
        if self._renderer is None:
            raise RuntimeError("colour images need the 'gl' backend (an OpenGL context; see "
                               "the envs.render docstring), and DepthCameras was built with "
                               f"backend={self.cfg.backend!r} or closed")
        out = []
        for cam in self.cameras:
            self._renderer.update_scene(self.scene.data, camera=cam.name,
                                        scene_option=self._option)
            out.append(np.array(self._renderer.render(), np.uint8))
        return tuple(out)

    def _render_rays(self, cam: cameras_lib.CameraSpec) -> CameraImages:
        rows, cols = np.mgrid[0:cam.height, 0:cam.width]
        dirs_cam = cameras_lib.pixel_directions_cam(cam, np.stack([cols, rows], -1))  # (H, W, 3)
        # Directions have camera-frame z = -1, so the ray parameter is the z-depth itself.
        vec_world = (dirs_cam.reshape(-1, 3) @ cam.R_world_cam.T).astype(np.float64)
        n = vec_world.shape[0]
        geom_id = np.full(n, -1, np.int32)
        dist = np.full(n, -1.0, np.float64)
        mujoco.mj_multiRay(self.scene.model, self.scene.data, cam.position_world.astype(np.float64),
                           vec_world.reshape(-1), _VISIBLE_GEOMGROUPS, 1, -1, geom_id, dist, None,
                           n, cam.far_m)
        depth = np.where(geom_id >= 0, dist, cam.far_m).reshape(cam.height, cam.width)
        return CameraImages(camera=cam, depth_m=depth.astype(np.float32),
                            geom_id=geom_id.reshape(cam.height, cam.width))


def crop_cloud(points_world: np.ndarray, cfg: RenderConfig) -> np.ndarray:
    """Workspace-box crop, then the points within cfg.crop_radius_m of the remaining mean.

    Args:
      points_world: (K, 3) metres.

    Returns:
      (K', 3) the kept points (K' may be 0).
    """
    p = np.asarray(points_world, np.float64).reshape(-1, 3)
    lo, hi = np.asarray(cfg.workspace_min_world), np.asarray(cfg.workspace_max_world)
    p = p[np.all((p >= lo) & (p <= hi), axis=1)]
    if p.shape[0] == 0:
        return p
    return p[np.linalg.norm(p - p.mean(axis=0), axis=1) <= cfg.crop_radius_m]


def subsample(points: np.ndarray, n: int, rng: np.random.Generator) -> tuple[np.ndarray, bool]:
    """n points drawn from `points` (K, 3): without replacement if K >= n, else with replacement.

    Returns:
      ((n, 3) points, with_replacement).
    """
    k = points.shape[0]
    if k == 0:
        raise ObjectNotVisible("cannot subsample an empty cloud")
    replace = k < n
    return points[rng.choice(k, size=n, replace=replace)], replace


def object_cloud(cams: DepthCameras, rng: np.random.Generator,
                 geom_ids: Sequence[int] | None = None) -> ObjectCloud:
    """Render the cameras, segment the object, fuse, crop and subsample its cloud.

    Args:
      cams: the DepthCameras of the scene (state already forwarded).
      rng: the generator for depth noise and subsampling (e.g. np.random.default_rng(seed)).
      geom_ids: geoms that count as the object; default the scene's object visual mesh geom.

    Returns:
      The ObjectCloud.

    Raises:
      ObjectNotVisible: fewer than cfg.min_points object points after cropping (naming the cameras
        that saw nothing), or any camera blind to the object with cfg.require_all_cameras.
    """
    scene, cfg = cams.scene, cams.cfg
    if geom_ids is None:
        if not scene.has_object:
            raise ValueError("the scene has no object; pass geom_ids or build it with an object")
        geom_ids = (scene.object_visual_geom,)
    ids = np.asarray(list(geom_ids), np.int32)
    images = []
    parts = []
    counts = {}
    for img in cams.render():
        mask = np.isin(img.geom_id, ids)
        counts[img.camera.name] = int(mask.sum())
        depth = img.depth_m
        if cfg.depth_noise_std_m > 0:
            depth = (depth + cfg.depth_noise_std_m * rng.standard_normal(depth.shape)).astype(
                np.float32)
            img = dataclasses.replace(img, depth_m=depth)
        images.append(img)
        parts.append(cameras_lib.depth_to_points_world(img.camera, depth, mask))
    blind = [n for n, c in counts.items() if c == 0]
    if blind and cfg.require_all_cameras:
        raise ObjectNotVisible(f"cameras {blind} see none of the object (pixel counts {counts}); "
                               "move the object into view or choose other cameras")
    cropped = crop_cloud(np.concatenate(parts, axis=0), cfg)
    if cropped.shape[0] < cfg.min_points:
        raise ObjectNotVisible(
            f"only {cropped.shape[0]} object points after cropping (need {cfg.min_points}); pixel "
            f"counts per camera {counts}; cameras seeing nothing: {blind}. Is the object inside "
            f"the workspace box {cfg.workspace_min_world}..{cfg.workspace_max_world} and in view?")
    points, replace = subsample(cropped, cfg.n_points, rng)
    return ObjectCloud(points_world=points, images=tuple(images), n_object_pixels=counts,
                       n_points_cropped=int(cropped.shape[0]), with_replacement=replace)


# ----------------------------------------------------------------------------------------------
# Colour frames (episode log, figures)
# ----------------------------------------------------------------------------------------------

# The viewer looks at the workspace from the front left of the table, high enough to see the
# gripper above the fixture: the four depth cameras sit low around the object and cut the arm off.
VIEWER_EYE_WORLD = (0.75, -0.9, 0.8)
VIEWER_TARGET_WORLD = (-0.1, 0.1, 0.22)


def viewer_camera(model: mujoco.MjModel, width: int = 320, height: int = 240,
                  name: str = "viewer", eye_world=VIEWER_EYE_WORLD,
                  target_world=VIEWER_TARGET_WORLD) -> cameras_lib.CameraSpec:
    """A CameraSpec of a free camera at `eye_world` looking at `target_world`.

    Its vertical field of view is the model's free-camera fovy (`model.vis.global_.fovy`), which
    `ColorCamera` renders it with.
    """
    T = cameras_lib.look_at(eye_world, target_world)
    return cameras_lib.CameraSpec(name, T, width=int(width), height=int(height),
                                  fovy_deg=float(model.vis.global_.fovy))


def _free_camera(spec: cameras_lib.CameraSpec) -> mujoco.MjvCamera:
    """The MjvCamera (free) that sees what `spec` sees: looks along -z of T_world_cam."""
    forward = -spec.R_world_cam[:, 2]
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    distance = 1.0
    cam.lookat[:] = spec.position_world + distance * forward
    cam.distance = distance
    cam.azimuth = float(np.degrees(np.arctan2(forward[1], forward[0])))
    cam.elevation = float(np.degrees(np.arcsin(np.clip(forward[2], -1.0, 1.0))))
    return cam


class ColorCamera(_OwnsRenderer):
    """Renders (H, W, 3) uint8 colour images of one camera from a qpos vector.

    The images come from a private MjData set to the given qpos and forwarded, never from the
    simulation's MjData. Needs OpenGL (see the module docstring); the model camera of the same
    name is used if there is one (its fovy), otherwise a free camera at `spec`'s pose with the
    model's free-camera fovy (`viewer_camera`). Use as a context manager or call close().
    """

    def __init__(self, model: mujoco.MjModel, spec: cameras_lib.CameraSpec | None = None):
        self.model = model
        self.spec = viewer_camera(model) if spec is None else spec
        cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, self.spec.name)
        if cam_id < 0 and not np.isclose(self.spec.fovy_deg, model.vis.global_.fovy):
            raise ValueError(f"camera {self.spec.name!r} is not in the model, so it renders as a "
                             f"free camera with the model's fovy {model.vis.global_.fovy} deg, "
                             f"not {self.spec.fovy_deg}; build it with viewer_camera()")
        self._camera = self.spec.name if cam_id >= 0 else _free_camera(self.spec)
        self._data = mujoco.MjData(model)
        self._option = mujoco.MjvOption()
        self._option.sitegroup[:] = 0  # sites are markers, not surfaces
        try:
            self._renderer = mujoco.Renderer(model, height=self.spec.height,
                                             width=self.spec.width)
        except Exception as e:  # the GL error types differ between EGL, OSMesa and GLFW
            raise RuntimeError(f"colour images need OpenGL, and mujoco.Renderer could not "
                               f"create a context. On a headless machine set MUJOCO_GL=egl "
                               f"before mujoco is imported (Debian packages: libegl1 "
                               f"libegl-mesa0 libgl1-mesa-dri libgbm1), or MUJOCO_GL=osmesa "
                               f"with libosmesa6 (original error: {e!r})") from e


    def render(self, qpos: np.ndarray) -> np.ndarray:
        """The image of the scene at joint positions `qpos` (nq,), as (H, W, 3) uint8."""
        if self._renderer is None:
            raise RuntimeError("ColorCamera was closed")
        q = np.asarray(qpos, np.float64)
        if q.shape != (self.model.nq,):
            raise ValueError(f"qpos must have shape ({self.model.nq},), got {q.shape}")
        self._data.qpos[:] = q
        mujoco.mj_forward(self.model, self._data)
        self._renderer.update_scene(self._data, camera=self._camera, scene_option=self._option)
        return np.array(self._renderer.render(), np.uint8)
