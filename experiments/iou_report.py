"""Occupancy IoU of weights folders, side by side: procedural test splits and real mesh folders.

Run:
    python -m experiments.iou_report --weights v1=shipped --weights rich=rich \\
        --families v1,rich --meshes runs/real_meshes --out results/iou_report

Each model is measured on the same inputs:
* procedural: `train_eval.make_eval_fn` (the training log's IoU: p > 0.5 on a 48^3 grid over each
  object's box, `--instances` test-split instances per category, upright and arbitrary poses,
  clouds fixed by `--seed`) for every family in `--families`, so a model trained on one family
  is also measured on the other;
* meshes: every mesh of `--meshes DIR/<category>/` (the layout `experiments.real_meshes`
  writes) preprocessed by `mesh_dataset.prepare` (size rule of `mesh_io`, exact labels; cached
  under `--mesh-cache`), then `mesh_dataset.heldout_ious` (IoU on the mesh's uniform query
  points, the held-out measure of mesh-folder training) at `--mesh-poses` upright and as many
  arbitrary poses, one row per mesh: one pose of one mesh says little, so several are averaged.

The clouds and the evaluation settings are the first model's training config (with its family
replaced per row), so every model sees the same clouds. Writes OUT/iou_report.{json,md}.
Real meshes are a test of generalisation: never train the shipped model on them.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from pathlib import Path

import numpy as np

from experiments.equivariance import SHIPPED, Model, load_model, weights_arg
from ndfjax import checkpoint, mesh_dataset, shapes, train, train_eval


@dataclasses.dataclass(frozen=True)
class IouReportConfig:
    weights: tuple[tuple[str, str], ...] = (("shipped", SHIPPED),)
    families: tuple[str, ...] = ("v1",)
    meshes: str | None = None
    mesh_cache: str | None = None
    mesh_poses: int = 5
    instances: int = 10
    seed: int = 0
    eval_grid: int | None = None
    out: str = "runs/iou_report"

    def __post_init__(self):
        bad = [f for f in self.families if f not in shapes.FAMILIES]
        if bad:
            raise ValueError(f"unknown families {bad}; known: {shapes.FAMILIES}")
        if self.mesh_poses < 1 or self.instances < 1:
            raise ValueError("mesh_poses and instances must be >= 1")
        if not self.weights:
            raise ValueError("give at least one --weights NAME=DIR")


def eval_config(base: train.TrainConfig, model: Model, cfg: IouReportConfig,
                family: str) -> train.TrainConfig:
    """The base config's clouds with this model's network and the report's settings."""
    over = {"eval_instances_per_category": cfg.instances, "seed": cfg.seed,
            "categories": shapes.CATEGORIES, "family": family}
    if cfg.eval_grid is not None:
        over["eval_grid"] = cfg.eval_grid
    return dataclasses.replace(base, net=model.net_cfg, **over)


def mesh_folders(root: str) -> list[tuple[str, Path]]:
    """[(category, folder)] for every sub-folder of root named after a category.

    Raises:
      FileNotFoundError: root is missing or has no such sub-folder (says the layout).
    """
    root_p = Path(root)
    found = [(c, root_p / c) for c in shapes.CATEGORIES if (root_p / c).is_dir()]
    if not found:
        raise FileNotFoundError(
            f"{root}: no sub-folder named after a category {shapes.CATEGORIES}; the layout is "
            "DIR/<category>/<mesh files> (what `python -m experiments.real_meshes` writes)")
    return found


def prepare_meshes(cfg: IouReportConfig) -> list[dict]:
    """[{category, mesh, bank}] per usable mesh, its bank the mesh cfg.mesh_poses times over
    (`make_heldout_eval` gives each bank entry its own poses: one call measures them all)."""
    out = []
    for category, folder in mesh_folders(cfg.meshes):
        prepared = mesh_dataset.prepare(folder, mesh_dataset.MeshPrepConfig(category=category),
                                        cfg.mesh_cache, progress=False)
        for rel, reason in prepared.skipped:
            print(f"skipped {category}/{rel}: {reason}")
        for rel, sha in prepared.ok:
            bank = mesh_dataset.load_bank(prepared.cache_dir, [(rel, sha)] * cfg.mesh_poses)
            out.append({"category": category, "mesh": rel, "bank": bank})
    return out


def mesh_iou(model: Model, base: train.TrainConfig, item: dict, cfg: IouReportConfig) -> dict:
    """IoU of one mesh, mean and minimum over cfg.mesh_poses upright and arbitrary poses."""
    tcfg = dataclasses.replace(base, net=model.net_cfg, seed=cfg.seed)
    ious, valid = mesh_dataset.heldout_ious(item["bank"], tcfg, model.params)  # (P, 2) each
    out = {}
    for i, p in enumerate(train_eval.EVAL_POSES):
        v = ious[valid[:, i], i]
        out[p] = {"iou": float(np.mean(v)) if v.size else math.nan, "n": int(v.size),
                  "min": float(np.min(v)) if v.size else math.nan}
    return out


def run(cfg: IouReportConfig) -> dict:
    """Measures every model; writes OUT/iou_report.{json,md}; returns the JSON payload."""
    models = [load_model(name, folder) for name, folder in cfg.weights]
    base = models[0].train_cfg
    meshes = prepare_meshes(cfg) if cfg.meshes else []
    results = {}
    for m in models:
        t0 = time.perf_counter()
        row = {"weights": m.folder, "train_family": m.train_cfg.family, "train_step": m.step,
               "procedural": {}, "meshes": {}}
        for fam in cfg.families:
            row["procedural"][fam] = train_eval.make_eval_fn(eval_config(base, m, cfg, fam))(
                m.params)
        for item in meshes:
            row["meshes"][f"{item['category']}/{item['mesh']}"] = mesh_iou(m, base, item, cfg)
        row["wall_s"] = time.perf_counter() - t0
        results[m.name] = row
        print(f"{m.name}: {row['wall_s']:.0f} s")
    payload = {"config": dataclasses.asdict(cfg),
               "eval_grid": eval_config(base, models[0], cfg, cfg.families[0]).eval_grid,
               "models": results}
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    table = markdown(payload)
    checkpoint.atomic_write_bytes(out / "iou_report.json", json.dumps(payload, indent=1).encode())
    checkpoint.atomic_write_bytes(out / "iou_report.md", table.encode())
    print(table)
    return payload


def markdown(payload: dict) -> str:
    """One column per model; a row per family/category/pose, then per mesh and pose."""
    models = payload["models"]
    first = next(iter(models.values()))
    rows = [(f"{fam} (procedural) {k}", ("procedural", fam, k))
            for fam, res in first["procedural"].items() for k in res if not k.endswith("/n")]
    rows += [(f"{name} {p}", ("meshes", name, p)) for name, res in first["meshes"].items()
             for p in res]
    heads = [f"{n} ({r['train_family']}, {r['train_step']} steps)" for n, r in models.items()]
    lines = ["| measured on | " + " | ".join(heads) + " |", "|---" * (len(heads) + 1) + "|"]
    for label, (kind, key, sub) in rows:
        vals = []
        for row in models.values():
            v = row[kind][key][sub]
            vals.append(f"{v['iou']:.3f} (min {v['min']:.3f})" if kind == "meshes" else f"{v:.3f}")
        lines.append(f"| {label} | " + " | ".join(vals) + " |")
    c = payload["config"]
    lines.append("")
    lines.append(f"Procedural: {c['instances']} test-split instances per category and pose, "
                 f"IoU at p > 0.5 on a {payload['eval_grid']}^3 grid, seed {c['seed']}. Meshes: "
                 f"mean (and minimum) over {c['mesh_poses']} poses each, IoU on the mesh's "
                 "uniform query points.")
    return "\n".join(lines) + "\n"


def parse_args(argv=None) -> IouReportConfig:
    p = argparse.ArgumentParser(prog="python -m experiments.iou_report", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--weights", action="append", type=weights_arg, metavar="NAME=DIR",
                   help="a weights folder to measure (repeatable; DIR may name a shipped "
                        "network: shipped, rich); default: shipped=shipped")
    p.add_argument("--families", default="v1", help="procedural families, comma-separated")
    p.add_argument("--meshes", default=None, help="DIR/<category>/<meshes> to measure too")
    p.add_argument("--mesh-cache", default=None, help="preprocessing cache (default DIR/...)")
    p.add_argument("--mesh-poses", type=int, default=5)
    p.add_argument("--instances", type=int, default=10)
    p.add_argument("--seed", type=int, default=0, help="0 = development; 1, 2, 3 = test")
    p.add_argument("--eval-grid", type=int, default=None)
    p.add_argument("--out", default="runs/iou_report")
    a = p.parse_args(argv)
    weights = a.weights or [("shipped", SHIPPED)]
    try:
        return IouReportConfig(weights=tuple(weights),
                               families=tuple(f for f in a.families.split(",") if f),
                               meshes=a.meshes, mesh_cache=a.mesh_cache,
                               mesh_poses=a.mesh_poses, instances=a.instances, seed=a.seed,
                               eval_grid=a.eval_grid, out=a.out)
    except ValueError as e:
        p.error(str(e))


def main(argv=None) -> dict:
    return run(parse_args(argv))


if __name__ == "__main__":
    main()
