"""Stereo bundle adjustment over a window of keyframes (Levenberg-Marquardt, Schur on points).

`solve_stereo_window(T_w_c, fixed, X_w, cam, pt, obs, K, baseline_m, ...) -> WindowResult`
minimises the robust (Huber) sum of stereo reprojection errors in both images of a rectified
rig, one observation (u_left, v, u_right) per (keyframe, point); u_right NaN makes it a
left-only observation. Points are parametrised in the world frame and eliminated by the Schur
complement, so the reduced system is over the free poses (right perturbation
`T_w_c @ se3_exp(xi)`, GTSAM Pose3 order) and, optionally, the rig offset `c = (c0, c1[, c2])`:

    u_right = u_r_ideal + c0 + c1 * (u_r_ideal - cx) / fx [+ c2 * (v - cy) / fy]

(a shift of the right camera's principal point, a relative focal-length error and a roll
about the optical axis, the first-order errors of a rectification; the roll also tilts the
right image's rows, which the model does not use: v comes from the left image). A constant
disparity offset stretches every translation
in proportion to 1 / disparity, so it cannot be left to the outlier rejection; it is
observable because the window's motion parallax fixes far points' depths independently of
their disparity. The offset takes a Gaussian prior (`c_prior`, `c_sigma`).

Schedule: `iterations` LM steps with Huber weights, then observations whose whitened
residual exceeds the chi2 bound (3 or 2 dof) are dropped and `refit_iterations` more steps
run. The covariance is `inv(S)` of the reduced system at the solution, in whitened units
(pixel noise `sigma_px`), so it is the window's Gaussian uncertainty of the poses (and c)
with the points marginalised. `relative_covariance(result, i, j)` gives the covariance of
`inv(T_i) T_j` in the frame of j.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse
from threadpoolctl import ThreadpoolController

from odometry.config import LocalBAConfig
from odometry.geometry import adjoint, se3_exp, se3_inverse


@dataclass
class WindowResult:
    """Refined window; `covariance` is over [free poses in order (6 each), c (if estimated)]."""

    T_w_c: np.ndarray
    X_w: np.ndarray
    c: np.ndarray
    inlier: np.ndarray
    chi2: np.ndarray
    covariance: np.ndarray
    free: np.ndarray
    estimate_c: bool
    cost_initial: float
    cost_final: float
    iterations: int
    sigma2: float
    c_step: np.ndarray | None = None


def _check_inputs(T_w_c, fixed, X_w, cam, pt, obs) -> None:
    n, p = len(T_w_c), len(X_w)
    if T_w_c.ndim != 3 or T_w_c.shape[1:] != (4, 4) or not np.isfinite(T_w_c).all():
        raise ValueError(f"local BA: T_w_c must be finite (N, 4, 4) poses, got {T_w_c.shape}")
    if fixed.shape != (n,) or not fixed.any():
        raise ValueError("local BA: fixed must be an (N,) bool mask holding at least one pose")
    if X_w.ndim != 2 or X_w.shape[1] != 3 or not np.isfinite(X_w).all():
        raise ValueError(f"local BA: X_w must be finite (P, 3) points, got {X_w.shape}")
    m = len(obs)
    if obs.shape != (m, 3) or cam.shape != (m,) or pt.shape != (m,):
        raise ValueError(f"local BA: obs (M, 3), cam (M,), pt (M,) disagree: {obs.shape}, "
                         f"{cam.shape}, {pt.shape}")
    if m and (cam.min() < 0 or cam.max() >= n or pt.min() < 0 or pt.max() >= p):
        raise ValueError("local BA: cam / pt indices out of range")
    if not np.isfinite(obs[:, :2]).all():
        raise ValueError("local BA: u_left and v of every observation must be finite")
    if len(np.unique(cam.astype(np.int64) * max(p, 1) + pt)) != m:
        raise ValueError("local BA: a point is observed twice by one keyframe")


class _Problem:
    """Fixed structure of one window problem (indices, aggregation matrices)."""

    def __init__(self, K, baseline_m, fixed, cam, pt, obs, n_points, estimate_c, cfg,
                 n_offset=2):
        self.fx, self.fy, self.cx, self.cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        self.b = float(baseline_m)
        self.cam, self.pt = cam, pt
        self.obs = np.where(np.isfinite(obs), obs, 0.0)
        self.has_r = np.isfinite(obs[:, 2])
        self.n_points = n_points
        self.free = np.flatnonzero(~fixed)
        slot = np.full(len(fixed), -1)
        slot[self.free] = np.arange(len(self.free))
        self.slot = slot[cam]
        self.nk = int(estimate_c) and n_offset  # offset terms estimated (2 or 3, or 0)
        self.nc = 6 * len(self.free) + self.nk
        self.estimate_c = bool(estimate_c)
        m = len(obs)
        self.A_pt = sparse.csr_matrix((np.ones(m), (pt, np.arange(m))), shape=(n_points, m))
        fo = self.slot >= 0
        self.fo = fo
        self.A_cam = sparse.csr_matrix((np.ones(fo.sum()), (self.slot[fo], np.flatnonzero(fo))),
                                       shape=(len(self.free), m))
        self.cfg = cfg
        self.chi2_bound = np.where(self.has_r, cfg.chi2_stereo, cfg.chi2_mono)

    def residuals(self, T_w_c, X_w, c):
        """Whitened residuals (M, 3) (u_right row zero where absent), camera points Y."""
        R, t = T_w_c[self.cam, :3, :3], T_w_c[self.cam, :3, 3]
        Y = np.einsum("mji,mj->mi", R, X_w[self.pt] - t)
        z = Y[:, 2]
        iz = 1.0 / np.where(np.abs(z) > 1e-9, z, 1e-9)
        ul = self.fx * Y[:, 0] * iz + self.cx
        v = self.fy * Y[:, 1] * iz + self.cy
        ur_id = self.fx * (Y[:, 0] - self.b) * iz + self.cx
        ur = ur_id + c[0] + c[1] * (ur_id - self.cx) / self.fx
        if len(c) > 2:  # roll term: c2 * yn, yn = (v - cy) / fy
            ur = ur + c[2] * Y[:, 1] * iz
        r = self.obs - np.stack([ul, v, ur], axis=1)
        r[:, 2] = np.where(self.has_r, r[:, 2], 0.0)
        r /= self.cfg.sigma_px
        r[z <= 1e-6] = 1e3  # behind the camera: a gross outlier
        return r, Y, iz, ur_id

    def cost(self, r, active):
        e2 = np.sum(r * r, axis=1)
        k = self.cfg.huber_k
        rho = np.where(e2 <= k * k, e2, 2 * k * np.sqrt(e2) - k * k)
        return float(np.sum(rho[active]))

    def weights(self, r, active):
        e = np.sqrt(np.sum(r * r, axis=1))
        k = self.cfg.huber_k
        return np.where(active, np.where(e <= k, 1.0, k / np.maximum(e, 1e-12)), 0.0)

    def normal_equations(self, T_w_c, X_w, c, active):
        """Point blocks, their coupling and the reduced-space blocks of J^T W J and J^T W r.

        Per observation everything goes through A = J_Y^T W J_Y and g = J_Y^T W r, J_Y the
        projection Jacobian w.r.t. the camera-frame point Y: the point block is R A R^T, the
        pose block dY^T A dY with dY = [[Y]x, -I], the coupling R A dY."""
        r, Y, iz, ur_id = self.residuals(T_w_c, X_w, c)
        w = self.weights(r, active) / self.cfg.sigma_px  # residuals r are whitened already
        fx, fy = self.fx, self.fy
        x, y, z = Y[:, 0], Y[:, 1], Y[:, 2]
        kr = (1.0 + c[1] / fx) * self.has_r
        a0, a2 = fx * iz, -fx * x * iz * iz  # d u_left / dY = (a0, 0, a2)
        b1, b2 = fy * iz, -fy * y * iz * iz  # d v / dY = (0, b1, b2)
        c0, c2 = kr * fx * iz, -kr * fx * (x - self.b) * iz * iz  # d u_right / dY = (c0, e1, c2)
        roll = len(c) > 2  # d u_right / dY gains (0, e1, -c[2] y iz^2) from c2 * y / z
        e1 = c[2] * iz * self.has_r if roll else np.zeros_like(iz)
        if roll:
            c2 = c2 - c[2] * y * iz * iz * self.has_r
        sw = w / self.cfg.sigma_px
        m = len(Y)
        A = np.empty((m, 3, 3))
        A[:, 0, 0] = sw * (a0 * a0 + c0 * c0)
        A[:, 0, 2] = A[:, 2, 0] = sw * (a0 * a2 + c0 * c2)
        A[:, 2, 2] = sw * (a2 * a2 + b2 * b2 + c2 * c2)
        if roll:
            A[:, 0, 1] = A[:, 1, 0] = sw * c0 * e1
            A[:, 1, 1] = sw * (b1 * b1 + e1 * e1)
            A[:, 1, 2] = A[:, 2, 1] = sw * (b1 * b2 + e1 * c2)
            g1 = w * (b1 * r[:, 1] + e1 * r[:, 2])
        else:  # the 2-term expressions, bit for bit as before the roll term
            A[:, 0, 1] = A[:, 1, 0] = 0.0
            A[:, 1, 1] = sw * b1 * b1
            A[:, 1, 2] = A[:, 2, 1] = sw * b1 * b2
            g1 = w * b1 * r[:, 1]
        g = np.stack([w * (a0 * r[:, 0] + c0 * r[:, 2]), g1,
                      w * (a2 * r[:, 0] + b2 * r[:, 1] + c2 * r[:, 2])], axis=1)
        R = T_w_c[self.cam, :3, :3]
        Yx = np.zeros((m, 3, 3))
        Yx[:, 0, 1], Yx[:, 0, 2] = -z, y
        Yx[:, 1, 0], Yx[:, 1, 2] = z, -x
        Yx[:, 2, 0], Yx[:, 2, 1] = -y, x
        RA = R @ A
        Hpp = (self.A_pt @ (RA @ np.swapaxes(R, 1, 2)).reshape(m, 9)).reshape(-1, 3, 3)
        bp = self.A_pt @ np.einsum("mij,mj->mi", R, g)
        AYx = A @ Yx
        Hc = np.empty((m, 6, 6))
        Hc[:, :3, :3] = np.swapaxes(Yx, 1, 2) @ AYx
        Hc[:, :3, 3:] = -np.swapaxes(AYx, 1, 2)
        Hc[:, 3:, :3] = -AYx
        Hc[:, 3:, 3:] = A
        gc = np.concatenate([np.cross(g, Y), -g], axis=1)  # dY^T g, [Y]x^T g = g x Y
        nfree = len(self.free)
        Ep = np.zeros((self.n_points, 3, nfree, 6))
        fo = self.fo
        E_o = np.concatenate([RA[fo] @ Yx[fo], -RA[fo]], axis=2)
        Ep[self.pt[fo], :, self.slot[fo], :] = E_o
        Ep = Ep.reshape(self.n_points, 3, 6 * nfree)
        Hcc = np.zeros((self.nc, self.nc))
        diag = (self.A_cam @ Hc.reshape(m, 36)).reshape(-1, 6, 6)
        bc = np.zeros(self.nc)
        bc[: 6 * nfree] = (self.A_cam @ gc).reshape(-1)
        for k in range(nfree):
            Hcc[6 * k:6 * k + 6, 6 * k:6 * k + 6] = diag[k]
        if self.estimate_c:
            # d u_right / dc = phi = (1, x_r[, yn]), x_r = (u_r_ideal - cx) / fx; weight w/s
            nk = self.nk
            phi = np.stack([np.ones(m), (ur_id - self.cx) / fx, y * iz][:nk], axis=1)
            q = w * self.has_r / self.cfg.sigma_px
            cvec = np.stack([c0, e1, c2], axis=1) * q[:, None]  # J_Y row 2, weighted
            Rc = np.einsum("mij,mj->mi", R, cvec)
            Epc = self.A_pt @ (Rc[:, None, :] * phi[:, :, None]).reshape(m, 3 * nk)
            Ep = np.concatenate([Ep, Epc.reshape(-1, nk, 3).transpose(0, 2, 1)], axis=2)
            dYc = np.concatenate([np.cross(cvec, Y), -cvec], axis=1)
            cross = self.A_cam @ (phi[:, :, None] * dYc[:, None, :]).reshape(m, 6 * nk)
            for k in range(nfree):
                blk = cross[k].reshape(nk, 6).T
                Hcc[6 * k:6 * k + 6, -nk:] = blk
                Hcc[-nk:, 6 * k:6 * k + 6] = blk.T
            qr = w * self.has_r * r[:, 2]
            for a in range(nk):  # elementwise sums: the 2-term sums stay bit for bit as before
                bc[a - nk] = (qr * phi[:, a]).sum()
                for b in range(a, nk):
                    Hcc[a - nk, b - nk] = Hcc[b - nk, a - nk] = (q * phi[:, a] * phi[:, b]).sum()
        return r, Hpp, bp, Ep, Hcc, bc


def _gram(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """sum_p A_p^T B_p over (P, 3, n) stacks (one GEMM; run under `_single_thread_blas`)."""
    m, n = A.shape[0] * A.shape[1], A.shape[-1]
    return A.reshape(m, n).T @ B.reshape(m, n)


def _reduced_system(Hpp, bp, Ep, Hcc, bc, step: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """Points eliminated, undamped: (Schur complement S of poses and c, and with `step` its
    Gauss-Newton step by least squares (S is singular along a free gauge), else None)."""
    G = np.linalg.inv(Hpp + 1e-9 * np.eye(3)) @ Ep
    S = Hcc - _gram(Ep, G)
    if not step:
        return S, None
    return S, np.linalg.lstsq(S, bc - np.einsum("pia,pi->a", G, bp), rcond=None)[0]


_BLAS: ThreadpoolController | None = None


def _single_thread_blas():
    """Context limiting BLAS to one thread: a threaded GEMM of these small shapes stalls for
    tens of ms when the other core is busy (measured on the shared 2-core machine)."""
    global _BLAS
    if _BLAS is None:
        _BLAS = ThreadpoolController()
    return _BLAS.limit(limits=1, user_api="blas")


def _solve(
    T_w_c: np.ndarray,
    fixed: np.ndarray,
    X_w: np.ndarray,
    cam: np.ndarray,
    pt: np.ndarray,
    obs: np.ndarray,
    K: np.ndarray,
    baseline_m: float,
    *,
    c0: np.ndarray | None = None,
    c_prior: np.ndarray | None = None,
    c_sigma: np.ndarray | None = None,
    c_frozen: bool = False,
    config: LocalBAConfig | None = None,
) -> WindowResult:
    """Refine keyframe poses, points and (when `c_sigma` is given) the rig offset c.

    T_w_c (N, 4, 4) camera-to-world; fixed (N,) poses held still (at least one); X_w (P, 3)
    initial points; per observation m: keyframe cam[m], point pt[m], obs[m] = (u_left, v,
    u_right or NaN) in pixels. c0: the offset to start from (and to keep when not estimated).
    c_frozen (with c_sigma): c stays at c0 during the solve; `c_step` is the Gauss-Newton step
    of c (prior included) from the last linearisation with c free, points marginalised.
    """
    cfg = config or LocalBAConfig()
    T = np.array(T_w_c, dtype=np.float64)
    X = np.array(X_w, dtype=np.float64)
    fixed = np.asarray(fixed, dtype=bool)
    cam, pt = np.asarray(cam, dtype=np.int64), np.asarray(pt, dtype=np.int64)
    obs = np.asarray(obs, dtype=np.float64)
    _check_inputs(T, fixed, X, cam, pt, obs)
    c = np.zeros(2) if c0 is None else np.array(c0, dtype=np.float64).reshape(-1)
    if len(c) not in (2, 3):
        raise ValueError(f"local BA: the rig offset has 2 or 3 terms, got {len(c)}")
    nk = len(c)
    est_c = c_sigma is not None
    if est_c:
        c_prior = c.copy() if c_prior is None else np.asarray(c_prior, dtype=np.float64)
        c_info = 1.0 / np.square(np.asarray(c_sigma, dtype=np.float64))
    prob = _Problem(np.asarray(K, np.float64), baseline_m, fixed, cam, pt, obs, len(X), est_c,
                    cfg, nk)
    active = np.ones(len(obs), dtype=bool)

    def total_cost(r, c_now):
        cst = prob.cost(r, active)
        if est_c:
            cst += float(np.sum(c_info * (c_now - c_prior) ** 2))
        return cst

    r0 = prob.residuals(T, X, c)[0]
    cost0 = cost = total_cost(r0, c)
    lam, it = 1e-4, 0
    c_step = None
    n_iter = cfg.iterations + cfg.refit_iterations
    S0 = np.zeros((prob.nc, prob.nc))
    for it in range(1, n_iter + 1):
        if it == cfg.iterations + 1:  # drop the chi2 outliers, then refit
            r = prob.residuals(T, X, c)[0]
            active = np.sum(r * r, axis=1) <= prob.chi2_bound
            cost = total_cost(r, c)
        r, Hpp, bp, Ep, Hcc, bc = prob.normal_equations(T, X, c, active)
        if est_c:
            Hcc[-nk:, -nk:] += np.diag(c_info)
            bc[-nk:] += c_info * (c_prior - c)
        if it == n_iter:  # the covariance comes from this (last) linearisation, undamped
            S0, step = _reduced_system(Hpp, bp, Ep, Hcc, bc, step=c_frozen and est_c)
            if step is not None:
                c_step = step[-nk:]
        if c_frozen and est_c:
            Hcc[-nk:, -nk:] += 1e12 * np.eye(nk)  # hold c: its step is ~0
            bc[-nk:] = 0.0
        for _ in range(6):  # LM: raise the damping until the cost drops
            Hd = Hpp + (lam * np.einsum("pii->pi", Hpp) + 1e-9)[:, :, None] * np.eye(3)
            Hinv = np.linalg.inv(Hd)
            G = Hinv @ Ep
            S = Hcc + lam * np.diag(np.diag(Hcc)) - _gram(Ep, G)
            g = bc - np.einsum("pia,pi->a", G, bp)
            try:
                dc = np.linalg.solve(S, g)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            dX = np.einsum("pij,pj->pi", Hinv, bp - Ep @ dc)
            T_new = T.copy()
            if len(prob.free):
                T_new[prob.free] = T[prob.free] @ se3_exp(dc[: 6 * len(prob.free)].reshape(-1, 6))
            c_new = c + dc[-nk:] if est_c else c
            X_new = X + dX
            cost_new = total_cost(prob.residuals(T_new, X_new, c_new)[0], c_new)
            if cost_new <= cost:
                T, X, c, cost = T_new, X_new, c_new, cost_new
                lam = max(lam / 10.0, 1e-7)
                break
            lam *= 10.0
    r = prob.residuals(T, X, c)[0]
    cov = np.linalg.pinv(0.5 * (S0 + S0.T), hermitian=True) if prob.nc else np.zeros((0, 0))
    chi2 = np.sum(r * r, axis=1)
    inl = active & (chi2 <= prob.chi2_bound)
    dof = max(int(2 * inl.sum() + prob.has_r[inl].sum()) - 3 * len(X) - prob.nc, 1)
    sigma2 = float(np.sum(chi2[inl]) / dof)
    return WindowResult(T_w_c=T, X_w=X, c=c, inlier=inl, chi2=chi2, covariance=cov,
                        free=prob.free, estimate_c=est_c, cost_initial=cost0, cost_final=cost,
                        iterations=it, sigma2=sigma2, c_step=c_step)


def solve_stereo_window(*args, **kwargs) -> WindowResult:
    """Refine keyframe poses, points and (when `c_sigma` is given) the rig offset c.

    Arguments as `_solve`: T_w_c (N, 4, 4) camera-to-world; fixed (N,) poses held still (at
    least one); X_w (P, 3) initial points; per observation m: keyframe cam[m], point pt[m],
    obs[m] = (u_left, v, u_right or NaN) px; K, baseline_m; keywords c0 (the offset to start
    from and to keep when not estimated), c_prior, c_sigma (estimate c under this prior),
    c_frozen (hold c, return its step in `c_step`), config (LocalBAConfig)."""
    with _single_thread_blas():
        return _solve(*args, **kwargs)


def offset_probe_step(result: WindowResult, fixed, cam, pt, obs, K, baseline_m, c_sigma,
                      config: LocalBAConfig | None = None) -> np.ndarray:
    """What a solved window says the rig offset is, without applying it: the Gauss-Newton step
    of c from the window's offset (result.c) at its solution, poses and points marginalised,
    under a prior of sigma `c_sigma` around result.c (the step `c_frozen` solves return)."""
    cfg = config or LocalBAConfig()
    with _single_thread_blas():
        nk = len(result.c)
        prob = _Problem(np.asarray(K, np.float64), baseline_m, np.asarray(fixed, bool),
                        np.asarray(cam, np.int64), np.asarray(pt, np.int64),
                        np.asarray(obs, np.float64), len(result.X_w), True, cfg, nk)
        _, Hpp, bp, Ep, Hcc, bc = prob.normal_equations(result.T_w_c, result.X_w, result.c,
                                                        result.inlier)
        Hcc[-nk:, -nk:] += np.diag(1.0 / np.square(np.asarray(c_sigma, np.float64)))
        return _reduced_system(Hpp, bp, Ep, Hcc, bc, step=True)[1][-nk:]


def relative_covariance(result: WindowResult, i: int, j: int) -> np.ndarray:
    """6x6 covariance of inv(T_i) @ T_j as a right perturbation (frame of j), GTSAM order.

    A fixed pose contributes no uncertainty (the window's gauge)."""
    slots = {int(k): n for n, k in enumerate(result.free)}
    T_ij = se3_inverse(result.T_w_c[i]) @ result.T_w_c[j]
    J = np.zeros((6, result.covariance.shape[0]))
    if i in slots:  # xi_ij = -Ad(inv(T_ij)) xi_i + xi_j
        J[:, 6 * slots[i]:6 * slots[i] + 6] = -adjoint(se3_inverse(T_ij))
    if j in slots:
        J[:, 6 * slots[j]:6 * slots[j] + 6] = np.eye(6)
    cov = J @ result.covariance @ J.T
    return 0.5 * (cov + cov.T)
