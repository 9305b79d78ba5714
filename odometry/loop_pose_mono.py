"""Monocular loop pose: rotation and unit translation direction from the essential matrix.

E = K^T F K (or E fitted by RANSAC), decomposed by cv2.recoverPose, then refined by
Gauss-Newton on the inliers' Sampson errors. The covariance comes from the Sampson-error
Hessian and leaves the scale unconstrained (`mono_scale_variance` along the translation
direction). At small baselines or on near-planar scenes E's rotation can be off by 10+
degrees while fitting the pairs to < 1 px, and the Hessian does not show it (EuRoC V1: 12 deg
error at 0.2 deg reported sd). So E is re-estimated on random halves of the inliers: a rotation
spread above `mono_max_rotation_spread_deg` rejects the pose, a smaller one is added to the
covariance. `odometry.loop_pose` prefers stereo when it can.
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from odometry.geometry import se3_exp, se3_inverse, se3_log, skew
from odometry.loop_config import LoopPoseConfig, elapsed_ms, rejected_pose
from odometry.loop_matching import epipolar_distance
from odometry.types import LoopPose


def essential_pose(kq: np.ndarray, km: np.ndarray, K: np.ndarray, F: np.ndarray | None,
                   cfg: LoopPoseConfig) -> tuple[np.ndarray, np.ndarray] | None:
    """T_query_match (unit translation) from E = K^T F K or E fitted to the keypoints.

    Returns (T_query_match, inlier mask) or None when E cannot be found.
    """
    if len(kq) < 8:
        return None
    if F is not None:
        E = K.T @ F @ K
        mask = (epipolar_distance(F, kq, km) < max(cfg.reproj_threshold_px, 1.0))
        mask = mask.astype(np.uint8).reshape(-1, 1)
    else:
        cv2.setRNGSeed(cfg.seed)
        try:
            E, mask = cv2.findEssentialMat(km, kq, K, cv2.RANSAC, 0.999, cfg.epipolar_px)
        except cv2.error:  # the 5-point solver asserts on degenerate samples: no E, no crash
            return None
        if E is None or E.shape != (3, 3):
            return None
    n, R, t, mask2 = cv2.recoverPose(E, km, kq, K, mask=mask.copy())
    if n < 5:
        return None
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t.ravel() / max(np.linalg.norm(t), 1e-12)
    return T, mask2.ravel() > 0


def resample_scatter(kq: np.ndarray, km: np.ndarray, K: np.ndarray, T_match_query: np.ndarray,
                     cfg: LoopPoseConfig) -> tuple[float, np.ndarray]:
    """E re-estimated on `cfg.mono_resamples` random halves of the matches: the largest
    rotation difference to T_match_query (deg) and the scatter E[xi xi^T] (6x6, right
    perturbation of T_match_query, unit translations) of the re-estimates."""
    rng = np.random.default_rng(cfg.seed)
    xis, worst = [], 0.0
    for i in range(cfg.mono_resamples):
        idx = np.sort(rng.choice(len(kq), len(kq) // 2, replace=False))
        ess = essential_pose(kq[idx], km[idx], K, None,
                             cfg.model_copy(update={"seed": cfg.seed + i}))
        if ess is None:
            continue
        T_i = se3_inverse(ess[0])
        xi = se3_log(se3_inverse(T_match_query) @ T_i)
        worst = max(worst, float(np.degrees(np.linalg.norm(xi[:3]))))
        xis.append(xi)
    if not xis:
        return float("inf"), np.zeros((6, 6))
    X = np.array(xis)
    return worst, X.T @ X / len(X)


def _sampson(T_query_match: np.ndarray, xq: np.ndarray, xm: np.ndarray) -> np.ndarray:
    """Sampson errors (normalised image units) of pairs under the pose's essential matrix."""
    E = skew(T_query_match[:3, 3]) @ T_query_match[:3, :3]
    Exm, Etxq = xm @ E.T, xq @ E
    num = np.sum(xq * Exm, axis=1)
    den = Exm[:, 0] ** 2 + Exm[:, 1] ** 2 + Etxq[:, 0] ** 2 + Etxq[:, 1] ** 2
    return num / np.sqrt(np.maximum(den, 1e-18))


def _sampson_jacobian(T_match_query: np.ndarray, xq: np.ndarray,
                      xm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sampson errors and their numerical Jacobian w.r.t. a right perturbation of the pose."""

    def res(xi: np.ndarray) -> np.ndarray:
        return _sampson(se3_inverse(T_match_query @ se3_exp(xi)), xq, xm)

    r0 = res(np.zeros(6))
    h = 1e-6
    return r0, np.stack([(res(h * e) - r0) / h for e in np.eye(6)], axis=1)


def mono_essential_pose(qi: int, mi: int, kq: np.ndarray, km: np.ndarray, K: np.ndarray,
                        F: np.ndarray | None, cfg: LoopPoseConfig) -> LoopPose:
    """Rotation + unit translation direction from E; scale left unconstrained.

    E (RANSAC, or K^T F K) is refined by Gauss-Newton on the inliers' Sampson errors.
    Covariance: s^2 inv(J^T J) of the Sampson errors w.r.t. a right perturbation of
    T_match_query (numerical Jacobian; the scale direction is in its null space), plus the
    half-sample scatter (`resample_scatter`) off the scale direction, plus
    `mono_scale_variance` along the unit translation direction (query frame).
    """
    t0 = time.perf_counter()
    ess = essential_pose(kq, km, K, F, cfg) if F is not None else None
    if ess is None:  # no F, or F gave no pose: fit E to the keypoints
        ess = essential_pose(kq, km, K, None, cfg)
    if ess is None:
        return rejected_pose(qi, mi, "mono-essential", "no essential matrix could be recovered",
                             n_points=len(kq))
    T_qm, inl = ess
    n_inl = int(inl.sum())
    if n_inl < cfg.min_inliers:
        return rejected_pose(qi, mi, "mono-essential", "too few essential-matrix inliers: "
                             f"{n_inl} < {cfg.min_inliers}", n_points=len(kq), n_inliers=n_inl)
    Ki = np.linalg.inv(K)
    xq = np.c_[kq[inl], np.ones(n_inl)] @ Ki.T
    xm = np.c_[km[inl], np.ones(n_inl)] @ Ki.T
    T0 = se3_inverse(T_qm)  # T_match_query, unit translation
    huber = 1.0 / K[0, 0]
    for _ in range(cfg.mono_refine_iterations):  # Gauss-Newton (Huber) on Sampson errors
        r0, J = _sampson_jacobian(T0, xq, xm)
        w = np.minimum(1.0, huber / np.maximum(np.abs(r0), 1e-15))
        step = -np.linalg.pinv(J.T @ (J * w[:, None]), rcond=1e-10) @ (J.T @ (w * r0))
        T0 = T0 @ se3_exp(step)
        T0[:3, 3] /= np.linalg.norm(T0[:3, 3])
        if np.linalg.norm(step) < 1e-10:
            break
    r0, J = _sampson_jacobian(T0, xq, xm)
    rmse_px = float(np.sqrt(np.mean(r0**2)) * K[0, 0])
    if rmse_px > cfg.max_rmse_px:
        return rejected_pose(qi, mi, "mono-essential", f"Sampson RMSE {rmse_px:.2f} px > "
                             f"{cfg.max_rmse_px}", n_points=len(kq), n_inliers=n_inl,
                             rmse_px=rmse_px)
    spread_deg, scatter = (resample_scatter(kq[inl], km[inl], K, T0, cfg)
                           if cfg.mono_resamples else (0.0, np.zeros((6, 6))))
    if spread_deg > cfg.mono_max_rotation_spread_deg:
        return rejected_pose(qi, mi, "mono-essential", "degenerate geometry: essential matrices "
                             f"of half the inliers disagree by {spread_deg:.1f} deg in rotation "
                             f"(> {cfg.mono_max_rotation_spread_deg}; planar scene or too little "
                             "parallax)", n_points=len(kq), n_inliers=n_inl)
    s2 = max(float(np.sum(r0**2)) / max(n_inl - 5, 1), (0.1 / K[0, 0]) ** 2)
    u = np.zeros(6)
    u[3:] = T0[:3, :3].T @ T0[:3, 3]  # translation direction in the query frame
    u /= np.linalg.norm(u)
    P = np.eye(6) - np.outer(u, u)
    H = P @ (J.T @ J) @ P
    cov = (s2 * np.linalg.pinv(H, rcond=1e-10) + P @ scatter @ P
           + cfg.mono_scale_variance * np.outer(u, u))
    cov = 0.5 * (cov + cov.T)
    return LoopPose(qi, mi, T0, cov, True, "mono-essential", n_points=len(kq), n_inliers=n_inl,
                    rmse_px=rmse_px, timings_ms={"essential": elapsed_ms(t0)})
