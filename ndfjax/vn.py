"""Vector Neuron layers (Deng et al. 2021) as pure functions over parameter dicts.

A Vector Neuron feature of one point is a (C, 3) array: C channels, each a vector in R^3. Every
layer here acts on the channel axis only (mixing channels with a weight matrix, never the xyz
axis), so for any rotation R the layers commute with it: f(V R^T) = f(V) R^T. Functions are
written for one point; batch over points with `jax.vmap`.

Parameters are plain dicts of arrays created by `*_init(key, ...)` functions. Initialisation
mirrors PyTorch's `nn.Linear` default: weights uniform in +-1/sqrt(fan_in).

No batch norm is used (the reference PointNet encoder does not use it either); the reference
VNBatchNorm's division by an unguarded norm is therefore not reproduced.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

# As in the reference implementation: LeakyReLU slope 0.2 and eps 1e-6 in the projection.
DEFAULT_NEGATIVE_SLOPE = 0.2
DEFAULT_EPS = 1e-6


def _uniform_fan_in(key: jax.Array, shape: tuple[int, ...], fan_in: int) -> jax.Array:
    bound = 1.0 / jnp.sqrt(jnp.float32(max(fan_in, 1)))
    return jax.random.uniform(key, shape, jnp.float32, -bound, bound)


def dense_init(key: jax.Array, d_in: int, d_out: int) -> dict:
    """A scalar linear layer (the decoder's, PointNet's): W (d_out, d_in) and b (d_out,)
    uniform in +-1/sqrt(d_in), as torch.nn.Linear."""
    key_w, key_b = jax.random.split(key)
    bound = 1.0 / np.sqrt(d_in)
    return {
        "W": jax.random.uniform(key_w, (d_out, d_in), jnp.float32, -bound, bound),
        "b": jax.random.uniform(key_b, (d_out,), jnp.float32, -bound, bound),
    }


def dense(params: dict, x: jax.Array) -> jax.Array:
    """W x + b of a `dense_init` layer, for one (d_in,) vector."""
    return params["W"] @ x + params["b"]


# ---------------------------------------------------------------------------------------------
# Guarded norms and rotation-invariant features
# ---------------------------------------------------------------------------------------------


def safe_norm(x: jax.Array, axis: int = -1, keepdims: bool = False) -> jax.Array:
    """Euclidean norm whose gradient is finite (zero) at x = 0.

    Args:
      x: array of any shape.
      axis: axis to reduce.
      keepdims: keep the reduced axis with size 1.

    Returns:
      The norm of x along `axis`.
    """
    sq = jnp.sum(x * x, axis=axis, keepdims=keepdims)
    is_zero = sq <= 0.0
    # Double where: d sqrt(s)/ds is infinite at s = 0, and the outer where alone would still
    # multiply that inf by 0 (= NaN) in the backward pass; feeding sqrt a safe 1.0 avoids it.
    safe_sq = jnp.where(is_zero, 1.0, sq)
    return jnp.where(is_zero, 0.0, jnp.sqrt(safe_sq))


def safe_normalize(x: jax.Array, axis: int = -1) -> jax.Array:
    """x / |x| along `axis`, returning 0 (with finite gradients) where |x| = 0.

    Args:
      x: array of any shape.
      axis: axis along which to normalise.

    Returns:
      Array of x's shape with unit norm along `axis` (or zero where x is zero).
    """
    norm = safe_norm(x, axis=axis, keepdims=True)
    # Double where again: dividing by a zero norm would give inf/NaN in value and gradient.
    safe_den = jnp.where(norm > 0.0, norm, 1.0)
    return jnp.where(norm > 0.0, x / safe_den, 0.0)


def vn_dot(a: jax.Array, b: jax.Array) -> jax.Array:
    """Channel-wise inner products <a_c, b_c>, invariant when a and b rotate together.

    Args:
      a: (C, 3) vector features.
      b: (C, 3) or (1, 3) vector features (broadcast over channels).

    Returns:
      (C,) inner products.
    """
    return jnp.sum(a * b, axis=-1)


def vn_norm(v: jax.Array) -> jax.Array:
    """Channel-wise vector lengths |v_c| (rotation-invariant), with guarded gradients at 0.

    Args:
      v: (C, 3) vector features.

    Returns:
      (C,) lengths.
    """
    return safe_norm(v, axis=-1)


def vn_self_invariant(params: dict, v: jax.Array) -> jax.Array:
    """Invariant features <v_c, (W v)_c> with a learned VNLinear W (the decoder's z_in layer).

    Args:
      params: VNLinear parameters {"W": (C, C)}.
      v: (C, 3) vector features.

    Returns:
      (C,) rotation-invariant features.
    """
    return vn_dot(v, vn_linear(params, v))


def mean_pool(v_points: jax.Array) -> jax.Array:
    """Mean over points; equivariant, since the mean of rotated vectors is the rotated mean.

    Args:
      v_points: (N, C, 3) features of N points.

    Returns:
      (C, 3) pooled feature.
    """
    return jnp.mean(v_points, axis=0)


# ---------------------------------------------------------------------------------------------
# VNLinear
# ---------------------------------------------------------------------------------------------


def vn_linear_init(key: jax.Array, c_in: int, c_out: int) -> dict:
    """Parameters of a VNLinear: {"W": (c_out, c_in)}; no bias (a bias breaks equivariance)."""
    return {"W": _uniform_fan_in(key, (c_out, c_in), c_in)}


def vn_linear(params: dict, v: jax.Array) -> jax.Array:
    """V' = W V.

    Args:
      params: {"W": (C_out, C_in)}.
      v: (C_in, 3) vector features.

    Returns:
      (C_out, 3) vector features.
    """
    return params["W"] @ v


# ---------------------------------------------------------------------------------------------
# VN LeakyReLU
# ---------------------------------------------------------------------------------------------


def _vn_leaky(q: jax.Array, k: jax.Array, negative_slope: float, eps: float) -> jax.Array:
    """Core VN LeakyReLU: keep q where it points along k, else remove its component along k.

    Args:
      q: (C, 3) features.
      k: (C, 3) or (1, 3) learned directions (broadcast over channels when shared).
      negative_slope: alpha, the fraction of q kept unchanged.
      eps: added to |k|^2 in the projection.

    Returns:
      (C, 3) features.
    """
    qk = jnp.sum(q * k, axis=-1, keepdims=True)  # (C, 1)
    k_sq = jnp.sum(k * k, axis=-1, keepdims=True)  # (C or 1, 1)
    # No sqrt here; eps > 0 keeps the denominator >= eps, so value and gradient stay finite
    # even when k is the zero vector (e.g. a zero input feature).
    projected = q - (qk / (k_sq + eps)) * k
    relu = jnp.where(qk >= 0.0, q, projected)
    return negative_slope * q + (1.0 - negative_slope) * relu


def vn_leaky_relu_init(key: jax.Array, channels: int, share_nonlinearity: bool = False) -> dict:
    """Parameters of a VNLeakyReLU: {"U": (1 or C, C)} (shared or per-channel direction)."""
    n_dir = 1 if share_nonlinearity else channels
    return {"U": _uniform_fan_in(key, (n_dir, channels), channels)}


def vn_leaky_relu(
    params: dict,
    v: jax.Array,
    negative_slope: float = DEFAULT_NEGATIVE_SLOPE,
    eps: float = DEFAULT_EPS,
) -> jax.Array:
    """VN LeakyReLU with q = V and learned direction k = U V.

    Args:
      params: {"U": (1 or C, C)}.
      v: (C, 3) vector features.
      negative_slope: alpha (0.2 in the reference).
      eps: projection epsilon (1e-6 in the reference).

    Returns:
      (C, 3) vector features.
    """
    return _vn_leaky(v, params["U"] @ v, negative_slope, eps)


def vn_linear_leaky_relu_init(
    key: jax.Array, c_in: int, c_out: int, share_nonlinearity: bool = False
) -> dict:
    """Parameters of VNLinearLeakyReLU: {"W": (c_out, c_in), "U": (1 or c_out, c_in)}."""
    key_w, key_u = jax.random.split(key)
    n_dir = 1 if share_nonlinearity else c_out
    return {
        "W": _uniform_fan_in(key_w, (c_out, c_in), c_in),
        "U": _uniform_fan_in(key_u, (n_dir, c_in), c_in),
    }


def vn_linear_leaky_relu(
    params: dict,
    v: jax.Array,
    negative_slope: float = DEFAULT_NEGATIVE_SLOPE,
    eps: float = DEFAULT_EPS,
) -> jax.Array:
    """VNLinearLeakyReLU: q = W V, k = U V, then the VN LeakyReLU of q along k.

    Args:
      params: {"W": (C_out, C_in), "U": (1 or C_out, C_in)}.
      v: (C_in, 3) vector features.
      negative_slope: alpha.
      eps: projection epsilon.

    Returns:
      (C_out, 3) vector features.
    """
    return _vn_leaky(params["W"] @ v, params["U"] @ v, negative_slope, eps)


# ---------------------------------------------------------------------------------------------
# VN ResNet block
# ---------------------------------------------------------------------------------------------


def vn_resnet_block_init(key: jax.Array, size_in: int, size_h: int, size_out: int) -> dict:
    """Parameters of a VN ResNet block (as Deng et al.'s VNResnetBlockFC).

    Keys: actvn_0 (per-channel VNLeakyReLU on size_in), fc_0 (size_in -> size_h), actvn_1
    (per-channel on size_h), fc_1 (size_h -> size_out), and shortcut (size_in -> size_out) only
    when size_in != size_out.
    """
    k_a0, k_f0, k_a1, k_f1, k_s = jax.random.split(key, 5)
    params = {
        "actvn_0": vn_leaky_relu_init(k_a0, size_in),
        "fc_0": vn_linear_init(k_f0, size_in, size_h),
        "actvn_1": vn_leaky_relu_init(k_a1, size_h),
        "fc_1": vn_linear_init(k_f1, size_h, size_out),
    }
    if size_in != size_out:
        params["shortcut"] = vn_linear_init(k_s, size_in, size_out)
    return params


def vn_resnet_block(
    params: dict,
    v: jax.Array,
    negative_slope: float = DEFAULT_NEGATIVE_SLOPE,
    eps: float = DEFAULT_EPS,
) -> jax.Array:
    """x_s + fc_1(actvn_1(fc_0(actvn_0(x)))), x_s = shortcut(x) or x.

    Args:
      params: from `vn_resnet_block_init`.
      v: (size_in, 3) vector features.
      negative_slope: alpha of both activations.
      eps: projection epsilon.

    Returns:
      (size_out, 3) vector features.
    """
    net = vn_linear(params["fc_0"], vn_leaky_relu(params["actvn_0"], v, negative_slope, eps))
    dx = vn_linear(params["fc_1"], vn_leaky_relu(params["actvn_1"], net, negative_slope, eps))
    x_s = vn_linear(params["shortcut"], v) if "shortcut" in params else v
    return x_s + dx
