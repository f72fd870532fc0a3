"""How good is the network's own shape? Chamfer distance of reconstructions from partial clouds.

    python -m experiments.reconstruction_stats [--seed 1] [--n 25] [--weights DIR] [--out results]

For each category and pose ("upright" on the table; "arbitrary": uniform SO(3) in the air, the
training data's rotated mode) `--n` test-split procedural instances (seed s: the block starting
at s * 10007, as the evaluation's) are posed (`ndfjax.data.sample_pose`), seen as a partial cloud
by the four scene cameras (`ndfjax.data.partial_cloud`, 1000 points, ray-cast on the exact
shape), and reconstructed from that cloud alone (`ndfjax.reconstruct.reconstruct`, shipped
weights). The true mesh (`ndfjax.shapes.mesh` at the true pose) is used only to score:
5000 area-uniform surface points each, Chamfer in millimetres (accuracy: reconstruction -> true,
completeness: true -> reconstruction). Beside it, the completeness of the observed cloud itself
(true surface -> nearest observed point): what the network adds over the raw observation. Also
the number of collision boxes (`reconstruct.box_pieces`) and the time per reconstruction.

Writes results/reconstruction_stats.json, .md and reconstruction_examples.png (one instance per
category: true surface, observed cloud, reconstruction). Seed 0 is for development (the
settings were looked at on seed 0 only); report seed 1.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

import ndfjax
from envs.eval_results import write_atomic
from envs.timing import Stopwatch
from ndfjax import data, occnet, reconstruct, shapes

POSES = ("upright", "arbitrary")
N_SURFACE = 5000


def _handle_mask(p, pts_obj: np.ndarray) -> np.ndarray:
    """Surface points of a mug's handle: outside the body's largest radius (+1 mm)."""
    if not float(p.has_handle):
        return np.zeros(len(pts_obj), bool)
    r_body = float(np.asarray(p.profile)[: int(p.n_vertices), 0].max())
    return np.hypot(pts_obj[:, 0], pts_obj[:, 1]) > r_body + 1e-3


def one_instance(params_net, net_cfg, category: str, inst_seed: int, pose: str, key,
                 cfg: reconstruct.ReconConfig, levels) -> list[dict]:
    """Reconstruct one posed instance from its partial cloud (one grid, a surface per level);
    score each against the true mesh. One row per level."""
    p = shapes.sample_params(category, inst_seed)
    k_pose, k_cloud = jax.random.split(key)
    T = np.asarray(data.sample_pose(k_pose, p, pose), np.float64)
    cloud, n_valid = data.partial_cloud(k_cloud, p, T)
    cloud = np.asarray(cloud, np.float64)
    mesh = shapes.mesh(p)
    pts_obj = reconstruct.surface_points(mesh.vertices, mesh.faces, N_SURFACE, seed=inst_seed)
    handle = _handle_mask(p, pts_obj)
    true_pts = pts_obj @ T[:3, :3].T + T[:3, 3]
    base = {"category": category, "instance_seed": int(inst_seed), "pose": pose,
            "n_visible": int(n_valid),
            "cloud_completeness": float(reconstruct.nearest_distances(true_pts, cloud).mean()
                                        * 1e3)}
    if int(n_valid) < net_cfg.k:
        return [{**base, "level": lv, "error": f"only {int(n_valid)} points visible"}
                for lv in levels]
    watch = Stopwatch()
    latent = occnet.encode(params_net, net_cfg, jnp.asarray(cloud, jnp.float32))
    lo, spacing, shape = reconstruct.grid_box(cloud, cfg)
    grid = reconstruct.occupancy_grid(params_net, net_cfg, latent, lo, spacing, shape, cfg.chunk)
    base["seconds"] = watch.elapsed()
    if handle.any():
        base["cloud_handle_within_5mm"] = float(np.mean(
            reconstruct.nearest_distances(true_pts[handle], cloud) < 5e-3))
    rows = []
    for lv in levels:
        row = {**base, "level": lv}
        try:
            v, f = reconstruct.mesh_from_grid(grid, lv, cfg.min_component_frac)
        except ValueError as err:
            rows.append({**row, "error": str(err)})
            continue
        rec_pts = reconstruct.surface_points(v, f, N_SURFACE, seed=inst_seed + 1)
        row.update(reconstruct.chamfer_mm(rec_pts, true_pts))
        if handle.any():  # is the handle there? (the mug hangs by it)
            d = reconstruct.nearest_distances(true_pts[handle], rec_pts)
            row["handle_within_5mm"] = float(np.mean(d < 5e-3))
        row["n_boxes"] = len(reconstruct.box_pieces(grid, lv, cfg.piece_voxel_m))
        row["_plot"] = (true_pts, cloud, rec_pts)
        rows.append(row)
    return rows


def summarise(rows: list[dict], levels) -> list[dict]:
    out = []
    for cat in shapes.CATEGORIES:
        for pose in POSES:
            for lv in levels:
                rs = [r for r in rows if (r["category"], r["pose"], r["level"]) == (cat, pose, lv)]
                ok = [r for r in rs if "error" not in r]
                if not rs:
                    continue
                s = {"category": cat, "pose": pose, "level": lv, "n": len(rs),
                     "failed": len(rs) - len(ok)}
                for k in ("chamfer", "accuracy", "completeness", "cloud_completeness",
                          "handle_within_5mm", "cloud_handle_within_5mm", "n_boxes", "seconds"):
                    v = np.array([r[k] for r in ok if k in r], np.float64)
                    s[k] = {"median": float(np.median(v)), "p90": float(np.percentile(v, 90)),
                            "mean": float(v.mean())} if len(v) else None
                out.append(s)
    return out


def table_markdown(summary: list[dict], seed: int, cfg: reconstruct.ReconConfig) -> str:
    lines = [f"# Reconstruction from partial clouds (seed {seed}, procedural test instances)",
             "", f"`python -m experiments.reconstruction_stats --seed {seed}`; ReconConfig "
             f"{dataclasses_repr(cfg)}; the surface at each occupancy level of the same grid. "
             "Millimetres, median (90th percentile) over instances; handle: mean fraction of the "
             "true handle surface within 5 mm of the reconstruction (of the observed cloud).", "",
             "| category | pose | level | n | Chamfer | accuracy | completeness | observed "
             "cloud's completeness | handle within 5 mm (cloud) | boxes | s per object |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in summary:
        def f(k, s=s, nd=1):
            v = s[k]
            return "-" if v is None else f"{v['median']:.{nd}f} ({v['p90']:.{nd}f})"
        hd = "-" if s["handle_within_5mm"] is None else (
            f"{s['handle_within_5mm']['mean']:.2f} ({s['cloud_handle_within_5mm']['mean']:.2f})")
        lines.append(f"| {s['category']} | {s['pose']} | {s['level']} | "
                     f"{s['n'] - s['failed']}/{s['n']} | {f('chamfer')} | {f('accuracy')} | "
                     f"{f('completeness')} | {f('cloud_completeness')} | {hd} | "
                     f"{f('n_boxes', nd=0)} | {f('seconds')} |")
    return "\n".join(lines) + "\n"


def dataclasses_repr(cfg) -> str:
    return ", ".join(f"{k}={v}" for k, v in dataclasses.asdict(cfg).items())


def plot_examples(rows: list[dict], path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    picks = [next((r for r in rows if r["category"] == c and "_plot" in r
                   and r["level"] == lv), None)
             for c in shapes.CATEGORIES for lv in sorted({r["level"] for r in rows})[::-1]]
    picks = [r for r in picks if r is not None]
    fig, axes = plt.subplots(len(picks), 3, figsize=(9, 3 * len(picks)), squeeze=False)
    for row, ax_row in zip(picks, axes, strict=True):
        true_pts, cloud, rec_pts = row["_plot"]
        centre = true_pts.mean(axis=0)
        for ax, (name, pts, colour) in zip(ax_row, (("true surface", true_pts, "0.5"),
                                                    ("observed cloud", cloud, "tab:blue"),
                                                    ("reconstruction", rec_pts, "tab:orange")),
                                           strict=True):
            q = pts - centre
            ax.scatter(q[:, 0], q[:, 2], s=0.5, c=colour)
            ax.set_aspect("equal")
            ax.set_title(f"{row['category']} {row['pose']}: {name}", fontsize=8)
            ax.set_xlabel("x (m)", fontsize=7)
            ax.set_ylabel("z (m)", fontsize=7)
            ax.tick_params(labelsize=6)
        ax_row[2].set_title(f"reconstruction at level {row['level']}, Chamfer "
                            f"{row['chamfer']:.1f} mm", fontsize=8)
    fig.tight_layout()
    tmp = path.with_name(f".{path.stem}.partial.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=1, help="0 = development; 1, 2, 3 = test")
    p.add_argument("--n", type=int, default=25, help="instances per category and pose")
    p.add_argument("--weights", default="", help="weights folder (default: the shipped ones)")
    p.add_argument("--out", default="results")
    p.add_argument("--resolution", type=int, default=reconstruct.ReconConfig.resolution)
    p.add_argument("--levels", type=float, nargs="+", default=[0.5, 0.2],
                   help="occupancy levels of the surface (one grid, one surface per level)")
    a = p.parse_args(argv)
    if a.n < 1 or a.seed < 0 or not all(0.0 < lv < 1.0 for lv in a.levels):
        p.error("--n must be >= 1, --seed >= 0 and every --levels value in (0, 1)")
    cfg = reconstruct.ReconConfig(resolution=a.resolution)
    net_cfg, params = ndfjax.load_pretrained(a.weights) if a.weights else ndfjax.load_pretrained()
    out = pathlib.Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    seeds = shapes.split_seeds("test", a.n, start=a.seed * 10007)
    rows = []
    total = Stopwatch()
    for ci, cat in enumerate(shapes.CATEGORIES):
        for pi, pose in enumerate(POSES):
            for i, s in enumerate(seeds):
                key = jax.random.key(np.uint32(a.seed * 1_000_003 + ci * 10_007 + pi * 1009 + i))
                rows += one_instance(params, net_cfg, cat, s, pose, key, cfg, a.levels)
            print(f"{cat} {pose}: {len(seeds)} done, {total.elapsed():.0f} s")
    summary = summarise(rows, a.levels)
    plot_examples(rows, out / "reconstruction_examples.png")
    public = [{k: v for k, v in r.items() if k != "_plot"} for r in rows]
    payload = {"seed": a.seed, "n": a.n, "config": dataclasses.asdict(cfg), "summary": summary,
               "rows": public}
    write_atomic(out / "reconstruction_stats.json", json.dumps(payload, indent=1))
    md = table_markdown(summary, a.seed, cfg)
    write_atomic(out / "reconstruction_stats.md", md)
    print(md)
    print(f"wrote {out / 'reconstruction_stats.json'}, .md, reconstruction_examples.png")
    return payload


if __name__ == "__main__":
    main()
