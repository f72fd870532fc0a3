"""The pose energy computed piece by piece and chunk by chunk: a faster `fields.pose_energy`.

`fields.pose_energy` stays the definition (and the tests' oracle). This module computes the same
number with less work and less memory, for the optimiser's forward and backward passes:

* The decoder's first layer is folded into the latent. Its input is [|p|^2, z p, z_inv] (2c+1
  features; z_inv does not depend on the point), so fc_in(features) = |p|^2 w_0 + (W_z z) p + b'
  with W_z z a (d, 3) matrix and b' = W_inv z_inv + b computed once per latent: a (d, 3) product
  per point instead of (d, 2c+1), about 17 % fewer FLOPs at defaults, and the (2c+1)-wide input
  row is never built.
* The distance is accumulated piece by piece: the descriptor is the concatenation of the layer
  activations divided by one norm, so |desc - t|_1 = sum over pieces of |a_k / |a| - t_k|_1 (l2
  likewise). The (Q, D) descriptor (D = 2049 at defaults) and its difference are never formed.
  The norm needs every piece of a point before any term can be summed, so one point's pieces are
  live together; chunking bounds how many points that is. (For l2 the expanded form
  s^2 |a|^2 - 2 s <a, t> + |t|^2 would need no pieces at all, but it cancels catastrophically
  near the optimum, where the energy is orders of magnitude below its terms (|t|^2 ~ 1 a
  point), so it is not used.)
* Chunks: `point_chunk` query points of one pose at a time (a `jax.lax.scan`; under the
  optimiser's vmap over starts each step handles point_chunk points of every start), each chunk
  under `jax.checkpoint`, so the backward pass recomputes a chunk's activations instead of
  keeping those of all points. The last chunk is padded with zero-weight points.
* Precision "bf16": the d x d block matmuls take bfloat16 inputs and accumulate in float32
  (`preferred_element_type`); the residual stream, the rank-3 products (z p, (W_z z) p), the norm
  and the distance stay in float32. The backward pass's products are bf16 too (a custom VJP).
  On GPUs with bf16 tensor cores this doubles matmul throughput over TF32 and halves the matmul
  inputs' bytes.

The Pallas kernel (`ndfjax.pallas_energy`, impl "pallas") is the other route: the forward pass
with a tile's activations on chip, at twice the matmul FLOPs (two passes over the decoder, since
with the "l1" metric the 2c+1 + d (1 + n_blocks) activations of a point, 2049 floats, must all
exist before the norm and a tile of them does not fit on chip), and its pose gradient as a
second kernel; any other gradient is this module's. Checked on the CPU in interpret mode; on an
H200 (session 12, BENCHMARKS.md) float32 exceeds shared memory and bf16 is slower than "fused".

`EnergyConfig` selects the implementation (`PolicyConfig.energy`); the default is the reference,
unchanged until the GPU measurements say otherwise.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ndfjax import fields, vn
from ndfjax.occnet import Latent, OccNetConfig

IMPLS = ("reference", "fused", "pallas")
PRECISIONS = ("float32", "bf16")


@dataclasses.dataclass(frozen=True)
class EnergyConfig:
    """How the pose energy is computed (static: it shapes the computation).

    Attributes:
      impl: "reference" (`fields.pose_energy`, the default), "fused" (this module) or
        "pallas" (`ndfjax.pallas_energy`: the energy as one kernel, and where only the poses
        are differentiated the energy and its pose gradient as another; layers "all" only;
        interpreted, slowly, on the CPU).
      precision: "float32": matmuls in the arrays' own dtype (float32 in use; float64 in x64
        tests), at JAX's matmul precision setting; "bf16": the decoder's d x d matmuls in
        bfloat16 with float32 accumulation ("fused" only).
      point_chunk: "fused": query points per chunk (None: all points of a pose at once);
        "pallas": query points per kernel program (None: 64).
      remat: "fused" only: recompute each chunk's activations in the backward pass
        (`jax.checkpoint`) instead of storing them; only used with point_chunk.
      pallas_stages: "pallas" only: Triton's software-pipelining depth of the kernels' loops
        (`num_stages`; 1: none). With Triton's default the kernels asked for 2.3-4.8 x the
        H200's shared memory (session 19, `pallas_energy`).
      pallas_slice_bytes: "pallas" only: the most bytes of one decoder weight a product
        loads at a time (`pallas_energy.WEIGHT_SLICE_BYTES`).
    """

    impl: str = "reference"
    precision: str = "float32"
    point_chunk: int | None = None
    remat: bool = True
    pallas_stages: int = 1
    pallas_slice_bytes: int = 32768

    def __post_init__(self):
        if self.impl not in IMPLS:
            raise ValueError(f"EnergyConfig.impl must be one of {IMPLS}, got {self.impl!r}.")
        if self.precision not in PRECISIONS:
            raise ValueError(
                f"EnergyConfig.precision must be one of {PRECISIONS}, got {self.precision!r}."
            )
        if self.point_chunk is not None and self.point_chunk < 1:
            raise ValueError(
                f"EnergyConfig.point_chunk must be >= 1 or None, got {self.point_chunk}."
            )
        if self.pallas_stages < 1 or self.pallas_slice_bytes < 1:
            raise ValueError(
                "EnergyConfig.pallas_stages and pallas_slice_bytes must be >= 1, got "
                f"{self.pallas_stages} and {self.pallas_slice_bytes}."
            )
        if self.impl == "reference" and (self.precision != "float32" or self.point_chunk):
            raise ValueError(
                "EnergyConfig: precision 'bf16' and point_chunk need impl='fused' or 'pallas' "
                "(the reference "
                f"is float32, unchunked); got precision={self.precision!r}, "
                f"point_chunk={self.point_chunk}."
            )


# Named settings, as the benchmarks and the evaluation's --energy flag call them.
VARIANTS = {
    "reference": EnergyConfig(),
    "fused": EnergyConfig(impl="fused"),
    "fused-bf16": EnergyConfig(impl="fused", precision="bf16"),
    "pallas": EnergyConfig(impl="pallas"),
    "pallas-bf16": EnergyConfig(impl="pallas", precision="bf16"),
}


class _Folded(NamedTuple):
    """Per-latent constants of the decoder (computed once, shared by all poses and points).

    Attributes:
      z_t: (3, c) latent vectors, transposed: z p = p @ z_t.
      z_inv: (c,) invariant features <z_c, (W z)_c> (the same for every point).
      w_p2: (d,) fc_in's column for |p|^2.
      A_t: (3, d) fc_in folded with z: (W_z z)^T.
      b_in: (d,) fc_in's bias plus its z_inv part.
      blocks: per ResNet block (W_0^T, b_0, W_1^T, b_1), weights (d, d) in the matmul dtype.
    """

    z_t: jax.Array
    z_inv: jax.Array
    w_p2: jax.Array
    A_t: jax.Array
    b_in: jax.Array
    blocks: tuple


def _fold(params: dict, cfg: OccNetConfig, latent: Latent, precision: str) -> _Folded:
    dec = params["decoder"]
    c = cfg.latent_dim
    W_in, b_in = dec["fc_in"]["W"], dec["fc_in"]["b"]  # (d, 2c+1), (d,)
    z = latent.z  # (c, 3)
    z_inv = vn.vn_self_invariant(dec["z_in"], z)  # (c,)
    w_dtype = jnp.bfloat16 if precision == "bf16" else W_in.dtype
    blocks = tuple(
        (
            dec[f"block_{i}"]["fc_0"]["W"].T.astype(w_dtype),
            dec[f"block_{i}"]["fc_0"]["b"],
            dec[f"block_{i}"]["fc_1"]["W"].T.astype(w_dtype),
            dec[f"block_{i}"]["fc_1"]["b"],
        )
        for i in range(cfg.n_decoder_blocks)
    )
    return _Folded(
        z_t=z.T,
        z_inv=z_inv,
        w_p2=W_in[:, 0],
        A_t=(W_in[:, 1 : c + 1] @ z).T,
        b_in=W_in[:, c + 1 :] @ z_inv + b_in,
        blocks=blocks,
    )


def _matmul(x: jax.Array, W_t: jax.Array) -> jax.Array:
    """x (N, d_in) @ W_t (d_in, d_out); bf16 weights take bf16 inputs, accumulate in float32."""
    if W_t.dtype == jnp.bfloat16:
        return _matmul_bf16(x, W_t)
    return x @ W_t


def _dot_bf16(a: jax.Array, b: jax.Array) -> jax.Array:
    return jnp.dot(a.astype(jnp.bfloat16), b.astype(jnp.bfloat16),
                   preferred_element_type=jnp.float32)


@jax.custom_vjp
def _matmul_bf16(x: jax.Array, W_t: jax.Array) -> jax.Array:
    """float32 x (N, d_in) @ bf16 W_t (d_in, d_out) -> float32, bf16 products.

    A custom VJP so that the backward products are bf16 as well: JAX's own transpose of a
    bf16 x bf16 -> float32 product multiplies the float32 cotangent by the bf16 weights, which a
    GPU runs as a float32 (or TF32) product, and rounds the input's cotangent to bf16.
    """
    return _dot_bf16(x, W_t)


def _matmul_bf16_fwd(x, W_t):
    return _dot_bf16(x, W_t), (x.astype(jnp.bfloat16), W_t)


def _matmul_bf16_bwd(res, g):
    x_bf16, W_t = res
    g_x = _dot_bf16(g, W_t.T)  # (N, d_in) float32
    g_W = _dot_bf16(x_bf16.T, g).astype(W_t.dtype)  # (d_in, d_out); dropped unless needed
    return g_x, g_W


_matmul_bf16.defvjp(_matmul_bf16_fwd, _matmul_bf16_bwd)


def _pieces(folded: _Folded, cfg: OccNetConfig, p: jax.Array, layers: str) -> list:
    """The descriptor's pieces of N points in the network frame p (N, 3), with target columns.

    Returns:
      [(activation, first target column)], activation (N, w) or (w,) for the point-independent
      z_inv piece; concatenated in column order they are `occnet.descriptor_pieces`.
    """
    c, n_in, d = cfg.latent_dim, 2 * cfg.latent_dim + 1, cfg.decoder_hidden
    p2 = jnp.sum(p * p, axis=-1, keepdims=True)  # (N, 1)
    pieces = []
    if layers != "last":
        pieces += [(p2, 0), (p @ folded.z_t, 1), (folded.z_inv, 1 + c)]  # (N,1) (N,c) (c,)
    if layers == "first":
        return pieces
    net = p2 * folded.w_p2 + p @ folded.A_t + folded.b_in  # (N, d) = fc_in(features)
    if layers == "all":
        pieces.append((net, n_in))
    for i, (W0_t, b0, W1_t, b1) in enumerate(folded.blocks):
        h = _matmul(jax.nn.relu(net), W0_t) + b0
        net = net + _matmul(jax.nn.relu(h), W1_t) + b1  # float32 residual stream
        if layers == "all":
            pieces.append((net, n_in + d * (i + 1)))
    if layers == "last":
        pieces.append((net, 0))
    return pieces


def _chunk_sum(folded, cfg, layers, metric, p, target, weight):
    """Sum over N points of the per-point distance terms (before the energy's mean).

    Args:
      p: (N, 3) points, network frame; target: (N, D); weight: (N,) 1 or 0 (padding).
    """
    pieces = _pieces(folded, cfg, p, layers)
    sq = sum(jnp.sum(a * a, axis=-1) for a, _ in pieces)  # (N,) or () for z_inv, broadcast
    is_zero = sq <= 0.0
    # Double where: 1/sqrt(sq) and its gradient are infinite at sq = 0 (as vn.safe_normalize).
    inv_norm = jnp.where(is_zero, 0.0, jax.lax.rsqrt(jnp.where(is_zero, 1.0, sq)))[:, None]
    total = 0.0
    for a, start in pieces:
        diff = a * inv_norm - target[:, start : start + a.shape[-1]]  # (N, w)
        total = total + jnp.sum((jnp.abs(diff) if metric == "l1" else diff * diff), axis=-1)
    return jnp.sum(total * weight)


def network_points(cfg: OccNetConfig, latent: Latent, T_world_q: jax.Array,
                   query_pts_q: jax.Array) -> jax.Array:
    """Query points (Q, 3) of frame q posed by T_world_q (4, 4), in the decoder's frame (centred
    on the cloud, scaled): the same operations as occnet's decoder on the posed points, so
    float32 inputs agree bitwise."""
    R_world_q, t_world_q = T_world_q[:3, :3], T_world_q[:3, 3]
    return (query_pts_q @ R_world_q.T + t_world_q - latent.center_world) * cfg.scale


def fused_pose_energy(
    params: dict,
    cfg: OccNetConfig,
    latent: Latent,
    T_world_q: jax.Array,
    query_pts_q: jax.Array,
    target: jax.Array,
    metric: str = "l1",
    layers: str = "all",
    precision: str = "float32",
    point_chunk: int | None = None,
    remat: bool = True,
) -> jax.Array:
    """Energy of one pose, equal to `fields.pose_energy` up to float rounding (module docstring).

    Args:
      params: occnet parameters.
      cfg: network sizes.
      latent: encoding of the scene cloud P.
      T_world_q: (4, 4) pose.
      query_pts_q: (Q, 3) query points in frame q, metres.
      target: (Q, D) target descriptors.
      metric: "l1" or "l2" (see `fields.descriptor_distance`).
      layers: "all", "first" or "last"; must match how target was built.
      precision: "float32" or "bf16" (see `EnergyConfig`).
      point_chunk: query points per chunk; None: all at once.
      remat: recompute chunk activations in the backward pass (with point_chunk only).

    Returns:
      () energy.
    """
    if metric not in fields.METRICS:
        raise ValueError(f"metric must be one of {fields.METRICS}, got {metric!r}.")
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}.")
    fields.check_energy_args(cfg, T_world_q, query_pts_q, target, layers)
    n_query, dim = target.shape
    folded = _fold(params, cfg, latent, precision)
    p = network_points(cfg, latent, T_world_q, query_pts_q)  # (Q, 3)

    def chunk_sum(p, target, weight):
        return _chunk_sum(folded, cfg, layers, metric, p, target, weight)

    if point_chunk is None or point_chunk >= n_query:
        total = chunk_sum(p, target, jnp.ones(n_query, p.dtype))
    else:
        n_chunks = math.ceil(n_query / point_chunk)
        pad = n_chunks * point_chunk - n_query
        weight = jnp.concatenate([jnp.ones(n_query, p.dtype), jnp.zeros(pad, p.dtype)])
        p = jnp.pad(p, ((0, pad), (0, 0))).reshape(n_chunks, point_chunk, 3)
        target = jnp.pad(target, ((0, pad), (0, 0))).reshape(n_chunks, point_chunk, dim)
        body = jax.checkpoint(chunk_sum) if remat else chunk_sum

        def step(acc, xs):
            return acc + body(*xs), None

        total, _ = jax.lax.scan(step, jnp.zeros((), p.dtype),
                                (p, target, weight.reshape(n_chunks, point_chunk)))
    if metric == "l1":
        return total / (n_query * dim)
    return total / n_query


def pose_energy(
    params: dict,
    cfg: OccNetConfig,
    latent: Latent,
    T_world_q: jax.Array,
    query_pts_q: jax.Array,
    target: jax.Array,
    metric: str = "l1",
    layers: str = "all",
    energy: EnergyConfig | None = None,
) -> jax.Array:
    """The pose energy by the implementation `energy` selects (None: the reference).

    Args and returns as `fields.pose_energy`; energy: an `EnergyConfig`.
    """
    energy = energy or EnergyConfig()
    if energy.impl == "reference":
        return fields.pose_energy(params, cfg, latent, T_world_q, query_pts_q, target, metric,
                                  layers)
    if energy.impl == "pallas":
        return _pallas(params, cfg, latent, T_world_q[None], query_pts_q, target, metric, layers,
                       energy)[0]
    return fused_pose_energy(params, cfg, latent, T_world_q, query_pts_q, target, metric, layers,
                             energy.precision, energy.point_chunk, energy.remat)


def batched_pose_energy(
    params: dict,
    cfg: OccNetConfig,
    latent: Latent,
    T_batch: jax.Array,
    query_pts_q: jax.Array,
    target: jax.Array,
    metric: str = "l1",
    layers: str = "all",
    energy: EnergyConfig | None = None,
    chunk_size: int | None = None,
) -> jax.Array:
    """Energies of B poses (B, 4, 4) -> (B,) by `energy`'s implementation.

    As `fields.batched_pose_energy` (which the reference calls), chunk_size poses at a time.
    """
    energy = energy or EnergyConfig()
    if energy.impl == "reference":
        return fields.batched_pose_energy(params, cfg, latent, T_batch, query_pts_q, target,
                                          metric, layers, chunk_size)
    if energy.impl == "pallas" and chunk_size is None:  # one kernel launch for every pose
        return _pallas(params, cfg, latent, T_batch, query_pts_q, target, metric, layers, energy)
    return fields.map_poses(
        lambda T: pose_energy(params, cfg, latent, T, query_pts_q, target, metric, layers,
                              energy),
        T_batch, chunk_size)


def _pallas(params, cfg, latent, T_batch, query_pts_q, target, metric, layers, energy):
    from ndfjax import pallas_energy  # imports this module

    return pallas_energy.pallas_pose_energies(
        params, cfg, latent, T_batch, query_pts_q, target, metric, layers, energy.precision,
        energy.point_chunk or pallas_energy.DEFAULT_TILE,
        interpret=jax.default_backend() == "cpu", num_stages=energy.pallas_stages,
        weight_slice_bytes=energy.pallas_slice_bytes)


def flops_per_point(cfg: OccNetConfig, impl: str = "reference", layers: str = "all") -> int:
    """Matmul FLOPs (2 per multiply-add) of one query point's energy term, forward pass.

    With c = latent_dim, d = decoder_hidden, n = n_decoder_blocks:
      z p: 2 * 3c (the first piece; also fc_in's input in the reference);
      fc_in: 2 * (2c + 1) * d in the reference, 2 * 3 * d folded ("fused");
      blocks: n * 2 * (2 * d^2).
    layers="first" needs z p only, "last" skips z p in the fused form. Elementwise work (ReLU,
    norm, distance) is left out: ~2049 x a few operations, about 1 % at defaults. At defaults
    the reference counts 1,574,912 and the fused form 1,313,792 FLOPs per point; "pallas"
    runs the blocks twice (one pass for the norm, one for the distance): 2,624,512.

    Args:
      cfg: network sizes.
      impl: "reference" or "fused".
      layers: "all", "first" or "last".

    Returns:
      FLOPs per point.
    """
    if impl not in IMPLS:
        raise ValueError(f"impl must be one of {IMPLS}, got {impl!r}.")
    c, d, n = cfg.latent_dim, cfg.decoder_hidden, cfg.n_decoder_blocks
    zp = 2 * 3 * c
    if layers == "first":
        return zp
    blocks = n * 2 * 2 * d * d
    if impl == "reference":
        return zp + 2 * (2 * c + 1) * d + blocks
    if impl == "pallas":
        return zp + 2 * 3 * d + 2 * blocks
    return (0 if layers == "last" else zp) + 2 * 3 * d + blocks


def value_and_grad_flops_per_point(cfg: OccNetConfig, impl: str = "reference") -> int:
    """Matmul FLOPs of one query point's term in a value-and-pose-gradient step (layers "all").

    "reference" and "fused": twice the forward pass (the backward's input-gradient products
    have the forward's shapes; no weight gradient is formed). "pallas": the gradient kernel
    (`pallas_energy._grad_kernel`) runs the blocks once for the norm, then once more with three
    forward-mode tangents of two products each: five times the blocks' forward FLOPs.
    """
    if impl != "pallas":
        return 2 * flops_per_point(cfg, impl)
    c, d, n = cfg.latent_dim, cfg.decoder_hidden, cfg.n_decoder_blocks
    return 2 * 3 * c + 2 * 3 * d + 5 * n * 2 * 2 * d * d
