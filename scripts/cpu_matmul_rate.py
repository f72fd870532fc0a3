"""Matmul throughput of this machine's JAX CPU backend, float32 against bf16 inputs with float32
accumulation (the product shapes of the `cpu` presets' decoder: rows = starts x query points).

    python scripts/cpu_matmul_rate.py [--rows 1200 4800 9600] [--repeats 50]

Prints GFLOP/s per row count and precision, and which XLA fusion the compiled product uses
(BENCHMARKS.md, "bf16 matmuls").
"""

from __future__ import annotations

import argparse
import re
import time

import jax
import jax.numpy as jnp

# The product timed: float32 accumulation whatever the inputs' dtype, as the fused energy's.
_product = jax.jit(lambda a, w: jnp.dot(a, w, preferred_element_type=jnp.float32))


def _operands(rows: int, dtype):
    return jnp.ones((rows, 256), dtype), jnp.ones((256, 256), dtype)


def rate(rows: int, dtype, repeats: int) -> float:
    a, w = _operands(rows, dtype)
    _product(a, w).block_until_ready()
    t = time.perf_counter()
    for _ in range(repeats):
        out = _product(a, w)
    out.block_until_ready()
    return 2 * rows * 256 * 256 * repeats / (time.perf_counter() - t) / 1e9


def fusion_kind(dtype) -> str:
    text = _product.lower(*_operands(64, dtype)).compile().as_text()
    kinds = sorted(set(re.findall(r'"kind":"(__[a-z_]+)"', text)))
    return ", ".join(kinds) or "none (XLA's own dot)"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rows", type=int, nargs="+", default=[1200, 4800, 9600])
    p.add_argument("--repeats", type=int, default=50)
    a = p.parse_args()
    print(f"jax {jax.__version__}, {jax.devices()[0].device_kind}")
    for name, dtype in (("float32", jnp.float32), ("bf16", jnp.bfloat16)):
        rates = ", ".join(f"{r} rows {rate(r, dtype, a.repeats):.0f}" for r in a.rows)
        print(f"{name:>8}: {rates} GFLOP/s; fusion: {fusion_kind(dtype)}")


if __name__ == "__main__":
    main()
