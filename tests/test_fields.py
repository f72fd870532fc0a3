"""Descriptor fields: pose descriptors are point descriptors of the moved query points; the pose
energy is SE(3)-invariant, has finite gradients that match finite differences, and its batched,
chunked and demo-averaged forms equal plain loops."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ndfjax import fields, occnet
from ndfjax.occnet import OccNetConfig

_CFG = OccNetConfig.tiny()
_PARAMS = occnet.init(jax.random.PRNGKey(0), _CFG)
_N_POINTS, _N_QUERY = 40, 12
# Unit descriptors, float32 through ~10 layers: errors ~1e-6 observed, 1e-5 leaves margin.
_TOL_F32 = 1e-5
# float64 central differences, h = 1e-6, on a piecewise-smooth energy (ReLU/VN/abs kinks are
# almost surely not within h of the evaluation point): truncation ~1e-10, rounding ~1e-10.
_FD_H = 1e-6
_TOL_FD = 1e-6


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def _rodrigues(axis: np.ndarray, angle: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * (K @ K)


def _make_T(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _hat(w):
    return jnp.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _exp_series(w, n_terms: int = 16):
    """exp(hat(w)) by its power series: smooth everywhere (no 1/|w|), accurate for |w| <= 1."""
    A = _hat(w)
    term, out = jnp.eye(3, dtype=w.dtype), jnp.eye(3, dtype=w.dtype)
    for n in range(1, n_terms):
        term = term @ A / n
        out = out + term
    return out


def _perturb(T0, xi):
    """T0 composed with a local tangent increment xi = (omega (3,), v (3,))."""
    dT = jnp.eye(4, dtype=xi.dtype).at[:3, :3].set(_exp_series(xi[:3])).at[:3, 3].set(xi[3:])
    return T0 @ dT


# Jitted once at module level so tests reuse compilations (eager op-by-op dispatch is slow).
_encode = jax.jit(lambda p, c: occnet.encode(p, _CFG, c))
_pose_desc = jax.jit(lambda p, lat, T, q: fields.pose_descriptor(p, _CFG, lat, T, q))
_point_desc = jax.jit(lambda p, lat, x: fields.point_descriptor_field(p, _CFG, lat, x))
_energy = jax.jit(
    lambda p, lat, T, q, tgt, metric: fields.pose_energy(p, _CFG, lat, T, q, tgt, metric),
    static_argnames="metric",
)


def _energy_of_xi(params, lat, T0, xi, query_q, target, metric):
    return fields.pose_energy(params, _CFG, lat, _perturb(T0, xi), query_q, target, metric)


_energy_xi = jax.jit(_energy_of_xi, static_argnames="metric")
_grad_energy_xi = jax.jit(jax.grad(_energy_of_xi, argnums=3), static_argnames="metric")


def _scene():
    rng = np.random.default_rng(5)
    cloud = rng.standard_normal((_N_POINTS, 3)) * np.array([0.07, 0.05, 0.04]) + [0.2, 0.1, 0.1]
    query_q = rng.uniform(-0.04, 0.04, (_N_QUERY, 3))
    T_world_q = _make_T(_random_rotation(rng), [0.22, 0.08, 0.12])
    return (
        jnp.asarray(cloud, jnp.float32),
        jnp.asarray(query_q, jnp.float32),
        jnp.asarray(T_world_q, jnp.float32),
    )


def _target(query_q):
    """A target from another pose of the same scene (so energies are O(descriptor spread))."""
    cloud, _, _ = _scene()
    lat = _encode(_PARAMS, cloud)
    T = jnp.asarray(
        _make_T(_rodrigues(np.array([0.0, 0.0, 1.0]), 0.7), [0.18, 0.12, 0.1]), jnp.float32
    )
    return _pose_desc(_PARAMS, lat, T, query_q)


def test_pose_descriptor_is_point_descriptor_of_moved_points():
    cloud, query_q, T = _scene()
    lat = _encode(_PARAMS, cloud)
    moved = np.asarray(query_q) @ np.asarray(T)[:3, :3].T + np.asarray(T)[:3, 3]
    expected = np.stack([np.asarray(_point_desc(_PARAMS, lat, jnp.asarray(x))) for x in moved])
    got = _pose_desc(_PARAMS, lat, T, query_q)
    assert got.shape == (_N_QUERY, occnet.descriptor_dim(_CFG, "all"))
    np.testing.assert_allclose(np.asarray(got), expected, atol=_TOL_F32)


@pytest.mark.parametrize("metric", ["l1", "l2"])
def test_energy_metric_definitions(metric):
    """l1 = mean |diff| over Q*D entries; l2 = mean over points of the squared L2 distance."""
    cloud, query_q, T = _scene()
    lat = _encode(_PARAMS, cloud)
    target = _target(query_q)
    desc = np.asarray(_pose_desc(_PARAMS, lat, T, query_q), np.float64)
    diff = desc - np.asarray(target, np.float64)
    expected = np.abs(diff).mean() if metric == "l1" else (diff**2).sum(-1).mean()
    got = float(_energy(_PARAMS, lat, T, query_q, target, metric))
    assert got == pytest.approx(expected, rel=1e-5)
    assert expected > 1e-3  # the target really differs from the descriptor at T


def test_energy_invariant_under_moving_scene_and_pose():
    """E(G T | G P) = E(T | P) for SE(3) transforms G (random, near-identity, near-180)."""
    cloud, query_q, T = _scene()
    target = _target(query_q)
    e0 = _energy(_PARAMS, _encode(_PARAMS, cloud), T, query_q, target, "l1")
    rng = np.random.default_rng(6)
    axis = rng.standard_normal(3)
    for R in (_random_rotation(rng), _rodrigues(axis, 1e-4), _rodrigues(axis, np.pi - 1e-4)):
        G = jnp.asarray(_make_T(R, rng.uniform(-0.5, 0.5, 3)), jnp.float32)
        cloud_g = cloud @ G[:3, :3].T + G[:3, 3]
        e_g = _energy(_PARAMS, _encode(_PARAMS, cloud_g), G @ T, query_q, target, "l1")
        assert abs(float(e_g - e0)) < _TOL_F32


def test_energy_gradient_finite_float32_at_identity():
    """Tangent gradient at the identity pose (and at xi = 0 of a general pose) is finite."""
    cloud, query_q, T = _scene()
    lat = _encode(_PARAMS, cloud)
    target = _target(query_q)
    for T0 in (jnp.eye(4), T):
        for metric in ("l1", "l2"):
            g = _grad_energy_xi(_PARAMS, lat, T0, jnp.zeros(6), query_q, target, metric)
            assert bool(jnp.all(jnp.isfinite(g))), (metric, g)
            assert float(jnp.max(jnp.abs(g))) > 0.0
    g_params = jax.jit(
        jax.grad(
            lambda p: fields.pose_energy(p, _CFG, occnet.encode(p, _CFG, cloud), T, query_q, target)
        )
    )(_PARAMS)
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree_util.tree_leaves(g_params))


@pytest.mark.parametrize("metric", ["l1", "l2"])
@pytest.mark.parametrize("at_identity", [True, False], ids=["identity", "general"])
def test_energy_gradient_matches_finite_differences(metric, at_identity):
    """jax.grad w.r.t. the 6-vector tangent increment vs central differences, in float64."""
    cloud, query_q, T = _scene()
    with jax.enable_x64(True):
        params = jax.tree_util.tree_map(lambda a: a.astype(jnp.float64), _PARAMS)
        cloud, query_q = cloud.astype(jnp.float64), query_q.astype(jnp.float64)
        target = _target(query_q.astype(jnp.float32)).astype(jnp.float64)
        lat = _encode(params, cloud)
        T0 = jnp.eye(4, dtype=jnp.float64) if at_identity else T.astype(jnp.float64)
        xi0 = (
            jnp.asarray([0.0] * 6)
            if at_identity
            else jnp.asarray([0.1, -0.2, 0.05, 0.01, 0.0, -0.02])
        )

        def energy(xi):
            return _energy_xi(params, lat, T0, xi, query_q, target, metric)

        g = np.asarray(_grad_energy_xi(params, lat, T0, xi0, query_q, target, metric))
        fd = np.array(
            [
                (float(energy(xi0.at[i].add(_FD_H))) - float(energy(xi0.at[i].add(-_FD_H))))
                / (2 * _FD_H)
                for i in range(6)
            ]
        )
        assert np.max(np.abs(g)) > 1e-4
        np.testing.assert_allclose(g, fd, atol=_TOL_FD, rtol=1e-4)


def test_batched_energy_equals_loop_and_chunks():
    cloud, query_q, T = _scene()
    lat = _encode(_PARAMS, cloud)
    target = _target(query_q)
    rng = np.random.default_rng(7)
    T_batch = jnp.asarray(
        np.stack([_make_T(_random_rotation(rng), rng.uniform(0.0, 0.3, 3)) for _ in range(5)]),
        jnp.float32,
    )
    for metric in ("l1", "l2"):
        loop = np.array(
            [float(_energy(_PARAMS, lat, Tb, query_q, target, metric)) for Tb in T_batch]
        )
        batched = jax.jit(
            fields.batched_pose_energy, static_argnums=1, static_argnames=("metric", "chunk_size")
        )
        vmapped = batched(_PARAMS, _CFG, lat, T_batch, query_q, target, metric=metric)
        chunked = batched(_PARAMS, _CFG, lat, T_batch, query_q, target, metric=metric, chunk_size=2)
        np.testing.assert_allclose(np.asarray(vmapped), loop, rtol=1e-5)
        np.testing.assert_allclose(np.asarray(chunked), loop, rtol=1e-5)
        assert np.ptp(loop) > 1e-4  # different poses, different energies


def test_many_poses_one_jit_call():
    """512 poses x 100 query points in one jit call (the shape of the 4096 x 500 use, smaller)."""
    cloud, _, _ = _scene()
    lat = _encode(_PARAMS, cloud)
    rng = np.random.default_rng(8)
    query_q = jnp.asarray(rng.uniform(-0.04, 0.04, (100, 3)), jnp.float32)
    target = _target(query_q)
    T_batch = (
        jnp.tile(jnp.eye(4), (512, 1, 1))
        .at[:, :3, 3]
        .set(jnp.asarray(rng.uniform(0.0, 0.3, (512, 3)), jnp.float32))
    )
    fn = jax.jit(
        lambda lat, T_b: fields.batched_pose_energy(
            _PARAMS, _CFG, lat, T_b, query_q, target, chunk_size=128
        )
    )
    e = fn(lat, T_batch)
    assert e.shape == (512,) and bool(jnp.all(jnp.isfinite(e)))
    np.testing.assert_allclose(
        float(e[3]),
        float(_energy(_PARAMS, lat, T_batch[3], query_q, target, "l1")),
        rtol=1e-5,
    )


def test_target_descriptor_is_mean_over_demos():
    cloud, query_q, T = _scene()
    rng = np.random.default_rng(9)
    clouds, poses = [], []
    for _ in range(3):
        G = _make_T(_random_rotation(rng), rng.uniform(-0.2, 0.2, 3))
        clouds.append(np.asarray(cloud) @ G[:3, :3].T + G[:3, 3] + rng.normal(0, 0.01, cloud.shape))
        poses.append(G @ np.asarray(T))
    clouds = jnp.asarray(np.stack(clouds), jnp.float32)
    poses = jnp.asarray(np.stack(poses), jnp.float32)
    got = jax.jit(lambda c, p: fields.target_descriptor(_PARAMS, _CFG, c, p, query_q))(
        clouds, poses
    )
    expected = np.mean(
        [
            np.asarray(_pose_desc(_PARAMS, _encode(_PARAMS, c), Tk, query_q))
            for c, Tk in zip(clouds, poses, strict=True)
        ],
        axis=0,
    )
    assert got.shape == (_N_QUERY, occnet.descriptor_dim(_CFG))
    np.testing.assert_allclose(np.asarray(got), expected, atol=_TOL_F32)


def test_bad_arguments_raise():
    cloud, query_q, T = _scene()
    lat = _encode(_PARAMS, cloud)
    target = _target(query_q)
    with pytest.raises(ValueError, match="metric"):
        fields.pose_energy(_PARAMS, _CFG, lat, T, query_q, target, metric="cosine")
    with pytest.raises(ValueError, match="target must have shape"):
        fields.pose_energy(_PARAMS, _CFG, lat, T, query_q, target[:, :5])
    with pytest.raises(ValueError, match="T_world_q"):
        fields.pose_descriptor(_PARAMS, _CFG, lat, T[:3], query_q)
    with pytest.raises(ValueError, match="query_pts_q"):
        fields.pose_descriptor(_PARAMS, _CFG, lat, T, query_q[:, :2])
    with pytest.raises(ValueError, match="NaN"):
        bad = jnp.stack([cloud, cloud.at[0, 0].set(jnp.nan)])
        fields.target_descriptor(_PARAMS, _CFG, bad, jnp.stack([T, T]), query_q)
    with pytest.raises(ValueError, match="chunk_size"):
        fields.batched_pose_energy(_PARAMS, _CFG, lat, T[None], query_q, target, chunk_size=0)
