"""Which network's grasp energy prefers which chosen grasp, trial by trial.

    MUJOCO_GL=egl python scripts/grasp_energy_probe.py A.json.gz B.json.gz \
        [--weights v1 rich] [--trials 1 8 ...] [--flipped-only] [--refine-iters 150] \
        [--refine-lr 1e-3] [--full-cloud] [--layers all|first|last] \
        [--out results/probe.json]

A and B are evaluation results files of one cell (same task, pose, seed and trials, e.g. one
network against another). For each trial the cloud is observed again as the evaluation
observes it (`envs.evaluation.observe_trial`; another machine's renderer may differ in the
last bits: the cloud digest is compared with A's record and reported), and under each network
of `--weights` (targets from the shipped demos with that network, A's preset and overrides)
the grasp energy is evaluated at A's and at B's chosen grasp, then again after a short local
Adam refinement from each (the pose optimiser's left perturbation, `--refine-lr`: the
optimiser's own 1e-2 is a search step, whose normalised first steps kick a converged pose
centimetres away; 1e-3 moves it at most 1 mm a step). Also printed: where each chosen and
refined grasp lies in the object's frame (height of the TCP, z of its approach axis; for
procedural instances z is the object's up axis), and `--flipped-only` keeps the trials where
A's approach points up the object's axis by more than FLIP_APPROACH_Z (a grasp from below, at
the base of a mug or bowl).

Uses the true start pose only to express the recorded grasps in the object's frame, for this
report; the energies see only the observed cloud, unless `--full-cloud` (a diagnostic, never
the policy's input) replaces it with points drawn uniformly on the true mesh surface at the
recorded start pose, to tell a partial view's effect from the network's own.
docs/TRAINING.md ("Where the rich network grasps the arbitrary mug") gives the session-22 runs
and what they found.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))

# A chosen grasp whose approach axis, in the object's frame, has z above this points up the
# object's axis: the hand comes from below the object's base (the rim grasps of the demos
# approach at z near -1).
FLIP_APPROACH_Z = 0.3


def grasp_in_object_frame(record: dict) -> tuple[float, float]:
    """(height m, approach z) of a record's chosen grasp in the object's frame: the TCP's
    position z and its approach axis's z (the TCP's third column), from the recorded poses."""
    T_w_o = np.asarray(record["poses"]["T_world_obj_start"], float)
    T_w_g = np.asarray(record["poses"]["T_world_tcp_grasp"], float)
    T_o_g = np.linalg.solve(T_w_o, T_w_g)
    return float(T_o_g[2, 3]), float(T_o_g[2, 2])


def _network(cfg, weights: str):
    """(encode(cloud) -> latent, energy(latent, T), refine(latent, T0, n_iters, lr) -> (T,
    energy), policy config, targets), jitted, for one network under cfg's policy."""
    import jax
    import jax.numpy as jnp

    from envs import evaluation
    from ndfjax import adam, fused_energy, occnet, se3

    params, net_cfg, pcfg = evaluation.load_policy(dataclasses.replace(cfg, weights=weights))
    targets, _ = evaluation.task_targets(cfg.task, cfg.demos, params, net_cfg, pcfg)

    def encode(cloud):
        return occnet.encode_unchecked(params, net_cfg, cloud)

    def energy(latent, T):
        return fused_energy.pose_energy(params, net_cfg, latent, T, targets.grasp_query_pts,
                                        targets.grasp_target, pcfg.metric, pcfg.layers,
                                        pcfg.energy)

    def refine(latent, T0, n_iters, lr):
        def moved(x):
            return se3.pose_from_tangent(x[:3], x[3:]) @ T0

        grad = jax.grad(lambda x: energy(latent, moved(x)))

        def step(carry, _):
            x, state = carry
            update, state = adam.update(grad(x), state, lr)
            return (x + update, state), None

        x0 = jnp.zeros(6, jnp.float32)
        (x, _), _ = jax.lax.scan(step, (x0, adam.init(x0)), None, length=n_iters)
        return moved(x), energy(latent, moved(x))

    return (jax.jit(encode), jax.jit(energy), jax.jit(refine, static_argnames=("n_iters", "lr")),
            pcfg, targets)


def full_cloud(spec, T_world_obj: np.ndarray, n: int) -> np.ndarray:
    """(n, 3) float32 points uniform on a trial's true mesh surface, posed at T_world_obj
    (seeded by the trial's index: the same points every run)."""
    import trimesh

    from envs import evaluation

    asset, _ = evaluation.trial_asset(spec)
    mesh = trimesh.Trimesh(asset.vertices, asset.faces, process=False)
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=spec.index)
    return (pts @ T_world_obj[:3, :3].T + T_world_obj[:3, 3]).astype(np.float32)


def probe_trial(spec, wcfg, recs: dict, nets: dict, n_iters: int, lr: float,
                use_full_cloud: bool = False) -> dict:
    """One trial's row: the cloud observed again (or the true surface's, `use_full_cloud`),
    each network's energy at each chosen grasp."""
    import jax.numpy as jnp

    from envs import evaluation
    from envs.episode_record import array_digest

    rec_a = next(iter(recs.values()))
    obs = evaluation.observe_trial((spec, wcfg))
    if use_full_cloud:
        T_w_o = np.asarray(rec_a["poses"]["T_world_obj_start"], float)
        obs = {**obs, "cloud": full_cloud(spec, T_w_o, wcfg.n_cloud_points)}
    row = {"trial": spec.index, "object": obs["object_name"]}
    for tag, rec in recs.items():
        row[f"{tag}_height_m"], row[f"{tag}_approach_z"] = grasp_in_object_frame(rec)
        row[f"{tag}_grasp_success"] = rec["grasp_success"]
        row[f"{tag}_recorded_energy"] = rec["grasp_energy"]
    if obs["cloud"] is None:
        row["error"] = obs["reason"]
        return row
    cloud = jnp.asarray(obs["cloud"])
    row["cloud"] = "true surface" if use_full_cloud else "observed"
    row["cloud_digest_matches"] = array_digest(obs["cloud"]) == rec_a["digests"]["cloud"]
    for net, (encode, energy, refine, _, _) in nets.items():
        latent = encode(cloud)  # once per network: both grasps are scored on it
        for tag, rec in recs.items():
            T = jnp.asarray(rec["poses"]["T_world_tcp_grasp"], jnp.float32)
            T_ref, e_ref = refine(latent, T, n_iters, lr)
            row[f"E_{net}@{tag}"] = float(energy(latent, T))
            row[f"E_{net}@{tag}_refined"] = float(e_ref)
            row[f"moved_mm_{net}@{tag}"] = float(1000 * jnp.linalg.norm(T_ref[:3, 3] - T[:3, 3]))
            moved = {"poses": {**rec["poses"], "T_world_tcp_grasp": np.asarray(T_ref).tolist()}}
            row[f"refined_height_m_{net}@{tag}"], row[f"refined_approach_z_{net}@{tag}"] = (
                grasp_in_object_frame(moved))
    return row


def _parse(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("a", help="results file A (its config sets the cell, preset and overrides)")
    p.add_argument("b", help="results file B of the same cell")
    p.add_argument("--weights", nargs="+", default=["v1", "rich"],
                   help="networks whose energies to evaluate (names or folders)")
    p.add_argument("--trials", type=int, nargs="*", default=None, help="trial indices (all)")
    p.add_argument("--flipped-only", action="store_true",
                   help=f"only trials where A's grasp approaches at object-frame z > "
                        f"{FLIP_APPROACH_Z}")
    p.add_argument("--refine-iters", type=int, default=150)
    p.add_argument("--refine-lr", type=float, default=1e-3,
                   help="Adam step of the local refinement (radians and metres)")
    p.add_argument("--layers", default=None, choices=("all", "first", "last"),
                   help="descriptor layers of the energies and their targets (default: A's, "
                        "as the evaluation's --layers ablation)")
    p.add_argument("--full-cloud", action="store_true",
                   help="diagnostic: points on the true mesh surface instead of the observed cloud")
    p.add_argument("--out", default="", help="write the rows as JSON here")
    return p.parse_args(argv)


def main(argv=None) -> None:
    args = _parse(argv)
    from envs import evaluation

    try:
        payloads = {pathlib.Path(p).name: evaluation.read_results(p) for p in (args.a, args.b)}
    except (FileNotFoundError, ValueError) as err:
        raise SystemExit(str(err)) from None
    if len(payloads) < 2:
        raise SystemExit("A and B have the same file name: give two runs' results files")
    cfgs = [evaluation.config_of(p) for p in payloads.values()]
    cell = [(c.task, c.pose, c.seed, c.trials, tuple(c.meshes)) for c in cfgs]
    if cell[0] != cell[1]:
        raise SystemExit(f"A and B are not one cell (task, pose, seed, trials, meshes): {cell}")
    cfg = dataclasses.replace(cfgs[0], weights="")
    if args.layers is not None:
        cfg = dataclasses.replace(cfg, layers=args.layers)
    by_trial = [{r["trial"]: r for r in p["records"]} for p in payloads.values()]
    try:
        specs = evaluation.make_trials(cfg.task, cfg.pose, cfg.trials, cfg.seed, cfg.meshes,
                                       cfg.up_axis)
    except ValueError as err:  # e.g. the run's mesh files are not on this machine
        raise SystemExit(f"{args.a}: {err} (real development meshes: python -m "
                         "experiments.real_meshes writes them)") from None
    chosen = [i for i in (args.trials if args.trials is not None else range(cfg.trials))
              if all("T_world_tcp_grasp" in t.get(i, {}).get("poses", {}) for t in by_trial)]
    if args.flipped_only:
        chosen = [i for i in chosen
                  if grasp_in_object_frame(by_trial[0][i])[1] > FLIP_APPROACH_Z]
    if not chosen:
        raise SystemExit("no trial to probe: none of those asked for has a chosen grasp in both "
                         "files" + (f" approaching from below (> {FLIP_APPROACH_Z})"
                                    if args.flipped_only else ""))
    nets = {w: _network(cfg, w) for w in args.weights}
    *_, pcfg, targets = next(iter(nets.values()))
    wcfg = evaluation.worker_config(cfg, pcfg, targets)
    tags = ("A", "B")
    rows = []
    for i in chosen:
        recs = {tag: t[i] for tag, t in zip(tags, by_trial, strict=True)}
        rows.append(probe_trial(specs[i], wcfg, recs, nets, args.refine_iters,
                                args.refine_lr, args.full_cloud))
        print(json.dumps(rows[-1]), flush=True)
    if args.out:
        evaluation.write_atomic(pathlib.Path(args.out), json.dumps(
            {"files": list(payloads), "weights": args.weights, "refine_iters": args.refine_iters,
             "refine_lr": args.refine_lr, "full_cloud": args.full_cloud, "layers": pcfg.layers,
             "rows": rows}, indent=1))
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
