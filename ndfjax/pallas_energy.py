"""The pose energy's forward pass as one Pallas kernel: a tile of query points per program.

`fused_energy` leaves the decoder to XLA, which writes every layer's activations to memory and
reads them back (BENCHMARKS.md: the 4096-pose energy moves 56-72 % of the H100's bandwidth and
uses under 15 % of its FLOP/s). Here one program takes `tile` query points of one pose through
the whole folded decoder with the activations in registers and on-chip memory, and writes one
number per point: the sum of its descriptor-distance terms. Nothing of width d leaves the chip.

The L1 distance needs the descriptor's norm before any term can be summed, and one point's
activations (2c + 1 + d (1 + n_blocks) floats, 2049 at defaults) for a tile of points do not
fit on chip, so the kernel makes two passes over the decoder: the first sums the squares (the
norm), the second recomputes the layers and sums |a / |a| - t|. That doubles the matmul FLOPs
(2 x 1.31 MFLOP a point at defaults) to keep the bytes at the inputs and one float a point.

Forward only. `pallas_pose_energies` has a custom VJP whose backward pass is the XLA
`fused_energy` one (recomputed), so it can stand in the optimiser, but only the forward pass is
faster; the backward kernel is not written. `interpret=True` runs the kernel on any backend
(the CPU tests compare it with `fields.pose_energy`); on a GPU it lowers through Triton and has
not been measured yet (`python -m experiments.bench_pose_opt --variants fused,pallas`).
Metric "l1" or "l2", layers "all" only (the paper's and the default).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

from ndfjax import fields, fused_energy
from ndfjax.occnet import Latent, OccNetConfig

DEFAULT_TILE = 64  # query points per program


def _kernel(*refs, n_blocks, metric, bf16):
    """One tile. refs: x, y, z (T, 1); z rows zx, zy, zz (1, c); z_inv (1, c); w_p2 (1, d); A
    rows ax, ay, az (1, d); b_in (1, d); per block W0 (d, d), b0 (1, d), W1, b1; targets t0
    (T, 1), tz, tzi (T, c), tn_0..tn_n (T, d); then the output (T, 1) of per-point sums. Every
    block dimension is a power of two or the array's own (what the Triton lowering needs)."""
    x, y, z, zx, zy, zz, zinv, wp2, ax, ay, az, b_in = (r[...] for r in refs[:12])
    blocks = [refs[12 + 4 * k : 16 + 4 * k] for k in range(n_blocks)]
    t0_ref, tz_ref, tzi_ref = refs[12 + 4 * n_blocks : 15 + 4 * n_blocks]
    tn_refs = refs[15 + 4 * n_blocks : 16 + 5 * n_blocks]
    out_ref = refs[-1]
    p2 = x * x + y * y + z * z  # (T, 1)
    zp = x * zx + y * zy + z * zz  # (T, c)
    net0 = p2 * wp2 + x * ax + y * ay + z * az + b_in  # (T, d): fc_in, folded

    def dot(a, w_ref):
        w = w_ref[...]
        if bf16:
            return jnp.dot(a.astype(jnp.bfloat16), w.astype(jnp.bfloat16),
                           preferred_element_type=jnp.float32)
        return jnp.dot(a, w)

    def layers(visit, acc):
        net = net0
        acc = visit(acc, net, 0)
        for k, (w0, b0, w1, b1) in enumerate(blocks):
            h = dot(jnp.maximum(net, 0.0), w0) + b0[...]
            net = net + dot(jnp.maximum(h, 0.0), w1) + b1[...]
            acc = visit(acc, net, k + 1)
        return acc

    def rowsum(a):
        return jnp.sum(a, axis=1, keepdims=True)  # (T, 1)

    sq = p2 * p2 + rowsum(zp * zp) + jnp.sum(zinv * zinv)
    sq = layers(lambda acc, a, _: acc + rowsum(a * a), sq)  # first pass: the norm
    inv = jnp.where(sq > 0.0, jax.lax.rsqrt(jnp.where(sq > 0.0, sq, 1.0)), 0.0)  # (T, 1)

    def term(a, t):
        diff = a * inv - t
        return jnp.abs(diff) if metric == "l1" else diff * diff

    total = term(p2, t0_ref[...]) + rowsum(term(zp, tz_ref[...]))
    total = total + rowsum(term(zinv, tzi_ref[...]))
    # Second pass: the layers again, each term against its target piece.
    total = layers(lambda acc, a, k: acc + rowsum(term(a, tn_refs[k][...])), total)
    out_ref[...] = total


def _targets(target: jax.Array, cfg: OccNetConfig, q_pad: int) -> list:
    """The (Q, D) target split into the kernel's pieces, padded to q_pad points: t0 (Qp, 1),
    tz and tzi (Qp, c), then one (Qp, d) per decoder layer."""
    c, d, n = cfg.latent_dim, cfg.decoder_hidden, cfg.n_decoder_blocks
    t = jnp.pad(target, ((0, q_pad - target.shape[0]), (0, 0)))
    base = 1 + 2 * c
    return [t[:, 0:1], t[:, 1 : 1 + c], t[:, 1 + c : base]] + [
        t[:, base + k * d : base + (k + 1) * d] for k in range(n + 1)]


def point_sums(params: dict, cfg: OccNetConfig, latent: Latent, T_batch: jax.Array,
               query_pts_q: jax.Array, target: jax.Array, metric: str = "l1",
               precision: str = "float32", tile: int = DEFAULT_TILE,
               interpret: bool = False) -> jax.Array:
    """(B, Q) per-point sums of the distance terms of B poses (the energy before its mean)."""
    folded = fused_energy._fold(params, cfg, latent, "float32")  # bf16: cast in the kernel
    n_q = query_pts_q.shape[0]
    q_pad = math.ceil(n_q / tile) * tile
    p = jax.vmap(lambda T: fused_energy.network_points(cfg, latent, T, query_pts_q))(T_batch)
    p = jnp.pad(p, ((0, 0), (0, q_pad - n_q), (0, 0)))  # (B, Qp, 3)
    coords = [p[..., i : i + 1] for i in range(3)]  # (B, Qp, 1) each
    rows = [folded.z_t[i][None, :] for i in range(3)]  # (1, c) each
    a_rows = [folded.A_t[i][None, :] for i in range(3)]  # (1, d) each
    consts = [*rows, folded.z_inv[None, :], folded.w_p2[None, :], *a_rows, folded.b_in[None, :]]
    for W0_t, b0, W1_t, b1 in folded.blocks:
        consts += [W0_t, b0[None, :], W1_t, b1[None, :]]
    targets = _targets(target, cfg, q_pad)
    n_b = T_batch.shape[0]

    def whole(a):
        return pl.BlockSpec(a.shape, lambda i, j: (0, 0))

    def per_point(a):  # target pieces: the tile's points, every column
        return pl.BlockSpec((tile, a.shape[1]), lambda i, j: (j, 0))

    point_spec = pl.BlockSpec((None, tile, 1), lambda i, j: (i, j, 0))
    kernel = functools.partial(_kernel, n_blocks=cfg.n_decoder_blocks, metric=metric,
                               bf16=precision == "bf16")
    out = pl.pallas_call(
        kernel,
        out_shape=jax.ShapeDtypeStruct((n_b, q_pad, 1), p.dtype),
        grid=(n_b, q_pad // tile),
        in_specs=[point_spec] * 3 + [whole(a) for a in consts] + [per_point(a) for a in targets],
        out_specs=point_spec,
        interpret=interpret,
    )(*coords, *consts, *targets)
    return out[:, :n_q, 0]


def pallas_pose_energies(params: dict, cfg: OccNetConfig, latent: Latent, T_batch: jax.Array,
                         query_pts_q: jax.Array, target: jax.Array, metric: str = "l1",
                         layers: str = "all", precision: str = "float32", tile: int = DEFAULT_TILE,
                         interpret: bool = False) -> jax.Array:
    """Energies (B,) of B poses (B, 4, 4), as `fields.batched_pose_energy` (layers "all").

    Raises:
      ValueError: layers other than "all", an unknown metric or precision, or inconsistent
        shapes (as `fields.check_energy_args`).
    """
    if layers != "all":
        raise ValueError(f"the Pallas energy computes layers='all' only, got {layers!r}; use "
                         "fused_energy for 'first' or 'last'.")
    if metric not in fields.METRICS:
        raise ValueError(f"metric must be one of {fields.METRICS}, got {metric!r}.")
    if precision not in fused_energy.PRECISIONS:
        raise ValueError(f"precision must be one of {fused_energy.PRECISIONS}, got "
                         f"{precision!r}.")
    fields.check_energy_args(cfg, T_batch[0], query_pts_q, target, layers)
    n_q, dim = target.shape
    scale = 1.0 / (n_q * dim) if metric == "l1" else 1.0 / n_q

    @jax.custom_vjp
    def energies(params, latent, T_batch):
        sums = point_sums(params, cfg, latent, T_batch, query_pts_q, target, metric, precision,
                          tile, interpret)
        return jnp.sum(sums, axis=1) * scale

    def xla(params, latent, T_batch):  # the backward pass's forward: fused_energy, in XLA
        return jax.vmap(lambda T: fused_energy.fused_pose_energy(
            params, cfg, latent, T, query_pts_q, target, metric, layers, precision))(T_batch)

    def fwd(params, latent, T_batch):
        return energies(params, latent, T_batch), (params, latent, T_batch)

    def bwd(res, g):
        return jax.vjp(xla, *res)[1](g)

    energies.defvjp(fwd, bwd)
    return energies(params, latent, T_batch)
