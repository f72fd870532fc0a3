"""Rigid registration of two observed clouds of one object: trimmed point-to-point ICP.

Used by the in-hand re-observation (envs/reobserve.py): the cloud seen after the lift is
registered to the cloud seen before the grasp, which gives how the object moved (in the world)
between the two observations; nothing else goes in (no mesh, no true pose).

    T_target_source, rmse = icp(source_points, target_points, T_init)  # source -> target

Each iteration pairs every (moved) source point with its nearest target point (scipy's
cKDTree), keeps the `trim_fraction` closest pairs (the two clouds overlap only partly: the
gripper hides part of the held object, and lifted it shows faces the table hid), and solves the
best rigid motion of the kept pairs in closed form (Kabsch / Umeyama, SVD, reflection
excluded). It stops when the update moves no point by more than `tol_m` or after
`iterations`. `icp_multistart` runs it from several guesses and picks by a symmetric truncated
Chamfer cost (`truncated_chamfer`), optionally charging for turning away from the first guess.

Host NumPy (float64); no JAX, no MuJoCo.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np


@dataclasses.dataclass(frozen=True)
class ICPConfig:
    """Settings of `icp`.

    Attributes:
      iterations: at most this many pairing + Kabsch steps.
      trim_fraction: fraction of the source points (the closest pairs) used in each step.
      tol_m: stop when the step's update moves the source's bounding sphere by less than this.
    """

    iterations: int = 60
    trim_fraction: float = 0.7
    tol_m: float = 1e-6

    def __post_init__(self):
        if self.iterations < 1:
            raise ValueError(f"ICPConfig.iterations must be >= 1, got {self.iterations}")
        if not 0.0 < self.trim_fraction <= 1.0:
            raise ValueError(f"ICPConfig.trim_fraction must be in (0, 1], got "
                             f"{self.trim_fraction}")


class ICPResult(NamedTuple):
    """What `icp` found.

    Attributes:
      T_target_source: (4, 4) rigid transform mapping source points onto the target cloud.
      rmse_m: root mean square distance of the kept pairs at the last pairing, metres.
      iterations: steps run.
    """

    T_target_source: np.ndarray
    rmse_m: float
    iterations: int


def kabsch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """The rigid transform T (4, 4) minimising sum |R src_i + t - dst_i|^2 (no reflection).

    Args:
      src, dst: (K, 3) paired points, K >= 3, metres.
    """
    mu_s, mu_d = src.mean(0), dst.mean(0)
    H = (src - mu_s).T @ (dst - mu_d)  # (3, 3)
    u, _, vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(vt.T @ u.T))  # -1 would be a reflection: flip the weakest axis
    R = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = mu_d - R @ mu_s
    return T


def _check_cloud(points, name: str) -> np.ndarray:
    p = np.asarray(points, np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 3:
        raise ValueError(f"ndfjax.registration.icp: {name} must be (N >= 3, 3) points, got "
                         f"shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"ndfjax.registration.icp: {name} holds NaN or inf points")
    return p


def icp(source_points: np.ndarray, target_points: np.ndarray,
        T_init: np.ndarray | None = None, cfg: ICPConfig | None = None) -> ICPResult:
    """Trimmed point-to-point ICP of `source_points` onto `target_points`.

    Args:
      source_points: (N, 3) metres.
      target_points: (M, 3) metres, same frame as the result's left side.
      T_init: (4, 4) starting guess of T_target_source (None: identity).
      cfg: settings (None: ICPConfig()).

    Returns:
      ICPResult.

    Raises:
      ValueError: a cloud is not (N >= 3, 3) finite points, or T_init is not (4, 4) finite.
    """
    from scipy.spatial import cKDTree

    cfg = ICPConfig() if cfg is None else cfg
    src = _check_cloud(source_points, "source_points")
    dst = _check_cloud(target_points, "target_points")
    T = np.eye(4) if T_init is None else np.array(T_init, np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"ndfjax.registration.icp: T_init must be a finite (4, 4) transform, "
                         f"got shape {T.shape}")
    tree = cKDTree(dst)
    k = max(3, int(round(cfg.trim_fraction * len(src))))
    radius = float(np.max(np.linalg.norm(src - src.mean(0), axis=1)))
    rmse, n_run = np.inf, 0
    for n_run in range(1, cfg.iterations + 1):  # noqa: B007  (n_run is returned)
        moved = src @ T[:3, :3].T + T[:3, 3]
        dist, idx = tree.query(moved)
        keep = np.argpartition(dist, k - 1)[:k] if k < len(src) else np.arange(len(src))
        step = kabsch(moved[keep], dst[idx[keep]])
        T = step @ T
        rmse = float(np.sqrt(np.mean(dist[keep] ** 2)))
        angle = np.arccos(np.clip((np.trace(step[:3, :3]) - 1.0) / 2.0, -1.0, 1.0))
        if np.linalg.norm(step[:3, 3]) + radius * angle < cfg.tol_m:
            break
    return ICPResult(T, rmse, n_run)


def truncated_chamfer(points_a: np.ndarray, points_b: np.ndarray, tau_m: float) -> float:
    """Symmetric truncated Chamfer cost of two clouds in one frame, metres^2: the mean over both
    directions of min(nearest-neighbour distance, tau_m)^2. Points without a partner within
    tau_m (a handle turned away from where the other cloud has it) cost tau_m^2 each, whatever
    how far they are, so parts seen in only one cloud cost the same for every alignment.

    Args:
      points_a: (N, 3); points_b: (M, 3), metres.
      tau_m: truncation distance, metres (> 0).
    """
    from scipy.spatial import cKDTree

    if not tau_m > 0:
        raise ValueError(f"ndfjax.registration.truncated_chamfer: tau_m must be > 0, got {tau_m}")
    a, b = np.asarray(points_a, np.float64), np.asarray(points_b, np.float64)
    d_ab = cKDTree(b).query(a)[0]
    d_ba = cKDTree(a).query(b)[0]
    return float(np.mean(np.minimum(d_ab, tau_m) ** 2) + np.mean(np.minimum(d_ba, tau_m) ** 2))


class MultiStartResult(NamedTuple):
    """What `icp_multistart` found.

    Attributes:
      best: the chosen start's ICPResult.
      best_index: which start that was.
      scores: (K,) every start's `truncated_chamfer` after its ICP, metres^2.
      turns_deg: (K,) the rotation between each start's result and the first start's, degrees.
    """

    best: ICPResult
    best_index: int
    scores: np.ndarray
    turns_deg: np.ndarray


def icp_multistart(source_points: np.ndarray, target_points: np.ndarray, T_inits: np.ndarray,
                   cfg: ICPConfig | None = None, score_tau_m: float = 0.005,
                   turn_cost: float = 0.0, turn_scale_deg: float = 30.0) -> MultiStartResult:
    """`icp` from each of several starting guesses, the first being the prior guess; the result
    with the lowest cost

        score_k / score_0 + turn_cost * (turn_k / turn_scale_deg)^2

    where score is the aligned clouds' `truncated_chamfer` and turn_k the rotation between
    start k's result and start 0's. A local ICP keeps a near-symmetric object's small
    asymmetric part (a mug's handle) wherever it starts, so other starts cover the turns it
    cannot see; `turn_cost` makes a turn away from the prior buy a proportionately better fit,
    so that on a symmetric object (where every turn fits as well) the prior's is kept.

    Args:
      source_points: (N, 3) metres; target_points: (M, 3) metres.
      T_inits: (K, 4, 4) starting guesses of T_target_source, K >= 1, the prior first.
      cfg: ICP settings (None: ICPConfig()).
      score_tau_m: the truncation distance of the score, metres.
      turn_cost, turn_scale_deg: the turn's cost (0: the lowest score wins).

    Returns:
      MultiStartResult (the first start wins ties).
    """
    T_inits = np.asarray(T_inits, np.float64)
    if T_inits.ndim != 3 or T_inits.shape[1:] != (4, 4) or len(T_inits) < 1:
        raise ValueError(f"ndfjax.registration.icp_multistart: T_inits must be (K >= 1, 4, 4), "
                         f"got shape {T_inits.shape}")
    src = _check_cloud(source_points, "source_points")
    dst = _check_cloud(target_points, "target_points")
    results, scores = [], []
    for T0 in T_inits:
        r = icp(src, dst, T0, cfg)
        moved = src @ r.T_target_source[:3, :3].T + r.T_target_source[:3, 3]
        results.append(r)
        scores.append(truncated_chamfer(moved, dst, score_tau_m))
    R0 = results[0].T_target_source[:3, :3]
    turns = np.array([np.degrees(np.arccos(np.clip(
        (np.trace(R0.T @ r.T_target_source[:3, :3]) - 1.0) / 2.0, -1.0, 1.0))) for r in results])
    scores = np.asarray(scores)
    cost = scores / max(scores[0], 1e-30) + turn_cost * (turns / turn_scale_deg) ** 2
    k = int(np.argmin(cost))
    return MultiStartResult(results[k], k, scores, turns)
