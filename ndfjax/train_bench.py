"""Throughput of the training step: steps/s and samples/s after compilation.

`python -m experiments.train_occnet --benchmark-steps N` prints `benchmark(cfg, N)`.
"""

from __future__ import annotations

import time

import jax

from ndfjax import checkpoint, sharding, train


def benchmark(cfg: train.TrainConfig, n_steps: int, source: train.DataSource | None = None) -> dict:
    """Times `n_steps` train steps after compilation; returns steps/s and samples/s."""
    mesh = sharding.make_mesh(cfg)
    state = sharding.put_replicated(train.init_state(cfg), mesh)
    bank, shape_fns = train.bank_and_fns(cfg, source)
    bank = sharding.put_replicated(bank, mesh)
    step_fn = train.make_train_step(cfg, mesh, shape_fns)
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
        "loss": float(checkpoint.host(metrics["loss"])),
    }
