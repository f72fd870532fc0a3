"""Neural descriptor fields: point descriptors f(x | P) and pose descriptors F(T | P).

A pose descriptor describes a rigid pose T_world_q by the point descriptors of a fixed set of
query points (given in their own frame q, e.g. a gripper's) moved into the world by T_world_q.
The energy of a pose is its descriptor distance to a target (the mean over demonstrations).

All functions take a `Latent` from `occnet.encode`, so centring and scaling are handled inside.
`metric` and `layers` are Python strings (static under jit).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ndfjax import occnet
from ndfjax.occnet import Latent, OccNetConfig

METRICS = ("l1", "l2")


def point_descriptor_field(
    params: dict, cfg: OccNetConfig, latent: Latent, x_world: jax.Array, layers: str = "all"
) -> jax.Array:
    """f(x | P) for one point x_world (3,) metres -> (D,). Same as `occnet.point_descriptor`."""
    return occnet.point_descriptor(params, cfg, latent, x_world, layers)


def _check_pose(T_world_q) -> None:
    shape = getattr(T_world_q, "shape", None)
    if shape is None or tuple(shape) != (4, 4):
        raise ValueError(f"T_world_q must be a (4, 4) homogeneous transform, got shape {shape}.")


def _check_query(query_pts_q) -> None:
    shape = getattr(query_pts_q, "shape", None)
    if shape is None or len(shape) != 2 or shape[1] != 3 or shape[0] == 0:
        raise ValueError(f"query_pts_q must have shape (Q, 3) with Q >= 1, got {shape}.")


def pose_descriptor(
    params: dict,
    cfg: OccNetConfig,
    latent: Latent,
    T_world_q: jax.Array,
    query_pts_q: jax.Array,
    layers: str = "all",
) -> jax.Array:
    """F(T | P): descriptors of the query points moved by T_world_q.

    Args:
      params: occnet parameters.
      cfg: network sizes.
      latent: encoding of the scene cloud P.
      T_world_q: (4, 4) pose of the query frame in the world.
      query_pts_q: (Q, 3) query points in frame q, metres.
      layers: "all", "first" or "last".

    Returns:
      (Q, D) descriptors.
    """
    _check_pose(T_world_q)
    _check_query(query_pts_q)
    R_world_q, t_world_q = T_world_q[:3, :3], T_world_q[:3, 3]
    query_pts_world = query_pts_q @ R_world_q.T + t_world_q  # (Q, 3)
    return jax.vmap(lambda x: occnet.point_descriptor(params, cfg, latent, x, layers))(
        query_pts_world
    )


def descriptor_distance(desc: jax.Array, target: jax.Array, metric: str = "l1") -> jax.Array:
    """Distance between (Q, D) descriptor sets.

    Args:
      desc: (Q, D) descriptors.
      target: (Q, D) target descriptors.
      metric: "l1": mean absolute error over all Q*D entries (the reference's loss);
        "l2": mean over the Q points of the squared L2 distance sum_d (desc - target)^2.

    Returns:
      () distance.
    """
    if metric not in METRICS:
        raise ValueError(f"metric must be one of {METRICS}, got {metric!r}.")
    diff = desc - target
    if metric == "l1":
        return jnp.mean(jnp.abs(diff))
    return jnp.mean(jnp.sum(diff * diff, axis=-1))


def check_energy_args(
    cfg: OccNetConfig, T_world_q, query_pts_q, target, layers: str = "all"
) -> None:
    """Raises ValueError unless T_world_q (4, 4), query_pts_q (Q, 3) and target (Q, D) fit."""
    d = occnet.descriptor_dim(cfg, layers)
    if tuple(target.shape) != (query_pts_q.shape[0], d):
        raise ValueError(
            f"target must have shape (Q, D) = ({query_pts_q.shape[0]}, {d}) for layers="
            f"{layers!r}, got {tuple(target.shape)}."
        )
    _check_pose(T_world_q)
    _check_query(query_pts_q)


def pose_energy(
    params: dict,
    cfg: OccNetConfig,
    latent: Latent,
    T_world_q: jax.Array,
    query_pts_q: jax.Array,
    target: jax.Array,
    metric: str = "l1",
    layers: str = "all",
) -> jax.Array:
    """Energy of one pose: `descriptor_distance(F(T_world_q | P), target, metric)`.

    Args:
      params: occnet parameters.
      cfg: network sizes.
      latent: encoding of the scene cloud P.
      T_world_q: (4, 4) pose.
      query_pts_q: (Q, 3) query points in frame q, metres.
      target: (Q, D) target descriptors (e.g. from `target_descriptor`).
      metric: "l1" or "l2" (see `descriptor_distance`).
      layers: "all", "first" or "last"; must match how target was built.

    Returns:
      () energy.
    """
    if metric not in METRICS:
        raise ValueError(f"metric must be one of {METRICS}, got {metric!r}.")
    check_energy_args(cfg, T_world_q, query_pts_q, target, layers)
    d = occnet.descriptor_dim(cfg, layers)
    R_world_q, t_world_q = T_world_q[:3, :3], T_world_q[:3, 3]
    query_pts_world = query_pts_q @ R_world_q.T + t_world_q  # (Q, 3)

    def point_term(x_world, target_row):
        # Same value as descriptor_distance(pose_descriptor(...), target), but normalising and
        # comparing layer by layer: the concatenated (Q, D) descriptor and difference are never
        # built, which matters when this is vmapped over thousands of poses.
        pieces = occnet.descriptor_pieces(params, cfg, latent, x_world, layers)
        sq = sum(jnp.sum(a * a) for a in pieces)
        is_zero = sq <= 0.0
        # Double where: 1/sqrt(sq) and its gradient are infinite at sq = 0 (as vn.safe_normalize).
        inv_norm = jnp.where(is_zero, 0.0, jax.lax.rsqrt(jnp.where(is_zero, 1.0, sq)))
        total, start = 0.0, 0
        for a in pieces:
            diff = a * inv_norm - target_row[start : start + a.shape[0]]
            total = total + (jnp.sum(jnp.abs(diff)) if metric == "l1" else jnp.sum(diff * diff))
            start += a.shape[0]
        return total

    per_point = jax.vmap(point_term)(query_pts_world, target)  # (Q,)
    if metric == "l1":
        return jnp.sum(per_point) / (per_point.shape[0] * d)
    return jnp.mean(per_point)


def batched_pose_energy(
    params: dict,
    cfg: OccNetConfig,
    latent: Latent,
    T_batch: jax.Array,
    query_pts_q: jax.Array,
    target: jax.Array,
    metric: str = "l1",
    layers: str = "all",
    chunk_size: int | None = None,
) -> jax.Array:
    """Energies of B poses against one target, in one traceable call.

    Args:
      params: occnet parameters.
      cfg: network sizes.
      latent: encoding of the scene cloud P.
      T_batch: (B, 4, 4) poses.
      query_pts_q: (Q, 3) query points in frame q, metres.
      target: (Q, D) target descriptors.
      metric: "l1" or "l2".
      layers: "all", "first" or "last".
      chunk_size: None evaluates all B poses at once (one vmap): every layer's activations of
        all B*Q points are live at once; for 4096 poses x 500 points at defaults XLA (CPU
        compile, `experiments/param_count.py --memory`) estimates 31.5 GB of temporaries. An
        integer evaluates chunks of that many poses in sequence (`jax.lax.map`), bounding
        memory by the chunk (3.9 GB for chunk_size=512); still one jit-able call.

    Returns:
      (B,) energies.
    """
    return map_poses(
        lambda T: pose_energy(params, cfg, latent, T, query_pts_q, target, metric, layers),
        T_batch, chunk_size)


def map_poses(energy_fn, T_batch: jax.Array, chunk_size: int | None = None) -> jax.Array:
    """energy_fn (4, 4) -> () over T_batch (B, 4, 4) -> (B,): one vmap, or chunk_size poses at a
    time (`jax.lax.map`) when chunk_size is an integer (see `batched_pose_energy`)."""
    if T_batch.ndim != 3 or tuple(T_batch.shape[1:]) != (4, 4):
        raise ValueError(f"T_batch must have shape (B, 4, 4), got {tuple(T_batch.shape)}.")
    if chunk_size is None:
        return jax.vmap(energy_fn)(T_batch)
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be a positive integer or None, got {chunk_size}.")
    return jax.lax.map(energy_fn, T_batch, batch_size=chunk_size)


def target_descriptor(
    params: dict,
    cfg: OccNetConfig,
    clouds_world: jax.Array,
    T_world_q: jax.Array,
    query_pts_q: jax.Array,
    layers: str = "all",
) -> jax.Array:
    """Target pose descriptor: the mean over K demonstrations.

    Each demonstration k is encoded from its own cloud (so centred on its own cloud mean) and
    described at its own demonstrated pose. The mean of unit descriptors is not re-normalised
    (as in the reference).

    Args:
      params: occnet parameters.
      cfg: network sizes.
      clouds_world: (K, N, 3) demonstration clouds, world frame, metres.
      T_world_q: (K, 4, 4) demonstrated poses of the query frame.
      query_pts_q: (Q, 3) query points in frame q, metres.
      layers: "all", "first" or "last".

    Returns:
      (Q, D) mean descriptors.
    """
    shape = getattr(clouds_world, "shape", None)
    if shape is None or len(shape) != 3:
        raise ValueError(f"clouds_world must have shape (K, N, 3), got {shape}.")
    if tuple(T_world_q.shape) != (shape[0], 4, 4):
        raise ValueError(
            f"T_world_q must have shape (K, 4, 4) = ({shape[0]}, 4, 4), "
            f"got {tuple(T_world_q.shape)}."
        )
    if shape[0] == 0:
        raise ValueError("clouds_world holds no demonstrations (K = 0).")
    for k in range(shape[0]):
        # Host-side checks per demo (values only when concrete); then one vmapped encode.
        occnet.validate_cloud(clouds_world[k], cfg)
    _check_query(query_pts_q)

    def one_demo(cloud_world, T):
        latent = occnet.encode_unchecked(params, cfg, cloud_world)
        return pose_descriptor(params, cfg, latent, T, query_pts_q, layers)

    return jnp.mean(jax.vmap(one_demo)(jnp.asarray(clouds_world), T_world_q), axis=0)
