"""Point transfer with the point descriptor field: the paper's energy-landscape figure.

    python -m experiments.point_transfer [--out results/point_transfer.png] [--weights DIR]
        [--random-weights] [--seed 0] [--grid 80]

Encodes the partial clouds of two different test mugs (in different poses), takes a reference
point on the first mug's handle, and finds the minimiser of the point-descriptor energy
E(x) = mean |f(x | P_2) - f(x_ref | P_1)| near the second mug (multi-start Adam on x). Writes a PNG
of the energy over a vertical slice through the second mug, with the transferred point and the
second mug's true handle point marked, and prints the transfer error.

With random weights the transfer is meaningless; the shipped weights (`ndfjax.load_pretrained`)
are used when present.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ndfjax import adam, data, occnet, pretrained, se3, shapes


@dataclasses.dataclass(frozen=True)
class PointTransferConfig:
    out: str = "results/point_transfer.png"
    weights: str | None = None  # None: the shipped weights
    random_weights: bool = False
    seed: int = 0
    grid: int = 80  # slice resolution (grid x grid energy evaluations)
    n_starts: int = 64
    n_iters: int = 300
    lr: float = 2e-3  # metres per Adam step (roughly)


def _load_network(cfg: PointTransferConfig):
    if not cfg.random_weights:
        try:
            net_cfg, params = pretrained.load_pretrained(cfg.weights)
            return net_cfg, params, "trained"
        except FileNotFoundError as err:
            print(f"no trained weights ({err}); using random weights: the transfer is meaningless")
    net_cfg = occnet.OccNetConfig()
    return net_cfg, occnet.init(jax.random.PRNGKey(cfg.seed), net_cfg), "random"


def _posed_cloud(key, params, yaw_rad: float, xy):
    T_world_obj = np.eye(4)
    T_world_obj[:3, :3] = np.asarray(se3.rot_z(jnp.float32(yaw_rad)))
    T_world_obj[:2, 3] = xy
    cloud, n_valid = data.partial_cloud(key, params, jnp.asarray(T_world_obj, jnp.float32))
    if int(n_valid) == 0:
        raise ValueError("point_transfer: no camera sees the object; choose another pose")
    return np.asarray(cloud), T_world_obj


def _handle_point_world(params, T_world_obj):
    p_obj = shapes.semantic_frames(params)["handle_grasp_point"]
    return T_world_obj[:3, :3] @ p_obj + T_world_obj[:3, 3]


def transfer_point(
    params, net_cfg, latent_ref, x_ref, latent_new, cfg: PointTransferConfig, starts_world
):
    """Multi-start minimisation of the point-descriptor energy: (best x, all x, energies)."""

    @jax.jit
    def solve(params, latent_ref, x_ref, latent_new, starts_world):
        # Arrays are arguments, not closure constants, so XLA does not constant-fold the weights.
        target = occnet.point_descriptor(params, net_cfg, latent_ref, x_ref)

        def energy(x):
            desc = occnet.point_descriptor(params, net_cfg, latent_new, x)
            return jnp.mean(jnp.abs(desc - target))

        grad = jax.value_and_grad(energy)

        def run(x0):
            def step(carry, _):
                x, state = carry
                e, g = grad(x)
                upd, state = adam.update(g, state, cfg.lr)
                return (adam.apply_updates(x, upd), state), e

            (x, _), _ = jax.lax.scan(step, (x0, adam.init(x0)), None, length=cfg.n_iters)
            return x, energy(x)

        return jax.vmap(run)(starts_world)

    xs, es = solve(params, latent_ref, x_ref, latent_new, starts_world)
    best = int(jnp.argmin(es))
    return np.asarray(xs[best]), np.asarray(xs), np.asarray(es)


def main(cfg: PointTransferConfig) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    net_cfg, params, which = _load_network(cfg)
    key = jax.random.PRNGKey(cfg.seed)
    k1, k2, k_starts = jax.random.split(key, 3)
    seed_a, seed_b = shapes.split_seeds("test", 2, start=cfg.seed * 2)
    mug_a, mug_b = shapes.sample_params("mug", seed_a), shapes.sample_params("mug", seed_b)
    cloud_a, T_a = _posed_cloud(k1, mug_a, 0.3, (0.0, 0.0))
    cloud_b, T_b = _posed_cloud(k2, mug_b, 2.2, (0.03, -0.02))
    latent_a = occnet.encode(params, net_cfg, cloud_a)
    latent_b = occnet.encode(params, net_cfg, cloud_b)
    x_ref = _handle_point_world(mug_a, T_a)
    x_true = _handle_point_world(mug_b, T_b)

    idx = jax.random.choice(k_starts, cloud_b.shape[0], (cfg.n_starts,), replace=False)
    starts = jnp.asarray(cloud_b)[idx]
    x_best, xs, es = transfer_point(
        params, net_cfg, latent_a, jnp.asarray(x_ref, jnp.float32), latent_b, cfg, starts
    )
    err_m = float(np.linalg.norm(x_best - x_true))

    # Energy over the vertical plane through the second mug's axis and its true handle point.
    centre = T_b[:3, 3]
    u_dir = x_true - centre
    u_dir[2] = 0.0
    u_dir /= np.linalg.norm(u_dir)
    extent = 0.12
    us = np.linspace(-extent, extent, cfg.grid)
    zs = np.linspace(-0.03, 0.17, cfg.grid)
    uu, zz = np.meshgrid(us, zs)
    pts = centre[None, None] + uu[..., None] * u_dir + zz[..., None] * np.array([0, 0, 1.0])
    target = occnet.point_descriptor(params, net_cfg, latent_a, jnp.asarray(x_ref, jnp.float32))
    desc_fn = jax.jit(lambda prm, lat, p: occnet.point_descriptor_batch(prm, net_cfg, lat, p))
    desc = desc_fn(params, latent_b, jnp.asarray(pts.reshape(-1, 3), jnp.float32))
    energy_grid = np.asarray(jnp.mean(jnp.abs(desc - target[None]), axis=-1)).reshape(uu.shape)

    def to_slice(p):
        d = np.asarray(p) - centre
        return d @ u_dir, d[..., 2]

    fig, axes = plt.subplots(1, 2, figsize=(12, 5))
    ax = axes[0]
    ax.scatter(cloud_a[:, 0], cloud_a[:, 2], s=2, c="0.6")
    ax.scatter([x_ref[0]], [x_ref[2]], c="red", s=80, marker="*", label="reference point")
    ax.set_title(f"mug {seed_a} (reference), side view x-z")
    ax.set_aspect("equal")
    ax.legend(loc="lower left")
    ax = axes[1]
    im = ax.imshow(
        energy_grid,
        origin="lower",
        extent=(us[0], us[-1], zs[0], zs[-1]),
        cmap="viridis",
        aspect="equal",
    )
    fig.colorbar(im, ax=ax, label="point-descriptor energy (mean |f - f_ref|)")
    near = np.abs((cloud_b - centre) @ np.cross(u_dir, [0, 0, 1.0])) < 0.01
    cu, cz = to_slice(cloud_b[near])
    ax.scatter(cu, cz, s=2, c="white", alpha=0.6, label="cloud near the slice")
    tu, tz = to_slice(x_true)
    bu, bz = to_slice(x_best)
    ax.scatter([tu], [tz], c="red", s=80, marker="*", label="true handle point")
    ax.scatter([bu], [bz], c="orange", s=80, marker="x", label="transferred point")
    ax.set_title(
        f"mug {seed_b}: energy on a vertical slice\n({which} weights; transfer error "
        f"{err_m * 100:.1f} cm)"
    )
    ax.legend(loc="lower left", fontsize=8)
    out = Path(cfg.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    result = {
        "weights": which,
        "mug_ref_seed": seed_a,
        "mug_new_seed": seed_b,
        "transfer_error_m": err_m,
        "best_energy": float(es.min()),
        "png": str(out),
    }
    print(json.dumps(result, indent=1))
    return result


def parse_args(argv=None) -> PointTransferConfig:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    defaults = PointTransferConfig()
    for f in dataclasses.fields(PointTransferConfig):
        flag = "--" + f.name.replace("_", "-")
        if f.type == "bool" or isinstance(f.default, bool):
            p.add_argument(flag, action="store_true")
        else:
            typ = type(getattr(defaults, f.name)) if getattr(defaults, f.name) is not None else str
            p.add_argument(flag, type=typ, default=getattr(defaults, f.name))
    return PointTransferConfig(**vars(p.parse_args(argv)))


if __name__ == "__main__":
    main(parse_args())
