"""Throughput of the on-the-fly training data pipeline (`data.make_batch`).

    python -m experiments.bench_data [--batch-sizes 16 64] [--iters 10] [--bank 30] [--json PATH]

Builds a bank of procedural instances (all categories, train seeds), jits `make_batch` with the
default `SampleConfig` (1000 points, 1500 queries, 4 cameras, upright poses unless `--pose-mode`),
and reports the compile time (first call) apart from the steady-state samples per second, on the
default JAX device (CPU with JAX_PLATFORMS=cpu, else the GPU).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time


@dataclasses.dataclass(frozen=True)
class BenchConfig:
    batch_sizes: tuple[int, ...] = (16, 64)
    iters: int = 10
    bank_per_category: int = 10
    pose_mode: str = "upright"
    n_rays_per_cam: int = 2048
    json_path: str | None = None


def main(config: BenchConfig) -> dict:
    import jax
    import numpy as np

    from ndfjax import data, shapes

    device = jax.devices()[0]
    params = [
        shapes.sample_params(c, s)
        for c in shapes.CATEGORIES
        for s in shapes.split_seeds("train", config.bank_per_category)
    ]
    bank = jax.tree_util.tree_map(jax.numpy.asarray, shapes.stack_params(params))
    cfg = data.SampleConfig(
        pose_mode=config.pose_mode, cloud=data.CloudConfig(n_rays_per_cam=config.n_rays_per_cam)
    )
    make_batch = jax.jit(data.make_batch, static_argnames=("cfg", "batch_size"))
    results = {
        "device": str(device),
        "device_kind": device.device_kind,
        "platform": device.platform,
        "jax": jax.__version__,
        "n_points": cfg.cloud.n_points,
        "n_query": cfg.n_query,
        "n_cams": cfg.n_cams_max,
        "n_rays_per_cam": cfg.cloud.n_rays_per_cam,
        "pose_mode": cfg.pose_mode,
        "bank_size": len(params),
        "runs": [],
    }
    print(f"device: {device} ({device.device_kind}), jax {jax.__version__}")
    for batch_size in config.batch_sizes:
        key = jax.random.key(0)
        t0 = time.perf_counter()
        batch = make_batch(key, bank, cfg, batch_size)
        jax.block_until_ready(batch)
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        batches = []
        for i in range(config.iters):
            batches.append(make_batch(jax.random.fold_in(key, i + 1), bank, cfg, batch_size))
        jax.block_until_ready(batches)
        run_s = time.perf_counter() - t0
        rate = batch_size * config.iters / run_s
        valid = np.concatenate([np.asarray(b.valid) for b in batches])
        category = np.concatenate([np.asarray(b.category) for b in batches])
        occ = np.concatenate([np.asarray(b.occ) for b in batches])  # (iters * B, Q)
        inside = {
            name: float(np.mean(occ[category == c])) if np.any(category == c) else None
            for c, name in enumerate(shapes.CATEGORIES)
        }
        run = {
            "batch_size": batch_size,
            "compile_plus_first_s": compile_s,
            "iters": config.iters,
            "seconds": run_s,
            "samples_per_s": rate,
            "valid_fraction": float(np.mean(valid)),
            "inside_fraction_per_category": inside,
        }
        results["runs"].append(run)
        print(
            f"batch {batch_size:4d}: compile+first {compile_s:7.2f} s, {rate:9.1f} samples/s "
            f"({config.iters} batches in {run_s:.2f} s), valid {run['valid_fraction']:.3f}, inside "
            + ", ".join(f"{k} {v:.3f}" for k, v in inside.items() if v is not None)
        )
    if config.json_path:
        os.makedirs(os.path.dirname(os.path.abspath(config.json_path)), exist_ok=True)
        with open(config.json_path, "w") as f:
            json.dump(results, f, indent=2)
        print(f"wrote {config.json_path}")
    return results


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[16, 64])
    parser.add_argument("--iters", type=int, default=10)
    parser.add_argument("--bank", type=int, default=10, help="instances per category")
    parser.add_argument("--pose-mode", default="upright", choices=["upright", "arbitrary", "mixed"])
    parser.add_argument("--rays-per-cam", type=int, default=2048)
    parser.add_argument("--json", dest="json_path", default=None)
    a = parser.parse_args()
    main(
        BenchConfig(
            batch_sizes=tuple(a.batch_sizes),
            iters=a.iters,
            bank_per_category=a.bank,
            pose_mode=a.pose_mode,
            n_rays_per_cam=a.rays_per_cam,
            json_path=a.json_path,
        )
    )
