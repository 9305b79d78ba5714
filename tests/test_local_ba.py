"""Window stereo bundle adjustment (odometry.local_ba, odometry.keyframes) against known truth:
GTSAM's GenericStereoFactor3D on the same problem, an injected rig offset, moving points."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from odometry.config import LocalBAConfig
from odometry.geometry import se3_exp, se3_inverse, se3_log
from odometry.keyframes import KeyframeWindow, correct_right_x
from odometry.local_ba import relative_covariance, solve_stereo_window

K = np.array([[718.0, 0.0, 607.0], [0.0, 718.0, 185.0], [0.0, 0.0, 1.0]])
B = 0.54
PLAIN = LocalBAConfig(huber_k=1e6, chi2_stereo=1e12, chi2_mono=1e12, sigma_px=0.5,
                      iterations=12, refit_iterations=0)
"""No robust kernel, no rejection: the least-squares problem GTSAM solves."""


def project(T_w_c: np.ndarray, X: np.ndarray) -> np.ndarray:
    """(u_left, v, u_right) of world points seen by camera T_w_c; NaN rows when not visible."""
    Y = (X - T_w_c[:3, 3]) @ T_w_c[:3, :3]
    with np.errstate(divide="ignore", invalid="ignore"):
        o = np.c_[K[0, 0] * Y[:, 0] / Y[:, 2] + K[0, 2], K[1, 1] * Y[:, 1] / Y[:, 2] + K[1, 2],
                  K[0, 0] * (Y[:, 0] - B) / Y[:, 2] + K[0, 2]]
    vis = (Y[:, 2] > 1) & (o[:, 0] > 0) & (o[:, 0] < 1220) & (o[:, 1] > 0) & (o[:, 1] < 370)
    o[~vis] = np.nan
    return o


def window_problem(seed: int, n_kf: int = 6, n_pts: int = 400, noise: float = 0.5):
    """Forward drive, points 6-80 m away, noisy stereo observations, perturbed start."""
    rng = np.random.default_rng(seed)
    T = np.array([se3_exp([0, 0.01 * i, 0, 0.1 * np.sin(i), 0.02 * i, 1.5 * i])
                  for i in range(n_kf)])
    X = np.c_[rng.uniform(-15, 15, n_pts), rng.uniform(-3, 1.6, n_pts), rng.uniform(6, 80, n_pts)]
    cam, pt, obs = [], [], []
    for i in range(n_kf):
        o = project(T[i], X)
        for p in np.flatnonzero(np.isfinite(o[:, 0])):
            cam.append(i)
            pt.append(p)
            obs.append(o[p] + rng.normal(0, noise, 3))
    T0 = T @ se3_exp(rng.normal(0, 0.01, (n_kf, 6)))
    T0[0] = T[0]
    return T, X, T0, X + rng.normal(0, 0.3, X.shape), np.array(cam), np.array(pt), np.array(obs)


def gtsam_solution(T0, X0, cam, pt, obs, sigma):
    """GTSAM LM over GenericStereoFactor3D with the first pose fixed; (values, graph)."""
    graph, init = gtsam.NonlinearFactorGraph(), gtsam.Values()
    cal = gtsam.Cal3_S2Stereo(K[0, 0], K[1, 1], 0.0, K[0, 2], K[1, 2], B)
    noise = gtsam.noiseModel.Isotropic.Sigma(3, sigma)
    for m in range(len(obs)):
        graph.add(gtsam.GenericStereoFactor3D(gtsam.StereoPoint2(obs[m, 0], obs[m, 2], obs[m, 1]),
                                              noise, gtsam.symbol("x", cam[m]),
                                              gtsam.symbol("l", pt[m]), cal))
    graph.add(gtsam.PriorFactorPose3(gtsam.symbol("x", 0), gtsam.Pose3(T0[0]),
                                     gtsam.noiseModel.Isotropic.Sigma(6, 1e-9)))
    for i in range(len(T0)):
        init.insert(gtsam.symbol("x", i), gtsam.Pose3(T0[i]))
    for j in range(len(X0)):
        init.insert(gtsam.symbol("l", j), X0[j])
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-14)
    params.setAbsoluteErrorTol(1e-14)
    params.setMaxIterations(100)
    return gtsam.LevenbergMarquardtOptimizer(graph, init, params).optimize(), graph


def test_window_ba_matches_gtsam_stereo_factors():
    """Same problem, same optimum: poses, points and the marginal covariance agree."""
    _, _, T0, X0, cam, pt, obs = window_problem(0)
    fixed = np.zeros(len(T0), bool)
    fixed[0] = True
    res = solve_stereo_window(T0, fixed, X0, cam, pt, obs, K, B, config=PLAIN)
    values, graph = gtsam_solution(T0, X0, cam, pt, obs, PLAIN.sigma_px)
    for i in range(len(T0)):
        T_g = values.atPose3(gtsam.symbol("x", i)).matrix()
        assert np.linalg.norm(se3_log(se3_inverse(T_g) @ res.T_w_c[i])) < 1e-7
    X_g = np.array([values.atPoint3(gtsam.symbol("l", j)) for j in range(len(X0))])
    np.testing.assert_allclose(res.X_w, X_g, atol=1e-5)
    assert res.cost_final / 2 == pytest.approx(graph.error(values), rel=1e-8)
    cov_g = gtsam.Marginals(graph, values).marginalCovariance(gtsam.symbol("x", len(T0) - 1))
    cov = relative_covariance(res, 0, len(T0) - 1)  # pose 0 is fixed: the marginal of the last
    np.testing.assert_allclose(np.diag(cov), np.diag(cov_g), rtol=1e-4)


def test_relative_covariance_matches_monte_carlo():
    """Spread of the estimated relative pose of the last two keyframes over noise draws."""
    errs, covs = [], []
    T, *_ = window_problem(1)
    for k in range(40):
        _, _, T0, X0, cam, pt, obs = window_problem(100 + k)
        fixed = np.zeros(len(T0), bool)
        fixed[0] = True
        res = solve_stereo_window(T0, fixed, X0, cam, pt, obs, K, B, config=PLAIN)
        est = se3_inverse(res.T_w_c[-2]) @ res.T_w_c[-1]
        errs.append(se3_log(se3_inverse(est) @ se3_inverse(T[-2]) @ T[-1]))
        covs.append(relative_covariance(res, len(T0) - 2, len(T0) - 1))
    ratio = np.var(np.array(errs), axis=0) / np.mean(covs, axis=0).diagonal()
    assert np.all((ratio > 0.45) & (ratio < 2.0)), ratio


def test_rig_offset_is_recovered_and_removes_the_scale_error():
    """u_right shifted by c0 + c1 (u_r - cx) / fx: estimated within 3 sigma; without the
    estimate, the translation is stretched, with it the poses are right."""
    T, _, T0, X0, cam, pt, obs = window_problem(2)
    c_true = np.array([1.2, 0.8])
    shifted = obs.copy()
    u_id = obs[:, 2]  # noise on the ideal position is negligible in the offset term
    shifted[:, 2] = u_id + c_true[0] + c_true[1] * (u_id - K[0, 2]) / K[0, 0]
    fixed = np.zeros(len(T0), bool)
    fixed[0] = True
    res = solve_stereo_window(T0, fixed, X0, cam, pt, shifted, K, B, c_sigma=np.array([5.0, 5.0]),
                              config=PLAIN)
    sd = np.sqrt(np.diag(res.covariance)[-2:])
    assert np.all(np.abs(res.c - c_true) < 3 * sd), (res.c, sd)
    assert np.all(sd < 0.2)
    naive = solve_stereo_window(T0, fixed, X0, cam, pt, shifted, K, B, config=PLAIN)

    def end_error(r):
        return np.linalg.norm(r.T_w_c[-1][:3, 3] - T[-1][:3, 3])

    assert end_error(res) < 0.02 and end_error(naive) > 0.1, (end_error(res), end_error(naive))
    # correct_right_x inverts the model
    np.testing.assert_allclose(correct_right_x(shifted[:, 2], c_true, K), u_id, atol=1e-9)


def test_rig_roll_term_is_recovered_and_removes_its_bias():
    """u_right shifted by c0 + c1 x_r + c2 (v - cy) / fy (c2: a roll of the right camera): the
    3-term offset is estimated within 3 sigma and the poses come out right; the 2-term model
    cannot absorb c2: its residuals stay larger and its poses further off. correct_right_x inverts the 3-term model (and
    needs the rows for it)."""
    T, _, T0, X0, cam, pt, obs = window_problem(2)
    c_true = np.array([1.2, 0.8, 3.0])
    shifted = obs.copy()
    u_id = obs[:, 2]
    shifted[:, 2] = (u_id + c_true[0] + c_true[1] * (u_id - K[0, 2]) / K[0, 0]
                     + c_true[2] * (obs[:, 1] - K[1, 2]) / K[1, 1])
    fixed = np.zeros(len(T0), bool)
    fixed[0] = True
    res = solve_stereo_window(T0, fixed, X0, cam, pt, shifted, K, B, c0=np.zeros(3),
                              c_sigma=np.full(3, 5.0), config=PLAIN)
    sd = np.sqrt(np.diag(res.covariance)[-3:])
    assert res.c.shape == (3,) and np.all(np.abs(res.c - c_true) < 3 * sd), (res.c, sd)
    two = solve_stereo_window(T0, fixed, X0, cam, pt, shifted, K, B, c_sigma=np.full(2, 5.0),
                              config=PLAIN)

    def end_error(r):
        return np.linalg.norm(r.T_w_c[-1][:3, 3] - T[-1][:3, 3])

    print(f"end error 3 terms {end_error(res):.4f} m, 2 terms {end_error(two):.4f} m; fitted "
          f"variance {res.sigma2:.2f} against {two.sigma2:.2f}")
    assert end_error(res) < 0.02 and end_error(two) > 3 * end_error(res)
    np.testing.assert_allclose(correct_right_x(shifted[:, 2], c_true, K, obs[:, 1]), u_id,
                               atol=1e-9)
    with pytest.raises(ValueError, match="rows"):
        correct_right_x(shifted[:, 2], c_true, K)
    with pytest.raises(ValueError, match="2 or 3 terms"):
        solve_stereo_window(T0, fixed, X0, cam, pt, shifted, K, B, c0=np.zeros(4),
                            c_sigma=np.full(4, 5.0), config=PLAIN)


def test_window_rejects_points_that_move():
    """Points on an object moving 0.4 m per keyframe fit one frame pair but not the window:
    they are returned as rejected and leave the window; static points stay."""
    rng = np.random.default_rng(3)
    T = np.array([se3_exp([0, 0.0, 0, 0, 0, 1.5 * i]) for i in range(6)])
    X = np.c_[rng.uniform(-15, 15, 300), rng.uniform(-3, 1.6, 300), rng.uniform(6, 60, 300)]
    moving = np.zeros(300, bool)
    moving[:40] = True
    X[moving] = np.c_[rng.uniform(-3, 3, 40), rng.uniform(-1.5, 0.5, 40), rng.uniform(15, 25, 40)]
    win = KeyframeWindow(K, B, LocalBAConfig(window_keyframes=6, estimate_rig_offset=False))
    rejected: set[int] = set()
    for i in range(6):
        Xi = X.copy()
        Xi[moving, 0] += 0.4 * i  # the car drifts sideways
        o = project(T[i], Xi)
        vis = np.isfinite(o[:, 0])
        o[vis] += rng.normal(0, 0.3, (vis.sum(), 3))
        pose0 = T[i] @ se3_exp(rng.normal(0, 0.002, 6)) if i else T[0]
        win.add(i, pose0, np.flatnonzero(vis), o[vis])
        upd = win.optimise()
        if upd is not None:
            rejected |= set(upd.rejected.tolist())
    assert len(rejected & set(np.flatnonzero(moving))) >= 30
    assert len(rejected - set(np.flatnonzero(moving))) <= 5
    assert np.linalg.norm(upd.T_w_c[:3, 3] - T[5][:3, 3]) < 0.05


def test_bad_window_inputs_raise_clear_errors():
    _, _, T0, X0, cam, pt, obs = window_problem(4, n_kf=3, n_pts=50)
    fixed = np.array([True, False, False])
    with pytest.raises(ValueError, match="fixed"):
        solve_stereo_window(T0, np.zeros(3, bool), X0, cam, pt, obs, K, B)
    with pytest.raises(ValueError, match="X_w"):
        solve_stereo_window(T0, fixed, X0[:, :2], cam, pt, obs, K, B)
    bad = obs.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="u_left"):
        solve_stereo_window(T0, fixed, X0, cam, pt, bad, K, B)
    with pytest.raises(ValueError, match="twice"):
        solve_stereo_window(T0, fixed, X0, np.r_[cam, cam[:1]], np.r_[pt, pt[:1]],
                            np.r_[obs, obs[:1]], K, B)
    win = KeyframeWindow(K, B)
    with pytest.raises(ValueError, match="unique"):
        win.add(0, np.eye(4), np.array([1, 1]), np.zeros((2, 3)))
