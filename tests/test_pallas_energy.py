"""The Pallas pose energy (ndfjax.pallas_energy, interpret mode on the CPU) against its oracle,
fields.batched_pose_energy, on the tiny network.

In float64 the kernel is the same function computed in another order (fc_in folded, pieces
summed separately, two passes over the decoder), so energies agree to rounding; so do its pose
gradients (the gradient kernel, forward mode) and, through the XLA fallback, its gradients with
respect to the network, both checked against the reference's. bf16 matmuls
are compared with float32 at the tolerance test_fused_energy derives from bf16's rounding.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ndfjax import fields, fused_energy, occnet, pallas_energy
from tests.test_fused_energy import _CFG, _TOL_BF16_REL, _TOL_F64, _make_T, _problem, _rot

_N_QUERY = 37  # not a multiple of the tile: the padded points must not count
_TILE = 16


def _poses(dtype, n=5, seed=3):
    rng = np.random.default_rng(seed)
    return jnp.asarray(np.stack([_make_T(_rot(rng), rng.uniform(0.05, 0.25, 3))
                                 for _ in range(n)]), dtype)


def _pallas(params, latent, T, query_q, target, metric, precision="float32"):
    return pallas_energy.pallas_pose_energies(params, _CFG, latent, T, query_q, target, metric,
                                              precision=precision, tile=_TILE, interpret=True)


def _calls_of(monkeypatch, name):
    """Counts the traced calls of pallas_energy.<name>."""
    calls = []
    real = getattr(pallas_energy, name)

    def counted(*a, **k):
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(pallas_energy, name, counted)
    return calls


@pytest.mark.parametrize("metric", fields.METRICS)
def test_pallas_equals_reference_float64(metric):
    with jax.enable_x64(True):
        params, latent, query_q, target, _ = _problem(jnp.float64, "all", n_query=_N_QUERY)
        T = _poses(jnp.float64)
        ref = np.asarray(fields.batched_pose_energy(params, _CFG, latent, T, query_q, target,
                                                    metric, "all"))
        got = np.asarray(_pallas(params, latent, T, query_q, target, metric))
        assert np.all(ref > 1e-6)  # away from the target
        np.testing.assert_allclose(got, ref, rtol=_TOL_F64, atol=0)
        # The gradient (custom VJP: the fused XLA backward) against the reference's.
        def total(fn):
            return jax.grad(lambda T: jnp.sum(fn(T)))(T)
        g = total(lambda T: _pallas(params, latent, T, query_q, target, metric))
        g_ref = total(lambda T: fields.batched_pose_energy(params, _CFG, latent, T, query_q,
                                                           target, metric, "all"))
        np.testing.assert_allclose(g, g_ref, rtol=0, atol=_TOL_F64 * np.max(np.abs(g_ref)))


def test_pallas_without_decoder_blocks_equals_reference():
    """n_decoder_blocks = 0 is a valid network: the kernels' block loop runs no iteration."""
    cfg = dataclasses.replace(_CFG, n_decoder_blocks=0)
    with jax.enable_x64(True):
        params = occnet.init(jax.random.PRNGKey(0), cfg)
        params, latent, query_q, target, _ = _problem(jnp.float64, "all", params, cfg)
        T = _poses(jnp.float64)
        ref = np.asarray(fields.batched_pose_energy(params, cfg, latent, T, query_q, target,
                                                    "l1", "all"))
        got = np.asarray(pallas_energy.pallas_pose_energies(
            params, cfg, latent, T, query_q, target, "l1", tile=_TILE, interpret=True))
        np.testing.assert_allclose(got, ref, rtol=_TOL_F64, atol=0)


def test_pallas_bf16_close_to_float32():
    params, latent, query_q, target, _ = _problem(jnp.float32, "all", n_query=_N_QUERY)
    T = _poses(jnp.float32)
    e32 = np.asarray(_pallas(params, latent, T, query_q, target, "l1"))
    e16 = np.asarray(_pallas(params, latent, T, query_q, target, "l1", "bf16"))
    ref = np.asarray(fields.batched_pose_energy(params, _CFG, latent, T, query_q, target, "l1",
                                                "all"))
    np.testing.assert_allclose(e32, ref, rtol=1e-5)  # float32 through ~10 layers
    np.testing.assert_allclose(e16, e32, rtol=_TOL_BF16_REL)
    assert np.any(e16 != e32)  # bf16 did round something


def test_pallas_refuses_other_layers():
    params, latent, query_q, target, _ = _problem(jnp.float32, "first", n_query=_N_QUERY)
    with pytest.raises(ValueError, match="layers='all' only"):
        pallas_energy.pallas_pose_energies(params, _CFG, latent, _poses(jnp.float32), query_q,
                                           target, layers="first", interpret=True)


def test_pallas_through_energy_config_in_the_optimiser_path(monkeypatch):
    """EnergyConfig(impl="pallas") under vmap and grad, as pose_opt calls it (one pose each):
    the gradient comes from the gradient kernel."""
    grads_calls = _calls_of(monkeypatch, "point_sums_and_grads")

    energy = fused_energy.EnergyConfig(impl="pallas", point_chunk=_TILE)
    params, latent, query_q, target, _ = _problem(jnp.float32, "all", n_query=_N_QUERY)
    T = _poses(jnp.float32, n=3)

    def one(T, energy):
        return fused_energy.pose_energy(params, _CFG, latent, T, query_q, target, "l1", "all",
                                        energy)

    got = jax.vmap(jax.value_and_grad(lambda T: one(T, energy)))(T)
    assert len(grads_calls) == 1
    ref = jax.vmap(jax.value_and_grad(lambda T: one(T, None)))(T)
    np.testing.assert_allclose(got[0], ref[0], rtol=1e-5)  # float32 through ~10 layers
    np.testing.assert_allclose(got[1], ref[1], rtol=0, atol=1e-4 * np.max(np.abs(ref[1])))
    batched = fused_energy.batched_pose_energy(params, _CFG, latent, T, query_q, target,
                                               energy=energy)
    np.testing.assert_allclose(batched, ref[0], rtol=1e-5)


@pytest.mark.parametrize("metric", fields.METRICS)
def test_gradient_kernel_is_the_pose_gradient_and_the_network_falls_back(metric, monkeypatch):
    """Differentiating the poses alone runs `_grad_kernel` (forward-mode point gradients) and
    no XLA backward; differentiating the network too takes the fused XLA backward. Both equal
    the reference's gradients to float64 rounding (same function, another order of sums)."""
    grads_calls = _calls_of(monkeypatch, "point_sums_and_grads")
    with jax.enable_x64(True):
        params, latent, query_q, target, _ = _problem(jnp.float64, "all", n_query=_N_QUERY)
        T = _poses(jnp.float64, n=3, seed=5)

        def loss(fn):
            return lambda params, T: jnp.sum(fn(params, T) * jnp.arange(1.0, 4.0))

        pallas = loss(lambda p, T: _pallas(p, latent, T, query_q, target, metric))
        ref = loss(lambda p, T: fields.batched_pose_energy(p, _CFG, latent, T, query_q, target,
                                                           metric, "all"))
        g_T = jax.grad(pallas, argnums=1)(params, T)
        assert len(grads_calls) == 1
        g_T_ref = jax.grad(ref, argnums=1)(params, T)
        np.testing.assert_allclose(g_T, g_T_ref, rtol=0, atol=_TOL_F64 * np.max(np.abs(g_T_ref)))
        g_p, g_T2 = jax.grad(pallas, argnums=(0, 1))(params, T)
        assert len(grads_calls) == 1  # the fallback, not the gradient kernel
        g_p_ref = jax.grad(ref, argnums=0)(params, T)
        np.testing.assert_allclose(g_T2, g_T_ref, rtol=0, atol=_TOL_F64 * np.max(np.abs(g_T_ref)))
        for a, b in zip(jax.tree.leaves(g_p), jax.tree.leaves(g_p_ref), strict=True):
            np.testing.assert_allclose(a, b, rtol=0, atol=_TOL_F64 * (np.max(np.abs(b)) + 1e-30))


def test_gradient_kernel_bf16_close_to_float32():
    """bf16 matmuls in the tangent products too: the pose gradient, a mean over the same Q x D
    terms as the energy, stays within the energy's bf16 tolerance (2^-8 of its largest entry;
    5e-4 seen with the tiny net)."""
    params, latent, query_q, target, _ = _problem(jnp.float32, "all", n_query=_N_QUERY)
    T = _poses(jnp.float32, n=3)

    def grad(precision):
        return np.asarray(jax.grad(lambda T: jnp.sum(_pallas(params, latent, T, query_q, target,
                                                             "l1", precision)))(T))

    g32, g16 = grad("float32"), grad("bf16")
    np.testing.assert_allclose(g16, g32, rtol=0, atol=_TOL_BF16_REL * np.max(np.abs(g32)))
    assert np.any(g16 != g32)


def test_weight_slices_are_powers_of_two_within_the_byte_budget():
    """A 256 x 256 float32 weight (262,144 bytes, over the H200's shared memory) loads in 8
    slices of 32 KiB (the default budget), bf16 in 4, in 4 and 2 of 64 KiB; a weight within the
    budget whole; a d_in that cannot be halved any more stops the halving (a slice keeps at
    least one row)."""
    assert pallas_energy.WEIGHT_SLICE_BYTES == 32768
    assert pallas_energy._k_parts(256, 256, 4, pallas_energy.WEIGHT_SLICE_BYTES) == 8
    assert pallas_energy._k_parts(256, 256, 2, pallas_energy.WEIGHT_SLICE_BYTES) == 4
    assert pallas_energy._k_parts(256, 256, 4, 65536) == 4
    assert pallas_energy._k_parts(256, 256, 2, 65536) == 2
    assert pallas_energy._k_parts(16, 16, 8, 10**6) == 1
    assert pallas_energy._k_parts(6, 1000, 4, 1) == 2  # 6 -> 3 rows, odd: no further halving


@pytest.mark.parametrize("metric", fields.METRICS)
def test_split_weight_matmuls_give_the_unsplit_sums_and_gradients(metric):
    """The tiny net's 16 x 16 float64 weights (2,048 bytes) forced into 4 and 16 slices: the
    per-point sums and pose gradients of both kernels equal the unsplit ones to float64
    rounding (the same products summed in another order), and the sums the reference's."""
    with jax.enable_x64(True):
        params, latent, query_q, target, _ = _problem(jnp.float64, "all", n_query=_N_QUERY)
        T = _poses(jnp.float64, n=3, seed=7)
        kw = dict(metric=metric, tile=_TILE, interpret=True)
        whole = pallas_energy.point_sums(params, _CFG, latent, T, query_q, target, **kw)
        s0, g0 = pallas_energy.point_sums_and_grads(params, _CFG, latent, T, query_q, target,
                                                    **kw)
        for slice_bytes in (512, 128):  # 4 and 16 slices of the 16 rows
            split = pallas_energy.point_sums(params, _CFG, latent, T, query_q, target,
                                             weight_slice_bytes=slice_bytes, **kw)
            np.testing.assert_allclose(split, whole, rtol=_TOL_F64, atol=0)
            s, g = pallas_energy.point_sums_and_grads(params, _CFG, latent, T, query_q, target,
                                                      weight_slice_bytes=slice_bytes, **kw)
            np.testing.assert_allclose(s, s0, rtol=_TOL_F64, atol=0)
            np.testing.assert_allclose(g, g0, rtol=0, atol=_TOL_F64 * np.max(np.abs(g0)))
        ref = fields.batched_pose_energy(params, _CFG, latent, T, query_q, target, metric, "all")
        scale = 1.0 / target.size if metric == "l1" else 1.0 / target.shape[0]
        np.testing.assert_allclose(np.sum(whole, axis=1) * scale, ref, rtol=_TOL_F64)


def test_compiled_kernels_get_the_pipeline_depth_and_interpreted_ones_none(monkeypatch):
    """Off the interpreter the launch hands Triton `num_stages` (session 19: with the default
    pipelining the kernels asked for 2.3-4.8 x the H200's shared memory); EnergyConfig's
    field reaches it. The
    launch is stopped at pallas_call (no GPU here), so this checks the arguments only."""
    seen = []

    class Stop(Exception):
        pass

    def fake_pallas_call(kernel, **kw):
        seen.append(dict(kw, k_parts=kernel.keywords["k_parts"]))
        raise Stop

    monkeypatch.setattr(pallas_energy.pl, "pallas_call", fake_pallas_call)
    params, latent, query_q, target, _ = _problem(jnp.float32, "all", n_query=_N_QUERY)
    T = _poses(jnp.float32, n=2, seed=3)
    for interpret, stages in ((False, 2), (True, 2)):
        with pytest.raises(Stop):
            pallas_energy.point_sums(params, _CFG, latent, T, query_q, target, tile=_TILE,
                                     interpret=interpret, num_stages=stages)
    assert seen[0]["compiler_params"].num_stages == 2 and not seen[0]["interpret"]
    assert seen[0]["k_parts"] == 1  # 1,024 bytes: within the default 32 KiB
    assert seen[1]["compiler_params"] is None and seen[1]["interpret"]
    # Through EnergyConfig as on a GPU: the tiny net's 16 x 16 float32 weights (1,024 bytes)
    # in 256-byte slices are 4 of 4 rows.
    monkeypatch.setattr(fused_energy.jax, "default_backend", lambda: "gpu")
    energy = fused_energy.EnergyConfig(impl="pallas", pallas_stages=3, pallas_slice_bytes=256)
    with pytest.raises(Stop):
        fused_energy._pallas(params, _CFG, latent, T, query_q, target, "l1", "all", energy)
    assert seen[2]["compiler_params"].num_stages == 3 and seen[2]["k_parts"] == 4
    with pytest.raises(ValueError, match="pallas_stages"):
        fused_energy.EnergyConfig(impl="pallas", pallas_stages=0)
