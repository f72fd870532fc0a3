"""SE(3) and SO(3) math for one element (batch with `jax.vmap`), in JAX or in NumPy.

One definition for both sides: every function except the PRNG ones (`random_rotation*`) takes a
keyword-only array namespace `xp`, `jax.numpy` by default (jittable, differentiable) or `numpy`
for host code (float64 in, float64 out, no JAX dispatch), as `ndfjax.shapes` does:

    R = se3.quat_to_mat(q_wxyz, xp=np)        # host, float64
    T = se3.make_T(R, t)                      # traced, float32 under jit

Conventions (see docs/DESIGN.md):
  * `T_a_b` is a (4, 4) homogeneous matrix mapping b-frame coordinates into frame a.
  * Points are rows: `points_a = points_b @ R_a_b.T + t_a_b`.
  * Quaternions are (w, x, y, z), MuJoCo's order; `mat_to_quat` returns the canonical w >= 0.
  * Tangent vectors `omega` are axis-angle vectors in radians (axis * angle).
  * Roll/pitch/yaw are the z-y-x convention: `R = Rz(yaw) @ Ry(pitch) @ Rx(roll)`.

Every function is differentiable with finite gradients everywhere it is defined, including at the
identity (exp/log/rotation_angle) where the naive formulas divide by zero.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

# Below this squared angle (rad^2) the closed forms lose precision in float32 and the Taylor
# series is exact to float32 rounding: the next neglected term is ~theta^6/5040 < 1e-20.
_SMALL_THETA2 = 1e-6
# Above this angle (rad) log_so3 reads the axis from the symmetric part of R: near pi,
# sin(theta) -> 0 and dividing the skew part by it amplifies rounding errors.
_NEAR_PI_THETA = 2.5


def skew(v: jax.Array, *, xp=jnp) -> jax.Array:
    """The cross-product matrix: `skew(v) @ u == cross(v, u)`.

    Args:
      v: (3,) vector.

    Returns:
      (3, 3) skew-symmetric matrix.
    """
    v = xp.asarray(v)
    x, y, z = v[0], v[1], v[2]
    zero = xp.zeros_like(x)
    return xp.array([[zero, -z, y], [z, zero, -x], [-y, x, zero]])


def vee(S: jax.Array, *, xp=jnp) -> jax.Array:
    """Inverse of `skew` for the skew-symmetric part of S: returns (S - S.T)/2 as a vector.

    Args:
      S: (3, 3) matrix.

    Returns:
      (3,) vector.
    """
    return 0.5 * xp.array([S[2, 1] - S[1, 2], S[0, 2] - S[2, 0], S[1, 0] - S[0, 1]])


def _safe_norm(v: jax.Array, *, xp=jnp) -> jax.Array:
    """Euclidean norm whose gradient is 0 (not NaN) at v = 0."""
    sq = xp.sum(v * v)
    is_zero = sq == 0.0
    # Double where: the inner where keeps sqrt's argument positive, so the unused branch's
    # gradient (1 / (2 sqrt(0)) = inf, times 0 = NaN) never appears in the backward pass.
    return xp.where(is_zero, 0.0, xp.sqrt(xp.where(is_zero, 1.0, sq)))


def exp_so3(omega: jax.Array, *, xp=jnp) -> jax.Array:
    """Rotation matrix of an axis-angle vector (Rodrigues' formula).

    Args:
      omega: (3,) axis * angle, radians.

    Returns:
      (3, 3) rotation matrix.
    """
    omega = xp.asarray(omega)
    theta2 = xp.sum(omega * omega)
    small = theta2 < _SMALL_THETA2
    # Double where: feed the closed forms a harmless theta^2 = 1 in the small branch, so that
    # their gradients (which contain 1/theta^k) stay finite at theta = 0 and are then discarded.
    # Without the inner where, jax.grad at omega = 0 is NaN even though the value is right.
    safe_theta2 = xp.where(small, 1.0, theta2)
    theta = xp.sqrt(safe_theta2)
    a = xp.where(small, 1.0 - theta2 / 6.0 + theta2 * theta2 / 120.0, xp.sin(theta) / theta)
    b = xp.where(
        small, 0.5 - theta2 / 24.0 + theta2 * theta2 / 720.0, (1.0 - xp.cos(theta)) / safe_theta2
    )
    K = skew(omega, xp=xp)
    return xp.eye(3, dtype=K.dtype) + a * K + b * (K @ K)


def log_so3(R: jax.Array, *, xp=jnp) -> jax.Array:
    """Axis-angle vector of a rotation matrix, angle in [0, pi].

    Three regimes: near 0 a Taylor series of theta / sin(theta); in the middle the skew part
    divided by sin(theta); near pi the axis from the symmetric part (R + R.T)/2 - cos(theta) I
    = (1 - cos(theta)) n n^T, with the sign of n taken from the skew part. The angle itself is
    atan2(sin, cos), accurate at both ends (arccos is not, near 0 and pi).

    Args:
      R: (3, 3) rotation matrix.

    Returns:
      (3,) axis * angle, radians. At exactly pi the sign of the axis is arbitrary (both are right).
    """
    R = xp.asarray(R)
    v = vee(R, xp=xp)  # sin(theta) * n
    sin_theta = _safe_norm(v, xp=xp)
    cos_theta = 0.5 * (xp.trace(R) - 1.0)
    theta = xp.arctan2(sin_theta, cos_theta)
    theta2 = theta * theta

    # Small and middle regimes: omega = theta / sin(theta) * v.
    small = theta2 < _SMALL_THETA2
    near_pi = theta > _NEAR_PI_THETA
    # Double where: sin_theta is 0 at theta = 0 and at theta = pi, where this branch is unused;
    # a safe divisor keeps the discarded branch's gradient finite (else NaN leaks through where).
    safe_sin = xp.where(small | near_pi, 1.0, sin_theta)
    factor = xp.where(small, 1.0 + theta2 / 6.0 + 7.0 * theta2 * theta2 / 360.0, theta / safe_sin)
    omega_mid = factor * v

    # Near-pi regime: n n^T = (S - cos I) / (1 - cos); take the column with the largest diagonal.
    one_minus_cos = xp.where(near_pi, 1.0 - cos_theta, 1.0)  # >= 1 - cos(2.5) ~ 1.8 when used
    S = 0.5 * (R + R.T)
    M = (S - cos_theta * xp.eye(3, dtype=R.dtype)) / one_minus_cos
    k = xp.argmax(xp.diagonal(M))
    col = M[:, k]
    diag_k = xp.where(near_pi, xp.maximum(M[k, k], 1e-12), 1.0)  # >= 1/3 when used
    n = col / xp.sqrt(diag_k)
    sign = xp.where(xp.dot(n, v) < 0.0, -1.0, 1.0)
    omega_pi = sign * theta * n

    return xp.where(near_pi, omega_pi, omega_mid)


def rotation_angle(R: jax.Array, *, xp=jnp) -> jax.Array:
    """Angle of a rotation, in [0, pi], accurate at 0 and pi and with finite gradients.

    Args:
      R: (3, 3) rotation matrix.

    Returns:
      () radians.
    """
    sin_theta = _safe_norm(vee(R, xp=xp), xp=xp)
    cos_theta = 0.5 * (xp.trace(R) - 1.0)
    return xp.arctan2(sin_theta, cos_theta)


def geodesic_distance(R_a: jax.Array, R_b: jax.Array, *, xp=jnp) -> jax.Array:
    """Geodesic distance between two rotations: the angle of R_a^T R_b.

    Args:
      R_a, R_b: (3, 3) rotation matrices.

    Returns:
      () radians in [0, pi].
    """
    return rotation_angle(R_a.T @ R_b, xp=xp)


def quat_to_mat(q_wxyz: jax.Array, *, xp=jnp) -> jax.Array:
    """Rotation matrix of a quaternion (normalised first, so any non-zero q works).

    Args:
      q_wxyz: (4,) quaternion (w, x, y, z).

    Returns:
      (3, 3) rotation matrix.
    """
    q = xp.asarray(q_wxyz)
    q = q / xp.linalg.norm(q)
    w, x, y, z = q[0], q[1], q[2], q[3]
    return xp.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def mat_to_quat(R: jax.Array, *, xp=jnp) -> jax.Array:
    """Quaternion of a rotation matrix, canonical w >= 0.

    Shepperd's method: of the four ways to recover (w, x, y, z), use the one whose square root
    argument (4w^2, 4x^2, 4y^2 or 4z^2) is largest, so the division is by a number >= 1/2.

    Args:
      R: (3, 3) rotation matrix.

    Returns:
      (4,) unit quaternion (w, x, y, z) with w >= 0.
    """
    R = xp.asarray(R)
    r00, r11, r22 = R[0, 0], R[1, 1], R[2, 2]
    tr = r00 + r11 + r22
    # 4 * (component)^2 for w, x, y, z.
    four_sq = xp.array([1 + tr, 1 + r00 - r11 - r22, 1 - r00 + r11 - r22, 1 - r00 - r11 + r22])
    k = xp.argmax(four_sq)
    # Each candidate is 4 * q_k * q, scaled by 1 / (2 sqrt(four_sq[k])) = 1 / (4 q_k) below.
    cands = xp.array(
        [
            [four_sq[0], R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]],
            [R[2, 1] - R[1, 2], four_sq[1], R[0, 1] + R[1, 0], R[0, 2] + R[2, 0]],
            [R[0, 2] - R[2, 0], R[0, 1] + R[1, 0], four_sq[2], R[1, 2] + R[2, 1]],
            [R[1, 0] - R[0, 1], R[0, 2] + R[2, 0], R[1, 2] + R[2, 1], four_sq[3]],
        ]
    )
    q = cands[k] / (2.0 * xp.sqrt(xp.maximum(four_sq[k], 1e-12)))
    q = q / xp.linalg.norm(q)
    return xp.where(q[0] < 0.0, -q, q)


def make_T(R: jax.Array, t: jax.Array, *, xp=jnp) -> jax.Array:
    """Homogeneous transform from a rotation and a translation.

    Args:
      R: (3, 3) rotation.
      t: (3,) translation, metres.

    Returns:
      (4, 4) transform.
    """
    R = xp.asarray(R)
    t = xp.asarray(t, dtype=R.dtype)
    top = xp.concatenate([R, t[:, None]], axis=1)
    bottom = xp.array([[0.0, 0.0, 0.0, 1.0]], dtype=R.dtype)
    return xp.concatenate([top, bottom], axis=0)


def inv_T(T_a_b: jax.Array, *, xp=jnp) -> jax.Array:
    """Inverse of a rigid transform, using R^T (exact for rotations, unlike a general inverse).

    Args:
      T_a_b: (4, 4) transform.

    Returns:
      (4, 4) T_b_a.
    """
    R = T_a_b[:3, :3]
    t = T_a_b[:3, 3]
    return make_T(R.T, -R.T @ t, xp=xp)


def compose(T_a_b: jax.Array, T_b_c: jax.Array, *, xp=jnp) -> jax.Array:
    """T_a_c = T_a_b @ T_b_c.

    Args:
      T_a_b, T_b_c: (4, 4) transforms.

    Returns:
      (4, 4) T_a_c.
    """
    return T_a_b @ T_b_c


def transform_points(T_a_b: jax.Array, points_b: jax.Array, *, xp=jnp) -> jax.Array:
    """Map row points from frame b into frame a.

    Args:
      T_a_b: (4, 4) transform.
      points_b: (N, 3) points in frame b, metres.

    Returns:
      (N, 3) points in frame a.
    """
    return points_b @ T_a_b[:3, :3].T + T_a_b[:3, 3]


def pose_from_tangent(omega: jax.Array, t: jax.Array, *, xp=jnp) -> jax.Array:
    """Transform with rotation exp_so3(omega) and translation t (not the SE(3) exponential: t is
    the translation itself, which is what the pose optimiser wants).

    Args:
      omega: (3,) axis * angle, radians.
      t: (3,) translation, metres.

    Returns:
      (4, 4) transform.
    """
    return make_T(exp_so3(omega, xp=xp), t, xp=xp)


def random_rotation(key: jax.Array) -> jax.Array:
    """A rotation drawn uniformly (Haar measure) on SO(3).

    A standard normal 4-vector is isotropic, so its direction is uniform on S^3; a uniform unit
    quaternion gives a Haar-uniform rotation.

    Args:
      key: PRNG key.

    Returns:
      (3, 3) rotation.
    """
    q = jax.random.normal(key, (4,))
    return quat_to_mat(q)


def random_rotation_with_angle(key: jax.Array, angle: jax.Array) -> jax.Array:
    """A rotation by a given angle about a uniformly random axis (for tests near 0 and pi).

    Args:
      key: PRNG key.
      angle: () radians.

    Returns:
      (3, 3) rotation whose rotation_angle is |angle| (mod 2 pi, folded into [0, pi]).
    """
    axis = jax.random.normal(key, (3,))
    axis = axis / jnp.linalg.norm(axis)
    return exp_so3(angle * axis)


def rot_x(angle: jax.Array, *, xp=jnp) -> jax.Array:
    """(3, 3) rotation about x by `angle` radians."""
    c, s = xp.cos(angle), xp.sin(angle)
    one, zero = xp.ones_like(c), xp.zeros_like(c)
    return xp.array([[one, zero, zero], [zero, c, -s], [zero, s, c]])


def rot_y(angle: jax.Array, *, xp=jnp) -> jax.Array:
    """(3, 3) rotation about y by `angle` radians."""
    c, s = xp.cos(angle), xp.sin(angle)
    one, zero = xp.ones_like(c), xp.zeros_like(c)
    return xp.array([[c, zero, s], [zero, one, zero], [-s, zero, c]])


def rot_z(angle: jax.Array, *, xp=jnp) -> jax.Array:
    """(3, 3) rotation about z by `angle` radians."""
    c, s = xp.cos(angle), xp.sin(angle)
    one, zero = xp.ones_like(c), xp.zeros_like(c)
    return xp.array([[c, -s, zero], [s, c, zero], [zero, zero, one]])


def rpy_to_mat(roll: jax.Array, pitch: jax.Array, yaw: jax.Array, *, xp=jnp) -> jax.Array:
    """Rotation from roll, pitch, yaw (z-y-x): R = Rz(yaw) @ Ry(pitch) @ Rx(roll).

    Args:
      roll, pitch, yaw: () radians.

    Returns:
      (3, 3) rotation.
    """
    return rot_z(yaw, xp=xp) @ rot_y(pitch, xp=xp) @ rot_x(roll, xp=xp)


def mat_to_rpy(R: jax.Array, *, xp=jnp) -> jax.Array:
    """Inverse of `rpy_to_mat`, with pitch in [-pi/2, pi/2].

    At gimbal lock (|pitch| = pi/2) only roll -/+ yaw is determined; there roll is set to 0 and
    the whole rotation about z goes into yaw.

    Args:
      R: (3, 3) rotation.

    Returns:
      (3,) (roll, pitch, yaw) radians.
    """
    pitch = xp.arcsin(xp.clip(-R[2, 0], -1.0, 1.0))
    locked = xp.abs(R[2, 0]) > 1.0 - 1e-6
    roll = xp.where(locked, 0.0, xp.arctan2(R[2, 1], R[2, 2]))
    yaw = xp.where(locked, xp.arctan2(-R[0, 1], R[1, 1]), xp.arctan2(R[1, 0], R[0, 0]))
    return xp.array([roll, pitch, yaw])
