"""Tests of ndfjax.adam: the closed-form first steps, convergence on a quadratic and on
Rosenbrock with finite state, traced learning rates, vmap, and no recompilation on a second call."""

import jax
import jax.numpy as jnp
import numpy as np

from ndfjax import adam


def test_first_two_steps_match_closed_form():
    lr, b1, b2, eps = 0.1, 0.9, 0.999, 1e-8
    params = {"a": jnp.array([1.0, -2.0]), "b": jnp.array(3.0)}
    g1 = {"a": jnp.array([0.5, -4.0]), "b": jnp.array(2.0)}
    g2 = {"a": jnp.array([-1.0, 1.0]), "b": jnp.array(0.25)}
    state = adam.init(params)
    u1, state = adam.update(g1, state, lr, b1, b2, eps)
    p1 = adam.apply_updates(params, u1)
    u2, state = adam.update(g2, state, lr, b1, b2, eps)
    p2 = adam.apply_updates(p1, u2)
    assert int(state.count) == 2
    for name in ("a", "b"):
        x0 = np.asarray(params[name], np.float64)
        G1, G2 = np.asarray(g1[name], np.float64), np.asarray(g2[name], np.float64)
        # By hand: m1 = (1-b1) g1, v1 = (1-b2) g1^2, bias-corrected m1/(1-b1) = g1, etc.
        m1, v1 = (1 - b1) * G1, (1 - b2) * G1**2
        x1 = x0 - lr * (m1 / (1 - b1)) / (np.sqrt(v1 / (1 - b2)) + eps)
        m2, v2 = b1 * m1 + (1 - b1) * G2, b2 * v1 + (1 - b2) * G2**2
        x2 = x1 - lr * (m2 / (1 - b1**2)) / (np.sqrt(v2 / (1 - b2**2)) + eps)
        # Step 1 of Adam is -lr * sign(g): a check on the first step that needs no formula.
        np.testing.assert_allclose(np.asarray(p1[name]), x0 - lr * np.sign(G1), rtol=1e-6)
        np.testing.assert_allclose(np.asarray(p1[name]), x1, rtol=1e-6)
        np.testing.assert_allclose(np.asarray(p2[name]), x2, rtol=1e-6)


def _minimise(loss, x0, lr, n_steps, lr_schedule=False):
    @jax.jit
    def run(x0):
        def body(carry, i):
            x, state = carry
            g = jax.grad(loss)(x)
            step_lr = lr * 0.5 ** (i / n_steps) if lr_schedule else lr  # traced lr when scheduled
            u, state = adam.update(g, state, step_lr)
            return (adam.apply_updates(x, u), state), None

        (x, state), _ = jax.lax.scan(body, (x0, adam.init(x0)), jnp.arange(n_steps))
        return x, state

    return run(x0)


def test_converges_on_quadratic():
    A = jnp.array([[3.0, 0.5], [0.5, 1.0]])
    x_star = jnp.array([1.5, -2.0])
    loss = lambda x: 0.5 * (x - x_star) @ A @ (x - x_star)  # noqa: E731
    x, state = _minimise(loss, jnp.zeros(2), lr=0.05, n_steps=2000, lr_schedule=True)
    np.testing.assert_allclose(np.asarray(x), np.asarray(x_star), atol=1e-3)
    for leaf in jax.tree_util.tree_leaves(state):
        assert np.all(np.isfinite(np.asarray(leaf)))


def test_converges_on_rosenbrock():
    loss = lambda x: (1.0 - x[0]) ** 2 + 100.0 * (x[1] - x[0] ** 2) ** 2  # noqa: E731
    x, state = _minimise(loss, jnp.array([-1.2, 1.0]), lr=0.01, n_steps=8000)
    np.testing.assert_allclose(np.asarray(x), [1.0, 1.0], atol=1e-2)
    for leaf in jax.tree_util.tree_leaves(state):
        assert np.all(np.isfinite(np.asarray(leaf)))
    assert int(state.count) == 8000


def test_vmap_equals_separate_runs():
    g = jnp.array([[1.0, -2.0], [0.1, 3.0], [-5.0, 0.0]])

    def one(grad):
        p = jnp.zeros(2)
        state = adam.init(p)
        u, state = adam.update(grad, state, 1e-2)
        u, state = adam.update(0.5 * grad, state, 1e-2)
        return adam.apply_updates(p, u)

    batched = jax.vmap(one)(g)
    separate = jnp.stack([one(gi) for gi in g])
    np.testing.assert_allclose(np.asarray(batched), np.asarray(separate), rtol=1e-6)


def test_second_jitted_call_does_not_recompile():
    n_traces = 0

    @jax.jit
    def step(params, state, grads, lr):
        nonlocal n_traces
        n_traces += 1  # runs only while tracing
        u, state = adam.update(grads, state, lr)
        return adam.apply_updates(params, u), state

    p = {"w": jnp.ones((3, 2)), "b": jnp.zeros(2)}
    state = adam.init(p)
    g = jax.tree_util.tree_map(jnp.ones_like, p)
    # (A Python float and a jnp.float32 have different weak types and would trace twice, which is
    # JAX's rule, not Adam's: pass the same kind both times.)
    p, state = step(p, state, g, jnp.float32(1e-3))
    p, state = step(p, state, g, jnp.float32(5e-4))  # a different lr value must not retrace
    assert int(state.count) == 2
    jax.block_until_ready(p)
    assert n_traces == 1
    if hasattr(step, "_cache_size"):  # private jax API: checked where it exists
        assert step._cache_size() == 1
