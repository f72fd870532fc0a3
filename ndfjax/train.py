"""Training of the VN occupancy network: config, loss, the jitted step, checkpoints, the loop.

The whole training step is ONE jitted call: it draws the batch's instances and per-example PRNG
keys from `fold_in(state.key, state.step)`, generates the partial clouds and occupancy labels on
the fly (`data.make_sample`, vmapped), runs the network forward and backward and applies the
optimiser. So the run is a pure function of the seed and the step count: resuming from a
checkpoint at step k and training on to step n gives bit-identical parameters to training
straight to n.

The optimiser is a value (`ndfjax.optim.Optimizer`): `train`, `init_state`, `make_train_step`
and `load_checkpoint` take one; None means `default_optimizer(cfg)`, Adam with the config's
constants and learning-rate schedule.

Neighbouring modules: the loss, learning-rate schedule and shape bank in `ndfjax.train_loss`
(re-exported here); data parallelism (mesh and shardings) in `ndfjax.sharding`; the IoU
evaluation in `ndfjax.train_eval`; file formats, checksums and atomic writes in
`ndfjax.checkpoint`; the JSON-lines log and its curves in `ndfjax.train_log`; the throughput
benchmark in `ndfjax.train_bench`.

Checkpoints (`save_checkpoint`): a folder holding `params-<step>.npz`, `opt_state-<step>.npz`
and `state.json` (format 2: step, PRNG key data, config, SHA-256 of each array file), written by
`checkpoint.write_checkpoint` (atomic files, state.json last as the commit point). The optimiser
state is stored by its pytree key paths, whatever the optimiser. Format-1 folders (Adam's
moments as `opt_mu-`/`opt_nu-` files, its count in state.json) still load. Each array file stays
under the 16 MiB transfer limit for the reference-size model (~7 MB of float32 each).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh

from ndfjax import checkpoint, data, occnet, optim, shapes, validate
from ndfjax.checkpoint import (
    atomic_write_bytes,  # noqa: F401 - experiments/train_occnet.py
    dataclass_from_dict,
)
from ndfjax.checkpoint import host as _host  # also used by experiments/train_occnet.py
from ndfjax.sharding import batch_sharded, make_mesh, precision_ctx, put_replicated, replicated
from ndfjax.train_eval import make_eval_fn
from ndfjax.train_log import JsonlLog, plot_curves
from ndfjax.train_loss import (
    bank_size,
    example_logits,  # noqa: F401 - ndfjax/mesh_dataset.py
    global_norm,
    learning_rate,
    loss_and_metrics,
    make_bank,
    sigmoid_bce_with_logits,  # noqa: F401 - tests
)

PyTree = Any

DATA_SOURCES = ("procedural", "meshes")
_STATE_FILE = checkpoint.STATE_FILE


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
      decay_start: "cosine" only: the step where the decay begins; the rate is constant before
        it (after any warm-up). 0: at the end of the warm-up, the usual cosine schedule. A run
        trained at a constant rate is annealed by resuming it with `lr_schedule="cosine"`,
        `decay_start` = its step and a larger `steps` (`RunOptions.resume_overrides`).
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
    decay_start: int = 0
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
                              decay_start=self.decay_start,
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
        return checkpoint.to_jsonable(dataclasses.asdict(self))

    @staticmethod
    def from_dict(d: Mapping) -> TrainConfig:
        """Inverse of `to_dict`; unknown keys raise ValueError."""
        return dataclass_from_dict(TrainConfig, d)


class TrainState(NamedTuple):
    """The whole state of a run; a pytree (saved and loaded exactly).

    Attributes:
      params: the network parameters (pytree of float32 arrays).
      opt_state: the optimiser's state over params (a pytree; `adam.AdamState` for the default).
      step: () int32, optimiser steps done.
      key: (2,) uint32 raw PRNG key data (`jax.random.key_data`), so it round-trips through
        files bit-exactly; the step's randomness is `fold_in(key, step)`.
    """

    params: PyTree
    opt_state: PyTree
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


def bank_and_fns(cfg: TrainConfig, source: DataSource | None):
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


def default_optimizer(cfg: TrainConfig) -> optim.Optimizer:
    """Adam with cfg's constants; its learning rate follows `learning_rate(cfg, count)`.

    The update count equals the training step (both start at 0 and advance together), so this is
    the schedule of the step that is being taken.
    """
    return optim.adam(functools.partial(learning_rate, cfg), cfg.adam_b1, cfg.adam_b2,
                      cfg.adam_eps)


def init_state(cfg: TrainConfig, optimizer: optim.Optimizer | None = None,
               params: dict | None = None) -> TrainState:
    """Step 0 of a run: parameters (fresh from `cfg.seed`, or `params`, e.g. pretrained weights
    to fine-tune), a fresh optimiser state (None: `default_optimizer(cfg)`) and the PRNG key.

    Raises:
      ValueError: params whose structure or shapes are not `cfg.net`'s network.
    """
    optimizer = optimizer or default_optimizer(cfg)
    key = jax.random.key(cfg.seed)
    key_init, key_run = jax.random.split(key)
    if params is None:
        params = occnet.init(key_init, cfg.net)
    else:  # the network's structure, shapes and dtypes, or a ValueError naming the first misfit
        template = jax.eval_shape(lambda: occnet.init(key_init, cfg.net))
        params = jax.tree.map(jnp.asarray, checkpoint.unflatten_like(
            template, checkpoint.flatten_tree(params),
            source=f"initial parameters for the network {cfg.net}"))
    return TrainState(
        params=params,
        opt_state=optimizer.init(params),
        step=jnp.zeros((), jnp.int32),
        key=jax.random.key_data(key_run),
    )


# --------------------------------------------------------------------------------------------
# The jitted step
# --------------------------------------------------------------------------------------------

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
    idx = jax.random.randint(key_idx, (cfg.batch_size,), 0, bank_size(bank))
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
    shape_fns: data.ShapeFns | None = None, optimizer: optim.Optimizer | None = None,
) -> tuple[TrainState, dict]:
    """One optimiser step: batch generation, forward, backward, clipping, update (traceable).

    Args:
      state: the run's state (its opt_state made by `optimizer.init`).
      bank: ShapeParams with a leading bank axis.
      cfg: the run's config.
      mesh: the data-parallel mesh (None: no sharding constraint).
      shape_fns: the bank's shape functions (None: the procedural shapes).
      optimizer: None: `default_optimizer(cfg)`.

    Returns:
      (new_state, metrics) with metrics {"loss", "acc", "grad_norm", "lr"} of this step's batch
      ("lr" is `learning_rate(cfg, step)`, the default optimiser's rate).
    """
    optimizer = optimizer or default_optimizer(cfg)
    with precision_ctx(cfg):
        key = jax.random.wrap_key_data(state.key)
        batch = make_batch_in_step(cfg, bank, jax.random.fold_in(key, state.step), mesh,
                                   shape_fns)
        grads, metrics = jax.grad(loss_and_metrics, has_aux=True)(state.params, cfg, batch)
        grad_norm = global_norm(grads)
        if cfg.grad_clip_norm > 0:
            scale = jnp.minimum(1.0, cfg.grad_clip_norm / jnp.maximum(grad_norm, 1e-12))
            grads = jax.tree_util.tree_map(lambda g: g * scale, grads)
        lr = learning_rate(cfg, state.step)
        updates, opt_state = optimizer.update(grads, state.opt_state)
        params = optim.apply_updates(state.params, updates)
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


def make_train_step(cfg: TrainConfig, mesh: Mesh, shape_fns: data.ShapeFns | None = None,
                    optimizer: optim.Optimizer | None = None) -> Callable:
    """The jitted step `(state, bank) -> (state, metrics)` with explicit shardings.

    State and bank are replicated, the batch inside is sharded along "data"; the state buffers
    are donated (the caller must not reuse the state it passes in). The jitted function is
    cached on the fields that shape the step (and on the optimiser, None for the default), so
    runs that differ only in cadence, length (constant schedule) or bank contents share one
    compilation.
    """
    return _make_train_step_cached(_step_relevant(cfg), mesh, shape_fns, optimizer)


@functools.lru_cache(maxsize=8)
def _make_train_step_cached(cfg: TrainConfig, mesh: Mesh, shape_fns, optimizer) -> Callable:
    rep = replicated(mesh)
    return jax.jit(
        lambda state, bank: train_step(state, bank, cfg, mesh, shape_fns, optimizer),
        in_shardings=(rep, rep),
        out_shardings=(rep, rep),
        donate_argnums=(0,),
    )



# --------------------------------------------------------------------------------------------
# Checkpoints
# --------------------------------------------------------------------------------------------


def save_checkpoint(ckpt_dir: str | os.PathLike, state: TrainState, cfg: TrainConfig) -> Path:
    """Writes `state` (and cfg) to ckpt_dir atomically; returns the path of state.json.

    Only process 0 writes when several processes train together.
    """
    ckpt_dir = Path(ckpt_dir)
    if jax.process_index() != 0:
        return ckpt_dir / _STATE_FILE
    key = _host(state.key)
    record = {
        "key": [int(v) for v in key.reshape(-1)],
        "key_shape": list(key.shape),
        "config": cfg.to_dict(),
        "saved_unix_s": time.time(),
    }
    trees = {"params": state.params, "opt_state": state.opt_state}
    return checkpoint.write_checkpoint(ckpt_dir, int(_host(state.step)), trees, record)


def read_checkpoint_record(ckpt_dir: str | os.PathLike) -> dict:
    """The parsed state.json of a checkpoint folder (ValueError naming the file if bad)."""
    return checkpoint.read_record(ckpt_dir, required=("key", "config"))


def load_checkpoint(ckpt_dir: str | os.PathLike, optimizer: optim.Optimizer | None = None,
                    params_only: bool = False) -> tuple[TrainState, TrainConfig]:
    """Reads a checkpoint written by `save_checkpoint`, verifying structure and checksums.

    Args:
      ckpt_dir: the folder holding state.json.
      optimizer: the optimiser whose state was saved (None: `default_optimizer` of the stored
        config); its `init` gives the structure the stored state must have.
      params_only: skip the optimiser state (opt_state is None), e.g. to export weights of a
        run whatever its optimiser.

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
    opt_state = None
    if not params_only:
        optimizer = optimizer or default_optimizer(cfg)
        opt_state = checkpoint.read_opt_state(ckpt_dir, record,
                                              jax.eval_shape(optimizer.init, template))
    state = TrainState(
        params=checkpoint.read_tree(ckpt_dir, record, "params", template),
        opt_state=opt_state,
        step=np.asarray(record["step"], np.int32),
        key=np.asarray(record["key"], np.uint32).reshape(record.get("key_shape", [-1])),
    )
    return state, cfg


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
      resume_overrides: names of TrainConfig fields (of RESUME_OVERRIDABLE) that a resumed run
        takes from the config passed to `train` instead of the checkpoint's: a new learning-rate
        schedule (e.g. a cosine decay from the current step) or evaluation/checkpoint cadence.
        The run's `start` log event records the config in force.
      init_params: a new run (nothing to resume) starts from these parameters instead of random
        ones, with a fresh optimiser at step 0: fine-tuning, e.g. the shipped weights on your
        own meshes. They must be `cfg.net`'s network (structure, shapes, dtypes).
      init_from: where init_params came from, for the `start` log event.
    """

    resume: bool = False
    max_steps: int | None = None
    time_budget_s: float | None = None
    progress: bool = True
    eval_at_end: bool = True
    resume_overrides: tuple[str, ...] = ()
    init_params: dict | None = None
    init_from: str = ""

    def __post_init__(self):
        bad = sorted(set(self.resume_overrides) - set(RESUME_OVERRIDABLE))
        if bad:
            raise ValueError(f"RunOptions.resume_overrides: {bad} cannot change when a run is "
                             f"resumed (the data, network and optimiser constants define it); "
                             f"these can: {RESUME_OVERRIDABLE}.")


# What a resumed run may take from the caller's config (`steps` always comes from it).
RESUME_OVERRIDABLE = ("lr", "lr_schedule", "decay_start", "min_lr_ratio", "eval_every",
                      "ckpt_every", "log_every")


def _metrics_to_host(sums: dict, n: int) -> dict:
    return {k: float(_host(v)) / n for k, v in sums.items()}


def _set_up(cfg: TrainConfig, ckpt_dir: Path, opts: RunOptions, source: DataSource | None,
            optimizer: optim.Optimizer | None):
    """(cfg, mesh, state, bank, step_fn, evaluate) of a run, resumed from ckpt_dir if asked."""
    host_state = None
    if opts.resume and (ckpt_dir / _STATE_FILE).is_file():
        host_state, ckpt_cfg = load_checkpoint(ckpt_dir, optimizer)
        cfg = dataclasses.replace(ckpt_cfg, steps=cfg.steps,
                                  **{k: getattr(cfg, k) for k in opts.resume_overrides})
    mesh = make_mesh(cfg)
    if host_state is None:
        host_state = init_state(cfg, optimizer, opts.init_params)
    state = put_replicated(host_state, mesh)
    bank, shape_fns = bank_and_fns(cfg, source)
    bank = put_replicated(bank, mesh)
    step_fn = make_train_step(cfg, mesh, shape_fns, optimizer)
    if source is None:
        evaluate = make_eval_fn(cfg, mesh)
    else:
        evaluate = source.make_eval(cfg, mesh) if source.make_eval is not None else None
    return cfg, mesh, state, bank, step_fn, evaluate


def _log_window(log: JsonlLog, pbar, cfg: TrainConfig, m: dict, step: int, n_steps: int,
                dt_s: float, wall_s: float) -> float:
    """Writes the log line of the steps since the last one (mean metrics m over n_steps steps
    that took dt_s seconds); returns the measured seconds per step."""
    sps = n_steps * cfg.batch_size / max(dt_s, 1e-9)
    log.write({"step": step, "loss": m["loss"], "acc": m["acc"], "grad_norm": m["grad_norm"],
               "lr": m["lr"], "samples_per_s": sps, "wall_s": wall_s})
    if pbar is not None:
        pbar.set_postfix(loss=f"{m['loss']:.4f}", acc=f"{m['acc']:.3f}", sps=f"{sps:.1f}")
    return dt_s / max(n_steps, 1)


def train(cfg: TrainConfig, out_dir: str | os.PathLike, opts: RunOptions | None = None,
          source: DataSource | None = None, optimizer: optim.Optimizer | None = None):
    """Trains (or resumes) a run in out_dir: ckpt/, train_log.jsonl, curves.png.

    Args:
      cfg: the run's config (on resume, the checkpoint's config is used, except `steps`).
      out_dir: the run's folder.
      opts: RunOptions (None: defaults).
      source: the training shapes when `cfg.data_source` is not "procedural" (its `make_eval`
        replaces the procedural test-split evaluation).
      optimizer: None: `default_optimizer(cfg)` (Adam). A resumed run must pass the optimiser
        it was trained with.

    Returns:
      (final TrainState (device arrays), the config used, the last eval dict or None).
    """
    opts = opts or RunOptions()
    t_start = time.monotonic()
    out_dir = Path(out_dir)
    ckpt_dir = out_dir / "ckpt"
    cfg, mesh, state, bank, step_fn, evaluate = _set_up(cfg, ckpt_dir, opts, source, optimizer)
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
        start = {"event": "start", "step": step, "end": end, "devices": mesh.devices.size,
                 "processes": jax.process_count(), "config": cfg.to_dict()}
        if opts.init_from and step == 0:
            start["init_from"] = opts.init_from
        log.write(start)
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
                    t_step = _log_window(log, pbar, cfg, m, step, step - step_window,
                                         now - t_window, now - t_start)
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


def __getattr__(name: str):
    # The benchmark lives in ndfjax.train_bench; experiments/train_occnet.py still reaches it as
    # train.benchmark (imported lazily: train_bench imports this module).
    if name == "benchmark":
        from ndfjax import train_bench

        return train_bench.benchmark
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
