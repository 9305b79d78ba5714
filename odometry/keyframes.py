"""Keyframe window of the stereo VO: observations by track id, points, rig offset, local BA.

`KeyframeWindow.add(index, T_w_c, ids, obs)` appends a keyframe (its stereo observations
(u_left, v, u_right as measured, NaN where the stereo match failed) of the tracks `ids`);
`optimise()` runs `solve_stereo_window` over the window and returns a `WindowUpdate`.

Points: every track seen by at least two window keyframes, with a stereo match in one of
them (initialised there, from the offset-corrected disparity), capped at `max_points` (most
observations first, then the older track). The oldest keyframe is held fixed (gauge); when
the window is full the oldest keyframe leaves after the solve, without a marginal prior.

Moving points: an observation whose whitened residual fails the chi2 test is removed from the
window; a track with `dynamic_outlier_fraction` of its observations removed is returned in
`WindowUpdate.rejected` (the VO stops tracking it). A moving car is consistent over one frame
pair but not with the rigid motion of several keyframes, so this catches what one RANSAC
cannot.

Rig offset c = (c0, c1), with `estimate_rig_roll` and c2 once it is estimated (see
`odometry.local_ba`; the probes measure c0 and c1 only): estimated in windows of at least
`rig_offset_min_keyframes`, under a Gaussian prior: `rig_offset_prior_px` around the initial
value in the first such window, then `rig_offset_window_sigma_px` around the previous window's
estimate (a random walk: each window re-estimates it with its own parallax). With
`estimate_rig_offset: auto` the first `rig_offset_probe_windows` such windows solve without it
and only measure it (`local_ba.offset_probe_step`); estimation starts after them when their
mean |c0| reaches `rig_offset_gate_px`, else it never does (`offset_status`). A mean that
reaches `rig_offset_fast_gate_px` decides at once (a pixel-class offset shows in one window).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace

import numpy as np

from odometry.config import LocalBAConfig
from odometry.geometry import se3_orthonormalize, triangulate_stereo
from odometry.local_ba import (
    WindowResult,
    offset_probe_step,
    relative_covariance,
    solve_stereo_window,
)

log = logging.getLogger(__name__)


@dataclass
class Keyframe:
    """One keyframe: frame index, camera-to-world pose, sorted track ids and observations."""

    index: int
    T_w_c: np.ndarray
    ids: np.ndarray
    obs: np.ndarray


@dataclass
class WindowUpdate:
    """Result of one window solve, for the VO."""

    T_w_c: np.ndarray  # refined pose of the newest keyframe
    T_w_prev: np.ndarray  # refined pose of the keyframe before it
    covariance: np.ndarray  # 6x6 of inv(T_prev_kf) @ T_newest (frame of the newest), whitened
    sigma2: float  # fitted residual variance in units of sigma_px^2
    rejected: np.ndarray  # track ids judged moving / inconsistent
    n_points: int
    n_obs: int
    n_outliers: int
    c: np.ndarray
    result: WindowResult | None = field(default=None, repr=False)


def correct_right_x(u_r: np.ndarray, c: np.ndarray, K: np.ndarray,
                    v: np.ndarray | None = None) -> np.ndarray:
    """Ideal right-image x from the measured one: inverse of u = u_id + c0 + c1 (u_id - cx)/fx
    (+ c2 (v - cy)/fy when c has the roll term; v, the row, is then required)."""
    fx, cx = K[0, 0], K[0, 2]
    u = np.asarray(u_r, dtype=np.float64) - cx - c[0]
    if len(c) > 2:
        if v is None:
            raise ValueError("correct_right_x: a 3-term rig offset needs the rows v")
        u = u - c[2] * (np.asarray(v, dtype=np.float64) - K[1, 2]) / K[1, 1]
    return cx + u / (1.0 + c[1] / fx)


class KeyframeWindow:
    """Sliding window of keyframes with a stereo local bundle adjustment."""

    def __init__(self, K: np.ndarray, baseline_m: float, config: LocalBAConfig | None = None):
        self.K = np.asarray(K, dtype=np.float64)
        self.baseline_m = float(baseline_m)
        self.config = config or LocalBAConfig()
        self.keyframes: list[Keyframe] = []
        self._pid = np.zeros(0, dtype=np.int64)  # sorted ids of stored points
        self._pX = np.zeros((0, 3))
        cfg = self.config
        self.c = np.array(cfg.rig_offset_initial_px, dtype=np.float64)  # + c2 once estimated
        self.n_offset_windows = 0  # windows that estimated the offset so far
        self.probe_sum = np.zeros(2)  # auto: the probe windows' offset steps, summed
        self.probe_sum_roll = np.zeros(3)  # the same probes with the roll term (the start value)
        self.probe_windows = 0
        self.offset_decision = -1  # auto: -1 probing, 0 off for good, 1 estimating

    @property
    def offset_status(self) -> str:
        """'estimating', 'off', or (auto, before its decision) 'probing'."""
        mode = self.config.estimate_rig_offset
        if mode == "auto" and self.offset_decision < 0:
            return "probing"
        return "estimating" if mode is True or (mode == "auto" and self.offset_decision) \
            else "off"

    def clear(self) -> None:
        """Forget keyframes and points (tracking was lost); keep the rig offset estimate."""
        self.keyframes = []
        self._pid = np.zeros(0, dtype=np.int64)
        self._pX = np.zeros((0, 3))

    @property
    def c_sigma(self) -> np.ndarray:
        """Prior sigma (px) of the rig offset in the next window."""
        cfg = self.config
        sigma = (self._first_prior_sigma() if not self.n_offset_windows
                 else np.full(len(self.c), cfg.rig_offset_window_sigma_px))
        if not cfg.estimate_rig_scale:
            sigma[1] = 1e-6  # c1 held at its initial value
        return sigma

    def _first_prior_sigma(self) -> np.ndarray:
        cfg = self.config
        roll = (cfg.rig_roll_prior_px,) if len(self.c) > 2 else ()
        return np.array(cfg.rig_offset_prior_px + roll, dtype=np.float64)

    def add(self, index: int, T_w_c: np.ndarray, ids: np.ndarray, obs: np.ndarray) -> None:
        """Append a keyframe; ids (n,) int, obs (n, 3) = (u_left, v, u_right measured | NaN)."""
        ids = np.asarray(ids, dtype=np.int64)
        obs = np.asarray(obs, dtype=np.float64).reshape(-1, 3)
        if len(ids) != len(obs) or len(np.unique(ids)) != len(ids):
            raise ValueError(f"keyframe {index}: ids must be unique and match obs rows")
        order = np.argsort(ids)
        self.keyframes.append(Keyframe(index, np.array(T_w_c, dtype=np.float64), ids[order],
                                       obs[order]))

    def drop_tracks(self, ids: np.ndarray) -> None:
        """Forget these tracks in every keyframe and the point store."""
        ids = np.asarray(ids, dtype=np.int64)
        for kf in self.keyframes:
            keep = ~np.isin(kf.ids, ids)
            kf.ids, kf.obs = kf.ids[keep], kf.obs[keep]
        keep = ~np.isin(self._pid, ids)
        self._pid, self._pX = self._pid[keep], self._pX[keep]

    def point(self, ids: np.ndarray) -> np.ndarray:
        """World points of these track ids (NaN where the window holds none)."""
        ids = np.asarray(ids, dtype=np.int64)
        out = np.full((len(ids), 3), np.nan)
        if len(self._pid):
            pos = np.minimum(np.searchsorted(self._pid, ids), len(self._pid) - 1)
            hit = self._pid[pos] == ids
            out[hit] = self._pX[pos[hit]]
        return out

    def optimise(self) -> WindowUpdate | None:
        """Local BA over the window; None with fewer than two keyframes or too few points."""
        cfg, kfs = self.config, self.keyframes
        if len(kfs) < 2:
            return None
        all_ids = np.concatenate([kf.ids for kf in kfs])
        all_cam = np.concatenate([np.full(len(kf.ids), i) for i, kf in enumerate(kfs)])
        all_obs = np.concatenate([kf.obs for kf in kfs])
        uniq, inv, counts = np.unique(all_ids, return_inverse=True, return_counts=True)
        stereo = np.bincount(inv, weights=np.isfinite(all_obs[:, 2]), minlength=len(uniq)) > 0
        cand = np.flatnonzero((counts >= 2) & stereo)
        order = np.lexsort((uniq[cand], -counts[cand]))  # most observations, then oldest id
        chosen = np.sort(cand[order[: cfg.max_points]])
        if len(chosen) < 10:
            self._slide()
            return None
        pidx = np.full(len(uniq), -1)
        pidx[chosen] = np.arange(len(chosen))
        sel = pidx[inv] >= 0
        cam, pt, obs = all_cam[sel], pidx[inv][sel], all_obs[sel]
        ids = uniq[chosen]
        X = self._initial_points(ids, cam, pt, obs)
        T = np.array([kf.T_w_c for kf in kfs])
        fixed = np.zeros(len(kfs), dtype=bool)
        # while the window still holds the first keyframe, only it is the gauge: the offset,
        # estimated from the fourth keyframe on, can then re-scale every pose seen so far
        full = len(kfs) >= cfg.window_keyframes
        fixed[: min(cfg.fixed_keyframes if full else 1, len(kfs) - 1)] = True
        enough = len(kfs) >= cfg.rig_offset_min_keyframes
        status = self.offset_status
        est_c = status == "estimating" and enough
        if est_c and cfg.estimate_rig_roll and len(self.c) == 2:
            self.c = np.r_[self.c, 0.0]  # the roll term joins when estimation starts
        running = cfg.rig_offset_mode == "running"
        sigma = self._first_prior_sigma() if running else self.c_sigma
        if (running or status == "probing") and not cfg.estimate_rig_scale:
            sigma[1] = 1e-6
        res = solve_stereo_window(T, fixed, X, cam, pt, obs, self.K, self.baseline_m,
                                  c0=self.c, c_prior=self.c, c_sigma=sigma if est_c else None,
                                  c_frozen=running, config=cfg)
        for kf, T_new in zip(kfs, se3_orthonormalize(res.T_w_c)):
            kf.T_w_c = T_new
        if est_c:
            self._update_offset(res)
        elif status == "probing" and enough:
            self._probe_offset(res, fixed, cam, pt, obs, sigma)
        # store points; remove failed observations; flag tracks that fail too often
        keep_p = ~np.isin(self._pid, ids)
        self._pid = np.concatenate([self._pid[keep_p], ids])
        self._pX = np.concatenate([self._pX[keep_p], res.X_w])
        o = np.argsort(self._pid)
        self._pid, self._pX = self._pid[o], self._pX[o]
        bad = ~res.inlier
        n_bad = np.bincount(pt[bad], minlength=len(ids))
        n_all = np.bincount(pt, minlength=len(ids))
        rejected = ids[(n_bad >= cfg.dynamic_outlier_fraction * n_all) & (n_bad > 0)]
        for i, kf in enumerate(kfs):
            drop = ids[pt[bad & (cam == i)]]
            if len(drop):
                keep = ~np.isin(kf.ids, drop)
                kf.ids, kf.obs = kf.ids[keep], kf.obs[keep]
        if len(rejected):
            self.drop_tracks(rejected)
        n = len(kfs)
        cov = relative_covariance(res, n - 2, n - 1)
        upd = WindowUpdate(T_w_c=kfs[-1].T_w_c.copy(), T_w_prev=kfs[-2].T_w_c.copy(),
                           covariance=cov, sigma2=res.sigma2,
                           rejected=rejected, n_points=len(ids), n_obs=len(obs),
                           n_outliers=int(bad.sum()), c=self.c.copy(), result=res)
        self._slide()
        return upd

    # -- internals -------------------------------------------------------------------------

    def _initial_points(self, ids, cam, pt, obs) -> np.ndarray:
        """Stored points where known, else triangulated at their first stereo observation."""
        X = self.point(ids)
        new = np.flatnonzero(~np.isfinite(X[:, 0]))
        if len(new):
            stereo = np.isfinite(obs[:, 2]) & np.isin(pt, new)
            rows = np.flatnonzero(stereo)
            first = rows[np.unique(pt[rows], return_index=True)[1]]  # rows sorted by cam
            o = obs[first]
            u_r = correct_right_x(o[:, 2], self.c, self.K, o[:, 1])
            Xc = triangulate_stereo(o[:, :2], o[:, 0] - u_r, self.K, self.baseline_m)
            T = np.array([self.keyframes[i].T_w_c for i in cam[first]])
            Xw = np.einsum("nij,nj->ni", T[:, :3, :3], Xc) + T[:, :3, 3]
            X[pt[first]] = Xw
        bad = ~np.isfinite(X).all(axis=1)  # disparity <= 0 after the correction: push far
        if bad.any():
            X[bad] = self.keyframes[0].T_w_c[:3, 3] + 1e3 * self.keyframes[0].T_w_c[:3, 2]
        return X

    def _update_offset(self, res: WindowResult) -> None:
        """'window': its estimate is the next prior mean; 'running': move by gain x step."""
        if self.config.rig_offset_mode == "running":
            if res.c_step is None or not np.isfinite(res.c_step).all():
                return
            gain = max(1.0 / (self.n_offset_windows + 1), self.config.rig_offset_gain_min)
            self.c = self.c + gain * res.c_step
            self.n_offset_windows += 1
        elif np.isfinite(res.c).all():
            self.c = res.c.copy()
            self.n_offset_windows += 1

    def _probe_offset(self, res: WindowResult, fixed, cam, pt, obs, sigma) -> None:
        """auto: add this window's measured offset; decide after the probe windows."""
        cfg = self.config
        step = offset_probe_step(res, fixed, cam, pt, obs, self.K, self.baseline_m, sigma, cfg)
        roll = None
        if cfg.estimate_rig_roll:  # the gate stays on the 2-term probe; this gives c2's start
            res3 = replace(res, c=np.r_[res.c, 0.0])
            roll = offset_probe_step(res3, fixed, cam, pt, obs, self.K, self.baseline_m,
                                     np.r_[sigma, cfg.rig_roll_prior_px], cfg)
        if not np.isfinite(step).all() or (roll is not None and not np.isfinite(roll).all()):
            return
        self.probe_sum = self.probe_sum + step
        if roll is not None:
            self.probe_sum_roll = self.probe_sum_roll + roll
        self.probe_windows += 1
        mean = self.probe_sum / self.probe_windows
        fast = cfg.rig_offset_fast_gate_px is not None and abs(mean[0]) >= cfg.rig_offset_fast_gate_px
        if fast or self.probe_windows >= cfg.rig_offset_probe_windows:
            self.offset_decision = int(abs(mean[0]) >= cfg.rig_offset_gate_px)
            if self.offset_decision:  # start from what the probes measured, as their average
                self.c = (np.r_[self.c, 0.0] + self.probe_sum_roll / self.probe_windows
                          if cfg.estimate_rig_roll else self.c + mean)
                self.n_offset_windows = self.probe_windows
            log.info("rig offset: %d probe windows measured c = (%.3f, %.3f) px%s: %s",
                     self.probe_windows, mean[0], mean[1],
                     f" (with the roll term: {np.round(self.probe_sum_roll / self.probe_windows, 3)})"
                     if cfg.estimate_rig_roll else "",
                     f"estimating it from now on (|c0| >= {cfg.rig_offset_gate_px} px)"
                     if self.offset_decision else "not estimated (below the gate)")

    def _slide(self) -> None:
        """Drop the oldest keyframe when the window is full; forget unobserved points."""
        while len(self.keyframes) > self.config.window_keyframes - 1:
            self.keyframes.pop(0)
        if self.keyframes and len(self._pid):
            seen = np.unique(np.concatenate([kf.ids for kf in self.keyframes]))
            keep = np.isin(self._pid, seen)
            self._pid, self._pX = self._pid[keep], self._pX[keep]
