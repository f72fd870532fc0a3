"""How far does the object move in the hand? Measured by replaying recorded evaluation trials.

    python -m experiments.in_hand_motion [--results results] [--seed 1] [--per-cell 25]
        [--out results]

The policy plans the place from the grasp it chose, assuming the object stays where it was
relative to the gripper: T_tcp_obj = inv(T_world_tcp_grasp) @ T_world_obj_start. For the first
`--per-cell` trials of each upright and arbitrary cell (gpu preset, the seed's committed result
files) whose grasp was chosen, the recorded execution is replayed (`experiments.replay_trial`:
same scene, same chosen poses, deterministic physics), and the object's actual pose in the TCP
frame is read when the fingers have closed ("grasp") and after the lift ("lift": where an in-hand
re-observation would look again). The error of the assumption is reported as a translation (mm)
and a rotation (deg), per task: mean and 90th percentile over the trials whose grasp held, and
split by whether the physical place then succeeded.

Writes results/in_hand_motion.json and .md. Measurement only (nothing is tuned on it).
"""

from __future__ import annotations

import argparse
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


def measure_trial(path: str, trial: int) -> dict | None:
    """Replays one trial; the in-hand error at "grasp" and "lift", or None without a lift."""
    cfg, rec = replay_trial.load_trial(path, trial)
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
    return out


def _stats(v) -> dict:
    v = np.asarray(v, np.float64)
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
        out.append(s)
    return out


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
            v = s[k]
            return "-" if not v.get("n") else f"{v['mean']:.1f} ({v['p90']:.1f})"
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
    a = p.parse_args(argv)
    if a.per_cell < 1:
        p.error("--per-cell must be >= 1")
    rows, watch = [], Stopwatch()
    for task in TASKS:
        for pose in POSES:
            js = pathlib.Path(a.results) / f"eval_{task}_{pose}_s{a.seed}.json"
            js = js if js.is_file() else evaluation.gz_path(js)
            if not js.is_file():
                raise SystemExit(f"{js} is missing: run the evaluation of seed {a.seed} first")
            recs = [r for r in evaluation.read_results(js)["records"]
                    if "T_world_tcp_grasp" in r.get("poses", {}) and r["grasp_success"]]
            for r in recs[: a.per_cell]:
                row = measure_trial(str(js), int(r["trial"]))
                if row is not None:
                    rows.append(row)
            print(f"{task} {pose}: {len(rows)} rows, {watch.elapsed():.0f} s")
    summary = summarise(rows)
    out = pathlib.Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    payload = {"seed": a.seed, "per_cell": a.per_cell, "summary": summary, "rows": rows}
    for name, text in (("in_hand_motion.json", json.dumps(payload, indent=1)),
                       ("in_hand_motion.md", table_markdown(summary, a.seed, a.per_cell))):
        tmp = out / f".{name}.partial"
        tmp.write_text(text)
        tmp.replace(out / name)
    print(table_markdown(summary, a.seed, a.per_cell))
    return payload


if __name__ == "__main__":
    main()
