"""A PNG grid of procedural instances and their partial point clouds.

    python -m experiments.show_objects [--out results/show_objects.png] [--n 4] [--family v1]
    python -m experiments.show_objects --family rich --category mug --n 64 \
        --out results/show_objects_rich_mug.png

Without --category: one row per category, n instances (test-split seeds) per row; each instance
gets two panels: its mesh (`shapes.mesh`, shaded) and the partial cloud the four cameras see
(`data.camera_hits`, points coloured by camera), both in the object frame with the object upright
at the table centre. With --category: a square grid of n meshes of that category (no clouds),
each drawn to fill its panel (its x, y, z extents in the title).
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
    family: str = "v1"
    category: str | None = None


_ELEV_DEG, _AZIM_DEG = 20.0, -60.0


def _draw_mesh(ax, mesh, light, cull: bool = False):
    """Shaded faces; cull: only the faces turned towards the viewer (a cleaner picture, since
    matplotlib sorts polygons by depth only roughly)."""
    import matplotlib.pyplot as plt
    import numpy as np
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    faces, normals = mesh.faces, mesh.face_normals
    if cull:
        el, az = np.deg2rad(_ELEV_DEG), np.deg2rad(_AZIM_DEG)
        to_viewer = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        keep = normals @ to_viewer > 0
        faces, normals = faces[keep], normals[keep]
    shade = 0.35 + 0.65 * (normals @ light).clip(0.0, 1.0)
    colours = plt.cm.copper(0.3 + 0.6 * shade) if cull else plt.cm.Greys(0.25 + 0.6 * shade)
    ax.add_collection3d(Poly3DCollection(mesh.vertices[faces], facecolors=colours,
                                         edgecolors="none", linewidths=0, antialiased=False))


def _grid(config: ShowConfig) -> str:
    """A square grid of config.n meshes of one category, each filling its panel."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from ndfjax import shapes

    seeds = shapes.split_seeds("test", config.n)
    n_cols = int(np.ceil(np.sqrt(config.n)))
    n_rows = int(np.ceil(config.n / n_cols))
    meshes = [shapes.mesh(shapes.sample_params(config.category, s, family=config.family))
              for s in seeds]
    light = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    fig = plt.figure(figsize=(2.2 * n_cols, 2.3 * n_rows))
    for i, (seed, mesh) in enumerate(zip(seeds, meshes, strict=True)):
        ax = fig.add_subplot(n_rows, n_cols, i + 1, projection="3d")
        _draw_mesh(ax, mesh, light, cull=True)
        ext = mesh.extents * 100
        ax.set_title(f"{seed}: {ext[0]:.1f} x {ext[1]:.1f} x {ext[2]:.1f} cm", fontsize=6)
        centre, half = 0.5 * (mesh.bounds[0] + mesh.bounds[1]), 0.5 * float(mesh.extents.max())
        ax.set_xlim(centre[0] - half, centre[0] + half)
        ax.set_ylim(centre[1] - half, centre[1] + half)
        ax.set_zlim(centre[2] - half, centre[2] + half)
        ax.set_box_aspect((1, 1, 1))
        ax.view_init(elev=_ELEV_DEG, azim=_AZIM_DEG)
        ax.set_axis_off()
    fig.suptitle(f"{config.family} family: {config.n} {config.category} test instances "
                 "(each drawn to fill its panel; x, y, z extents in the titles)")
    fig.tight_layout(rect=(0, 0, 1, 0.98))
    return _save(fig, config.out)


def _save(fig, out: str) -> str:
    import matplotlib.pyplot as plt

    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    tmp = out + ".tmp.png"
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, out)  # no half-written PNG under the final name
    print(f"wrote {out}")
    return out


def main(config: ShowConfig) -> str:
    import jax
    import jax.numpy as jnp
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from ndfjax import cameras, data, raycast, shapes

    if config.n < 1:
        raise ValueError(f"--n must be at least 1, got {config.n}")
    if config.family not in shapes.FAMILIES:
        raise ValueError(f"--family must be one of {shapes.FAMILIES}, got {config.family!r}")
    if config.category is not None:
        if config.category not in shapes.CATEGORIES:
            raise ValueError(f"--category must be one of {shapes.CATEGORIES}, "
                             f"got {config.category!r}")
        return _grid(config)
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
            params = shapes.sample_params(category, seed, family=config.family)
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
            _draw_mesh(ax, mesh, light)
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
    return _save(fig, config.out)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=ShowConfig.out)
    parser.add_argument("--n", type=int, default=ShowConfig.n)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--family", default=ShowConfig.family, help="shape family: v1 or rich")
    parser.add_argument("--category", default=None,
                        help="one category: a grid of --n meshes (no clouds)")
    a = parser.parse_args()
    main(ShowConfig(out=a.out, n=a.n, seed=a.seed, family=a.family, category=a.category))
