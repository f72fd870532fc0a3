"""A synthetic episode: a plausible fake pick-and-place (a sphere on the table) written through
`EpisodeWriter`, for the tests, the `--demo` mode of `experiments.render_episode` and log-size
measurements (docs/LOGGING.md). Nothing here is used when a real episode is logged.
"""

from __future__ import annotations

import os
import pathlib
from collections.abc import Sequence

import numpy as np

from envs.episode_schemas import STAGES, quat_xyzw_to_mat
from envs.episode_writer import Box, Cylinder, EpisodeWriter, TrajectorySample
from ndfjax import se3
from ndfjax.cameras import CameraSpec


def _synthetic_depth(cam: CameraSpec, sphere_center: np.ndarray, radius: float) -> np.ndarray:
    """Z-depth of a 1.2 x 1.6 m table top (z = 0) and a sphere, far plane elsewhere."""
    from ndfjax.cameras import pixel_directions_cam

    rows, cols = np.mgrid[0:cam.height, 0:cam.width]
    d_cam = pixel_directions_cam(cam, np.stack([cols, rows], axis=-1))  # (H, W, 3), d_z = -1
    d_world = d_cam @ cam.R_world_cam.T
    o = cam.position_world
    depth = np.full((cam.height, cam.width), cam.far_m)
    with np.errstate(divide="ignore", invalid="ignore"):
        s_table = -o[2] / d_world[..., 2]  # ray parameter = z-depth since d_z(cam) = -1
    hit = o + s_table[..., None] * d_world
    on_table = (s_table > 0) & (np.abs(hit[..., 0]) < 0.6) & (np.abs(hit[..., 1]) < 0.8)
    depth = np.where(on_table, s_table, depth)
    oc = o - sphere_center
    a = np.einsum("hwi,hwi->hw", d_world, d_world)
    b = 2.0 * d_world @ oc
    c = oc @ oc - radius**2
    disc = b * b - 4 * a * c
    s_sph = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2 * a)
    depth = np.where((disc > 0) & (s_sph > 0), np.minimum(depth, s_sph), depth)
    return depth.astype(np.float32)


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return quat_xyzw_to_mat(q)


def write_synthetic_episode(path: str | os.PathLike, *, seed: int = 0, n_cameras: int = 4,
                            image_wh: tuple[int, int] = (64, 48), n_cloud: int = 300,
                            n_starts: int = 5, n_query: int = 50, n_iters: int = 40,
                            record_every: int = 10, duration_s: float = 1.0, rate_hz: float = 50.0,
                            rgb_wh: tuple[int, int] = (80, 60), rgb_hz: float = 5.0,
                            compression: str = "lz4", chunk_size: int = 1 << 20) -> pathlib.Path:
    """Writes a plausible fake episode (a sphere on the table) through EpisodeWriter.

    Nothing here is physics; it exercises every logging call with the shapes of a real episode.
    As in a real episode with candidate selection, the executed start of each stage is not the
    lowest-energy one (it is the second lowest: `outcome grasp_index / place_index`). Colour
    frames (`rgb_wh`, `rgb_hz`; rgb_hz=0: none) show a disc that moves with the object. Realistic
    size: image_wh=(640, 480), n_cloud=1000, n_starts=10, n_query=500, duration_s=5, rate_hz=50.

    Returns:
      The final path.
    """
    from ndfjax.cameras import default_cameras

    rng = np.random.default_rng(seed)
    radius = 0.05
    center = np.array([0.02, -0.03, radius])
    cams = [CameraSpec(c.name, c.T_world_cam, width=image_wh[0], height=image_wh[1])
            for c in default_cameras()[:n_cameras]]
    dirs = rng.normal(size=(n_cloud, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    dirs[:, 2] = np.abs(dirs[:, 2])  # the visible upper half
    cloud = center + radius * dirs
    T_world_obj0 = np.eye(4)
    T_world_obj0[:3, 3] = center - np.array([0.0, 0.0, radius])
    joint_names = [f"joint{i + 1}" for i in range(7)]
    meta = {"object_category": "mug", "object_params": {"scale": 0.25, "radius": radius},
            "synthetic": True}
    with EpisodeWriter(path, task="mug_on_rack", seed=seed, metadata=meta,
                       compression=compression, chunk_size=chunk_size) as w:
        w.log_scene([
            Box("table", _translate([0.0, 0.0, -0.01]), (0.6, 0.8, 0.01)),
            Cylinder("rack_pole", _translate([0.25, 0.2, 0.19]), 0.025, 0.19),
            Cylinder("rack_peg", _peg_pose(), 0.01, 0.075, capsule=True)])
        for cam in cams:
            w.log_depth(cam, _synthetic_depth(cam, center, radius), t=0.0)
        w.log_cloud("/cloud/object", cloud, t=0.0)
        executed: dict[str, int] = {}
        for k, stage in enumerate(STAGES):
            target = center + rng.normal(scale=0.03, size=(n_query, 3))
            target[:, 2] += 0.06 * (k + 1)
            offsets = rng.normal(scale=0.08, size=(n_starts, 1, 3))
            init = np.stack([(target - target.mean(0)) @ _random_rotation(rng).T
                             + target.mean(0) for _ in range(n_starts)]) + offsets
            shrink = np.exp(-np.linspace(0, 4, n_iters))[None, :]  # (1, n_iters)
            e0 = rng.uniform(0.5, 1.5, size=(n_starts, 1))
            e_inf = rng.uniform(0.02, 0.3, size=(n_starts, 1))
            traj = e_inf + (e0 - e_inf) * shrink + 0.01 * rng.normal(size=(n_starts, n_iters))
            final_mix = np.clip(1.0 - e_inf[:, :, None] * 3, 0.0, 1.0)  # good starts end close
            final = final_mix * target[None] + (1.0 - final_mix) * init
            best = int(np.argmin(traj[:, -1]))
            executed[stage] = int(np.argsort(traj[:, -1])[min(1, n_starts - 1)])
            iters = list(range(0, n_iters, record_every))
            iter_best = np.stack([init[best] + (final[best] - init[best]) * (1 - shrink[0, i])
                                  for i in iters])
            w.log_query_points(stage, target, final, traj[:, -1], starts_init=init,
                               energy_traj=traj, iter_best=iter_best, iter_index=iters, t=0.0)
            T = np.eye(4)
            T[:3, :3] = se3.rot_z(0.3 + k)
            T[:3, 3] = final[executed[stage]].mean(0)
            w.log_pose(stage, T, t=0.0)
        n_t = int(round(duration_s * rate_hz))
        samples = []
        for i in range(n_t):
            t = i / rate_hz
            q = 0.4 * np.sin(2 * np.pi * 0.3 * t + np.arange(7))
            fingers = np.full(2, 0.04 * (i < n_t // 2))
            T_obj = T_world_obj0.copy()
            T_obj[2, 3] += 0.1 * max(0.0, t - 0.5 * duration_s)
            T_tcp = T_obj.copy()
            T_tcp[2, 3] += 0.12
            samples.append(TrajectorySample(t, q, fingers, T_obj, T_tcp))
        w.log_trajectory(samples, joint_names=joint_names, finger_names=["finger_l", "finger_r"])
        _log_synthetic_playback(w, samples, rgb_wh, rgb_hz)
        w.log_outcome({"grasp_success": True, "place_success_teleport": True,
                       "place_success_physical": False,
                       "failure_reason": "object slipped off the peg",
                       "grasp_index": executed["grasp"], "place_index": executed["place"],
                       "timings": {"perception": 0.8, "optimisation": 12.5},
                       "metadata": {"note": "synthetic episode"}})
    return pathlib.Path(path)


def _log_synthetic_playback(w: EpisodeWriter, samples: list[TrajectorySample],
                            rgb_wh: tuple[int, int], rgb_hz: float) -> None:
    """A hand box following the TCP (/robot/links, /robot/tf), events and colour frames."""
    w.log_body_geometry({"hand": [Box("hand", np.eye(4), (0.03, 0.1, 0.03), (0.8, 0.8, 0.8))]})
    for s in samples:
        w.log_body_poses(["hand"], s.T_world_tcp[None], s.t)
    t_grasp = samples[len(samples) // 2].t
    w.log_event("grasp", t_grasp)
    w.log_event("final", samples[-1].t)
    if rgb_hz <= 0:
        return
    spec = CameraSpec("viewer", _translate([0.0, -1.0, 0.5]), width=rgb_wh[0], height=rgb_wh[1])
    cols, rows = np.meshgrid(np.arange(rgb_wh[0]), np.arange(rgb_wh[1]))
    times = sorted({*np.arange(0.0, samples[-1].t, 1.0 / rgb_hz), t_grasp, samples[-1].t})
    for t in times:
        s = min(samples, key=lambda x: abs(x.t - t))
        img = np.zeros((rgb_wh[1], rgb_wh[0], 3), np.uint8)
        img[rows > rgb_wh[1] // 2] = (150, 110, 70)  # table
        cx = 0.5 * rgb_wh[0] + 200.0 * s.T_world_obj[0, 3]
        cy = 0.6 * rgb_wh[1] - 200.0 * s.T_world_obj[2, 3]
        img[(cols - cx) ** 2 + (rows - cy) ** 2 < (0.08 * rgb_wh[0]) ** 2] = (200, 30, 30)
        w.log_rgb(spec, img, t, image_format="png")


def _translate(p: Sequence[float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = p
    return T


def _peg_pose() -> np.ndarray:
    """A peg tilted 50 degrees above horizontal (about world y), as on the reference rack."""
    tilt = np.deg2rad(90.0 - 50.0)
    c, s = np.cos(tilt), np.sin(tilt)
    T = _translate([0.25 - 0.075 * s, 0.2, 0.3 + 0.075 * c])
    T[:3, :3] = np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])
    return T
