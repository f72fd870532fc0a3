"""VN-OccNet: SE(3) equivariance of latent, occupancy and descriptors; kNN; input validation;
sizes at the default (reference) configuration via jax.eval_shape (no compute)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ndfjax import occnet
from ndfjax.occnet import OccNetConfig
from tests.rotations import random_rotation as _random_rotation
from tests.rotations import rodrigues as _rodrigues

# Descriptors are unit vectors, occupancies in [0, 1]; float32 through ~10 layers (encoder and
# decoder of the tiny net) with O(1-10) activations: observed errors ~1e-6, 1e-4 leaves margin.
_TOL_DESC = 1e-4
_TOL_OCC = 1e-4
# At initialisation the latent is small (|z| ~ 1e-3: the mean over a centred cloud cancels the
# part of the per-point features that is linear in x), while float32 rounding of the O(1)
# per-point features (~1e-7) survives that mean; 1e-6 absolute is well above that rounding and
# far below |z| (checked to be > 1e-5, so the comparison is not trivially true).
_TOL_LATENT_ABS = 1e-6
# Same comparisons in float64: only rounding at ~1e-16 remains.
_TOL_X64 = 1e-10
_N_POINTS, _N_QUERY = 48, 16

_CFG = OccNetConfig.tiny()
_PARAMS = occnet.init(jax.random.PRNGKey(0), _CFG)


def _transforms() -> list[tuple[str, np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(1)
    axis = rng.standard_normal(3)
    return [
        ("random_a", _random_rotation(rng), rng.uniform(-0.5, 0.5, 3)),
        ("random_b", _random_rotation(rng), rng.uniform(-0.5, 0.5, 3)),
        ("near_identity", _rodrigues(axis, 1e-4), rng.uniform(-0.5, 0.5, 3)),
        ("near_180", _rodrigues(axis, np.pi - 1e-4), rng.uniform(-0.5, 0.5, 3)),
        ("exact_180", _rodrigues(rng.standard_normal(3), np.pi), np.zeros(3)),
    ]


def _cloud_and_queries():
    """An anisotropic object-sized cloud (metres) away from the origin, and queries around it."""
    rng = np.random.default_rng(2)
    cloud = rng.standard_normal((_N_POINTS, 3)) * np.array([0.08, 0.05, 0.03]) + [0.3, -0.1, 0.2]
    query = cloud[:_N_QUERY] + rng.standard_normal((_N_QUERY, 3)) * 0.02
    return jnp.asarray(cloud, jnp.float32), jnp.asarray(query, jnp.float32)


_encode = jax.jit(lambda p, c: occnet.encode(p, _CFG, c))
_desc = jax.jit(lambda p, lat, x: occnet.point_descriptor_batch(p, _CFG, lat, x))
_occ = jax.jit(lambda p, lat, x: occnet.occupancy_batch(p, _CFG, lat, x))


@pytest.mark.parametrize("name,R,t", _transforms(), ids=lambda x: x if isinstance(x, str) else "")
def test_se3_equivariance(name, R, t):
    """z(RP+t) = z(P) R^T, center -> R c + t, f(Rx+t | RP+t) = f(x|P), occupancy likewise."""
    cloud, query = _cloud_and_queries()
    R32, t32 = jnp.asarray(R, jnp.float32), jnp.asarray(t, jnp.float32)
    lat = _encode(_PARAMS, cloud)
    lat_moved = _encode(_PARAMS, cloud @ R32.T + t32)

    assert float(jnp.max(jnp.abs(lat.z))) > 1e-5
    z_err = float(jnp.max(jnp.abs(lat_moved.z - lat.z @ R32.T)))
    assert z_err < _TOL_LATENT_ABS, (name, z_err)
    c_err = float(jnp.max(jnp.abs(lat_moved.center_world - (R32 @ lat.center_world + t32))))
    assert c_err < 1e-5, (name, c_err)

    query_moved = query @ R32.T + t32
    d_err = float(
        jnp.max(jnp.abs(_desc(_PARAMS, lat_moved, query_moved) - _desc(_PARAMS, lat, query)))
    )
    assert d_err < _TOL_DESC, (name, d_err)
    o_err = float(
        jnp.max(jnp.abs(_occ(_PARAMS, lat_moved, query_moved) - _occ(_PARAMS, lat, query)))
    )
    assert o_err < _TOL_OCC, (name, o_err)


def test_se3_equivariance_float64():
    """In float64 the equivariance is exact up to rounding: latent, descriptors, occupancy."""
    cloud, query = _cloud_and_queries()
    with jax.enable_x64(True):
        params = jax.tree_util.tree_map(lambda a: a.astype(jnp.float64), _PARAMS)
        cloud, query = cloud.astype(jnp.float64), query.astype(jnp.float64)
        lat = occnet.encode(params, _CFG, cloud)
        desc = occnet.point_descriptor_batch(params, _CFG, lat, query)
        occ = occnet.occupancy_batch(params, _CFG, lat, query)
        for name, R, t in _transforms():
            R, t = jnp.asarray(R), jnp.asarray(t)
            lat_moved = occnet.encode(params, _CFG, cloud @ R.T + t)
            q_moved = query @ R.T + t
            z_err = float(jnp.max(jnp.abs(lat_moved.z - lat.z @ R.T)))
            assert z_err < _TOL_X64 * float(jnp.max(jnp.abs(lat.z))), name  # relative to |z|
            d_moved = occnet.point_descriptor_batch(params, _CFG, lat_moved, q_moved)
            assert float(jnp.max(jnp.abs(d_moved - desc))) < _TOL_X64, name
            o_moved = occnet.occupancy_batch(params, _CFG, lat_moved, q_moved)
            assert float(jnp.max(jnp.abs(o_moved - occ))) < _TOL_X64, name


def test_descriptor_depends_on_query_and_cloud():
    """Guards the equivariance test against a trivially constant network."""
    cloud, query = _cloud_and_queries()
    lat = _encode(_PARAMS, cloud)
    d = _desc(_PARAMS, lat, query)
    assert float(jnp.max(jnp.abs(d[0] - d[1]))) > 1e-3
    lat_other = _encode(_PARAMS, cloud * jnp.array([1.5, 1.0, 0.7]))
    assert float(jnp.max(jnp.abs(_desc(_PARAMS, lat_other, query) - d))) > 1e-3
    np.testing.assert_allclose(np.linalg.norm(np.asarray(d), axis=-1), 1.0, rtol=1e-5)


def test_knn_includes_self_and_matches_bruteforce():
    """The kNN neighbourhood is the k nearest points including the point itself."""
    cloud, _ = _cloud_and_queries()
    x = cloud * _CFG.scale
    feat = occnet._knn_edge_features(x, _CFG.k)  # (N, k, 3, 3)
    x_np = np.asarray(x, np.float64)
    d2 = ((x_np[:, None] - x_np[None]) ** 2).sum(-1)
    nbr = np.argsort(d2, axis=1)[:, : _CFG.k]
    assert np.all(nbr[:, 0] == np.arange(len(x_np)))
    x_j = np.asarray(feat[:, :, 0] + feat[:, :, 1])  # (x_j - x_i) + x_i
    np.testing.assert_allclose(np.sort(x_j[..., 0], 1), np.sort(x_np[nbr][..., 0], 1), atol=1e-5)
    np.testing.assert_allclose(
        np.asarray(feat[:, :, 2]), np.cross(x_np[nbr], x_np[:, None]), atol=1e-4
    )


def test_batch_functions_match_single_point():
    cloud, query = _cloud_and_queries()
    lat = occnet.encode(_PARAMS, _CFG, cloud)
    for i in (0, 5):
        np.testing.assert_allclose(
            np.asarray(occnet.point_descriptor(_PARAMS, _CFG, lat, query[i], "last")),
            np.asarray(occnet.point_descriptor_batch(_PARAMS, _CFG, lat, query, "last")[i]),
            atol=1e-6,
        )
        np.testing.assert_allclose(
            float(occnet.occupancy(_PARAMS, _CFG, lat, query[i])),
            float(occnet.occupancy_batch(_PARAMS, _CFG, lat, query)[i]),
            atol=1e-6,
        )


def test_descriptor_layer_choices():
    """'first' is the invariant input block, 'last' the last block; 'all' contains both."""
    cloud, query = _cloud_and_queries()
    lat = occnet.encode(_PARAMS, _CFG, cloud)
    acts, _ = occnet._decoder_activations(_PARAMS, _CFG, lat, query[0])
    full = jnp.concatenate(acts)
    for layers, raw in (("all", full), ("first", acts[0]), ("last", acts[-1])):
        d = occnet.point_descriptor(_PARAMS, _CFG, lat, query[0], layers)
        assert d.shape == (occnet.descriptor_dim(_CFG, layers),)
        np.testing.assert_allclose(np.asarray(d), np.asarray(raw / jnp.linalg.norm(raw)), atol=1e-6)
    with pytest.raises(ValueError, match="layers"):
        occnet.point_descriptor(_PARAMS, _CFG, lat, query[0], "middle")


def test_default_sizes_via_eval_shape():
    """Reference sizes at defaults, with no compute: 2049/513/256-dim descriptors, (256, 3)
    latent, and 1,757,185 parameters (the reference's ~1.76 M; summed by hand from the layer
    sizes in occnet's module docstring: encoder 901,888 + decoder 855,297)."""
    cfg = OccNetConfig()
    assert occnet.descriptor_dim(cfg, "all") == 2049
    assert occnet.descriptor_dim(cfg, "first") == 513
    assert occnet.descriptor_dim(cfg, "last") == 256
    params = jax.eval_shape(lambda: occnet.init(jax.random.PRNGKey(0), cfg))
    assert occnet.param_count(params) == 1_757_185
    cloud = jax.ShapeDtypeStruct((1500, 3), jnp.float32)
    lat = jax.eval_shape(lambda p, c: occnet.encode(p, cfg, c), params, cloud)
    assert lat.z.shape == (256, 3) and lat.center_world.shape == (3,)
    query = jax.ShapeDtypeStruct((500, 3), jnp.float32)
    desc = jax.eval_shape(
        lambda p, lat, q: occnet.point_descriptor_batch(p, cfg, lat, q), params, lat, query
    )
    assert desc.shape == (500, 2049)
    occ = jax.eval_shape(
        lambda p, lat, q: occnet.occupancy_batch(p, cfg, lat, q), params, lat, query
    )
    assert occ.shape == (500,)


def test_param_count_tiny_matches_layer_sizes():
    """param_count equals the sum over layers written out for the tiny config."""
    h, c, d, k_enc, k_dec = 8, 8, 16, 2, 2
    enc = 3 * h * 2 + h * 2 * h + k_enc * (2 * h * 2 * h + 2 * h * h + h * h + h * h + 2 * h * h)
    enc += h * h + h * c
    dec = c * c + ((2 * c + 1) * d + d) + k_dec * 2 * (d * d + d) + (d + 1)
    assert occnet.param_count(_PARAMS) == enc + dec


_BAD_CLOUDS = [
    ("empty", np.zeros((0, 3), np.float32), "empty"),
    ("nan", np.where(np.arange(30)[:, None] == 3, np.nan, 0.1 * np.ones((30, 3))), "NaN"),
    ("inf", np.where(np.arange(30)[:, None] == 3, np.inf, 0.1 * np.ones((30, 3))), "inf"),
    ("too_few", np.ones((_CFG.k - 1, 3), np.float32), "at least k"),
    ("wrong_shape_2d", np.ones((30, 2), np.float32), r"shape \(N, 3\)"),
    ("wrong_shape_3d", np.ones((2, 30, 3), np.float32), r"shape \(N, 3\)"),
    ("int_dtype", np.ones((30, 3), np.int32), "floating point"),
    ("list", [[0.0, 0.0, 0.0]] * 30, "array"),
]


@pytest.mark.parametrize("name,cloud,msg", _BAD_CLOUDS, ids=[b[0] for b in _BAD_CLOUDS])
def test_bad_cloud_raises(name, cloud, msg):
    if isinstance(cloud, np.ndarray) and np.issubdtype(cloud.dtype, np.floating):
        cloud = cloud.astype(np.float32)
    with pytest.raises(ValueError, match=msg):
        occnet.encode(_PARAMS, _CFG, cloud)


def test_exactly_k_points_accepted_and_jax_arrays_checked():
    """k points suffice (self is a neighbour); NaN inside a jax.Array is caught too."""
    rng = np.random.default_rng(3)
    lat = occnet.encode(_PARAMS, _CFG, jnp.asarray(rng.standard_normal((_CFG.k, 3)), jnp.float32))
    assert bool(jnp.all(jnp.isfinite(lat.z)))
    bad = jnp.asarray(rng.standard_normal((20, 3)), jnp.float32).at[4, 1].set(jnp.nan)
    with pytest.raises(ValueError, match="NaN"):
        occnet.encode(_PARAMS, _CFG, bad)


def test_validation_under_jit():
    """Under jit, value checks are skipped (no tracer error) but shape checks still raise."""
    cloud, _ = _cloud_and_queries()
    lat = _encode(_PARAMS, cloud)
    assert lat.z.shape == (_CFG.latent_dim, 3)
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        _encode(_PARAMS, jnp.ones((30, 2)))
    with pytest.raises(ValueError, match="x_world"):
        occnet.occupancy(_PARAMS, _CFG, lat, jnp.ones((2, 3)))
