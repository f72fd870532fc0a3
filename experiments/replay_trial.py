"""Replay one evaluation trial's execution from its results file (no network, no GPU).

    python -m experiments.replay_trial results/eval_bottle_upright_s0.json --trial 0 \
        [--out results/replay_bottle_upright_0000.png] [--mcap PATH.mcap]

The trial's scene is rebuilt from the file's config (task, pose, seed, trial index: the same
instance and start pose), and the chosen grasp and place poses stored in the record (`poses`,
with the recorded first closing stage `selection.preclose_m` and, for a run with the approach
search, the recorded pre-place offset `selection.preplace_offset_world`) are executed and checked
as in the evaluation; the physics is deterministic, so on the same packages and machine the outcome
repeats (another build may put the object elsewhere at the start: the replay then starts from the
recorded pose and warns, naming the packages that changed; `start_pose`). The cloud is rendered
again (1000 points) only for the MCAP log, or, for a run with `--reobserve on`, as the evaluation
did, for the in-hand re-observation, which is run again.
Prints the original and the replayed outcome, and writes a PNG with one frame per phase (grasp,
lift, place, settled) and optionally an MCAP log. Headless machines: MUJOCO_GL=egl.
"""

from __future__ import annotations

import argparse
import pathlib

import numpy as np

from envs import evaluation, policy_env
from ndfjax import se3


def load_trial(path: str | pathlib.Path, trial: int) -> tuple[evaluation.EvalConfig, dict]:
    """(EvalConfig, record) of trial `trial` in an evaluation results file; the record carries
    the file's "environment" (`envs.provenance`; None in files written before it was kept)."""
    try:
        payload = evaluation.read_results(path)  # names a missing file and what writes one
    except FileNotFoundError as err:
        raise SystemExit(str(err)) from None
    cfg = evaluation.config_of(payload)  # options the file predates: as it ran
    recs = {r["trial"]: r for r in payload["records"]}
    if trial not in recs:
        raise SystemExit(f"{path} has no trial {trial}; it has trials 0..{len(recs) - 1}")
    # The file's packages and machine travel with the record (named if the replay differs).
    rec = {**recs[trial], "environment": payload.get("environment")}
    missing = [k for k in ("T_world_tcp_grasp", "T_world_tcp_place", "T_world_obj_place")
               if k not in rec.get("poses", {})]
    if missing:
        raise SystemExit(f"trial {trial} of {path} has no chosen poses ({missing}): it failed "
                         f"before selection ({rec['failure_stage']}: {rec['detail']}), or the "
                         "file was written before poses were recorded; rerun the evaluation")
    return cfg, rec


# Start poses that differ by less than this (metres, and rotation-matrix entries) are one pose
# rounded differently by another build of the mesh library or the simulator.
START_POSE_ATOL = 1e-6


def start_pose(rec: dict, spec, name: str, T_rebuilt: np.ndarray, scene) -> np.ndarray:
    """The start pose to replay from: the rebuilt one where it matches the record (within
    START_POSE_ATOL), else the recorded one.

    The trial is rebuilt from its seed; if that gives another object the file comes from
    another version of the trial randomisation, and replaying its poses would mean nothing
    (SystemExit). If the object is the same but its rebuilt start pose is not (a newer MuJoCo
    settles a dropped object elsewhere; the record's "environment" is the file's
    `envs.provenance` stamp, `load_trial`),
    the object is put at the recorded pose and a warning says by how much the two differ and
    which packages changed: the replay then shows the recorded poses executed on this build,
    which need not repeat the recorded outcome.
    """
    from envs import provenance
    from envs import scene as scene_lib

    if rec.get("object_name", name) != name or \
            rec.get("instance_seed", spec.instance_seed) != spec.instance_seed:
        raise SystemExit(f"the rebuilt trial has object {name} (instance seed "
                         f"{spec.instance_seed}), the file {rec.get('object_name')} "
                         f"({rec.get('instance_seed')}): the file comes from another version of "
                         "the trial randomisation; rerun that evaluation")
    T_rec = np.asarray(rec["poses"]["T_world_obj_start"], np.float64)
    gap = float(np.abs(T_rebuilt - T_rec).max())
    if gap <= START_POSE_ATOL:
        return T_rebuilt
    move_mm = 1e3 * float(np.linalg.norm(T_rebuilt[:3, 3] - T_rec[:3, 3]))
    turn_deg = float(np.degrees(se3.geodesic_distance(T_rebuilt[:3, :3], T_rec[:3, :3], xp=np)))
    print(f"warning: this build puts trial {rec['trial']}'s object {move_mm:.3f} mm and "
          f"{turn_deg:.3f} deg from its recorded start pose "
          f"({provenance.describe_differences(rec.get('environment'))}); replaying from the "
          "recorded pose, "
          "so the outcome may differ from the recorded one")
    scene_lib.reset_to_home(scene, T_rec)
    return T_rec


def replay(cfg: evaluation.EvalConfig, rec: dict, mcap_path: str = "", on_phase=None,
           render_frames: bool = True):
    """Re-executes a recorded trial; returns (new record, [(phase, RGB image)]).

    `on_phase(name, scene)`, if given, is called after each phase as in the evaluation
    ("grasp", "lift", "place", "settled"); `render_frames=False` skips the RGB frames.
    """
    from envs import demonstrator, episode_log, robot

    spec = evaluation.make_trials(cfg.task, cfg.pose, cfg.trials, cfg.seed, cfg.meshes,
                                  cfg.up_axis)[rec["trial"]]
    scene, T0, name = evaluation.build_trial_scene(spec)
    T0 = start_pose(rec, spec, name, T0, scene)
    # With the re-observation on, its registration uses the first cloud: render it as the
    # evaluation did (the preset's size); otherwise the cloud is only logged.
    n_points = 1000
    if cfg.reobserve:
        from ndfjax import policy

        n_points = policy.PolicyConfig.preset(cfg.preset).n_cloud_points
    wcfg = evaluation.WorkerConfig(n_cloud_points=n_points, render_backend=cfg.render_backend)
    obs, why = policy_env.observe(scene, evaluation._render_cfg(wcfg),
                                  evaluation._render_seed(spec))
    if obs is None:
        raise SystemExit(f"the object is not visible in the rebuilt scene: {why}")
    cloud = np.asarray(obs.points_world)
    P = {k: np.asarray(v, np.float64) for k, v in rec["poses"].items()}
    T_rel = P["T_world_obj_place"] @ np.linalg.inv(T0)
    # A run with the approach search recorded the executed pre-place offset (None: the task's).
    off = rec.get("selection", {}).get("preplace_offset_world")
    sel = policy_env.Selection(rec["grasp_index"], rec["place_index"], P["T_world_tcp_grasp"],
                               P["T_world_tcp_place"], T_rel, P["T_world_obj_place"], False, {},
                               0, None if off is None else np.asarray(off, np.float64))
    new = policy_env.EpisodeRecord(trial=rec["trial"], seed=cfg.seed, task=cfg.task,
                                   pose_mode=cfg.pose, object_name=name,
                                   instance_seed=spec.instance_seed, mesh_path=spec.mesh_path)
    frames = [("start", demonstrator.render_rgb(scene, cfg.task))] if render_frames else []

    def phase(name, sc):
        if on_phase is not None:
            on_phase(name, sc)
        if render_frames:
            frames.append((name, demonstrator.render_rgb(sc, cfg.task)))

    from envs import reobserve

    ecfg = policy_env.EpisodeConfig(
        physical=cfg.physical,
        reobserve=reobserve.ReobserveConfig() if cfg.reobserve else None,
        place_retry=cfg.place_retry)
    log = robot.TrajectoryLog() if mcap_path else None
    policy_env.execute_and_check(scene, cfg.task, new, sel, ecfg, T0, cloud, log,
                                 on_phase=phase,
                                 preclose_m=rec["selection"].get("preclose_m"),
                                 render_cfg=evaluation._render_cfg(wcfg),
                                 place_alternatives=P.get("T_rel_place_alternatives",
                                                          np.zeros((0, 4, 4))))
    if mcap_path:
        with episode_log.EpisodeWriter(policy_env.ensure_parent(mcap_path), task=cfg.task,
                                       seed=cfg.seed, metadata={"trial": rec["trial"],
                                                                "object": name}) as w:
            policy_env.log_observation(w, scene, None, cloud)
            w.log_pose("grasp", sel.T_world_tcp_grasp)
            w.log_pose("place", sel.T_world_tcp_place)
            if log.t:
                w.log_trajectory(log.samples(), joint_names=robot.ARM_JOINTS,
                                 finger_names=robot.FINGER_JOINTS)
            w.log_outcome(policy_env.outcome_dict(new))
    return new, frames


def save_frames(frames, path: pathlib.Path, title: str) -> pathlib.Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(frames), figsize=(3.2 * len(frames), 2.8))
    for ax, (name, img) in zip(np.atleast_1d(axes), frames, strict=True):
        ax.imshow(img)
        ax.set_title(name, fontsize=9)
        ax.axis("off")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.partial.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    tmp.replace(path)
    return path


def _outcome(r: dict) -> str:
    return (f"grasp {r['grasp_success']}, place teleport {r['place_success_teleport']}, "
            f"physical {r['place_success_physical']}, failure {r['failure_stage'] or '-'}"
            f"{' (' + r['detail'] + ')' if r['detail'] else ''}")


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("results", help="results/eval_<task>_<pose>[_<tag>]_s<seed>.json")
    p.add_argument("--trial", type=int, required=True)
    p.add_argument("--out", default="", help="PNG path (default results/replay_<cell>_<trial>.png)")
    p.add_argument("--mcap", default="", help="also write an MCAP log here")
    a = p.parse_args(argv)
    cfg, rec = load_trial(a.results, a.trial)
    new, frames = replay(cfg, rec, a.mcap)
    d = new.to_dict()
    print(f"recorded: {_outcome(rec)}")
    print(f"replayed: {_outcome(d)}")
    final = np.asarray(d["poses"].get("T_world_obj_final", np.full((4, 4), np.nan)))
    print(f"object final position {np.round(final[:3, 3], 3).tolist()} m, "
          f"tilt {np.degrees(np.arccos(np.clip(final[2, 2], -1, 1))):.0f} deg")
    out = pathlib.Path(a.out or f"results/replay_{cfg.task}_{cfg.pose}_{a.trial:04d}.png")
    save_frames(frames, out, f"{cfg.task} {cfg.pose} trial {a.trial} ({new.object_name}): "
                f"{_outcome(d)}")
    print(f"wrote {out}" + (f" and {a.mcap}" if a.mcap else ""))
    return d


if __name__ == "__main__":
    main()
