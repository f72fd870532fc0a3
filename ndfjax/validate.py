"""Checks of inputs at the public boundary (pure NumPy): clouds, rigid transforms, config values.

Every check raises ValueError with a message that says what was wrong, where (the `where`
argument: a file, a demo, a config field) and what to do. They run on concrete host arrays,
before anything is jitted, so a bad input fails loudly instead of turning into NaN poses or a
solve at the wrong scale. docs/POLICY.md ("Your own data") lists the rules and why.

Rules:
  * A point cloud is a finite float (N, 3) array in metres with at least `min_points` DISTINCT
    points (the encoder's k-nearest-neighbour graph needs k distinct neighbours; copies of a few
    points carry no shape), whose largest bounding-box side lies in [MIN_EXTENT_M,
    MAX_EXTENT_M]: the objects this policy handles span centimetres to decimetres (the shipped
    demos: 11-29 cm), so a cloud spanning more than 2 m is almost surely in millimetres
    (divide by 1000), and one within 1 mm is a single point repeated or in kilometres.
  * A rigid transform is a finite (4, 4) array whose rotation block is orthonormal with
    determinant +1 (to ORTHONORMAL_TOL) and whose bottom row is exactly [0, 0, 0, 1] (to the
    same tolerance); with `max_translation_m`, its translation is also bounded (metric scale).
  * Config values: `positive`, `non_negative`, `in_range` name the config class and the field.
"""

from __future__ import annotations

import numpy as np

MIN_EXTENT_M = 1e-3
MAX_EXTENT_M = 2.0
# float32 transforms (jitted outputs) are orthonormal to ~1e-6; a scaled or sheared rotation
# is off by far more (a rotation scaled by 2 by 3).
ORTHONORMAL_TOL = 1e-4
# Poses of a tabletop scene: the shipped demos' translations are below 0.4 m; a pose 10 m
# away is a unit error (millimetres) rather than a scene.
MAX_TRANSLATION_M = 10.0


def _prefix(where: str) -> str:
    return f"{where}: " if where else ""


def point_cloud(points, *, min_points: int = 1, where: str = "cloud") -> np.ndarray:
    """Checks one point cloud and returns it as float32 (N, 3).

    Args:
      points: candidate (N, 3) array, metres.
      min_points: fewest distinct points accepted (pass the encoder's k).
      where: what the cloud is (a file name, "demo 3", "trial 7"), named in the message.

    Returns:
      (N, 3) float32, the same points.

    Raises:
      ValueError: not an (N, 3) array, non-finite values, too few distinct points, or an extent
        outside [MIN_EXTENT_M, MAX_EXTENT_M].
    """
    p = _prefix(where)
    try:
        arr = np.asarray(points)
    except Exception as err:  # ragged lists and the like
        raise ValueError(f"{p}a point cloud must be an (N, 3) array, got "
                         f"{type(points).__name__} ({err}).") from err
    if arr.ndim == 3 and arr.shape[0] == 1 and arr.shape[2] == 3:
        raise ValueError(f"{p}a point cloud must be (N, 3), got {arr.shape}: a batch of one "
                         "cloud; pass cloud[0].")
    if arr.ndim != 2 or arr.shape[1] != 3:
        hint = (" (2-D points: add a z column)" if arr.ndim == 2 and arr.shape[1] == 2 else
                " (xyz first: pass cloud[:, :3])" if arr.ndim == 2 and arr.shape[1] > 3 else "")
        raise ValueError(f"{p}a point cloud must have shape (N, 3), one xyz row per point in "
                         f"metres, got {arr.shape}{hint}.")
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise ValueError(f"{p}a point cloud must hold numbers (metres), got dtype {arr.dtype}.")
    arr = arr.astype(np.float32)
    bad = ~np.all(np.isfinite(arr), axis=1)
    if bad.any():
        raise ValueError(f"{p}{int(bad.sum())} of {arr.shape[0]} points are NaN or inf (first "
                         f"row {int(np.argmax(bad))}); drop them first, e.g. "
                         "cloud[np.isfinite(cloud).all(axis=1)] (policy.load_point_cloud does).")
    n_distinct = len(np.unique(arr, axis=0)) if arr.shape[0] else 0
    if n_distinct < min_points:
        rows = "" if n_distinct == arr.shape[0] else f" ({arr.shape[0]} rows, with copies)"
        raise ValueError(f"{p}the cloud has {n_distinct} distinct points{rows}, fewer than the "
                         f"{min_points} needed (the encoder's k nearest neighbours); observe more "
                         "of the object.")
    extent = float(np.max(np.ptp(arr, axis=0))) if arr.shape[0] else 0.0
    if extent > MAX_EXTENT_M:
        raise ValueError(f"{p}the cloud spans {extent:.4g} (largest bounding-box side), more than "
                         f"{MAX_EXTENT_M} m: it looks like millimetres (or centimetres); clouds "
                         "must be in metres: divide by 1000 (policy.load_point_cloud(path, "
                         "scale=1e-3)).")
    if extent < MIN_EXTENT_M:
        raise ValueError(f"{p}the cloud spans {extent:.3g} m (largest bounding-box side), less "
                         f"than {MIN_EXTENT_M * 1000:g} mm: a single point repeated, or not in "
                         "metres.")
    return arr


def rigid_transform(T, *, where: str = "transform",
                    max_translation_m: float | None = None) -> np.ndarray:
    """Checks a (4, 4) rigid transform (rotation, translation, bottom row 0 0 0 1).

    Args:
      T: candidate (4, 4).
      where: its name (and file), for the message.
      max_translation_m: if set, |translation| components above this are rejected as a unit
        error (millimetres).

    Returns:
      (4, 4) float64.

    Raises:
      ValueError: wrong shape, non-finite, non-orthonormal or reflected rotation, wrong bottom
        row, or too large a translation.
    """
    p = _prefix(where)
    try:
        arr = np.asarray(T, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{p}a rigid transform must be a (4, 4) array of numbers "
                         f"({err}).") from err
    if arr.shape != (4, 4):
        raise ValueError(f"{p}a rigid transform must be a (4, 4) array, got {arr.shape}.")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{p}the transform has NaN or inf entries.")
    if np.max(np.abs(arr[3] - [0.0, 0.0, 0.0, 1.0])) > ORTHONORMAL_TOL:
        raise ValueError(f"{p}the bottom row of a rigid transform must be [0, 0, 0, 1], got "
                         f"{np.round(arr[3], 6).tolist()}.")
    R = arr[:3, :3]
    err = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if err > ORTHONORMAL_TOL:
        raise ValueError(f"{p}the rotation block is not orthonormal (max |R^T R - I| = {err:.3g} > "
                         f"{ORTHONORMAL_TOL}; scaled or sheared?); a rigid transform has a pure "
                         "rotation (no scale).")
    if np.linalg.det(R) < 0:
        raise ValueError(f"{p}the rotation block is a reflection (determinant -1), not a "
                         "rotation.")
    if max_translation_m is not None:
        t = float(np.max(np.abs(arr[:3, 3])))
        if t > max_translation_m:
            raise ValueError(f"{p}the translation reaches {t:.4g}, more than "
                             f"{max_translation_m:g} m from the world origin: millimetres? "
                             "Poses must be in metres (divide translations by 1000).")
    return arr


def query_points(q, *, where: str = "query points") -> np.ndarray:
    """Checks query points: finite (Q, 3) with Q >= 1; returns float32."""
    p = _prefix(where)
    arr = np.asarray(q)
    if arr.ndim != 2 or arr.shape[1] != 3 or arr.shape[0] == 0:
        raise ValueError(f"{p}query points must have shape (Q, 3) with Q >= 1, got {arr.shape}.")
    n_bad = int(np.sum(~np.all(np.isfinite(arr), axis=1)))
    if n_bad:
        raise ValueError(f"{p}{n_bad} of {arr.shape[0]} query points are NaN or inf; re-create "
                         "them (envs.policy_env.gripper_query_points / fixture_query_points).")
    return arr.astype(np.float32)


def positive(owner: str, **values) -> None:
    """Raises ValueError naming `owner.field` for each value that is not > 0."""
    for name, v in values.items():
        if not v > 0:
            raise ValueError(f"{owner}.{name} must be > 0, got {v!r}.")


def non_negative(owner: str, **values) -> None:
    """Raises ValueError naming `owner.field` for each value that is not >= 0."""
    for name, v in values.items():
        if not v >= 0:
            raise ValueError(f"{owner}.{name} must be >= 0, got {v!r}.")


def in_range(owner: str, name: str, value, lo, hi, *, hi_open: bool = False) -> None:
    """Raises ValueError unless lo <= value <= hi (value < hi with hi_open)."""
    ok = lo <= value < hi if hi_open else lo <= value <= hi
    if not ok:
        raise ValueError(f"{owner}.{name} must lie in [{lo}, {hi}{')' if hi_open else ']'}, got "
                         f"{value!r}.")
