"""Metric relative pose of a verified loop: the query camera in the match camera's frame.

Methods (chosen from the inputs given):
- "stereo": the match frame's keypoints are triangulated from its rectified stereo pair
  (right-image correspondence by ZNCC block matching along the row, left-right checked,
  then corrected by the rig's right-image offset when one is given: `right_offset_px`, e.g.
  the stereo VO's running estimate, since an offset of c0 px stretches every depth by
  about c0 / disparity), then PnP RANSAC + Gauss-Newton refinement against the query
  keypoints gives T_match_query (odometry.geometry.pnp_ransac_refine); its covariance adds
  the stereo points' depth noise (`stereo_pnp_covariance`).
- "stereo+icp": as "stereo", then refined by point-to-plane ICP between the two LiDAR scans
  (open3d), initialised from the visual estimate; the covariance then comes from the ICP's
  point-to-point Hessian (odometry.lidar.icp_covariance).
- "mono-essential" (`odometry.loop_pose_mono`): rotation and unit translation direction
  from the essential matrix; the covariance comes from the Sampson-error Hessian and leaves
  the scale unconstrained (variance `mono_scale_variance` along the translation direction).
  Without a scale, no LiDAR refinement is attempted for it. At small baselines (EuRoC pairs:
  0.3-0.4 m at 3-5 m depth) E's rotation can be off by 10+ degrees while fitting the pairs
  to < 1 px (bas-relief ambiguity): prefer stereo.

Measurements. The detector's keypoints are cell centres of a stride-16 CNN grid (up to
5.7 px off), and features of the same cell of two images often match whatever the content;
such "stationary" pairs fit T = I at any depth. So when `query_left` and `match_left` are
given and `extra_features` is on, ORB corners are matched between the two images, kept only
within `epipolar_px` of the detector's F (or of an F fitted to them when F is None), and
they alone are the 2-D/3-D pairs (`pnp_detector_keypoints` adds the detector's too);
otherwise the given pairs are (`odometry.loop_matching` holds the ORB, stereo and epipolar
helpers). Thresholds: `odometry.loop_config.LoopPoseConfig`.

Checks, in the order they run; the first that fails rejects the pose (ok False, identity,
`REJECTED_COVARIANCE`) and names itself in `reason`:
 1. input: keypoint shapes, K, F, images and scans (ValueError naming the input);
 2. "too few 3-D points": match keypoints with a stereo depth < min_points;
 3. "degenerate geometry": 3-D points nearly collinear (min_line_ratio) or exactly coplanar
    (min_plane_ratio), or query keypoints spread (std) under min_image_spread;
 4. "PnP failed": fewer than min_inliers PnP RANSAC inliers;
 5. "reprojection RMSE" above max_rmse_px;
 6. "PnP disagrees with F": the pairs within epipolar_agreement_px of F and of the PnP
    pose's own F (`pose_fundamental`) overlap by less than min_epipolar_agreement (IoU);
 7. "inliers cluster in a small image area": the PnP inliers occupy fewer than
    min_inlier_cells cells of coverage_grid in the query or the match image;
 with LiDAR scans ("stereo+icp", `refine_with_icp`):
 8. "fitness": ICP fitness below min_icp_fitness;
 9. "structure fitness": fitness of the points off each scan's dominant plane (the ground
    matches under any pose at the sensor's height) below min_icp_structure_fitness;
10. "inlier RMSE" of the ICP above max_icp_rmse_m;
11. "disagrees with the visual pose": the ICP correction's chi-square under the visual +
    ICP covariances (plus an error floor, both being over-confident) above
    max_icp_correction_chi2.
The monocular method has its own: no E, too few E inliers, Sampson RMSE, and the
half-sample rotation spread (`odometry.loop_pose_mono`).
"""

from __future__ import annotations

import time

import cv2
import numpy as np
from scipy.spatial import cKDTree

from odometry.geometry import adjoint, se3_inverse, se3_log
from odometry.keyframes import correct_right_x
from odometry.lidar import align_scans, voxel_centroids
from odometry.loop_config import LoopPoseConfig, elapsed_ms, rejected_pose
from odometry.loop_matching import (
    epipolar_distance,
    even_subset,
    extra_matches,
    occupied_cells,
    pose_fundamental,
    stereo_right_x,
)
from odometry.loop_pose_mono import mono_essential_pose
from odometry.pnp import PnPError, pnp_ransac_refine
from odometry.types import LoopPose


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
    right_offset_px: np.ndarray | None = None,
) -> LoopPose:
    """T_match_query of a verified loop with a 6x6 covariance (query frame), or a rejection.

    Keypoints: (M, 2) pixel pairs (query i <-> match i), e.g. the detector's RANSAC inliers;
    with query_left (and extra_features) the ORB pairs that fit F replace them as the
    measurements unless `pnp_detector_keypoints` (module docstring: grid pairs).
    F: fundamental matrix match -> query (x_q^T F x_m = 0) or None. Stereo needs baseline_m,
    match_left and match_right (rectified); LiDAR refinement needs both scans (N, >=3, LiDAR
    frame) and T_cam_lidar. Without stereo the monocular essential-matrix method is used.
    right_offset_px: (c0, c1[, c2]) of the rig's right-image x offset, u_r = u_r_ideal + c0 + c1
    (u_r_ideal - cx) / fx [+ c2 (v - cy) / fy] (`odometry.local_ba`; the stereo VO's
    `rig_offset`), or None.
    """
    cfg = config or LoopPoseConfig()
    t0 = time.perf_counter()
    kq, km = _check_keypoints(query_keypoints, match_keypoints)
    K = _check_matrix(K, (3, 3), "K")
    if F is not None:
        F = _check_matrix(F, (3, 3), "F")
    offset = None
    if right_offset_px is not None:
        offset = np.asarray(right_offset_px, dtype=np.float64)
        if offset.shape not in ((2,), (3,)) or not np.isfinite(offset).all():
            raise ValueError(f"right_offset_px: expected 2 or 3 finite numbers (c0, c1[, c2]), "
                             f"got shape {offset.shape}")
    timings: dict[str, float] = {}
    if cfg.extra_features and query_left is not None and match_left is not None:
        eq, em = extra_matches(query_left, match_left, F, cfg)
        if cfg.pnp_detector_keypoints:
            kq, km = np.concatenate([kq, eq]), np.concatenate([km, em])
            pairs = f"keypoint pairs, {len(eq)} of them ORB"
        else:  # the detector's grid pairs gave F (which eq, em fit); ORB pairs measure
            pairs = f"ORB pairs; the {len(kq)} given pairs set F only"
            kq, km = eq, em
        timings["extra_features"] = elapsed_ms(t0)
    else:
        pairs = "keypoint pairs"
    stereo = baseline_m is not None and match_left is not None and match_right is not None
    if stereo:
        out = _stereo_pose(query_index, match_index, kq, km, K, float(baseline_m), match_left,
                           match_right, F, cfg, timings, pairs, offset)
        if out.ok and query_scan is not None and match_scan is not None:
            out = refine_with_icp(out, query_scan, match_scan, T_cam_lidar, cfg, timings)
    else:
        out = mono_essential_pose(query_index, match_index, kq, km, K, F, cfg)
    out.timings_ms = {**timings, **out.timings_ms, "total": elapsed_ms(t0)}
    return out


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


def clustering(inl_q: np.ndarray, inl_m: np.ndarray, image_size: tuple[int, int],
               cfg: LoopPoseConfig) -> str:
    """Why the PnP inliers cover too little of the query or match image ('' if they don't).

    Counts the cells of `cfg.coverage_grid` holding an inlier in each image; fewer than
    `min_inlier_cells` in either is the signature of aliasing on one repeated pattern.
    """
    nx, ny = cfg.coverage_grid
    cq = occupied_cells(inl_q, image_size, cfg.coverage_grid)
    cm = occupied_cells(inl_m, image_size, cfg.coverage_grid)
    if min(cq, cm) < cfg.min_inlier_cells:
        return (f"inliers cluster in a small image area: they occupy {cq} (query) and {cm} "
                f"(match) of {nx}x{ny} grid cells, fewer than {cfg.min_inlier_cells}")
    return ""


def _stereo_pose(qi: int, mi: int, kq: np.ndarray, km: np.ndarray, K: np.ndarray,
                 baseline: float, match_left: np.ndarray, match_right: np.ndarray,
                 F: np.ndarray | None, cfg: LoopPoseConfig, timings: dict,
                 pairs: str = "keypoint pairs", offset: np.ndarray | None = None) -> LoopPose:
    t0 = time.perf_counter()
    if cfg.max_stereo_points is not None:
        keep = even_subset(km, match_left.shape[1::-1], cfg.max_stereo_points)
        kq, km = kq[keep], km[keep]
    ur = stereo_right_x(match_left, match_right, km, cfg)
    if offset is not None:
        ur = correct_right_x(ur, offset, K, km[:, 1])
    fx = K[0, 0]
    depth = fx * baseline / (km[:, 0] - ur)
    keep = np.isfinite(depth) & (depth > 0) & (depth <= cfg.max_depth_m)
    X = np.c_[(km[:, 0] - K[0, 2]) * depth / fx, (km[:, 1] - K[1, 2]) * depth / K[1, 1], depth]
    X, q2d, m2d = X[keep], kq[keep], km[keep]
    timings["stereo"] = elapsed_ms(t0)
    n = len(X)
    if n < cfg.min_points:
        return rejected_pose(qi, mi, "stereo", f"too few 3-D points: {n} < {cfg.min_points} "
                       f"(of {len(km)} {pairs})", n_points=n)
    why = degeneracy(X, q2d, K, cfg)
    if why:
        return rejected_pose(qi, mi, "stereo", why, n_points=n)
    t1 = time.perf_counter()
    try:
        res = pnp_ransac_refine(X, q2d, K, reproj_threshold_px=cfg.reproj_threshold_px,
                                ransac_iterations=cfg.ransac_iterations,
                                min_inliers=cfg.min_inliers, seed=cfg.seed)
    except PnPError as exc:
        return rejected_pose(qi, mi, "stereo", f"PnP failed: {exc}", n_points=n)
    timings["pnp"] = elapsed_ms(t1)
    n_inl = int(res.inlier_mask.sum())
    common = {"n_points": n, "n_inliers": n_inl, "rmse_px": float(res.rmse)}
    if res.rmse > cfg.max_rmse_px:
        return rejected_pose(qi, mi, "stereo", f"reprojection RMSE {res.rmse:.2f} px > "
                       f"{cfg.max_rmse_px}", **common)
    why = _disagreement(res.T, kq, km, K, F, cfg)
    if why:
        return rejected_pose(qi, mi, "stereo", why, **common)
    inl = res.inlier_mask
    why = clustering(q2d[inl], m2d[inl], match_left.shape[::-1], cfg)
    if why:
        return rejected_pose(qi, mi, "stereo", why, **common)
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
    dY[:, 0, 1], dY[:, 0, 2] = -z, y  # Y' = Exp(-xi) Y = Y + [Y]x w - v (odometry/pnp.py)
    dY[:, 1, 0], dY[:, 1, 2] = z, -x
    dY[:, 2, 0], dY[:, 2, 1] = -y, x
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
    icp_max_distance_m) is below min_icp_fitness, its structure fitness (`structure_fitness`,
    the ground left out) below min_icp_structure_fitness, its inlier RMSE above
    max_icp_rmse_m, or when the ICP correction is not explained by the visual and ICP
    covariances plus the icp_check_floor_* error floor (chi-square above
    max_icp_correction_chi2). The covariance is the ICP's
    Hessian covariance, transformed to the query camera frame.
    """
    cfg = config or LoopPoseConfig()
    t0 = time.perf_counter()
    X = np.eye(4) if T_cam_lidar is None else _check_matrix(T_cam_lidar, (4, 4), "T_cam_lidar")
    Xi = se3_inverse(X)
    al = align_scans(query_scan, match_scan, Xi @ vis.T_match_query @ X, voxel=cfg.icp_voxel_m,
                     max_distance=cfg.icp_max_distance_m, iterations=cfg.icp_iterations,
                     inflation=cfg.icp_covariance_inflation)
    if timings is not None:
        timings["icp"] = elapsed_ms(t0)
    common = {"n_points": vis.n_points, "n_inliers": vis.n_inliers, "rmse_px": vis.rmse_px,
              "icp_fitness": al.fitness, "timings_ms": dict(vis.timings_ms)}
    quality = f"ICP fitness {al.fitness:.2f}, inlier RMSE {al.inlier_rmse:.3f} m"

    def reject(why: str) -> LoopPose:
        return rejected_pose(vis.query_index, vis.match_index, "stereo+icp",
                             f"{quality}: {why}", **common)

    if al.fitness < cfg.min_icp_fitness:
        return reject(f"fitness < {cfg.min_icp_fitness}")
    sf = structure_fitness(query_scan, match_scan, al.T, cfg)
    quality += f", structure fitness {sf:.2f}"
    if not sf >= cfg.min_icp_structure_fitness:  # NaN: too little structure to tell
        return reject(f"structure fitness (points off the dominant plane) < "
                      f"{cfg.min_icp_structure_fitness}")
    if al.inlier_rmse > cfg.max_icp_rmse_m:
        return reject(f"inlier RMSE > {cfg.max_icp_rmse_m} m")
    ad = adjoint(X)
    T, cov = X @ al.T @ Xi, ad @ al.covariance @ ad.T
    xi = se3_log(se3_inverse(vis.T_match_query) @ T)
    floor = np.repeat([np.radians(cfg.icp_check_floor_deg), cfg.icp_check_floor_m], 3) ** 2
    chi2 = float(xi @ np.linalg.solve(vis.covariance + cov + np.diag(floor), xi))
    if not chi2 <= cfg.max_icp_correction_chi2:
        return reject(f"the ICP correction ({np.degrees(np.linalg.norm(xi[:3])):.2f} deg, "
                      f"{np.linalg.norm(xi[3:]):.2f} m) disagrees with the visual pose: "
                      f"chi2 {chi2:.1f} > {cfg.max_icp_correction_chi2}")
    return LoopPose(vis.query_index, vis.match_index, T, cov, True, "stereo+icp", quality,
                    **common)


def _off_plane(scan: np.ndarray, cfg: LoopPoseConfig) -> np.ndarray:
    """Voxel centroids (icp_voxel_m) of a scan minus those within icp_plane_band_m of its
    dominant plane (seeded RANSAC over 3-point planes)."""
    xyz = np.asarray(scan, dtype=np.float64)[:, :3]
    P = voxel_centroids(xyz[np.isfinite(xyz).all(1)], cfg.icp_voxel_m)
    if len(P) < 3:
        return P
    rng = np.random.default_rng(cfg.seed)
    sample = P[rng.choice(len(P), min(len(P), 4000), replace=False)]
    best_n, best = -1, None
    for a, b, c in P[rng.integers(0, len(P), (200, 3))]:
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n)
        if norm < 1e-9:
            continue
        n /= norm
        support = int((np.abs((sample - a) @ n) < cfg.icp_plane_band_m).sum())
        if support > best_n:
            best_n, best = support, (n, a)
    if best is None:
        return P
    n, a = best
    return P[np.abs((P - a) @ n) >= cfg.icp_plane_band_m]


def structure_fitness(query_scan: np.ndarray, match_scan: np.ndarray,
                      T_match_query: np.ndarray, config: LoopPoseConfig | None = None) -> float:
    """ICP fitness without the ground: the share of the query scan's points off its
    dominant plane with a match-scan point (also off its plane) within icp_max_distance_m
    under T_match_query (LiDAR frames). NaN when either scan has fewer than 20 such points."""
    cfg = config or LoopPoseConfig()
    src, tgt = _off_plane(query_scan, cfg), _off_plane(match_scan, cfg)
    if len(src) < 20 or len(tgt) < 20:
        return float("nan")
    moved = src @ T_match_query[:3, :3].T + T_match_query[:3, 3]
    d, _ = cKDTree(tgt).query(moved, distance_upper_bound=cfg.icp_max_distance_m)
    return float(np.isfinite(d).mean())


