"""A PNG grid of procedural instances and their partial point clouds.

    python -m experiments.show_objects [--out results/show_objects.png] [--n 4]

One row per category, n instances (test-split seeds) per row; each instance gets two panels: its
mesh (`shapes.mesh`, shaded) and the partial cloud the four cameras see (`data.camera_hits`,
points coloured by camera), both in the object frame with the object upright at the table centre.
"""

from __future__ import annotations

import argparse
import dataclasses
import os

_CAM_COLOURS = ("tab:red", "tab:green", "tab:blue", "tab:orange")


@dataclasses.dataclass(frozen=True)
class ShowConfig:
    out: str = "results/show_objects.png"
    n: int = 4
    points_per_cam: int = 400
    seed: int = 0


def main(config: ShowConfig) -> str:
    import jax
    import jax.numpy as jnp
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    from ndfjax import cameras, data, raycast, shapes

    if config.n < 1:
        raise ValueError(f"--n must be at least 1, got {config.n}")
    rig = raycast.stack_cameras(cameras.default_cameras())
    cloud_cfg = data.CloudConfig()
    hits = jax.jit(
        jax.vmap(
            lambda k, p, T, c: data.camera_hits(k, p, T, c, cloud_cfg, data.default_shape_fns()),
            in_axes=(0, None, None, 0),
        )
    )
    seeds = shapes.split_seeds("test", config.n)
    n_rows, n_cols = len(shapes.CATEGORIES), 2 * config.n
    fig = plt.figure(figsize=(2.6 * n_cols, 2.8 * n_rows))
    rng = np.random.default_rng(config.seed)
    light = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    for row, category in enumerate(shapes.CATEGORIES):
        for i, seed in enumerate(seeds):
            params = shapes.sample_params(category, seed)
            mesh = shapes.mesh(params)
            T_world_obj = jnp.eye(4)
            keys = jax.random.split(jax.random.key(config.seed * 1000 + row * 100 + i), 4)
            points, valid = hits(
                keys, jax.tree_util.tree_map(jnp.asarray, params), T_world_obj, rig
            )
            points, valid = np.asarray(points), np.asarray(valid)
            lo, hi = (np.asarray(x) for x in shapes.bounding_box(params))
            centre, half = 0.5 * (lo + hi), 0.5 * np.max(hi - lo)

            ax = fig.add_subplot(n_rows, n_cols, row * n_cols + 2 * i + 1, projection="3d")
            tris = mesh.vertices[mesh.faces]
            shade = 0.35 + 0.65 * np.clip(mesh.face_normals @ light, 0.0, 1.0)
            ax.add_collection3d(
                Poly3DCollection(
                    tris,
                    facecolors=plt.cm.Greys(0.25 + 0.6 * shade),
                    edgecolors="none",
                    linewidths=0,
                )
            )
            ax.set_title(f"{category} {seed}\n{len(mesh.faces)} faces", fontsize=7)

            ax2 = fig.add_subplot(n_rows, n_cols, row * n_cols + 2 * i + 2, projection="3d")
            n_total = 0
            for c in range(points.shape[0]):
                idx = np.flatnonzero(valid[c])
                n_total += idx.size
                idx = (
                    rng.choice(idx, size=min(idx.size, config.points_per_cam), replace=False)
                    if idx.size
                    else idx
                )
                ax2.scatter(*points[c, idx].T, s=0.6, c=_CAM_COLOURS[c % 4], depthshade=False)
            ax2.set_title(f"partial cloud, {n_total} hits\n(colour = camera)", fontsize=7)
            for a in (ax, ax2):
                a.set_xlim(centre[0] - half, centre[0] + half)
                a.set_ylim(centre[1] - half, centre[1] + half)
                a.set_zlim(centre[2] - half, centre[2] + half)
                a.set_box_aspect((1, 1, 1))
                a.view_init(elev=20, azim=-60)
                a.tick_params(labelsize=4)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(config.out)), exist_ok=True)
    fig.savefig(config.out, dpi=110)
    plt.close(fig)
    print(f"wrote {config.out}")
    return config.out


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=ShowConfig.out)
    parser.add_argument("--n", type=int, default=ShowConfig.n)
    parser.add_argument("--seed", type=int, default=0)
    a = parser.parse_args()
    main(ShowConfig(out=a.out, n=a.n, seed=a.seed))
