"""Evaluation of the occupancy network during training: IoU on a dense grid of test instances.

`make_eval_fn(cfg)` builds `evaluate(params) -> {"<category>/<pose>": mean IoU, ...}` over the
test split of `ndfjax.shapes` (upright and arbitrary poses, clouds fixed by the seed), one jit
for everything; `instance_iou` is the measure of one posed instance.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh

from ndfjax import checkpoint, data, occnet, shapes, sharding

if TYPE_CHECKING:
    from ndfjax import train

PyTree = Any

EVAL_POSES = ("upright", "arbitrary")


def eval_sample_config(sample_cfg: data.SampleConfig) -> data.SampleConfig:
    """The training sample config without depth noise (the evaluation's clouds)."""
    cloud = dataclasses.replace(sample_cfg.cloud, depth_noise_std_m=0.0)
    return dataclasses.replace(sample_cfg, cloud=cloud)


def _unit_grid(n: int) -> np.ndarray:
    """(n^3, 3) cell-centre coordinates in [0, 1]^3."""
    u = (np.arange(n, dtype=np.float32) + 0.5) / n
    g = np.stack(np.meshgrid(u, u, u, indexing="ij"), axis=-1)
    return g.reshape(-1, 3)


def instance_iou(
    params: PyTree,
    cfg: train.TrainConfig,
    shape_params: PyTree,
    key: jax.Array,
    T_world_obj: jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """IoU of the predicted occupancy (p > 0.5) on a dense grid around one posed instance.

    The cloud is made as in training (`data.sample_at_pose`, the same cameras and cloud
    settings) without depth noise; the grid (cfg.eval_grid^3 cell centres) spans the object's
    bounding box, grown by cfg.eval_pad per side, in the object frame, posed with T_world_obj;
    the truth is `shapes.occupancy` at the grid points. Traceable.

    Args:
      params: network parameters.
      cfg: the run's config.
      shape_params: one instance's ShapeParams.
      key: PRNG key of the cloud.
      T_world_obj: (4, 4) the object's pose.

    Returns:
      (iou () float32 in [0, 1] (1 when prediction and truth are both empty),
       valid () bool: the cameras saw enough points for a cloud).
    """
    sample = data.sample_at_pose(key, shape_params, T_world_obj, eval_sample_config(cfg.sample))
    lo, hi = shapes.bounding_box(shape_params)
    lo, hi = jnp.asarray(lo, jnp.float32), jnp.asarray(hi, jnp.float32)
    pad = cfg.eval_pad * (hi - lo)
    grid_obj = (lo - pad) + jnp.asarray(_unit_grid(cfg.eval_grid)) * (hi - lo + 2 * pad)
    grid_world = grid_obj @ T_world_obj[:3, :3].T + T_world_obj[:3, 3]
    truth = jax.vmap(lambda p: shapes.occupancy(shape_params, p))(grid_obj).astype(bool)

    latent = occnet.encode(params, cfg.net, sample.cloud)
    n = grid_world.shape[0]
    chunk = min(cfg.eval_chunk, n)
    n_pad = -n % chunk
    pts = jnp.concatenate([grid_world, jnp.zeros((n_pad, 3), grid_world.dtype)])
    logits = jax.lax.map(
        lambda c: jax.vmap(lambda x: occnet.occupancy_logit(params, cfg.net, latent, x))(c),
        pts.reshape(-1, chunk, 3),
    ).reshape(-1)[:n]  # (G^3,)
    pred = logits > 0.0
    inter = jnp.sum(pred & truth)
    union = jnp.sum(pred | truth)
    iou = jnp.where(union > 0, inter / jnp.maximum(union, 1), 1.0).astype(jnp.float32)
    return iou, sample.valid


def make_eval_fn(cfg: train.TrainConfig, mesh: Mesh | None = None) -> Callable[[PyTree], dict]:
    """Builds `evaluate(params) -> {"<category>/<pose>": mean IoU, ...}` on test-split instances.

    Each of cfg.eval_instances_per_category test instances (`shapes.split_seeds("test", n)`) of
    every category is posed upright (random yaw) and arbitrarily (uniform rotation, held above
    the table), with poses and clouds fixed by cfg.seed, so that numbers of two checkpoints are
    comparable. Instances whose cloud the cameras do not see are left out of the mean;
    "<category>/<pose>/n" holds how many counted. One jit for everything (the cloud pipeline is
    traced once, vmapped over the two poses), instances looped with lax.map to bound memory.
    """
    seeds = shapes.split_seeds("test", cfg.eval_instances_per_category)
    n_per = len(seeds)
    items = [shapes.sample_params(cat, int(s), family=cfg.family)
             for cat in cfg.categories for s in seeds]
    bank = shapes.stack_params(items)
    # Raw key data (hashable as a tuple) so that the jitted function can be cached.
    key_eval = tuple(int(v) for v in np.asarray(
        jax.random.key_data(jax.random.fold_in(jax.random.key(cfg.seed), 0x5EED))))
    if mesh is not None:
        bank = sharding.put_replicated(bank, mesh)
    fn = _eval_jit(_eval_relevant(cfg), mesh, key_eval)

    def evaluate(params: PyTree) -> dict:
        ious, valid = (np.asarray(checkpoint.host(a)) for a in fn(params, bank))  # (M, 2) each
        out = {}
        for c_idx, cat in enumerate(cfg.categories):
            rows = slice(c_idx * n_per, (c_idx + 1) * n_per)
            for p_idx, pose in enumerate(EVAL_POSES):
                v = valid[rows, p_idx]
                out[f"{cat}/{pose}"] = float(np.mean(ious[rows, p_idx][v])) if v.any() else math.nan
                out[f"{cat}/{pose}/n"] = int(v.sum())
        return out

    return evaluate


def _eval_relevant(cfg: train.TrainConfig) -> train.TrainConfig:
    """cfg with the fields that cannot change the evaluation's computation neutralised."""
    return dataclasses.replace(
        cfg, lr=1.0, steps=0, eval_every=0, ckpt_every=0, log_every=1, warmup_steps=0,
        lr_schedule="constant", min_lr_ratio=0.0, grad_clip_norm=0.0, batch_size=1,
        train_instances_per_category=1, seed=0, data_parallel="auto", bce_eps=0.0,
        categories=shapes.CATEGORIES[:1], eval_instances_per_category=1,
    )


@functools.lru_cache(maxsize=8)
def _eval_jit(cfg: train.TrainConfig, mesh: Mesh | None, key_eval: tuple) -> Callable:
    scfg = eval_sample_config(cfg.sample)

    def per_instance(params, shape_params, key):
        k_up, k_arb, k_cloud = jax.random.split(key, 3)
        T_all = jnp.stack([
            data.sample_pose(k_up, shape_params, "upright", scfg),
            data.sample_pose(k_arb, shape_params, "arbitrary", scfg),
        ])  # (2, 4, 4) in the order of EVAL_POSES
        keys = jax.random.split(k_cloud, len(EVAL_POSES))
        return jax.vmap(lambda k, T: instance_iou(params, cfg, shape_params, k, T))(keys, T_all)

    def run(params, bank):
        with sharding.precision_ctx(cfg):
            key = jax.random.wrap_key_data(jnp.asarray(key_eval, jnp.uint32))
            keys = jax.random.split(key, int(jax.tree_util.tree_leaves(bank)[0].shape[0]))
            return jax.lax.map(lambda kp: per_instance(params, kp[1], kp[0]), (keys, bank))

    if mesh is None:
        return jax.jit(run)
    rep = sharding.replicated(mesh)
    return jax.jit(run, in_shardings=(rep, rep), out_shardings=rep)
