"""The pose energy and its pose gradient as Pallas kernels: a tile of query points per program.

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

Gradients: `_grad_kernel` returns each point's gradient beside its sum, computed in forward
mode (the three coordinates' derivatives carried through the layers, so nothing is stored for a
backward sweep; 4 x the block FLOPs of the second pass). `pallas_pose_energies` has a custom VJP
that uses it whenever only the poses are differentiated (the pose optimiser), so one launch per
iteration gives energies and gradients; differentiating the network or the latent falls back to
the XLA fused backward pass. `interpret=True` runs the kernels on any backend (the CPU tests
compare them with `fields.pose_energy` and its gradient); on a GPU they lower through Triton.
Measured on an H200 (`python -m experiments.bench_pose_opt --variants fused,pallas`; BENCHMARKS.md,
session 12): in float32 each d x d weight, staged whole, exceeded the shared memory (any tile);
in bf16 the energy kernel ran 4.6 times slower than `fused_energy`'s. Since then the weights
enter in the precision's dtype and each product loads its weight in slices of at most
WEIGHT_SLICE_BYTES; with every block unrolled that kernel did not finish compiling in 136 s on
an H100 (session 18), so the decoder blocks are a `fori_loop` over stacked weights (one
block's code in the program, not five). That form compiled in seconds on an H200 (session 19)
but asked for more shared memory than the 232,448 bytes available: in bf16 542,720 bytes at
tiles 16 and 32, 854,016 at 64, 804,864 at 128; in float32 1,116,160. That is 8-12 buffers of
one 64-KB weight slice plus 18-66 KB, as if Triton's software pipelining (three stages by
default) kept several copies of each loop iteration's weight loads in flight. So the loops
now run unpipelined by default (`num_stages` 1, `EnergyConfig.pallas_stages`) and load
32-KB slices; not yet measured on a GPU.
Metric "l1" or "l2", layers "all" only (the paper's and the default).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pl_triton

from ndfjax import fields, fused_energy
from ndfjax.occnet import Latent, OccNetConfig

DEFAULT_TILE = 64  # query points per program
# The most bytes of one decoder weight a matmul loads at a time: each d x d product is split
# along its inner dimension into power-of-two slices of at most this size (`_k_parts`). Session
# 12 (H200, BENCHMARKS.md): a whole 256 x 256 float32 weight (262,144 bytes) exceeded the
# 232,448 bytes of shared memory Triton may use, at every tile size; session 19: 64-KB slices
# in a pipelined loop did too (8-12 slices' worth). One definition: EnergyConfig's.
WEIGHT_SLICE_BYTES = fused_energy.EnergyConfig.pallas_slice_bytes
NUM_STAGES = fused_energy.EnergyConfig.pallas_stages  # Triton pipelining depth (1: none)


def _unpack(refs):
    """The kernel's inputs: the point coordinates and constants as values, the four stacked
    block refs (W0 (n, d, d), b0 (n, 1, d), W1, b1) and the target refs (t0, tz, tzi, and tn
    (n + 1, T, d), one piece per decoder layer)."""
    vals = tuple(r[...] for r in refs[:12])
    return vals, tuple(refs[12:16]), tuple(refs[16:20])


def _k_parts(d_in: int, d_out: int, itemsize: int, slice_bytes: int) -> int:
    """Power-of-two number of slices of a (d_in, d_out) weight along d_in, each at most
    `slice_bytes` where d_in allows (a slice keeps at least one row)."""
    parts = 1
    while d_in // parts * d_out * itemsize > slice_bytes and d_in % (2 * parts) == 0:
        parts *= 2
    return parts


def _dot_fn(bf16, k_parts):
    """a (T, d_in) @ w_ref[k] (block k's (d_in, d_out) weight, k traced), summed over
    `k_parts` slices of d_in (the activation split with lax.split, the weight read a slice at
    a time); bf16: the weights are bf16 already (`_launch`), the activation is cast, the
    products accumulate in float32."""
    def dot(a, w_ref, k):
        if bf16:
            a = a.astype(jnp.bfloat16)
        out_type = jnp.float32 if bf16 else None
        if k_parts == 1:
            return jnp.dot(a, w_ref[k], preferred_element_type=out_type)
        kc = w_ref.shape[1] // k_parts
        out = None
        for j, a_j in enumerate(jnp.split(a, k_parts, axis=1)):
            term = jnp.dot(a_j, w_ref[k, j * kc:(j + 1) * kc, :], preferred_element_type=out_type)
            out = term if out is None else out + term
        return out
    return dot


def _rowsum(a):
    return jnp.sum(a, axis=1, keepdims=True)  # (T, 1)


def _block(net, blocks, k, dot):
    """Residual block k (traced): (the new activation, the ReLU masks of its input and hidden
    layer)."""
    w0, b0, w1, b1 = blocks
    mask_n = net > 0.0
    h = dot(jnp.where(mask_n, net, 0.0), w0, k) + b0[k]
    mask_h = h > 0.0
    return net + dot(jnp.where(mask_h, h, 0.0), w1, k) + b1[k], mask_n, mask_h


def _inv_norm(p2, zp, zinv, net0, blocks, n_blocks, dot):
    """First pass over the decoder: 1 / |descriptor| per point (T, 1), 0 for a zero one."""
    sq = p2 * p2 + _rowsum(zp * zp) + jnp.sum(zinv * zinv) + _rowsum(net0 * net0)

    def layer(k, carry):
        net, sq = carry
        net = _block(net, blocks, k, dot)[0]
        return net, sq + _rowsum(net * net)

    sq = jax.lax.fori_loop(0, n_blocks, layer, (net0, sq))[1]
    return jnp.where(sq > 0.0, jax.lax.rsqrt(jnp.where(sq > 0.0, sq, 1.0)), 0.0)


def _first_layer(x, y, z, zx, zy, zz, wp2, ax, ay, az, b_in):
    p2 = x * x + y * y + z * z  # (T, 1)
    zp = x * zx + y * zy + z * zz  # (T, c)
    net0 = p2 * wp2 + x * ax + y * ay + z * az + b_in  # (T, d): fc_in, folded
    return p2, zp, net0


def _term_fns(metric):
    """(phi, phi') of one descriptor entry's distance term, of e = a / |a| - t."""
    if metric == "l1":
        return jnp.abs, jnp.sign
    return (lambda e: e * e), (lambda e: 2.0 * e)


def _kernel(*refs, n_blocks, metric, bf16, k_parts):
    """One tile. refs: x, y, z (T, 1); z rows zx, zy, zz (1, c); z_inv (1, c); w_p2 (1, d); A
    rows ax, ay, az (1, d); b_in (1, d); the blocks stacked, W0 (n, d, d), b0 (n, 1, d), W1, b1;
    targets t0 (T, 1), tz, tzi (T, c), tn (n + 1, T, d); then the output (T, 1) of per-point
    sums. Every block dimension is a power of two or the array's own (what the Triton lowering
    needs). The decoder blocks are a loop (`fori_loop`, an scf.for in Triton), not unrolled:
    session 18's unrolled kernels did not finish compiling in minutes on an H100."""
    vals, blocks, (t0_ref, tz_ref, tzi_ref, tn_ref) = _unpack(refs)
    x, y, z, zx, zy, zz, zinv, wp2, ax, ay, az, b_in = vals
    out_ref = refs[-1]
    dot = _dot_fn(bf16, k_parts)
    phi = _term_fns(metric)[0]
    p2, zp, net = _first_layer(x, y, z, zx, zy, zz, wp2, ax, ay, az, b_in)
    inv = _inv_norm(p2, zp, zinv, net, blocks, n_blocks, dot)  # first pass: the norm
    # Second pass: the layers again, each term against its target piece.
    total = phi(p2 * inv - t0_ref[...]) + _rowsum(phi(zp * inv - tz_ref[...]))
    total = total + _rowsum(phi(zinv * inv - tzi_ref[...]))
    total = total + _rowsum(phi(net * inv - tn_ref[0]))

    def layer(k, carry):
        net, total = carry
        net = _block(net, blocks, k, dot)[0]
        return net, total + _rowsum(phi(net * inv - tn_ref[k + 1]))

    out_ref[...] = jax.lax.fori_loop(0, n_blocks, layer, (net, total))[1]


def _grad_kernel(*refs, n_blocks, metric, bf16, k_parts):
    """One tile's per-point sums S and their gradients dS/dx, dS/dy, dS/dz, in two passes.

    The first pass is the norm. The second carries, beside each layer's activation a, its
    forward-mode derivatives along the three coordinates (so nothing is stored for a backward
    sweep) and accumulates, with w = phi'(a / |a| - t): u = sum w a, G = sum w da and H = sum
    a da. Since d(1/|a|)/da = -a / |a|^3, dS/dp = G / |a| - u H / |a|^3. The tangents cost
    three more products per matmul: 4 d x d products per layer and point instead of 1.
    Inputs as `_kernel`; outputs four (T, 1) refs: S, dS/dx, dS/dy, dS/dz.
    """
    vals, blocks, (t0_ref, tz_ref, tzi_ref, tn_ref) = _unpack(refs)
    x, y, z, zx, zy, zz, zinv, wp2, ax, ay, az, b_in = vals
    s_ref, gx_ref, gy_ref, gz_ref = refs[-4:]
    dot = _dot_fn(bf16, k_parts)
    phi, dphi = _term_fns(metric)
    p2, zp, net = _first_layer(x, y, z, zx, zy, zz, wp2, ax, ay, az, b_in)
    inv = _inv_norm(p2, zp, zinv, net, blocks, n_blocks, dot)
    coords, zrows = (x, y, z), (zx, zy, zz)
    e = p2 * inv - t0_ref[...]  # p2's derivative along coordinate i is 2 p_i
    total, w = phi(e), dphi(e)
    u = w * p2
    G = tuple(w * 2.0 * c for c in coords)
    H = tuple(p2 * 2.0 * c for c in coords)
    e = zp * inv - tz_ref[...]  # z p's derivative along coordinate i is z's row i
    total, w = total + _rowsum(phi(e)), dphi(e)
    u = u + _rowsum(w * zp)
    G = tuple(g + _rowsum(w * r) for g, r in zip(G, zrows, strict=True))
    H = tuple(h + _rowsum(zp * r) for h, r in zip(H, zrows, strict=True))
    e = zinv * inv - tzi_ref[...]  # independent of the point: only in the norm's term u
    total, u = total + _rowsum(phi(e)), u + _rowsum(dphi(e) * zinv)
    tans = tuple(2.0 * c * wp2 + a for c, a in zip(coords, (ax, ay, az), strict=True))

    def visit(total, u, G, H, net, tans, t):
        e = net * inv - t
        w = dphi(e)
        return (total + _rowsum(phi(e)), u + _rowsum(w * net),
                tuple(g + _rowsum(w * t) for g, t in zip(G, tans, strict=True)),
                tuple(h + _rowsum(net * t) for h, t in zip(H, tans, strict=True)))

    def layer(k, carry):
        net, tans, total, u, G, H = carry
        net, mask_n, mask_h = _block(net, blocks, k, dot)
        w0, _, w1, _ = blocks
        tans = tuple(t + dot(jnp.where(mask_h, dot(jnp.where(mask_n, t, 0.0), w0, k), 0.0),
                             w1, k) for t in tans)
        return (net, tans, *visit(total, u, G, H, net, tans, tn_ref[k + 1]))

    carry = (net, tans, *visit(total, u, G, H, net, tans, tn_ref[0]))
    _, _, total, u, G, H = jax.lax.fori_loop(0, n_blocks, layer, carry)
    inv3_u = inv * inv * inv * u
    s_ref[...] = total
    for out, g, h in zip((gx_ref, gy_ref, gz_ref), G, H, strict=True):
        out[...] = inv * g - inv3_u * h


def _targets(target: jax.Array, cfg: OccNetConfig, q_pad: int) -> list:
    """The (Q, D) target split into the kernel's pieces, padded to q_pad points: t0 (Qp, 1),
    tz and tzi (Qp, c), then tn (n + 1, Qp, d), one piece per decoder layer."""
    c, d, n = cfg.latent_dim, cfg.decoder_hidden, cfg.n_decoder_blocks
    t = jnp.pad(target, ((0, q_pad - target.shape[0]), (0, 0)))
    base = 1 + 2 * c
    tn = jnp.stack([t[:, base + k * d : base + (k + 1) * d] for k in range(n + 1)])
    return [t[:, 0:1], t[:, 1 : 1 + c], t[:, 1 + c : base], tn]


def _launch(kernel, n_out, params, cfg, latent, T_batch, query_pts_q, target, metric,
            precision, tile, interpret, slice_bytes, num_stages):
    """Runs `kernel` over (pose, tile) programs; returns its n_out (B, Q) per-point outputs.
    The decoder weights enter in the precision's dtype (bf16: cast here, not in the kernel);
    num_stages is Triton's pipelining depth (ignored when interpreted)."""
    folded = fused_energy._fold(params, cfg, latent, precision)
    d = cfg.decoder_hidden
    w_dtype = jnp.bfloat16 if precision == "bf16" else folded.w_p2.dtype
    # A network without blocks still passes one (zero) block: the kernels' loop runs 0 times.
    blocks = folded.blocks or ((jnp.zeros((d, d), w_dtype), jnp.zeros(d, folded.b_in.dtype)) * 2,)
    W0, b0, W1, b1 = (jnp.stack(a) for a in zip(*blocks, strict=True))
    k_parts = _k_parts(*W0.shape[1:], W0.dtype.itemsize, slice_bytes)
    n_q = query_pts_q.shape[0]
    q_pad = math.ceil(n_q / tile) * tile
    p = jax.vmap(lambda T: fused_energy.network_points(cfg, latent, T, query_pts_q))(T_batch)
    p = jnp.pad(p, ((0, 0), (0, q_pad - n_q), (0, 0)))  # (B, Qp, 3)
    coords = [p[..., i : i + 1] for i in range(3)]  # (B, Qp, 1) each
    rows = [folded.z_t[i][None, :] for i in range(3)]  # (1, c) each
    a_rows = [folded.A_t[i][None, :] for i in range(3)]  # (1, d) each
    consts = [*rows, folded.z_inv[None, :], folded.w_p2[None, :], *a_rows, folded.b_in[None, :]]
    consts += [W0, b0[:, None, :], W1, b1[:, None, :]]  # (n, d, d), (n, 1, d), ...
    targets = _targets(target, cfg, q_pad)
    n_b = T_batch.shape[0]

    def whole(a):
        return pl.BlockSpec(a.shape, lambda i, j: (0,) * a.ndim)

    def per_point(a):  # target pieces: the tile's points, every column (and layer)
        if a.ndim == 3:
            return pl.BlockSpec((a.shape[0], tile, a.shape[2]), lambda i, j: (0, j, 0))
        return pl.BlockSpec((tile, a.shape[1]), lambda i, j: (j, 0))

    point_spec = pl.BlockSpec((None, tile, 1), lambda i, j: (i, j, 0))
    out = pl.pallas_call(
        functools.partial(kernel, n_blocks=cfg.n_decoder_blocks, metric=metric,
                          bf16=precision == "bf16", k_parts=k_parts),
        out_shape=[jax.ShapeDtypeStruct((n_b, q_pad, 1), p.dtype)] * n_out,
        grid=(n_b, q_pad // tile),
        in_specs=[point_spec] * 3 + [whole(a) for a in consts] + [per_point(a) for a in targets],
        out_specs=[point_spec] * n_out,
        interpret=interpret,
        compiler_params=None if interpret else pl_triton.CompilerParams(num_stages=num_stages),
    )(*coords, *consts, *targets)
    return [o[:, :n_q, 0] for o in out]


def point_sums(params: dict, cfg: OccNetConfig, latent: Latent, T_batch: jax.Array,
               query_pts_q: jax.Array, target: jax.Array, metric: str = "l1",
               precision: str = "float32", tile: int = DEFAULT_TILE,
               interpret: bool = False, weight_slice_bytes: int = WEIGHT_SLICE_BYTES,
               num_stages: int = NUM_STAGES) -> jax.Array:
    """(B, Q) per-point sums of the distance terms of B poses (the energy before its mean)."""
    return _launch(_kernel, 1, params, cfg, latent, T_batch, query_pts_q, target, metric,
                   precision, tile, interpret, weight_slice_bytes, num_stages)[0]


def point_sums_and_grads(params: dict, cfg: OccNetConfig, latent: Latent, T_batch: jax.Array,
                         query_pts_q: jax.Array, target: jax.Array, metric: str = "l1",
                         precision: str = "float32", tile: int = DEFAULT_TILE,
                         interpret: bool = False, weight_slice_bytes: int = WEIGHT_SLICE_BYTES,
                         num_stages: int = NUM_STAGES) -> tuple[jax.Array, jax.Array]:
    """(B, Q) per-point sums, and (B, Q, 3) their gradients with respect to the points in the
    network's frame (`fused_energy.network_points`), from one launch of `_grad_kernel`."""
    s, gx, gy, gz = _launch(_grad_kernel, 4, params, cfg, latent, T_batch, query_pts_q, target,
                            metric, precision, tile, interpret, weight_slice_bytes, num_stages)
    return s, jnp.stack([gx, gy, gz], axis=-1)


def pallas_pose_energies(params: dict, cfg: OccNetConfig, latent: Latent, T_batch: jax.Array,
                         query_pts_q: jax.Array, target: jax.Array, metric: str = "l1",
                         layers: str = "all", precision: str = "float32", tile: int = DEFAULT_TILE,
                         interpret: bool = False, num_stages: int = NUM_STAGES,
                         weight_slice_bytes: int = WEIGHT_SLICE_BYTES) -> jax.Array:
    """Energies (B,) of B poses (B, 4, 4), as `fields.batched_pose_energy` (layers "all").

    Differentiable: where only the poses are differentiated (the pose optimiser: the network
    and the latent are constants), the forward pass of a gradient is `_grad_kernel`, which
    returns each point's gradient beside its sum, and the backward pass only chains those
    through the posing of the query points. Where the network's parameters or the latent are
    differentiated too, both passes are the XLA fused ones (`fused_energy`).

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
    args = (query_pts_q, target, metric, precision, tile, interpret, weight_slice_bytes,
            num_stages)

    @jax.custom_vjp
    def energies(params, latent, T_batch):
        return jnp.sum(point_sums(params, cfg, latent, T_batch, *args), axis=1) * scale

    def xla(params, latent, T_batch):  # the general backward pass: fused_energy, in XLA
        return jax.vmap(lambda T: fused_energy.fused_pose_energy(
            params, cfg, latent, T, query_pts_q, target, metric, layers, precision))(T_batch)

    def fwd(params, latent, T_batch):
        leaves = jax.tree.leaves((params, latent))
        params, latent, T_batch = jax.tree.map(lambda a: a.value, (params, latent, T_batch))
        if any(a.perturbed for a in leaves):
            return energies(params, latent, T_batch), (params, latent, T_batch, None)
        sums, grads = point_sums_and_grads(params, cfg, latent, T_batch, *args)
        return jnp.sum(sums, axis=1) * scale, (params, latent, T_batch, grads)

    def bwd(res, g):
        params, latent, T_batch, grads = res
        if grads is None:
            return jax.vjp(xla, params, latent, T_batch)[1](g)
        posed = jax.vmap(lambda T: fused_energy.network_points(cfg, latent, T, query_pts_q))
        g_T = jax.vjp(posed, T_batch)[1]((g * scale)[:, None, None] * grads)[0]
        zeros = jax.tree.map(jnp.zeros_like, (params, latent))
        return (*zeros, g_T)

    energies.defvjp(fwd, bwd, symbolic_zeros=True)
    return energies(params, latent, T_batch)
