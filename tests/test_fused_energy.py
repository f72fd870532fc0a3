"""The fused pose energy (ndfjax.fused_energy) against its oracle, fields.pose_energy.

In float64 the two are the same function computed in another order (fc_in folded into the
latent, pieces summed separately, points in chunks), so energies and pose gradients agree to
rounding. In float32 both are compared with the float64 reference: the fused form must be as
accurate as the reference. bf16 matmuls are compared with float32 at a tolerance derived from
bf16's rounding.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ndfjax import fields, fused_energy, occnet, policy, pose_opt, pretrained
from ndfjax.fused_energy import EnergyConfig
from ndfjax.occnet import OccNetConfig

_CFG = OccNetConfig.tiny()
_PARAMS = occnet.init(jax.random.PRNGKey(0), _CFG)
_N_QUERY = 13  # not a multiple of the chunk sizes below, so padding is exercised
# float64: the same sums in another order; relative differences ~1e-15 seen, 1e-10 is margin.
_TOL_F64 = 1e-10
# float32 energy vs the float64 oracle, relative: ~1e-6 seen through ~10 layers.
_TOL_F32 = 1e-5
# float32 gradient error (max abs, relative to the largest entry) vs the float64 oracle: the
# fused form may not be worse than the reference's own float32 error times this factor (plus
# 1e-5, float32 rounding of a gradient summed over Q points).
_F32_GRAD_FACTOR = 2.0
# bf16 keeps 8 significant bits: each rounding is within u = 2^-9 relative. The energy averages
# Q * D terms whose rounding errors are independent, so its relative error stays below one bf16
# rounding of the energy itself, 2u = 2^-8 (3e-4 .. 8e-4 seen with the tiny net).
_TOL_BF16_REL = 2.0**-8


def _rot(rng):
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    return q * np.linalg.det(q)  # proper rotation


def _make_T(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _scene(n_query: int = _N_QUERY, seed: int = 5):
    """Cloud, query points, the target's pose and an evaluation pose near it (float64 NumPy)."""
    rng = np.random.default_rng(seed)
    cloud = rng.standard_normal((40, 3)) * np.array([0.07, 0.05, 0.04]) + [0.2, 0.1, 0.1]
    query_q = rng.uniform(-0.04, 0.04, (n_query, 3))
    T_target = _make_T(_rot(rng), [0.22, 0.08, 0.12])
    T_eval = _make_T(_rot(rng), [0.2, 0.1, 0.1])
    return cloud, query_q, T_target, T_eval


@functools.partial(jax.jit, static_argnames=("cfg", "impl", "metric", "layers", "precision",
                                             "point_chunk", "remat"))
def _vg(params, latent, T, query_q, target, cfg, impl, metric, layers, precision="float32",
        point_chunk=None, remat=True):
    def energy(T):
        if impl == "reference":
            return fields.pose_energy(params, cfg, latent, T, query_q, target, metric, layers)
        return fused_energy.fused_pose_energy(params, cfg, latent, T, query_q, target, metric,
                                              layers, precision, point_chunk, remat)
    return jax.value_and_grad(energy)(T)


def _value_and_grad(impl, params, cfg, latent, T, query_q, target, metric, layers, **kw):
    e, g = _vg(params, latent, T, query_q, target, cfg, impl, metric, layers, **kw)
    return float(e), np.asarray(g)


_encode = jax.jit(occnet.encode, static_argnums=1)
_pose_descriptor = jax.jit(fields.pose_descriptor, static_argnums=(1, 5))


def _problem(dtype, layers, params=None, cfg=_CFG, n_query=_N_QUERY):
    params = jax.tree_util.tree_map(lambda a: a.astype(dtype), params or _PARAMS)
    cloud, query_q, T_target, T_eval = (jnp.asarray(a, dtype) for a in _scene(n_query))
    latent = _encode(params, cfg, cloud)
    target = _pose_descriptor(params, cfg, latent, T_target, query_q, layers)
    return params, latent, query_q, target, T_eval


_CASES = [(layers, metric) for layers in occnet.LAYER_CHOICES for metric in fields.METRICS]


@pytest.mark.parametrize("layers,metric", _CASES)
def test_fused_equals_reference_float64(layers, metric):
    """Same energy and gradient in float64, unchunked, chunked (padded) and without remat."""
    with jax.enable_x64(True):
        params, latent, query_q, target, T = _problem(jnp.float64, layers)
        e_ref, g_ref = _value_and_grad("reference", params, _CFG, latent, T, query_q, target,
                                       metric, layers)
        assert e_ref > 1e-6 and np.max(np.abs(g_ref)) > 1e-6  # away from the target
        for kw in ({}, {"point_chunk": 4}, {"point_chunk": 5, "remat": False}):
            e, g = _value_and_grad("fused", params, _CFG, latent, T, query_q, target, metric,
                                   layers, **kw)
            assert e == pytest.approx(e_ref, rel=_TOL_F64), kw
            np.testing.assert_allclose(g, g_ref, rtol=0, atol=_TOL_F64 * np.max(np.abs(g_ref)))


@pytest.mark.parametrize("layers,metric", _CASES)
def test_fused_float32_as_accurate_as_reference(layers, metric):
    with jax.enable_x64(True):
        params, latent, query_q, target, T = _problem(jnp.float64, layers)
        e64, g64 = _value_and_grad("reference", params, _CFG, latent, T, query_q, target, metric,
                                   layers)
    params, latent, query_q, target, T = _problem(jnp.float32, layers)
    e_ref, g_ref = _value_and_grad("reference", params, _CFG, latent, T, query_q, target, metric,
                                   layers)
    scale = np.max(np.abs(g64))
    ref_err = np.max(np.abs(g_ref - g64)) / scale
    # Chunked (the float64 test shows chunks change nothing but rounding).
    e, g = _value_and_grad("fused", params, _CFG, latent, T, query_q, target, metric, layers,
                           point_chunk=4)
    assert e == pytest.approx(e64, rel=_TOL_F32)
    assert e_ref == pytest.approx(e64, rel=_TOL_F32)
    err = np.max(np.abs(g - g64)) / scale
    assert err <= _F32_GRAD_FACTOR * ref_err + 1e-5, (err, ref_err)


@pytest.mark.parametrize("metric", fields.METRICS)
def test_bf16_energy_close_to_float32(metric):
    """bf16 matmuls change the energy by less than one bf16 rounding of it, and do change it."""
    params, latent, query_q, target, T = _problem(jnp.float32, "all", n_query=50)
    e32, g32 = _value_and_grad("fused", params, _CFG, latent, T, query_q, target, metric, "all")
    e16, g16 = _value_and_grad("fused", params, _CFG, latent, T, query_q, target, metric, "all",
                               precision="bf16")
    assert e16 != e32  # the bf16 path is really taken
    assert abs(e16 - e32) <= _TOL_BF16_REL * e32
    # The optimiser follows the gradient's direction: it must stay close (sign flips of the l1
    # terms at near-zero differences make single entries noisy; cosine 0.99 is 8 degrees).
    cos = float(np.sum(g16 * g32) / (np.linalg.norm(g16) * np.linalg.norm(g32)))
    assert cos > 0.99, cos


def test_bf16_gradients_wrt_weights_under_vmap():
    """The bf16 products' custom VJP also gives the weights' gradient (vmapped over poses, as in
    training through the energy): close in direction to float32's (cosine 0.99, as above)."""
    params, latent, query_q, target, T = _problem(jnp.float32, "all", n_query=30)
    T_batch = jnp.stack([T, T.at[:3, 3].add(0.01), T.at[:3, 3].add(-0.01)])

    def grads(precision):
        def loss(p):
            return jnp.sum(jax.vmap(lambda T: fused_energy.fused_pose_energy(
                p, _CFG, latent, T, query_q, target, "l2", "all", precision))(T_batch))
        g = jax.jit(jax.grad(loss))(params)
        return np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(g)])

    g32, g16 = grads("float32"), grads("bf16")
    assert g16.dtype == np.float32 and np.all(np.isfinite(g16))
    assert float(g16 @ g32 / (np.linalg.norm(g16) * np.linalg.norm(g32))) > 0.99


def test_shipped_weights_fused_matches_reference():
    """The trained reference-size network: fused float32 and bf16 against the reference."""
    net_cfg, params = pretrained.load_pretrained()
    params_d, latent, query_q, target, T = _problem(jnp.float32, "all", params=params,
                                                   cfg=net_cfg, n_query=20)
    e_ref, g_ref = _value_and_grad("reference", params_d, net_cfg, latent, T, query_q, target,
                                   "l1", "all")
    e, g = _value_and_grad("fused", params_d, net_cfg, latent, T, query_q, target, "l1", "all",
                           point_chunk=8)
    e16, _ = _value_and_grad("fused", params_d, net_cfg, latent, T, query_q, target, "l1", "all",
                             precision="bf16")
    assert e_ref > 1e-4
    assert e == pytest.approx(e_ref, rel=_TOL_F32)
    # float32 through the 256-wide net on 20 points: ~1e-7 of the largest entry seen.
    np.testing.assert_allclose(g, g_ref, rtol=0, atol=1e-4 * np.max(np.abs(g_ref)))
    assert abs(e16 - e_ref) <= _TOL_BF16_REL * e_ref


def test_batched_and_selected_energies():
    """batched_pose_energy (vmap and pose chunks) and the EnergyConfig dispatch equal a loop."""
    params, latent, query_q, target, _ = _problem(jnp.float32, "all")
    rng = np.random.default_rng(7)
    T_batch = jnp.asarray(
        np.stack([_make_T(_rot(rng), rng.uniform(0.1, 0.3, 3)) for _ in range(5)]), jnp.float32)
    cfg_fused = EnergyConfig(impl="fused", point_chunk=6)
    loop = np.array([float(fields.pose_energy(params, _CFG, latent, T, query_q, target))
                     for T in T_batch])
    for energy, chunk in ((None, None), (cfg_fused, None), (cfg_fused, 2)):
        got = jax.jit(lambda Tb, e=energy, c=chunk: fused_energy.batched_pose_energy(
            params, _CFG, latent, Tb, query_q, target, energy=e, chunk_size=c))(T_batch)
        np.testing.assert_allclose(np.asarray(got), loop, rtol=_TOL_F32)
    assert np.ptp(loop) > 1e-4


def test_pose_opt_with_fused_energy_follows_reference():
    """A few optimiser iterations through either energy give the same poses (float32)."""
    params, latent, query_q, target, _ = _problem(jnp.float32, "all")
    cfg_opt = pose_opt.PoseOptConfig(n_starts=4, n_iters=5)

    def solve(energy):
        def energy_fn(T):
            return fused_energy.pose_energy(params, _CFG, latent, T, query_q, target,
                                            energy=energy)
        return jax.jit(lambda k: pose_opt.optimize_poses(energy_fn, k, latent.center_world,
                                                         cfg_opt))(jax.random.key(3))

    ref, fused = solve(EnergyConfig()), solve(EnergyConfig(impl="fused", point_chunk=5))
    np.testing.assert_allclose(np.asarray(fused.energy_all), np.asarray(ref.energy_all),
                               rtol=1e-4)
    np.testing.assert_allclose(np.asarray(fused.T_all), np.asarray(ref.T_all), atol=1e-5)


def test_energy_config_checks_and_policy_default():
    assert policy.PolicyConfig().energy == EnergyConfig(impl="reference", precision="float32")
    for bad in ({"impl": "triton"}, {"precision": "fp16"}, {"impl": "fused", "point_chunk": 0},
                {"precision": "bf16"}, {"point_chunk": 10}):
        with pytest.raises(ValueError, match="EnergyConfig"):
            EnergyConfig(**bad)
    params, latent, query_q, target, T = _problem(jnp.float32, "all")
    with pytest.raises(ValueError, match="target must have shape"):
        fused_energy.fused_pose_energy(params, _CFG, latent, T, query_q, target[:, :5])
    with pytest.raises(ValueError, match="precision"):
        fused_energy.fused_pose_energy(params, _CFG, latent, T, query_q, target, precision="x")
