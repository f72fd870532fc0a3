"""Which simulation of the carried approach predicts the physical outcome? (seed 0, diagnostic)

    python -m experiments.carry_agreement results/eval_v3_seed0/eval_mug_upright.json.gz \
        --phys results/approach_search_dev/replay_failed_all.json \
               results/approach_search_dev/replay_hung_all.json \
        --cache /tmp/hang/cache [--block-mm 3 6 10] [--inhand F.json] [--true-shape] \
        [--twin [--only-twin]] [--out F.json]

`experiments.approach_replay --all-variants` replayed every approach variant of the mug
physically on the development seed's recorded upright places (the true outcome of each
(trial, variant)). This program simulates the same (trial, variant) pairs on the reconstructed
object (`envs.sim_check`, C MuJoCo, the recorded place, no shifts) under several models and
counts how often the simulated verdict agrees with the physical one:

* carry models (`SimCheckConfig.carry`, `block_depth_m`): "weld" (the check's compliant weld to
  a mocap carrier), "weld_stiff" (the same weld with the scene's grip impedance, solimp 0.99),
  "rigid" (the body set on the line every step, released at rest at the place), and
  "rigid_block<mm>" (rigid, stopped and released where the object would penetrate the static
  scene deeper than that: the hand blocked);
* object pose in the hand: "planned" (the place as planned: the object rigid with the hand since
  the pre-grasp view, what the check simulates) or "lift" (the object's TRUE pose in the hand
  after the lift, read in a physical replay: a stand-in for the in-hand re-observation, whose
  error on mugs is 1.1 mm / 1.2 deg, results/in_hand_motion_reobserve_s0.md). "lift" uses the
  true pose, so it is a diagnostic of what a re-observed check could see, not a policy.

With `--twin` the policy's own execution is also simulated on the reconstruction (envs/twin.py:
the robot grasps, lifts and places the reconstructed object as the physical episode does, from
the recorded grasp, the variant's place and pre-place offset; model key "twin/planned");
`--only-twin` skips the carrier models (and the penetration depths).

With `--true-shape` the simulated object is the TRUE object's collision pieces (the scene's, at
its true start pose) instead of the reconstruction: privileged, a diagnostic of whether the
disagreement comes from the reconstructed shape or from the simulated motion.

Per model and pose: confusion counts (hung / not, passed / failed) per variant and over all,
and what choosing "the first variant the simulation passes, in the task's order" (the nominal
when it passes) would hang physically. Also the deepest penetration of the rigid carry into the
static scene along each line ("depth"), to judge a threshold rule. Measurement only; never run
on seeds other than the development seed (`sim_check_agreement._trials` refuses).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import time

import mujoco
import numpy as np

from envs import approach_search, evaluation, pipeline, robot, sim_check, tasks, twin
from envs import scene as scene_lib
from experiments import approach_replay, replay_trial, sim_check_agreement

# The scene's grip weld impedance (envs/scene.py hold_object): the stiff-weld model.
STIFF_SOLIMP = (0.99, 0.999, 0.001, 0.5, 2.0)


class _Lifted(Exception):
    pass


def lift_pose(cfg: evaluation.EvalConfig, rec: dict) -> list | None:
    """The object's true pose in the TCP frame after the lift (physical replay, stopped there),
    or None when the replay does not reach it."""
    seen = {}

    def on_phase(name, scene):
        if name == "lift":
            idx = robot.robot_index(scene.model)
            T_tcp = robot.site_pose(scene.data, idx.tcp_site)
            seen["T"] = np.linalg.inv(T_tcp) @ scene_lib.get_object_pose(scene)
            raise _Lifted

    try:
        replay_trial.replay(dataclasses.replace(cfg, reobserve=False), rec, on_phase=on_phase,
                            render_frames=False)
    except _Lifted:
        pass
    return seen["T"].tolist() if "T" in seen else None


def true_object(asset, T_world_obj: np.ndarray) -> sim_check.SimObject:
    """The true object's collision pieces as a SimObject (body frame world-aligned at the
    object's origin; mesh pieces' vertices moved into it). Privileged: diagnostics only."""
    R0, t0 = T_world_obj[:3, :3], T_world_obj[:3, 3]
    pieces = []
    for p in asset.pieces:
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, np.asarray(p.quat, np.float64))
        R = R0 @ R.reshape(3, 3)
        if p.kind == "mesh":
            v = np.asarray(p.vertices, np.float64) @ R.T + R0 @ np.asarray(p.pos, np.float64)
            pieces.append(dataclasses.replace(p, pos=np.zeros(3), quat=np.array([1.0, 0, 0, 0]),
                                              vertices=v))
            continue
        q = np.zeros(4)
        mujoco.mju_mat2Quat(q, np.ascontiguousarray(R).reshape(9))
        pieces.append(dataclasses.replace(p, pos=R0 @ np.asarray(p.pos, np.float64), quat=q))
    T = np.eye(4)
    T[:3, 3] = t0
    return sim_check.SimObject(tuple(pieces), T, 0.0)


def line_depth(cm: sim_check.CheckModel, q_start: np.ndarray, q_place: np.ndarray,
               n: int) -> float:
    """The deepest penetration (m) of the object set on the line at n poses (rigid carry)."""
    d = mujoco.MjData(cm.model)
    a = cm.qpos_adr
    d.qpos[a:a + 7] = q_place
    deepest = 0.0
    for i in range(n):
        s = (i + 1) / n
        d.qpos[a:a + 3] = (1 - s) * q_start[:3] + s * q_place[:3]
        mujoco.mj_forward(cm.model, d)
        deepest = max(deepest, sim_check.static_depth(cm, d))
    return deepest


def twin_verdicts(scene_cfg, task: str, grid, obj: sim_check.SimObject, level: float,
                  rec: dict, T_rel: np.ndarray, variants) -> tuple[dict, dict, str]:
    """({variant: twin success}, {variant: failure "stage/reason"}, mass source) of one trial:
    the recorded grasp and place with each variant's release shift and pre-place offset,
    executed on the reconstruction's twin (envs/twin.py)."""
    tw = twin.twin_from_grid(grid, obj, level)
    scene = twin.build(scene_cfg, tw)
    T_obj_place = T_rel @ tw.T_world_obj
    ok, why = {}, {}
    for v in variants:
        r = approach_replay.variant_record(rec, v)
        P = {k: np.asarray(x, np.float64) for k, x in r["poses"].items()}
        shift = np.eye(4)
        shift[:3, 3] = v.release_shift_world
        choice = pipeline.Choice(P["T_world_tcp_grasp"], P["T_world_tcp_place"],
                                 shift @ T_obj_place, float(r["selection"]["preclose_m"]),
                                 np.asarray(r["selection"]["preplace_offset_world"], np.float64))
        out = twin.execute(scene, task, tw, choice)
        ok[v.name] = bool(out.success)
        why[v.name] = "/".join(x for x in (out.stage, out.reason, out.place_reason
                                           if out.place_reason != out.reason else "") if x)
    return ok, why, tw.mass_from


def models(block_mm, voxel_m: float = sim_check.SimCheckConfig.voxel_m,
           max_boxes: int = sim_check.SimCheckConfig.max_boxes
           ) -> dict[str, tuple[sim_check.SimCheckConfig, bool]]:
    """name -> (config, stiff weld)."""
    base = sim_check.SimCheckConfig(enabled=True, approach_search=True, search_robust_m=0.0,
                                    voxel_m=voxel_m, max_boxes=max_boxes)
    out = {"weld": (base, False), "weld_stiff": (base, True),
           "rigid": (dataclasses.replace(base, carry="rigid"), False)}
    for mm in block_mm:
        out[f"rigid_block{mm:g}"] = (dataclasses.replace(base, carry="rigid",
                                                         block_depth_m=1e-3 * mm), False)
    return out


def confusion(pairs) -> dict:
    """Counts of (physical hung, simulated passed) pairs."""
    pairs = list(pairs)
    return {"hung_passed": sum(p and s for p, s in pairs),
            "hung_failed": sum(p and not s for p, s in pairs),
            "fell_passed": sum(s and not p for p, s in pairs),
            "fell_failed": sum(not p and not s for p, s in pairs),
            "agree": sum(p == s for p, s in pairs), "n": len(pairs)}


def summarise(rows: list[dict], names: list[str], variants: list[str]) -> dict:
    out = {}
    for key in sorted({k for r in rows for k in r["sim"]}):
        per = {v: confusion((r["phys"][v], r["sim"][key][v]) for r in rows) for v in variants}
        chosen = []
        for r in rows:
            ok = [v for v in variants if r["sim"][key][v]]
            chosen.append(r["phys"][ok[0] if ok else variants[0]])
        out[key] = {"per_variant": per,
                    "all": confusion((r["phys"][v], r["sim"][key][v]) for r in rows
                                     for v in variants),
                    "confirmed_all_variants": sum(all(r["sim"][key].values()) for r in rows),
                    "first_passing_hung": int(sum(chosen)),
                    "nominal_hung": sum(r["phys"][variants[0]] for r in rows)}
    return out


def _parse(argv) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("results")
    p.add_argument("--phys", nargs="+", required=True,
                   help="approach_replay --all-variants outputs (physical outcome per variant)")
    p.add_argument("--cache", required=True, help="clouds and grids of sim_check_agreement")
    p.add_argument("--block-mm", type=float, nargs="*", default=[3.0, 6.0, 10.0])
    p.add_argument("--poses", nargs="+", default=["planned", "lift"],
                   choices=("planned", "lift"))
    p.add_argument("--inhand", default="", help="json cache of the true in-hand lift poses")
    p.add_argument("--true-shape", action="store_true",
                   help="simulate the true object's pieces (privileged diagnostic)")
    p.add_argument("--voxel-mm", type=float, default=1e3 * sim_check.SimCheckConfig.voxel_m,
                   help="box voxel of the reconstruction, mm")
    p.add_argument("--max-boxes", type=int, default=sim_check.SimCheckConfig.max_boxes)
    p.add_argument("--twin", action="store_true",
                   help="also execute each (trial, variant) on the reconstruction's twin "
                        "(envs/twin.py)")
    p.add_argument("--only-twin", action="store_true",
                   help="with --twin: skip the carrier models and the depths")
    p.add_argument("--first", type=int, default=0)
    p.add_argument("--n", type=int, default=1000)
    p.add_argument("--out", default="")
    return p.parse_args(argv)


def main(argv=None) -> dict:
    a = _parse(argv)
    cfg, recs = sim_check_agreement._trials(pathlib.Path(a.results))
    phys = {r["trial"]: r["physical_by_variant"]
            for f in a.phys for r in json.loads(pathlib.Path(f).read_text())["rows"]
            if "physical_by_variant" in r}
    recs = [r for r in recs if r["trial"] in phys][a.first:a.first + a.n]
    specs = evaluation.make_trials(cfg.task, cfg.pose, cfg.trials, cfg.seed, cfg.meshes,
                                   cfg.up_axis)
    if a.only_twin and not a.twin:
        raise SystemExit("--only-twin needs --twin")
    if a.twin and a.true_shape:
        raise SystemExit("--twin simulates the reconstruction; leave out --true-shape")
    if a.only_twin:
        a.poses = ["planned"]
    inhand_path = pathlib.Path(a.inhand) if a.inhand else None
    inhand = (json.loads(inhand_path.read_text()) if inhand_path and inhand_path.is_file()
              else {})
    n_cached = len(inhand)
    mods = models(a.block_mm, 1e-3 * a.voxel_mm, a.max_boxes)
    base = next(iter(mods.values()))[0]
    import ndfjax

    net_cfg, params = ndfjax.load_pretrained(cfg.weights or None)
    wcfg = evaluation.WorkerConfig(n_cloud_points=sim_check_agreement._cloud_points(cfg),
                                   render_backend=cfg.render_backend)
    if a.only_twin:
        mods = {}
    rows, t0 = [], time.perf_counter()
    for rec in recs:
        spec = specs[rec["trial"]]
        scene, T0, _ = evaluation.build_trial_scene(spec)
        # The cloud and the network's grid: from --cache, else observed and cached there.
        cloud, grid, why = sim_check_agreement._cloud_and_grid(a, spec, scene, wcfg, params,
                                                               net_cfg, base)
        if cloud is None:
            raise SystemExit(f"trial {rec['trial']}: the object is not seen ({why})")
        grid = sim_check.with_cloud(grid, cloud, base.cloud_min_points)
        obj = (true_object(evaluation.trial_asset(spec)[0], T0) if a.true_shape else
               sim_check.object_from_grid(grid, base))
        variants = tasks.get(cfg.task).variants(scene.cfg)
        P = {k: np.asarray(v, np.float64) for k, v in rec["poses"].items()}
        T_rel = {"planned": P["T_world_obj_place"] @ np.linalg.inv(T0)}
        if "lift" in a.poses:
            key = str(rec["trial"])
            if key not in inhand:
                inhand[key] = lift_pose(cfg, rec)
            T_rel["lift"] = P["T_world_tcp_place"] @ np.asarray(inhand[key]) @ np.linalg.inv(T0)
        row = {"trial": rec["trial"], "phys": phys[rec["trial"]], "sim": {}, "depth_mm": {}}
        if a.twin:
            row["sim"]["twin/planned"], row["twin_failure"], row["twin_mass_from"] = \
                twin_verdicts(scene.cfg, cfg.task, grid, obj, base.level, rec, T_rel["planned"],
                              variants)
        for pose in (a.poses if mods else ()):
            T_place = (T_rel[pose] @ obj.T_world_body)[None]
            T_runs, offs = approach_search.variant_runs(T_place, variants, np.zeros((1, 3)))
            for name, (mcfg, stiff) in mods.items():
                cm = sim_check.build_model(scene.cfg, cfg.task, obj, mcfg)
                if stiff:
                    cm.model.eq_solimp[cm.weld] = STIFF_SOLIMP
                outs = sim_check.simulate(cm, T_runs, None, scene.cfg, cfg.task, mcfg, offs)
                row["sim"][f"{name}/{pose}"] = {v.name: bool(o.success)
                                                for v, o in zip(variants, outs, strict=True)}
            n_app, _ = sim_check._steps(base, offs)
            starts = sim_check._start_poses(T_runs, None, base, offs)
            row["depth_mm"][pose] = {
                v.name: 1e3 * line_depth(cm, sim_check._pose_qpos(s), sim_check._pose_qpos(t),
                                         n_app)
                for v, s, t in zip(variants, starts, T_runs, strict=True)}
        rows.append(row)
        print(f"trial {rec['trial']}: {time.perf_counter() - t0:.0f} s", flush=True)
    if inhand_path and len(inhand) > n_cached:  # new lift poses were read: keep them
        evaluation.write_atomic(inhand_path, json.dumps(inhand))
    names = [v.name for v in variants]
    out = {"results": a.results, "config": vars(a), "n": len(rows),
           "summary": summarise(rows, list(mods), names), "rows": rows,
           "wall_s": time.perf_counter() - t0}
    for key, s in out["summary"].items():
        c = s["all"]
        print(f"{key:24s} agree {c['agree']}/{c['n']}  hung: passed {c['hung_passed']} failed "
              f"{c['hung_failed']}  fell: passed {c['fell_passed']} failed {c['fell_failed']}  "
              f"all-confirmed {s['confirmed_all_variants']}  first-passing hangs "
              f"{s['first_passing_hung']} (nominal {s['nominal_hung']})")
    if a.out:
        evaluation.write_atomic(pathlib.Path(a.out), json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
