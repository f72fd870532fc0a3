"""The pose-optimisation benchmarks' bookkeeping: analytic FLOP counts against XLA's, roofline
fractions, the PyTorch loop's JSON lines, the pose chunks of the scaling curve, and one tiny run
of each program end to end (JSON, Markdown table, PNG)."""

import dataclasses
import gzip
import json

import jax
import jax.numpy as jnp
import pytest

from experiments import bench_pose_opt as bench
from experiments import bench_scaling
from ndfjax import fused_energy, occnet


@pytest.mark.parametrize("variant", ["reference", "fused"])
def test_analytic_flops_match_xla_cost_analysis(variant):
    """At the default sizes the matmuls are nearly all the work: XLA's count (which adds the
    per-latent constants, ~3 % at 16 points, and elementwise work) is within 10 % above the
    analytic one, and a value-and-gradient step counts twice the forward."""
    net = occnet.OccNetConfig()
    params = jax.eval_shape(lambda: occnet.init(jax.random.key(0), net))
    f32 = jnp.float32
    latent = occnet.Latent(jax.ShapeDtypeStruct((net.latent_dim, 3), f32),
                           jax.ShapeDtypeStruct((3,), f32))
    n_poses, n_query = 2, 8
    shapes = (jax.ShapeDtypeStruct((n_poses, 4, 4), f32), jax.ShapeDtypeStruct((n_query, 3), f32),
              jax.ShapeDtypeStruct((n_query, occnet.descriptor_dim(net)), f32))
    energy = bench.VARIANTS[variant]

    def one(p, lat, T, q, t):
        return fused_energy.pose_energy(p, net, lat, T, q, t, energy=energy)

    fwd = bench.xla_cost(jax.jit(jax.vmap(one, in_axes=(None, None, 0, None, None))),
                         params, latent, *shapes)
    step = bench.xla_cost(jax.jit(jax.vmap(jax.value_and_grad(one, argnums=2),
                                           in_axes=(None, None, 0, None, None))),
                          params, latent, *shapes)
    analytic = fused_energy.flops_per_point(net, energy.impl) * n_poses * n_query
    assert analytic <= fwd["xla_flops"] <= 1.1 * analytic
    assert 2 * analytic <= step["xla_flops"] <= 1.1 * 2 * analytic
    assert fwd["xla_bytes"] > 0


def test_flop_formula_and_roofline_fractions():
    net = occnet.OccNetConfig()
    assert fused_energy.flops_per_point(net, "reference") == 1_574_912
    assert fused_energy.flops_per_point(net, "fused") == 1_313_792
    # two passes over the blocks (2 x 1,310,720), z p and the folded fc_in once
    assert fused_energy.flops_per_point(net, "pallas") == 2_624_512
    assert fused_energy.flops_per_point(net, "fused", "first") == 2 * 3 * net.latent_dim
    # 10 starts x 500 iterations x 500 points: 2x forward per step, plus the final energies.
    assert bench.solve_flops(net, "fused", 500, 500, 10) == 1_313_792 * 500 * (2 * 5000 + 10)
    # The Pallas gradient kernel: the blocks once for the norm, then with three tangents of
    # two products each (5 x 1,310,720), z p and the folded fc_in once each (1,536 + 1,536).
    assert fused_energy.value_and_grad_flops_per_point(net, "pallas") == 6_556_672
    assert fused_energy.value_and_grad_flops_per_point(net, "fused") == 2 * 1_313_792
    assert bench.solve_flops(net, "pallas", 500, 500, 10) == 500 * (6_556_672 * 5000
                                                                    + 2_624_512 * 10)
    h100 = "NVIDIA H100 80GB HBM3"
    row = dict(variant="fused-bf16", precision="default", seconds=0.5, flops=989e12 / 4,
               xla_bytes=3.35e12 / 10)
    fr = bench.roofline_fractions(row, h100, "gpu")
    assert fr["flop_frac"] == pytest.approx(0.5) and fr["bytes_frac"] == pytest.approx(0.2)
    assert fr["bound"] == "compute" and fr["roofline_s"] == pytest.approx(0.25)
    assert bench.peak_flops(h100, "fused", "default", "gpu") == 495e12  # TF32
    assert bench.peak_flops(h100, "fused", "highest", "gpu") == 67e12
    unknown = bench.roofline_fractions(row, "Some GPU", "gpu")
    assert "flop_frac" not in unknown and unknown["flop_per_s"] == pytest.approx(989e12 / 2)
    with pytest.raises(ValueError, match="unknown variants"):
        bench.BenchConfig(variants=("triton",))
    # --point-chunk reaches the fused variants, --pallas-tile the pallas ones, neither the
    # reference.
    assert bench.energy_config("fused", 8, 32).point_chunk == 8
    assert bench.energy_config("pallas-bf16", 8, 32).point_chunk == 32
    assert bench.energy_config("reference", 8, 32).point_chunk is None
    # --pallas-stages and --pallas-slice-bytes reach the pallas variants only; unset, the
    # EnergyConfig defaults stay.
    pal = bench.energy_config("pallas-bf16", None, None, 2, 16384)
    assert (pal.pallas_stages, pal.pallas_slice_bytes) == (2, 16384)
    assert bench.energy_config("pallas", None, None) == bench.VARIANTS["pallas"]
    fused = bench.energy_config("fused", None, None, 2, 16384)
    assert fused == bench.VARIANTS["fused"]


def test_reference_rows_and_table(tmp_path):
    path = tmp_path / "ref.jsonl"
    path.write_text('some warning\n{"n_inits": 10, "seconds": 5.8, "tf32": false}\n'
                    '{"n_inits": 1000, "error": "OOM", "tf32": false}\n'
                    '{"n_inits": 10, "seconds": 4.4, "tf32": true}\n{broken\n')
    rows = bench.read_reference_rows(str(path))
    assert [r["n_inits"] for r in rows] == [10, 1000, 10]
    assert bench.read_reference_rows(str(tmp_path / "missing.jsonl")) == []
    rows += [dict(kind="solve", variant="fused", precision="default", n_starts=10, prune_to=None,
                  prune_after=None, seconds=0.1, ms_per_iter=0.2, best_energy=1e-4,
                  best_rot_err_deg=0.3, best_trans_err_mm=0.4, target_s=0.15, target_met=True),
             dict(kind="solve", variant="fused", precision="default", n_starts=1000,
                  prune_to=None, prune_after=None, skipped="time budget 5 s spent")]
    table = bench.markdown_table(rows, "cpu")
    assert "fp32 5.8 s, TF32 4.4 s" in table and "<= 0.15 s (met)" in table
    assert "fp32 OOM" not in table  # the 1000-start row was skipped: no numbers beside it
    assert "time budget 5 s spent" in table


def test_trace_summary(tmp_path):
    """A profiled call's kernels are summed by name (on the CPU: the host's XLA events)."""
    f = jax.jit(lambda x: jnp.sum(jnp.tanh(x @ x.T)))
    x = jnp.ones((256, 256))
    f(x).block_until_ready()
    with jax.profiler.trace(str(tmp_path)):
        f(x).block_until_ready()
    summary = bench.summarize_trace(str(tmp_path))
    assert summary["device_ms"] > 0 and summary["n_kernels"] > 0 and summary["top"]
    assert all(not name.startswith("$") for name, _ in summary["top"])
    assert "error" in bench.summarize_trace(str(tmp_path / "none"))


def test_trace_summary_counts_gpu_stream_rows_once(tmp_path):
    """A GPU trace's kernels are the "Stream" rows of its device process; the "XLA Ops" row
    repeating them and the host's events are not counted (a synthetic trace in that layout)."""
    meta = [dict(ph="M", name="process_name", pid=1, args=dict(name="/device:GPU:0")),
            dict(ph="M", name="process_name", pid=2, args=dict(name="/host:CPU")),
            dict(ph="M", name="thread_name", pid=1, tid=7, args=dict(name="Stream #7(Compute)")),
            dict(ph="M", name="thread_name", pid=1, tid=9, args=dict(name="XLA Ops"))]
    kern = [dict(ph="X", pid=1, tid=7, name="sm90_xmma_gemm_bf16", dur=3000.0),
            dict(ph="X", pid=1, tid=7, name="loop_fusion_3", dur=1000.0),
            dict(ph="X", pid=1, tid=9, name="dot.4", dur=3000.0),
            dict(ph="X", pid=2, tid=1, name="PjitFunction(f)", dur=9000.0)]
    folder = tmp_path / "plugins" / "profile" / "run"
    folder.mkdir(parents=True)
    with gzip.open(folder / "host.trace.json.gz", "wt") as f:
        json.dump({"traceEvents": meta + kern}, f)
    summary = bench.summarize_trace(str(tmp_path))
    assert summary["device_ms"] == pytest.approx(4.0) and summary["n_kernels"] == 2
    assert summary["matmul_frac"] == pytest.approx(0.75)
    assert summary["top"][0] == ["sm90_xmma_gemm_bf16", pytest.approx(3.0)]


def test_scaling_pose_chunks():
    assert bench_scaling.pose_chunk(16, 500, 2**21) is None
    assert bench_scaling.pose_chunk(65536, 500, 2**21) == 4194
    assert bench_scaling.pose_chunk(4, 10**7, 2**21) == 1


@pytest.mark.slow  # a dozen compilations of tiny solves: ~1 CPU-minute
def test_tiny_bench_run_writes_its_files(tmp_path):
    cfg = dataclasses.replace(bench.BenchConfig.quick(), n_iters=3, starts=(2,), pruned=(),
                              n_energy_poses=4, repeats=1, variants=("reference", "fused-bf16"),
                              point_chunk=7, profile_dir=str(tmp_path / "prof"))
    rows = bench.main(cfg, str(tmp_path / "b.json"), str(tmp_path / "b.md"))
    payload = json.loads((tmp_path / "b.json").read_text())
    assert len(payload["rows"]) == len(rows) == 4
    assert all("seconds" in r and r["flops"] > 0 for r in rows)
    assert {r["variant"] for r in rows if r["kind"] == "solve"} == {"reference", "fused-bf16"}
    assert "fused-bf16" in (tmp_path / "b.md").read_text()
    assert all(r["profile"]["device_ms"] > 0 for r in rows)
    skipped = bench.main(dataclasses.replace(cfg, time_budget_s=0.0))
    assert all("skipped" in r for r in skipped)


def test_tiny_scaling_run_writes_its_files(tmp_path):
    scfg = dataclasses.replace(bench_scaling.ScalingConfig.quick(), poses=(1, 10), queries=(10,),
                               variants=("fused",), max_chunk_points=40)
    out = bench_scaling.main(scfg, str(tmp_path / "s.json"), str(tmp_path / "s.png"))
    assert [r["pose_chunk"] for r in out["rows"]] == [None, 4]  # 10 = 2 chunks + 2 left over
    assert all(r["seconds"] > 0 for r in out["rows"])
    assert (tmp_path / "s.png").stat().st_size > 1000
