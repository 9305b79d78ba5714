"""Frame-to-frame stereo visual odometry for rectified stereo pairs (KITTI-style).

Per frame: KLT-track the previous frame's features (initialised by a constant-velocity
prediction; on failure retried once from the global image shift), find each feature's
disparity by KLT left->right along the row (row-consistency and disparity-range checks),
find the pose against the previous frame's stereo 3-D points with PnP RANSAC, refine pose and
points by a two-view stereo bundle adjustment (`odometry.geometry.refine_stereo_two_view`,
left+right residuals in both frames, points marginalised), and re-detect bucketed FAST
corners when fewer than `redetect_below` survive.

Covariance of a good step: `covariance_scale * sigma^2 S^-1`, S the Schur complement (pose
block) of the BA information and sigma^2 the fitted residual variance, in GTSAM Pose3 tangent
order (rx, ry, rz, tx, ty, tz) as a right perturbation `T_true = T_prev_curr @ Exp(xi)`, i.e.
in the current camera's frame. `covariance_scale` (default 50) accounts for correlated errors
the fit cannot see; it was set so normalised per-step errors on KITTI have unit spread.
A failed step (blank, textureless, non-finite or wrong-shape frame, too few inliers,
implausible motion) has `ok=False`, a `reason`, the constant-velocity guess and a diagonal
fallback covariance; the next good frame is then matched against the last good one, so the
chain of steps recovers (its step is `inv(guess chain) @ measured`).
"""

from __future__ import annotations

import logging
import time

import cv2
import numpy as np

from odometry.config import StereoVOConfig, TrackingConfig
from odometry.geometry import se3_inverse, transform_points, triangulate_stereo
from odometry.pnp import PnPError, pnp_ransac, refine_pose, refine_stereo_two_view
from odometry.types import OdometryStep

log = logging.getLogger(__name__)


def check_image(
    img: object, name: str, expected_shape: tuple[int, ...] | None, min_std: float
) -> tuple[np.ndarray | None, str]:
    """Validate a grey frame; return (uint8 image, "") or (None, reason)."""
    if not isinstance(img, np.ndarray):
        return None, f"{name}: not a numpy array ({type(img).__name__})"
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim != 2 or min(img.shape) < 16:
        return None, f"{name}: wrong shape {img.shape}, expected a grey H x W image"
    if expected_shape is not None and img.shape != expected_shape:
        return None, f"{name}: wrong shape {img.shape}, expected {expected_shape}"
    if img.dtype != np.uint8:
        if not np.issubdtype(img.dtype, np.number) or np.issubdtype(img.dtype, np.complexfloating):
            return None, f"{name}: unsupported dtype {img.dtype}"
        if not np.isfinite(img).all():
            return None, f"{name}: non-finite pixel values (NaN/inf)"
        img = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    std = float(img[::4, ::4].std())
    if std < min_std:
        return None, f"{name}: no texture (grey-level std {std:.2f} < {min_std})"
    return img, ""


def klt_params(cfg: TrackingConfig, levels: int) -> dict:
    """Keyword arguments for cv2.calcOpticalFlowPyrLK."""
    return {
        "winSize": (cfg.klt_window, cfg.klt_window),
        "maxLevel": levels,
        "criteria": (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, cfg.klt_iterations,
                     cfg.klt_epsilon),
    }


def track_klt(
    pyr0: np.ndarray, pyr1: np.ndarray, pts: np.ndarray, guess: np.ndarray | None, cfg: TrackingConfig,
    levels: int, fb_check_px: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Track (N, 2) points from grey image 0 to image 1; returns (points1, valid mask)."""
    if len(pts) == 0:
        return pts.copy(), np.zeros(0, dtype=bool)
    p0 = np.ascontiguousarray(pts, dtype=np.float32).reshape(-1, 1, 2)
    params = klt_params(cfg, levels)
    if guess is not None:
        p1 = np.ascontiguousarray(guess, dtype=np.float32).reshape(-1, 1, 2).copy()
        p1, st, _ = cv2.calcOpticalFlowPyrLK(pyr0, pyr1, p0, p1, flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
                                             **params)
    else:
        p1, st, _ = cv2.calcOpticalFlowPyrLK(pyr0, pyr1, p0, None, **params)
    valid = st.reshape(-1).astype(bool)
    if fb_check_px > 0:
        back, st_b, _ = cv2.calcOpticalFlowPyrLK(pyr1, pyr0, p1, p0.copy(),
                                                 flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **params)
        fb = np.linalg.norm(back.reshape(-1, 2) - p0.reshape(-1, 2), axis=1)
        valid &= st_b.reshape(-1).astype(bool) & (fb < fb_check_px)
    p1 = p1.reshape(-1, 2)
    h, w = pyr1.shape[:2]
    valid &= (p1[:, 0] >= 0) & (p1[:, 0] < w - 1) & (p1[:, 1] >= 0) & (p1[:, 1] < h - 1)
    return p1, valid


def detect_corners(
    img: np.ndarray, existing: np.ndarray, cfg: TrackingConfig, detector: cv2.FastFeatureDetector
) -> np.ndarray:
    """Bucketed FAST corners away from `existing` points, up to cfg.max_features in total."""
    h, w = img.shape
    want = cfg.max_features - len(existing)
    if want <= 0:
        return np.zeros((0, 2), np.float32)
    kps = detector.detect(img)
    if not kps:
        return np.zeros((0, 2), np.float32)
    pts = cv2.KeyPoint_convert(kps).reshape(-1, 2).astype(np.float32)
    resp = np.array([k.response for k in kps], dtype=np.float32)
    b = cfg.border_px
    keep = (pts[:, 0] >= b) & (pts[:, 0] < w - b) & (pts[:, 1] >= b) & (pts[:, 1] < h - b)
    pts, resp = pts[keep], resp[keep]
    # Occupancy at min-distance resolution: drop candidates next to existing or stronger ones.
    cell = max(cfg.min_distance_px, 1.0)
    gw, gh = int(w // cell) + 2, int(h // cell) + 2
    occ = np.zeros((gh, gw), dtype=bool)
    if len(existing):
        ex = (existing // cell).astype(int) + 1
        ex = ex[(ex[:, 0] > 0) & (ex[:, 0] < gw - 1) & (ex[:, 1] > 0) & (ex[:, 1] < gh - 1)]
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                occ[ex[:, 1] + dy, ex[:, 0] + dx] = True
    ci = (pts // cell).astype(int) + 1
    free = ~occ[ci[:, 1], ci[:, 0]]
    pts, resp, ci = pts[free], resp[free], ci[free]
    order = np.argsort(-resp, kind="stable")
    pts, ci = pts[order], ci[order]
    _, first = np.unique(ci[:, 1] * gw + ci[:, 0], return_index=True)
    pts = pts[np.sort(first)]
    # Bucketing: per-bucket quota minus what is already tracked there.
    nb = cfg.grid_rows * cfg.grid_cols
    quota = int(np.ceil(cfg.max_features / nb))

    def bucket(p: np.ndarray) -> np.ndarray:
        bx = np.minimum((p[:, 0] * cfg.grid_cols / w).astype(int), cfg.grid_cols - 1)
        by = np.minimum((p[:, 1] * cfg.grid_rows / h).astype(int), cfg.grid_rows - 1)
        return by * cfg.grid_cols + bx

    room = quota - np.bincount(bucket(existing), minlength=nb) if len(existing) else np.full(
        nb, quota)
    bid = bucket(pts)
    order = np.argsort(bid, kind="stable")  # keeps the response order inside each bucket
    sb = bid[order]
    rank = np.arange(len(sb)) - np.searchsorted(sb, sb)
    chosen = order[rank < room[sb]]
    return pts[np.sort(chosen)][:want]


class StereoOdometry:
    """Stereo VO; `step(left, right, index)` returns the current camera in the previous frame."""

    def __init__(self, K: np.ndarray, baseline_m: float, config: StereoVOConfig | None = None):
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError(f"StereoOdometry: K must be a finite 3x3 intrinsic matrix, got {K}")
        if not np.isfinite(baseline_m) or baseline_m <= 0:
            raise ValueError(f"StereoOdometry: baseline_m must be > 0, got {baseline_m}")
        self.K = K
        self.baseline_m = float(baseline_m)
        self.config = config or StereoVOConfig()
        t = self.config.tracking
        self._levels = max(t.klt_levels, self.config.stereo_levels)
        self._fast = cv2.FastFeatureDetector_create(t.fast_threshold, True)
        self.reset()

    def reset(self) -> None:
        """Forget all state; the next step is treated as the first frame."""
        self._shape: tuple[int, ...] | None = None
        self._started = False
        self._pyr: np.ndarray | None = None
        self._pts = np.zeros((0, 2), np.float32)
        self._X = np.zeros((0, 3))
        self._disp = np.zeros(0)
        self._velocity = np.eye(4)
        self._T_ref_last = np.eye(4)  # last returned frame in the reference (last good) frame
        self._gap = 0

    def step(self, left: np.ndarray, right: np.ndarray, index: int) -> OdometryStep:
        """Process one rectified stereo pair; see the module docstring for the result."""
        t0 = time.perf_counter()
        cfg = self.config
        tc = cfg.tracking
        left_u8, why = check_image(left, f"frame {index} left", self._shape, tc.min_texture_std)
        if left_u8 is not None:
            right_u8, why = check_image(right, f"frame {index} right", left_u8.shape,
                                        tc.min_texture_std)
        if left_u8 is None or right_u8 is None:
            return self._fail(index, why, t0)
        timings: dict[str, float] = {}
        pyr_l, pyr_r = left_u8, right_u8  # (OpenCV's Python binding cannot take pyramids)
        if self._pyr is None:  # first frame, or state dropped after too many failures
            first = not self._started
            self._shape = left_u8.shape
            self._started = True
            self._set_state(pyr_l, pyr_r, np.zeros((0, 2), np.float32), np.zeros(0), timings)
            if first:
                return OdometryStep(index, np.eye(4), np.diag(np.full(6, 1e-12)), ok=True,
                                    reason="first frame", n_features=len(self._pts),
                                    timings_ms=_total(timings, t0))
            return self._fail(index, "tracking lost: re-initialised on this frame", t0,
                              keep_state=True)
        T_pred = self._T_ref_last @ self._velocity  # current camera in the reference frame
        guess = _project(transform_points(se3_inverse(T_pred), self._X), self.K)
        guess = np.where(np.isfinite(guess), guess, self._pts)
        try:
            T_ref_curr, cov, rmse, inl, pts, disp = self._track_and_estimate(
                pyr_l, pyr_r, T_pred, guess, index, timings)
        except PnPError as exc:
            # The motion prior may be wrong (first steps, sudden turn): retry from the
            # global image shift between the frames.
            shift = _global_shift(self._pyr, pyr_l)
            try:
                T_ref_curr, cov, rmse, inl, pts, disp = self._track_and_estimate(
                    pyr_l, pyr_r, self._T_ref_last, self._pts + shift, index, timings)
            except PnPError as exc2:
                return self._fail(index, f"PnP failed: {exc}; retry from image shift "
                                  f"{shift.round(1).tolist()} px: {exc2}", t0)
        T_prev_curr = se3_inverse(self._T_ref_last) @ T_ref_curr
        step_m = float(np.linalg.norm(T_prev_curr[:3, 3]))
        if step_m > cfg.max_step_m:
            return self._fail(index, f"implausible motion {step_m:.2f} m in one frame", t0)
        reason = f"recovered: matched against the frame {self._gap + 1} back" if self._gap else ""
        self._velocity = T_prev_curr if self._gap == 0 else self._velocity
        keep = inl & np.isfinite(disp)
        self._set_state(pyr_l, pyr_r, pts[keep], disp[keep], timings)
        return OdometryStep(index, T_prev_curr, cov * cfg.covariance_scale, ok=True,
                            reason=reason, n_features=len(pts), n_inliers=int(inl.sum()),
                            rmse_px=rmse, timings_ms=_total(timings, t0))

    # -- internals -------------------------------------------------------------------------

    def _track_and_estimate(self, pyr_l: np.ndarray, pyr_r: np.ndarray, T_pred: np.ndarray,
                            guess: np.ndarray, index: int, timings: dict[str, float]):
        """Track the reference features from `guess`, match them in stereo, estimate the pose.

        Returns (T_ref_curr, covariance, rmse, inlier mask, tracked pts, disparities) over the
        tracked features; raises PnPError.
        """
        cfg, tc = self.config, self.config.tracking
        t1 = time.perf_counter()
        pts, ok = track_klt(self._pyr, pyr_l, self._pts, guess, tc, tc.klt_levels, tc.fb_check_px)
        timings["track"] = _ms(t1)
        t1 = time.perf_counter()
        pts, X_ref = pts[ok], self._X[ok]
        Z_pred = transform_points(se3_inverse(T_pred), X_ref)[:, 2]
        disp_guess = np.where(Z_pred > 0, self.K[0, 0] * self.baseline_m / np.maximum(Z_pred, 1e-6),
                              0.0)
        disp = self._disparity(pyr_l, pyr_r, pts, disp_guess, cfg.stereo_guided_levels)
        timings["stereo"] = _ms(t1)
        t1 = time.perf_counter()
        obs_prev = np.c_[self._pts[ok], self._pts[ok][:, 0] - self._disp[ok]]
        obs_curr = np.c_[pts, pts[:, 0] - disp]
        T, cov, rmse, inl = self._estimate(X_ref, obs_prev, obs_curr, T_pred, index)
        timings["pnp"] = _ms(t1)
        return T, cov, rmse, inl, pts, disp

    def _estimate(self, X_ref: np.ndarray, obs_prev: np.ndarray, obs_curr: np.ndarray,
                  T_pred: np.ndarray, index: int
                  ) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
        """PnP RANSAC, then two-view stereo BA (or left+right PnP refinement) on the inliers.

        Returns (T_ref_curr, covariance, rmse_px, inlier mask); raises PnPError.
        """
        cfg = self.config
        T, inl = pnp_ransac(X_ref, obs_curr[:, :2], self.K, T_guess=T_pred,
                            reproj_threshold_px=cfg.ransac_threshold_px,
                            ransac_iterations=cfg.ransac_iterations,
                            confidence=cfg.ransac_confidence, min_inliers=cfg.min_inliers,
                            seed=cfg.tracking.seed + index)
        if cfg.two_view_ba:
            T, cov, rmse, _, err = refine_stereo_two_view(
                T, X_ref[inl], obs_prev[inl], obs_curr[inl], self.K, self.baseline_m,
                iterations=cfg.ba_iterations, huber_px=cfg.huber_px,
                sigma_floor_px=cfg.sigma_floor_px)
            inl[np.flatnonzero(inl)[err > cfg.ransac_threshold_px]] = False
        else:
            T, cov, rmse, _ = refine_pose(
                T, X_ref[inl], obs_curr[inl, :2], self.K, u_right=obs_curr[inl, 2],
                baseline_m=self.baseline_m, iterations=cfg.refine_iterations,
                huber_px=cfg.huber_px, sigma_floor_px=cfg.sigma_floor_px)
        if not (np.isfinite(T).all() and np.isfinite(cov).all()):
            raise PnPError("non-finite pose or covariance")
        if inl.sum() < cfg.min_inliers:
            raise PnPError(f"too few inliers after refinement: {inl.sum()} < {cfg.min_inliers}")
        return T, cov, rmse, inl

    def _disparity(self, pyr_l: np.ndarray, pyr_r: np.ndarray, pts: np.ndarray, guess: np.ndarray,
                   levels: int) -> np.ndarray:
        """Disparity per left point by KLT along the row; NaN where the match is rejected."""
        cfg = self.config
        if len(pts) == 0:
            return np.zeros(0)
        init = pts.astype(np.float32).copy()
        init[:, 0] -= guess.astype(np.float32)
        pr, valid = track_klt(pyr_l, pyr_r, pts, init, cfg.tracking, levels,
                              cfg.stereo_fb_check_px)
        d = pts[:, 0].astype(np.float64) - pr[:, 0]
        valid &= np.abs(pr[:, 1] - pts[:, 1]) < cfg.stereo_row_tol_px
        valid &= (d >= cfg.min_disparity_px) & (d <= cfg.max_disparity_px)
        return np.where(valid, d, np.nan)

    def _set_state(self, pyr_l: np.ndarray, pyr_r: np.ndarray, pts: np.ndarray, disp: np.ndarray,
                   timings: dict[str, float]) -> None:
        """Make the current frame the reference: top up features and triangulate them."""
        tc = self.config.tracking
        if len(pts) < tc.redetect_below:
            t1 = time.perf_counter()
            new = detect_corners(pyr_l, pts, tc, self._fast)
            if len(new):
                guess = np.full(len(new), np.nanmedian(disp) if np.isfinite(disp).any() else 0.0)
                d_new = self._disparity(pyr_l, pyr_r, new, guess, self.config.stereo_levels)
                ok = np.isfinite(d_new)
                pts = np.concatenate([pts, new[ok]])
                disp = np.concatenate([disp, d_new[ok]])
            timings["detect"] = _ms(t1)
        self._pts = np.ascontiguousarray(pts, dtype=np.float32)
        self._disp = np.asarray(disp, dtype=np.float64)
        self._X = triangulate_stereo(self._pts, self._disp, self.K, self.baseline_m)
        self._pyr = pyr_l
        self._T_ref_last = np.eye(4)
        self._gap = 0

    def _fail(self, index: int, reason: str, t0: float, keep_state: bool = False
              ) -> OdometryStep:
        """Flagged step: constant-velocity guess with the fallback covariance."""
        cfg = self.config
        log.warning("stereo VO frame %d: %s", index, reason)
        if not self._started:
            guess = np.eye(4)
        else:
            guess = self._velocity.copy()
            if not keep_state:
                self._T_ref_last = self._T_ref_last @ guess
                self._gap += 1
                if self._gap >= cfg.max_gap_frames:
                    self._pyr = None  # bridge too long: re-initialise on the next good frame
        sig = np.r_[np.full(3, cfg.fallback_rot_sigma_rad), np.full(3, cfg.fallback_trans_sigma_m)]
        return OdometryStep(index, guess, np.diag(sig**2), ok=False, reason=reason,
                            timings_ms={"total": _ms(t0)})


def _global_shift(img0: np.ndarray, img1: np.ndarray, factor: int = 4) -> np.ndarray:
    """Dominant image translation (px) from img0 to img1, by phase correlation at 1/factor."""
    size = (img0.shape[1] // factor, img0.shape[0] // factor)
    a = cv2.resize(img0, size, interpolation=cv2.INTER_AREA).astype(np.float32)
    b = cv2.resize(img1, size, interpolation=cv2.INTER_AREA).astype(np.float32)
    (dx, dy), _ = cv2.phaseCorrelate(a, b)
    return np.array([dx, dy], dtype=np.float32) * factor


def _project(X: np.ndarray, K: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(X[:, 2] > 1e-6, X[:, 2], np.nan)
        return np.stack([K[0, 0] * X[:, 0] / z + K[0, 2], K[1, 1] * X[:, 1] / z + K[1, 2]], axis=1)


def _ms(t: float) -> float:
    return (time.perf_counter() - t) * 1e3


def _total(timings: dict[str, float], t0: float) -> dict[str, float]:
    timings["total"] = _ms(t0)
    return timings
