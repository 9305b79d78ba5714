"""Monocular visual odometry: KLT tracks, essential matrix (RANSAC) + recoverPose.

A single camera gives rotation and the direction of translation only; the step length comes
from a source the user names in `MonoVOConfig.scale_source`:
- "gt_speed": `step(..., scale=d)` with d the true distance travelled since the previous frame,
- "external": d from another sensor (e.g. LiDAR odometry),
- "unit": |t| = 1 per step (the `scale` argument is ignored),
- "free": no scale needed: the first step is 1 unit long and later steps keep that scale by
  triangulating the tracks (odometry/mono_scale.py); the `scale` argument is ignored.
The source used is stated in `OdometryStep.reason` ("scale: gt_speed", "scale: previous ...").

Covariance (GTSAM order (rx, ry, rz, tx, ty, tz), right perturbation of T_prev_curr, i.e. in
the current camera frame): the information of the inlier Sampson residuals (px),
`J^T J / sigma^2` with J the numeric Jacobian w.r.t. the 6-D perturbation at the metric pose,
constrains rotation and the translation *direction*; it has no information along the
translation itself, so `1 / (scale_sigma_rel[source] * |t|)^2` is added along that direction
(small for GT speed, large for "unit": the graph then treats the scale as free).

Failures (too few tracks or inliers, no parallax, a bad image) give `ok=False` and the
constant-velocity guess; the next frame is matched against the last good one. When a frame
fails tracking or geometry and the next one does too, the VO re-initialises on the failed
frame and tracks the next from it (as the stereo VO does), so a turn that takes every track
out of view costs one guessed step.
"""

from __future__ import annotations

import logging
import time

import cv2
import numpy as np

from odometry.config import SCALE_SIGMA_REL, MonoVOConfig
from odometry.geometry import se3_exp, se3_inverse
from odometry.mono_scale import relative_scale, triangulate_depths
from odometry.state import load_mono_state, mono_state
from odometry.stereo import check_image, detect_corners, track_klt
from odometry.types import OdometryStep

log = logging.getLogger(__name__)
NO_PARALLAX = "no parallax"  # the failure a stopped camera gives (see _fail)


def _fundamental(T_prev_curr: np.ndarray, Kinv: np.ndarray) -> np.ndarray:
    """F with x_curr^T F x_prev = 0 for the pose T_prev_curr."""
    T_cp = se3_inverse(T_prev_curr)
    R, t = T_cp[:3, :3], T_cp[:3, 3]
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    return Kinv.T @ tx @ R @ Kinv


def _sampson(F: np.ndarray, x0: np.ndarray, x1: np.ndarray) -> np.ndarray:
    Fx0 = x0 @ F.T
    Ftx1 = x1 @ F
    num = np.einsum("ij,ij->i", x1, Fx0)
    den = np.sqrt(Fx0[:, 0] ** 2 + Fx0[:, 1] ** 2 + Ftx1[:, 0] ** 2 + Ftx1[:, 1] ** 2)
    return num / np.maximum(den, 1e-12)


def _homogeneous(p: np.ndarray) -> np.ndarray:
    return np.hstack([np.asarray(p, dtype=np.float64), np.ones((len(p), 1))])


def sampson_residuals(T_prev_curr: np.ndarray, p_prev: np.ndarray, p_curr: np.ndarray,
                      K: np.ndarray) -> np.ndarray:
    """Signed Sampson distances (px) of pixel pairs to the epipolar geometry of a pose."""
    F = _fundamental(T_prev_curr, np.linalg.inv(K))
    return _sampson(F, _homogeneous(p_prev), _homogeneous(p_curr))


def _sampson_jacobian(T: np.ndarray, p0: np.ndarray, p1: np.ndarray, K: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Residuals and their numeric Jacobian w.r.t. the right perturbation of T_prev_curr."""
    Kinv = np.linalg.inv(K)
    x0, x1 = _homogeneous(p0), _homogeneous(p1)
    r0 = _sampson(_fundamental(T, Kinv), x0, x1)
    eps = 1e-6
    J = np.empty((len(r0), 6))
    for k in range(6):
        d = np.zeros(6)
        d[k] = eps
        J[:, k] = (_sampson(_fundamental(T @ se3_exp(d), Kinv), x0, x1)
                   - _sampson(_fundamental(T @ se3_exp(-d), Kinv), x0, x1)) / (2 * eps)
    return r0, J


def _scale_direction(T: np.ndarray) -> np.ndarray:
    """Unit tangent vector that changes only the length of T's translation."""
    t = T[:3, 3]
    u = np.zeros(6)
    u[3:] = T[:3, :3].T @ t / max(np.linalg.norm(t), 1e-12)
    return u


def refine_mono(T_prev_curr: np.ndarray, p0: np.ndarray, p1: np.ndarray, K: np.ndarray,
                iterations: int = 5, huber_px: float = 1.0) -> np.ndarray:
    """Gauss-Newton (Huber) on Sampson error over rotation and translation direction.

    RANSAC's five-point pose is a minimal-sample solution; this brings it to the
    least-squares optimum over all inliers. The step length |t| is kept.
    """
    T = np.array(T_prev_curr, dtype=np.float64)
    length = np.linalg.norm(T[:3, 3])
    for _ in range(iterations):
        r, J = _sampson_jacobian(T, p0, p1, K)
        a = np.abs(r)
        w = np.where(a <= huber_px, 1.0, huber_px / np.maximum(a, 1e-12))
        u = _scale_direction(T)
        H = J.T @ (J * w[:, None]) + np.outer(u, u) * 1e6 * (np.trace(J.T @ J) + 1.0)
        dxi = np.linalg.solve(H, -J.T @ (w * r))
        T = T @ se3_exp(dxi)
        T[:3, 3] *= length / max(np.linalg.norm(T[:3, 3]), 1e-12)
        if np.linalg.norm(dxi) < 1e-9:
            break
    return T


def mono_covariance(T_prev_curr: np.ndarray, p_prev: np.ndarray, p_curr: np.ndarray,
                    K: np.ndarray, scale_sigma_m: float, sigma_floor_px: float) -> np.ndarray:
    """6x6 covariance: epipolar information plus a prior of `scale_sigma_m` along t."""
    r0, J = _sampson_jacobian(T_prev_curr, p_prev, p_curr, K)
    sigma2 = max(float(np.mean(r0**2)) * len(r0) / max(len(r0) - 5, 1), sigma_floor_px**2)
    u = _scale_direction(T_prev_curr)
    info = J.T @ J / sigma2 + np.outer(u, u) / scale_sigma_m**2
    cov = np.linalg.inv(info + 1e-12 * np.eye(6))
    return 0.5 * (cov + cov.T)


class MonoOdometry:
    """Monocular VO; `step(image, index, scale)` returns the current camera in the previous."""

    def __init__(self, K: np.ndarray, config: MonoVOConfig | None = None):
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError(f"MonoOdometry: K must be a finite 3x3 intrinsic matrix, got {K}")
        self.K = K
        self.config = config or MonoVOConfig()
        self._fast = cv2.FastFeatureDetector_create(self.config.tracking.fast_threshold, True)
        self.reset()

    def reset(self) -> None:
        """Forget all state; the next step is treated as the first frame."""
        self._shape: tuple[int, ...] | None = None
        self._prev: np.ndarray | None = None
        self._pts = np.zeros((0, 2), np.float32)
        self._depth = np.zeros(0)  # per track: depth in the reference frame ('free' scale)
        self._velocity = np.eye(4)
        self._scale = 1.0
        self._T_ref_last = np.eye(4)
        self._gap_scale = 0.0  # metres travelled (as given) since the reference frame
        self._gap = 0
        self._spare: tuple[np.ndarray, int] | None = None  # the previous frame and its index,
        # when it failed tracking on a valid image
        self._started = False
        self._scaled = False  # 'free' scale: the unit step was taken
        self._warned_unit = False

    def state_dict(self) -> dict[str, np.ndarray]:
        """Array-only state (odometry.state); `load_state_dict` restores it exactly."""
        return mono_state(self)

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        load_mono_state(self, state)

    def _step_scale(self, scale: float | None) -> tuple[float, str]:
        """Step length in metres and the reason text naming its source."""
        src = self.config.scale_source
        if src == "free":
            if scale is not None and not self._warned_unit:
                log.warning("mono VO: scale_source is 'free'; the given scale (%s) is ignored",
                            scale)
                self._warned_unit = True
            return self._scale, "scale: free"
        if src == "unit":
            if scale is not None and not self._warned_unit:
                log.warning("mono VO: scale_source is 'unit'; the given scale (%s) is ignored "
                            "(set MonoVOConfig.scale_source to 'gt_speed' or 'external')", scale)
                self._warned_unit = True
            return 1.0, "scale: unit"
        if scale is not None and np.isfinite(scale) and scale >= 0:
            return float(scale), f"scale: {src}"
        return self._scale, f"scale: previous step's ({src} value missing or invalid: {scale})"

    @property
    def tracked_points(self) -> np.ndarray:
        """(M, 2) float32 points tracked into the last processed image (a copy)."""
        return self._pts.copy()

    def step(self, image: np.ndarray, index: int, scale: float | None = None) -> OdometryStep:
        """Process one grey frame; `scale` is this step's length in metres (see module doc)."""
        t0 = time.perf_counter()
        cfg = self.config
        tc = cfg.tracking
        s_step, scale_note = self._step_scale(scale)
        spare, self._spare = self._spare, None  # only the frame just before may serve
        img, why = check_image(image, f"frame {index}", self._shape, tc.min_texture_std)
        if img is None:
            return self._fail(index, why, t0, s_step)
        if self._prev is None:
            first = not self._started
            self._shape, self._started = img.shape, True
            self._set_state(img, np.zeros((0, 2), np.float32))
            if first:
                return OdometryStep(index, np.eye(4), np.diag(np.full(6, 1e-12)),
                                    reason="first frame", n_features=len(self._pts),
                                    timings_ms={"total": _ms(t0)})
            return self._fail(index, "tracking lost: re-initialised on this frame", t0, s_step,
                              keep_state=True)
        result = self._measure(img, index, s_step, scale_note, t0)
        if not isinstance(result, OdometryStep) and result[1] and spare is not None:
            # the previous frame failed too: start again on it and track this one from there
            self._set_state(spare[0], np.zeros((0, 2), np.float32))
            retry = self._measure(img, index, s_step, scale_note, t0)
            if isinstance(retry, OdometryStep):
                retry.reason += (f"; tracking lost: re-initialised on frame {spare[1]}, "
                                 "tracked from there")
                return retry
            result = (f"{result[0]}; re-initialised on the previous frame: {retry[0]}",
                      retry[1])
        if isinstance(result, OdometryStep):
            return result
        step = self._fail(index, result[0], t0, s_step, still=result[0].startswith(NO_PARALLAX))
        if result[1]:
            self._spare = (img.copy(), index)
        return step

    def _measure(self, img: np.ndarray, index: int, s_step: float, scale_note: str,
                 t0: float) -> OdometryStep | tuple[str, bool]:
        """The step from the reference frame to `img`, or (why it failed, whether `img` may
        serve as the reference to re-initialise on: a tracking or geometry failure)."""
        cfg = self.config
        tc = cfg.tracking
        t1 = time.perf_counter()
        pts, ok = track_klt(self._prev, img, self._pts, None, tc, tc.klt_levels, tc.fb_check_px)
        timings = {"track": _ms(t1)}
        p0, p1 = self._pts[ok].astype(np.float64), pts[ok].astype(np.float64)
        d0 = self._depth[ok]
        if len(p0) < cfg.min_inliers:
            return f"too few tracks: {len(p0)} < {cfg.min_inliers}", True
        flow = float(np.median(np.linalg.norm(p1 - p0, axis=1)))
        if flow < cfg.min_parallax_px:
            return f"{NO_PARALLAX} (median flow {flow:.2f} px)", False
        t1 = time.perf_counter()
        cv2.setRNGSeed(tc.seed + index)
        E, mask = cv2.findEssentialMat(p0, p1, self.K, method=cv2.RANSAC,
                                       prob=cfg.ransac_confidence,
                                       threshold=cfg.ransac_threshold_px)
        if E is None or E.shape != (3, 3) or mask is None:
            return "essential matrix estimation failed", True
        n_good, R, t, mask = cv2.recoverPose(E, p0, p1, self.K, mask=mask.copy())
        inl = mask.reshape(-1).astype(bool)
        if n_good < cfg.min_inliers:
            return f"too few inliers: {n_good} < {cfg.min_inliers}", True
        timings["essential"] = _ms(t1)
        metres = s_step + self._gap_scale
        if cfg.scale_source == "free":
            metres, scale_note = self._free_length(R, t, p0[inl], p1[inl], d0[inl], s_step)
        T_cr = np.eye(4)
        T_cr[:3, :3], T_cr[:3, 3] = R, t.reshape(3) * metres
        T_ref_curr = refine_mono(se3_inverse(T_cr), p0[inl], p1[inl], self.K,
                                 cfg.refine_iterations, cfg.huber_px)
        T_prev_curr = se3_inverse(self._T_ref_last) @ T_ref_curr
        rel = cfg.scale_sigma_rel.get(cfg.scale_source, SCALE_SIGMA_REL[cfg.scale_source])
        sig_s = rel * max(metres, 1e-3)
        cov = mono_covariance(T_ref_curr, p0[inl], p1[inl], self.K, sig_s, cfg.sigma_floor_px)
        if not (np.isfinite(T_prev_curr).all() and np.isfinite(cov).all()):
            return "non-finite pose or covariance", False
        rmse = float(np.sqrt(np.mean(sampson_residuals(T_ref_curr, p0[inl], p1[inl],
                                                       self.K) ** 2)))
        reason = scale_note
        if self._gap:
            reason += f"; recovered: matched against the frame {self._gap + 1} back"
        else:
            self._velocity = T_prev_curr
        self._scale = s_step if cfg.scale_source != "free" else metres / (self._gap + 1)
        depth = np.full(int(inl.sum()), np.nan)
        if cfg.scale_source == "free":
            T_curr_ref = se3_inverse(T_ref_curr)
            _, depth = triangulate_depths(T_curr_ref[:3, :3], T_curr_ref[:3, 3], p0[inl],
                                          p1[inl], self.K, cfg.free_min_angle_deg)
        self._set_state(img, pts[ok][inl], depth)
        timings["total"] = _ms(t0)
        return OdometryStep(index, T_prev_curr, cov, ok=True, reason=reason,
                            n_features=len(p0), n_inliers=int(inl.sum()), rmse_px=rmse,
                            timings_ms=timings)

    def _free_length(self, R: np.ndarray, t: np.ndarray, p0: np.ndarray, p1: np.ndarray,
                     d0: np.ndarray, s_step: float) -> tuple[float, str]:
        """'free' scale: length of this reference-to-current step and its reason text."""
        cfg = self.config
        if not self._scaled:  # the first step defines the unit
            self._scaled = True
            return 1.0, "scale: free (first step = 1 unit)"
        unit_ref, _ = triangulate_depths(R, t.reshape(3), p0, p1, self.K, cfg.free_min_angle_deg)
        scale, count = relative_scale(d0, unit_ref, cfg.free_min_points)
        if scale is None or not np.isfinite(scale) or scale <= 0:
            return s_step * (self._gap + 1), (
                f"scale: free, previous step's length kept ({count} tracks with depth "
                f"< {cfg.free_min_points})")
        return scale, f"scale: free ({count} tracks)"

    def _set_state(self, img: np.ndarray, pts: np.ndarray, depth: np.ndarray | None = None
                   ) -> None:
        tc = self.config.tracking
        depth = np.full(len(pts), np.nan) if depth is None else np.asarray(depth, np.float64)
        if len(pts) < tc.redetect_below:
            new = detect_corners(img, pts, tc, self._fast)
            if len(new):
                pts = np.concatenate([pts, new])
                depth = np.concatenate([depth, np.full(len(new), np.nan)])
        self._depth = depth
        self._pts = np.ascontiguousarray(pts, dtype=np.float32)
        self._prev = img
        self._T_ref_last = np.eye(4)
        self._gap_scale = 0.0
        self._gap = 0

    def _fail(self, index: int, reason: str, t0: float, s_step: float,
              keep_state: bool = False, still: bool = False) -> OdometryStep:
        """Flagged step: constant-velocity guess (rescaled) with the fallback covariance.
        `still`: the tracks hardly moved (no parallax), which bounds the rotation to about
        the flow over f: no rotation, and under free scale no translation (a stopped camera
        no longer goes on at its last speed and turn rate)."""
        cfg = self.config
        log.warning("mono VO frame %d: %s", index, reason)
        guess = np.eye(4)
        if self._started:
            guess = self._velocity.copy()
            n = np.linalg.norm(guess[:3, 3])
            if n > 1e-9 and cfg.scale_source != "unit":
                guess[:3, 3] *= s_step / n
            if still:
                guess[:3, :3] = np.eye(3)
                if cfg.scale_source == "free":
                    guess[:3, 3] = 0.0
            if not keep_state:
                self._T_ref_last = self._T_ref_last @ guess
                self._gap_scale += s_step
                if not still:  # a still camera keeps its reference: nothing moved off it
                    self._gap += 1
                if self._gap >= cfg.max_gap_frames:
                    self._prev = None
        sig = np.r_[np.full(3, cfg.fallback_rot_sigma_rad), np.full(3, cfg.fallback_trans_sigma_m)]
        return OdometryStep(index, guess, np.diag(sig**2), ok=False, reason=reason,
                            timings_ms={"total": _ms(t0)})


def _ms(t: float) -> float:
    return (time.perf_counter() - t) * 1e3
