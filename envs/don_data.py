"""Rendered views for Dense Object Nets: colour, depth and object mask of the scene cameras.

`render_views` renders the four scene cameras (ndfjax.cameras, at a downscale) of a scene as it
stands: RGB, z-depth and the object's segmentation mask, with the camera and object poses, one
renderer for all three so the images agree pixel for pixel. The training bank
(`make_bank`) renders `n_poses` random poses of each of `n_instances` training-split instances
(`ndfjax.shapes.split_seeds("train", ...)`, never the test split), in the evaluation's pose
distributions taken in turn (upright on the table; arbitrary, held in the air; uniform on SO(3)
just above the table, not settled, since the view only needs a pose, not physics), in the
task's scene (robot at home, fixture in place), so the backgrounds are the test scenes'. Pixel
correspondences between two views of one instance follow from the poses and depth
(`ndfjax.don.correspondence`, computed on the device in the training step).

Instances are rendered in parallel worker processes ("spawn"); each worker builds the mesh and
the scene of its instance (about 0.5 s, mostly the mesh) and renders its views (a few ms each
at 320x240), so 200 instances take a few seconds on 16 cores. Everything is a pure function of
the config: a resumed run renders the same bank again instead of storing gigabytes.
"""

from __future__ import annotations

import multiprocessing
from typing import NamedTuple

import mujoco
import numpy as np

from envs import render, tasks
from envs import scene as scene_lib

POSE_SEED = 1000  # pose draws of the bank (evaluation seeds are 0-3, their own streams)
_POSE_CYCLE = ("upright", "arbitrary", "any")


class Views(NamedTuple):
    """Views of one scene state (V = the cameras), or of several states stacked.

    Attributes:
      rgb: (V, H, W, 3) uint8.
      depth_m: (V, H, W) float32 metric z-depth (far plane where nothing is seen).
      mask: (V, H, W) bool, pixels of the object's visual mesh.
      T_world_cam: (V, 4, 4) camera poses.
      T_world_obj: (V, 4, 4) object pose at each view.
      focal_px: focal length in pixels (all cameras).
    """

    rgb: np.ndarray
    depth_m: np.ndarray
    mask: np.ndarray
    T_world_cam: np.ndarray
    T_world_obj: np.ndarray
    focal_px: float


def render_views(scene: scene_lib.Scene, downscale: int = 2,
                 cams: render.DepthCameras | None = None) -> Views:
    """The scene cameras' colour, depth and object mask at the scene's current state.

    Args:
      scene: a scene with an object (state forwarded here).
      downscale: image downscale of the 640x480 cameras.
      cams: DepthCameras of this scene to reuse ("gl" backend), else one is made and closed.

    Raises:
      RuntimeError: no OpenGL context (colour needs one; set MUJOCO_GL=egl on headless machines).
    """
    if not scene.has_object:
        raise ValueError("render_views needs a scene with an object")
    mujoco.mj_forward(scene.model, scene.data)
    own = cams is None
    if own:
        cams = render.DepthCameras(scene, render.RenderConfig(downscale=downscale))
    try:
        images = cams.render()
        rgb = cams.render_color()
    finally:
        if own:
            cams.close()
    T_obj = scene_lib.get_object_pose(scene)
    return Views(rgb=np.stack(rgb), depth_m=np.stack([im.depth_m for im in images]),
                 mask=np.stack([im.geom_id == scene.object_visual_geom for im in images]),
                 T_world_cam=np.stack([im.camera.T_world_cam for im in images]),
                 T_world_obj=np.tile(T_obj, (len(images), 1, 1)),
                 focal_px=float(images[0].camera.focal_px))


def stack_views(views: list[Views]) -> Views:
    """Views of several states concatenated along the view axis."""
    return Views(*(np.concatenate([getattr(v, f) for v in views]) for f in Views._fields[:-1]),
                 focal_px=views[0].focal_px)


def training_pose(category: str, instance_index: int, pose_index: int, n_poses: int,
                  vertices_obj: np.ndarray) -> np.ndarray:
    """T_world_obj (4, 4) of one bank view: the evaluation's pose sampler in mode
    _POSE_CYCLE[pose_index % 3], on the bank's own seed stream (POSE_SEED)."""
    from envs import evaluation

    spec = evaluation.TrialSpec(index=instance_index * n_poses + pose_index,
                                task=tasks.for_category(category).name,
                                pose_mode=_POSE_CYCLE[pose_index % len(_POSE_CYCLE)],
                                seed=POSE_SEED, instance_seed=-1, mesh_path="")
    return evaluation.sample_start_pose(spec, vertices_obj)


def instance_views(args) -> Views:
    """All bank views of one instance: (category, instance seed, instance index, n_poses,
    downscale) -> Views of n_poses * 4 cameras."""
    category, seed, index, n_poses, downscale = args
    from ndfjax import shapes

    asset = scene_lib.object_asset_from_shape(shapes.sample_params(category, seed))
    scene = scene_lib.build_scene(
        scene_lib.SceneConfig(task=tasks.for_category(category).name), asset)
    out = []
    with render.DepthCameras(scene, render.RenderConfig(downscale=downscale)) as cams:
        for p in range(n_poses):
            scene_lib.reset_to_home(scene, training_pose(category, index, p, n_poses,
                                                         asset.vertices))
            out.append(render_views(scene, downscale, cams))
    return stack_views(out)


def make_bank(cfg, workers: int = 1, progress: bool = True):
    """The training bank of a ndfjax.don.DonTrainConfig, rendered in `workers` processes.

    Returns:
      ndfjax.don.Bank with I = cfg.n_instances, V = 4 * cfg.n_poses.
    """
    from tqdm import tqdm

    from ndfjax import don, shapes

    seeds = shapes.split_seeds("train", cfg.n_instances, start=cfg.instance_start)
    jobs = [(cfg.category, s, i, cfg.n_poses, cfg.downscale) for i, s in enumerate(seeds)]
    bar = tqdm(total=len(jobs), desc="render bank", disable=not progress)
    if workers <= 1:
        views = []
        for j in jobs:
            views.append(instance_views(j))
            bar.update(1)
    else:
        with multiprocessing.get_context("spawn").Pool(min(workers, len(jobs))) as pool:
            views = []
            for v in pool.imap(instance_views, jobs):
                views.append(v)
                bar.update(1)
    bar.close()
    return don.Bank(rgb=np.stack([v.rgb for v in views]),
                    depth_m=np.stack([v.depth_m for v in views]).astype(np.float32),
                    mask=np.stack([v.mask for v in views]),
                    T_world_cam=np.stack([v.T_world_cam for v in views]).astype(np.float32),
                    T_world_obj=np.stack([v.T_world_obj for v in views]).astype(np.float32),
                    focal_px=np.float32(views[0].focal_px))
