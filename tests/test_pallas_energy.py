"""The Pallas pose energy (ndfjax.pallas_energy, interpret mode on the CPU) against its oracle,
fields.batched_pose_energy, on the tiny network.

In float64 the kernel is the same function computed in another order (fc_in folded, pieces
summed separately, two passes over the decoder), so energies agree to rounding; its gradient is
the XLA fused one by construction (custom VJP), checked against the reference's. bf16 matmuls
are compared with float32 at the tolerance test_fused_energy derives from bf16's rounding.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ndfjax import fields, pallas_energy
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


def test_pallas_through_energy_config_in_the_optimiser_path():
    """EnergyConfig(impl="pallas") under vmap and grad, as pose_opt calls it (one pose each)."""
    from ndfjax import fused_energy

    energy = fused_energy.EnergyConfig(impl="pallas", point_chunk=_TILE)
    params, latent, query_q, target, _ = _problem(jnp.float32, "all", n_query=_N_QUERY)
    T = _poses(jnp.float32, n=3)

    def one(T, energy):
        return fused_energy.pose_energy(params, _CFG, latent, T, query_q, target, "l1", "all",
                                        energy)

    got = jax.vmap(jax.value_and_grad(lambda T: one(T, energy)))(T)
    ref = jax.vmap(jax.value_and_grad(lambda T: one(T, None)))(T)
    np.testing.assert_allclose(got[0], ref[0], rtol=1e-5)  # float32 through ~10 layers
    np.testing.assert_allclose(got[1], ref[1], rtol=0, atol=1e-4 * np.max(np.abs(ref[1])))
    batched = fused_energy.batched_pose_energy(params, _CFG, latent, T, query_q, target,
                                               energy=energy)
    np.testing.assert_allclose(batched, ref[0], rtol=1e-5)
