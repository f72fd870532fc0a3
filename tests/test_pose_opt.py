"""Tests of ndfjax.pose_opt: recovery of a known pose on a synthetic point-matching energy (no
network), pruning, trajectories, config validation, no recompilation, and recovery of a moved
object's pose through a randomly initialised occupancy network's descriptor field."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ndfjax import pose_opt, se3

# Pose tolerances on the noise-free synthetic energy (float32 optimum is far tighter).
_ROT_TOL_RAD = 1e-3
_TRANS_TOL_M = 1e-4


def _synthetic_problem(seed):
    """Asymmetric points in frame q, a known pose, and the squared-distance energy to it."""
    rng = np.random.default_rng(seed)
    pts_q = jnp.asarray(rng.normal(size=(12, 3)) * np.array([0.1, 0.05, 0.02]), jnp.float32)
    key = jax.random.key(seed)
    T_true = se3.make_T(se3.random_rotation(key), jnp.asarray(rng.uniform(-0.5, 0.5, 3)))
    target = se3.transform_points(T_true, pts_q)

    def energy_fn(T):
        return jnp.mean(jnp.sum((se3.transform_points(T, pts_q) - target) ** 2, axis=-1))

    center = jnp.mean(target, axis=0)
    return energy_fn, T_true, center


def _pose_errors(T_all, T_true):
    rot = jax.vmap(lambda T: se3.geodesic_distance(T[:3, :3], T_true[:3, :3]))(T_all)
    trans = jnp.linalg.norm(T_all[:, :3, 3] - T_true[:3, 3], axis=-1)
    return np.asarray(rot), np.asarray(trans)


@pytest.mark.parametrize("parametrisation", ["left", "right"])
def test_recovers_known_pose_on_synthetic_energy(parametrisation):
    energy_fn, T_true, center = _synthetic_problem(0)
    # lr 3e-2 rad (or m) per step: at the reference's 1e-2, starts ~pi away need most of 1000
    # steps just to travel there (measured: 0.3 of 16 starts within tolerance after 1000 steps).
    cfg = pose_opt.PoseOptConfig(
        n_starts=16, n_iters=1000, lr=3e-2, parametrisation=parametrisation
    )
    res = jax.jit(lambda key: pose_opt.optimize_poses(energy_fn, key, center, cfg))(
        jax.random.key(1)
    )
    rot, trans = _pose_errors(res.T_all, T_true)
    ok = (rot < _ROT_TOL_RAD) & (trans < _TRANS_TOL_M)
    assert ok.mean() >= 0.75, (rot, trans)
    # The best start is one of the recovered ones, and its energy is the final energy.
    assert ok[int(res.best_index)]
    np.testing.assert_allclose(
        float(res.best_energy), float(energy_fn(res.best_T)), rtol=1e-5, atol=1e-12
    )
    np.testing.assert_allclose(np.asarray(res.best_T), np.asarray(res.T_all[res.best_index]))
    assert float(res.best_energy) == float(np.min(np.asarray(res.energy_all)))
    # Outputs are rigid transforms.
    R = np.asarray(res.T_all[:, :3, :3], np.float64)
    np.testing.assert_allclose(
        R @ np.transpose(R, (0, 2, 1)), np.broadcast_to(np.eye(3), R.shape), atol=1e-5
    )
    np.testing.assert_allclose(np.asarray(res.T_all[:, 3]), np.tile([0, 0, 0, 1.0], (16, 1)))


def test_trajectory_records_energy_before_each_update_and_decreases():
    energy_fn, _, center = _synthetic_problem(1)
    cfg = pose_opt.PoseOptConfig(n_starts=4, n_iters=200, record_trajectory=True)
    res = jax.jit(lambda key: pose_opt.optimize_poses(energy_fn, key, center, cfg))(
        jax.random.key(2)
    )
    traj = np.asarray(res.energy_traj)
    assert traj.shape == (4, 200)
    assert np.all(np.isfinite(traj))
    assert np.all(traj[:, -1] < traj[:, 0])
    # energy_all is evaluated after the last update, so it is not the last trajectory entry.
    assert np.all(np.asarray(res.energy_all) <= traj[:, -1] + 1e-6)
    no_traj = pose_opt.optimize_poses(
        energy_fn, jax.random.key(2), center, pose_opt.PoseOptConfig(n_starts=2, n_iters=3)
    )
    assert no_traj.energy_traj is None


def test_starts_begin_in_the_translation_box_with_uniform_rotations():
    # With one iteration and a zero gradient (constant energy), Adam's update is 0, so the final
    # poses are the initial ones.
    center = jnp.array([0.3, -0.2, 0.5])
    cfg = pose_opt.PoseOptConfig(n_starts=2000, n_iters=1, init_trans_m=0.05)
    res = pose_opt.optimize_poses(lambda T: 0.0 * jnp.sum(T), jax.random.key(3), center, cfg)
    offsets = np.asarray(res.T_all[:, :3, 3] - center)
    assert np.all(np.abs(offsets) <= 0.05 + 1e-7)
    # Symmetric box: mean offset near 0 (std of the mean = 0.05/sqrt(3)/sqrt(2000) = 6.5e-4).
    assert np.max(np.abs(offsets.mean(axis=0))) < 5 * 6.5e-4
    # Haar-uniform base rotations: E[trace] = 0, std 1.
    tr = np.trace(np.asarray(res.T_all[:, :3, :3]), axis1=1, axis2=2)
    assert abs(tr.mean()) < 5 / np.sqrt(2000)


def test_pruning_keeps_the_best_starts_and_continues_them():
    energy_fn, T_true, center = _synthetic_problem(2)
    cfg = pose_opt.PoseOptConfig(
        n_starts=32, n_iters=1000, lr=3e-2, prune_to=4, prune_after=100, record_trajectory=True
    )
    res = jax.jit(lambda key: pose_opt.optimize_poses(energy_fn, key, center, cfg))(
        jax.random.key(4)
    )
    assert res.T_all.shape == (4, 4, 4)
    assert res.energy_traj.shape == (4, 1000)
    rot, trans = _pose_errors(res.T_all, T_true)
    assert np.all(rot < _ROT_TOL_RAD) and np.all(trans < _TRANS_TOL_M), (rot, trans)
    # The survivors are the 4 lowest of the 32 at iteration 100: compare against the unpruned run
    # with the same key (same starts, same first 100 iterations).
    full = pose_opt.PoseOptConfig(n_starts=32, n_iters=101, lr=3e-2, record_trajectory=True)
    res_full = jax.jit(lambda key: pose_opt.optimize_poses(energy_fn, key, center, full))(
        jax.random.key(4)
    )
    e100 = np.asarray(res_full.energy_traj[:, 100])
    np.testing.assert_allclose(
        np.sort(np.asarray(res.energy_traj[:, 100])), np.sort(e100)[:4], rtol=1e-4
    )


def test_second_call_with_new_data_does_not_recompile():
    n_traces = 0
    cfg = pose_opt.PoseOptConfig(n_starts=3, n_iters=5)

    @jax.jit
    def solve(target, key):
        nonlocal n_traces
        n_traces += 1
        energy_fn = lambda T: jnp.sum((T[:3, 3] - target) ** 2)  # noqa: E731
        return pose_opt.optimize_poses(energy_fn, key, target, cfg)

    solve(jnp.zeros(3), jax.random.key(0)).best_T.block_until_ready()
    solve(jnp.ones(3), jax.random.key(1)).best_T.block_until_ready()
    assert n_traces == 1


def test_bad_config_and_inputs_raise():
    with pytest.raises(ValueError, match="n_starts"):
        pose_opt.PoseOptConfig(n_starts=0)
    with pytest.raises(ValueError, match="parametrisation"):
        pose_opt.PoseOptConfig(parametrisation="euler")
    with pytest.raises(ValueError, match="prune_to"):
        pose_opt.PoseOptConfig(n_starts=4, prune_to=8)
    with pytest.raises(ValueError, match="prune_after"):
        pose_opt.PoseOptConfig(n_iters=10, prune_to=2, prune_after=10)
    with pytest.raises(ValueError, match="lr"):
        pose_opt.PoseOptConfig(lr=0.0)
    with pytest.raises(ValueError, match="center_world"):
        pose_opt.optimize_poses(
            lambda T: jnp.sum(T), jax.random.key(0), jnp.zeros(2), pose_opt.PoseOptConfig(n_iters=1)
        )


def test_nan_start_is_never_best():
    # Energy is NaN for poses whose translation x is above the centre, finite otherwise.
    def energy_fn(T):
        return jnp.where(T[0, 3] > 0.0, jnp.nan, jnp.sum(T[:3, 3] ** 2))

    cfg = pose_opt.PoseOptConfig(n_starts=8, n_iters=1)
    res = pose_opt.optimize_poses(energy_fn, jax.random.key(5), jnp.zeros(3), cfg)
    assert np.isnan(np.asarray(res.energy_all)).any()
    assert np.isfinite(float(res.best_energy))


# ---------------------------------------------------------------------------------------------
# Through a randomly initialised occupancy network
# ---------------------------------------------------------------------------------------------

# A small VN-OccNet (a bit larger than tiny(), which has only 8 latent vectors).
_NET_KW = dict(
    hidden_dim=16, latent_dim=16, k=8, n_encoder_blocks=2, decoder_hidden=32, n_decoder_blocks=2
)
_REC_ROT_TOL_DEG = 5.0
_REC_TRANS_TOL_M = 0.005  # the object is ~12 cm across


def _l_shape(rng, n):
    """(n, 3) points filling an L-shaped block (12 x 12 x 3 cm with unequal arms): no symmetry."""
    a = rng.uniform([0, 0, 0], [0.12, 0.04, 0.03], (n // 2, 3))
    b = rng.uniform([0, 0.04, 0], [0.04, 0.12, 0.03], (n - n // 2, 3))
    return jnp.asarray(np.concatenate([a, b]), jnp.float32)


def _random_net():
    from ndfjax import occnet  # noqa: PLC0415

    cfg = occnet.OccNetConfig(**_NET_KW)
    params = occnet.init(jax.random.key(0), cfg)
    # At occnet's PyTorch-style init the latent vectors shrink layer by layer to |z| ~ 1e-4, and
    # the descriptor then barely depends on rotation (energy change ~1e-5 for 180 deg, against
    # ~1e-2 for 10 cm). Rescaling the last encoder layer (z is linear in it, so equivariance is
    # untouched) to mean |z| = 1 gives a random network whose field sees the shape.
    cloud = _l_shape(np.random.default_rng(0), 200)
    z = occnet.encode(params, cfg, cloud).z
    gain = 1.0 / float(jnp.mean(jnp.linalg.norm(z, axis=1)))
    params["encoder"]["fc_c"]["W"] = params["encoder"]["fc_c"]["W"] * gain
    return params, cfg


def test_recovers_moved_object_pose_through_random_occupancy_network():
    """The descriptor target of a pose T0 on cloud P is matched on the moved cloud A P at A T0.

    Measured (CPU, these seeds; 16 starts, 500 iterations, lr 1e-2): all 5 seeds recover A T0,
    best-pose errors 0.02-0.18 deg and 0.2-0.6 mm, with 15-16 of 16 starts each within 5 deg and
    5 mm. We assert >= 4 of 5 seeds within those tolerances."""
    from ndfjax import fields, occnet  # noqa: PLC0415

    params, cfg_net = _random_net()
    cfg_opt = pose_opt.PoseOptConfig(n_starts=16, n_iters=500, lr=1e-2)

    @jax.jit
    def solve(cloud_world, query_pts_q, target, key):
        latent = occnet.encode(params, cfg_net, cloud_world)

        def energy_fn(T_world_q):
            return fields.pose_energy(params, cfg_net, latent, T_world_q, query_pts_q, target)

        return pose_opt.optimize_poses(energy_fn, key, latent.center_world, cfg_opt)

    @jax.jit
    def describe(cloud_world, T_world_q, query_pts_q):
        latent = occnet.encode(params, cfg_net, cloud_world)
        return fields.pose_descriptor(params, cfg_net, latent, T_world_q, query_pts_q)

    n_ok = 0
    errors = []
    for seed in range(5):
        rng = np.random.default_rng(seed)
        cloud_obj = _l_shape(rng, 200)
        query_pts_q = jnp.asarray(rng.uniform(-0.05, 0.05, (30, 3)), jnp.float32)
        key_T0, key_A, key_opt = jax.random.split(jax.random.key(100 + seed), 3)
        T_obj_q = se3.make_T(se3.random_rotation(key_T0), jnp.array([0.06, 0.02, 0.05]))
        target = describe(cloud_obj, T_obj_q, query_pts_q)
        T_world_obj = se3.make_T(
            se3.random_rotation(key_A), jnp.asarray(rng.uniform(-0.3, 0.3, 3), jnp.float32)
        )
        cloud_world = se3.transform_points(T_world_obj, cloud_obj)
        res = solve(cloud_world, query_pts_q, target, key_opt)
        T_expected = T_world_obj @ T_obj_q
        rot_deg = np.degrees(float(se3.geodesic_distance(res.best_T[:3, :3], T_expected[:3, :3])))
        trans_m = float(jnp.linalg.norm(res.best_T[:3, 3] - T_expected[:3, 3]))
        errors.append((rot_deg, trans_m))
        n_ok += rot_deg < _REC_ROT_TOL_DEG and trans_m < _REC_TRANS_TOL_M
    assert n_ok >= 4, errors
