"""Parameter count and measured SE(3) equivariance errors of VN-OccNet at its default size.

Run: `JAX_PLATFORMS=cpu python -m experiments.param_count [--seed 0] [--n-points 1000]
[--n-queries 500] [--out results.json] [--memory] [--encoder vn|pointnet]`.
`--encoder pointnet` measures the non-equivariant control (`ndfjax.pointnet`) the same way: its
errors are large by design (docs/EVIDENCE.md, section 5).

Encodes a synthetic object-sized cloud and its copies under random SE(3) transforms (including
near-identity and near-180-degree rotations) with the randomly initialised default network, and
prints max/median absolute errors of descriptors (all 2049 dims), occupancy and the latent.
`--memory` additionally compiles (does not run) one jit call of 4096 poses x 500 query points
and prints XLA's memory estimate for it, with and without chunking.
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np

from ndfjax import fields, occnet, se3


@dataclasses.dataclass(frozen=True)
class ParamCountConfig:
    seed: int = 0
    n_points: int = 1000  # cloud size during training, as in the reference
    n_queries: int = 500  # query points per pose, as in the reference
    out: str | None = None
    memory: bool = False
    encoder: str = "vn"  # OccNetConfig.encoder


def _rodrigues(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation by `angle` about `axis` (`ndfjax.se3.exp_so3`, float64)."""
    return se3.exp_so3(np.asarray(axis, np.float64) / np.linalg.norm(axis) * angle, xp=np)


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniform on SO(3) (`ndfjax.se3.quat_to_mat` of a Gaussian 4-vector, float64)."""
    return se3.quat_to_mat(rng.normal(size=4), xp=np)


def _synthetic_cloud(rng: np.random.Generator, n: int) -> np.ndarray:
    """Points on an anisotropic ellipsoid (object-sized, metres), placed on a table-like spot."""
    d = rng.standard_normal((n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d * np.array([0.06, 0.045, 0.08]) + rng.normal(0, 0.002, (n, 3)) + [0.1, -0.05, 0.08]


def _stats(err: np.ndarray) -> dict:
    return {"max": float(np.max(err)), "median": float(np.median(err))}


def measure_equivariance(cfg: ParamCountConfig) -> dict:
    occ_cfg = occnet.OccNetConfig(encoder=cfg.encoder)
    params = occnet.init(jax.random.PRNGKey(cfg.seed), occ_cfg)
    rng = np.random.default_rng(cfg.seed)
    cloud = _synthetic_cloud(rng, cfg.n_points)
    query = cloud[rng.choice(cfg.n_points, cfg.n_queries)] + rng.normal(0, 0.03, (cfg.n_queries, 3))
    cloud, query = jnp.asarray(cloud, jnp.float32), jnp.asarray(query, jnp.float32)

    encode = jax.jit(lambda c: occnet.encode(params, occ_cfg, c))
    decode = jax.jit(
        lambda lat, q: (
            occnet.point_descriptor_batch(params, occ_cfg, lat, q),
            occnet.occupancy_batch(params, occ_cfg, lat, q),
        )
    )
    lat = encode(cloud)
    desc, occ = decode(lat, query)

    axis = rng.standard_normal(3)
    transforms = [
        ("random_0", _random_rotation(rng)),
        ("random_1", _random_rotation(rng)),
        ("random_2", _random_rotation(rng)),
        ("near_identity_1e-4", _rodrigues(axis, 1e-4)),
        ("near_180_pi-1e-4", _rodrigues(axis, np.pi - 1e-4)),
    ]
    rows = []
    for name, R in transforms:
        R = jnp.asarray(R, jnp.float32)
        t = jnp.asarray(rng.uniform(-0.5, 0.5, 3), jnp.float32)
        lat_m = encode(cloud @ R.T + t)
        desc_m, occ_m = decode(lat_m, query @ R.T + t)
        z_err = np.abs(np.asarray(lat_m.z - lat.z @ R.T))
        rows.append(
            {
                "transform": name,
                "descriptor_abs_err": _stats(np.abs(np.asarray(desc_m - desc))),
                "occupancy_abs_err": _stats(np.abs(np.asarray(occ_m - occ))),
                "latent_abs_err": _stats(z_err),
                "latent_rel_err_max": float(z_err.max() / np.abs(np.asarray(lat.z)).max()),
            }
        )
    return {
        "param_count": occnet.param_count(params),
        "param_count_encoder": occnet.param_count(params["encoder"]),
        "param_count_decoder": occnet.param_count(params["decoder"]),
        "descriptor_dim_all": occnet.descriptor_dim(occ_cfg, "all"),
        "latent_abs_max": float(np.abs(np.asarray(lat.z)).max()),
        "occupancy_range": [float(occ.min()), float(occ.max())],
        "equivariance": rows,
    }


def measure_memory() -> dict:
    """XLA's compiled memory estimate of one 4096-pose x 500-point energy call (compile only)."""
    occ_cfg = occnet.OccNetConfig()
    params = jax.eval_shape(lambda: occnet.init(jax.random.PRNGKey(0), occ_cfg))
    f32 = jnp.float32
    lat = occnet.Latent(jax.ShapeDtypeStruct((256, 3), f32), jax.ShapeDtypeStruct((3,), f32))
    T_batch = jax.ShapeDtypeStruct((4096, 4, 4), f32)
    query = jax.ShapeDtypeStruct((500, 3), f32)
    target = jax.ShapeDtypeStruct((500, 2049), f32)
    out = {}
    for chunk in (None, 512):
        fn = jax.jit(
            lambda p, lat, T, q, tgt, chunk=chunk: fields.batched_pose_energy(
                p, occ_cfg, lat, T, q, tgt, chunk_size=chunk
            )
        )
        mem = fn.lower(params, lat, T_batch, query, target).compile().memory_analysis()
        out[f"chunk_{chunk}"] = {
            "temp_GB": None if mem is None else mem.temp_size_in_bytes / 1e9,
        }
    return out


def main(cfg: ParamCountConfig) -> dict:
    result = measure_equivariance(cfg)
    print(
        f"parameters: {result['param_count']:,} (encoder {result['param_count_encoder']:,}, "
        f"decoder {result['param_count_decoder']:,}); descriptor dim {result['descriptor_dim_all']}"
    )
    print(f"max |z| = {result['latent_abs_max']:.3e}; occupancy range {result['occupancy_range']}")
    print(
        f"{'transform':<20} {'desc max':>10} {'desc med':>10} {'occ max':>10} {'occ med':>10} "
        f"{'z max':>10} {'z med':>10} {'z rel max':>10}"
    )
    for r in result["equivariance"]:
        d, o, z = r["descriptor_abs_err"], r["occupancy_abs_err"], r["latent_abs_err"]
        print(
            f"{r['transform']:<20} {d['max']:10.2e} {d['median']:10.2e} {o['max']:10.2e} "
            f"{o['median']:10.2e} {z['max']:10.2e} {z['median']:10.2e} "
            f"{r['latent_rel_err_max']:10.2e}"
        )
    if cfg.memory:
        result["memory_4096x500"] = measure_memory()
        print("4096 poses x 500 points, XLA temp memory estimate:", result["memory_4096x500"])
    if cfg.out:
        with open(cfg.out, "w") as f:
            json.dump(result, f, indent=2)
    return result


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=ParamCountConfig.seed)
    parser.add_argument("--n-points", type=int, default=ParamCountConfig.n_points)
    parser.add_argument("--n-queries", type=int, default=ParamCountConfig.n_queries)
    parser.add_argument("--out", type=str, default=None)
    parser.add_argument("--memory", action="store_true")
    parser.add_argument("--encoder", choices=occnet.ENCODERS, default=ParamCountConfig.encoder)
    args = parser.parse_args()
    main(
        ParamCountConfig(
            seed=args.seed,
            n_points=args.n_points,
            n_queries=args.n_queries,
            out=args.out,
            memory=args.memory,
            encoder=args.encoder,
        )
    )
