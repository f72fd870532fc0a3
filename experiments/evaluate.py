"""Evaluate the NDF policy on unseen test instances: success rates with 95% Wilson intervals.

    python -m experiments.evaluate --task mug --pose upright --trials 100 --seed 0 \
        [--workers W] [--preset gpu|cpu] [--no-select] [--grasp-refine] [--log-mcap DIR] \
        [--mesh PATH ...] [--demos DIR] [--weights DIR] [--teleport-only] [--tag NAME]

Phases: (1) workers build scenes and render clouds, (2) the main process solves all trials in
batched jitted calls, (3) workers select, execute and check. Writes
results/eval_<task>_<pose>[_<tag>].json and updates results/RESULTS_TABLE.md; prints the wall time
of each phase. Headless machines: set MUJOCO_GL=egl (else rendering falls back to ray casting).
"""

from __future__ import annotations

import argparse
import json
import time

from envs import evaluation


def main(cfg: evaluation.EvalConfig) -> dict:
    t0 = time.perf_counter()
    records, summary, times = evaluation.evaluate(cfg)
    js, table = evaluation.write_results(cfg, records, summary, times)
    times["total"] = time.perf_counter() - t0
    print(json.dumps({k: summary[k] for k in summary}, indent=1))
    for phase, s in times.items():
        print(f"phase {phase}: {s:.1f} s")
    print(f"wrote {js} and {table}")
    return summary


def parse_args(argv=None) -> evaluation.EvalConfig:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="mug", choices=("mug", "bowl", "bottle"))
    p.add_argument("--pose", default="upright", choices=evaluation.POSE_MODES)
    p.add_argument("--trials", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--preset", default="gpu", choices=("gpu", "cpu"))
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
    a = p.parse_args(argv)
    return evaluation.EvalConfig(
        task=a.task, pose=a.pose, trials=a.trials, seed=a.seed, workers=a.workers,
        preset=a.preset, select=not a.no_select, grasp_refine=True if a.grasp_refine else None,
        physical=not a.teleport_only, meshes=tuple(a.mesh), demos=a.demos, weights=a.weights,
        log_mcap=a.log_mcap, out_dir=a.out_dir, tag=a.tag, render_backend=a.render_backend,
        solve_chunk=a.solve_chunk)


if __name__ == "__main__":
    main(parse_args())
