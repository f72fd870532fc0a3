"""Re-run the teleport place check (upright required for bowl and bottle, and the reference's lax
check) on the chosen place poses of earlier evaluation files, without re-solving.

    python scripts/rescore_teleport.py results/eval_v3_seed0 [--out FILE]

For files written before the upright rule existed (results/eval_v3_seed0/: seed 0, the
development seed). Each trial's scene is rebuilt from the file's config (same instance and start
pose: the rebuild is checked against the recorded start), the object is teleported to the
recorded `T_world_obj_place` and `envs.tasks.check_place_teleport` runs as in the evaluation.
Grasp success stays as recorded (physical). Writes a JSON of per-cell counts: recorded teleport,
re-checked strict and lax, and the trials whose verdict changed.
"""

from __future__ import annotations

import argparse
import json
import pathlib

import numpy as np

from envs import evaluation, tasks


def rescore_file(path: pathlib.Path) -> dict:
    payload = evaluation.read_results(path)
    cfg = payload["config"]
    specs = evaluation.make_trials(cfg["task"], cfg["pose"], cfg["trials"], cfg["seed"],
                                   tuple(cfg.get("meshes", ())))
    out = {"n": 0, "grasp": 0, "overall_recorded": 0, "overall_strict": 0, "overall_lax": 0,
           "changed": []}
    for rec in payload["records"]:
        out["n"] += 1
        out["grasp"] += bool(rec["grasp_success"])
        out["overall_recorded"] += bool(rec["success_teleport"])
        T_place = rec.get("poses", {}).get("T_world_obj_place")
        if T_place is None:
            continue  # failed before selection: no place to check, counts as a failure
        scene, T0, _ = evaluation.build_trial_scene(specs[rec["trial"]])
        if not np.allclose(T0, rec["poses"]["T_world_obj_start"], atol=1e-9):
            raise SystemExit(f"{path} trial {rec['trial']}: the rebuilt start differs")
        chk = tasks.check_place_teleport(scene, cfg["task"], np.asarray(T_place))
        g = bool(rec["grasp_success"])
        out["overall_strict"] += g and chk.success
        out["overall_lax"] += g and chk.success_lax
        if bool(chk.success) != bool(rec["place_success_teleport"]):
            out["changed"].append({"trial": rec["trial"], "recorded": rec["place_success_teleport"],
                                   "now": bool(chk.success), "reason": chk.reason,
                                   "tilt_deg": round(chk.tilt_deg, 1)})
    return out


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("folder")
    p.add_argument("--out", default="")
    a = p.parse_args(argv)
    folder = pathlib.Path(a.folder)
    files = sorted(folder.glob("eval_*.json")) + sorted(folder.glob("eval_*.json.gz"))
    res = {f.name.split(".")[0]: rescore_file(f) for f in files if "noselect" not in f.name}
    for name, r in res.items():
        print(f"{name}: n {r['n']} grasp {r['grasp']} overall teleport recorded "
              f"{r['overall_recorded']} / strict {r['overall_strict']} / lax {r['overall_lax']}; "
              f"changed {[(c['trial'], c['reason'], c['tilt_deg']) for c in r['changed']]}")
    out = pathlib.Path(a.out or folder / "rescored_teleport.json")
    evaluation.write_atomic(out, json.dumps(res, indent=1))
    print(f"wrote {out}")
    return res


if __name__ == "__main__":
    main()
