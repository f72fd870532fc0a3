"""The Dense Object Nets baseline policy, as the NDF paper describes it: keypoints + registration.

Demonstrations (`task_targets`): each demo file records its procedural instance (its
ShapeParams) and start pose, so the demo scene is rebuilt and rendered by the scene cameras
(`envs.don_data.render_views`, the training downscale). Semantic keypoints come from the
instance's known geometry (`semantic_keypoints`, from `ndfjax.shapes.semantic_frames`: rim,
handle, base, neck, body points). A keypoint may lie off the surface (the handle hole's centre)
or be hidden, so each is snapped to the nearest object point the cameras see (within
SNAP_MAX_M; farther ones are dropped for that demo); its descriptor is that pixel's descriptor
and its 3D position that pixel's back-projected point.

Test time (`solve_trial`): descriptors of the four test views; for each demo and keypoint, the
object pixel (segmentation mask) of all views whose descriptor is nearest to the keypoint's demo
descriptor, lifted to 3D with its depth. Kabsch (`ndfjax.don.kabsch`) gives the rigid transform
T from the demo's keypoints to the detected ones (at least MIN_KEYPOINTS). T carries the
demonstration to the test object: T_world_tcp_grasp = T @ demo grasp, and the object motion
T_rel = demo T_place_rel @ inv(T) (it moves the test object to where T maps the demo object's
start, i.e. to the demo's place pose). Each of the K demos gives one candidate, and its
registration RMS residual (metres) is both its grasp and its place energy, so the evaluation's
selection and execution rank and use them exactly as it does NDF's (`EpisodeInputs`).
"""

from __future__ import annotations

import functools
import pathlib
from typing import Any, NamedTuple

import numpy as np

from envs import don_data
from envs import scene as scene_lib
from envs.timing import Stopwatch
from ndfjax import cameras as cameras_lib
from ndfjax import shapes

SNAP_MAX_M = 0.02  # a keypoint farther than this from every seen object point is not used
MIN_KEYPOINTS = 3  # Kabsch needs three non-collinear points


class DonTargets(NamedTuple):
    """What the DON policy keeps of K demonstrations of one task (P keypoints each).

    Attributes:
      params, net_cfg: the category's network (ndfjax.don).
      downscale: the image downscale the network was trained at.
      names: (P,) keypoint names.
      points_world: (K, P, 3) snapped keypoints in the demo's world frame (demo start), metres.
      desc: (K, P, D) their descriptors.
      ok: (K, P) bool, keypoints that snapped (SNAP_MAX_M).
      T_world_tcp_grasp: (K, 4, 4) demonstrated grasps.
      T_place_rel: (K, 4, 4) demonstrated object motions start -> place.
    """

    params: Any
    net_cfg: Any
    downscale: int
    names: tuple[str, ...]
    points_world: np.ndarray
    desc: np.ndarray
    ok: np.ndarray
    T_world_tcp_grasp: np.ndarray
    T_place_rel: np.ndarray


def semantic_keypoints(params: shapes.ShapeParams, task: str | None = None
                       ) -> tuple[tuple[str, ...], np.ndarray]:
    """(names, (P, 3) object-frame points) of an instance: its task's `keypoints`
    (envs/tasks/keypoints.py: rim, handle, floor, neck, body and base points).

    Args:
      params: the instance.
      task: the task whose keypoints to use (None: the first registered task of the instance's
        category; tasks of one category share their keypoints).
    """
    from envs import tasks

    if task is None:
        cat = shapes.category_name(params)
        task = next((t for t in tasks.TASKS.values() if t.category == cat), None)
        if task is None:
            raise ValueError(f"no registered task has objects of category {cat!r}")
    return tasks.get(task).keypoints(params)


def object_pixels(views: don_data.Views) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
    """World points (N, 3) of every object pixel of the views, and their (view, row, col)."""
    pts, idx = [], []
    _, h, w = views.depth_m.shape
    for v in range(views.depth_m.shape[0]):
        rows, cols = np.nonzero(views.mask[v])
        cam = cameras_lib.CameraSpec(f"view{v}", views.T_world_cam[v].astype(np.float64),
                                     width=w, height=h)
        if not np.isclose(cam.focal_px, views.focal_px, rtol=1e-4):
            raise ValueError(f"view {v}: focal length {views.focal_px} px is not the scene "
                             f"cameras' ({cam.focal_px} px at {w}x{h})")
        d = cameras_lib.pixel_directions_cam(cam, np.stack([cols, rows], -1))
        p_cam = d * views.depth_m[v][rows, cols][:, None]
        pts.append(p_cam @ cam.R_world_cam.T + cam.position_world)
        idx.append(np.stack([np.full_like(rows, v), rows, cols], -1))
    ix = np.concatenate(idx) if idx else np.zeros((0, 3), int)
    return np.concatenate(pts) if pts else np.zeros((0, 3)), (ix[:, 0], ix[:, 1], ix[:, 2])


@functools.lru_cache(maxsize=8)
def _descriptor_fn(net_cfg):
    import jax

    from ndfjax import don

    def run(params, rgb, depth_m):
        images = jax.vmap(lambda c, d: don.network_input(c, d, net_cfg))(rgb, depth_m)
        return jax.vmap(lambda im: don.descriptors(params, net_cfg, im))(images)

    return jax.jit(run)


def view_descriptors(params, net_cfg, views: don_data.Views) -> np.ndarray:
    """(V, H, W, D) descriptors of the views."""
    return np.asarray(_descriptor_fn(net_cfg)(params, views.rgb, views.depth_m))


SHIPPED_DIR = pathlib.Path(__file__).resolve().parent.parent / "ndfjax" / "weights" / "don"


def load_weights(root: str | pathlib.Path, category: str):
    """(params, DonTrainConfig) of a category's DON network.

    `root` is a training run or checkpoint folder of that category, or a folder holding one per
    category (<root>/<category>[/ckpt]); "" is the shipped networks (SHIPPED_DIR).

    Raises:
      ValueError: no checkpoint found (listing where it looked), or one of another category.
    """
    from ndfjax import don

    if not str(root):
        root = SHIPPED_DIR
        if not (root / category / "state.json").is_file():
            raise ValueError(f"no shipped DON weights for {category!r} in {root}: pass "
                             "--don-weights DIR (a run of python -m experiments.train_don, or a "
                             "folder of one run per category)")
    root = pathlib.Path(root)
    tried = [root / category / "ckpt", root / category, root / "ckpt", root]
    for folder in tried:
        if (folder / "state.json").is_file():
            state, cfg = don.load_checkpoint(folder, params_only=True)
            if cfg.category != category:
                raise ValueError(f"{folder} holds DON weights of {cfg.category!r}, not "
                                 f"{category!r}; one network per category")
            return state.params, cfg
    raise ValueError(f"no DON checkpoint for {category!r}: looked for state.json in "
                     f"{[str(t) for t in tried]}")


def demo_keypoints(demo, params, net_cfg, downscale: int, task: str):
    """(names, points_world (P, 3), desc (P, D), ok (P,)) of one demonstration (see module)."""
    asset = scene_lib.object_asset_from_shape(demo.params)
    scene = scene_lib.build_scene(scene_lib.SceneConfig(task=task), asset)
    scene_lib.reset_to_home(scene, demo.T_world_obj_start)
    views = don_data.render_views(scene, downscale)
    desc = view_descriptors(params, net_cfg, views)
    names, kp_obj = semantic_keypoints(demo.params, task)
    kp_world = kp_obj @ demo.T_world_obj_start[:3, :3].T + demo.T_world_obj_start[:3, 3]
    pts, (v, r, c) = object_pixels(views)
    if len(pts) == 0:
        raise ValueError(f"demo of instance {demo.seed}: the cameras see none of the object")
    d2 = np.sum((kp_world[:, None] - pts[None]) ** 2, -1)  # (P, N)
    near = np.argmin(d2, axis=1)
    ok = np.sqrt(d2[np.arange(len(near)), near]) < SNAP_MAX_M
    return names, pts[near], desc[v[near], r[near], c[near]], ok


def task_targets(task: str, demos_dir: str, weights: str):
    """(DonTargets, T_world_fixture) of a task's demo folder (default demos/<task>) with the
    category's DON weights; the second mirrors envs.evaluation.task_targets."""
    from envs import demo_file, evaluation, tasks

    params, cfg = load_weights(weights, tasks.get(task).category)
    demos = demo_file.load_demos(evaluation.demos_folder(task, demos_dir), task)
    per = [demo_keypoints(d, params, cfg.net, cfg.downscale, task) for d in demos]
    targets = DonTargets(
        params=params, net_cfg=cfg.net, downscale=cfg.downscale, names=per[0][0],
        points_world=np.stack([p[1] for p in per]), desc=np.stack([p[2] for p in per]),
        ok=np.stack([p[3] for p in per]),
        T_world_tcp_grasp=np.stack([np.asarray(d.T_world_tcp_grasp, np.float64) for d in demos]),
        T_place_rel=np.stack([np.asarray(d.T_place_rel, np.float64) for d in demos]))
    scene = scene_lib.build_scene(scene_lib.SceneConfig(task=task))
    return targets, tasks.T_world_fixture(scene, task)


def solve_trial(targets: DonTargets, views: don_data.Views) -> dict | None:
    """One candidate per demonstration for a test observation (see the module docstring).

    Returns:
      {"T_world_tcp_grasp" (K, 4, 4), "grasp_energy" (K,), "T_rel" (K, 4, 4),
       "place_energy" (K,), "T_test_demo" (K, 4, 4)}; energies are registration RMS residuals
      in metres (inf where fewer than MIN_KEYPOINTS keypoints were usable). None when the views
      show no object pixel.
    """
    from ndfjax import don

    pts, (v, r, c) = object_pixels(views)
    if len(pts) == 0:
        return None
    desc = view_descriptors(targets.params, targets.net_cfg, views)[v, r, c]  # (N, D)
    k, p, d = targets.desc.shape
    q = targets.desc.reshape(-1, d)
    dist2 = (np.sum(q * q, 1)[:, None] - 2.0 * q @ desc.T + np.sum(desc * desc, 1)[None])
    found = pts[np.argmin(dist2, axis=1)].reshape(k, p, 3)  # (K, P, 3) detected keypoints
    T_all = np.tile(np.eye(4), (k, 1, 1))
    energy = np.full(k, np.inf)
    for i in range(k):
        ok = targets.ok[i]
        if ok.sum() >= MIN_KEYPOINTS:
            T_all[i], energy[i] = don.kabsch(targets.points_world[i, ok], found[i, ok])
    grasp = T_all @ targets.T_world_tcp_grasp
    T_rel = targets.T_place_rel @ np.linalg.inv(T_all)
    return {"T_world_tcp_grasp": grasp, "grasp_energy": energy, "T_rel": T_rel,
            "place_energy": energy.copy(), "T_test_demo": T_all}


def solve_phase(observations: list[dict], targets: DonTargets) -> list[dict | None]:
    """The evaluation's phase 2 for DON: `solve_trial` of every observation with views (None
    for the others), each with its "solve_s"."""
    from tqdm import tqdm

    out: list[dict | None] = []
    for o in tqdm(observations, desc="solve (don)"):
        views = o.get("views")
        if o["cloud"] is None or views is None:
            out.append(None)
            continue
        watch = Stopwatch()
        sol = solve_trial(targets, views)
        if sol is not None:
            sol["solve_s"] = watch.elapsed()
        out.append(sol)
    return out
