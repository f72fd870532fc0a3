"""How often does the simulated place check agree with the physical outcome? (recorded trials)

    python -m experiments.sim_check_agreement results/eval_v3_seed0/eval_mug_upright.json.gz \
        [--first 0 --n 20] [--level 0.2] [--approach-m 0.04 0.12] [--backend c|mjx] [--out F.json]

For each recorded trial (development seed only) whose place was executed and physically checked,
the trial's scene is rebuilt from the file's config, the cloud rendered again as in the
evaluation (same render seed, the preset's point count), the object reconstructed from that
cloud alone (`envs.sim_check.reconstruct_object`, shipped weights) and the recorded chosen place
(T_rel = T_world_obj_place @ inv(T_world_obj_start)) checked in simulation
(`envs.sim_check.check_candidates`), once per `--approach-m` (one reconstruction for all).
Prints and writes the confusion matrix of each against the recorded physical place outcome,
and the wall time of the reconstruction and of the simulation.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

import numpy as np

from envs import evaluation, policy_env, sim_check


def _trials(path: str | pathlib.Path, dev_only: bool = True):
    """(EvalConfig, the records whose grasp held and whose place was executed and physically
    checked) of a results file; dev_only: refuse a file of another seed than the development
    seed (what tunes or chooses; a report of a fixed setting may pass False)."""
    try:
        payload = evaluation.read_results(path)
    except (FileNotFoundError, ValueError) as err:  # what is wrong, without a traceback
        raise SystemExit(str(err)) from None
    cfg = evaluation.config_of(payload)
    if dev_only and cfg.seed != evaluation.DEV_SEED:
        raise SystemExit(f"{path} is seed {cfg.seed}: measure on the development seed "
                         f"{evaluation.DEV_SEED} only")
    recs = [r for r in payload["records"] if r.get("grasp_success")
            and (r.get("place_success_physical") or r.get("failure_stage") == "place_miss")
            and "T_world_obj_place" in r.get("poses", {})]
    return cfg, recs


def _cloud_points(cfg: evaluation.EvalConfig) -> int:
    """The cloud size the trial was solved from (its preset's)."""
    from ndfjax import policy

    return policy.PolicyConfig.preset(cfg.preset).n_cloud_points


def _key(c: sim_check.SimCheckConfig) -> str:
    return f"sim_cloud{c.cloud_min_points}_approach{c.approach_m:g}_robust{c.robust_m:g}"


def _cloud_and_grid(a, spec, scene, wcfg, params, net_cfg, scfg):
    """(cloud, network grid, "") of a trial, from --cache when there; (None, None, why) when
    the object is not seen."""
    from ndfjax import reconstruct

    path = pathlib.Path(a.cache) / f"trial{spec.index:04d}_level{scfg.level:g}.npz" \
        if a.cache else None
    if path is not None and path.is_file():
        z = np.load(path)
        return z["cloud"], reconstruct.Grid(z["occ"], z["lo"], float(z["spacing"])), ""
    obs, why = policy_env.observe(scene, evaluation._render_cfg(wcfg),
                                  evaluation._render_seed(spec))
    if obs is None:
        return None, None, why
    cloud = np.asarray(obs.points_world)
    grid = sim_check.network_grid(params, net_cfg, cloud, scfg)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.stem}.partial.npz")
        np.savez(tmp, cloud=cloud, occ=grid.occ, lo=grid.lo, spacing=grid.spacing)
        tmp.replace(path)
    return cloud, grid, ""


def main(argv=None) -> dict:
    import ndfjax

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("results")
    p.add_argument("--first", type=int, default=0, help="skip this many eligible trials")
    p.add_argument("--n", type=int, default=20, help="eligible trials to check")
    p.add_argument("--level", type=float, default=sim_check.SimCheckConfig.level)
    p.add_argument("--approach-m", type=float, nargs="+",
                   default=[sim_check.SimCheckConfig.approach_m])
    p.add_argument("--cloud-min-points", type=int, nargs="+",
                   default=[sim_check.SimCheckConfig.cloud_min_points],
                   help="variants: cells with this many cloud points are occupied (0: network)")
    p.add_argument("--robust-m", type=float, nargs="+",
                   default=[sim_check.SimCheckConfig.robust_m],
                   help="variants: also simulate each place moved by +- this (m) per axis")
    p.add_argument("--settle-s", type=float, default=sim_check.SimCheckConfig.settle_s)
    p.add_argument("--cache", default="", help="folder for the trials' clouds and grids "
                   "(reused by later runs with the same level)")
    p.add_argument("--backend", default="c", choices=("c", "mjx"))
    p.add_argument("--out", default="")
    a = p.parse_args(argv)
    cfg, recs = _trials(pathlib.Path(a.results))
    scfgs = [sim_check.SimCheckConfig(enabled=True, level=a.level, approach_m=m,
                                      cloud_min_points=c, robust_m=r, settle_s=a.settle_s,
                                      backend=a.backend)
             for c in a.cloud_min_points for m in a.approach_m for r in a.robust_m]
    net_cfg, params = ndfjax.load_pretrained(cfg.weights or None)
    specs = evaluation.make_trials(cfg.task, cfg.pose, cfg.trials, cfg.seed, cfg.meshes,
                                   cfg.up_axis)
    wcfg = evaluation.WorkerConfig(n_cloud_points=_cloud_points(cfg),
                                   render_backend=cfg.render_backend)
    rows, t_rec, t_sim = [], 0.0, 0.0
    for rec in recs[a.first:a.first + a.n]:
        spec = specs[rec["trial"]]
        scene, T0, _ = evaluation.build_trial_scene(spec)
        if not np.allclose(T0, rec["poses"]["T_world_obj_start"], atol=1e-9):
            rows.append({"trial": rec["trial"], "error": "start pose differs"})
            continue
        t = time.perf_counter()
        cloud, grid, why = _cloud_and_grid(a, spec, scene, wcfg, params, net_cfg, scfgs[0])
        if cloud is None:
            rows.append({"trial": rec["trial"], "error": why})
            continue
        objs = {c: sim_check.object_from_grid(sim_check.with_cloud(grid, cloud, c), scfgs[0])
                for c in a.cloud_min_points}
        t_rec += time.perf_counter() - t
        T_rel = np.asarray(rec["poses"]["T_world_obj_place"]) @ np.linalg.inv(T0)
        row = {"trial": rec["trial"], "physical": bool(rec["place_success_physical"]),
               "n_boxes": {c: len(o.pieces) for c, o in objs.items()},
               "detail": rec.get("detail", "")}
        for c in scfgs:
            t = time.perf_counter()
            rank, summ = sim_check.check_candidates(scene.cfg, cfg.task, objs[c.cloud_min_points],
                                                    T_rel[None], np.zeros(1), c)
            t_sim += time.perf_counter() - t
            row[_key(c)] = bool(rank[0] == sim_check.RANK_PASSED)
            row["reason_" + _key(c)] = summ["reasons"]["0"]
        rows.append(row)
        print(json.dumps(rows[-1]), flush=True)
    ok = [r for r in rows if "error" not in r]
    cm = {_key(c): {f"phys_{ph}_sim_{sm}": sum(r["physical"] == ph and r[_key(c)] == sm
                                               for r in ok)
                    for ph in (True, False) for sm in (True, False)} for c in scfgs}
    out = {"results": a.results, "config": vars(a), "confusion": cm, "n": len(ok),
           "errors": len(rows) - len(ok), "render_and_network_s": t_rec, "simulate_s": t_sim,
           "candidates_simulated": len(ok) * len(scfgs),
           "rows": rows}
    print(json.dumps({k: v for k, v in out.items() if k != "rows"}))
    if a.out:
        evaluation.write_atomic(pathlib.Path(a.out), json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
