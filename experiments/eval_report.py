"""Pool evaluation runs into one table and two figures.

    python -m experiments.eval_report [--dir results]

Reads every results/eval_*_s<seed>.json (or .json.gz) that `experiments.evaluate` wrote, groups
the runs by their label (task, pose, preset, selection, options, tag: everything but the seed)
and pools their trials: one row for the test seeds (every seed but the development seed 0) and
one for the development seed, so the two are never mixed (docs/EVALUATION.md). Writes
  RESULTS_TABLE.md     rates with 95% Wilson intervals over the pooled trials, the per-seed
                       spread of overall physical success, the largest failure stages, and
                       for runs on external meshes a row per mesh;
  eval_summary.png     grasp / overall teleport / overall physical per cell, with intervals
                       (test seeds; the paper's ablations are left to experiments.ablation_report);
  eval_failures.png    first failing stage counts per cell (test seeds).
(all written to a temporary file and renamed).
"""

from __future__ import annotations

import argparse
import os
import pathlib
import re
import textwrap
from collections.abc import Sequence

from envs import evaluation

_RESULT = re.compile(r"^eval_.+_s(\d+)\.json(\.gz)?$")
_POSE_ORDER = {p: i for i, p in enumerate(evaluation.POSE_MODES)}


def load_runs(folder: str | os.PathLike) -> list[dict]:
    """Every run file (eval_*_s<seed>.json, or .json.gz as committed) in `folder`, as loaded,
    with "path" added.

    Raises:
      ValueError: a file is not valid, has no config/records, or a run is there both plain and
        compressed (it would be counted twice).
    """
    runs = []
    files = sorted(f for f in pathlib.Path(folder).glob("eval_*_s*.json*") if _RESULT.match(f.name))
    for f in files:
        if f.suffix == ".gz" and f.with_suffix("") in files:
            raise ValueError(f"{f.with_suffix('')} and {f} are the same run; delete one")
        payload = evaluation.read_results(f)
        if not {"config", "records"} <= payload.keys():
            raise ValueError(f"{f} has no config/records: not written by experiments.evaluate")
        payload["path"] = str(f)
        runs.append(payload)
    return runs


class Group:
    """The pooled runs of one label and one seed kind ("test" or "dev")."""

    def __init__(self, label: str, kind: str, config: dict):
        self.label, self.kind, self.config = label, kind, config
        self.records: list[dict] = []
        self.seeds: list[int] = []

    @property
    def summary(self) -> dict:
        return evaluation.summarise(self.records)

    @property
    def cell(self) -> str:
        return f"{self.config['task']} {self.config['pose']}"


def group_runs(runs: Sequence[dict]) -> list[Group]:
    """Runs pooled by (label, test/dev); a (label, seed) that occurs twice is an error."""
    groups: dict[tuple[str, str], Group] = {}
    seen: dict[tuple[str, int], str] = {}
    for run in runs:
        cfg = run["config"]
        label, seed = evaluation.row_label(cfg), int(cfg["seed"])
        if (label, seed) in seen:
            raise ValueError(f"{run['path']} and {seen[(label, seed)]} are the same run "
                             f"({label}, seed {seed}); keep one")
        seen[(label, seed)] = run["path"]
        kind = "dev" if seed == evaluation.DEV_SEED else "test"
        g = groups.setdefault((label, kind), Group(label, kind, cfg))
        g.records.extend(run["records"])
        g.seeds.append(seed)
    from envs import tasks

    order = {t: i for i, t in enumerate(tasks.TASKS)}
    return sorted(groups.values(), key=lambda g: (
        g.kind != "test", order.get(g.config["task"], 99), _POSE_ORDER.get(g.config["pose"], 9),
        g.label))


def _fmt(m: dict) -> str:
    if m["rate"] is None:
        return "-"
    lo, hi = m["ci95"]
    return f"{m['rate']:.2f} [{lo:.2f}, {hi:.2f}]"


def _spread(s: dict, metric: str = "overall_physical") -> str:
    rates = [v[metric]["rate"] for v in s["per_seed"].values() if v[metric]["rate"] is not None]
    if len(rates) < 2:
        return "-"
    return f"{min(rates):.2f}-{max(rates):.2f}"


TABLE_HEADER = (
    "| run | seeds | n | grasp | overall teleport | overall teleport, lax (reference) | "
    "overall physical | physical per seed | largest failure stages |\n"
    "|---|---|---|---|---|---|---|---|---|\n")


def table_markdown(groups: Sequence[Group]) -> str:
    """RESULTS_TABLE.md text."""
    lines = ["# Evaluation results\n",
             "Pooled over seeds; rates with 95% Wilson intervals over all pooled trials. "
             "Test seeds (1, 2, 3 by default) are for reporting; seed 0 is the development "
             "seed (docs/EVALUATION.md). Teleport = our teleport check (upright required where "
             "the task requires it: bowl, bottle; `Task.upright_required`); lax = the "
             "reference's (no upright condition). Written by "
             "`python -m experiments.eval_report`.\n", TABLE_HEADER]
    for g in groups:
        s = g.summary
        fails = ", ".join(f"{k} {v}" for k, v in sorted(s["failures"].items(),
                                                         key=lambda kv: -kv[1])[:3]) or "-"
        seeds = ",".join(str(x) for x in sorted(g.seeds))
        lines.append(f"| {g.label} | {g.kind} {seeds} | {s['n']} | {_fmt(s['grasp'])} | "
                     f"{_fmt(s['overall_teleport'])} | {_fmt(s['overall_teleport_lax'])} | "
                     f"{_fmt(s['overall_physical'])} | {_spread(s)} | {fails} |\n")
    lines.extend(_per_object_lines(groups))
    return "".join(lines)


def _per_object_lines(groups: Sequence[Group]) -> list[str]:
    """Per-object rows for runs on external meshes (procedural trials each have their own
    instance, so only meshes repeat)."""
    out = []
    for g in groups:
        if not g.config.get("meshes"):
            continue
        if not out:
            out.append("\n## Per object (external meshes)\n\n| run | seeds | object | n | grasp | "
                       "overall teleport | overall physical | failures |\n"
                       "|---|---|---|---|---|---|---|---|\n")
        seeds = ",".join(str(x) for x in sorted(g.seeds))
        for obj, r in g.summary["per_object"].items():
            fails = ", ".join(f"{k} {v}" for k, v in r["failures"].items()) or "-"
            out.append(f"| {g.label} | {g.kind} {seeds} | {pathlib.Path(obj).name} | {r['n']} | "
                       f"{r['grasp']['k']}/{r['n']} | {r['overall_teleport']['k']}/{r['n']} | "
                       f"{r['overall_physical']['k']}/{r['n']} | {fails} |\n")
    return out


def objects_phrase(groups: Sequence[Group]) -> str:
    """What the runs' objects are, for a figure's title: procedural test instances, external
    meshes (runs with `--mesh`), or both."""
    meshes = [bool(g.config.get("meshes")) for g in groups]
    if all(meshes):
        return "external meshes"
    return "procedural test instances and external meshes" if any(meshes) else \
        "procedural test instances"


def tick_label(g: Group, width: int = 18) -> str:
    """A bar's label: the cell, the run's settings wrapped to `width` characters a line (long
    labels overlapped their neighbours), and n."""
    settings = textwrap.fill(g.label.split(" ", 2)[2], width)
    return f"{g.cell}\n{settings}\nn={len(g.records)}"


def _plot_summary(groups: Sequence[Group], path: pathlib.Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    metrics = (("grasp", "grasp"), ("overall_teleport", "overall, teleport"),
               ("overall_physical", "overall, physical"))
    fig, ax = plt.subplots(figsize=(max(6.0, 1.1 * len(groups) + 2), 4.2))
    x = np.arange(len(groups))
    w = 0.27
    for j, (m, name) in enumerate(metrics):
        rates, lo, hi = [], [], []
        for g in groups:
            r = g.summary[m]
            rates.append(r["rate"] or 0.0)
            lo.append((r["rate"] or 0.0) - r["ci95"][0])
            hi.append(r["ci95"][1] - (r["rate"] or 0.0))
        ax.bar(x + (j - 1) * w, rates, w, yerr=[lo, hi], capsize=2, label=name)
    ax.set_xticks(x, [tick_label(g) for g in groups], fontsize=7)
    ax.set_ylim(0, 1.2)  # the legend's row above 1, clear of every bar and interval
    ax.set_yticks(np.linspace(0, 1, 6))
    ax.set_ylabel("success rate (95% Wilson)")
    seeds = sorted({s for g in groups for s in g.seeds})
    ax.set_title(f"NDF policy, {objects_phrase(groups)}, seeds {seeds}", fontsize=10)
    ax.legend(fontsize=8, loc="upper center", ncol=3)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    save_figure(fig, path)


def _plot_failures(groups: Sequence[Group], path: pathlib.Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    stages = sorted({k for g in groups for k in g.summary["failures"]})
    fig, ax = plt.subplots(figsize=(8, 0.45 * len(groups) + 1.6))
    left = np.zeros(len(groups))
    cmap = plt.get_cmap("tab20")
    for i, st in enumerate(stages):
        vals = np.array([g.summary["failures"].get(st, 0) for g in groups], float)
        ax.barh(np.arange(len(groups)), vals, left=left, color=cmap(i % 20), label=st)
        left += vals
    ax.set_yticks(np.arange(len(groups)), [f"{g.label} (n={len(g.records)})" for g in groups],
                  fontsize=7)
    ax.invert_yaxis()
    ax.set_xlabel("failed trials, by first failing stage (physical pipeline)")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))  # beside, not on, bars
    fig.tight_layout()
    save_figure(fig, path)


def save_figure(fig, path: pathlib.Path) -> None:
    import matplotlib.pyplot as plt

    tmp = path.with_name(f".{path.stem}.partial.png")
    fig.savefig(tmp, dpi=130, bbox_inches="tight")  # legends placed outside the axes stay
    plt.close(fig)
    os.replace(tmp, path)


ABLATION_FIELDS = ("layers", "query_scale", "n_demos", "random_weights")


def ablation_settings(cfg: dict) -> list[str]:
    """The paper's ablation settings a run's config sets (ABLATION_FIELDS not at their default)."""
    return [k for k in ABLATION_FIELDS if cfg.get(k) not in (None, False, 0)]


def is_ablation(cfg: dict) -> bool:
    """A run of one of the paper's ablations (`--layers/--query-scale/--n-demos/--random-weights`):
    a row of the table, but shown in experiments.ablation_report's figure, not in the summary."""
    return bool(ablation_settings(cfg))


def write_report(folder: str | os.PathLike) -> list[pathlib.Path]:
    """Writes RESULTS_TABLE.md, eval_summary.png and eval_failures.png into `folder`.

    Returns:
      The paths written (none when the folder holds no run).
    """
    folder = pathlib.Path(folder)
    groups = group_runs(load_runs(folder))
    if not groups:
        return []
    table = folder / "RESULTS_TABLE.md"
    evaluation.write_atomic(table, table_markdown(groups))
    out = [table]
    test = [g for g in groups if g.kind == "test"] or groups
    test = [g for g in test if not is_ablation(g.config)] or test  # ablations: ablation_report
    for name, plot in (("eval_summary.png", _plot_summary), ("eval_failures.png",
                                                              _plot_failures)):
        plot(test, folder / name)
        out.append(folder / name)
    return out


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dir", default="results", help="folder of eval_*_s<seed>.json files")
    a = p.parse_args()
    written = write_report(a.dir)
    if not written:
        raise SystemExit(f"{a.dir} holds no eval_*_s<seed>.json; run experiments.evaluate")
    for w in written:
        print(f"wrote {w}")
