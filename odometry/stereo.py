"""Stereo visual odometry for rectified stereo pairs (KITTI-style) with a local bundle adjustment.

Per frame (front end): KLT-track the reference frame's features (initialised by a constant-
velocity prediction; on failure retried once from the global image shift), find each
feature's disparity by KLT left->right along the row, correct it by the window's rig offset
(`odometry.keyframes.correct_right_x`), find the pose against the reference frame's stereo
points with PnP RANSAC and refine pose and points by a two-view stereo bundle adjustment.
Bucketed FAST corners are re-detected when fewer than `redetect_below` survive.

Keyframes and window BA (`odometry.keyframes`): a good frame becomes a keyframe when it has
travelled `keyframe_baselines` stereo baselines or turned `keyframe_rotation_deg` since the
last keyframe, when fewer than `keyframe_tracked_ratio` of that keyframe's features are still
tracked, or after `keyframe_max_frames` frames. Each keyframe runs the sliding-window stereo
BA over the last `window_keyframes` keyframes: it refines the newest pose and the points,
estimates the right image's offset and drops tracks that do not fit the rigid motion of the
window (moving cars). Non-keyframes track against the window's refined points where it has
them. `output="latest"` reports the newest BA pose (each step is the move from the pose
reported for the previous frame to it, the window's corrections included); "relative"
chains the window's keyframe-to-keyframe motions instead (smoother steps, no retroactive
correction); "auto" is relative until the window estimates a rig offset, latest from then
on (the offset's estimate converges over many windows, and latest carries that in).

Covariance (GTSAM Pose3 order (rx, ry, rz, tx, ty, tz), right perturbation, in the current
camera's frame): a step without a window solve has the two-view covariance times
`covariance_scale`; a keyframe step has the window's covariance of the keyframe-to-keyframe
motion (points and offset marginalised) times the fitted variance and `ba_covariance_scale`,
plus the covariances of the front-end steps since the last keyframe (whose errors it
corrects). Every step then adds a diagonal floor growing with the step length
(`step_rot_sigma_rad_per_m`, `step_trans_sigma_rel`) for the errors no fit sees.

Bad input: a blank, textureless, non-finite or wrong-shape frame, too few inliers or an
implausible motion give `ok=False`, a `reason`, the constant-velocity guess and a diagonal
fallback covariance; the next good frame is matched against the last good one, so the chain
recovers. When that fails too on a valid image (the reference's features have left the view:
a fast turn past a close object), the VO re-initialises on the previous failed frame, at its
reported pose, and tracks the current one from it, so one step is guessed instead of every
step up to `max_gap_frames`. A pair identical to the last good one (a stopped camera, a
repeated frame) returns the last good pose, i.e. zero motion, `ok=True`, reason "duplicate
frame ..."; the motion prior is kept for the next moving frame, which is tracked from the last
good frame.
"""

from __future__ import annotations

import logging
import time

import cv2
import numpy as np

from odometry.config import StereoVOConfig
from odometry.geometry import (
    se3_inverse,
    se3_orthonormalize,
    so3_log,
    transform_points,
    triangulate_stereo,
)
from odometry.keyframes import KeyframeWindow, correct_right_x
from odometry.pnp import PnPError, pnp_ransac, refine_pose, refine_stereo_two_view
from odometry.state import load_stereo_state, stereo_state
from odometry.tracking import (
    check_image,
    detect_corners,
    global_shift,
    klt_params,
    project_points,
    track_klt,
)
from odometry.types import OdometryStep

__all__ = ["StereoOdometry", "check_image", "detect_corners", "klt_params", "track_klt"]

log = logging.getLogger(__name__)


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
        self._right: np.ndarray | None = None
        self._pts = np.zeros((0, 2), np.float32)
        self._ids = np.zeros(0, np.int64)
        self._next_id = 0
        self._X = np.zeros((0, 3))
        self._disp = np.zeros(0)  # measured disparity (the BA models the rig offset)
        self._disp_c = np.zeros(0)  # offset-corrected disparity
        self._velocity = np.eye(4)
        self._T_w_ref = np.eye(4)  # last good frame (the tracking reference)
        self._T_w_out = np.eye(4)  # last reported frame, in the window's world
        self._D = np.eye(4)  # window world -> reported world ("relative" output)
        self._gap = 0
        self._spare: tuple[np.ndarray, np.ndarray, int, np.ndarray] | None = None  # last
        # frame that failed PnP on valid images (left, right, index, reported pose)
        self.window = KeyframeWindow(self.K, self.baseline_m, self.config.local_ba)
        self._kf_T_w: np.ndarray | None = None
        self._kf_ids = np.zeros(0, np.int64)
        self._since_kf = 0
        self._cov_since_kf = np.zeros((6, 6))

    def state_dict(self) -> dict[str, np.ndarray]:
        """Array-only state (odometry.state); `load_state_dict` restores it exactly."""
        return stereo_state(self)

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        load_stereo_state(self, state)

    @property
    def tracked_points(self) -> np.ndarray:
        """(M, 2) float32 points tracked into the last processed image (a copy)."""
        return self._pts.copy()

    @property
    def rig_offset(self) -> np.ndarray:
        """Current estimate (c0, c1[, c2]) in px of the right image's x offset (see local_ba)."""
        return self.window.c.copy()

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
        if self._pyr is None:  # first frame, or state dropped after too many failures
            first = not self._started
            self._shape = left_u8.shape
            self._started = True
            if not first:  # the re-initialised frame sits at the bridged guess
                self._T_w_out = self._T_w_out @ self._velocity
            self._initialise(left_u8, right_u8, index, self._T_w_out, timings)
            if first:
                return OdometryStep(index, np.eye(4), np.diag(np.full(6, 1e-12)), ok=True,
                                    reason="first frame", n_features=len(self._pts),
                                    timings_ms=_total(timings, t0))
            return self._flagged(index, "tracking lost: re-initialised on this frame",
                                 self._velocity.copy(), t0)
        if np.array_equal(left_u8, self._pyr) and np.array_equal(right_u8, self._right):
            return self._duplicate(index, t0)
        restart = None
        try:
            T_ref_out, est = self._track_reference(left_u8, right_u8, index, timings)
        except PnPError as exc:
            spare, why = self._spare, f"PnP failed: {exc}"
            if spare is None:
                return self._fail_keeping(left_u8, right_u8, index, why, t0)
            # the reference's features are gone: start again on the last failed frame
            restart = spare[2]
            # the kept pose is the reported one unless the gap moved it since: pass the very
            # object then, so that `_track_reference` sees "reported pose = reference"
            self._initialise(spare[0], spare[1], restart, self._T_w_out if np.array_equal(
                spare[3], self._T_w_out) else spare[3], timings)
            try:
                T_ref_out, est = self._track_reference(left_u8, right_u8, index, timings)
            except PnPError as exc2:
                return self._fail_keeping(left_u8, right_u8, index, f"{why}; re-initialised on "
                                          f"frame {restart}: {exc2}", t0)
        self._spare = None
        T_ref_curr, cov, rmse, inl, pts, ids, disp, disp_c = est
        step_m = float(np.linalg.norm((se3_inverse(T_ref_out) @ T_ref_curr)[:3, 3]))
        if step_m > cfg.max_step_m:
            return self._fail(index, f"implausible motion {step_m:.2f} m in one frame", t0)
        reason = f"recovered: matched against the frame {self._gap + 1} back" if self._gap else ""
        if restart is not None:
            reason = f"tracking lost: re-initialised on frame {restart}, tracked from there"
        T_w_prev_ref = self._T_w_ref
        T_w_curr = self._T_w_ref @ T_ref_curr
        keep = inl & np.isfinite(disp)
        n_tracked = len(pts)
        self._set_state(left_u8, right_u8, pts[keep], ids[keep], disp[keep], timings,
                        disp_c[keep])
        cov = cov * cfg.covariance_scale
        D_prev = self._D
        if self._is_keyframe(T_w_curr):
            chained = self._gap == 0 and self._kf_T_w is not None
            kf_then = self._kf_T_w
            upd = self._keyframe(index, T_w_curr, timings)
            if upd is not None:
                T_w_curr = upd.T_w_c
                if self._relative_output() and kf_then is not None:
                    self._D = se3_orthonormalize(D_prev @ kf_then @ se3_inverse(upd.T_w_prev))
                if chained:  # the window's keyframe-to-keyframe motion replaces the
                    # front-end steps since the last keyframe: their errors enter this step
                    cov = (upd.covariance * max(upd.sigma2, 1e-6) * cfg.ba_covariance_scale
                           + self._cov_since_kf)
            self._cov_since_kf = np.zeros((6, 6))
        else:
            self._since_kf += 1
            self._cov_since_kf = self._cov_since_kf + cov
        T_w_curr = se3_orthonormalize(T_w_curr)
        self._T_w_ref = T_w_curr
        self._retriangulate(T_w_curr)
        T_prev_curr = se3_inverse(D_prev @ self._T_w_out) @ (self._D @ T_w_curr)
        cov = cov + _step_floor(T_prev_curr, cfg)
        if self._gap == 0:
            self._velocity = se3_inverse(T_w_prev_ref) @ T_w_curr
        self._T_w_out = T_w_curr
        self._gap = 0
        return OdometryStep(index, T_prev_curr, 0.5 * (cov + cov.T), ok=True, reason=reason,
                            n_features=n_tracked, n_inliers=int(inl.sum()), rmse_px=rmse,
                            timings_ms=_total(timings, t0))

    # -- internals -------------------------------------------------------------------------

    def _initialise(self, left_u8: np.ndarray, right_u8: np.ndarray, index: int,
                    T_w: np.ndarray, timings: dict[str, float]) -> None:
        """Make this frame the reference at pose T_w, with fresh features and a new window (no
        track survives; the rig offset estimate does)."""
        self._shape = left_u8.shape
        self._T_w_ref = T_w
        self._gap, self._spare = 0, None
        self._cov_since_kf = np.zeros((6, 6))
        self.window.clear()
        self._set_state(left_u8, right_u8, np.zeros((0, 2), np.float32),
                        np.zeros(0, np.int64), np.zeros(0), timings)
        self._keyframe(index, self._T_w_ref, timings)

    def _track_reference(self, left_u8: np.ndarray, right_u8: np.ndarray, index: int,
                         timings: dict[str, float]):
        """(reported pose in the reference frame, `_track_and_estimate`'s result), tracked from
        the constant-velocity prediction, else from the global image shift; raises
        PnPError."""
        T_ref_out = (np.eye(4) if self._T_w_out is self._T_w_ref
                     else se3_inverse(self._T_w_ref) @ self._T_w_out)
        T_pred = T_ref_out @ self._velocity  # current camera in the reference frame
        guess = project_points(transform_points(se3_inverse(T_pred), self._X), self.K)
        guess = np.where(np.isfinite(guess), guess, self._pts)
        try:
            return T_ref_out, self._track_and_estimate(left_u8, right_u8, T_pred, guess, index,
                                                       timings)
        except PnPError as exc:
            # The motion prior may be wrong (first steps, sudden turn, restart after a
            # stop): retry from the global image shift between the frames.
            shift = global_shift(self._pyr, left_u8)
            try:
                return T_ref_out, self._track_and_estimate(left_u8, right_u8, T_ref_out,
                                                           self._pts + shift, index, timings)
            except PnPError as exc2:
                raise PnPError(f"{exc}; retry from image shift {shift.round(1).tolist()} px: "
                               f"{exc2}") from exc2

    def _fail_keeping(self, left_u8: np.ndarray, right_u8: np.ndarray, index: int, reason: str,
                      t0: float) -> OdometryStep:
        """`_fail`, keeping this valid frame to re-initialise on if the next one fails too."""
        step = self._fail(index, reason, t0)
        self._spare = (left_u8.copy(), right_u8.copy(), index, self._T_w_out.copy())
        return step

    def _relative_output(self) -> bool:
        """'relative' output for this keyframe ('auto': until the rig offset is estimated)."""
        out = self.config.output
        return out == "relative" or (out == "auto" and
                                     self.window.offset_status != "estimating")

    def _track_and_estimate(self, pyr_l: np.ndarray, pyr_r: np.ndarray, T_pred: np.ndarray,
                            guess: np.ndarray, index: int, timings: dict[str, float]):
        """Track the reference features from `guess`, match them in stereo, estimate the pose.

        Returns (T_ref_curr, covariance, rmse, inlier mask, tracked pts, their ids, measured
        and corrected disparities) over the tracked features; raises PnPError.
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
        disp_c = self._corrected(pts, disp)
        timings["stereo"] = _ms(t1)
        t1 = time.perf_counter()
        obs_prev = np.c_[self._pts[ok], self._pts[ok][:, 0] - self._disp_c[ok]]
        obs_curr = np.c_[pts, pts[:, 0] - disp_c]
        T, cov, rmse, inl = self._estimate(X_ref, obs_prev, obs_curr, T_pred, index)
        timings["pnp"] = _ms(t1)
        return T, cov, rmse, inl, pts, self._ids[ok], disp, disp_c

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
        """Measured disparity per left point by KLT along the row; NaN where rejected."""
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

    def _corrected(self, pts: np.ndarray, disp: np.ndarray) -> np.ndarray:
        """Disparity with the window's rig offset removed (NaN stays NaN; <= 0 becomes NaN)."""
        u = pts[:, 0].astype(np.float64)
        d = u - correct_right_x(u - disp, self.window.c, self.K, pts[:, 1])
        return np.where(d > 0, d, np.nan)

    def _set_state(self, pyr_l: np.ndarray, pyr_r: np.ndarray, pts: np.ndarray, ids: np.ndarray,
                   disp: np.ndarray, timings: dict[str, float],
                   disp_c: np.ndarray | None = None) -> None:
        """Make the current frame the reference: top up features and triangulate them."""
        tc = self.config.tracking
        disp_c = self._corrected(pts, disp) if disp_c is None else disp_c
        if len(pts) < tc.redetect_below:
            t1 = time.perf_counter()
            new = detect_corners(pyr_l, pts, tc, self._fast)
            if len(new):
                guess = np.full(len(new), np.nanmedian(disp) if np.isfinite(disp).any() else 0.0)
                d_new = self._disparity(pyr_l, pyr_r, new, guess, self.config.stereo_levels)
                ok = np.isfinite(d_new)
                pts = np.concatenate([pts, new[ok]])
                disp = np.concatenate([disp, d_new[ok]])
                disp_c = np.concatenate([disp_c, self._corrected(new[ok], d_new[ok])])
                ids = np.concatenate([ids, self._next_id + np.arange(ok.sum())])
                self._next_id += int(ok.sum())
            timings["detect"] = _ms(t1)
        good = np.isfinite(disp_c)
        self._pts = np.ascontiguousarray(pts[good], dtype=np.float32)
        self._ids = np.asarray(ids[good], dtype=np.int64)
        self._disp = np.asarray(disp[good], dtype=np.float64)
        self._disp_c = np.asarray(disp_c[good], dtype=np.float64)
        self._X = triangulate_stereo(self._pts, self._disp_c, self.K, self.baseline_m)
        self._pyr, self._right = pyr_l.copy(), pyr_r.copy()  # the caller may reuse buffers

    def _retriangulate(self, T_w_curr: np.ndarray) -> None:
        """Reference points: the window's refined points where it has them (frame to map)."""
        if not self.config.track_against_map or not len(self._ids):
            return
        Xw = self.window.point(self._ids)
        hit = np.isfinite(Xw[:, 0])
        if hit.any():
            Xc = transform_points(se3_inverse(T_w_curr), Xw[hit])
            front = Xc[:, 2] > 0.1
            idx = np.flatnonzero(hit)[front]
            self._X[idx] = Xc[front]

    def _is_keyframe(self, T_w_curr: np.ndarray) -> bool:
        """The documented keyframe rule (see the module docstring)."""
        b = self.config.local_ba
        if not b.enabled or self._kf_T_w is None:
            return b.enabled
        d = se3_inverse(self._kf_T_w) @ T_w_curr
        moved = np.linalg.norm(d[:3, 3]) >= b.keyframe_baselines * self.baseline_m
        turned = np.degrees(np.linalg.norm(so3_log(d[:3, :3]))) >= b.keyframe_rotation_deg
        tracked = np.isin(self._kf_ids, self._ids).mean() if len(self._kf_ids) else 0.0
        return bool(moved or turned or tracked < b.keyframe_tracked_ratio
                    or self._since_kf + 1 >= b.keyframe_max_frames)

    def _keyframe(self, index: int, T_w_c: np.ndarray, timings: dict[str, float]):
        """Add the current state as a keyframe and run the window BA; drops moving tracks."""
        self._since_kf = 0
        if not self.config.local_ba.enabled:
            return None
        t1 = time.perf_counter()
        obs = np.c_[self._pts, self._pts[:, 0] - self._disp]
        self.window.add(index, T_w_c, self._ids, obs)
        upd = self.window.optimise()
        if upd is not None and len(upd.rejected):
            keep = ~np.isin(self._ids, upd.rejected)
            self._pts, self._ids, self._X = self._pts[keep], self._ids[keep], self._X[keep]
            self._disp, self._disp_c = self._disp[keep], self._disp_c[keep]
        self._kf_T_w = T_w_c if upd is None else upd.T_w_c
        self._kf_ids = self._ids.copy()
        timings["local_ba"] = _ms(t1)
        return upd

    def _duplicate(self, index: int, t0: float) -> OdometryStep:
        """The last good pair again: zero motion since it, prior and state unchanged."""
        cfg = self.config
        T_prev_curr = (np.eye(4) if self._T_w_out is self._T_w_ref
                       else se3_inverse(self._D @ self._T_w_out) @ (self._D @ self._T_w_ref))
        self._T_w_out = self._T_w_ref  # the same object: the next step sees no offset
        self._gap = 0
        sig = np.r_[np.full(3, cfg.duplicate_rot_sigma_rad), np.full(3, cfg.duplicate_trans_sigma_m)]
        return OdometryStep(index, T_prev_curr, np.diag(sig**2), ok=True,
                            reason="duplicate frame: identical to the last good pair, no motion",
                            n_features=len(self._pts), timings_ms={"total": _ms(t0)})

    def _fail(self, index: int, reason: str, t0: float) -> OdometryStep:
        """Flagged step: constant-velocity guess; too long a gap drops the tracking state."""
        guess = self._velocity.copy() if self._started else np.eye(4)
        self._T_w_out = self._T_w_out @ guess
        if self._pyr is not None:
            self._gap += 1
            if self._gap >= self.config.max_gap_frames:
                self._pyr = None  # bridge too long: re-initialise on the next good frame
        return self._flagged(index, reason, guess, t0)

    def _flagged(self, index: int, reason: str, guess: np.ndarray, t0: float) -> OdometryStep:
        cfg = self.config
        log.warning("stereo VO frame %d: %s", index, reason)
        sig = np.r_[np.full(3, cfg.fallback_rot_sigma_rad), np.full(3, cfg.fallback_trans_sigma_m)]
        return OdometryStep(index, guess, np.diag(sig**2), ok=False, reason=reason,
                            timings_ms={"total": _ms(t0)})


def _step_floor(T_prev_curr: np.ndarray, cfg: StereoVOConfig) -> np.ndarray:
    """Diagonal covariance of the errors no fit sees, growing with the step length."""
    d = float(np.linalg.norm(T_prev_curr[:3, 3]))
    return np.diag(np.r_[np.full(3, (cfg.step_rot_sigma_rad_per_m * d) ** 2),
                         np.full(3, (cfg.step_trans_sigma_rel * d) ** 2)])


def _ms(t: float) -> float:
    return (time.perf_counter() - t) * 1e3


def _total(timings: dict[str, float], t0: float) -> dict[str, float]:
    timings["total"] = _ms(t0)
    return timings
