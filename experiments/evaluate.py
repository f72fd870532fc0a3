"""Evaluate the NDF policy on unseen test instances: success rates with 95% Wilson intervals.

    python -m experiments.evaluate --task mug --pose upright --trials 100 --seed 0 \
        [--workers W] [--preset gpu|cpu|reference] [--no-select] [--grasp-refine] \
        [--log-mcap DIR] [--mesh PATH ...] [--demos DIR] [--weights DIR] [--teleport-only] \
        [--tag NAME]
    python -m experiments.evaluate --task all --pose all --trials 100 --workers 14  # six cells

Phases: (1) workers build scenes and render clouds, (2) the main process solves all trials in
batched jitted calls, (3) workers select, execute and check. Writes
results/eval_<task>_<pose>[_<tag>].json and updates results/RESULTS_TABLE.md; prints the wall time
of each phase. `all` runs every task and/or pose in one process (one compilation, one worker pool).
Headless machines: set MUJOCO_GL=egl (else rendering falls back to ray casting).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

from envs import evaluation
from envs.scene import TASKS


def main(cfg: evaluation.EvalConfig) -> dict:
    """One cell; returns its summary."""
    return run_cells([cfg])[0]


def run_cells(cfgs: list[evaluation.EvalConfig], policy=None) -> list[dict]:
    """Evaluates several cells (same weights and preset) in one process and one worker pool.

    Args:
      cfgs: the cells.
      policy: (params, net_cfg, policy_cfg), or None for `evaluation.load_policy(cfgs[0])`.
    """
    t_all = time.perf_counter()
    params, net_cfg, policy_cfg = policy or evaluation.load_policy(cfgs[0])
    pool = evaluation.worker_pool(max(c.workers for c in cfgs))
    targets: dict = {}
    summaries = []
    try:
        for cfg in cfgs:
            t0 = time.perf_counter()
            key = (cfg.task, cfg.demos)
            if key not in targets:
                targets[key] = evaluation.task_targets(cfg.task, cfg.demos, params, net_cfg,
                                                       policy_cfg)
            records, summary, times = evaluation.evaluate(cfg, params, net_cfg, policy_cfg,
                                                          *targets[key], pool=pool)
            times["total"] = time.perf_counter() - t0
            js, table = evaluation.write_results(cfg, records, summary, times)
            print(f"== {cfg.task} {cfg.pose}")
            print(json.dumps(summary, indent=1))
            print("  ".join(f"{phase} {s:.1f} s" for phase, s in times.items()))
            print(f"wrote {js} and {table}")
            summaries.append(summary)
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    if len(cfgs) > 1:
        print(f"all {len(cfgs)} cells: {time.perf_counter() - t_all:.1f} s wall")
        for cfg, s in zip(cfgs, summaries, strict=True):
            print(f"{cfg.task:6s} {cfg.pose:9s} grasp {s['grasp']['rate']:.2f}  overall teleport "
                  f"{s['overall_teleport']['rate']:.2f}  physical "
                  f"{s['overall_physical']['rate']:.2f}  failures {s['failures']}")
    return summaries


def expand(cfg: evaluation.EvalConfig, task: str, pose: str) -> list[evaluation.EvalConfig]:
    """The cells of `--task` x `--pose` ("all" = every task / pose)."""
    tasks = TASKS if task == "all" else (task,)
    poses = evaluation.POSE_MODES if pose == "all" else (pose,)
    return [dataclasses.replace(cfg, task=t, pose=p) for t in tasks for p in poses]


def parse_args(argv=None) -> list[evaluation.EvalConfig]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="mug", choices=(*TASKS, "all"))
    p.add_argument("--pose", default="upright", choices=(*evaluation.POSE_MODES, "all"))
    p.add_argument("--trials", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--preset", default="gpu", choices=("gpu", "cpu", "reference"))
    p.add_argument("--no-select", action="store_true", help="lowest energy, no selection")
    p.add_argument("--grasp-refine", action="store_true", help="grasp post-process on")
    p.add_argument("--teleport-only", action="store_true", help="skip the physical execution")
    p.add_argument("--log-mcap", default="", help="folder for one MCAP log per trial")
    p.add_argument("--mesh", nargs="*", default=[], help="external test meshes (OBJ/STL/PLY)")
    p.add_argument("--demos", default="", help="demo folder (default demos/<task>)")
    p.add_argument("--weights", default="", help="weights folder (default shipped)")
    p.add_argument("--out-dir", default="results")
    p.add_argument("--tag", default="", help="suffix of the result files")
    p.add_argument("--render-backend", default="gl", choices=("gl", "raycast"))
    p.add_argument("--solve-chunk", type=int, default=None, help="trials per jitted call")
    p.add_argument("--max-ik-checks", type=int, default=24, help="per episode, in the selection")
    p.add_argument("--place-frame", default=None, choices=("object", "query"),
                   help="origin of the place query frame (default: the policy's, object)")
    a = p.parse_args(argv)
    if a.mesh and a.task == "all":
        p.error("--mesh needs one --task (the category of the meshes)")
    cfg = evaluation.EvalConfig(
        task=TASKS[0], pose=evaluation.POSE_MODES[0], trials=a.trials, seed=a.seed,
        workers=a.workers,
        preset=a.preset, select=not a.no_select, grasp_refine=True if a.grasp_refine else None,
        physical=not a.teleport_only, meshes=tuple(a.mesh), demos=a.demos, weights=a.weights,
        log_mcap=a.log_mcap, out_dir=a.out_dir, tag=a.tag, render_backend=a.render_backend,
        solve_chunk=a.solve_chunk, max_ik_checks=a.max_ik_checks, place_frame=a.place_frame)
    return expand(cfg, a.task, a.pose)


if __name__ == "__main__":
    run_cells(parse_args())
