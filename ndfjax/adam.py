"""Adam (Kingma & Ba, 2015) as a pair of pure functions over pytrees, in the optax style.

    state = init(params)
    updates, state = update(grads, state, lr)
    params = apply_updates(params, updates)

The updates are to be ADDED to the parameters (they already carry the minus sign). Everything
works under `jax.jit`, `jax.vmap` and `jax.lax.scan`; `lr` may be a Python float or a traced
scalar (a schedule).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

PyTree = Any


class AdamState(NamedTuple):
    """Adam's state.

    Attributes:
      count: () int32, number of updates done so far.
      mu: pytree like params, first-moment (mean) estimate of the gradients.
      nu: pytree like params, second-moment (uncentred variance) estimate.
    """

    count: jax.Array
    mu: PyTree
    nu: PyTree


def init(params: PyTree) -> AdamState:
    """Zero moments and a zero step count.

    Args:
      params: pytree of arrays (the parameters to optimise).

    Returns:
      AdamState with mu, nu shaped like params.
    """
    zeros = jax.tree_util.tree_map(jnp.zeros_like, params)
    return AdamState(count=jnp.zeros((), jnp.int32), mu=zeros, nu=zeros)


def update(
    grads: PyTree,
    state: AdamState,
    lr: float | jax.Array,
    b1: float = 0.9,
    b2: float = 0.999,
    eps: float = 1e-8,
) -> tuple[PyTree, AdamState]:
    """One Adam step with bias correction.

    mu <- b1 mu + (1 - b1) g;  nu <- b2 nu + (1 - b2) g^2;  k = count + 1;
    updates = -lr * (mu / (1 - b1^k)) / (sqrt(nu / (1 - b2^k)) + eps).

    Args:
      grads: pytree like params, gradients of the loss.
      state: current AdamState.
      lr: () learning rate (float or traced).
      b1, b2: moment decay rates in [0, 1).
      eps: added to the denominator, in gradient units.

    Returns:
      (updates, new_state): updates to ADD to params, and the new state.
    """
    count = state.count + 1
    mu = jax.tree_util.tree_map(lambda m, g: b1 * m + (1.0 - b1) * g, state.mu, grads)
    nu = jax.tree_util.tree_map(lambda v, g: b2 * v + (1.0 - b2) * (g * g), state.nu, grads)
    k = count.astype(jnp.float32)
    bc1 = 1.0 - jnp.power(b1, k)
    bc2 = 1.0 - jnp.power(b2, k)

    def step(m, v):
        m_hat = m / bc1.astype(m.dtype)
        v_hat = v / bc2.astype(v.dtype)
        return (-lr * m_hat / (jnp.sqrt(v_hat) + eps)).astype(m.dtype)

    updates = jax.tree_util.tree_map(step, mu, nu)
    return updates, AdamState(count=count, mu=mu, nu=nu)


def apply_updates(params: PyTree, updates: PyTree) -> PyTree:
    """params + updates, leaf by leaf (keeping each parameter's dtype).

    Args:
      params: pytree of arrays.
      updates: pytree like params (from `update`).

    Returns:
      The new parameters.
    """
    return jax.tree_util.tree_map(lambda p, u: (p + u).astype(p.dtype), params, updates)
