"""Data parallelism of training: a 1-D device mesh (axis "data") and its two shardings.

Params and optimiser state are replicated (`NamedSharding(P())`); the per-example keys, hence
the generated batch, are sharded along "data" (`NamedSharding(P("data"))`). The compiler
partitions the vmapped batch and inserts the all-reduce of the mean gradient. One code path
serves 1 and many devices (and several processes after `jax.distributed.initialize`).
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

PyTree = Any


def make_mesh(cfg) -> Mesh:
    """1-D mesh (axis "data") over all devices, or over the first one when data_parallel is off.

    Args:
      cfg: a config with `data_parallel` ("auto", "on", "off") and `batch_size` (global).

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
    """Every device holds the whole array."""
    return NamedSharding(mesh, P())


def batch_sharded(mesh: Mesh) -> NamedSharding:
    """Split along the leading (batch) axis over the "data" axis of the mesh."""
    return NamedSharding(mesh, P("data"))


def put_replicated(tree: PyTree, mesh: Mesh) -> PyTree:
    """Places host values on every device of the mesh (works across processes too)."""
    sharding = replicated(mesh)

    def put(x):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])

    return jax.tree_util.tree_map(put, tree)


def precision_ctx(cfg):
    """`jax.default_matmul_precision(cfg.matmul_precision)` (a context manager)."""
    return jax.default_matmul_precision(cfg.matmul_precision)
