"""Rotation helpers for the tests, written independently of ndfjax.se3 (the code under test)."""

import numpy as np


def rodrigues(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix (float64) by `angle` radians about `axis` (normalised here)."""
    a = axis / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * (K @ K)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniform rotation by QR of a Gaussian matrix with the sign fix, det = +1."""
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q
