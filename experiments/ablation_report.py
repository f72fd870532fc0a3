"""The paper's ablation tables from evaluation runs: descriptor layers, query-point scale, number
of demonstrations (issue 17, items 2-4), ours beside the paper's.

    python -m experiments.ablation_report [--dir results] [--task mug] [--pose upright]

Reads the result files `experiments.evaluate` wrote (eval_*_s<seed>.json[.gz]; the ablation runs
are `evaluate --layers/--random-weights/--query-scale/--n-demos ... --tag NAME`, docs/EVIDENCE.md),
takes the cell's runs on the test seeds whose only difference from the default run is one
ablation setting, and writes
  ablations.json   every row: setting, seeds, n, grasp / overall teleport / overall physical
                   with 95% Wilson intervals, the paper's overall success;
  ablations.md     the three tables;
  ablations.png    overall success per setting, ours (teleport, physical) and the paper's.
The default row ("all layers", scale 1, all demos) is the default run restricted to the seeds the
ablation rows were run on, so every row of a table counts the same trials' seeds (the default's
pooled three-seed rate is given beside it). Files are written to a temporary name and renamed.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
from collections.abc import Sequence

from envs import evaluation
from experiments import eval_report

# The paper's ablations (REFERENCE.md, upright mug, overall success = grasp and place, the place
# judged by teleporting the object): setting -> rate.
PAPER = {
    "layers": {"random weights": 0.00, "first layer": 0.65, "last layer": 0.65,
               "all layers": 0.88},
    "query scale": {"0.1": 0.39, "0.5": 0.63, "1": 0.88, "2": 0.42, "10": 0.27},
    "demos": {"1": 0.46, "5": 0.70, "10": 0.88},
}


def _setting(cfg: dict) -> tuple[str, str] | None:
    """(table, row) of a run's config, None for a run that is not a one-setting ablation or
    the default run (other options, other preset, selection off, meshes, another method)."""
    set_ = eval_report.ablation_settings(cfg)
    if len(set_) > 1 or cfg.get("meshes") or cfg.get("method", "ndf") != "ndf":
        return None
    if (cfg.get("policy_set") or cfg.get("place_frame") or cfg.get("reobserve")
            or cfg.get("energy") or cfg.get("sim_check") or not cfg.get("select", True)):
        return None
    if not set_:
        return ("default", "default") if not cfg.get("tag") else None
    k = set_[0]
    if k == "random_weights":
        return "layers", "random weights"
    if k == "layers":
        return "layers", {"all": "all layers", "first": "first layer", "last": "last layer"}[
            cfg["layers"]]
    if k == "query_scale":
        return "query scale", f"{float(cfg['query_scale']):g}"
    return "demos", str(int(cfg["n_demos"]))


def _rate(m: dict) -> dict:
    return {"k": m["k"], "rate": m["rate"], "ci95": m["ci95"]}


def collect(runs: Sequence[dict], task: str, pose: str, preset: str) -> dict:
    """{table: [row, ...]} of the cell's ablation runs on the test seeds (see the module
    docstring), each table with its default row first."""
    by: dict[tuple[str, str], list[dict]] = {}
    for run in runs:
        cfg = run["config"]
        if (cfg["task"], cfg["pose"], cfg["preset"]) != (task, pose, preset):
            continue
        if int(cfg["seed"]) == evaluation.DEV_SEED:
            continue
        key = _setting(cfg)
        if key is not None:
            by.setdefault(key, []).extend(run["records"])
    default = by.pop(("default", "default"), [])
    tables: dict[str, list[dict]] = {}
    default_row = {"layers": "all layers", "query scale": "1", "demos": "10"}
    for (table, row), records in sorted(by.items()):
        tables.setdefault(table, []).append(_row(row, records, PAPER[table].get(row)))
    for table, rows in tables.items():
        seeds = sorted({s for r in rows for s in r["seeds"]})
        same = [r for r in default if int(r["seed"]) in seeds]
        if same:
            d = _row(default_row[table], same, PAPER[table].get(default_row[table]))
            d["default_all_seeds"] = _row(default_row[table], default, None)
            rows.insert(0, d)
        rows.sort(key=lambda r: _order(table, r["setting"]))
    return {t: tables[t] for t in PAPER if t in tables}  # the paper's order


def _order(table: str, setting: str) -> float:
    if table == "layers":
        return ["random weights", "first layer", "last layer", "all layers"].index(setting)
    return float(setting)


def _row(setting: str, records: list[dict], paper: float | None) -> dict:
    s = evaluation.summarise(records)
    return {"setting": setting, "seeds": s["seeds"], "n": s["n"], "grasp": _rate(s["grasp"]),
            "overall_teleport": _rate(s["overall_teleport"]),
            "overall_physical": _rate(s["overall_physical"]),
            "failures": s["failures"], "paper_overall": paper}


def _fmt(m: dict) -> str:
    if m["rate"] is None:
        return "-"
    return f"{m['rate']:.2f} [{m['ci95'][0]:.2f}, {m['ci95'][1]:.2f}]"


def markdown(tables: dict, task: str, pose: str, preset: str) -> str:
    lines = [f"# Ablations ({task}, {pose}, preset {preset}, test seeds)\n\n",
             "Written by `python -m experiments.ablation_report` from the runs of "
             "`experiments.evaluate` (commands in docs/EVIDENCE.md). Overall = grasp and place; "
             "95% Wilson intervals. The paper's column is its overall success (teleport place, "
             "ShapeNet mugs); our objects are procedural test instances, not ShapeNet.\n"]
    for table, rows in tables.items():
        lines.append(f"\n## {table}\n\n| setting | seeds | n | grasp | overall teleport | "
                     "overall physical | paper overall | largest failure stages |\n"
                     "|---|---|---|---|---|---|---|---|\n")
        for r in rows:
            fails = ", ".join(f"{k} {v}" for k, v in sorted(
                r["failures"].items(), key=lambda kv: -kv[1])[:2]) or "-"
            paper = "-" if r["paper_overall"] is None else f"{r['paper_overall']:.2f}"
            lines.append(f"| {r['setting']} | {','.join(map(str, r['seeds']))} | {r['n']} | "
                         f"{_fmt(r['grasp'])} | {_fmt(r['overall_teleport'])} | "
                         f"{_fmt(r['overall_physical'])} | {paper} | {fails} |\n")
            if "default_all_seeds" in r:
                a = r["default_all_seeds"]
                lines.append(f"| {r['setting']} (all test seeds) | "
                             f"{','.join(map(str, a['seeds']))} | {a['n']} | {_fmt(a['grasp'])} "
                             f"| {_fmt(a['overall_teleport'])} | {_fmt(a['overall_physical'])} "
                             "| | |\n")
    return "".join(lines)


def plot(tables: dict, path: pathlib.Path, title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, axes = plt.subplots(1, max(1, len(tables)), figsize=(4.2 * max(1, len(tables)), 3.8),
                             squeeze=False)
    for ax, (table, rows) in zip(axes[0], tables.items(), strict=False):
        x = np.arange(len(rows))
        w = 0.27
        series = (("overall_teleport", "ours, teleport"), ("overall_physical", "ours, physical"))
        for j, (m, name) in enumerate(series):
            rate = np.array([r[m]["rate"] or 0.0 for r in rows])
            lo = rate - np.array([r[m]["ci95"][0] for r in rows])
            hi = np.array([r[m]["ci95"][1] for r in rows]) - rate
            ax.bar(x + (j - 1) * w, rate, w, yerr=[lo, hi], capsize=2, label=name)
        paper = [np.nan if r["paper_overall"] is None else r["paper_overall"] for r in rows]
        ax.bar(x + w, paper, w, color="0.6", label="paper (ShapeNet)")
        ax.set_xticks(x, [r["setting"] for r in rows], fontsize=8, rotation=20)
        ax.set_ylim(0, 1.05)
        ax.set_title(table, fontsize=10)
        ax.grid(axis="y", alpha=0.3)
    axes[0][0].set_ylabel("overall success (95% Wilson)")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    fig.legend(handles, labels, loc="lower center", ncol=3, fontsize=8, frameon=False)
    eval_report.save_figure(fig, path)


def write(folder: str | pathlib.Path, task: str = "mug", pose: str = "upright",
          preset: str = "gpu") -> list[pathlib.Path]:
    """Writes ablations.json/.md/.png into `folder` from the runs there.

    Raises:
      ValueError: no ablation runs of the cell on the test seeds (naming the command to run).
    """
    folder = pathlib.Path(folder)
    tables = collect(eval_report.load_runs(folder), task, pose, preset)
    if not tables:
        raise ValueError(f"no ablation runs of {task} {pose} (preset {preset}) on the test seeds "
                         f"in {folder}; run e.g. python -m experiments.evaluate --task {task} "
                         f"--pose {pose} --seeds 1 --layers first --tag layers-first")
    out = [folder / "ablations.json", folder / "ablations.md", folder / "ablations.png"]
    meta = {"task": task, "pose": pose, "preset": preset, "tables": tables, "paper": PAPER}
    evaluation.write_atomic(out[0], json.dumps(meta, indent=1))
    evaluation.write_atomic(out[1], markdown(tables, task, pose, preset))
    plot(tables, out[2], f"NDF ablations, {task} {pose}, procedural test instances")
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.ablation_report",
                                description=__doc__.splitlines()[0])
    p.add_argument("--dir", default="results")
    from envs import tasks

    p.add_argument("--task", default="mug", choices=tasks.names(),
                   help="the cell's task (the paper's ablations are on mugs)")
    p.add_argument("--pose", default="upright")
    p.add_argument("--preset", default="gpu")
    a = p.parse_args(argv)
    try:
        for f in write(a.dir, a.task, a.pose, a.preset):
            print(f"wrote {f}")
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
