"""Training of the VN occupancy network: loss, data-parallel jitted step, evaluation, checkpoints.

The whole training step is ONE jitted call: it draws the batch's instances and per-example PRNG
keys from `fold_in(state.key, state.step)`, generates the partial clouds and occupancy labels on
the fly (`data.make_sample`, vmapped), runs the network forward and backward and applies Adam. So
the run is a pure function of the seed and the step count: resuming from a checkpoint at step k
and training on to step n gives bit-identical parameters to training straight to n.

Data parallelism: a 1-D `jax.sharding.Mesh` over the devices (axis "data"). The per-example keys
(hence the generated batch) are sharded along "data" with `NamedSharding(P("data"))`; params and
optimiser state are replicated (`NamedSharding(P())`). The compiler partitions the vmapped batch
and inserts the all-reduce of the mean gradient. One code path serves 1 and many devices (and
several processes after `jax.distributed.initialize`).

Checkpoints: a folder holding `params-<step>.npz`, `opt_mu-<step>.npz`, `opt_nu-<step>.npz` and
`state.json` (step, PRNG key data, Adam count, config, SHA-256 of each array file). Every file is
written to a temporary name in the same folder and `os.replace`d; `state.json` is written last,
so it is the commit point: a crash mid-save leaves the previous checkpoint intact, and the array
files of older steps are deleted only after the new `state.json` is in place. Arrays are stored
as flat dicts keyed by '/'-joined pytree paths (each file under the 16 MiB transfer limit for
the reference-size model: ~7 MB of float32 each).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import io
import json
import math
import os
import time
import typing
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from ndfjax import adam, data, occnet, shapes, validate

PyTree = Any

CHECKPOINT_FORMAT = 1
DATA_SOURCES = ("procedural", "meshes")
_STATE_FILE = "state.json"


# --------------------------------------------------------------------------------------------
# Configuration and state
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Everything that defines a training run (saved with every checkpoint as JSON).

    Attributes:
      net: the occupancy network's sizes.
      sample: how training samples (partial cloud + labelled queries) are generated.
      lr: peak Adam learning rate (1e-4 as in the reference).
      batch_size: GLOBAL batch size, split over the devices (16 as in the reference).
      steps: total number of optimiser steps.
      eval_every: evaluate the IoU every this many steps (0: only at the end).
      ckpt_every: write a checkpoint every this many steps (0: only at the end).
      log_every: write a log line every this many steps.
      seed: the one seed of the run (init, data, evaluation instances' clouds).
      categories: the shape categories trained on (mixed batches).
      train_instances_per_category: size of the per-category bank of training shapes
        (`shapes.split_seeds("train", n)`).
      family: the procedural shape family of the training bank and the evaluation instances
        (`shapes.FAMILIES`): "v1" (the shipped weights') or "rich" (`shapes_rich.py`).
      bce_eps: the reference clamps the sigmoid output to [eps, 1 - eps] before the log. We use
        the numerically stable logits form softplus(l) - y l (as optax's
        `sigmoid_binary_cross_entropy`, written here), which never takes the log of zero; the
        clamp survives only as a cap of the per-query loss at -log(bce_eps) (0: no cap).
      warmup_steps: linear learning-rate warm-up from 0 over this many steps (0: none).
      lr_schedule: "constant" or "cosine" (cosine decay from lr to lr * min_lr_ratio at `steps`).
      min_lr_ratio: final learning rate of the cosine schedule, as a fraction of lr.
      grad_clip_norm: clip the gradient to this global L2 norm (0: no clipping).
      data_parallel: "auto" (on when more than one device), "on" or "off" (first device only).
      matmul_precision: `jax.default_matmul_precision` inside the step: "default" (TF32 on
        recent NVIDIA GPUs, fine for training), "high" or "highest" (full float32).
      adam_b1, adam_b2, adam_eps: Adam's constants (PyTorch/optax defaults, as the reference).
      eval_grid: points per axis of the dense evaluation grid (grid^3 points per instance).
      eval_instances_per_category: test-split instances per category and pose mode.
      eval_chunk: grid points per decoder call inside the evaluation (bounds memory).
      eval_pad: the grid covers the object's bounding box grown by this fraction per side.
      data_source: "procedural" (the bank of `ndfjax.shapes`, `make_bank`) or "meshes" (a
        `DataSource` passed to `train`, e.g. `ndfjax.mesh_dataset.build_source`; then
        `categories` are the dataset's own names, any strings).

    Ranges (ValueError otherwise, before anything is trained or written): lr, log_every,
    adam_eps, eval_chunk, eval_instances_per_category > 0; batch_size, train_instances_per_category
    >= 1; steps, eval_every, ckpt_every, warmup_steps, grad_clip_norm, eval_pad >= 0; bce_eps in
    [0, 0.5); min_lr_ratio in [0, 1]; adam_b1, adam_b2 in [0, 1); eval_grid >= 2.
    """

    net: occnet.OccNetConfig = dataclasses.field(default_factory=lambda: occnet.OccNetConfig())
    # Mixed upright / arbitrary poses: the evaluation covers both.
    sample: data.SampleConfig = dataclasses.field(
        default_factory=lambda: data.SampleConfig(pose_mode="mixed")
    )
    lr: float = 1e-4
    batch_size: int = 16
    steps: int = 100_000
    eval_every: int = 5_000
    ckpt_every: int = 1_000
    log_every: int = 50
    seed: int = 0
    categories: tuple[str, ...] = ("mug", "bowl", "bottle")
    train_instances_per_category: int = 1_000
    family: str = "v1"
    bce_eps: float = 1e-5
    warmup_steps: int = 0
    lr_schedule: str = "constant"
    min_lr_ratio: float = 0.0
    grad_clip_norm: float = 0.0
    data_parallel: str = "auto"
    matmul_precision: str = "default"
    adam_b1: float = 0.9
    adam_b2: float = 0.999
    adam_eps: float = 1e-8
    eval_grid: int = 48
    eval_instances_per_category: int = 10
    eval_chunk: int = 8192
    eval_pad: float = 0.1
    data_source: str = "procedural"

    def __post_init__(self):
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}.")
        if self.steps < 0:
            raise ValueError(f"steps must be >= 0, got {self.steps}.")
        validate.positive("TrainConfig", lr=self.lr, log_every=self.log_every,
                          adam_eps=self.adam_eps, eval_chunk=self.eval_chunk,
                          eval_instances_per_category=self.eval_instances_per_category)
        validate.non_negative("TrainConfig", eval_every=self.eval_every,
                              ckpt_every=self.ckpt_every, warmup_steps=self.warmup_steps,
                              grad_clip_norm=self.grad_clip_norm, eval_pad=self.eval_pad)
        validate.in_range("TrainConfig", "bce_eps", self.bce_eps, 0.0, 0.5, hi_open=True)
        validate.in_range("TrainConfig", "min_lr_ratio", self.min_lr_ratio, 0.0, 1.0)
        validate.in_range("TrainConfig", "adam_b1", self.adam_b1, 0.0, 1.0, hi_open=True)
        validate.in_range("TrainConfig", "adam_b2", self.adam_b2, 0.0, 1.0, hi_open=True)
        if self.lr_schedule not in ("constant", "cosine"):
            raise ValueError(
                f"lr_schedule must be 'constant' or 'cosine', got {self.lr_schedule!r}."
            )
        if self.data_parallel not in ("auto", "on", "off"):
            raise ValueError(
                f"data_parallel must be 'auto', 'on' or 'off', got {self.data_parallel!r}."
            )
        if self.matmul_precision not in ("default", "high", "highest", "float32", "tensorfloat32",
                                         "bfloat16"):
            raise ValueError(f"unknown matmul_precision {self.matmul_precision!r}.")
        if self.data_source not in DATA_SOURCES:
            raise ValueError(f"data_source must be one of {DATA_SOURCES}, got "
                             f"{self.data_source!r}.")
        procedural = self.data_source == "procedural"
        unknown = [c for c in self.categories if procedural and c not in shapes.CATEGORIES]
        if unknown or not self.categories:
            raise ValueError(
                f"categories must be a non-empty subset of {shapes.CATEGORIES}, got "
                f"{self.categories}."
            )
        if self.family not in shapes.FAMILIES:
            raise ValueError(f"family must be one of {shapes.FAMILIES}, got {self.family!r}.")
        if self.train_instances_per_category < 1:
            raise ValueError("train_instances_per_category must be >= 1.")
        if self.eval_grid < 2:
            raise ValueError(f"eval_grid must be >= 2, got {self.eval_grid}.")

    @staticmethod
    def tiny(**overrides) -> TrainConfig:
        """A config small enough for CPU tests (tiny network, 128 points, 128 queries, batch 4)."""
        sample = data.SampleConfig(
            cloud=data.CloudConfig(n_points=128, n_rays_per_cam=128, min_valid_points=32,
                                   n_steps=24, n_refine=4),
            n_query=128,
            n_project_iters=1,  # fewer unrolled SDF gradients: a faster compile on CPU
            pose_mode="mixed",
        )
        base = dict(
            net=occnet.OccNetConfig.tiny(),
            sample=sample,
            lr=1e-2,
            batch_size=4,
            steps=40,
            eval_every=0,
            ckpt_every=0,
            log_every=10,
            train_instances_per_category=4,
            eval_grid=12,
            eval_instances_per_category=1,
            eval_chunk=512,
        )
        base.update(overrides)
        return TrainConfig(**base)

    def to_dict(self) -> dict:
        """JSON-ready dict (nested configs as dicts, tuples as lists)."""
        return _to_jsonable(dataclasses.asdict(self))

    @staticmethod
    def from_dict(d: Mapping) -> TrainConfig:
        """Inverse of `to_dict`; unknown keys raise ValueError."""
        return dataclass_from_dict(TrainConfig, d)


class TrainState(NamedTuple):
    """The whole state of a run; a pytree (saved and loaded exactly).

    Attributes:
      params: the network parameters (pytree of float32 arrays).
      opt_state: adam.AdamState over params.
      step: () int32, optimiser steps done.
      key: (2,) uint32 raw PRNG key data (`jax.random.key_data`), so it round-trips through
        files bit-exactly; the step's randomness is `fold_in(key, step)`.
    """

    params: PyTree
    opt_state: adam.AdamState
    step: jax.Array
    key: jax.Array


class DataSource(NamedTuple):
    """Training shapes other than the procedural bank (`TrainConfig.data_source="meshes"`).

    Attributes:
      bank: one instance's shape params per entry, stacked along a leading axis (pytree).
      shape_fns: `data.ShapeFns` over one entry (hashable: it keys the compiled step).
      make_eval: (cfg, jax mesh) -> evaluate(params) -> {"<name>": IoU, ...}, or None (no
        evaluation).
    """

    bank: PyTree
    shape_fns: data.ShapeFns
    make_eval: Callable | None = None


def _bank_and_fns(cfg: TrainConfig, source: DataSource | None):
    """(bank, shape_fns or None) of a run: the procedural bank, or the source's."""
    if source is None:
        if cfg.data_source != "procedural":
            raise ValueError(f"TrainConfig.data_source={cfg.data_source!r} needs a DataSource "
                             "(e.g. ndfjax.mesh_dataset.build_source); none was given.")
        return make_bank(cfg)[0], None
    if cfg.data_source == "procedural":
        raise ValueError("a DataSource was given but TrainConfig.data_source is 'procedural'; "
                         "set data_source='meshes'.")
    return source.bank, source.shape_fns


def init_state(cfg: TrainConfig) -> TrainState:
    """Fresh parameters, Adam state and PRNG key from `cfg.seed`."""
    key = jax.random.key(cfg.seed)
    key_init, key_run = jax.random.split(key)
    params = occnet.init(key_init, cfg.net)
    return TrainState(
        params=params,
        opt_state=adam.init(params),
        step=jnp.zeros((), jnp.int32),
        key=jax.random.key_data(key_run),
    )


# --------------------------------------------------------------------------------------------
# Loss, schedule, batch
# --------------------------------------------------------------------------------------------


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
        total = max(cfg.steps - cfg.warmup_steps, 1)
        frac = jnp.clip((s - cfg.warmup_steps) / total, 0.0, 1.0)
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


def _bank_size(bank: PyTree) -> int:
    return int(jax.tree_util.tree_leaves(bank)[0].shape[0])


def _example_weights(sample: PyTree, batch_size: int) -> jax.Array:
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
    w = _example_weights(batch, logits.shape[0])[:, None] * jnp.ones_like(per_query)
    denom = jnp.maximum(jnp.sum(w), 1.0)
    loss = jnp.sum(per_query * w) / denom
    correct = ((logits > 0.0) == (labels > 0.5)).astype(jnp.float32)
    acc = jnp.sum(correct * w) / denom
    return loss, {"loss": loss, "acc": acc}


def _global_norm(tree: PyTree) -> jax.Array:
    return jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in jax.tree_util.tree_leaves(tree)))


# --------------------------------------------------------------------------------------------
# Devices and the jitted step
# --------------------------------------------------------------------------------------------


def make_mesh(cfg: TrainConfig) -> Mesh:
    """1-D mesh (axis "data") over all devices, or over the first one when data_parallel is off.

    Raises:
      ValueError: if data_parallel is "on" with one device, or the global batch size does not
        divide by the number of devices.
    """
    devices = jax.devices()
    if cfg.data_parallel == "off":
        devices = devices[:1]
    elif cfg.data_parallel == "on" and len(devices) < 2:
        raise ValueError(
            "data_parallel='on' needs more than one device, but JAX sees "
            f"{len(devices)} ({devices}). Use 'auto' or 'off'."
        )
    n = len(devices)
    if cfg.batch_size % n:
        raise ValueError(
            f"The global batch_size {cfg.batch_size} does not divide by the {n} devices of the "
            f"data-parallel mesh. Choose a batch size that is a multiple of {n}, or set "
            "data_parallel='off'."
        )
    return Mesh(np.asarray(devices), ("data",))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def batch_sharded(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P("data"))


def put_replicated(tree: PyTree, mesh: Mesh) -> PyTree:
    """Places host values on every device of the mesh (works across processes too)."""
    sharding = replicated(mesh)

    def put(x):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])

    return jax.tree_util.tree_map(put, tree)


def _precision_ctx(cfg: TrainConfig):
    return jax.default_matmul_precision(cfg.matmul_precision)


def make_batch_in_step(
    cfg: TrainConfig, bank: PyTree, key_step: jax.Array, mesh: Mesh | None = None,
    shape_fns: data.ShapeFns | None = None,
) -> PyTree:
    """Draws the global batch of one step (traceable).

    Instances are drawn uniformly with replacement from the bank; each example gets its own key,
    and the keys are sharded along the "data" axis so that each device generates its slice.

    Args:
      cfg: the run's config.
      bank: ShapeParams with a leading bank axis.
      key_step: typed PRNG key of this step.
      mesh: the data-parallel mesh (None: no sharding constraint).
      shape_fns: the bank's shape functions (None: the procedural shapes).

    Returns:
      a Sample with leading axis batch_size.
    """
    key_idx, key_examples = jax.random.split(key_step)
    idx = jax.random.randint(key_idx, (cfg.batch_size,), 0, _bank_size(bank))
    keys = jax.random.key_data(jax.random.split(key_examples, cfg.batch_size))  # (B, 2) uint32
    if mesh is not None:
        idx = jax.lax.with_sharding_constraint(idx, batch_sharded(mesh))
        keys = jax.lax.with_sharding_constraint(keys, batch_sharded(mesh))
    instances = jax.tree_util.tree_map(lambda a: a[idx], bank)
    batch = jax.vmap(lambda k, p: data.make_sample(jax.random.wrap_key_data(k), p, cfg.sample,
                                                   shape_fns=shape_fns))(keys, instances)
    if mesh is not None:
        batch = jax.lax.with_sharding_constraint(batch, batch_sharded(mesh))
    return batch


def train_step(
    state: TrainState, bank: PyTree, cfg: TrainConfig, mesh: Mesh | None = None,
    shape_fns: data.ShapeFns | None = None,
) -> tuple[TrainState, dict]:
    """One optimiser step: batch generation, forward, backward, clipping, Adam (traceable).

    Returns:
      (new_state, metrics) with metrics {"loss", "acc", "grad_norm", "lr"} of this step's batch.
    """
    with _precision_ctx(cfg):
        key = jax.random.wrap_key_data(state.key)
        batch = make_batch_in_step(cfg, bank, jax.random.fold_in(key, state.step), mesh,
                                   shape_fns)
        grads, metrics = jax.grad(loss_and_metrics, has_aux=True)(state.params, cfg, batch)
        grad_norm = _global_norm(grads)
        if cfg.grad_clip_norm > 0:
            scale = jnp.minimum(1.0, cfg.grad_clip_norm / jnp.maximum(grad_norm, 1e-12))
            grads = jax.tree_util.tree_map(lambda g: g * scale, grads)
        lr = learning_rate(cfg, state.step)
        updates, opt_state = adam.update(
            grads, state.opt_state, lr, cfg.adam_b1, cfg.adam_b2, cfg.adam_eps
        )
        params = adam.apply_updates(state.params, updates)
    new_state = TrainState(params, opt_state, state.step + 1, state.key)
    return new_state, dict(metrics, grad_norm=grad_norm, lr=lr)


def _step_relevant(cfg: TrainConfig) -> TrainConfig:
    """cfg with the fields that cannot change the step's computation set to their defaults."""
    neutral = dict(eval_every=0, ckpt_every=0, log_every=1, eval_grid=2,
                   eval_instances_per_category=1, eval_chunk=1, eval_pad=0.0,
                   train_instances_per_category=1, categories=shapes.CATEGORIES[:1], seed=0)
    if cfg.lr_schedule == "constant":
        neutral["steps"] = 0
    return dataclasses.replace(cfg, **neutral)


def make_train_step(cfg: TrainConfig, mesh: Mesh,
                    shape_fns: data.ShapeFns | None = None) -> Callable:
    """The jitted step `(state, bank) -> (state, metrics)` with explicit shardings.

    State and bank are replicated, the batch inside is sharded along "data"; the state buffers
    are donated (the caller must not reuse the state it passes in). The jitted function is
    cached on the fields that shape the step, so runs that differ only in cadence, length
    (constant schedule) or bank contents share one compilation.
    """
    return _make_train_step_cached(_step_relevant(cfg), mesh, shape_fns)


@functools.lru_cache(maxsize=8)
def _make_train_step_cached(cfg: TrainConfig, mesh: Mesh, shape_fns) -> Callable:
    rep = replicated(mesh)
    return jax.jit(
        lambda state, bank: train_step(state, bank, cfg, mesh, shape_fns),
        in_shardings=(rep, rep),
        out_shardings=(rep, rep),
        donate_argnums=(0,),
    )


# --------------------------------------------------------------------------------------------
# Evaluation
# --------------------------------------------------------------------------------------------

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
    cfg: TrainConfig,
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


def make_eval_fn(cfg: TrainConfig, mesh: Mesh | None = None) -> Callable[[PyTree], dict]:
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
        bank = put_replicated(bank, mesh)
    fn = _eval_jit(_eval_relevant(cfg), mesh, key_eval)

    def evaluate(params: PyTree) -> dict:
        ious, valid = (np.asarray(_host(a)) for a in fn(params, bank))  # (M, 2) each
        out = {}
        for c_idx, cat in enumerate(cfg.categories):
            rows = slice(c_idx * n_per, (c_idx + 1) * n_per)
            for p_idx, pose in enumerate(EVAL_POSES):
                v = valid[rows, p_idx]
                out[f"{cat}/{pose}"] = float(np.mean(ious[rows, p_idx][v])) if v.any() else math.nan
                out[f"{cat}/{pose}/n"] = int(v.sum())
        return out

    return evaluate


def _eval_relevant(cfg: TrainConfig) -> TrainConfig:
    """cfg with the fields that cannot change the evaluation's computation neutralised."""
    return dataclasses.replace(
        cfg, lr=1.0, steps=0, eval_every=0, ckpt_every=0, log_every=1, warmup_steps=0,
        lr_schedule="constant", min_lr_ratio=0.0, grad_clip_norm=0.0, batch_size=1,
        train_instances_per_category=1, seed=0, data_parallel="auto", bce_eps=0.0,
        categories=shapes.CATEGORIES[:1], eval_instances_per_category=1,
    )


@functools.lru_cache(maxsize=8)
def _eval_jit(cfg: TrainConfig, mesh: Mesh | None, key_eval: tuple) -> Callable:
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
        with _precision_ctx(cfg):
            key = jax.random.wrap_key_data(jnp.asarray(key_eval, jnp.uint32))
            keys = jax.random.split(key, _bank_size(bank))
            return jax.lax.map(lambda kp: per_instance(params, kp[1], kp[0]), (keys, bank))

    if mesh is None:
        return jax.jit(run)
    rep = replicated(mesh)
    return jax.jit(run, in_shardings=(rep, rep), out_shardings=rep)


# --------------------------------------------------------------------------------------------
# Pytrees <-> flat dicts, configs <-> JSON
# --------------------------------------------------------------------------------------------


def _path_str(path) -> str:
    parts = []
    for k in path:
        if isinstance(k, jax.tree_util.DictKey):
            parts.append(str(k.key))
        elif isinstance(k, jax.tree_util.SequenceKey):
            parts.append(str(k.idx))
        elif isinstance(k, jax.tree_util.GetAttrKey):
            parts.append(str(k.name))
        elif isinstance(k, jax.tree_util.FlattenedIndexKey):
            parts.append(str(k.key))
        else:
            parts.append(str(k))
    return "/".join(parts)


def _host(x) -> np.ndarray:
    """Host copy of a (replicated) array, also when other processes hold some of its devices."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        return np.asarray(x.addressable_data(0))
    return np.asarray(x)


def flatten_tree(tree: PyTree) -> dict[str, np.ndarray]:
    """Pytree -> {'/'-joined key path: host array}."""
    flat = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        name = _path_str(path)
        if name in flat:
            raise ValueError(f"two leaves share the path {name!r}; cannot flatten uniquely.")
        flat[name] = _host(leaf)
    return flat


def unflatten_like(template: PyTree, flat: Mapping[str, np.ndarray], source: str = "") -> PyTree:
    """{'path': array} -> a pytree with the structure, shapes and dtypes of `template`.

    `template` may hold arrays or jax.ShapeDtypeStruct leaves (e.g. from jax.eval_shape).

    Raises:
      ValueError: naming `source`, if keys are missing or extra, or a shape or dtype differs.
    """
    leaves_with_path, treedef = jax.tree_util.tree_flatten_with_path(template)
    names = [_path_str(p) for p, _ in leaves_with_path]
    missing = sorted(set(names) - set(flat))
    extra = sorted(set(flat) - set(names))
    if missing or extra:
        raise ValueError(
            f"{source}: the stored arrays do not match the expected structure "
            f"(missing {missing[:5]}{'...' if len(missing) > 5 else ''}, "
            f"unexpected {extra[:5]}{'...' if len(extra) > 5 else ''}). Was it written for a "
            "different network config?"
        )
    out = []
    for name, (_, t) in zip(names, leaves_with_path, strict=True):
        a = np.asarray(flat[name])
        if tuple(a.shape) != tuple(t.shape) or a.dtype != np.dtype(t.dtype):
            raise ValueError(
                f"{source}: array {name!r} has shape {a.shape} dtype {a.dtype}, expected "
                f"{tuple(t.shape)} {np.dtype(t.dtype)}."
            )
        out.append(a)
    return jax.tree_util.tree_unflatten(treedef, out)


def _to_jsonable(x):
    if isinstance(x, dict):
        return {str(k): _to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_to_jsonable(v) for v in x]
    if isinstance(x, (np.generic,)):
        return x.item()
    return x


def _to_tuples(x):
    if isinstance(x, list):
        return tuple(_to_tuples(v) for v in x)
    return x


def dataclass_from_dict(cls, d: Mapping):
    """Rebuilds a (nested) frozen dataclass from `dataclasses.asdict`-style JSON data.

    Lists become tuples; nested dataclass fields are rebuilt recursively.

    Raises:
      ValueError: on keys that `cls` does not have.
    """
    if not isinstance(d, Mapping):
        raise ValueError(f"expected a JSON object for {cls.__name__}, got {type(d).__name__}.")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ValueError(f"{cls.__name__} has no fields {unknown}; the config file is from a "
                         "different version of ndfjax.")
    kwargs = {}
    for name, value in d.items():
        hint = hints.get(name)
        if isinstance(hint, type) and dataclasses.is_dataclass(hint):
            kwargs[name] = dataclass_from_dict(hint, value)
        else:
            kwargs[name] = _to_tuples(value)
    return cls(**kwargs)


# --------------------------------------------------------------------------------------------
# Checkpoints
# --------------------------------------------------------------------------------------------


def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def atomic_write_bytes(path: str | os.PathLike, payload: bytes) -> None:
    """Writes `payload` to a temporary file in the same folder, fsyncs, then os.replace()s."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            f.write(payload)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def npz_bytes(flat: Mapping[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **flat)
    return buf.getvalue()


def load_npz_verified(path: Path, expected_sha256: str | None) -> dict[str, np.ndarray]:
    """Loads an .npz after checking its SHA-256.

    Raises:
      ValueError: naming the file, if it is missing, its checksum differs or it cannot be read.
    """
    if not path.is_file():
        raise ValueError(f"checkpoint file {path} is missing.")
    if expected_sha256 is not None:
        got = sha256_file(path)
        if got != expected_sha256:
            raise ValueError(
                f"checkpoint file {path} is corrupted or truncated: SHA-256 {got[:16]}... does not "
                f"match the recorded {expected_sha256[:16]}.... Restore it, or delete the "
                "checkpoint folder and retrain."
            )
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except Exception as e:  # noqa: BLE001 - any read failure means a bad file
        raise ValueError(f"checkpoint file {path} cannot be read as .npz: {e}") from e


def save_checkpoint(ckpt_dir: str | os.PathLike, state: TrainState, cfg: TrainConfig) -> Path:
    """Writes `state` (and cfg) to ckpt_dir atomically; returns the path of state.json.

    Only process 0 writes when several processes train together.
    """
    ckpt_dir = Path(ckpt_dir)
    step = int(_host(state.step))
    if jax.process_index() != 0:
        return ckpt_dir / _STATE_FILE
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    groups = {
        "params": state.params,
        "opt_mu": state.opt_state.mu,
        "opt_nu": state.opt_state.nu,
    }
    files = {}
    for name, tree in groups.items():
        fname = f"{name}-{step:08d}.npz"
        payload = npz_bytes(flatten_tree(tree))
        atomic_write_bytes(ckpt_dir / fname, payload)
        files[name] = {"file": fname, "sha256": hashlib.sha256(payload).hexdigest()}
    record = {
        "format": CHECKPOINT_FORMAT,
        "step": step,
        "key": [int(v) for v in _host(state.key).reshape(-1)],
        "key_shape": list(_host(state.key).shape),
        "opt_count": int(_host(state.opt_state.count)),
        "files": files,
        "config": cfg.to_dict(),
        "saved_unix_s": time.time(),
    }
    atomic_write_bytes(ckpt_dir / _STATE_FILE, json.dumps(record, indent=1).encode())
    keep = {f["file"] for f in files.values()}
    for old in ckpt_dir.glob("*-*.npz"):
        if old.name not in keep:
            old.unlink()
    return ckpt_dir / _STATE_FILE


def read_checkpoint_record(ckpt_dir: str | os.PathLike) -> dict:
    """The parsed state.json of a checkpoint folder (ValueError naming the file if bad)."""
    path = Path(ckpt_dir) / _STATE_FILE
    if not path.is_file():
        raise ValueError(f"no checkpoint at {ckpt_dir}: {path} is missing.")
    try:
        record = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"checkpoint file {path} is corrupted or truncated: {e}") from e
    for k in ("format", "step", "key", "opt_count", "files", "config"):
        if k not in record:
            raise ValueError(f"checkpoint file {path} lacks the entry {k!r}.")
    if record["format"] != CHECKPOINT_FORMAT:
        raise ValueError(f"checkpoint file {path} has format {record['format']}, this code reads "
                         f"{CHECKPOINT_FORMAT}.")
    return record


def load_checkpoint(ckpt_dir: str | os.PathLike) -> tuple[TrainState, TrainConfig]:
    """Reads a checkpoint written by `save_checkpoint`, verifying structure and checksums.

    Returns:
      (state with host NumPy leaves, the run's config).

    Raises:
      ValueError: naming the file, for a missing, truncated, corrupted or mismatched file.
    """
    ckpt_dir = Path(ckpt_dir)
    record = read_checkpoint_record(ckpt_dir)
    try:
        cfg = TrainConfig.from_dict(record["config"])
    except (TypeError, ValueError) as e:
        raise ValueError(f"checkpoint file {ckpt_dir / _STATE_FILE}: bad config: {e}") from e
    template = jax.eval_shape(lambda: occnet.init(jax.random.key(0), cfg.net))
    trees = {}
    for name in ("params", "opt_mu", "opt_nu"):
        entry = record["files"].get(name)
        if entry is None:
            raise ValueError(f"checkpoint file {ckpt_dir / _STATE_FILE} lists no {name!r} file.")
        path = ckpt_dir / entry["file"]
        flat = load_npz_verified(path, entry["sha256"])
        trees[name] = unflatten_like(template, flat, source=str(path))
    key = np.asarray(record["key"], np.uint32).reshape(record.get("key_shape", [-1]))
    state = TrainState(
        params=trees["params"],
        opt_state=adam.AdamState(
            count=np.asarray(record["opt_count"], np.int32),
            mu=trees["opt_mu"],
            nu=trees["opt_nu"],
        ),
        step=np.asarray(record["step"], np.int32),
        key=key,
    )
    return state, cfg


# --------------------------------------------------------------------------------------------
# Logs and curves
# --------------------------------------------------------------------------------------------


class JsonlLog:
    """Appends one JSON object per line, flushed at once; a context manager that closes on exit.

    Only process 0 writes when several processes train together.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self._f = None
        if jax.process_index() == 0:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._f = open(self.path, "a")

    def write(self, record: Mapping) -> None:
        if self._f is None:
            return
        self._f.write(json.dumps(_to_jsonable(dict(record))) + "\n")
        self._f.flush()

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


def read_log(log_path: str | os.PathLike) -> list[dict]:
    """The records of a JSON-lines log (a truncated last line, from a crash, is skipped)."""
    out = []
    for line in Path(log_path).read_text().splitlines():
        line = line.strip()
        if not line:
            continue
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def plot_curves(log_path: str | os.PathLike, png_path: str | os.PathLike) -> Path:
    """Plots training loss / accuracy and evaluation IoU against step into a PNG (Agg backend)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = read_log(log_path)
    train = [r for r in records if "loss" in r]
    evals = [r for r in records if "eval" in r]
    fig, (ax_l, ax_i) = plt.subplots(1, 2, figsize=(11, 4))
    if train:
        steps = [r["step"] for r in train]
        ax_l.plot(steps, [r["loss"] for r in train], label="BCE loss")
        ax_l.set_yscale("log")
        ax_a = ax_l.twinx()
        ax_a.plot(steps, [r["acc"] for r in train], color="tab:orange", alpha=0.6, label="accuracy")
        ax_a.set_ylabel("accuracy")
        ax_l.legend(loc="upper left")
        ax_a.legend(loc="upper right")
    ax_l.set_xlabel("step")
    ax_l.set_ylabel("loss (nats)")
    ax_l.set_title("training")
    if evals:
        names = sorted({k for r in evals for k in r["eval"] if not k.endswith("/n")})
        for name in names:
            pts = [(r["step"], r["eval"][name]) for r in evals if name in r["eval"]]
            ax_i.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", label=name)
        ax_i.legend(fontsize=7)
    ax_i.set_xlabel("step")
    ax_i.set_ylabel("IoU (p > 0.5)")
    ax_i.set_ylim(0.0, 1.0)
    ax_i.set_title("evaluation, test instances")
    fig.tight_layout()
    png_path = Path(png_path)
    png_path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png_path, dpi=100)
    plt.close(fig)
    return png_path


# --------------------------------------------------------------------------------------------
# The loop
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class RunOptions:
    """How one invocation runs (not part of the training's definition).

    Attributes:
      resume: continue from out_dir/ckpt if a checkpoint is there.
      max_steps: stop after this many steps in THIS invocation (None: no limit).
      time_budget_s: stop cleanly, with a checkpoint, before this many seconds of wall time.
      progress: show a tqdm progress bar.
      eval_at_end: evaluate after the last step.
    """

    resume: bool = False
    max_steps: int | None = None
    time_budget_s: float | None = None
    progress: bool = True
    eval_at_end: bool = True


def _metrics_to_host(sums: dict, n: int) -> dict:
    return {k: float(_host(v)) / n for k, v in sums.items()}


def train(cfg: TrainConfig, out_dir: str | os.PathLike, opts: RunOptions | None = None,
          source: DataSource | None = None):
    """Trains (or resumes) a run in out_dir: ckpt/, train_log.jsonl, curves.png.

    Args:
      cfg: the run's config (on resume, the checkpoint's config is used, except `steps`).
      out_dir: the run's folder.
      opts: RunOptions (None: defaults).
      source: the training shapes when `cfg.data_source` is not "procedural" (its `make_eval`
        replaces the procedural test-split evaluation).

    Returns:
      (final TrainState (device arrays), the config used, the last eval dict or None).
    """
    opts = opts or RunOptions()
    t_start = time.monotonic()
    out_dir = Path(out_dir)
    ckpt_dir = out_dir / "ckpt"
    if opts.resume and (ckpt_dir / _STATE_FILE).is_file():
        host_state, ckpt_cfg = load_checkpoint(ckpt_dir)
        cfg = dataclasses.replace(ckpt_cfg, steps=cfg.steps)
    else:
        host_state = None
    mesh = make_mesh(cfg)
    state = put_replicated(host_state if host_state is not None else init_state(cfg), mesh)
    bank, shape_fns = _bank_and_fns(cfg, source)
    bank = put_replicated(bank, mesh)
    step_fn = make_train_step(cfg, mesh, shape_fns)
    if source is None:
        evaluate = make_eval_fn(cfg, mesh)
    else:
        evaluate = source.make_eval(cfg, mesh) if source.make_eval is not None else None

    step = int(_host(state.step))
    end = cfg.steps if opts.max_steps is None else min(cfg.steps, step + opts.max_steps)
    log_path = out_dir / "train_log.jsonl"
    last_eval = None
    pbar = None
    if opts.progress and jax.process_index() == 0:
        from tqdm.auto import tqdm

        pbar = tqdm(total=end, initial=step, desc="train", dynamic_ncols=True)
    t_ckpt = t_eval = 0.0  # measured durations, to stop before the time budget
    t_step = None
    sums, n_sum, t_window, step_window = None, 0, time.monotonic(), step

    def budget_left():
        if opts.time_budget_s is None:
            return math.inf
        return opts.time_budget_s - (time.monotonic() - t_start)

    with JsonlLog(log_path) as log:
        log.write({"event": "start", "step": step, "end": end, "devices": mesh.devices.size,
                   "processes": jax.process_count(), "config": cfg.to_dict()})
        try:
            while step < end:
                # Leave room for a final checkpoint (and the evaluation if one is due at the end).
                reserve = 2 * (t_step or 0.0) + 2 * t_ckpt + 5.0
                if budget_left() < reserve:
                    log.write({"event": "time_budget_stop", "step": step})
                    break
                t0 = time.monotonic()
                state, metrics = step_fn(state, bank)
                step += 1
                sums = metrics if sums is None else jax.tree_util.tree_map(jnp.add, sums, metrics)
                n_sum += 1
                if pbar is not None:
                    pbar.update(1)
                if step % cfg.log_every == 0 or step == end:
                    m = _metrics_to_host(sums, n_sum)  # blocks on the device
                    now = time.monotonic()
                    sps = (step - step_window) * cfg.batch_size / max(now - t_window, 1e-9)
                    t_step = (now - t_window) / max(step - step_window, 1)
                    rec = {"step": step, "loss": m["loss"], "acc": m["acc"],
                           "grad_norm": m["grad_norm"], "lr": m["lr"],
                           "samples_per_s": sps, "wall_s": now - t_start}
                    log.write(rec)
                    if pbar is not None:
                        pbar.set_postfix(loss=f"{m['loss']:.4f}", acc=f"{m['acc']:.3f}",
                                         sps=f"{sps:.1f}")
                    sums, n_sum, t_window, step_window = None, 0, now, step
                elif t_step is None and step == 1:
                    jax.block_until_ready(metrics)
                    t_step = time.monotonic() - t0  # includes compilation: a safe overestimate
                if (evaluate is not None and cfg.eval_every and step % cfg.eval_every == 0
                        and step < end):
                    if budget_left() > t_eval + 2 * t_ckpt + 5.0:
                        t0 = time.monotonic()
                        last_eval = evaluate(state.params)
                        t_eval = time.monotonic() - t0
                        log.write({"step": step, "eval": last_eval, "eval_s": t_eval,
                                   "wall_s": time.monotonic() - t_start})
                        t_window = time.monotonic()  # keep samples/s free of eval time
                if cfg.ckpt_every and step % cfg.ckpt_every == 0 and step < end:
                    t0 = time.monotonic()
                    save_checkpoint(ckpt_dir, state, cfg)
                    t_ckpt = time.monotonic() - t0
                    t_window += t_ckpt
            if (opts.eval_at_end and evaluate is not None
                    and budget_left() > t_eval + t_ckpt + 2.0):
                t0 = time.monotonic()
                last_eval = evaluate(state.params)
                log.write({"step": step, "eval": last_eval, "eval_s": time.monotonic() - t0,
                           "wall_s": time.monotonic() - t_start})
            save_checkpoint(ckpt_dir, state, cfg)
            log.write({"event": "stop", "step": step, "wall_s": time.monotonic() - t_start})
        finally:
            if pbar is not None:
                pbar.close()
    if jax.process_index() == 0:
        plot_curves(log_path, out_dir / "curves.png")
    return state, cfg, last_eval


def benchmark(cfg: TrainConfig, n_steps: int, source: DataSource | None = None) -> dict:
    """Times `n_steps` train steps after compilation; returns steps/s and samples/s."""
    mesh = make_mesh(cfg)
    state = put_replicated(init_state(cfg), mesh)
    bank, shape_fns = _bank_and_fns(cfg, source)
    bank = put_replicated(bank, mesh)
    step_fn = make_train_step(cfg, mesh, shape_fns)
    t0 = time.monotonic()
    state, metrics = step_fn(state, bank)
    jax.block_until_ready(metrics)
    t_compile = time.monotonic() - t0
    state, metrics = step_fn(state, bank)  # one more warm step outside the timing
    jax.block_until_ready(metrics)
    t0 = time.monotonic()
    for _ in range(n_steps):
        state, metrics = step_fn(state, bank)
    jax.block_until_ready((state, metrics))
    dt = time.monotonic() - t0
    return {
        "steps": n_steps,
        "seconds": dt,
        "steps_per_s": n_steps / dt,
        "samples_per_s": n_steps * cfg.batch_size / dt,
        "first_step_s_incl_compile": t_compile,
        "devices": int(mesh.devices.size),
        "device_kind": jax.devices()[0].device_kind,
        "batch_size": cfg.batch_size,
        "matmul_precision": cfg.matmul_precision,
        "loss": float(_host(metrics["loss"])),
    }
