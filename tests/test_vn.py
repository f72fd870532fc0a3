"""Vector Neuron layers: rotation equivariance/invariance, the LeakyReLU formula against an
independent NumPy loop, and finite gradients at zero-length features (guarded norms)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ndfjax import vn
from tests.rotations import random_rotation as _random_rotation
from tests.rotations import rodrigues as _rodrigues

# float32 through 1-3 matmuls on O(1) values: rounding is ~1e-6; 1e-5 leaves margin.
_TOL_EQUIV = 1e-5
# float64 central differences with h = 1e-6 on smooth pieces: truncation ~1e-10.
_TOL_FD = 1e-6
_C_IN, _C_OUT = 5, 7


def _rotations() -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    axis = rng.standard_normal(3)
    return [
        _random_rotation(rng),
        _random_rotation(rng),
        _rodrigues(axis, 1e-4),  # near identity
        _rodrigues(axis, np.pi - 1e-4),  # near 180 degrees
        _rodrigues(rng.standard_normal(3), np.pi),  # exactly 180 degrees
    ]


_ROTATIONS = _rotations()


def _layers():
    """(name, params, fn, c_in) for each equivariant layer."""
    keys = jax.random.split(jax.random.PRNGKey(0), 6)
    return [
        ("linear", vn.vn_linear_init(keys[0], _C_IN, _C_OUT), vn.vn_linear, _C_IN),
        ("leaky_shared", vn.vn_leaky_relu_init(keys[1], _C_IN, True), vn.vn_leaky_relu, _C_IN),
        ("leaky_channel", vn.vn_leaky_relu_init(keys[2], _C_IN), vn.vn_leaky_relu, _C_IN),
        (
            "linear_leaky",
            vn.vn_linear_leaky_relu_init(keys[3], _C_IN, _C_OUT),
            vn.vn_linear_leaky_relu,
            _C_IN,
        ),
        (
            "linear_leaky_shared",
            vn.vn_linear_leaky_relu_init(keys[4], _C_IN, _C_OUT, True),
            vn.vn_linear_leaky_relu,
            _C_IN,
        ),
        (
            "resnet_shortcut",
            vn.vn_resnet_block_init(keys[5], _C_IN, 4, _C_OUT),
            vn.vn_resnet_block,
            _C_IN,
        ),
        (
            "resnet_identity",
            vn.vn_resnet_block_init(keys[5], _C_IN, 4, _C_IN),
            vn.vn_resnet_block,
            _C_IN,
        ),
    ]


@pytest.mark.parametrize(
    "name,params,fn,c_in", _layers(), ids=lambda x: x if isinstance(x, str) else ""
)
def test_layer_equivariance(name, params, fn, c_in):
    """f(V R^T) = f(V) R^T for random, near-identity and (near-)180-degree rotations."""
    v = jax.random.normal(jax.random.PRNGKey(1), (c_in, 3))
    out = fn(params, v)
    for R in _ROTATIONS:
        R = jnp.asarray(R, jnp.float32)
        err = jnp.max(jnp.abs(fn(params, v @ R.T) - out @ R.T))
        assert err < _TOL_EQUIV, (name, float(err))


def test_leaky_relu_actually_nonlinear():
    """The layer must not be a no-op: some channels get projected (checks the test inputs)."""
    params = vn.vn_leaky_relu_init(jax.random.PRNGKey(2), _C_IN)
    v = jax.random.normal(jax.random.PRNGKey(3), (_C_IN, 3))
    out = vn.vn_leaky_relu(params, v)
    assert float(jnp.max(jnp.abs(out - v))) > 1e-2


def test_leaky_relu_matches_numpy_loop():
    """VNLinearLeakyReLU against a per-channel NumPy implementation of the reference formula."""
    params = vn.vn_linear_leaky_relu_init(jax.random.PRNGKey(4), _C_IN, _C_OUT)
    v = np.asarray(jax.random.normal(jax.random.PRNGKey(5), (_C_IN, 3)), np.float64)
    W, U = np.asarray(params["W"], np.float64), np.asarray(params["U"], np.float64)
    alpha, eps = 0.2, 1e-6
    expected = np.zeros((_C_OUT, 3))
    for c in range(_C_OUT):
        q = W[c] @ v
        k = U[c] @ v
        dot = q @ k
        relu = q if dot >= 0 else q - dot / (k @ k + eps) * k
        expected[c] = alpha * q + (1 - alpha) * relu
    got = np.asarray(vn.vn_linear_leaky_relu(params, jnp.asarray(v, jnp.float32)))
    np.testing.assert_allclose(got, expected, atol=1e-5)


def test_invariant_features():
    """vn_dot, vn_norm and vn_self_invariant do not change under rotation."""
    params = vn.vn_linear_init(jax.random.PRNGKey(6), _C_IN, _C_IN)
    a = jax.random.normal(jax.random.PRNGKey(7), (_C_IN, 3))
    b = jax.random.normal(jax.random.PRNGKey(8), (_C_IN, 3))
    for R in _ROTATIONS:
        R = jnp.asarray(R, jnp.float32)
        assert jnp.max(jnp.abs(vn.vn_dot(a @ R.T, b @ R.T) - vn.vn_dot(a, b))) < _TOL_EQUIV
        assert jnp.max(jnp.abs(vn.vn_norm(a @ R.T) - vn.vn_norm(a))) < _TOL_EQUIV
        diff = vn.vn_self_invariant(params, a @ R.T) - vn.vn_self_invariant(params, a)
        assert jnp.max(jnp.abs(diff)) < _TOL_EQUIV


def test_mean_pool_equivariant():
    v = jax.random.normal(jax.random.PRNGKey(9), (11, _C_IN, 3))
    R = jnp.asarray(_ROTATIONS[0], jnp.float32)
    assert jnp.max(jnp.abs(vn.mean_pool(v @ R.T) - vn.mean_pool(v) @ R.T)) < _TOL_EQUIV


@pytest.mark.parametrize(
    "name,params,fn,c_in", _layers(), ids=lambda x: x if isinstance(x, str) else ""
)
def test_gradient_finite_at_zero_input(name, params, fn, c_in):
    """grad of sum(layer(V)) and of |layer(V)| at V = 0 is finite (zero-length features)."""
    v0 = jnp.zeros((c_in, 3))
    g_sum = jax.grad(lambda v: jnp.sum(fn(params, v)))(v0)
    g_norm = jax.grad(lambda v: jnp.sum(vn.vn_norm(fn(params, v))))(v0)
    g_params = jax.grad(lambda p: jnp.sum(vn.safe_normalize(fn(p, v0 + 1e-3))))(params)
    assert bool(jnp.all(jnp.isfinite(g_sum))), name
    assert bool(jnp.all(jnp.isfinite(g_norm))), name
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree_util.tree_leaves(g_params)), name


def test_gradient_finite_when_direction_is_zero():
    """k = U V = 0 with q != 0 (U = 0): the eps-guarded projection keeps gradients finite."""
    params = vn.vn_linear_leaky_relu_init(jax.random.PRNGKey(10), _C_IN, _C_OUT)
    params = {"W": params["W"], "U": jnp.zeros_like(params["U"])}
    v = jax.random.normal(jax.random.PRNGKey(11), (_C_IN, 3))
    g = jax.grad(lambda v: jnp.sum(vn.vn_linear_leaky_relu(params, v) ** 2))(v)
    assert bool(jnp.all(jnp.isfinite(g)))


def test_safe_norm_and_normalize_at_zero():
    """Value 0 and gradient 0 (not NaN) at the zero vector; exact values elsewhere."""
    z = jnp.zeros(4)
    assert float(vn.safe_norm(z)) == 0.0
    assert bool(jnp.all(jax.grad(vn.safe_norm)(z) == 0.0))
    assert bool(jnp.all(vn.safe_normalize(z) == 0.0))
    jac = jax.jacobian(vn.safe_normalize)(z)
    assert bool(jnp.all(jnp.isfinite(jac)))
    x = jnp.array([3.0, 4.0])
    assert float(vn.safe_norm(x)) == pytest.approx(5.0)
    np.testing.assert_allclose(np.asarray(vn.safe_normalize(x)), [0.6, 0.8], rtol=1e-6)


def test_leaky_relu_gradient_matches_finite_differences():
    """jax.grad through VNLinearLeakyReLU and a ResNet block vs central FD (float64)."""
    with jax.enable_x64(True):
        p_lin = vn.vn_linear_leaky_relu_init(jax.random.PRNGKey(12), _C_IN, _C_OUT)
        p_blk = vn.vn_resnet_block_init(jax.random.PRNGKey(13), _C_OUT, 4, 3)
        p_lin, p_blk = jax.tree_util.tree_map(lambda a: a.astype(jnp.float64), (p_lin, p_blk))
        w = jnp.asarray(np.random.default_rng(1).standard_normal((3, 3)))

        def loss(v):
            return jnp.sum(w * vn.vn_resnet_block(p_blk, vn.vn_linear_leaky_relu(p_lin, v)))

        loss = jax.jit(loss)
        v = jnp.asarray(np.random.default_rng(2).standard_normal((_C_IN, 3)))
        g = np.asarray(jax.grad(loss)(v))
        h = 1e-6
        fd = np.zeros_like(g)
        for idx in np.ndindex(*v.shape):
            e = np.zeros(v.shape)
            e[idx] = h
            fd[idx] = (float(loss(v + e)) - float(loss(v - e))) / (2 * h)
        np.testing.assert_allclose(g, fd, atol=_TOL_FD, rtol=_TOL_FD)
