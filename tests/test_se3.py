"""Tests of ndfjax.se3: exp/log round trips in every regime, gradient safety at zero, quaternion
round trips, uniformity of random rotations, and the algebra of transforms."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ndfjax import se3

# float32 rotation matrices carry ~1e-7 relative rounding; a few operations deep gives ~1e-6.
_TOL = 2e-6
# Near pi, the axis comes from a square root of (S - cos I)/(1 - cos), which doubles the digits
# lost; 1e-5 rad is still ~2 arc-seconds.
_TOL_PI = 1e-5


def _axis(seed):
    a = np.random.default_rng(seed).normal(size=3)
    return a / np.linalg.norm(a)


def _rodrigues64(omega):
    """Independent float64 Rodrigues formula."""
    omega = np.asarray(omega, np.float64)
    th = np.linalg.norm(omega)
    K = np.array([[0, -omega[2], omega[1]], [omega[2], 0, -omega[0]], [-omega[1], omega[0], 0]])
    if th == 0:
        return np.eye(3)
    return np.eye(3) + np.sin(th) / th * K + (1 - np.cos(th)) / th**2 * K @ K


@pytest.mark.parametrize(
    "angle", [0.0, 1e-8, 1e-4, 0.3, 1.0, 2.0, 2.6, 3.0, np.pi - 1e-3, np.pi - 1e-6, np.pi]
)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_exp_matches_float64_and_log_inverts_it(angle, seed):
    omega = (angle * _axis(seed)).astype(np.float32)
    R = se3.exp_so3(jnp.asarray(omega))
    np.testing.assert_allclose(np.asarray(R), _rodrigues64(omega), atol=_TOL)
    omega_back = np.asarray(se3.log_so3(R))
    if angle >= np.pi - 1e-3:
        # Near pi the recovered angle is pi - tiny; at exactly pi, omega and -omega are the same
        # rotation, so compare rotations (and the angle), not vectors.
        assert abs(np.linalg.norm(omega_back) - angle) < _TOL_PI
        assert np.linalg.norm(_rodrigues64(omega_back) - _rodrigues64(omega)) < 10 * _TOL_PI
        if angle < np.pi:
            # Off exactly pi the sign of the axis is determined and must be right.
            assert np.dot(omega_back, omega) > 0
    else:
        np.testing.assert_allclose(omega_back, omega, atol=_TOL, rtol=_TOL)


def test_log_exactly_pi_from_a_hand_written_matrix():
    # 180 deg about x: diag(1, -1, -1), with no rounding at all in the input.
    R = jnp.diag(jnp.array([1.0, -1.0, -1.0]))
    omega = np.asarray(se3.log_so3(R))
    np.testing.assert_allclose(np.abs(omega), [np.pi, 0, 0], atol=1e-6)
    # 180 deg about (1, 1, 0)/sqrt(2): R = 2 n n^T - I.
    n = np.array([1.0, 1.0, 0.0]) / np.sqrt(2)
    R = jnp.asarray(2 * np.outer(n, n) - np.eye(3), jnp.float32)
    omega = np.asarray(se3.log_so3(R))
    assert abs(np.linalg.norm(omega) - np.pi) < 1e-6
    assert abs(abs(np.dot(omega / np.pi, n)) - 1) < 1e-6


def test_exp_gradient_at_zero_is_finite_and_equals_skew_generators():
    # d exp(omega) / d omega_i at 0 is the generator skew(e_i).
    jac = jax.jacfwd(se3.exp_so3)(jnp.zeros(3))  # (3, 3, 3), last axis = omega_i
    jac_rev = jax.jacrev(se3.exp_so3)(jnp.zeros(3))
    for J in (jac, jac_rev):
        assert np.all(np.isfinite(np.asarray(J)))
        for i in range(3):
            np.testing.assert_allclose(np.asarray(J[..., i]), np.asarray(se3.skew(jnp.eye(3)[i])))


def test_exp_gradient_matches_finite_differences_away_from_zero():
    omega = np.array([0.3, -0.5, 0.8])
    f = lambda w: jnp.sum(se3.exp_so3(w) * jnp.arange(9.0).reshape(3, 3))  # noqa: E731
    g = np.asarray(jax.grad(f)(jnp.asarray(omega, jnp.float32)))
    h = 1e-3
    fd = [
        (
            float(f(jnp.asarray(omega + h * e, jnp.float32)))
            - float(f(jnp.asarray(omega - h * e, jnp.float32)))
        )
        / (2 * h)
        for e in np.eye(3)
    ]
    # Central differences in float32 with h = 1e-3: truncation ~h^2, rounding ~1e-7 * 36 / h.
    np.testing.assert_allclose(g, fd, atol=1e-2)


def test_log_and_rotation_angle_gradients_finite_at_identity_and_pi():
    for R in (jnp.eye(3), jnp.diag(jnp.array([1.0, -1.0, -1.0]))):
        g_log = jax.jacrev(se3.log_so3)(R)
        g_ang = jax.grad(se3.rotation_angle)(R)
        assert np.all(np.isfinite(np.asarray(g_log)))
        assert np.all(np.isfinite(np.asarray(g_ang)))


def test_rotation_angle_accurate_near_zero_and_pi():
    for angle in (0.0, 1e-6, 1e-3, 1.0, np.pi - 1e-4, np.pi):
        R = se3.exp_so3(jnp.asarray(angle * _axis(3), jnp.float32))
        # arccos((tr - 1)/2) would give ~3e-4 at angle 1e-6 in float32; atan2 keeps 1e-6 rad.
        assert abs(float(se3.rotation_angle(R)) - angle) < 1e-6 + 1e-6 * angle


def test_geodesic_distance_is_the_relative_angle():
    key_a, key_b = jax.random.split(jax.random.key(0))
    R_a = se3.random_rotation(key_a)
    dR = se3.random_rotation_with_angle(key_b, 0.7)
    assert abs(float(se3.geodesic_distance(R_a, R_a @ dR)) - 0.7) < 1e-5
    assert abs(float(se3.geodesic_distance(R_a, R_a))) < 1e-6


def test_quat_mat_round_trip_and_canonical_sign():
    keys = jax.random.split(jax.random.key(1), 200)
    q = jax.vmap(lambda k: jax.random.normal(k, (4,)))(keys)
    q = q / jnp.linalg.norm(q, axis=1, keepdims=True)
    # Include the branch-selection edge cases: w = 0 (180 deg rotations) and identity.
    q = jnp.concatenate(
        [q, jnp.array([[0.0, 1, 0, 0], [0.0, 0, 1, 0], [0.0, 0, 0, 1], [1.0, 0, 0, 0]])]
    )
    R = jax.vmap(se3.quat_to_mat)(q)
    q_back = jax.vmap(se3.mat_to_quat)(R)
    assert np.all(np.asarray(q_back[:, 0]) >= 0)
    # q and -q are the same rotation: compare up to sign.
    dots = np.abs(np.sum(np.asarray(q) * np.asarray(q_back), axis=1))
    np.testing.assert_allclose(dots, 1.0, atol=1e-6)
    R_back = jax.vmap(se3.quat_to_mat)(q_back)
    np.testing.assert_allclose(np.asarray(R_back), np.asarray(R), atol=_TOL)


def test_quat_to_mat_matches_mujoco_order():
    # 90 deg about z: q = (cos 45, 0, 0, sin 45) maps x to y.
    q = jnp.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)], jnp.float32)
    np.testing.assert_allclose(
        np.asarray(se3.quat_to_mat(q) @ jnp.array([1.0, 0, 0])), [0, 1, 0], atol=1e-6
    )


def test_random_rotation_is_orthonormal_and_uniform():
    n = 4000
    R = jax.vmap(se3.random_rotation)(jax.random.split(jax.random.key(2), n))  # (n, 3, 3)
    R = np.asarray(R, np.float64)
    np.testing.assert_allclose(
        R @ np.transpose(R, (0, 2, 1)), np.broadcast_to(np.eye(3), R.shape), atol=1e-5
    )
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-5)
    # Under the Haar measure each entry has mean 0 and variance 1/3, so the sample mean of an entry
    # has std sqrt(1/(3n)) = 0.0091; 5 std = 0.046. A biased sampler (e.g. uniform Euler angles or
    # uniform axis-angle) fails the second check below, which is where samplers usually go wrong.
    assert np.max(np.abs(R.mean(axis=0))) < 5 * np.sqrt(1 / (3 * n))
    # The rotation angle of a Haar rotation has density (1 - cos t)/pi on [0, pi], so
    # E[cos t] = -1/2, i.e. E[trace] = 0. std(trace) = 1, so 5 std of the mean = 5/sqrt(n).
    tr = np.trace(R, axis1=1, axis2=2)
    assert abs(tr.mean()) < 5 / np.sqrt(n)
    # Fraction with angle < pi/2: integral_0^{pi/2} (1 - cos t)/pi dt = 1/2 - 1/pi = 0.1817.
    ang = np.arccos(np.clip((tr - 1) / 2, -1, 1))
    p = 0.5 - 1 / np.pi
    assert abs(np.mean(ang < np.pi / 2) - p) < 5 * np.sqrt(p * (1 - p) / n)


def test_random_rotation_with_angle_has_that_angle():
    for angle in (1e-4, 1.0, np.pi - 1e-5):
        R = se3.random_rotation_with_angle(jax.random.key(3), angle)
        assert abs(float(se3.rotation_angle(R)) - angle) < 1e-5


def test_transform_composition_inverse_and_points():
    k1, k2, k3, k4, k5 = jax.random.split(jax.random.key(4), 5)
    T_a_b = se3.make_T(se3.random_rotation(k1), jax.random.normal(k2, (3,)))
    T_b_c = se3.pose_from_tangent(jax.random.normal(k3, (3,)), jax.random.normal(k4, (3,)))
    pts_c = jax.random.normal(k5, (7, 3))
    T_a_c = se3.compose(T_a_b, T_b_c)
    np.testing.assert_allclose(
        np.asarray(se3.transform_points(T_a_c, pts_c)),
        np.asarray(se3.transform_points(T_a_b, se3.transform_points(T_b_c, pts_c))),
        atol=1e-5,
    )
    np.testing.assert_allclose(np.asarray(se3.inv_T(T_a_b) @ T_a_b), np.eye(4), atol=_TOL)
    np.testing.assert_allclose(np.asarray(T_a_b @ se3.inv_T(T_a_b)), np.eye(4), atol=_TOL)
    # Row convention of DESIGN.md: points_a = points_b @ R.T + t.
    R, t = np.asarray(T_a_b[:3, :3]), np.asarray(T_a_b[:3, 3])
    np.testing.assert_allclose(
        np.asarray(se3.transform_points(T_a_b, pts_c)), np.asarray(pts_c) @ R.T + t, atol=1e-5
    )


def test_rpy_is_zyx_and_round_trips():
    roll, pitch, yaw = 0.3, -0.4, 1.2
    R = np.asarray(se3.rpy_to_mat(roll, pitch, yaw))
    Rz = _rodrigues64([0, 0, yaw])
    Ry = _rodrigues64([0, pitch, 0])
    Rx = _rodrigues64([roll, 0, 0])
    np.testing.assert_allclose(R, Rz @ Ry @ Rx, atol=_TOL)
    rng = np.random.default_rng(5)
    for _ in range(50):
        rpy = rng.uniform([-np.pi, -np.pi / 2 + 1e-2, -np.pi], [np.pi, np.pi / 2 - 1e-2, np.pi])
        back = np.asarray(se3.mat_to_rpy(se3.rpy_to_mat(*rpy)))
        np.testing.assert_allclose(back, rpy, atol=1e-4)
    # Gimbal lock: the rotation, not the angles, must be recovered.
    R_lock = se3.rpy_to_mat(0.3, np.pi / 2, 0.5)
    back = se3.mat_to_rpy(R_lock)
    np.testing.assert_allclose(np.asarray(se3.rpy_to_mat(*back)), np.asarray(R_lock), atol=1e-3)


# ---------------------------------------------------------------------------------------------
# One module for NumPy and JAX (the `xp` argument)
# ---------------------------------------------------------------------------------------------

# NumPy and JAX (x64) run the same float64 formulas; only the order of a few reductions may
# differ, so they agree to a few ulps of 1.
_TOL_NP_JAX64 = 1e-13
# Against MuJoCo's float64 conversions: different but exact formulas, a few ulps apart.
_TOL_MUJOCO = 1e-12
_ANGLES_NP = [0.0, 1e-9, 1e-4, 0.7, 2.0, 2.6, np.pi - 1e-7, np.pi]


def _np_rotations():
    rots = [_rodrigues64(a * _axis(i)) for i, a in enumerate(_ANGLES_NP)]
    return rots + [_rodrigues64(np.array([0.3, -2.1, 0.9]))]


def test_numpy_namespace_stays_float64_and_numpy():
    R = _rodrigues64(np.array([0.1, 0.2, 0.3]))
    for out in (se3.exp_so3(np.array([0.1, 0.2, 0.3]), xp=np), se3.make_T(R, [1.0, 2, 3], xp=np),
                se3.inv_T(se3.make_T(R, [1.0, 2, 3], xp=np), xp=np),
                se3.mat_to_quat(R, xp=np), se3.log_so3(R, xp=np)):
        assert isinstance(out, np.ndarray) and out.dtype == np.float64


@pytest.mark.parametrize("i", range(len(_ANGLES_NP) + 1))
def test_numpy_and_jax_x64_agree(i):
    R = _np_rotations()[i]
    omega = se3.log_so3(R, xp=np)
    q = se3.mat_to_quat(R, xp=np)
    T = se3.make_T(R, np.array([0.3, -0.2, 0.5]), xp=np)
    pts = np.random.default_rng(i).normal(size=(5, 3))
    np_out = [omega, se3.exp_so3(omega, xp=np), q, se3.quat_to_mat(q, xp=np),
              se3.rotation_angle(R, xp=np), se3.inv_T(T, xp=np),
              se3.transform_points(T, pts, xp=np), se3.mat_to_rpy(R, xp=np)]
    with jax.enable_x64(True):
        Rj, Tj = jnp.asarray(R), jnp.asarray(T)
        jax_out = [se3.log_so3(Rj), se3.exp_so3(jnp.asarray(omega)), se3.mat_to_quat(Rj),
                   se3.quat_to_mat(jnp.asarray(q)), se3.rotation_angle(Rj), se3.inv_T(Tj),
                   se3.transform_points(Tj, jnp.asarray(pts)), se3.mat_to_rpy(Rj)]
        jax_out = [np.asarray(a) for a in jax_out]
    for k, (a, b) in enumerate(zip(np_out, jax_out, strict=True)):
        assert b.dtype == np.float64, k
        np.testing.assert_allclose(a, b, rtol=0, atol=_TOL_NP_JAX64, err_msg=str(k))


def test_numpy_namespace_against_mujoco_and_closed_forms():
    import mujoco

    for i, R in enumerate(_np_rotations()):
        q = se3.mat_to_quat(R, xp=np)
        q_mj = np.zeros(4)
        mujoco.mju_mat2Quat(q_mj, R.reshape(9))
        q_mj = q_mj if q_mj[0] >= 0 else -q_mj
        if abs(q[0]) < 1e-6:  # at pi, q and -q with w = 0 are the same rotation
            q_mj = q_mj * np.sign(q_mj @ q)
        np.testing.assert_allclose(q, q_mj, atol=_TOL_MUJOCO, err_msg=str(i))
        R_mj = np.zeros(9)
        mujoco.mju_quat2Mat(R_mj, q)
        np.testing.assert_allclose(se3.quat_to_mat(q, xp=np), R_mj.reshape(3, 3),
                                   atol=_TOL_MUJOCO, err_msg=str(i))
        # exp(log R) = R, and the angle of R is its Rodrigues angle (closed form).
        np.testing.assert_allclose(se3.exp_so3(se3.log_so3(R, xp=np), xp=np), R,
                                   atol=_TOL_MUJOCO * 10, err_msg=str(i))
        if i < len(_ANGLES_NP):
            assert abs(se3.rotation_angle(R, xp=np) - _ANGLES_NP[i]) < _TOL_MUJOCO
    T = se3.make_T(_rodrigues64(np.array([0.4, 0.1, -1.0])), np.array([1.0, -2.0, 0.5]), xp=np)
    np.testing.assert_allclose(se3.inv_T(T, xp=np), np.linalg.inv(T), atol=_TOL_MUJOCO)
    yaw = 0.8
    np.testing.assert_array_equal(se3.rot_z(yaw, xp=np), [[np.cos(yaw), -np.sin(yaw), 0],
                                                         [np.sin(yaw), np.cos(yaw), 0],
                                                         [0, 0, 1]])
    assert se3.geodesic_distance(np.eye(3), se3.rot_z(yaw, xp=np), xp=np) == pytest.approx(yaw)
