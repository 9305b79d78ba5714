"""Correspondences and epipolar geometry between the two frames of a loop.

- `orb_fundamental_matches(query, match)`: ORB + ratio test + RANSAC F between two grey
  images, the detector stand-in of the tests and benchmarks (`FundamentalMatches`);
- `extra_matches`: ORB pairs between the two left images kept within `epipolar_px` of F,
  added to the detector's keypoints by `odometry.loop_pose.estimate_loop_pose`;
- `stereo_right_x`: right-image x of the match keypoints by ZNCC block matching along the
  row of a rectified pair, left-right checked (`_row_search`);
- `epipolar_distance` of pixel pairs under F, and `pose_fundamental`, the F of a pose;
- `occupied_cells`: how many cells of a coarse grid over the image hold a keypoint (the
  inlier-coverage check of the loop pose).

F maps match to query throughout: x_query^T F x_match = 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from odometry.geometry import se3_inverse, skew
from odometry.loop_config import LoopPoseConfig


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


def pose_fundamental(T_match_query: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Fundamental matrix (match -> query) implied by a relative pose of one camera K."""
    T = se3_inverse(T_match_query)
    Ki = np.linalg.inv(K)
    return Ki.T @ (skew(T[:3, 3]) @ T[:3, :3]) @ Ki


def _cell_index(points: np.ndarray, image_size: tuple[int, int],
                grid: tuple[int, int]) -> np.ndarray:
    """Row-major cell of each (N, 2) pixel point in a grid (columns, rows) over a W x H image;
    points outside the image fall in the nearest border cell."""
    (w, h), (nx, ny) = image_size, grid
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    ix = np.clip((pts[:, 0] * nx / w).astype(int), 0, nx - 1)
    iy = np.clip((pts[:, 1] * ny / h).astype(int), 0, ny - 1)
    return iy * nx + ix


def occupied_cells(points: np.ndarray, image_size: tuple[int, int],
                   grid: tuple[int, int]) -> int:
    """Cells of a grid (columns, rows) over a W x H image holding at least one of the (N, 2)
    pixel points; points outside the image count in the nearest border cell."""
    return int(np.unique(_cell_index(points, image_size, grid)).size)


def even_subset(points: np.ndarray, image_size: tuple[int, int], cap: int,
                grid: tuple[int, int] = (8, 8)) -> np.ndarray:
    """Sorted indices of at most `cap` of the (N, 2) pixel points, spread over a grid (columns,
    rows) of the W x H image: round robin over the cells, each cell's points in their given
    order. All of them when N <= cap."""
    n = len(points)
    if n <= cap:
        return np.arange(n)
    cell = _cell_index(points, image_size, grid)
    order = np.argsort(cell, kind="stable")
    cells = cell[order]
    rank = np.arange(n) - np.searchsorted(cells, cells)  # position within its cell
    return np.sort(order[np.lexsort((cells, rank))][:cap])


@dataclass(frozen=True)
class FundamentalMatches:
    """ORB pairs between a query and a match image and the fundamental matrix fitted to them.

    query, match: (N, 2) float32 pixels, pair i <-> i. With F (match -> query, x_q^T F x_m = 0)
    they are its RANSAC inliers; without (F None: too few pairs or no F found, `reason` says
    which) they are all ratio-test pairs.
    """

    query: np.ndarray
    match: np.ndarray
    F: np.ndarray | None
    reason: str = ""

    @property
    def ok(self) -> bool:
        return self.F is not None


def orb_fundamental_matches(query: np.ndarray, match: np.ndarray, *, n_features: int = 2000,
                            ratio: float = 0.8, ransac_px: float = 1.5,
                            confidence: float = 0.999, seed: int = 0) -> FundamentalMatches:
    """Keypoint pairs of two grey uint8 images: ORB, Lowe ratio test, RANSAC fundamental
    matrix (seeded). A stand-in for the detector's verified pairs (tests, benchmarks) and a
    way to relate two frames without the detector."""
    q, m = _grey(query, "query"), _grey(match, "match")
    pq, pm = _orb_ratio_pairs(q, m, n_features, ratio)
    pq, pm = pq.astype(np.float32), pm.astype(np.float32)
    if len(pq) < 8:
        return FundamentalMatches(pq, pm, None, f"too few ratio-test ORB pairs: {len(pq)} < 8")
    cv2.setRNGSeed(seed)
    F, mask = cv2.findFundamentalMat(pm, pq, cv2.FM_RANSAC, ransac_px, confidence)
    if F is None or F.shape != (3, 3):
        return FundamentalMatches(pq, pm, None, "RANSAC found no fundamental matrix")
    keep = mask.ravel() > 0
    return FundamentalMatches(pq[keep], pm[keep], F)


def _orb_ratio_pairs(query: np.ndarray, match: np.ndarray, n_features: int, ratio: float,
                     min_keypoints: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(query, match) float64 pixels of the ORB pairs that pass the ratio test; empty when
    either image has no descriptors or fewer than min_keypoints keypoints."""
    orb = cv2.ORB_create(nfeatures=n_features)
    kpq, dq = orb.detectAndCompute(query, None)
    kpm, dm = orb.detectAndCompute(match, None)
    empty = np.zeros((0, 2))
    if dq is None or dm is None or min(len(kpq), len(kpm)) < min_keypoints:
        return empty, empty
    pairs = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(dq, dm, k=2)
    good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < ratio * p[1].distance]
    pq = np.array([kpq[g.queryIdx].pt for g in good], dtype=np.float64).reshape(-1, 2)
    pm = np.array([kpm[g.trainIdx].pt for g in good], dtype=np.float64).reshape(-1, 2)
    return pq, pm


def extra_matches(query_left: np.ndarray, match_left: np.ndarray, F: np.ndarray | None,
                  cfg: LoopPoseConfig) -> tuple[np.ndarray, np.ndarray]:
    """ORB matches between the two left images that agree with F (query, match pixels)."""
    q, m = _grey(query_left, "query_left"), _grey(match_left, "match_left")
    empty = np.zeros((0, 2))
    pq, pm = _orb_ratio_pairs(q, m, cfg.orb_features, cfg.ratio_test, min_keypoints=8)
    if len(pq) < 8:
        return empty, empty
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
    # the best score outside the peak's +-2 (two slices: cheaper than joining them)
    second = max((float(part.max()) for part in (score[: max(k - 2, 0)], score[k + 3:])
                  if part.size), default=-np.inf)
    if best < cfg.min_ncc or second > cfg.uniqueness * best:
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
