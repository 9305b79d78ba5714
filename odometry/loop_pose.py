"""Metric relative pose of a verified loop: the query camera in the match camera's frame.

Methods (chosen from the inputs given):
- "stereo": the match frame's keypoints are triangulated from its rectified stereo pair
  (right-image correspondence by ZNCC block matching along the row, left-right checked),
  then PnP RANSAC + Gauss-Newton refinement against the query keypoints gives T_match_query
  (odometry.geometry.pnp_ransac_refine); its covariance adds the stereo points' depth
  noise (`stereo_pnp_covariance`). The pose must agree with the epipolar geometry: the
  pairs consistent with F and with the PnP pose must largely coincide (`_disagreement`).
- "stereo+icp": as "stereo", then refined by point-to-plane ICP between the two LiDAR scans
  (open3d), initialised from the visual estimate; the covariance then comes from the ICP's
  point-to-point Hessian (odometry.lidar.icp_covariance).
- "mono-essential": rotation and unit translation direction from the essential matrix;
  the covariance comes from the Sampson-error Hessian and leaves the scale unconstrained
  (variance `mono_scale_variance` along the translation direction). Without a scale, no
  LiDAR refinement is attempted for it. At small baselines (EuRoC pairs: 0.3-0.4 m at 3-5 m
  depth) E's rotation can be off by 10+ degrees while fitting the pairs to < 1 px
  (bas-relief ambiguity): prefer stereo.

Detector keypoints are often sparse and coarse (deep features on a stride-16 grid). When
`query_left` and `match_left` are both given and `extra_features` is on, ORB corners are
matched between the two images as well, kept only within `epipolar_px` of the detector's F
(or of an F fitted to them when F is None), and added to the 3-D-2-D pairs.
"""

from __future__ import annotations

import time

import cv2
import numpy as np
from pydantic import BaseModel, Field

from odometry.geometry import (
    PnPError,
    adjoint,
    pnp_ransac_refine,
    se3_exp,
    se3_inverse,
    skew,
)
from odometry.lidar import align_scans
from odometry.types import LoopPose


class LoopPoseConfig(BaseModel):
    """Thresholds of the loop-pose stage (pixels, metres, degrees)."""

    min_points: int = Field(20, ge=6)  # 3-D points needed before PnP
    min_inliers: int = Field(15, ge=6)  # PnP inliers needed
    reproj_threshold_px: float = Field(3.0, gt=0)
    max_rmse_px: float = Field(2.0, gt=0)
    min_sigma_px: float = Field(0.5, gt=0)  # floor of the keypoint noise in the covariance
    ransac_iterations: int = Field(500, ge=10)
    # stereo correspondence of the match keypoints (ZNCC block matching along the row)
    block_size: int = Field(11, ge=3)
    max_disparity_px: int = Field(160, ge=8)
    min_ncc: float = Field(0.8, ge=-1, le=1)
    uniqueness: float = Field(0.95, gt=0, le=1)  # 2nd peak (beyond +-2 px) below this x best
    max_lr_error_px: float = Field(1.0, gt=0)
    min_disparity_px: float = Field(1.0, gt=0)
    max_depth_m: float = Field(80.0, gt=0)
    # degeneracy: singular values s1 >= s2 >= s3 of the centred 3-D points, and the spread
    # of the query keypoints as a fraction of the image size (2 cx, 2 cy)
    min_line_ratio: float = Field(0.05, ge=0)  # s2 / s1 below: nearly collinear
    min_plane_ratio: float = Field(0.002, ge=0)  # s3 / s1 below: nearly exactly coplanar
    min_image_spread: float = Field(0.03, ge=0)  # std of x and of y over W and H
    # agreement of PnP with the epipolar geometry of the keypoint pairs
    epipolar_agreement_px: float = Field(3.0, gt=0)
    min_epipolar_agreement: float = Field(0.6, ge=0, le=1)
    # extra ORB correspondences between the two left images
    extra_features: bool = True
    orb_features: int = Field(2000, ge=0)
    ratio_test: float = Field(0.8, gt=0, le=1)
    epipolar_px: float = Field(2.0, gt=0)
    # LiDAR refinement
    icp_voxel_m: float = Field(0.5, gt=0)
    icp_max_distance_m: float = Field(1.0, gt=0)
    icp_iterations: int = Field(50, ge=1)
    min_icp_fitness: float = Field(0.3, ge=0, le=1)
    icp_covariance_inflation: float = Field(4.0, gt=0)
    # monocular
    mono_scale_variance: float = Field(1e6, gt=0)
    mono_refine_iterations: int = Field(10, ge=0)
    seed: int = 0


REJECTED_COVARIANCE = np.eye(6) * 1e6


def estimate_loop_pose(
    query_index: int,
    match_index: int,
    query_keypoints: np.ndarray,
    match_keypoints: np.ndarray,
    K: np.ndarray,
    *,
    baseline_m: float | None = None,
    match_left: np.ndarray | None = None,
    match_right: np.ndarray | None = None,
    query_left: np.ndarray | None = None,
    query_scan: np.ndarray | None = None,
    match_scan: np.ndarray | None = None,
    T_cam_lidar: np.ndarray | None = None,
    F: np.ndarray | None = None,
    config: LoopPoseConfig | None = None,
) -> LoopPose:
    """T_match_query of a verified loop with a 6x6 covariance (query frame), or a rejection.

    Keypoints: (M, 2) pixel pairs (query i <-> match i), e.g. the detector's RANSAC inliers.
    F: fundamental matrix match -> query (x_q^T F x_m = 0) or None. Stereo needs baseline_m,
    match_left and match_right (rectified); LiDAR refinement needs both scans (N, >=3, LiDAR
    frame) and T_cam_lidar. Without stereo the monocular essential-matrix method is used.
    """
    cfg = config or LoopPoseConfig()
    t0 = time.perf_counter()
    kq, km = _check_keypoints(query_keypoints, match_keypoints)
    K = _check_matrix(K, (3, 3), "K")
    if F is not None:
        F = _check_matrix(F, (3, 3), "F")
    timings: dict[str, float] = {}
    if cfg.extra_features and query_left is not None and match_left is not None:
        eq, em = extra_matches(query_left, match_left, F, cfg)
        kq, km = np.concatenate([kq, eq]), np.concatenate([km, em])
        timings["extra_features"] = _ms(t0)
    stereo = baseline_m is not None and match_left is not None and match_right is not None
    if stereo:
        out = _stereo_pose(query_index, match_index, kq, km, K, float(baseline_m), match_left,
                           match_right, F, cfg, timings)
        if out.ok and query_scan is not None and match_scan is not None:
            out = refine_with_icp(out, query_scan, match_scan, T_cam_lidar, cfg, timings)
    else:
        out = mono_essential_pose(query_index, match_index, kq, km, K, F, cfg)
    out.timings_ms = {**timings, **out.timings_ms, "total": _ms(t0)}
    return out


def _ms(t0: float) -> float:
    return 1e3 * (time.perf_counter() - t0)


def _reject(qi: int, mi: int, method: str, reason: str, **kw) -> LoopPose:
    return LoopPose(qi, mi, np.eye(4), REJECTED_COVARIANCE.copy(), False, method, reason, **kw)


def _check_keypoints(kq: np.ndarray, km: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    kq = np.asarray(kq, dtype=np.float64)
    km = np.asarray(km, dtype=np.float64)
    for name, k in (("query_keypoints", kq), ("match_keypoints", km)):
        if k.ndim != 2 or k.shape[1] != 2:
            raise ValueError(f"{name}: expected an (M, 2) array, got shape {k.shape}")
    if len(kq) != len(km):
        raise ValueError(f"query_keypoints ({len(kq)}) and match_keypoints ({len(km)}) differ "
                         "in length")
    good = np.isfinite(kq).all(1) & np.isfinite(km).all(1)
    return kq[good], km[good]


def _check_matrix(M: np.ndarray, shape: tuple[int, int], name: str) -> np.ndarray:
    M = np.asarray(M, dtype=np.float64)
    if M.shape != shape or not np.isfinite(M).all():
        raise ValueError(f"{name}: expected a finite {shape} matrix, got shape {M.shape}")
    return M


def _grey(img: np.ndarray, name: str) -> np.ndarray:
    img = np.asarray(img)
    if img.ndim != 2 or img.dtype != np.uint8:
        raise ValueError(f"{name}: expected a grey uint8 H x W image, got {img.dtype} "
                         f"{img.shape}")
    return img


def epipolar_distance(F: np.ndarray, kq: np.ndarray, km: np.ndarray) -> np.ndarray:
    """Symmetric point-to-epipolar-line distance (px) of pairs under x_q^T F x_m = 0."""
    hq = np.c_[kq, np.ones(len(kq))]
    hm = np.c_[km, np.ones(len(km))]
    lq = hm @ F.T  # epipolar lines in the query image
    lm = hq @ F  # epipolar lines in the match image
    e = np.abs(np.sum(hq * lq, axis=1))
    with np.errstate(divide="ignore", invalid="ignore"):
        d = 0.5 * (e / np.hypot(lq[:, 0], lq[:, 1]) + e / np.hypot(lm[:, 0], lm[:, 1]))
    return np.nan_to_num(d, nan=np.inf)


def extra_matches(query_left: np.ndarray, match_left: np.ndarray, F: np.ndarray | None,
                  cfg: LoopPoseConfig) -> tuple[np.ndarray, np.ndarray]:
    """ORB matches between the two left images that agree with F (query, match pixels)."""
    q, m = _grey(query_left, "query_left"), _grey(match_left, "match_left")
    orb = cv2.ORB_create(nfeatures=cfg.orb_features)
    kpq, dq = orb.detectAndCompute(q, None)
    kpm, dm = orb.detectAndCompute(m, None)
    empty = np.zeros((0, 2))
    if dq is None or dm is None or len(kpq) < 8 or len(kpm) < 8:
        return empty, empty
    pairs = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(dq, dm, k=2)
    good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < cfg.ratio_test * p[1].distance]
    if len(good) < 8:
        return empty, empty
    pq = np.array([kpq[g.queryIdx].pt for g in good], dtype=np.float64)
    pm = np.array([kpm[g.trainIdx].pt for g in good], dtype=np.float64)
    if F is None:
        cv2.setRNGSeed(cfg.seed)
        F, _ = cv2.findFundamentalMat(pm, pq, cv2.FM_RANSAC, cfg.epipolar_px, 0.999)
        if F is None or F.shape != (3, 3):
            return empty, empty
    keep = epipolar_distance(F, pq, pm) < cfg.epipolar_px
    return pq[keep], pm[keep]


def _row_search(src: np.ndarray, dst: np.ndarray, x: float, y: float, direction: int,
                cfg: LoopPoseConfig) -> tuple[float, float]:
    """Best ZNCC match of src's patch at (x, y) along dst's row y, at x - direction * d.

    d runs over 0..max_disparity_px; returns (sub-pixel x in dst, score), x NaN when the
    best score is below min_ncc or the peak is not unique.
    """
    b, D = cfg.block_size, cfg.max_disparity_px
    patch = cv2.getRectSubPix(src, (b, b), (x, y))
    strip = cv2.getRectSubPix(dst, (D + b, b), (x - direction * D / 2.0, y))
    score = cv2.matchTemplate(strip, patch, cv2.TM_CCOEFF_NORMED).ravel()  # D + 1 values
    k = int(np.argmax(score))
    best = float(score[k])
    others = np.r_[score[: max(k - 2, 0)], score[k + 3:]]
    if best < cfg.min_ncc or (others.size and others.max() > cfg.uniqueness * best):
        return float("nan"), best
    off = 0.0
    if 0 < k < len(score) - 1:  # parabola through the peak and its neighbours
        den = score[k - 1] - 2 * score[k] + score[k + 1]
        off = 0.5 * (score[k - 1] - score[k + 1]) / den if den < 0 else 0.0
    # strip column k is at dst x = x - direction * D / 2 - D / 2 + k
    return x - direction * D / 2.0 - D / 2.0 + k + off, best


def stereo_right_x(left: np.ndarray, right: np.ndarray, kps: np.ndarray,
                   cfg: LoopPoseConfig) -> np.ndarray:
    """Right-image x of left keypoints in a rectified pair (NaN where not found).

    1-D ZNCC block matching along the row (disparity 0..max_disparity_px, sub-pixel
    parabola), then back from the right match to the left image: kept when the round trip
    closes within max_lr_error_px and the disparity is at least min_disparity_px.
    """
    left, right = _grey(left, "match_left"), _grey(right, "match_right")
    if left.shape != right.shape:
        raise ValueError(f"match_left {left.shape} and match_right {right.shape} differ in size")
    out = np.full(len(kps), np.nan)
    h, w = left.shape
    half = cfg.block_size // 2
    for i, (x, y) in enumerate(np.asarray(kps, dtype=np.float64)):
        if not (half <= x < w - half and half <= y < h - half):
            continue
        xr, _ = _row_search(left, right, x, y, +1, cfg)
        if not np.isfinite(xr) or x - xr < cfg.min_disparity_px or xr < half:
            continue
        xl, _ = _row_search(right, left, xr, y, -1, cfg)
        if np.isfinite(xl) and abs(xl - x) <= cfg.max_lr_error_px:
            out[i] = xr
    return out


def degeneracy(points: np.ndarray, kq: np.ndarray, K: np.ndarray,
               cfg: LoopPoseConfig) -> str:
    """Why the 3-D-2-D pairs cannot constrain a pose ('' when they can)."""
    s = np.linalg.svd(points - points.mean(0), compute_uv=False)
    if s[0] <= 0 or s[1] / s[0] < cfg.min_line_ratio:
        return f"degenerate geometry: 3-D points nearly collinear (s2/s1 {s[1] / max(s[0], 1e-12):.3f})"
    if s[2] / s[0] < cfg.min_plane_ratio:
        return f"degenerate geometry: 3-D points coplanar (s3/s1 {s[2] / s[0]:.4f})"
    spread = np.std(kq, axis=0) / (2.0 * K[:2, 2])
    if spread.min() < cfg.min_image_spread:
        return f"degenerate geometry: keypoints spread over only {spread.min():.3f} of the image"
    return ""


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
        E, mask = cv2.findEssentialMat(km, kq, K, cv2.RANSAC, 0.999, cfg.epipolar_px)
        if E is None or E.shape != (3, 3):
            return None
    n, R, t, mask2 = cv2.recoverPose(E, km, kq, K, mask=mask.copy())
    if n < 5:
        return None
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t.ravel() / max(np.linalg.norm(t), 1e-12)
    return T, mask2.ravel() > 0


def _stereo_pose(qi: int, mi: int, kq: np.ndarray, km: np.ndarray, K: np.ndarray,
                 baseline: float, match_left: np.ndarray, match_right: np.ndarray,
                 F: np.ndarray | None, cfg: LoopPoseConfig, timings: dict) -> LoopPose:
    t0 = time.perf_counter()
    ur = stereo_right_x(match_left, match_right, km, cfg)
    fx = K[0, 0]
    depth = fx * baseline / (km[:, 0] - ur)
    keep = np.isfinite(depth) & (depth > 0) & (depth <= cfg.max_depth_m)
    X = np.c_[(km[:, 0] - K[0, 2]) * depth / fx, (km[:, 1] - K[1, 2]) * depth / K[1, 1], depth]
    X, q2d = X[keep], kq[keep]
    timings["stereo"] = _ms(t0)
    n = len(X)
    if n < cfg.min_points:
        return _reject(qi, mi, "stereo", f"too few 3-D points: {n} < {cfg.min_points} "
                       f"(of {len(km)} keypoints)", n_points=n)
    why = degeneracy(X, q2d, K, cfg)
    if why:
        return _reject(qi, mi, "stereo", why, n_points=n)
    t1 = time.perf_counter()
    try:
        res = pnp_ransac_refine(X, q2d, K, reproj_threshold_px=cfg.reproj_threshold_px,
                                ransac_iterations=cfg.ransac_iterations,
                                min_inliers=cfg.min_inliers, seed=cfg.seed)
    except PnPError as exc:
        return _reject(qi, mi, "stereo", f"PnP failed: {exc}", n_points=n)
    timings["pnp"] = _ms(t1)
    n_inl = int(res.inlier_mask.sum())
    common = {"n_points": n, "n_inliers": n_inl, "rmse_px": float(res.rmse)}
    if res.rmse > cfg.max_rmse_px:
        return _reject(qi, mi, "stereo", f"reprojection RMSE {res.rmse:.2f} px > "
                       f"{cfg.max_rmse_px}", **common)
    why = _disagreement(res.T, kq, km, K, F, cfg)
    if why:
        return _reject(qi, mi, "stereo", why, **common)
    inl = res.inlier_mask
    sigma = max(float(res.rmse) / np.sqrt(2.0), cfg.min_sigma_px)
    cov = stereo_pnp_covariance(res.T, X[inl], q2d[inl], K, baseline, sigma,
                                np.sqrt(2.0) * sigma)
    return LoopPose(qi, mi, res.T, cov, True, "stereo", **common)


def stereo_pnp_covariance(T_match_query: np.ndarray, X: np.ndarray, kq: np.ndarray,
                          K: np.ndarray, baseline: float, sigma_px: float,
                          sigma_disp_px: float) -> np.ndarray:
    """First-order covariance of the PnP pose including the stereo points' own uncertainty.

    PnP treats the triangulated points as exact, which makes its covariance over-confident
    by the depth noise of the stereo points (large at loop-closure depths). Here each
    residual's 2x2 covariance is S_i = sigma_px^2 I + A_i Sigma_X_i A_i^T (A_i: projection
    Jacobian w.r.t. the point, Sigma_X_i: triangulation covariance from pixel noise sigma_px
    and disparity noise sigma_disp_px), and the unweighted least-squares pose has the
    sandwich covariance H^-1 (sum B_i^T S_i B_i) H^-1 with H = sum B_i^T B_i (B_i: Jacobian
    w.r.t. the right perturbation of T_match_query, GTSAM order, query frame).
    """
    fx, fy = K[0, 0], K[1, 1]
    T_qm = se3_inverse(T_match_query)
    R = T_qm[:3, :3]
    Y = X @ R.T + T_qm[:3, 3]
    x, y, z = Y[:, 0], Y[:, 1], Y[:, 2]
    n = len(X)
    P = np.zeros((n, 2, 3))  # d(u, v) / dY
    P[:, 0, 0], P[:, 0, 2] = fx / z, -fx * x / z**2
    P[:, 1, 1], P[:, 1, 2] = fy / z, -fy * y / z**2
    dY = np.zeros((n, 3, 6))  # dY / dxi for T_match_query @ Exp(xi): [Y]x, -I
    dY[:, 0, 1], dY[:, 0, 2] = z, -y
    dY[:, 1, 0], dY[:, 1, 2] = -z, x
    dY[:, 2, 0], dY[:, 2, 1] = y, -x
    dY[:, 0, 3] = dY[:, 1, 4] = dY[:, 2, 5] = -1.0
    B = P @ dY  # (n, 2, 6)
    Z = X[:, 2]
    disp = fx * baseline / Z
    G = np.zeros((n, 3, 3))  # dX / d(u_m, v_m, disparity)
    G[:, 0, 0], G[:, 1, 1] = Z / fx, Z / fy
    G[:, :, 2] = -X / disp[:, None]
    Sx = G @ np.diag([sigma_px**2, sigma_px**2, sigma_disp_px**2]) @ G.transpose(0, 2, 1)
    A = P @ R  # d(u, v) / dX
    S = sigma_px**2 * np.eye(2) + A @ Sx @ A.transpose(0, 2, 1)
    H = np.einsum("nki,nkj->ij", B, B)
    M = np.einsum("nki,nkl,nlj->ij", B, S, B)
    Hi = np.linalg.inv(H)
    cov = Hi @ M @ Hi
    return 0.5 * (cov + cov.T)


def pose_fundamental(T_match_query: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Fundamental matrix (match -> query) implied by a relative pose of one camera K."""
    T = se3_inverse(T_match_query)
    Ki = np.linalg.inv(K)
    return Ki.T @ (skew(T[:3, 3]) @ T[:3, :3]) @ Ki


def _disagreement(T_match_query: np.ndarray, kq: np.ndarray, km: np.ndarray, K: np.ndarray,
                  F: np.ndarray | None, cfg: LoopPoseConfig) -> str:
    """'' when the PnP pose agrees with the epipolar geometry F, else why not.

    Both geometries select the pairs within epipolar_agreement_px of their epipolar lines
    (F: the given one, or one fitted by RANSAC when None); they agree when the two selections
    overlap by at least min_epipolar_agreement (intersection over union). Comparing the
    rotation / translation direction decomposed from E instead is ill-conditioned at
    loop-closure baselines (bas-relief ambiguity: on the EuRoC pairs E's rotation is 8-13
    deg off while both poses fit the pairs to < 1 px).
    """
    if F is None:
        cv2.setRNGSeed(cfg.seed)
        F, _ = cv2.findFundamentalMat(km, kq, cv2.FM_RANSAC, cfg.epipolar_px, 0.999)
        if F is None or F.shape != (3, 3):
            return "PnP disagrees with F: no fundamental matrix fits the keypoints"
    thr = cfg.epipolar_agreement_px
    by_f = epipolar_distance(F, kq, km) < thr
    by_pnp = epipolar_distance(pose_fundamental(T_match_query, K), kq, km) < thr
    iou = float((by_f & by_pnp).sum() / max((by_f | by_pnp).sum(), 1))
    if iou < cfg.min_epipolar_agreement:
        return (f"PnP disagrees with F: their epipolar inlier sets ({by_f.sum()} and "
                f"{by_pnp.sum()} of {len(kq)} pairs within {thr} px) overlap by {iou:.0%}")
    return ""


def refine_with_icp(vis: LoopPose, query_scan: np.ndarray, match_scan: np.ndarray,
                    T_cam_lidar: np.ndarray | None = None, config: LoopPoseConfig | None = None,
                    timings: dict | None = None) -> LoopPose:
    """Refine a visual loop pose by point-to-plane ICP of the query scan onto the match scan.

    Scans are (N, >=3) LiDAR-frame points; the estimate is moved into the LiDAR frame with
    T_cam_lidar (identity if None), refined (odometry.lidar.align_scans) and moved back.
    Rejected (ok False) when the ICP fitness (fraction of query points with a match within
    icp_max_distance_m) is below min_icp_fitness. The covariance is the ICP's Hessian
    covariance, transformed to the query camera frame.
    """
    cfg = config or LoopPoseConfig()
    t0 = time.perf_counter()
    X = np.eye(4) if T_cam_lidar is None else _check_matrix(T_cam_lidar, (4, 4), "T_cam_lidar")
    Xi = se3_inverse(X)
    al = align_scans(query_scan, match_scan, Xi @ vis.T_match_query @ X, voxel=cfg.icp_voxel_m,
                     max_distance=cfg.icp_max_distance_m, iterations=cfg.icp_iterations,
                     inflation=cfg.icp_covariance_inflation)
    if timings is not None:
        timings["icp"] = _ms(t0)
    common = {"n_points": vis.n_points, "n_inliers": vis.n_inliers, "rmse_px": vis.rmse_px,
              "icp_fitness": al.fitness, "timings_ms": dict(vis.timings_ms)}
    quality = f"ICP fitness {al.fitness:.2f}, inlier RMSE {al.inlier_rmse:.3f} m"
    if al.fitness < cfg.min_icp_fitness:
        return _reject(vis.query_index, vis.match_index, "stereo+icp",
                       f"{quality}: fitness < {cfg.min_icp_fitness}", **common)
    ad = adjoint(X)
    return LoopPose(vis.query_index, vis.match_index, X @ al.T @ Xi, ad @ al.covariance @ ad.T,
                    True, "stereo+icp", quality, **common)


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
    T_match_query (numerical Jacobian; the scale direction is in its null space), plus
    `mono_scale_variance` along the unit translation direction (query frame).
    """
    t0 = time.perf_counter()
    ess = essential_pose(kq, km, K, F, cfg) if F is not None else None
    if ess is None:  # no F, or F gave no pose: fit E to the keypoints
        ess = essential_pose(kq, km, K, None, cfg)
    if ess is None:
        return _reject(qi, mi, "mono-essential", "no essential matrix could be recovered",
                       n_points=len(kq))
    T_qm, inl = ess
    n_inl = int(inl.sum())
    if n_inl < cfg.min_inliers:
        return _reject(qi, mi, "mono-essential", f"too few essential-matrix inliers: {n_inl} < "
                       f"{cfg.min_inliers}", n_points=len(kq), n_inliers=n_inl)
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
    s2 = max(float(np.sum(r0**2)) / max(n_inl - 5, 1), (0.1 / K[0, 0]) ** 2)
    u = np.zeros(6)
    u[3:] = T0[:3, :3].T @ T0[:3, 3]  # translation direction in the query frame
    u /= np.linalg.norm(u)
    P = np.eye(6) - np.outer(u, u)
    H = P @ (J.T @ J) @ P
    cov = s2 * np.linalg.pinv(H, rcond=1e-10) + cfg.mono_scale_variance * np.outer(u, u)
    cov = 0.5 * (cov + cov.T)
    if rmse_px > cfg.max_rmse_px:
        return _reject(qi, mi, "mono-essential", f"Sampson RMSE {rmse_px:.2f} px > "
                       f"{cfg.max_rmse_px}", n_points=len(kq), n_inliers=n_inl, rmse_px=rmse_px)
    return LoopPose(qi, mi, T0, cov, True, "mono-essential", n_points=len(kq), n_inliers=n_inl,
                    rmse_px=rmse_px, timings_ms={"essential": _ms(t0)})
