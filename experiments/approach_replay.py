"""Does choosing the approach by simulation help? Recorded trials replayed physically (seed 0).

    python -m experiments.approach_replay results/eval_v3_seed0/eval_mug_upright.json.gz \
        [--first 0 --n 25] [--only all|failed|hung] [--all-variants] [--search-robust-m 0.005] \
        [--carry weld|rigid] [--block-mm 0] [--reobserve] [--cache DIR] [--out F.json]

For each recorded development-seed trial whose grasp held and whose place was executed and
physically checked (`sim_check_agreement._trials`), the cloud is rendered again as in the
evaluation (or read from `--cache`, the folder `experiments.sim_check_agreement --cache`
writes), the object reconstructed from it (`envs.sim_check`), and the recorded chosen place
searched over the task's approach variants (`envs.approach_search.check_candidates`, C MuJoCo).
The trial is then replayed physically (`experiments.replay_trial.replay`: same scene, grasp and
place) twice: with the recorded (nominal) approach, and with the chosen variant's pre-place
offset and release (the recorded place poses moved by its release shift). Where the chosen
variant is the nominal one the two executions are the same and the second is not run. With
`--reobserve`, both executions run with the in-hand re-observation on (envs/reobserve.py: the
place re-aimed for the object as it sits in the hand after the lift, the variant's pre-place
offset kept).

With `--all-variants`, every variant is also replayed physically (a diagnostic of what the
variant set could give, measured with the true outcome; not something the policy can do).

Only the recorded candidate is searched (the file holds no other), so the simulated check's
ordering of candidates plays no part: this measures the approach choice alone. Prints and writes
the physical places off and on, how often a non-nominal variant was chosen, and the search's
wall time per trial.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import pathlib
import time

import numpy as np

from envs import approach_search, evaluation, sim_check
from experiments import replay_trial, sim_check_agreement


def variant_record(rec: dict, v) -> dict:
    """The record with an approach variant: the place poses moved by its release shift, its
    pre-place offset recorded for the replay."""
    out = copy.deepcopy(rec)
    for k in ("T_world_tcp_place", "T_world_obj_place"):
        T = np.asarray(out["poses"][k], np.float64)
        T[:3, 3] += v.release_shift_world
        out["poses"][k] = T.tolist()
    out["selection"]["preplace_offset_world"] = np.asarray(v.preplace_offset_world).tolist()
    return out


def _parse(argv) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("results")
    p.add_argument("--first", type=int, default=0, help="skip this many eligible trials")
    p.add_argument("--n", type=int, default=25, help="eligible trials to replay")
    p.add_argument("--only", default="all", choices=("all", "failed", "hung"),
                   help="all eligible trials, or only those whose recorded place did not hang "
                        "(or did)")
    p.add_argument("--search-robust-m", type=float,
                   default=sim_check.SimCheckConfig.search_robust_m)
    p.add_argument("--carry", default=sim_check.SimCheckConfig.carry,
                   choices=("weld", "rigid"), help="SimCheckConfig.carry of the search")
    p.add_argument("--block-mm", type=float, default=0.0,
                   help="SimCheckConfig.block_depth_m of the search, mm (carry rigid)")
    p.add_argument("--reobserve", action="store_true",
                   help="replay with the in-hand re-observation on (both executions)")
    p.add_argument("--cache", default="", help="clouds and grids of sim_check_agreement --cache")
    p.add_argument("--all-variants", action="store_true",
                   help="also replay every variant physically (diagnostic)")
    p.add_argument("--out", default="")
    return p.parse_args(argv)


def main(argv=None) -> dict:
    import ndfjax

    a = _parse(argv)
    cfg, recs = sim_check_agreement._trials(pathlib.Path(a.results))
    if a.reobserve:
        cfg = dataclasses.replace(cfg, reobserve=True)
    if a.only != "all":
        recs = [r for r in recs if bool(r["place_success_physical"]) == (a.only == "hung")]
    scfg = sim_check.SimCheckConfig(enabled=True, approach_search=True,
                                    search_robust_m=a.search_robust_m, carry=a.carry,
                                    block_depth_m=1e-3 * a.block_mm)
    net_cfg, params = ndfjax.load_pretrained(cfg.weights or None)
    specs = evaluation.make_trials(cfg.task, cfg.pose, cfg.trials, cfg.seed, cfg.meshes,
                                   cfg.up_axis)
    wcfg = evaluation.WorkerConfig(n_cloud_points=sim_check_agreement._cloud_points(cfg),
                                   render_backend=cfg.render_backend)
    rows = []
    for rec in recs[a.first:a.first + a.n]:
        spec = specs[rec["trial"]]
        scene, T0, _ = evaluation.build_trial_scene(spec)
        t = time.perf_counter()
        cloud, grid, why = sim_check_agreement._cloud_and_grid(a, spec, scene, wcfg, params,
                                                               net_cfg, scfg)
        if cloud is None:
            rows.append({"trial": rec["trial"], "error": why})
            continue
        obj = sim_check.object_from_grid(sim_check.with_cloud(grid, cloud, scfg.cloud_min_points),
                                         scfg)
        t_rec = time.perf_counter() - t
        T_rel = np.asarray(rec["poses"]["T_world_obj_place"]) @ np.linalg.inv(T0)
        t = time.perf_counter()
        rank, summ, choice = approach_search.check_candidates(scene.cfg, cfg.task, obj,
                                                              T_rel[None], np.zeros(1), scfg)
        t_search = time.perf_counter() - t
        t = time.perf_counter()
        off, _ = replay_trial.replay(cfg, rec, render_frames=False)
        name = choice.name(0)
        on = off
        if name != "nominal":
            v = choice.variants[int(choice.variant_index[0])]
            on, _ = replay_trial.replay(cfg, variant_record(rec, v), render_frames=False)
        rows.append({"trial": rec["trial"], "recorded": bool(rec["place_success_physical"]),
                     "off": bool(off.place_success_physical),
                     "on": bool(on.place_success_physical), "variant": name,
                     "passed": bool(rank[0] == sim_check.RANK_PASSED),
                     "confirmed": summ["confirmed"]["0"], "score": summ["score"]["0"],
                     "runs": summ["n_runs"], "detail_off": off.detail, "detail_on": on.detail,
                     "reobserve_used_off": bool(off.selection.get("reobserve", {}).get("used")),
                     "reobserve_used_on": bool(on.selection.get("reobserve", {}).get("used")),
                     "reobserve_reason": off.selection.get("reobserve", {}).get("reason"),
                     "reconstruct_s": t_rec, "search_s": t_search,
                     "replay_s": time.perf_counter() - t})
        if a.all_variants:
            rows[-1]["physical_by_variant"] = {
                v.name: bool(replay_trial.replay(cfg, variant_record(rec, v),
                                                 render_frames=False)[0].place_success_physical)
                for v in choice.variants}
        print(json.dumps(rows[-1]), flush=True)
    ok = [r for r in rows if "error" not in r]
    out = {"results": a.results, "config": vars(a), "n": len(ok), "errors": len(rows) - len(ok),
           "recorded": sum(r["recorded"] for r in ok), "off": sum(r["off"] for r in ok),
           "on": sum(r["on"] for r in ok),
           "non_nominal": sum(r["variant"] != "nominal" for r in ok),
           "search_s_mean": float(np.mean([r["search_s"] for r in ok])) if ok else 0.0,
           "runs_per_trial": ok[0]["runs"] if ok else 0, "rows": rows}
    if a.all_variants and ok:
        names = list(ok[0]["physical_by_variant"])
        out["physical_by_variant"] = {n: sum(r["physical_by_variant"][n] for r in ok)
                                      for n in names}
        out["any_variant"] = sum(any(r["physical_by_variant"].values()) for r in ok)
    print(json.dumps({k: v for k, v in out.items() if k != "rows"}))
    if a.out:
        evaluation.write_atomic(pathlib.Path(a.out), json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
