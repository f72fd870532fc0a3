"""Benchmark of multi-start pose optimisation through the descriptor field.

    python -m experiments.bench_pose_opt [--json PATH] [--md PATH] [--quick]
        [--precision default,highest] [--variants reference,fused,fused-bf16]
        [--reference-json TORCH.jsonl] [--time-budget-s S] [--starts 10,1000] [--no-pruned]
        [--n-iters N] [--n-query Q] [--energy-poses B] [--point-chunk C] [--no-cost-analysis]

At the default network size (OccNetConfig()), a 1500-point cloud, 500 query points and 500 Adam
iterations, times one full jitted optimisation (encoding the cloud once, then the multi-start
solve; after compilation, median of a few runs) for M in {10, 100, 1000} starts, plus pruned
variants (many starts for a few iterations, then the best few for the rest), and the energy of
4096 poses (batched_pose_energy). Each solve also reports its quality: the best final energy and
the best pose's error to the true pose, so a speed trick that finds worse poses shows.

Energy variants (`--variants`, `fused_energy.EnergyConfig`): "reference" (fields.pose_energy),
"fused" (fused_energy, float32) and "fused-bf16" (bf16 matmuls, float32 accumulation); every row
names its variant, so the three stand side by side. `--reference-json` takes the JSON lines of
the original PyTorch loop (`bench_ndf_robot.py`, see the shared anchor's USE.md) measured in the
same GPU call and puts its seconds beside the matching rows.

Rooflines: each row gives its FLOP/s and bytes/s as fractions of the card's peaks (`ROOFLINES`,
keyed by `jax.Device.device_kind`; an unknown device gets no fractions). FLOPs are counted
analytically (`fused_energy.flops_per_point`: the matmuls, 2 per multiply-add; a value-and-gradient
step counts twice the forward, since the backward's input-gradient products have the forward's
shapes and no weight gradient is formed, and for "pallas" what its gradient kernel computes, five
times the blocks: `fused_energy.value_and_grad_flops_per_point`; remat's recomputation is not
counted, it is overhead, not work). Bytes are XLA's own estimate
(`compiled.cost_analysis()["bytes accessed"]`: operand and result bytes of every HLO op,
cache-unaware) of one unchunked call: the energy call, or one value-and-gradient step of all
starts times the iterations for a solve. The peak that applies is bf16 for "fused-bf16", TF32
for float32 at JAX's "default" matmul precision on a GPU and full float32 at "highest". Where
both fractions exist, a row also says which resource bounds it at the peaks (`bound`: the larger
of flops / peak FLOP/s and bytes / peak bytes/s, that time being `roofline_s`), a first profile
of what limits it.

The problem: an L-shaped cloud (no symmetry) P, query points at a pose T0 near it, target =
pose_descriptor(P, T0); the cloud is then moved by a random rigid A and the optimiser must find
A @ T0. The network is randomly initialised with its last encoder layer rescaled so the latent
has O(1) norm (at the plain init |z| ~ 1e-4 and the field is almost blind to rotation; see
tests/test_pose_opt.py); its energy landscape is not a trained network's, but the cost per
iteration is exactly the trained network's.

Rows run in order of importance (the energy, 10 starts, 1000 starts, 100 starts, pruned) and the
JSON is rewritten after every row, so a run cut short by `--time-budget-s` (rows not started in
time are recorded as skipped) or by a timeout keeps what it measured.
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import gzip
import json
import os
import re
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from ndfjax import fields, fused_energy, occnet, pose_opt, se3
from ndfjax.fused_energy import EnergyConfig

# Issue 19's targets on the H100, seconds.
TARGETS_S = {"energy 4096": 0.008, "starts 10": 0.15, "starts 1000": 4.0}
# Peak rates of the cards, from NVIDIA's datasheets (dense tensor-core FLOP/s, no sparsity;
# HBM bytes/s). H100 SXM5 and H200 share the compute peaks; the H200's memory is faster.
ROOFLINES = {
    "NVIDIA H100 80GB HBM3": dict(bf16=989e12, tf32=495e12, fp32=67e12, hbm=3.35e12),
    "NVIDIA H200": dict(bf16=989e12, tf32=495e12, fp32=67e12, hbm=4.8e12),
}
VARIANTS = fused_energy.VARIANTS


@dataclasses.dataclass(frozen=True)
class BenchConfig:
    """Benchmark settings.

    Attributes:
      net: network sizes.
      n_points: cloud size (1500 during pose optimisation, as in the reference).
      n_query: query points (500, as in the reference).
      n_iters: Adam iterations per solve.
      starts: the M values timed without pruning.
      pruned: (n_starts, prune_to, prune_after) variants.
      n_energy_poses: batch size of the batched energy timing.
      repeats: timed runs per row (after one compile+warm-up run); the median is reported.
      precisions: jax.default_matmul_precision values to measure ("fused-bf16" runs under the
        first only: its matmuls are bf16 whatever the setting).
      variants: energy implementations, keys of VARIANTS.
      point_chunk: EnergyConfig.point_chunk of the fused variants (None: unchunked).
      pallas_tile: query points per kernel program of the pallas variants (None: the default).
      pallas_stages, pallas_slice_bytes: EnergyConfig's fields of the same names for the pallas
        variants (None: EnergyConfig's defaults).
      lr: Adam learning rate.
      time_budget_s: rows not started within this many seconds are recorded as skipped.
      cost_analysis: also compile each row's unchunked step for XLA's byte (and FLOP) counts.
      profile_dir: if set, one more call of each energy row and 10-start solve runs under
        `jax.profiler.trace` into this folder, and the row gets a summary of its kernels
        (`summarize_trace`: device time, the matmul kernels' share, the top kernels).
    """

    net: occnet.OccNetConfig = dataclasses.field(default_factory=occnet.OccNetConfig)
    n_points: int = 1500
    n_query: int = 500
    n_iters: int = 500
    starts: tuple[int, ...] = (10, 1000, 100)
    pruned: tuple[tuple[int, int, int], ...] = ((1000, 10, 25), (1000, 10, 50), (100, 10, 50))
    n_energy_poses: int = 4096
    repeats: int = 3
    precisions: tuple[str, ...] = ("default", "highest")
    variants: tuple[str, ...] = ("reference", "fused", "fused-bf16")
    point_chunk: int | None = None
    pallas_tile: int | None = None
    pallas_stages: int | None = None
    pallas_slice_bytes: int | None = None
    lr: float = 1e-2
    time_budget_s: float | None = None
    cost_analysis: bool = True
    profile_dir: str | None = None

    def __post_init__(self):
        unknown = [v for v in self.variants if v not in VARIANTS]
        if unknown:
            raise ValueError(f"unknown variants {unknown}; choose from {sorted(VARIANTS)}.")

    @classmethod
    def quick(cls) -> BenchConfig:
        """A tiny configuration for a CPU smoke test."""
        return cls(
            net=occnet.OccNetConfig.tiny(),
            n_points=200,
            n_query=30,
            n_iters=20,
            starts=(4, 16),
            pruned=((16, 4, 5),),
            n_energy_poses=64,
            repeats=2,
            precisions=("default",),
        )


def energy_config(variant: str, point_chunk: int | None = None,
                  pallas_tile: int | None = None, pallas_stages: int | None = None,
                  pallas_slice_bytes: int | None = None) -> EnergyConfig:
    """The EnergyConfig of a variant; point_chunk applies to the fused ones, pallas_tile (as
    EnergyConfig.point_chunk), pallas_stages and pallas_slice_bytes to the pallas ones."""
    cfg = VARIANTS[variant]
    if cfg.impl == "reference":
        return cfg
    if cfg.impl == "fused":
        return dataclasses.replace(cfg, point_chunk=point_chunk)
    kernel = {k: v for k, v in (("pallas_stages", pallas_stages),
                                ("pallas_slice_bytes", pallas_slice_bytes)) if v is not None}
    return dataclasses.replace(cfg, point_chunk=pallas_tile, **kernel)


def _energy(variant: str, cfg: BenchConfig) -> EnergyConfig:
    return energy_config(variant, cfg.point_chunk, cfg.pallas_tile, cfg.pallas_stages,
                         cfg.pallas_slice_bytes)


def peak_flops(device_kind: str, variant: str, precision: str, platform: str) -> float | None:
    """The roofline FLOP/s that applies to a row, or None (unknown device, or not a GPU)."""
    roof = ROOFLINES.get(device_kind)
    if roof is None or platform != "gpu":
        return None
    if VARIANTS[variant].precision == "bf16":
        return roof["bf16"]
    return roof["fp32"] if precision in ("highest", "float32") else roof["tf32"]


def roofline_fractions(row: dict, device_kind: str, platform: str) -> dict:
    """FLOP/s and bytes/s of a timed row (from flops / xla_bytes), and as fractions of the
    card's peaks where the card is known (flop_frac, bytes_frac)."""
    out = {}
    secs = row.get("seconds")
    if not secs:
        return out
    if row.get("flops"):
        out["flop_per_s"] = row["flops"] / secs
        peak = peak_flops(device_kind, row["variant"], row["precision"], platform)
        if peak:
            out["flop_frac"] = out["flop_per_s"] / peak
    if row.get("xla_bytes"):
        out["bytes_per_s"] = row["xla_bytes"] / secs
        roof = ROOFLINES.get(device_kind)
        if roof and platform == "gpu":
            out["bytes_frac"] = out["bytes_per_s"] / roof["hbm"]
    if "flop_frac" in out and "bytes_frac" in out:
        # Roofline time of each resource at its peak; the larger one bounds the row.
        t_flop, t_mem = out["flop_frac"] * secs, out["bytes_frac"] * secs
        out["roofline_s"] = max(t_flop, t_mem)
        out["bound"] = "memory" if t_mem > t_flop else "compute"
    return out


def solve_flops(net: occnet.OccNetConfig, impl: str, n_query: int, n_iters: int, n_starts: int,
                prune_to: int | None = None, prune_after: int | None = None) -> float:
    """Analytic FLOPs of one solve: value-and-gradient steps
    (`fused_energy.value_and_grad_flops_per_point`) and energy calls."""
    per_point = fused_energy.flops_per_point(net, impl)
    per_step = fused_energy.value_and_grad_flops_per_point(net, impl)
    if prune_to is None:
        steps, evals = n_starts * n_iters, n_starts
    else:
        steps = n_starts * prune_after + prune_to * (n_iters - prune_after)
        evals = n_starts + prune_to
    return float(n_query * (per_step * steps + per_point * evals))


def read_reference_rows(path: str | None) -> list[dict]:
    """The JSON lines of bench_ndf_robot.py (the PyTorch loop), as rows; [] without a file."""
    if not path:
        return []
    if not os.path.isfile(path):
        print(f"reference file {path} not found: no PyTorch rows")
        return []
    rows = []
    with open(path) as f:
        for line in f:
            line = line.strip()
            if not line.startswith("{"):
                continue
            try:
                r = json.loads(line)
            except json.JSONDecodeError:
                continue
            if "n_inits" in r:
                rows.append(dict(kind="reference_pytorch", **r))
    return rows


def _l_shape(rng: np.random.Generator, n: int, size_m: float = 0.12) -> np.ndarray:
    """(n, 3) points filling an L-shaped block about size_m across."""
    s = size_m / 0.12
    a = rng.uniform([0, 0, 0], [0.12 * s, 0.04 * s, 0.03 * s], (n // 2, 3))
    b = rng.uniform([0, 0.04 * s, 0], [0.04 * s, 0.12 * s, 0.03 * s], (n - n // 2, 3))
    return np.concatenate([a, b]).astype(np.float32)


def problem(net: occnet.OccNetConfig, n_points: int, n_query: int, seed: int = 0):
    """Network params, moved cloud, query points, target, true pose."""
    rng = np.random.default_rng(seed)
    params = jax.jit(occnet.init, static_argnums=1)(jax.random.key(seed), net)
    cloud_obj = jnp.asarray(_l_shape(rng, n_points))
    encode = jax.jit(lambda p, c: occnet.encode(p, net, c))
    z = encode(params, cloud_obj).z
    gain = 1.0 / float(jnp.mean(jnp.linalg.norm(z, axis=1)))
    params["encoder"]["fc_c"]["W"] = params["encoder"]["fc_c"]["W"] * gain
    query_pts_q = jnp.asarray(rng.uniform(-0.05, 0.05, (n_query, 3)), jnp.float32)
    key_T0, key_A = jax.random.split(jax.random.key(seed + 1))
    T_obj_q = se3.make_T(se3.random_rotation(key_T0), jnp.array([0.06, 0.02, 0.05]))
    latent_obj = encode(params, cloud_obj)
    target = jax.jit(lambda p, lat, T, q: fields.pose_descriptor(p, net, lat, T, q))(
        params, latent_obj, T_obj_q, query_pts_q)
    T_world_obj = se3.make_T(se3.random_rotation(key_A), jnp.array([0.1, -0.2, 0.15]))
    cloud_world = se3.transform_points(T_world_obj, cloud_obj)
    return params, cloud_world, query_pts_q, target, T_world_obj @ T_obj_q


def random_poses(center: jax.Array, n: int, seed: int = 99) -> jax.Array:
    """(n, 4, 4) random rotations, translations ~5 cm around center."""
    key_R, key_t = jax.random.split(jax.random.key(seed))
    R = jax.vmap(se3.random_rotation)(jax.random.split(key_R, n))
    t = center + 0.05 * jax.random.normal(key_t, (n, 3))
    return jax.vmap(se3.make_T)(R, t)


def median_time(fn, args_per_run) -> tuple[float, object]:
    """Median wall time of fn over args_per_run[1:], after a compile + warm-up on [0]."""
    out = jax.block_until_ready(fn(*args_per_run[0]))
    times = []
    for args in args_per_run[1:]:
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def xla_cost(jitted, *args) -> dict:
    """XLA's flops / bytes accessed of jitted(*args) (compiled once more); {} if unavailable."""
    try:
        ca = jitted.lower(*args).compile().cost_analysis()
    except Exception as e:  # noqa: BLE001 - an estimate only; the timing stands without it
        print(f"  cost analysis failed: {type(e).__name__}: {e}"[:200])
        return {}
    if isinstance(ca, (list, tuple)):
        ca = ca[0] if ca else {}
    out = {}
    if ca and ca.get("flops") is not None:
        out["xla_flops"] = float(ca["flops"])
    if ca and ca.get("bytes accessed") is not None:
        out["xla_bytes"] = float(ca["bytes accessed"])
    return out


_MATMUL_KERNEL = re.compile(r"gemm|xmma|cutlass|cublas|wgmma|matmul|dot", re.IGNORECASE)


def summarize_trace(log_dir: str, top: int = 8) -> dict:
    """Kernel-time summary of the newest `jax.profiler.trace` under log_dir.

    Reads the trace's Chrome-format events (`*.trace.json.gz`); takes the device processes'
    events ("/device:..." process names, their "Stream" threads where there are any; all
    non-Python events where there is no device process, as on the CPU, where nested host events
    are counted more than once) and sums their durations by name.

    Returns:
      {"device_ms": total kernel time, "matmul_frac": share of matmul kernels (names matching
      gemm/xmma/cutlass/cublas/wgmma/matmul/dot), "n_kernels": events, "top": [[name, ms]]},
      or {"error": ...}.
    """
    files = sorted(glob.glob(os.path.join(log_dir, "plugins", "profile", "*", "*.trace.json.gz")))
    if not files:
        return {"error": f"no trace under {log_dir}"}
    with gzip.open(files[-1]) as f:
        events = json.load(f).get("traceEvents", [])
    names = {e["pid"]: e.get("args", {}).get("name", "") for e in events
             if e.get("ph") == "M" and e.get("name") == "process_name"}
    threads = {(e["pid"], e.get("tid")): e.get("args", {}).get("name", "") for e in events
               if e.get("ph") == "M" and e.get("name") == "thread_name"}
    device_pids = {pid for pid, n in names.items() if "/device:" in n}
    # A GPU's kernels lie on its "Stream #n" rows; its "XLA Modules" / "XLA Ops" rows repeat
    # the same time, so only the stream rows are counted where there are any.
    streams = {key for key, n in threads.items() if key[0] in device_pids and
               n.startswith("Stream")}

    def counted(e):
        if not device_pids:
            return not e["name"].startswith("$")
        if streams:
            return (e["pid"], e.get("tid")) in streams
        return e["pid"] in device_pids

    kernels = [e for e in events if e.get("ph") == "X" and "dur" in e and counted(e)]
    by_name: dict[str, float] = {}
    for e in kernels:
        by_name[e["name"]] = by_name.get(e["name"], 0.0) + e["dur"] / 1000.0
    total = sum(by_name.values())
    mm = sum(v for k, v in by_name.items() if _MATMUL_KERNEL.search(k))
    ranked = sorted(by_name.items(), key=lambda kv: -kv[1])[:top]
    return {"device_ms": total, "matmul_frac": mm / total if total else None,
            "n_kernels": len(kernels), "device_processes": sorted(names[p] for p in device_pids),
            "top": [[k[:120], v] for k, v in ranked]}


def _profile(cfg, name: str, fn, args) -> dict:
    """One more call of fn(*args) under the profiler; its summary (or why there is none)."""
    log_dir = os.path.join(cfg.profile_dir, name)
    try:
        with jax.profiler.trace(log_dir):
            jax.block_until_ready(fn(*args))
        return summarize_trace(log_dir)
    except Exception as e:  # noqa: BLE001 - a profile is extra; the timing stands without it
        return {"error": f"{type(e).__name__}: {e}"[:300]}


def _solve_fn(params, net, opt_cfg: pose_opt.PoseOptConfig, energy: EnergyConfig):
    @jax.jit
    def solve(cloud_world, query_pts_q, target, key):
        latent = occnet.encode(params, net, cloud_world)

        def energy_fn(T_world_q):
            return fused_energy.pose_energy(params, net, latent, T_world_q, query_pts_q, target,
                                            energy=energy)

        return pose_opt.optimize_poses(energy_fn, key, latent.center_world, opt_cfg)

    return solve


def _step_cost(params, net, latent, query_pts_q, target, energy: EnergyConfig, n: int) -> dict:
    """XLA cost of one value-and-gradient step of n starts, unchunked (see the module doc)."""
    energy = dataclasses.replace(energy, point_chunk=None) if energy.impl == "fused" else energy
    step = jax.jit(jax.vmap(jax.value_and_grad(
        lambda T: fused_energy.pose_energy(params, net, latent, T, query_pts_q, target,
                                           energy=energy))))
    return xla_cost(step, random_poses(latent.center_world, n))


def _energy_row(cfg, prob, latent, variant, precision) -> dict:
    params, cloud_world, query_pts_q, target, _ = prob
    energy = _energy(variant, cfg)
    B = cfg.n_energy_poses
    T_batch = random_poses(jnp.mean(cloud_world, 0), B)

    @jax.jit
    def energies(latent, T_batch):
        return fused_energy.batched_pose_energy(params, cfg.net, latent, T_batch, query_pts_q,
                                                target, energy=energy)

    secs, _ = median_time(energies, [(latent, T_batch)] * (cfg.repeats + 1))
    row = dict(kind="energy", n_poses=B, seconds=secs,
               flops=float(fused_energy.flops_per_point(cfg.net, energy.impl) * B * cfg.n_query))
    if cfg.profile_dir:
        row["profile"] = _profile(cfg, f"energy-{variant}-{precision}", energies,
                                  (latent, T_batch))
    if cfg.cost_analysis:
        unchunked = dataclasses.replace(energy, point_chunk=None) if energy.impl == "fused" \
            else energy
        row.update(xla_cost(jax.jit(lambda lat, Tb: fused_energy.batched_pose_energy(
            params, cfg.net, lat, Tb, query_pts_q, target, energy=unchunked)), latent, T_batch))
    return row


def _solve_row(cfg, prob, latent, variant, m, prune_to, prune_after) -> dict:
    params, cloud_world, query_pts_q, target, T_true = prob
    energy = _energy(variant, cfg)
    opt_cfg = pose_opt.PoseOptConfig(n_starts=m, n_iters=cfg.n_iters, lr=cfg.lr,
                                     prune_to=prune_to, prune_after=prune_after or 50)
    solve = _solve_fn(params, cfg.net, opt_cfg, energy)
    args = [(cloud_world, query_pts_q, target, jax.random.key(10 + r))
            for r in range(cfg.repeats + 1)]
    secs, res = median_time(solve, args)
    row = dict(
        kind="solve", n_starts=m, prune_to=prune_to, prune_after=prune_after, seconds=secs,
        ms_per_iter=1000 * secs / cfg.n_iters, best_energy=float(res.best_energy),
        best_rot_err_deg=float(np.degrees(se3.geodesic_distance(res.best_T[:3, :3],
                                                                T_true[:3, :3]))),
        best_trans_err_mm=1000 * float(jnp.linalg.norm(res.best_T[:3, 3] - T_true[:3, 3])),
        flops=solve_flops(cfg.net, energy.impl, cfg.n_query, cfg.n_iters, m, prune_to,
                          prune_after),
    )
    if cfg.profile_dir and m == min(cfg.starts) and prune_to is None:
        row["profile"] = _profile(cfg, f"solve{m}-{variant}", solve, args[0])
    if cfg.cost_analysis and prune_to is None:
        step = _step_cost(params, cfg.net, latent, query_pts_q, target, energy, m)
        row.update({k: v * cfg.n_iters for k, v in step.items()})
    return row


def _row_label(r: dict) -> str:
    if r["kind"] == "energy":
        return f"energy {r['n_poses']}"
    if r.get("prune_to") is None:
        return f"starts {r['n_starts']}"
    return f"{r['n_starts']}->{r['prune_to']}@{r['prune_after']}"


def _write_json(path: str | None, payload: dict) -> None:
    if not path:
        return
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        json.dump(payload, f, indent=2, default=str)
    os.replace(tmp, path)


def _jobs(cfg: BenchConfig):
    """(precision, variant, kind, args) in the order they run (most important first)."""
    sizes = [("energy", None)] + [("solve", (m, None, None)) for m in cfg.starts]
    sizes += [("solve", p) for p in cfg.pruned]
    for kind, size in sizes:
        for i, precision in enumerate(cfg.precisions):
            for variant in cfg.variants:
                if VARIANTS[variant].precision == "bf16" and i > 0:
                    continue
                yield precision, variant, kind, size


def main(cfg: BenchConfig, json_path: str | None = None, md_path: str | None = None,
         reference_json: str | None = None) -> list[dict]:
    t_start = time.perf_counter()
    device = jax.devices()[0]
    print(f"device: {device.platform} / {device.device_kind}; jax {jax.__version__}")
    print(
        f"network: latent {cfg.net.latent_dim}, decoder {cfg.net.decoder_hidden}x"
        f"{cfg.net.n_decoder_blocks}; cloud {cfg.n_points} pts, {cfg.n_query} query pts, "
        f"{cfg.n_iters} iterations, median of {cfg.repeats} runs after compilation"
    )
    prob = problem(cfg.net, cfg.n_points, cfg.n_query)
    params, cloud_world = prob[0], prob[1]
    latent = jax.jit(lambda c: occnet.encode(params, cfg.net, c))(cloud_world)
    rows = read_reference_rows(reference_json)
    payload = dict(device=device.device_kind, platform=device.platform, jax=jax.__version__,
                   config=dataclasses.asdict(cfg), rooflines=ROOFLINES, targets_s=TARGETS_S,
                   rows=rows)
    for precision, variant, kind, size in _jobs(cfg):
        energy = _energy(variant, cfg)
        base = dict(variant=variant, impl=energy.impl, dtype=energy.precision,
                    precision=precision, point_chunk=energy.point_chunk)
        if energy.impl == "pallas":
            base.update(pallas_stages=energy.pallas_stages,
                        pallas_slice_bytes=energy.pallas_slice_bytes)
        if kind == "solve":
            base.update(kind="solve", n_starts=size[0], prune_to=size[1], prune_after=size[2])
        else:
            base.update(kind="energy", n_poses=cfg.n_energy_poses)
        elapsed = time.perf_counter() - t_start
        if cfg.time_budget_s is not None and elapsed > cfg.time_budget_s:
            rows.append(dict(base, skipped=f"time budget {cfg.time_budget_s} s spent"))
            continue
        try:
            with jax.default_matmul_precision(precision):
                if kind == "energy":
                    r = _energy_row(cfg, prob, latent, variant, precision)
                else:
                    r = _solve_row(cfg, prob, latent, variant, *size)
        except Exception as e:  # noqa: BLE001 - report OOM and go on
            msg = f"{type(e).__name__}: {e}"
            print(f"  [{precision:>7}] {variant:>10} {_row_label(base)}: failed: {msg}"[:300])
            rows.append(dict(base, error=msg[:300]))
            _write_json(json_path, payload)
            continue
        r = dict(base, **r)
        r.update(roofline_fractions(r, device.device_kind, device.platform))
        target = TARGETS_S.get(_row_label(r))
        if target is not None:
            r["target_s"], r["target_met"] = target, r["seconds"] <= target
        rows.append(r)
        quality = (f"  best E {r['best_energy']:.4g}  err {r['best_rot_err_deg']:.2f} deg "
                   f"{r['best_trans_err_mm']:.2f} mm" if kind == "solve" else "")
        frac = f"  {100 * r['flop_frac']:.1f} % of peak FLOP/s" if "flop_frac" in r else ""
        print(f"  [{precision:>7}] {variant:>10} {_row_label(r):>16}: {r['seconds']:9.4f} s"
              f"{quality}{frac}", flush=True)
        prof = r.get("profile", {})
        if "device_ms" in prof:
            share = prof["matmul_frac"]
            print(f"      profile: {prof['device_ms']:.2f} ms of kernels, matmuls "
                  f"{'?' if share is None else f'{100 * share:.0f} %'}; top: "
                  + "; ".join(f"{n[:40]} {ms:.2f} ms" for n, ms in prof["top"][:3]), flush=True)
        _write_json(json_path, payload)
    table = markdown_table(rows, device.device_kind)
    print("\n" + table)
    _write_json(json_path, payload)
    if json_path:
        print(f"wrote {json_path}")
    if md_path:
        with open(f"{md_path}.tmp", "w") as f:
            f.write(table + "\n")
        os.replace(f"{md_path}.tmp", md_path)
    return rows


def _fmt(x, spec: str) -> str:
    return "" if x is None else format(x, spec)


def markdown_table(rows: list[dict], device_kind: str) -> str:
    """The rows as a Markdown table, the PyTorch loop's seconds beside matching solves."""
    ref = {(r["n_inits"], bool(r.get("tf32"))): r for r in rows if r["kind"] == "reference_pytorch"}

    def ref_cell(r):
        if r["kind"] != "solve" or r.get("prune_to") is not None:
            return ""
        cells = []
        for tf32, name in ((False, "fp32"), (True, "TF32")):
            x = ref.get((r["n_starts"], tf32))
            if x is not None:
                cells.append(f"{name} {x['seconds']:.3g} s" if "seconds" in x
                             else f"{name} {x.get('error', 'failed')}")
        return ", ".join(cells)

    lines = [
        f"Device: {device_kind}",
        "",
        "| variant | matmul precision | row | seconds | ms/iter | best E | rot err deg "
        "| trans err mm | % peak FLOP/s | % HBM bytes/s (XLA est.) | bound (roofline s) "
        "| target | PyTorch loop, same run |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if r["kind"] == "reference_pytorch":
            continue
        label = _row_label(r)
        if "seconds" not in r:
            why = r.get("skipped") or f"failed: {r.get('error', '')[:60]}"
            lines.append(f"| {r['variant']} | {r['precision']} | {label} | {why} "
                         "| | | | | | | | | |")
            continue
        target = ""
        if "target_s" in r:
            target = f"<= {r['target_s']:g} s ({'met' if r['target_met'] else 'missed'})"
        bound = f"{r['bound']} ({r['roofline_s']:.3g})" if "bound" in r else ""
        flop_pct = _fmt(100 * r["flop_frac"] if "flop_frac" in r else None, ".1f")
        bytes_pct = _fmt(100 * r["bytes_frac"] if "bytes_frac" in r else None, ".1f")
        lines.append(
            f"| {r['variant']} | {r['precision']} | {label} | {r['seconds']:.4f} "
            f"| {_fmt(r.get('ms_per_iter'), '.3f')} | {_fmt(r.get('best_energy'), '.4g')} "
            f"| {_fmt(r.get('best_rot_err_deg'), '.2f')} "
            f"| {_fmt(r.get('best_trans_err_mm'), '.2f')} "
            f"| {flop_pct} | {bytes_pct} | {bound} | {target} | {ref_cell(r)} |")
    return "\n".join(lines)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", default=None, help="write the results to this JSON file")
    parser.add_argument("--md", default=None, help="write the Markdown table to this file")
    parser.add_argument("--quick", action="store_true", help="tiny config (CPU smoke test)")
    parser.add_argument(
        "--precision", default=None, help="comma-separated matmul precisions, e.g. default,highest"
    )
    parser.add_argument("--variants", default=None,
                        help=f"comma-separated energy variants from {sorted(VARIANTS)}")
    parser.add_argument("--point-chunk", type=int, default=None,
                        help="query points per chunk in the fused variants (default: unchunked)")
    parser.add_argument("--pallas-tile", type=int, default=None,
                        help="query points per program in the pallas variants (default 64)")
    parser.add_argument("--pallas-stages", type=int, default=None,
                        help="Triton pipeline stages of the pallas kernels' loops (default 1)")
    parser.add_argument("--pallas-slice-bytes", type=int, default=None,
                        help="most bytes of a decoder weight a pallas product loads at a time "
                             "(default 32768)")
    parser.add_argument("--starts", default=None, help="comma-separated unpruned M values")
    parser.add_argument("--no-pruned", action="store_true", help="skip the pruned rows")
    parser.add_argument("--n-iters", type=int, default=None, help="Adam iterations per solve")
    parser.add_argument("--n-query", type=int, default=None, help="query points")
    parser.add_argument("--energy-poses", type=int, default=None,
                        help="poses of the batched energy row")
    parser.add_argument("--no-cost-analysis", action="store_true",
                        help="skip XLA's byte counts (one compilation less per row)")
    parser.add_argument("--profile-dir", default=None,
                        help="trace the energy and smallest-solve rows once more into this folder"
                             " and summarise their kernels in the JSON")
    parser.add_argument("--reference-json", default=None,
                        help="JSON lines of the PyTorch loop (bench_ndf_robot.py), same run")
    parser.add_argument("--time-budget-s", type=float, default=None)
    parser.add_argument("--repeats", type=int, default=None)
    a = parser.parse_args()
    config = BenchConfig.quick() if a.quick else BenchConfig()
    over = {}
    if a.precision:
        over["precisions"] = tuple(a.precision.split(","))
    if a.variants:
        over["variants"] = tuple(a.variants.split(","))
    if a.starts:
        over["starts"] = tuple(int(m) for m in a.starts.split(","))
    if a.no_pruned:
        over["pruned"] = ()
    for flag, field in (("repeats", "repeats"), ("n_iters", "n_iters"), ("n_query", "n_query"),
                        ("energy_poses", "n_energy_poses")):
        if getattr(a, flag):
            over[field] = getattr(a, flag)
    over.update(point_chunk=a.point_chunk, pallas_tile=a.pallas_tile,
                pallas_stages=a.pallas_stages, pallas_slice_bytes=a.pallas_slice_bytes,
                time_budget_s=a.time_budget_s, profile_dir=a.profile_dir,
                cost_analysis=not a.no_cost_analysis)
    main(dataclasses.replace(config, **over), a.json, a.md, a.reference_json)
