"""Training's loss, learning-rate schedule and shape bank: pure functions of a `TrainConfig`.

Split from `ndfjax.train` (which re-exports the public names: `train.learning_rate`,
`train.make_bank`, ...); the jitted step there calls them.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
import numpy as np

from ndfjax import occnet, shapes

if TYPE_CHECKING:
    from ndfjax.train import TrainConfig

PyTree = Any


def sigmoid_bce_with_logits(logits: jax.Array, labels: jax.Array) -> jax.Array:
    """Binary cross-entropy of sigmoid(logits) against labels, element-wise, stable form.

    -[y log s(l) + (1 - y) log(1 - s(l))] = max(l, 0) - l y + log(1 + exp(-|l|)).

    Args:
      logits: (...) float, occupancy logits.
      labels: (...) in {0, 1} (or [0, 1]).

    Returns:
      (...) float32, per-element loss in nats.
    """
    labels = labels.astype(logits.dtype)
    return jnp.maximum(logits, 0.0) - logits * labels + jnp.log1p(jnp.exp(-jnp.abs(logits)))


def learning_rate(cfg: TrainConfig, step: jax.Array) -> jax.Array:
    """Learning rate used for the update that takes the state from `step` to `step + 1`."""
    s = jnp.asarray(step, jnp.float32)
    lr = jnp.asarray(cfg.lr, jnp.float32)
    if cfg.lr_schedule == "cosine":
        start = max(cfg.warmup_steps, cfg.decay_start)
        total = max(cfg.steps - start, 1)
        frac = jnp.clip((s - start) / total, 0.0, 1.0)
        cos = 0.5 * (1.0 + jnp.cos(jnp.pi * frac))
        lr = lr * (cfg.min_lr_ratio + (1.0 - cfg.min_lr_ratio) * cos)
    if cfg.warmup_steps > 0:
        lr = lr * jnp.minimum((s + 1.0) / cfg.warmup_steps, 1.0)
    return lr


def make_bank(cfg: TrainConfig) -> tuple[PyTree, np.ndarray]:
    """Stacks the training-split shape parameters of every category into one bank.

    Returns:
      (bank, category_index): bank is a ShapeParams pytree with a leading axis of
      len(categories) * train_instances_per_category; category_index (M,) int32 is the index
      into `cfg.categories` of each bank entry.
    """
    seeds = shapes.split_seeds("train", cfg.train_instances_per_category)
    items, cats = [], []
    for c_idx, cat in enumerate(cfg.categories):
        for seed in seeds:
            items.append(shapes.sample_params(cat, int(seed), family=cfg.family))
            cats.append(c_idx)
    return shapes.stack_params(items), np.asarray(cats, np.int32)


def bank_size(bank: PyTree) -> int:
    return int(jax.tree_util.tree_leaves(bank)[0].shape[0])


def example_weights(sample: PyTree, batch_size: int) -> jax.Array:
    """(B,) weight of each example: 1, or the sample's own `valid` flag when it has one."""
    valid = getattr(sample, "valid", None)
    if valid is None:
        return jnp.ones((batch_size,), jnp.float32)
    valid = jnp.asarray(valid)
    if valid.ndim == 1:  # one flag per example
        return valid.astype(jnp.float32)
    return jnp.ones((batch_size,), jnp.float32)  # per-point masks are the encoder's business


def example_logits(params: PyTree, net_cfg: occnet.OccNetConfig, cloud_world, query_world):
    """Occupancy logits of one example.

    Args:
      params: network parameters.
      net_cfg: network config.
      cloud_world: (N, 3) metres, the partial point cloud.
      query_world: (Q, 3) metres, the query points.

    Returns:
      (Q,) float32 logits.
    """
    latent = occnet.encode(params, net_cfg, cloud_world)
    return jax.vmap(lambda x: occnet.occupancy_logit(params, net_cfg, latent, x))(query_world)


def loss_and_metrics(params: PyTree, cfg: TrainConfig, batch: PyTree) -> tuple[jax.Array, dict]:
    """Mean BCE over all queries of the batch, and accuracy at probability 0.5.

    Args:
      params: network parameters.
      cfg: the run's config.
      batch: a Sample with a leading batch axis: cloud (B, N, 3), query (B, Q, 3), occ (B, Q).

    Returns:
      (loss (), {"loss", "acc"}).
    """
    logits = jax.vmap(example_logits, (None, None, 0, 0))(
        params, cfg.net, batch.cloud, batch.query
    )  # (B, Q)
    labels = batch.occ.astype(jnp.float32)
    per_query = sigmoid_bce_with_logits(logits, labels)
    if cfg.bce_eps > 0:
        # The reference's probability clamp bounds the per-query loss at -log(eps).
        per_query = jnp.minimum(per_query, -math.log(cfg.bce_eps))
    w = example_weights(batch, logits.shape[0])[:, None] * jnp.ones_like(per_query)
    denom = jnp.maximum(jnp.sum(w), 1.0)
    loss = jnp.sum(per_query * w) / denom
    correct = ((logits > 0.0) == (labels > 0.5)).astype(jnp.float32)
    acc = jnp.sum(correct * w) / denom
    return loss, {"loss": loss, "acc": acc}


def global_norm(tree: PyTree) -> jax.Array:
    return jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in jax.tree_util.tree_leaves(tree)))
