"""A plain PointNet encoder: the non-equivariant control of VN-OccNet's encoder.

`occnet.OccNetConfig(encoder="pointnet")` swaps VN-OccNet's Vector Neuron encoder for this one and
keeps everything else: the centring and scaling of the cloud (`occnet.encode`), the latent's shape
(latent_dim, 3), the decoder and the descriptors (all decoder activations). So the only thing lost
is the encoder's rotation equivariance: the decoder's features |p|^2, <p, z_c> and <z_c, (W z)_c>
are rotation-invariant only if z turns with the cloud, which a PointNet does not guarantee.
Translation invariance stays exact (the cloud is centred on its mean before the network).

Architecture (Qi et al. 2017, without the input/feature transform nets, without batch norm, as the
VN encoder has none): each centred, scaled point x_i (3,) goes through the same MLP

    3 -> h -> 2h -> 4h -> 4h      (ReLU after every layer, h = OccNetConfig.hidden_dim)

then a max over points (the symmetric function: the result does not depend on the points' order),
then one linear layer 4h -> 3 * latent_dim, reshaped to z (latent_dim, 3). Unlike the VN layers,
every layer has a bias: nothing here has to commute with rotations.

Parameter count at the default sizes (h = 128, latent 256): 821,760, against the VN encoder's
901,888 (0.91 x); the decoder (855,297) is the same, so the whole network has 1,677,057 against
1,757,185. Initialisation is PyTorch's `nn.Linear` default, as in `occnet`.

Functions are for one cloud; batch with `jax.vmap`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ndfjax import vn

# The per-point MLP's widths as multiples of hidden_dim.
WIDTH_MULTIPLIERS = (1, 2, 4, 4)


def init(key: jax.Array, hidden_dim: int, latent_dim: int) -> dict:
    """Parameters of the PointNet encoder.

    Args:
      key: PRNG key.
      hidden_dim: h; the per-point MLP's widths are h * WIDTH_MULTIPLIERS.
      latent_dim: number of latent vectors c (the head has 3c outputs).

    Returns:
      {"mlp_0": {"W", "b"}, ..., "mlp_3": ..., "head": {"W": (3c, 4h), "b": (3c,)}}.
    """
    widths = [3, *(m * hidden_dim for m in WIDTH_MULTIPLIERS)]
    keys = jax.random.split(key, len(WIDTH_MULTIPLIERS) + 1)
    params = {f"mlp_{i}": vn.dense_init(keys[i], widths[i], widths[i + 1])
              for i in range(len(WIDTH_MULTIPLIERS))}
    params["head"] = vn.dense_init(keys[-1], widths[-1], 3 * latent_dim)
    return params


def encode(params: dict, x: jax.Array) -> jax.Array:
    """The latent of one centred, scaled cloud.

    Args:
      params: from `init`.
      x: (N, 3) points, centred on their mean and scaled (the network frame of `occnet`).

    Returns:
      z: (latent_dim, 3), NOT rotation-equivariant: z(x R^T) != z(x) R^T in general.
    """
    net = x  # (N, 3)
    for i in range(len(WIDTH_MULTIPLIERS)):
        layer = params[f"mlp_{i}"]
        net = jax.nn.relu(net @ layer["W"].T + layer["b"])  # (N, width_i)
    pooled = jnp.max(net, axis=0)  # (4h,)
    head = params["head"]
    return (head["W"] @ pooled + head["b"]).reshape(-1, 3)  # (latent, 3)
