"""Throughput of the simulated place check: candidates per second, C MuJoCo and MJX.

    python -m experiments.bench_sim_check results/eval_v3_seed0/eval_mug_upright.json.gz \
        [--trial 2] [--k 8] [--max-boxes 64] [--settle-s 1.5] [--backends c mjx]

One recorded trial (development seed) is rebuilt and its cloud rendered as in the evaluation;
the object is reconstructed from the cloud (`envs.sim_check.reconstruct_object`), and `--k`
candidates (the recorded place, then copies moved by up to 1 cm, seeded) are simulated by each
backend. MJX is timed twice: the first call includes the jit compile, the second is the
steady-state rate. Prints one JSON line per backend (and the load average).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import numpy as np

from envs import evaluation, policy_env, sim_check
from experiments import sim_check_agreement
from experiments.sim_check_agreement import _cloud_points


def main(argv=None) -> list[dict]:
    import ndfjax

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("results")
    p.add_argument("--trial", type=int, default=2)
    p.add_argument("--k", type=int, default=8)
    p.add_argument("--max-boxes", type=int, default=64)
    p.add_argument("--settle-s", type=float, default=1.5)
    p.add_argument("--backends", nargs="+", default=["c", "mjx"], choices=("c", "mjx"))
    a = p.parse_args(argv)
    cfg, recs = sim_check_agreement._trials(a.results)
    rec = next(r for r in recs if r["trial"] == a.trial)
    spec = evaluation.make_trials(cfg.task, cfg.pose, cfg.trials, cfg.seed, cfg.meshes,
                                  cfg.up_axis)[a.trial]
    scene, T0, _ = evaluation.build_trial_scene(spec)
    wcfg = evaluation.WorkerConfig(n_cloud_points=_cloud_points(cfg),
                                   render_backend=cfg.render_backend)
    obs, _ = policy_env.observe(scene, evaluation._render_cfg(wcfg), evaluation._render_seed(spec))
    t0 = time.perf_counter()

    def progress(what):  # where the time goes, even if a time box stops the run
        print(f"[{time.perf_counter() - t0:7.1f} s] {what}", file=sys.stderr, flush=True)

    net_cfg, params = ndfjax.load_pretrained()
    base = sim_check.SimCheckConfig(max_boxes=a.max_boxes, settle_s=a.settle_s)
    obj = sim_check.reconstruct_object(params, net_cfg, np.asarray(obs.points_world), base)
    progress(f"reconstructed the object: {len(obj.pieces)} convex pieces")
    T_rel = np.asarray(rec["poses"]["T_world_obj_place"]) @ np.linalg.inv(T0)
    T = np.repeat((T_rel @ obj.T_world_body)[None], a.k, axis=0)
    T[1:, :3, 3] += np.random.default_rng(0).uniform(-0.01, 0.01, (a.k - 1, 3))
    approach = policy_env.preplace_offset(scene, cfg.task)
    rows = []
    for backend in a.backends:
        c = dataclasses.replace(base, backend=backend)
        cm = sim_check.build_model(scene.cfg, cfg.task, obj, c,
                                   c.max_boxes if backend == "mjx" else None)
        progress(f"{backend}: model built")
        times, outs = [], None
        for i in range(2 if backend == "mjx" else 1):
            t = time.perf_counter()
            outs = sim_check.simulate(cm, T, approach, scene.cfg, cfg.task, c)
            times.append(time.perf_counter() - t)
            progress(f"{backend}: call {i + 1} of {a.k} candidates took {times[-1]:.1f} s"
                     + (" (compiles)" if backend == "mjx" and i == 0 else ""))
        row = {"backend": backend, "k": a.k, "n_boxes": len(obj.pieces),
               "padded_to": c.max_boxes if backend == "mjx" else len(obj.pieces),
               "sim_s_each": c.settle_s + c.approach_s, "first_call_s": times[0],
               "steady_s": times[-1], "candidates_per_s": a.k / times[-1],
               "passed": [o.success for o in outs], "loadavg": os.getloadavg()}
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


if __name__ == "__main__":
    main()
