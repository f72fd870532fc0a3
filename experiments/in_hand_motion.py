"""How far does the object move in the hand? Measured by replaying recorded evaluation trials.

    python -m experiments.in_hand_motion [--results results] [--seed 1] [--per-cell 25]
        [--out results] [--reobserve]

The policy plans the place from the grasp it chose, assuming the object stays where it was
relative to the gripper: T_tcp_obj = inv(T_world_tcp_grasp) @ T_world_obj_start. For the first
`--per-cell` trials of each upright and arbitrary cell (gpu preset, the seed's committed result
files) whose grasp was chosen, the recorded execution is replayed (`experiments.replay_trial`:
same scene, same chosen poses, deterministic physics), and the object's actual pose in the TCP
frame is read when the fingers have closed ("grasp") and after the lift ("lift": where an in-hand
re-observation would look again). The error of the assumption is reported as a translation (mm)
and a rotation (deg), per task: mean and 90th percentile over the trials whose grasp held, and
split by whether the physical place then succeeded.

With `--reobserve`, each trial is also replayed with the in-hand re-observation on
(envs/reobserve.py; same chosen grasp and place): the same error after the correction (the
place error it leaves: the place moves the object rigidly with the hand) and the physical place
with and without it. The results folder may hold the seed's files as
eval_<task>_<pose>_s<seed>.json or, for an older run, eval_<task>_<pose>.json of that seed.

Writes results/in_hand_motion.json and .md (with --reobserve: in_hand_motion_reobserve_s<seed>).
Measurement only (nothing is tuned on it).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib

import numpy as np

from envs import evaluation, robot
from envs import scene as scene_lib
from envs import tasks as tasks_lib
from envs.timing import Stopwatch
from experiments import replay_trial
from ndfjax import se3

TASKS = tasks_lib.PAPER_TASKS
POSES = ("upright", "arbitrary")


def _error(T_expected: np.ndarray, T_actual: np.ndarray) -> tuple[float, float]:
    """(mm, deg) between two object poses in the TCP frame."""
    d_mm = float(np.linalg.norm(T_actual[:3, 3] - T_expected[:3, 3]) * 1e3)
    ang = se3.geodesic_distance(T_expected[:3, :3], T_actual[:3, :3], xp=np)
    return d_mm, float(np.degrees(ang))


def measure_trial(path: str, trial: int, reobserve: bool = False) -> dict | None:
    """Replays one trial; the in-hand error at "grasp" and "lift", or None without a lift.
    With `reobserve`, replayed again with the re-observation on: "reobs_*" keys."""
    cfg, rec = replay_trial.load_trial(path, trial)
    cfg = dataclasses.replace(cfg, reobserve=False)
    T_grasp = np.asarray(rec["poses"]["T_world_tcp_grasp"], np.float64)
    T_start = np.asarray(rec["poses"]["T_world_obj_start"], np.float64)
    expected = np.linalg.inv(T_grasp) @ T_start
    seen: dict[str, np.ndarray] = {}

    def on_phase(name, scene):
        if name in ("grasp", "lift"):
            idx = robot.robot_index(scene.model)
            T_tcp = robot.site_pose(scene.data, idx.tcp_site)
            seen[name] = np.linalg.inv(T_tcp) @ scene_lib.get_object_pose(scene)

    new, _ = replay_trial.replay(cfg, rec, on_phase=on_phase, render_frames=False)
    d = new.to_dict()
    if "lift" not in seen or not d["grasp_success"]:
        return None
    out = {"task": cfg.task, "pose": cfg.pose, "trial": trial,
           "place_physical": bool(d["place_success_physical"]),
           "replay_matches_record": d["failure_stage"] == rec["failure_stage"]}
    for phase in ("grasp", "lift"):
        out[f"{phase}_mm"], out[f"{phase}_deg"] = _error(expected, seen[phase])
    if reobserve:
        on, _ = replay_trial.replay(dataclasses.replace(cfg, reobserve=True), rec,
                                    render_frames=False)
        r = on.selection.get("reobserve", {})
        m = r.get("measured", {})
        out.update({"reobs_used": bool(r.get("used", False)), "reobs_reason": r.get("reason", ""),
                    "reobs_before_mm": m.get("before_mm", np.nan),
                    "reobs_before_deg": m.get("before_deg", np.nan),
                    "reobs_after_mm": m.get("after_mm", np.nan),
                    "reobs_after_deg": m.get("after_deg", np.nan),
                    "place_physical_reobserve": bool(on.place_success_physical)})
    return out


def _stats(v) -> dict:
    v = np.asarray(v, np.float64)
    v = v[np.isfinite(v)]
    return {"n": int(len(v)), "mean": float(v.mean()), "p90": float(np.percentile(v, 90))} \
        if len(v) else {"n": 0}


def summarise(rows: list[dict]) -> list[dict]:
    out = []
    for task in TASKS:
        rs = [r for r in rows if r["task"] == task]
        s = {"task": task, "n": len(rs)}
        for k in ("grasp_mm", "grasp_deg", "lift_mm", "lift_deg"):
            s[k] = _stats([r[k] for r in rs])
        for ok in (True, False):
            s[f"lift_mm_place_{'ok' if ok else 'failed'}"] = _stats(
                [r["lift_mm"] for r in rs if r["place_physical"] == ok])
        if rs and "reobs_after_mm" in rs[0]:
            for k in ("reobs_before_mm", "reobs_before_deg", "reobs_after_mm", "reobs_after_deg"):
                s[k] = _stats([r[k] for r in rs])
            s["place_physical_off"] = sum(r["place_physical"] for r in rs)
            s["place_physical_on"] = sum(r["place_physical_reobserve"] for r in rs)
            s["reobs_used"] = sum(r["reobs_used"] for r in rs)
        out.append(s)
    return out


def reobserve_markdown(summary: list[dict], seed: int, per_cell: int, results: str) -> str:
    """The table of `--reobserve`: the in-hand (= place) error without and with the correction,
    and the physical places of the same replayed trials off and on."""
    lines = [f"# In-hand re-observation on replayed trials (seed {seed})", "",
             f"`python -m experiments.in_hand_motion --seed {seed} --per-cell {per_cell} "
             f"--results {results} --reobserve`: the first {per_cell} trials with a grasp of "
             "each upright and arbitrary cell, replayed with the recorded grasp and place, "
             "re-observation off and on (envs/reobserve.py). Error of the object's pose in the "
             "hand as the place assumes it, against the true one at the re-observation (after "
             "the lift): mean (90th percentile); physical places of the same trials.", "",
             "| task | n | planned: mm | deg | re-observed: mm | deg | correction used | "
             "physical place off | on |", "|---|---|---|---|---|---|---|---|---|"]
    for s in summary:
        if "reobs_after_mm" not in s:
            continue

        def f(k, s=s):
            return _mean_p90(s[k])
        lines.append(f"| {s['task']} | {s['n']} | {f('reobs_before_mm')} | "
                     f"{f('reobs_before_deg')} | {f('reobs_after_mm')} | {f('reobs_after_deg')} | "
                     f"{s['reobs_used']} | {s['place_physical_off']} | "
                     f"{s['place_physical_on']} |")
    return "\n".join(lines) + "\n"


def _mean_p90(v: dict) -> str:
    """A table cell "mean (90th percentile)" of one summary entry, "-" when it has no values."""
    return "-" if not v.get("n") else f"{v['mean']:.1f} ({v['p90']:.1f})"


def results_file(folder: str, task: str, pose: str, seed: int) -> pathlib.Path:
    """The seed's results file of a cell: eval_<task>_<pose>_s<seed>.json(.gz), else an older
    run's eval_<task>_<pose>.json(.gz) whose config has that seed."""
    base = pathlib.Path(folder)
    for js in (base / f"eval_{task}_{pose}_s{seed}.json", base / f"eval_{task}_{pose}.json"):
        for f in (js, evaluation.gz_path(js)):
            if f.is_file() and (f.name.endswith((f"_s{seed}.json", f"_s{seed}.json.gz"))
                                or evaluation.read_results(f)["config"].get("seed") == seed):
                return f
    raise SystemExit(f"no results of seed {seed} for {task} {pose} in {base}: run the "
                     "evaluation of that seed first")


def table_markdown(summary: list[dict], seed: int, per_cell: int) -> str:
    lines = [f"# In-hand motion of the grasped object (test seed {seed}, gpu preset)", "",
             f"`python -m experiments.in_hand_motion --seed {seed} --per-cell {per_cell}`: the "
             "object's pose in the TCP frame against the one the place was planned with "
             "(inv(T_world_tcp_grasp) @ T_world_obj_start), after closing and after the lift; "
             "trials whose grasp held; mean (90th percentile).", "",
             "| task | n | after closing: mm | deg | after the lift: mm | deg | lift mm, place "
             "succeeded | lift mm, place failed |", "|---|---|---|---|---|---|---|---|"]
    for s in summary:
        def f(k, s=s):
            return _mean_p90(s[k])
        lines.append(f"| {s['task']} | {s['n']} | {f('grasp_mm')} | {f('grasp_deg')} | "
                     f"{f('lift_mm')} | {f('lift_deg')} | {f('lift_mm_place_ok')} "
                     f"(n={s['lift_mm_place_ok']['n']}) | {f('lift_mm_place_failed')} "
                     f"(n={s['lift_mm_place_failed']['n']}) |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--results", default="results", help="folder of the evaluation results")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--per-cell", type=int, default=25)
    p.add_argument("--out", default="results")
    p.add_argument("--reobserve", action="store_true",
                   help="also replay with the in-hand re-observation on (place error after it)")
    a = p.parse_args(argv)
    if a.per_cell < 1:
        p.error("--per-cell must be >= 1")
    rows, watch = [], Stopwatch()
    for task in TASKS:
        for pose in POSES:
            js = results_file(a.results, task, pose, a.seed)
            recs = [r for r in evaluation.read_results(js)["records"]
                    if "T_world_tcp_grasp" in r.get("poses", {}) and r["grasp_success"]]
            for r in recs[: a.per_cell]:
                row = measure_trial(str(js), int(r["trial"]), a.reobserve)
                if row is not None:
                    rows.append(row)
            print(f"{task} {pose}: {len(rows)} rows, {watch.elapsed():.0f} s")
    summary = summarise(rows)
    out = pathlib.Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    payload = {"seed": a.seed, "per_cell": a.per_cell, "summary": summary, "rows": rows}
    stem = f"in_hand_motion_reobserve_s{a.seed}" if a.reobserve else "in_hand_motion"
    table = (reobserve_markdown(summary, a.seed, a.per_cell, a.results) if a.reobserve
             else table_markdown(summary, a.seed, a.per_cell))
    for name, text in ((f"{stem}.json", json.dumps(payload, indent=1)), (f"{stem}.md", table)):
        evaluation.write_atomic(out / name, text)
    print(table)
    return payload


if __name__ == "__main__":
    main()
