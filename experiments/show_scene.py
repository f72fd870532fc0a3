"""Render each task scene (robot at home, one shapes.py instance upright at the table centre) from
one camera in RGB, to results/scene_<task>.png; with --bench also time scene building, the four
depth+segmentation renders (GL and ray casting) and mj_step, to results/scene_bench.json.

  MUJOCO_GL=egl python -m experiments.show_scene [--camera cam0] [--seed 0] [--out results]
      [--bench]

For a one-core step rate run it under `taskset -c 0`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import time

import matplotlib.pyplot as plt
import mujoco
import numpy as np

from envs import render as render_lib
from envs import scene as scene_lib
from envs import tasks as tasks_lib
from ndfjax import shapes


@dataclasses.dataclass(frozen=True)
class ShowSceneConfig:
    """Attributes: camera name, shape seed, output folder, tasks to render, image size."""

    camera: str = "cam0"
    seed: int = 0
    out_dir: str = "results"
    tasks: tuple[str, ...] = tasks_lib.PAPER_TASKS
    width: int = 640
    height: int = 480
    bench: bool = False
    bench_repeats: int = 5
    bench_steps: int = 5000


def render_rgb(scene: scene_lib.Scene, camera: str, width: int, height: int) -> np.ndarray:
    """(H, W, 3) uint8 RGB image of the scene from a named camera."""
    with mujoco.Renderer(scene.model, height=height, width=width) as renderer:
        renderer.update_scene(scene.data, camera=camera)
        return renderer.render().copy()


def main(cfg: ShowSceneConfig) -> list[pathlib.Path]:
    out = pathlib.Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for task in cfg.tasks:
        category = tasks_lib.get(task).category
        asset = scene_lib.object_asset_from_shape(shapes.sample_params(category, cfg.seed))
        sc = scene_lib.build_scene(scene_lib.SceneConfig(task=task), asset)
        rgb = render_rgb(sc, cfg.camera, cfg.width, cfg.height)
        path = out / f"scene_{task}.png"
        plt.imsave(path, rgb)
        print(f"{task}: object mass {sc.object_mass_kg:.3f} kg -> {path}")
        paths.append(path)
    if cfg.bench:
        result = benchmark(cfg)
        (out / "scene_bench.json").write_text(json.dumps(result, indent=2))
        for k, v in result.items():
            print(f"{k}: {v}")
    return paths


def _median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def benchmark(cfg: ShowSceneConfig) -> dict:
    """Median wall times (s) of building, rendering and stepping the mug scene, and steps/s."""
    asset = scene_lib.object_asset_from_shape(shapes.sample_params("mug", cfg.seed))
    scene_cfg = scene_lib.SceneConfig(task="mug")
    result = {"build_scene_s": _median_time(lambda: scene_lib.build_scene(scene_cfg, asset),
                                            cfg.bench_repeats)}
    sc = scene_lib.build_scene(scene_cfg, asset)
    with render_lib.DepthCameras(sc) as cams:
        cams.render()  # first call sets up GL buffers
        result["render_4cams_depth_seg_gl_s"] = _median_time(cams.render, cfg.bench_repeats)
        rng = np.random.default_rng(0)
        result["object_cloud_gl_s"] = _median_time(lambda: render_lib.object_cloud(cams, rng),
                                                   cfg.bench_repeats)
    rays = render_lib.DepthCameras(sc, render_lib.RenderConfig(backend="raycast"))
    result["render_4cams_raycast_s"] = _median_time(rays.render, 1)
    scene_lib.hold_object(sc, False)
    for _ in range(200):  # let the released mug settle on the table
        mujoco.mj_step(sc.model, sc.data)
    t0 = time.perf_counter()
    for _ in range(cfg.bench_steps):
        mujoco.mj_step(sc.model, sc.data)
    rate = cfg.bench_steps / (time.perf_counter() - t0)
    result["mj_step_per_s_mug_resting"] = rate
    result["realtime_factor"] = rate * sc.model.opt.timestep
    result["ncon"] = int(sc.data.ncon)
    return result


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--camera", default=ShowSceneConfig.camera)
    parser.add_argument("--seed", type=int, default=ShowSceneConfig.seed)
    parser.add_argument("--out", default=ShowSceneConfig.out_dir)
    parser.add_argument("--bench", action="store_true", help="also time build/render/step")
    args = parser.parse_args()
    main(ShowSceneConfig(camera=args.camera, seed=args.seed, out_dir=args.out, bench=args.bench))
