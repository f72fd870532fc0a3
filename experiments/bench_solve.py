"""Wall time of the policy's solve (grasp + place) on this machine, per task.

    python -m experiments.bench_solve [--preset auto|cpu-bf16|cpu|...] [--tasks mug bowl bottle] \
        [--repeats 3] [--policy-set grasp_opt.n_starts=16 ...] [--json PATH]

For each task: the shipped demos' targets, then `ndfjax.policy.solve_trial` (the main job's
solve: one trial, `PolicyConfig.solve_chunk` of the preset) on the first demo's recorded cloud,
`--repeats` times with different keys. The first call includes compilation; the others are the
steady cost. Each call's best grasp and place energies are recorded too, so that settings can be
compared on what they find (across keys, the spread of one setting is its noise). The cloud is a
demonstration's, not a test object's: this measures time and energies, not success (success of
a setting is measured with `experiments.evaluate --policy-set` on the
development seed, BENCHMARKS.md).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys

import numpy as np


def bench(tasks, preset: str, policy_set, repeats: int) -> list[dict]:
    import jax

    from envs import evaluation, policy_env
    from envs.timing import Stopwatch
    from ndfjax import policy, pretrained

    net_cfg, params = pretrained.load_pretrained()
    cfg = evaluation.policy_overrides(policy.PolicyConfig.preset(preset), policy_set)
    rows = []
    for task in tasks:
        folder = evaluation.demos_folder(task)
        targets, T_fix = evaluation.task_targets(task, folder, params, net_cfg, cfg)
        cloud = policy_env.load_demo_set(folder, task).clouds_world[0]
        times, grasp_e, place_e = [], [], []
        for r in range(repeats):
            watch = Stopwatch()
            sol = policy.solve_trial(params, net_cfg, cfg, targets, cloud, T_fix,
                                     policy.trial_key(0, r))
            jax.block_until_ready(sol)
            times.append(watch.elapsed())
            grasp_e.append(float(np.min(sol.grasp_energy)))
            place_e.append(float(np.min(sol.place_energy)))
        steady = times[1:] or times
        rows.append(dict(task=task, first_s=times[0], steady_median_s=statistics.median(steady),
                         times_s=times, best_grasp_energy=grasp_e, best_place_energy=place_e))
        print(f"{task:>7}: first call {times[0]:.1f} s (compilation included), then "
              + ", ".join(f"{t:.1f}" for t in times[1:]) + " s", flush=True)
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.bench_solve",
                                description=__doc__.splitlines()[0])
    from envs import tasks as tasks_lib
    from experiments import compile_cache
    from ndfjax import policy

    p.add_argument("--preset", default=policy.AUTO, choices=(policy.AUTO, *policy.PRESETS),
                   help="default auto: the main job's choice on this machine")

    p.add_argument("--tasks", nargs="+", default=list(tasks_lib.PAPER_TASKS),
                   choices=tasks_lib.names())
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--policy-set", nargs="+", default=[], metavar="FIELD=VALUE")
    p.add_argument("--json", default=None)
    compile_cache.add_argument(p, default=compile_cache.OFF)  # it times the compilation
    a = p.parse_args(argv)
    if a.repeats < 1:
        p.error("--repeats must be >= 1")
    try:
        cache = compile_cache.enable(a.compile_cache)
    except ValueError as err:
        p.error(str(err))
    import jax

    preset, why = policy.resolve_preset(a.preset)
    print(f"preset {preset!r} ({why})")
    rows = bench(a.tasks, preset, a.policy_set, a.repeats)
    out = dict(preset=preset, policy_set=a.policy_set, compile_cache=cache,
               device=str(jax.devices()[0]),
               cpu_count=os.cpu_count(), load_avg=os.getloadavg(), rows=rows)
    if a.json:
        from ndfjax.checkpoint import atomic_write_bytes

        atomic_write_bytes(a.json, json.dumps(out, indent=1).encode())
        print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
