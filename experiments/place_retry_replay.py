"""Does retrying a blocked place line help? Recorded trials replayed with retries off and on.

    python -m experiments.place_retry_replay results/eval_v3_seed0/eval_mug_upright.json.gz \
        [--first 0 --n 1000] [--workers 2] [--out results/place_retry_dev/mug_upright.json]

For each recorded trial whose grasp held and whose place was executed and physically checked
(`sim_check_agreement._trials`), the trial is replayed physically twice
(`experiments.replay_trial.replay`: same scene, the recorded grasp and place poses): with
`place_retry` off (the recorded behaviour: release where a blocked line stopped) and on (back out
and come in again from the task's `Task.retry_approaches`, envs.motions.place). Writes the JSON
(one row per trial: both outcomes, the retries tried) and a Markdown summary beside it: physical
places off and on, trials rescued and lost, the exact McNemar p, how often the line was blocked
and which retry placed, and the trials of the file (every trial outside the replayed ones
failed either way: its grasp failed or its place was never executed, so the replayed places are
also the cell's overall physical successes).

The retry approaches are chosen on the development seed (0). A test-seed file (1, 2, 3) needs
`--report`: it measures the fixed setting for the results tables and must not change it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import time
from concurrent.futures import ProcessPoolExecutor

from envs import eval_stats, evaluation
from experiments import replay_trial, sim_check_agreement


def _replay_both(args) -> dict:
    cfg, rec = args
    t = time.perf_counter()
    off, _ = replay_trial.replay(dataclasses.replace(cfg, place_retry=False), rec,
                                 render_frames=False)
    on, _ = replay_trial.replay(dataclasses.replace(cfg, place_retry=True), rec,
                                render_frames=False)
    return {"trial": rec["trial"], "recorded": bool(rec["place_success_physical"]),
            "off": bool(off.place_success_physical), "on": bool(on.place_success_physical),
            "detail_off": off.detail, "detail_on": on.detail,
            "attempts": on.selection.get("place_attempts", []),
            "replay_s": time.perf_counter() - t}


def summarise(rows: list[dict]) -> dict:
    """Counts of the rows: off, on, rescued (on only), lost (off only), McNemar p, blocked lines
    (trials whose retry was tried) and the retry that placed (by name)."""
    rescued = sum(r["on"] and not r["off"] for r in rows)
    lost = sum(r["off"] and not r["on"] for r in rows)
    placed_by: dict[str, int] = {}
    for r in rows:
        for name, outcome in r["attempts"]:
            if outcome == "placed":
                placed_by[name] = placed_by.get(name, 0) + 1
    return {"n": len(rows), "recorded": sum(r["recorded"] for r in rows),
            "off": sum(r["off"] for r in rows), "on": sum(r["on"] for r in rows),
            "rescued": rescued, "lost": lost,
            "mcnemar_p": eval_stats.mcnemar_exact_p(rescued, lost),
            "retried": sum(bool(r["attempts"]) for r in rows), "placed_by_retry": placed_by}


def markdown(s: dict, source: str, retries: tuple[str, ...]) -> str:
    return "\n".join([
        f"Replayed {s['n']} of the {s['trials_in_file']} trials of `{source}` (those whose "
        f"grasp held and whose place was executed), retries {', '.join(retries) or '(none)'}:",
        "",
        "| physical places | recorded | replay, retry off | replay, retry on | rescued | lost | "
        "McNemar p | lines retried | placed by retry |",
        "|---|---|---|---|---|---|---|---|---|",
        f"| of {s['n']} | {s['recorded']} | {s['off']} | **{s['on']}** | {s['rescued']} | "
        f"{s['lost']} | {s['mcnemar_p']:.3g} | {s['retried']} | "
        + (", ".join(f"{k} {v}" for k, v in sorted(s["placed_by_retry"].items())) or "-")
        + " |", ""])


def main(argv=None) -> dict:
    from envs import tasks

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("results", help="an evaluation results file (development seed)")
    p.add_argument("--first", type=int, default=0, help="skip this many eligible trials")
    p.add_argument("--n", type=int, default=1000, help="eligible trials to replay")
    p.add_argument("--workers", type=int, default=1, help="replay processes")
    p.add_argument("--out", default="", help="JSON path (a .md is written beside it)")
    p.add_argument("--report", action="store_true",
                   help="allow a test-seed file: a report of the chosen retries, not tuning")
    a = p.parse_args(argv)
    cfg, recs = sim_check_agreement._trials(pathlib.Path(a.results), dev_only=not a.report)
    n_file = len(evaluation.read_results(a.results)["records"])
    retries = tasks.get(cfg.task).place_retries
    if not retries:
        p.error(f"task {cfg.task!r} has no place retries (Task.place_retries): nothing to compare")
    jobs = [(cfg, r) for r in recs[a.first:a.first + a.n]]
    t0 = time.perf_counter()
    if a.workers > 1:
        with ProcessPoolExecutor(a.workers) as pool:
            rows = list(pool.map(_replay_both, jobs))
    else:
        rows = [_replay_both(j) for j in jobs]
    s = {**summarise(rows), "trials_in_file": n_file}
    out = {"results": a.results, "task": cfg.task, "pose": cfg.pose, "seed": cfg.seed,
           "retries": list(retries), "wall_s": time.perf_counter() - t0, **s, "rows": rows}
    md = markdown(s, a.results, retries)
    print(md)
    if a.out:
        path = pathlib.Path(a.out)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(out, indent=1))
        tmp.replace(path)
        path.with_suffix(".md").write_text(md)
        print(f"wrote {path} and {path.with_suffix('.md')}")
    return out


if __name__ == "__main__":
    main()
