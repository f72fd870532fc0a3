"""Point transfer with the point descriptor field: the paper's energy-landscape figure.

    python -m experiments.point_transfer [--out results/point_transfer.png] [--weights DIR]
        [--random-weights] [--seed 1] [--grid 80] [--n-targets 3]

A reference point x_ref on the handle of a demonstration mug (training split, upright) is
transferred to test mugs of other shapes (test split), upright and in arbitrary poses: the
transferred point is the minimiser of the point-descriptor energy

    E(x) = mean_d |f(x | P_new)_d - f(x_ref | P_ref)_d|        (L1, as the reference's energy)

found by `transfer_point` (multi-start Adam from `ndfjax.adam`). The PNG shows the reference mug
with x_ref, then, per test mug, E over the vertical slice through the mug's axis and its handle
(the object's x-z plane, posed with the object), with the true handle point and the transferred
point marked; the transfer error is in each panel's title.

This module also holds what `experiments.point_transfer_stats` (the same transfer over hundreds of
pairs and several keypoints per category) shares with the figure: the keypoints and their true
positions (`KEYPOINTS`, `keypoint_obj`, `keypoint_error_m`), observing an object
(`observe`: pose and partial cloud from the ray-cast camera pipeline of `ndfjax.data`, no
MuJoCo), and the transfer itself (`TransferConfig`, `transfer_point`, `descriptor_energy`).

With random weights the transfer is meaningless; the shipped weights (`ndfjax.load_pretrained`)
are used when present.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ndfjax import adam, data, occnet, pretrained, shapes, shapes_host

# ----------------------------------------------------------------------------------------------
# Keypoints: semantic points whose true position on every instance follows from its parameters.

KEYPOINTS = shapes_host.TRANSFER_KEYPOINTS  # category -> keypoint names (defined with the shapes)


def keypoint_obj(params: shapes.ShapeParams, name: str) -> np.ndarray:
    """True position (3,) of keypoint `name` on one instance, object frame, metres."""
    category = shapes.category_name(params)
    return shapes_host.keypoint_from_frames(category, name, shapes.semantic_frames(params))


def keypoints_world(params: shapes.ShapeParams, T_world_obj: np.ndarray) -> np.ndarray:
    """All keypoints of the instance's category (KEYPOINTS order), posed: (K, 3) world, metres."""
    category = shapes.category_name(params)
    frames = shapes.semantic_frames(params)
    pts_obj = np.stack([shapes_host.keypoint_from_frames(category, n, frames)
                        for n in KEYPOINTS[category]])
    T = np.asarray(T_world_obj, np.float64)
    return pts_obj @ T[:3, :3].T + T[:3, 3]


def keypoint_error_m(
    params: shapes.ShapeParams, name: str, T_world_obj: np.ndarray, x_world: np.ndarray
) -> float:
    """Distance (metres) from a transferred point to the instance's true keypoint `name`.

    For keypoints defined up to a rotation about the object axis (a bowl's rim point), the
    distance to the circle of equivalent points.
    """
    T = np.asarray(T_world_obj, np.float64)
    x_obj = T[:3, :3].T @ (np.asarray(x_world, np.float64) - T[:3, 3])
    p_obj = keypoint_obj(params, name)
    if (shapes.category_name(params), name) in shapes_host.AXIAL_KEYPOINTS:
        radius, z = np.hypot(p_obj[0], p_obj[1]), p_obj[2]
        return float(np.hypot(np.hypot(x_obj[0], x_obj[1]) - radius, x_obj[2] - z))
    return float(np.linalg.norm(x_obj - p_obj))


# ----------------------------------------------------------------------------------------------
# Observation: a pose and the partial cloud the four scene cameras see (ray cast, no MuJoCo).

# 1000 points and the 0.2 m crop around their mean, as the policy's cloud (envs/render.py).
OBSERVE_CLOUD = data.CloudConfig(crop_radius_m=0.2)


def observe(
    key: jax.Array, params: shapes.ShapeParams, mode: str, cloud_cfg: data.CloudConfig
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """A random pose of one object and its partial cloud (jittable; vmap over objects).

    Args:
      key: PRNG key.
      params: one object's shape parameters.
      mode: "upright" or "arbitrary" (static; `ndfjax.data.sample_pose`).
      cloud_cfg: partial-cloud settings (static).

    Returns:
      T_world_obj (4, 4), cloud_world (N, 3) metres, n_valid () int32 (0: nobody sees it).
    """
    key_pose, key_cloud = jax.random.split(key)
    T_world_obj = data.sample_pose(key_pose, params, mode)
    cloud, n_valid = data.partial_cloud(key_cloud, params, T_world_obj, cloud_cfg)
    return T_world_obj, cloud, n_valid


# ----------------------------------------------------------------------------------------------
# The transfer: multi-start minimisation of a point energy.


@dataclasses.dataclass(frozen=True)
class TransferConfig:
    """Settings of `transfer_point` (static). Chosen on development seed 0 (docs/EVIDENCE.md).

    Attributes:
      n_cloud_candidates: candidate starts drawn from the cloud's points (without replacement;
        at most the cloud's size).
      n_box_candidates: candidate starts drawn uniformly in the cloud's box (padded); keypoints
        off the surface (a handle's hole, a bowl's rim centre) are nearer to these.
      box_pad_m: padding of the cloud's axis-aligned box for those candidates, metres.
      n_starts: the candidates of lowest energy that Adam refines.
      n_iters: Adam iterations per start.
      lr: initial Adam step, metres per step (roughly); cosine-decayed to lr * lr_final_ratio.
      lr_final_ratio: final step as a fraction of lr.
      layers: descriptor layers ("all", "first" or "last"; `occnet.point_descriptor`).
    """

    n_cloud_candidates: int = 256
    n_box_candidates: int = 256
    box_pad_m: float = 0.03
    n_starts: int = 4
    n_iters: int = 100
    lr: float = 2e-3
    lr_final_ratio: float = 0.05
    layers: str = "all"

    def __post_init__(self):
        n_cand = self.n_cloud_candidates + self.n_box_candidates
        if self.n_starts < 1 or self.n_iters < 1 or min(
            self.n_cloud_candidates, self.n_box_candidates
        ) < 0 or n_cand < self.n_starts:
            raise ValueError(
                "TransferConfig: n_starts and n_iters must be >= 1, the candidate counts >= 0 "
                f"and their sum >= n_starts; got n_starts={self.n_starts}, n_iters="
                f"{self.n_iters}, candidates {self.n_cloud_candidates} + {self.n_box_candidates}"
            )
        if not self.lr > 0 or not 0 < self.lr_final_ratio <= 1:
            raise ValueError(
                f"TransferConfig: lr must be > 0 and lr_final_ratio in (0, 1], got {self.lr}, "
                f"{self.lr_final_ratio}"
            )


class TransferResult(NamedTuple):
    """Outcome of `transfer_point`; S = n_starts.

    Attributes:
      x: (3,) the lowest-energy final point, metres.
      energy: () its energy.
      x_all: (S, 3) every start's final point.
      energy_all: (S,) their energies.
    """

    x: jax.Array
    energy: jax.Array
    x_all: jax.Array
    energy_all: jax.Array


class KeypointTransfer(NamedTuple):
    """`transfer_keypoints` for K points.

    Attributes:
      x: (K, 3) transferred points, world, metres.
      energy: (K,) their energies.
      energy_at_true: (K,) the energy at the true points (below `energy`: the optimiser missed a
        lower minimum; above: the descriptors prefer another point).
    """

    x: jax.Array
    energy: jax.Array
    energy_at_true: jax.Array


def transfer_point(energy_fn, key: jax.Array, cloud_world: jax.Array, cfg: TransferConfig):
    """Minimises a point energy near an observed cloud, from several starts.

    The candidates are `n_cloud_candidates` of the cloud's points and `n_box_candidates` uniform
    points in its box padded by `box_pad_m`; the `n_starts` of lowest energy are refined by Adam
    with a cosine-decayed step, and the lowest final energy wins. Jittable and vmappable (over
    clouds, keypoints).

    Args:
      energy_fn: (3,) point, world metres -> () energy; JAX-traceable and differentiable.
      key: PRNG key (the box candidates).
      cloud_world: (N, 3) observed cloud, world, metres.
      cfg: settings (static).

    Returns:
      TransferResult.
    """
    n_points = cloud_world.shape[0]
    if cfg.n_cloud_candidates > n_points:
        raise ValueError(
            f"transfer_point: n_cloud_candidates={cfg.n_cloud_candidates} > the cloud's "
            f"{n_points} points; lower it in TransferConfig"
        )
    key_pick, key_box = jax.random.split(key)
    picked = jax.random.choice(key_pick, n_points, (cfg.n_cloud_candidates,), replace=False)
    lo = jnp.min(cloud_world, axis=0) - cfg.box_pad_m
    hi = jnp.max(cloud_world, axis=0) + cfg.box_pad_m
    box = jax.random.uniform(key_box, (cfg.n_box_candidates, 3), minval=lo, maxval=hi)
    candidates = jnp.concatenate([cloud_world[picked], box], axis=0)  # (C + B, 3)
    energies = jax.vmap(energy_fn)(candidates)
    energies = jnp.where(jnp.isfinite(energies), energies, jnp.inf)
    _, idx = jax.lax.top_k(-energies, cfg.n_starts)
    starts = candidates[idx]  # (S, 3)
    grad_fn = jax.grad(energy_fn)

    def lr_at(i):
        cos = 0.5 * (1.0 + jnp.cos(jnp.pi * i / cfg.n_iters))
        return cfg.lr * (cfg.lr_final_ratio + (1.0 - cfg.lr_final_ratio) * cos)

    def refine(x0):
        def step(carry, i):
            x, state = carry
            upd, state = adam.update(grad_fn(x), state, lr_at(i))
            return (adam.apply_updates(x, upd), state), None

        (x, _), _ = jax.lax.scan(step, (x0, adam.init(x0)), jnp.arange(cfg.n_iters))
        return x

    x_all = jax.vmap(refine)(starts)
    energy_all = jax.vmap(energy_fn)(x_all)
    energy_all = jnp.where(jnp.isfinite(energy_all), energy_all, jnp.inf)
    best = jnp.argmin(energy_all)
    return TransferResult(x_all[best], energy_all[best], x_all, energy_all)


def descriptor_energy(
    params: dict,
    net_cfg: occnet.OccNetConfig,
    latent: occnet.Latent,
    target_desc: jax.Array,
    layers: str = "all",
):
    """E(x) = mean |f(x | P) - target_desc| over descriptor entries (L1, the reference's).

    Args:
      params, net_cfg: the occupancy network.
      latent: encoding of the observed cloud P.
      target_desc: (D,) descriptor of the reference point on the reference cloud.
      layers: descriptor layers, as `target_desc` was made.

    Returns:
      energy_fn: (3,) world metres -> ().
    """

    def energy_fn(x_world):
        desc = occnet.point_descriptor(params, net_cfg, latent, x_world, layers)
        return jnp.mean(jnp.abs(desc - target_desc))

    return energy_fn


def transfer_keypoints(
    params: dict,
    net_cfg: occnet.OccNetConfig,
    latent_ref: occnet.Latent,
    x_ref_world: jax.Array,
    latent_new: occnet.Latent,
    cloud_new: jax.Array,
    x_true_world: jax.Array,
    key: jax.Array,
    cfg: TransferConfig,
) -> KeypointTransfer:
    """Transfers K reference points from one cloud to another (vmapped over the K points).

    Args:
      params, net_cfg: the occupancy network.
      latent_ref: encoding of the reference cloud.
      x_ref_world: (K, 3) reference points, world, metres.
      latent_new: encoding of the new cloud.
      cloud_new: (N, 3) the new cloud (the starts come from it).
      x_true_world: (K, 3) the true corresponding points (only their energy is reported).
      key: PRNG key.
      cfg: transfer settings (static).

    Returns:
      KeypointTransfer.
    """

    def one(x_ref, x_true, k):
        target = occnet.point_descriptor(params, net_cfg, latent_ref, x_ref, cfg.layers)
        energy_fn = descriptor_energy(params, net_cfg, latent_new, target, cfg.layers)
        res = transfer_point(energy_fn, k, cloud_new, cfg)
        return KeypointTransfer(res.x, res.energy, energy_fn(x_true))

    keys = jax.random.split(key, x_ref_world.shape[0])
    return jax.vmap(one)(x_ref_world, x_true_world, keys)


def load_network(weights: str | None, random_weights: bool, seed: int):
    """(net_cfg, params, "trained" | "random"): the shipped weights unless told otherwise."""
    if not random_weights:
        try:
            net_cfg, params = pretrained.load_pretrained(weights)
            return net_cfg, params, "trained"
        except FileNotFoundError as err:
            print(f"no trained weights ({err}); using random weights: the transfer is meaningless")
    net_cfg = occnet.OccNetConfig()
    return net_cfg, occnet.init(jax.random.PRNGKey(seed), net_cfg), "random"


def save_figure(fig, path: Path) -> None:
    """Saves a matplotlib figure as PNG under a temporary name, then renames it."""
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.partial.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)


# ----------------------------------------------------------------------------------------------
# The figure


@dataclasses.dataclass(frozen=True)
class PointTransferConfig:
    out: str = "results/point_transfer.png"
    weights: str | None = None  # None: the shipped weights
    random_weights: bool = False
    seed: int = 1
    grid: int = 80  # slice resolution (grid x grid energy evaluations)
    n_targets: int = 3  # test mugs: the first upright, the rest in arbitrary poses


def _slice_energy(params, net_cfg, latent, target, T_world_obj, us, vs):
    """E on the posed object x-z plane: (len(vs), len(us)) over u along x_obj, v along z_obj."""
    R, t = T_world_obj[:3, :3], T_world_obj[:3, 3]
    uu, vv = np.meshgrid(us, vs)
    pts = t + uu[..., None] * R[:, 0] + vv[..., None] * R[:, 2]  # (G, G, 3)
    fn = jax.jit(
        jax.vmap(lambda prm, lat, tg, x: descriptor_energy(prm, net_cfg, lat, tg)(x),
                 in_axes=(None, None, None, 0))
    )
    e = fn(params, latent, target, jnp.asarray(pts.reshape(-1, 3), jnp.float32))
    return np.asarray(e).reshape(uu.shape)


def main(cfg: PointTransferConfig) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    net_cfg, params, which = load_network(cfg.weights, cfg.random_weights, cfg.seed)
    key = jax.random.PRNGKey(cfg.seed)
    key_ref, key_new, key_transfer = jax.random.split(key, 3)
    ref_seed = shapes.split_seeds("train", 1, start=cfg.seed)[0]
    new_seeds = shapes.split_seeds("test", cfg.n_targets, start=cfg.seed * cfg.n_targets)
    mug_ref = shapes.sample_params("mug", ref_seed)
    observe_jit = jax.jit(observe, static_argnums=(2, 3))
    T_ref, cloud_ref, n_ref = observe_jit(key_ref, mug_ref, "upright", OBSERVE_CLOUD)
    latent_ref = occnet.encode(params, net_cfg, cloud_ref)
    x_ref = jnp.asarray(keypoints_world(mug_ref, np.asarray(T_ref))[0], jnp.float32)  # handle
    target = occnet.point_descriptor(params, net_cfg, latent_ref, x_ref)
    transfer = jax.jit(
        lambda prm, lat, cloud, k: transfer_point(
            descriptor_energy(prm, net_cfg, lat, target), k, cloud, TransferConfig()
        )
    )

    fig, axes = plt.subplots(1, cfg.n_targets + 1, figsize=(4.2 * (cfg.n_targets + 1), 4.6))
    ax = axes[0]
    c = np.asarray(cloud_ref) - np.asarray(T_ref)[:3, 3]
    Rr = np.asarray(T_ref)[:3, :3]
    cu, cv = c @ Rr[:, 0], c @ Rr[:, 2]
    ax.scatter(cu, cv, s=2, c="0.6")
    xr = np.asarray(x_ref) - np.asarray(T_ref)[:3, 3]
    ax.scatter([xr @ Rr[:, 0]], [xr @ Rr[:, 2]], c="red", s=90, marker="*", label="reference")
    ax.set_title(f"demonstration mug {ref_seed} (train)\nreference point on the handle")
    ax.set_aspect("equal")
    ax.legend(loc="lower left", fontsize=8)
    records = []
    for i, seed_new in enumerate(new_seeds):
        mode = "upright" if i == 0 else "arbitrary"
        mug_new = shapes.sample_params("mug", seed_new)
        T_new, cloud_new, n_new = observe_jit(
            jax.random.fold_in(key_new, i), mug_new, mode, OBSERVE_CLOUD
        )
        if int(n_new) == 0:
            raise ValueError(f"point_transfer: no camera sees test mug {seed_new}; change --seed")
        latent_new = occnet.encode(params, net_cfg, cloud_new)
        res = transfer(params, latent_new, cloud_new, jax.random.fold_in(key_transfer, i))
        T_np = np.asarray(T_new, np.float64)
        x_best = np.asarray(res.x, np.float64)
        err_m = keypoint_error_m(mug_new, "handle", T_np, x_best)
        us = np.linspace(-0.08, 0.14, cfg.grid)
        vs = np.linspace(-0.03, 0.17, cfg.grid)
        energy = _slice_energy(params, net_cfg, latent_new, target, T_np, us, vs)
        ax = axes[i + 1]
        im = ax.imshow(energy, origin="lower", extent=(us[0], us[-1], vs[0], vs[-1]),
                       cmap="viridis", aspect="equal")
        R, t = T_np[:3, :3], T_np[:3, 3]
        d = np.asarray(cloud_new, np.float64) - t
        near = np.abs(d @ R[:, 1]) < 0.01
        ax.scatter(d[near] @ R[:, 0], d[near] @ R[:, 2], s=2, c="white", alpha=0.6,
                   label="cloud within 1 cm of the slice")
        p_true = keypoint_obj(mug_new, "handle")
        xb = R.T @ (x_best - t)
        ax.scatter([p_true[0]], [p_true[2]], c="red", s=90, marker="*", label="true handle point")
        ax.scatter([xb[0]], [xb[2]], c="orange", s=90, marker="x",
                   label=f"transferred ({abs(xb[1]) * 100:.1f} cm off the slice)")
        ax.set_title(f"test mug {seed_new}, {mode} pose\nerror {err_m * 100:.1f} cm")
        ax.set_xlabel("object x (m)")
        ax.legend(loc="lower left", fontsize=7)
        fig.colorbar(im, ax=ax, shrink=0.7)
        records.append({"mug_new_seed": seed_new, "pose": mode, "transfer_error_m": err_m,
                        "best_energy": float(res.energy), "n_valid": int(n_new)})
    fig.suptitle(f"point-descriptor energy E(x) on the object x-z slice ({which} weights)")
    out = Path(cfg.out)
    fig.tight_layout()
    save_figure(fig, out)
    result = {"weights": which, "mug_ref_seed": ref_seed, "targets": records, "png": str(out)}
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
