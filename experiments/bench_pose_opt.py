"""Benchmark of multi-start pose optimisation through the descriptor field.

    python -m experiments.bench_pose_opt [--json PATH] [--quick] [--precision default,highest]

At the default network size (OccNetConfig()), a 1500-point cloud, 500 query points and 500 Adam
iterations, times one full jitted optimisation (encoding the cloud once, then the multi-start
solve; after compilation, median of a few runs) for M in {10, 100, 1000} starts, plus pruned
variants (many starts for a few iterations, then the best few for the rest), and the energy of
4096 poses (fields.batched_pose_energy). Each solve also reports its quality: the best final
energy and the best pose's error to the true pose, so a speed trick that finds worse poses shows.

The problem: an L-shaped cloud (no symmetry) P, query points at a pose T0 near it, target =
pose_descriptor(P, T0); the cloud is then moved by a random rigid A and the optimiser must find
A @ T0. The network is randomly initialised with its last encoder layer rescaled so the latent
has O(1) norm (at the plain init |z| ~ 1e-4 and the field is almost blind to rotation; see
tests/test_pose_opt.py); its energy landscape is not a trained network's, but the cost per
iteration is exactly the trained network's.

Matmul precision: at JAX's "default" precision, float32 matmuls on recent NVIDIA GPUs may run in
TF32 (10-bit mantissa inputs, per the JAX docs); "highest" forces full float32. Both are measured
by default and printed per row.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from ndfjax import fields, occnet, pose_opt, se3

# Targets of the project and the reference PyTorch implementation's numbers on an H100.
TARGETS = {"10 starts": "<= 0.3 s", "1000 starts": "<= 5 s", "4096-pose energy": "<= 15 ms"}
REFERENCE_H100 = {10: "5.8 s", 100: "37 s", 1000: "OOM"}


@dataclasses.dataclass(frozen=True)
class BenchConfig:
    """Benchmark settings.

    Attributes:
      net: network sizes.
      n_points: cloud size (1500 during pose optimisation, as in the reference).
      n_query: query points (500, as in the reference).
      n_iters: Adam iterations per solve.
      starts: the M values timed without pruning.
      pruned: (n_starts, prune_to, prune_after) variants.
      n_energy_poses: batch size of the batched energy timing.
      repeats: timed runs per row (after one compile+warm-up run); the median is reported.
      precisions: jax.default_matmul_precision values to measure.
      lr: Adam learning rate.
    """

    net: occnet.OccNetConfig = dataclasses.field(default_factory=occnet.OccNetConfig)
    n_points: int = 1500
    n_query: int = 500
    n_iters: int = 500
    starts: tuple[int, ...] = (10, 100, 1000)
    pruned: tuple[tuple[int, int, int], ...] = ((100, 10, 50), (1000, 10, 50), (1000, 10, 25))
    n_energy_poses: int = 4096
    repeats: int = 3
    precisions: tuple[str, ...] = ("default", "highest")
    lr: float = 1e-2

    @classmethod
    def quick(cls) -> BenchConfig:
        """A tiny configuration for a CPU smoke test."""
        return cls(
            net=occnet.OccNetConfig.tiny(),
            n_points=200,
            n_query=30,
            n_iters=20,
            starts=(4, 16),
            pruned=((16, 4, 5),),
            n_energy_poses=64,
            repeats=2,
            precisions=("default",),
        )


def _l_shape(rng: np.random.Generator, n: int, size_m: float = 0.12) -> np.ndarray:
    """(n, 3) points filling an L-shaped block about size_m across."""
    s = size_m / 0.12
    a = rng.uniform([0, 0, 0], [0.12 * s, 0.04 * s, 0.03 * s], (n // 2, 3))
    b = rng.uniform([0, 0.04 * s, 0], [0.04 * s, 0.12 * s, 0.03 * s], (n - n // 2, 3))
    return np.concatenate([a, b]).astype(np.float32)


def _problem(cfg: BenchConfig, seed: int = 0):
    """Network params, moved cloud, query points, target, true pose."""
    rng = np.random.default_rng(seed)
    params = occnet.init(jax.random.key(seed), cfg.net)
    cloud_obj = jnp.asarray(_l_shape(rng, cfg.n_points))
    z = occnet.encode(params, cfg.net, cloud_obj).z
    gain = 1.0 / float(jnp.mean(jnp.linalg.norm(z, axis=1)))
    params["encoder"]["fc_c"]["W"] = params["encoder"]["fc_c"]["W"] * gain
    query_pts_q = jnp.asarray(rng.uniform(-0.05, 0.05, (cfg.n_query, 3)), jnp.float32)
    key_T0, key_A = jax.random.split(jax.random.key(seed + 1))
    T_obj_q = se3.make_T(se3.random_rotation(key_T0), jnp.array([0.06, 0.02, 0.05]))
    latent_obj = occnet.encode(params, cfg.net, cloud_obj)
    target = fields.pose_descriptor(params, cfg.net, latent_obj, T_obj_q, query_pts_q)
    T_world_obj = se3.make_T(se3.random_rotation(key_A), jnp.array([0.1, -0.2, 0.15]))
    cloud_world = se3.transform_points(T_world_obj, cloud_obj)
    return params, cloud_world, query_pts_q, target, T_world_obj @ T_obj_q


def _median_time(fn, args_per_run) -> tuple[float, object]:
    out = jax.block_until_ready(fn(*args_per_run[0]))  # compile + warm-up
    times = []
    for args in args_per_run[1:]:
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def _solve_fn(params, net_cfg: occnet.OccNetConfig, opt_cfg: pose_opt.PoseOptConfig):
    @jax.jit
    def solve(cloud_world, query_pts_q, target, key):
        latent = occnet.encode(params, net_cfg, cloud_world)

        def energy_fn(T_world_q):
            return fields.pose_energy(params, net_cfg, latent, T_world_q, query_pts_q, target)

        return pose_opt.optimize_poses(energy_fn, key, latent.center_world, opt_cfg)

    return solve


def main(cfg: BenchConfig, json_path: str | None = None) -> list[dict]:
    device = jax.devices()[0]
    print(f"device: {device.platform} / {device.device_kind}; jax {jax.__version__}")
    print(
        f"network: latent {cfg.net.latent_dim}, decoder {cfg.net.decoder_hidden}x"
        f"{cfg.net.n_decoder_blocks}; cloud {cfg.n_points} pts, {cfg.n_query} query pts, "
        f"{cfg.n_iters} iterations, median of {cfg.repeats} runs after compilation"
    )
    params, cloud_world, query_pts_q, target, T_true = _problem(cfg)
    rows = []
    variants = [(m, None, None) for m in cfg.starts] + list(cfg.pruned)
    for precision in cfg.precisions:
        with jax.default_matmul_precision(precision):
            for m, prune_to, prune_after in variants:
                opt_cfg = pose_opt.PoseOptConfig(
                    n_starts=m,
                    n_iters=cfg.n_iters,
                    lr=cfg.lr,
                    prune_to=prune_to,
                    prune_after=prune_after if prune_after is not None else 50,
                )
                solve = _solve_fn(params, cfg.net, opt_cfg)
                args = [
                    (cloud_world, query_pts_q, target, jax.random.key(10 + r))
                    for r in range(cfg.repeats + 1)
                ]
                try:
                    secs, res = _median_time(solve, args)
                except Exception as e:  # noqa: BLE001 - report OOM and go on
                    print(f"M={m} prune_to={prune_to}: failed: {type(e).__name__}: {e}"[:300])
                    rows.append(
                        dict(
                            kind="solve",
                            precision=precision,
                            n_starts=m,
                            prune_to=prune_to,
                            prune_after=prune_after,
                            error=str(e)[:300],
                        )
                    )
                    continue
                rot_deg = float(
                    np.degrees(se3.geodesic_distance(res.best_T[:3, :3], T_true[:3, :3]))
                )
                trans_mm = 1000 * float(jnp.linalg.norm(res.best_T[:3, 3] - T_true[:3, 3]))
                rows.append(
                    dict(
                        kind="solve",
                        precision=precision,
                        n_starts=m,
                        prune_to=prune_to,
                        prune_after=prune_after,
                        seconds=secs,
                        ms_per_iter=1000 * secs / cfg.n_iters,
                        best_energy=float(res.best_energy),
                        best_rot_err_deg=rot_deg,
                        best_trans_err_mm=trans_mm,
                    )
                )
                r = rows[-1]
                label = f"{m}" if prune_to is None else f"{m}->{prune_to}@{prune_after}"
                print(
                    f"  [{precision:>7}] M={label:>14}: {secs:8.4f} s"
                    f"  {r['ms_per_iter']:8.3f} ms/it"
                    f"  best E {r['best_energy']:.4g}  err {rot_deg:.2f} deg {trans_mm:.2f} mm",
                    flush=True,
                )

            # Energy of a batch of poses (one jitted call).
            key_R, key_t = jax.random.split(jax.random.key(99))
            B = cfg.n_energy_poses
            R = jax.vmap(se3.random_rotation)(jax.random.split(key_R, B))
            t = jnp.mean(cloud_world, 0) + 0.05 * jax.random.normal(key_t, (B, 3))
            T_batch = jax.vmap(se3.make_T)(R, t)

            # The cloud is encoded once beforehand: this times only the B pose energies.
            latent = jax.jit(lambda c: occnet.encode(params, cfg.net, c))(cloud_world)

            @jax.jit
            def energies(latent, T_batch):
                return fields.batched_pose_energy(
                    params, cfg.net, latent, T_batch, query_pts_q, target
                )

            try:
                secs, _ = _median_time(energies, [(latent, T_batch)] * (cfg.repeats + 1))
                rows.append(dict(kind="energy", precision=precision, n_poses=B, seconds=secs))
                print(f"  [{precision:>7}] energy of {B} poses: {1000 * secs:.3f} ms")
            except Exception as e:  # noqa: BLE001
                print(f"energy of {B} poses failed: {type(e).__name__}: {e}"[:300])
                rows.append(dict(kind="energy", precision=precision, n_poses=B, error=str(e)[:300]))

    _print_table(rows, device.device_kind)
    if json_path:
        with open(json_path, "w") as f:
            json.dump(
                dict(device=device.device_kind, config=dataclasses.asdict(cfg), rows=rows),
                f,
                indent=2,
                default=str,
            )
        print(f"wrote {json_path}")
    return rows


def _print_table(rows: list[dict], device_kind: str) -> None:
    print(
        f"\n| precision | M | seconds | ms/iter | best E | rot err deg | trans err mm | target "
        f"| reference PyTorch (H100) |   [{device_kind}]"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        if "error" in r:
            n = r.get("n_starts", r.get("n_poses"))
            print(f"| {r['precision']} | {n} | failed | | | | | |")
            continue
        if r["kind"] == "solve":
            m = r["n_starts"]
            label = f"{m}" if r["prune_to"] is None else f"{m}->{r['prune_to']}@{r['prune_after']}"
            target = {10: TARGETS["10 starts"], 1000: TARGETS["1000 starts"]}.get(m, "")
            ref = REFERENCE_H100.get(m, "") if r["prune_to"] is None else ""
            print(
                f"| {r['precision']} | {label} | {r['seconds']:.4f} | {r['ms_per_iter']:.3f} | "
                f"{r['best_energy']:.4g} | {r['best_rot_err_deg']:.2f} | "
                f"{r['best_trans_err_mm']:.2f} | {target} | {ref} |"
            )
        else:
            print(
                f"| {r['precision']} | {r['n_poses']} poses (energy) | {r['seconds']:.4f} | | | |"
                " "
                f"| {TARGETS['4096-pose energy']} | |"
            )


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", default=None, help="write the results to this JSON file")
    parser.add_argument("--quick", action="store_true", help="tiny config (CPU smoke test)")
    parser.add_argument(
        "--precision", default=None, help="comma-separated matmul precisions, e.g. default,highest"
    )
    parser.add_argument("--repeats", type=int, default=None)
    a = parser.parse_args()
    config = BenchConfig.quick() if a.quick else BenchConfig()
    if a.precision:
        config = dataclasses.replace(config, precisions=tuple(a.precision.split(",")))
    if a.repeats:
        config = dataclasses.replace(config, repeats=a.repeats)
    main(config, a.json)
