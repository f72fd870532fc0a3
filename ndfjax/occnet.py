"""VN-OccNet: an SE(3)-equivariant occupancy network whose activations are the NDF descriptors.

Architecture (as the reference Neural Descriptor Fields implementation):

* Frame handling. `encode` stores the cloud mean `center_world`; every query subtracts it and
  multiplies by `cfg.scale` (10.0, as in the reference) before entering the network. The latent
  `z` lives in that centred, scaled frame. Translation equivariance is thus exact by construction
  and rotation equivariance comes from the Vector Neuron layers.
* Encoder (VN-ResNet-PointNet). For each point x_i its k nearest neighbours x_j (exact kNN on
  pairwise squared distances, `jax.lax.top_k`; the neighbourhood INCLUDES the point itself, as
  the reference's `get_graph_feature_cross` does, so a cloud needs at least k points) give edge
  features with 3 vector channels (x_j - x_i, x_i, x_j x x_i). VNLinearLeakyReLU(3 -> h), mean
  over the k neighbours, VNLinear(h -> 2h), then `n_encoder_blocks` VN ResNet blocks (2h -> h);
  after every block but the last, the block output is concatenated with its mean over points.
  Mean over points, VNLeakyReLU (per channel), VNLinear(h -> latent): z of shape (latent, 3).
* Encoder option `OccNetConfig.encoder="pointnet"`: a plain PointNet (`ndfjax.pointnet`: shared
  per-point MLP, max pool, linear head to (latent, 3)) in place of the VN encoder, the same
  decoder and descriptors; the non-equivariant control of docs/EVIDENCE.md section 5. `init`
  and `_encode_network` pick the encoder through the table `_ENCODERS`, the only place that
  knows them.
* Decoder ("DecoderInner"). For a query p (centred, scaled): invariant features
  [|p|^2, <p, z_c> (latent), <z_c, (W z)_c> (latent)] (2*latent + 1 = 513 at defaults);
  fc_in -> `n_decoder_blocks` ResNet FC blocks (ReLU inside) -> LeakyReLU(0.2) -> fc_out -> logit.
* Descriptors: `layers="all"` concatenates [513 inputs, fc_in output, every block output]
  (2049 at defaults); `"first"` is the 513 invariant input features only (the activations of the
  network's first, Vector Neuron, layer, before any MLP); `"last"` is the last ResNet block's
  output (decoder width, 256 at defaults). Descriptors are L2-normalised with a guarded norm.

Parameter count at defaults: 1,757,185 (encoder 901,888 + decoder 855,297), the reference's
~1.76 M; with encoder="pointnet" 1,677,057 (encoder 821,760). Initialisation follows PyTorch
`nn.Linear` defaults (uniform +-1/sqrt(fan_in) for weights and biases); unlike the reference,
no layer is zero-initialised.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ndfjax import pointnet, validate, vn

LAYER_CHOICES = ("all", "first", "last")
# "vn": the Vector Neuron encoder above (SE(3)-equivariant, the shipped weights'); "pointnet": the
# plain PointNet of `ndfjax.pointnet`, the non-equivariant control (docs/EVIDENCE.md, section 5).
ENCODERS = ("vn", "pointnet")


@dataclasses.dataclass(frozen=True)
class OccNetConfig:
    """Sizes of VN-OccNet. Defaults are the reference implementation's.

    Attributes:
      hidden_dim: encoder width h (vector channels); the edge layer maps 3 -> h, blocks 2h -> h.
      latent_dim: number of latent vectors (z has shape (latent_dim, 3)).
      k: neighbours per point in the kNN edge features (the point itself included).
      n_encoder_blocks: VN ResNet blocks in the encoder.
      decoder_hidden: decoder MLP width.
      n_decoder_blocks: ResNet FC blocks in the decoder.
      scale: multiplies centred coordinates before the network (10.0 as in the reference).
      negative_slope: LeakyReLU slope, both VN and scalar (0.2 as in the reference).
      eps: VN LeakyReLU projection epsilon.
      encoder: "vn" (Vector Neuron encoder, SE(3)-equivariant) or "pointnet" (a plain PointNet,
        `ndfjax.pointnet`, with hidden_dim as its width; k, n_encoder_blocks and eps then do not
        change it, and a cloud still needs k points, so both encoders take the same inputs).
        Configs saved before this field existed load as "vn".

    Sizes, k, scale and eps must be > 0, n_decoder_blocks >= 0, negative_slope in [0, 1),
    encoder one of ENCODERS (ValueError otherwise).
    """

    hidden_dim: int = 128
    latent_dim: int = 256
    k: int = 20
    n_encoder_blocks: int = 5
    decoder_hidden: int = 256
    n_decoder_blocks: int = 5
    scale: float = 10.0
    negative_slope: float = 0.2
    eps: float = 1e-6
    encoder: str = "vn"

    def __post_init__(self):
        validate.positive("OccNetConfig", hidden_dim=self.hidden_dim, latent_dim=self.latent_dim,
                          k=self.k, n_encoder_blocks=self.n_encoder_blocks,
                          decoder_hidden=self.decoder_hidden, scale=self.scale, eps=self.eps)
        validate.non_negative("OccNetConfig", n_decoder_blocks=self.n_decoder_blocks)
        validate.in_range("OccNetConfig", "negative_slope", self.negative_slope, 0.0, 1.0,
                          hi_open=True)
        if self.encoder not in ENCODERS:
            raise ValueError(f"OccNetConfig.encoder={self.encoder!r}; use one of {ENCODERS}.")

    @classmethod
    def tiny(cls) -> OccNetConfig:
        """A small network for fast unit tests."""
        return cls(
            hidden_dim=8,
            latent_dim=8,
            k=4,
            n_encoder_blocks=2,
            decoder_hidden=16,
            n_decoder_blocks=2,
        )


class Latent(NamedTuple):
    """The encoding of one cloud.

    Attributes:
      z: (latent_dim, 3) latent vectors in the centred, scaled network frame.
      center_world: (3,) cloud mean in the world frame, metres.
    """

    z: jax.Array
    center_world: jax.Array


# ---------------------------------------------------------------------------------------------
# Parameters
# ---------------------------------------------------------------------------------------------


_dense_init = vn.dense_init
_dense = vn.dense


def init(key: jax.Array, cfg: OccNetConfig) -> dict:
    """Initialises the parameters.

    Args:
      key: PRNG key.
      cfg: network sizes.

    Returns:
      Nested dict {"encoder": {...}, "decoder": {...}} of float32 arrays.
    """
    key_enc, key_dec = jax.random.split(key)
    c = cfg.latent_dim
    encoder = _ENCODERS[cfg.encoder][0](key_enc, cfg)
    d = cfg.decoder_hidden
    keys = jax.random.split(key_dec, cfg.n_decoder_blocks + 3)
    decoder = {
        "z_in": vn.vn_linear_init(keys[0], c, c),
        "fc_in": _dense_init(keys[1], 2 * c + 1, d),
        "fc_out": _dense_init(keys[2], d, 1),
    }
    for i in range(cfg.n_decoder_blocks):
        key_0, key_1 = jax.random.split(keys[3 + i])
        decoder[f"block_{i}"] = {"fc_0": _dense_init(key_0, d, d), "fc_1": _dense_init(key_1, d, d)}
    return {"encoder": encoder, "decoder": decoder}


def _vn_encoder_init(key_enc: jax.Array, cfg: OccNetConfig) -> dict:
    """Parameters of the VN encoder (cfg.encoder == "vn")."""
    h, c = cfg.hidden_dim, cfg.latent_dim
    keys = jax.random.split(key_enc, cfg.n_encoder_blocks + 4)
    encoder = {
        "conv_pos": vn.vn_linear_leaky_relu_init(keys[0], 3, h),
        "fc_pos": vn.vn_linear_init(keys[1], h, 2 * h),
        "actvn_c": vn.vn_leaky_relu_init(keys[2], h),
        "fc_c": vn.vn_linear_init(keys[3], h, c),
    }
    for i in range(cfg.n_encoder_blocks):
        encoder[f"block_{i}"] = vn.vn_resnet_block_init(keys[4 + i], 2 * h, h, h)
    return encoder


def param_count(params) -> int:
    """Total number of scalars in a parameter pytree (also works on `jax.eval_shape` output)."""
    return int(sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(params)))


def descriptor_dim(cfg: OccNetConfig, layers: str = "all") -> int:
    """Length D of `point_descriptor(..., layers)`.

    Args:
      cfg: network sizes.
      layers: "all", "first" or "last" (see the module docstring).

    Returns:
      D (2049, 513 or 256 at defaults).
    """
    _check_layers(layers)
    n_in = 2 * cfg.latent_dim + 1
    if layers == "first":
        return n_in
    if layers == "last":
        return cfg.decoder_hidden
    return n_in + cfg.decoder_hidden * (1 + cfg.n_decoder_blocks)


# ---------------------------------------------------------------------------------------------
# Input validation
# ---------------------------------------------------------------------------------------------


def _check_layers(layers: str) -> None:
    if layers not in LAYER_CHOICES:
        raise ValueError(f"layers must be one of {LAYER_CHOICES}, got {layers!r}.")


def _concrete_or_none(x) -> np.ndarray | None:
    """Host copy of x, or None for a tracer (inside jit/vmap/grad: values unknown)."""
    if isinstance(x, jax.core.Tracer):
        return None
    return np.asarray(x)


def validate_cloud(cloud_world, cfg: OccNetConfig) -> None:
    """Raises ValueError if `cloud_world` cannot be encoded.

    Shape and dtype are checked always (they are static under jit); NaN/inf only on concrete
    arrays, since traced values are unknown at trace time.

    Args:
      cloud_world: candidate (N, 3) float cloud.
      cfg: network sizes (for k).
    """
    shape = getattr(cloud_world, "shape", None)
    dtype = getattr(cloud_world, "dtype", None)
    if shape is None or dtype is None:
        raise ValueError(
            f"cloud_world must be an array of shape (N, 3), got {type(cloud_world).__name__}; "
            "pass a numpy or jax array."
        )
    if len(shape) != 2 or shape[1] != 3:
        raise ValueError(
            f"cloud_world must have shape (N, 3) (one cloud, xyz per row), got {tuple(shape)}. "
            "Batch several clouds with jax.vmap over encode."
        )
    if shape[0] == 0:
        raise ValueError("cloud_world is empty (0 points); the object was probably not observed.")
    if not jnp.issubdtype(dtype, jnp.floating):
        raise ValueError(
            f"cloud_world must be floating point (metres), got dtype {dtype}; "
            "convert with .astype(np.float32)."
        )
    if shape[0] < cfg.k:
        raise ValueError(
            f"cloud_world has {shape[0]} points but the encoder's kNN needs at least k={cfg.k} "
            "(the neighbourhood includes the point itself); pass a denser cloud."
        )
    host = _concrete_or_none(cloud_world)
    if host is not None and not np.all(np.isfinite(host)):
        n_nan = int(np.isnan(host).any(axis=1).sum())
        n_inf = int(np.isinf(host).any(axis=1).sum())
        raise ValueError(
            f"cloud_world contains non-finite values ({n_nan} rows with NaN, {n_inf} rows with "
            "inf); drop invalid depth pixels before building the cloud."
        )


def _check_point(x_world) -> None:
    shape = getattr(x_world, "shape", None)
    if shape is None or tuple(shape) != (3,):
        raise ValueError(
            f"x_world must be one point of shape (3,), got {shape}; for many points use the "
            "*_batch functions or jax.vmap."
        )


# ---------------------------------------------------------------------------------------------
# Encoder
# ---------------------------------------------------------------------------------------------


def _knn_edge_features(x: jax.Array, k: int) -> jax.Array:
    """Edge features (x_j - x_i, x_i, x_j x x_i) of each point's k nearest neighbours (self incl.).

    Args:
      x: (N, 3) centred, scaled points.
      k: neighbours per point.

    Returns:
      (N, k, 3, 3) features: per point and neighbour, 3 vector channels.
    """
    # Differences, not the |a|^2 - 2ab + |b|^2 expansion: more accurate, so the neighbour
    # ranking is stable under rotation in float32.
    d2 = jnp.sum((x[:, None, :] - x[None, :, :]) ** 2, axis=-1)  # (N, N)
    _, idx = jax.lax.top_k(-d2, k)  # (N, k)
    x_j = x[idx]  # (N, k, 3)
    x_i = jnp.broadcast_to(x[:, None, :], x_j.shape)
    return jnp.stack([x_j - x_i, x_i, jnp.cross(x_j, x_i)], axis=-2)


def _vn_encode(enc: dict, cfg: OccNetConfig, x: jax.Array) -> jax.Array:
    """The VN encoder on a centred, scaled cloud x (N, 3); returns z (latent_dim, 3)."""
    slope, eps = cfg.negative_slope, cfg.eps
    feat = _knn_edge_features(x, cfg.k)  # (N, k, 3, 3)
    edge_layer = jax.vmap(
        jax.vmap(lambda f: vn.vn_linear_leaky_relu(enc["conv_pos"], f, slope, eps))
    )
    net = jnp.mean(edge_layer(feat), axis=1)  # (N, h, 3)
    net = jax.vmap(lambda v: vn.vn_linear(enc["fc_pos"], v))(net)  # (N, 2h, 3)
    for i in range(cfg.n_encoder_blocks):
        block = enc[f"block_{i}"]
        net = jax.vmap(lambda v, b=block: vn.vn_resnet_block(b, v, slope, eps))(net)  # (N, h, 3)
        if i < cfg.n_encoder_blocks - 1:
            pooled = jnp.broadcast_to(vn.mean_pool(net), net.shape)
            net = jnp.concatenate([net, pooled], axis=1)  # (N, 2h, 3)
    net = vn.mean_pool(net)  # (h, 3)
    net = vn.vn_leaky_relu(enc["actvn_c"], net, slope, eps)
    return vn.vn_linear(enc["fc_c"], net)  # (latent, 3)


# The one place that knows the encoders: cfg.encoder -> (init(key, cfg), encode(enc, cfg, x)).
_ENCODERS = {
    "vn": (_vn_encoder_init, _vn_encode),
    "pointnet": (lambda key, cfg: pointnet.init(key, cfg.hidden_dim, cfg.latent_dim),
                 lambda enc, cfg, x: pointnet.encode(enc, x)),
}


def _encode_network(params: dict, cfg: OccNetConfig, x: jax.Array) -> jax.Array:
    """The configured encoder on a centred, scaled cloud x (N, 3); returns z (latent_dim, 3)."""
    return _ENCODERS[cfg.encoder][1](params["encoder"], cfg, x)


def encode_unchecked(params: dict, cfg: OccNetConfig, cloud_world: jax.Array) -> Latent:
    """`encode` without input validation (for use inside vmap over clouds already validated)."""
    center_world = jnp.mean(cloud_world, axis=0)
    x = (cloud_world - center_world) * cfg.scale
    return Latent(z=_encode_network(params, cfg, x), center_world=center_world)


def encode(params: dict, cfg: OccNetConfig, cloud_world) -> Latent:
    """Encodes one point cloud.

    Args:
      params: from `init`.
      cfg: network sizes.
      cloud_world: (N, 3) float points in the world frame, metres, N >= cfg.k.

    Returns:
      Latent(z (latent_dim, 3) in the centred scaled frame, center_world (3,) metres).

    Raises:
      ValueError: wrong shape, non-float dtype, empty, fewer than k points, or (for concrete
        arrays) NaN/inf values.
    """
    validate_cloud(cloud_world, cfg)
    return encode_unchecked(params, cfg, jnp.asarray(cloud_world))


# ---------------------------------------------------------------------------------------------
# Decoder
# ---------------------------------------------------------------------------------------------


def _decoder_activations(
    params: dict, cfg: OccNetConfig, latent: Latent, x_world: jax.Array
) -> tuple[list[jax.Array], jax.Array]:
    """Decoder activations [inputs (2c+1,), fc_in (d,), block_i (d,) ...] and the logit ()."""
    dec = params["decoder"]
    p = (x_world - latent.center_world) * cfg.scale  # (3,) network frame
    z = latent.z
    net_p = jnp.sum(p * p, keepdims=True)  # (1,)
    net_z = z @ p  # (c,)
    z_inv = vn.vn_self_invariant(dec["z_in"], z)  # (c,)
    feats = jnp.concatenate([net_p, net_z, z_inv])  # (2c+1,)
    net = _dense(dec["fc_in"], feats)  # (d,)
    acts = [feats, net]
    for i in range(cfg.n_decoder_blocks):
        block = dec[f"block_{i}"]
        h = _dense(block["fc_0"], jax.nn.relu(net))
        net = net + _dense(block["fc_1"], jax.nn.relu(h))
        acts.append(net)
    logit = _dense(dec["fc_out"], jax.nn.leaky_relu(net, cfg.negative_slope))[0]
    return acts, logit


def occupancy_logit(
    params: dict, cfg: OccNetConfig, latent: Latent, x_world: jax.Array
) -> jax.Array:
    """Occupancy logit of one query point.

    Args:
      params: from `init`.
      cfg: network sizes.
      latent: from `encode`.
      x_world: (3,) query point, world frame, metres.

    Returns:
      () logit; occupancy probability is its sigmoid.
    """
    _check_point(x_world)
    return _decoder_activations(params, cfg, latent, x_world)[1]


def occupancy(params: dict, cfg: OccNetConfig, latent: Latent, x_world: jax.Array) -> jax.Array:
    """Occupancy probability in [0, 1] of one query point (x_world (3,) metres)."""
    return jax.nn.sigmoid(occupancy_logit(params, cfg, latent, x_world))


def point_descriptor(
    params: dict, cfg: OccNetConfig, latent: Latent, x_world: jax.Array, layers: str = "all"
) -> jax.Array:
    """Neural point descriptor f(x | P): the L2-normalised decoder activations at x.

    Args:
      params: from `init`.
      cfg: network sizes.
      latent: from `encode`.
      x_world: (3,) query point, world frame, metres.
      layers: "all" (every layer), "first" (the 2c+1 invariant inputs) or "last" (last block).

    Returns:
      (D,) unit vector, D = descriptor_dim(cfg, layers).
    """
    desc = jnp.concatenate(descriptor_pieces(params, cfg, latent, x_world, layers))  # (2049,)
    return vn.safe_normalize(desc)


def descriptor_pieces(
    params: dict, cfg: OccNetConfig, latent: Latent, x_world: jax.Array, layers: str = "all"
) -> list[jax.Array]:
    """The un-normalised layer activations that `point_descriptor` concatenates, in order.

    Lets callers (e.g. `fields.pose_energy`) normalise and compare piece by piece without
    materialising the concatenated descriptor.

    Args:
      params: from `init`.
      cfg: network sizes.
      latent: from `encode`.
      x_world: (3,) query point, world frame, metres.
      layers: "all", "first" or "last".

    Returns:
      List of 1-D arrays whose lengths sum to descriptor_dim(cfg, layers).
    """
    _check_layers(layers)
    _check_point(x_world)
    acts, _ = _decoder_activations(params, cfg, latent, x_world)
    if layers == "first":
        return [acts[0]]
    if layers == "last":
        return [acts[-1]]
    return acts


def _check_points(x_world) -> None:
    shape = getattr(x_world, "shape", None)
    if shape is None or len(shape) != 2 or shape[1] != 3:
        raise ValueError(f"x_world must have shape (Q, 3), got {shape}.")


def occupancy_logit_batch(
    params: dict, cfg: OccNetConfig, latent: Latent, x_world: jax.Array
) -> jax.Array:
    """Occupancy logits of (Q, 3) query points (world, metres) -> (Q,)."""
    _check_points(x_world)
    return jax.vmap(lambda x: occupancy_logit(params, cfg, latent, x))(x_world)


def occupancy_batch(
    params: dict, cfg: OccNetConfig, latent: Latent, x_world: jax.Array
) -> jax.Array:
    """Occupancy probabilities of (Q, 3) query points (world, metres) -> (Q,)."""
    return jax.nn.sigmoid(occupancy_logit_batch(params, cfg, latent, x_world))


def point_descriptor_batch(
    params: dict, cfg: OccNetConfig, latent: Latent, x_world: jax.Array, layers: str = "all"
) -> jax.Array:
    """Descriptors of (Q, 3) query points (world, metres) -> (Q, D)."""
    _check_points(x_world)
    return jax.vmap(lambda x: point_descriptor(params, cfg, latent, x, layers))(x_world)
