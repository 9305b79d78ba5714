"""Whether a verified candidate is a loop: a rule that transfers across cameras and scenes.

A fixed inlier count (the paper's tau) means different things at 160x120 and at 1241x376,
with 40 or 400 ratio-test matches. The a-contrario rule asks instead how likely the inliers
are by chance (Moisan & Stival 2004, ORSA; Rabin et al. 2010 for F):

    NFA = 3 (n - 7) C(n, k) C(k, 7) alpha^(k - 7),   alpha = 2 t D / A

n ratio-test matches, k of them inside the RANSAC threshold t (px) of their epipolar line,
D and A the query image's diagonal and area (alpha: the chance that a random point lies in a
band of width 2t across the image), 3 (n - 7) C(n, k) C(k, 7) the number of models and inlier
sets RANSAC could have picked. A candidate is accepted when log10 NFA <= `max_log10_nfa`
(0: at most one such coincidence expected among all tests, the a-contrario convention).

The coverage rule asks where the inliers are instead of how many: the cells of a G x G grid
over each image that hold at least one inlier, the smaller count of the two images. A
revisit matches the scene across the view; a look-alike (a zebra crossing, a parked car, a
repeated facade) matches one object, in a few cells however many inliers it has. The grid
divides the image, not pixels, so the count means the same at any resolution.
"""

from __future__ import annotations

from math import lgamma, log, sqrt

import numpy as np

MIN_SAMPLE = 7  # points of the F sample


def _log_binom(n: int, k: int) -> float:
    return lgamma(n + 1) - lgamma(k + 1) - lgamma(n - k + 1)


def epipolar_alpha(width: int, height: int, threshold_px: float) -> float:
    """Chance that a uniformly random point lies within threshold_px of a line across the
    image (capped at 1)."""
    if width <= 0 or height <= 0 or threshold_px <= 0:
        raise ValueError(f"epipolar_alpha: need a positive image size and threshold, got "
                         f"{width}x{height}, {threshold_px} px")
    return min(1.0, 2.0 * threshold_px * sqrt(width**2 + height**2) / (width * height))


def log10_nfa(n_matches: int, n_inliers: int, width: int, height: int,
              threshold_px: float) -> float:
    """log10 of the number of false alarms of k inliers among n matches (ORSA, F model);
    +inf when there are too few inliers to fit F at all."""
    n, k = int(n_matches), int(n_inliers)
    if k > n:
        raise ValueError(f"log10_nfa: {k} inliers > {n} matches")
    if k <= MIN_SAMPLE:
        return float("inf")
    alpha = epipolar_alpha(width, height, threshold_px)
    ln = (log(3.0 * (n - MIN_SAMPLE)) + _log_binom(n, k) + _log_binom(k, MIN_SAMPLE)
          + (k - MIN_SAMPLE) * log(alpha))
    return ln / log(10.0) if alpha < 1.0 else float("inf")


def significance(n_matches: int, n_inliers: int, width: int, height: int,
                 threshold_px: float) -> float:
    """-log10 NFA: larger is more significant (a score for PR sweeps)."""
    return -log10_nfa(n_matches, n_inliers, width, height, threshold_px)


def occupied_cells(points: np.ndarray, extent: tuple[float, float], grid: int) -> int:
    """Cells of a grid x grid division of [0, W) x [0, H) holding at least one point.
    (odometry.loop_matching.occupied_cells is its twin for the loop pose's checks: the two
    libraries never import each other, docs/ARCHITECTURE.md.)"""
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    if not len(pts):
        return 0
    w, h = extent
    if not (w > 0 and h > 0) or grid < 1:
        raise ValueError(f"occupied_cells: need a positive extent and grid, got {extent}, {grid}")
    cx = np.clip(np.floor(pts[:, 0] * grid / w), 0, grid - 1).astype(np.int64)
    cy = np.clip(np.floor(pts[:, 1] * grid / h), 0, grid - 1).astype(np.int64)
    return int(np.unique(cy * grid + cx).size)


def inlier_cells(query_points: np.ndarray, match_points: np.ndarray,
                 query_extent: tuple[float, float], match_extent: tuple[float, float],
                 grid: int) -> int:
    """The coverage rule's score: occupied cells of the inliers, the smaller of the two
    images (query_points[i] <-> match_points[i])."""
    return min(occupied_cells(query_points, query_extent, grid),
               occupied_cells(match_points, match_extent, grid))


def keypoint_extent(keypoints: np.ndarray) -> tuple[int, int]:
    """(W, H) covered by (N, 2) keypoints; (1, 1) without any."""
    kp = np.asarray(keypoints, np.float64).reshape(-1, 2)
    if not len(kp):
        return 1, 1
    return int(np.ceil(kp[:, 0].max())) + 1, int(np.ceil(kp[:, 1].max())) + 1


def pair_inlier_cells(pairs: np.ndarray, query_keypoints: np.ndarray,
                      match_keypoints: np.ndarray, grid: int) -> int:
    """`inlier_cells` of (K, 2) inlier index pairs (query feature, match feature), each
    image's grid over its keypoints' extent (the image size is not stored with a frame)."""
    kq = np.asarray(query_keypoints, np.float64).reshape(-1, 2)
    km = np.asarray(match_keypoints, np.float64).reshape(-1, 2)
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    return inlier_cells(kq[pairs[:, 0]], km[pairs[:, 1]], keypoint_extent(kq),
                        keypoint_extent(km), grid)


# ------------------------------------------------------------------ planar verifications
# ORB-SLAM2's model selection between a homography and a fundamental matrix (Mur-Artal et al.
# 2015, Initializer::CheckHomography / CheckFundamental): chi-square gates at 95 % for a
# 2-dof point transfer (5.991) and a 1-dof epipolar distance (3.841), each in-gate match
# scoring 5.991 - chi2 in both directions; R_H = S_H / (S_H + S_F) > 0.40 selects H.
CHI2_H, CHI2_F = 5.991, 3.841
PLANAR_RH = 0.40  # ORB-SLAM2's own value, not tuned here


def _transfer_sq(H: np.ndarray, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    p = np.c_[src, np.ones(len(src))] @ H.T
    with np.errstate(divide="ignore", invalid="ignore"):
        proj = p[:, :2] / p[:, 2:3]
    d = np.sum((proj - dst) ** 2, axis=1)
    return np.where(np.isfinite(d), d, np.inf)


def _epipolar_sq(F: np.ndarray, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Squared distance of dst from the epipolar line F src."""
    lines = np.c_[src, np.ones(len(src))] @ F.T
    num = np.sum(lines[:, :2] * dst, axis=1) + lines[:, 2]
    den = np.sum(lines[:, :2] ** 2, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        d = num**2 / den
    return np.where(np.isfinite(d), d, np.inf)


def _gated_score(chi2: np.ndarray, gate: float) -> float:
    return float(np.sum(np.where(chi2 <= gate, CHI2_H - chi2, 0.0)))


def homography_score_ratio(pts_query: np.ndarray, pts_match: np.ndarray, F: np.ndarray,
                           threshold_px: float, seed: int = 0) -> float:
    """R_H of ORB-SLAM2 over the ratio-test matches (pts_query[i] <-> pts_match[i]) given the
    verified F (x_query^T F x_match = 0): near 1 when one plane explains the matches as well
    as F does, which is what a repeated planar pattern elsewhere (a zebra crossing, a poster,
    floor tiles) gives; sigma so that F's chi-square gate is the RANSAC threshold. 1.0 when
    no homography can be fitted to fewer than 4 matches, 0.0 when neither model scores."""
    import cv2  # the detector's dependency already; kept local so the module stays light

    q = np.asarray(pts_query, np.float64).reshape(-1, 2)
    m = np.asarray(pts_match, np.float64).reshape(-1, 2)
    if len(q) != len(m):
        raise ValueError(f"homography_score_ratio: {len(q)} vs {len(m)} points")
    if len(q) < 4:
        return 1.0
    inv_var = CHI2_F / threshold_px**2  # 1 / sigma^2
    cv2.setRNGSeed(int(seed))
    H, _ = cv2.findHomography(m, q, cv2.RANSAC, np.sqrt(CHI2_H / inv_var))
    if H is None or not np.all(np.isfinite(H)) or abs(np.linalg.det(H)) < 1e-12:
        s_h = 0.0
    else:
        s_h = (_gated_score(_transfer_sq(H, m, q) * inv_var, CHI2_H)
               + _gated_score(_transfer_sq(np.linalg.inv(H), q, m) * inv_var, CHI2_H))
    F = np.asarray(F, np.float64)
    s_f = (_gated_score(_epipolar_sq(F, m, q) * inv_var, CHI2_F)
           + _gated_score(_epipolar_sq(F.T, q, m) * inv_var, CHI2_F))
    return s_h / (s_h + s_f) if s_h + s_f > 0 else 0.0
