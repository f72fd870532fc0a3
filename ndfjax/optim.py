"""An optimiser as a value: a pair of pure functions `(init, update)`, in the optax style.

    opt = optim.adam(lr=1e-2)
    state = opt.init(params)
    updates, state = opt.update(grads, state)
    params = optim.apply_updates(params, updates)

Code that optimises (`pose_opt.optimize_poses`, `train.train_step`, `don.train_step`) takes an
`Optimizer` and never names a particular one; Adam is only their default. A new optimiser is
any `Optimizer(init, update)` whose state is a pytree of arrays: it is checkpointed through the
generic pytree flattening of `ndfjax.checkpoint` (leaves keyed by their paths) and pruned in
`pose_opt` by `jax.tree_util.tree_map`, so nothing else needs to change.

Contract:
  init(params) -> state: a pytree of arrays (shapes fixed by params' shapes).
  update(grads, state) -> (updates, state): updates are ADDED to the params (they carry the
    minus sign); traceable under jit, vmap and scan.

The learning rate of `adam` may be a float or a schedule `count -> lr` of the number of updates
done so far (the state's `count`, int32), as optax's `scale_by_schedule` does.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax

from ndfjax import adam as adam_math

PyTree = Any
Schedule = Callable[[jax.Array], jax.Array]

apply_updates = adam_math.apply_updates


class Optimizer(NamedTuple):
    """A gradient transformation: `init(params) -> state`, `update(grads, state) -> (updates,
    state)` (see the module docstring for the contract)."""

    init: Callable[[PyTree], PyTree]
    update: Callable[[PyTree, PyTree], tuple[PyTree, PyTree]]


def adam(lr: float | Schedule, b1: float = 0.9, b2: float = 0.999,
         eps: float = 1e-8) -> Optimizer:
    """Adam with bias correction (`ndfjax.adam` holds the arithmetic).

    Args:
      lr: learning rate, or a schedule mapping the update count (() int32, updates done before
        this one) to the learning rate.
      b1, b2: moment decay rates in [0, 1).
      eps: added to the denominator, in gradient units.

    Returns:
      Optimizer whose state is an `adam.AdamState(count, mu, nu)`.
    """

    def update(grads: PyTree, state: adam_math.AdamState):
        lr_now = lr(state.count) if callable(lr) else lr
        return adam_math.update(grads, state, lr_now, b1, b2, eps)

    return Optimizer(init=adam_math.init, update=update)
