"""Scaling curve of the batched pose energy: time against the number of poses and query points.

    python -m experiments.bench_scaling [--json PATH] [--png PATH] [--time-budget-s S]
        [--poses 1,4,...,65536] [--queries 500,100,1000] [--variants reference,fused,fused-bf16]
    python -m experiments.bench_scaling --plot-only results/bench_scaling.json

For each energy variant (see experiments.bench_pose_opt) and query-point count Q, times one
jitted `fused_energy.batched_pose_energy` call of B poses (median of `--repeats` runs after a
compile + warm-up run) for B in powers of 4 from 1 to 65,536, at the default network size on the
benchmark's problem. Large batches run `--max-chunk-points` query points at a time (poses in
chunks of that many over Q, `jax.lax.map`), which bounds memory; a size that still does not fit
(XLA out of memory) is recorded and the larger sizes of that curve are skipped. Sizes are taken
curve by curve (Q = 500 first), so when `--time-budget-s` runs out the most useful curves are
complete; sizes not started in time are recorded as skipped. The JSON is rewritten after every
size; the PNG (log-log: seconds per call and seconds per pose against B) at the end, or from a
JSON with `--plot-only`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time

import jax
import jax.numpy as jnp

from experiments import bench_pose_opt as bench
from ndfjax import fused_energy, occnet


@dataclasses.dataclass(frozen=True)
class ScalingConfig:
    """Settings of the scaling curve.

    Attributes:
      net: network sizes.
      n_points: cloud size.
      poses: batch sizes B, ascending.
      queries: query-point counts Q, in the order their curves run.
      variants: energy variants (keys of bench_pose_opt.VARIANTS).
      repeats: timed runs per size (median reported) after a compile + warm-up run.
      max_chunk_points: at most this many points (poses x Q) per chunk; 2^21 keeps the
        reference's activations near 32 GB (about 15 kB a point in float32).
      time_budget_s: sizes not started within this many seconds are skipped.
    """

    net: occnet.OccNetConfig = dataclasses.field(default_factory=occnet.OccNetConfig)
    n_points: int = 1500
    poses: tuple[int, ...] = tuple(4**i for i in range(9))
    queries: tuple[int, ...] = (500, 100, 1000)
    variants: tuple[str, ...] = ("reference", "fused", "fused-bf16")
    repeats: int = 3
    max_chunk_points: int = 2**21
    time_budget_s: float | None = None

    def __post_init__(self):
        unknown = [v for v in self.variants if v not in bench.VARIANTS]
        if unknown:
            raise ValueError(f"unknown variants {unknown}; choose from {sorted(bench.VARIANTS)}.")
        if not self.poses or not self.queries or min(self.poses + self.queries) < 1:
            raise ValueError(f"poses and queries must be positive, got {self.poses}, "
                             f"{self.queries}.")

    @classmethod
    def quick(cls) -> ScalingConfig:
        """A tiny configuration for a CPU smoke test."""
        return cls(net=occnet.OccNetConfig.tiny(), n_points=100, poses=(1, 4, 16),
                   queries=(20, 50), repeats=1, max_chunk_points=200)


def pose_chunk(n_poses: int, n_query: int, max_chunk_points: int) -> int | None:
    """Poses per chunk so that a chunk holds at most max_chunk_points points; None: no chunks."""
    per_chunk = max(1, max_chunk_points // n_query)
    return None if n_poses <= per_chunk else per_chunk


def _is_oom(e: Exception) -> bool:
    text = f"{type(e).__name__} {e}".lower()
    return "resource_exhausted" in text or "out of memory" in text or "oom" in text


def _write_json(path: str | None, payload: dict) -> None:
    if path:
        tmp = f"{path}.tmp"
        with open(tmp, "w") as f:
            json.dump(payload, f, indent=2, default=str)
        os.replace(tmp, path)


def main(cfg: ScalingConfig, json_path: str | None = None, png_path: str | None = None) -> dict:
    t_start = time.perf_counter()
    device = jax.devices()[0]
    print(f"device: {device.platform} / {device.device_kind}; jax {jax.__version__}")
    rows = []
    payload = dict(device=device.device_kind, platform=device.platform, jax=jax.__version__,
                   config=dataclasses.asdict(cfg), rows=rows)
    for n_query in cfg.queries:
        params, cloud_world, query_pts_q, target, _ = bench.problem(cfg.net, cfg.n_points,
                                                                    n_query)
        latent = jax.jit(lambda c, p=params: occnet.encode(p, cfg.net, c))(cloud_world)
        for variant in cfg.variants:
            energy = bench.VARIANTS[variant]
            too_big = None
            for n_poses in cfg.poses:
                row = dict(variant=variant, n_query=n_query, n_poses=n_poses)
                chunk = pose_chunk(n_poses, n_query, cfg.max_chunk_points)
                row["pose_chunk"] = chunk
                if too_big is not None:
                    rows.append(dict(row, skipped=f"larger than {too_big} poses, which did "
                                                  "not fit"))
                    continue
                if cfg.time_budget_s is not None and \
                        time.perf_counter() - t_start > cfg.time_budget_s:
                    rows.append(dict(row, skipped=f"time budget {cfg.time_budget_s} s spent"))
                    continue
                T_batch = bench.random_poses(jnp.mean(cloud_world, 0), n_poses)
                fn = jax.jit(lambda lat, Tb, p=params, q=query_pts_q, t=target, e=energy,
                             c=chunk: fused_energy.batched_pose_energy(
                                 p, cfg.net, lat, Tb, q, t, energy=e, chunk_size=c))
                try:
                    secs, _ = bench.median_time(fn, [(latent, T_batch)] * (cfg.repeats + 1))
                except Exception as e:  # noqa: BLE001 - record OOM, skip the larger sizes
                    msg = f"{type(e).__name__}: {e}"[:300]
                    rows.append(dict(row, error=msg, oom=_is_oom(e)))
                    print(f"  {variant:>10} Q={n_query:>5} B={n_poses:>6}: failed: {msg}"[:200])
                    too_big = n_poses
                    _write_json(json_path, payload)
                    continue
                flops = fused_energy.flops_per_point(cfg.net, energy.impl) * n_poses * n_query
                row.update(seconds=secs, seconds_per_pose=secs / n_poses, flops=float(flops),
                           flop_per_s=flops / secs)
                peak = bench.peak_flops(device.device_kind, variant, "default", device.platform)
                if peak:
                    row["flop_frac"] = row["flop_per_s"] / peak
                rows.append(row)
                print(f"  {variant:>10} Q={n_query:>5} B={n_poses:>6}: {1e3 * secs:10.3f} ms "
                      f"({1e6 * secs / n_poses:9.3f} us/pose)", flush=True)
                _write_json(json_path, payload)
    _write_json(json_path, payload)
    if json_path:
        print(f"wrote {json_path}")
    if png_path:
        plot(payload, png_path)
    return payload


def plot(payload: dict, png_path: str) -> None:
    """Log-log PNG: seconds per call and per pose against the number of poses, per curve."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_t, ax_p) = plt.subplots(1, 2, figsize=(12, 4.8))
    curves = {}
    for r in payload["rows"]:
        if "seconds" in r:
            curves.setdefault((r["variant"], r["n_query"]), []).append(r)
    styles = {"reference": "-o", "fused": "-s", "fused-bf16": "--^"}  # line: the variant
    queries = sorted({q for _, q in curves})
    colours = {q: plt.cm.viridis(i / max(1, len(queries) - 1) * 0.85)  # colour: Q
               for i, q in enumerate(queries)}
    for (variant, n_query), rs in sorted(curves.items()):
        b = [r["n_poses"] for r in rs]
        kw = dict(label=f"{variant}, Q={n_query}", ms=4, color=colours[n_query])
        style = styles.get(variant, "-x")
        ax_t.loglog(b, [r["seconds"] for r in rs], style, **kw)
        ax_p.loglog(b, [r["seconds_per_pose"] for r in rs], style, **kw)
    ax_t.set(xlabel="poses per call B", ylabel="seconds per call",
             title=f"batched pose energy, {payload['device']}")
    ax_p.set(xlabel="poses per call B", ylabel="seconds per pose",
             title="time per pose (flat: batching no longer pays)")
    for ax in (ax_t, ax_p):
        ax.grid(True, which="both", alpha=0.3)
    ax_p.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    tmp = f"{png_path}.tmp.png"
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    os.replace(tmp, png_path)
    print(f"wrote {png_path}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", default="results/bench_scaling.json")
    parser.add_argument("--png", default="results/bench_scaling.png")
    parser.add_argument("--quick", action="store_true", help="tiny config (CPU smoke test)")
    parser.add_argument("--plot-only", default=None, metavar="JSON",
                        help="only draw the PNG from this JSON")
    parser.add_argument("--poses", default=None, help="comma-separated batch sizes")
    parser.add_argument("--queries", default=None, help="comma-separated query-point counts")
    parser.add_argument("--variants", default=None, help="comma-separated energy variants")
    parser.add_argument("--repeats", type=int, default=None)
    parser.add_argument("--max-chunk-points", type=int, default=None)
    parser.add_argument("--time-budget-s", type=float, default=None)
    a = parser.parse_args()
    if a.plot_only:
        with open(a.plot_only) as f:
            plot(json.load(f), a.png)
    else:
        config = ScalingConfig.quick() if a.quick else ScalingConfig()
        over = {}
        for name in ("poses", "queries"):
            if getattr(a, name):
                over[name] = tuple(int(x) for x in getattr(a, name).split(","))
        if a.variants:
            over["variants"] = tuple(a.variants.split(","))
        for name in ("repeats", "max_chunk_points", "time_budget_s"):
            if getattr(a, name) is not None:
                over[name] = getattr(a, name)
        main(dataclasses.replace(config, **over), a.json, a.png)
