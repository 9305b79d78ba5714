"""Monocular VO: essential matrix + recoverPose with a user-named scale, against known truth."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from conftest import shared_path
from test_stereo_vo import corridor_sequence, end_drift
from test_stereo_vo_kitti import load_kitti_snippet

from odometry.config import MonoVOConfig
from odometry.geometry import se3_exp, se3_inverse, se3_log, so3_log, transform_points
from odometry.mono import MonoOdometry, mono_covariance, refine_mono, sampson_residuals


@pytest.fixture(scope="module")
def corridor():
    return corridor_sequence()


def run_mono(vo: MonoOdometry, images, gt, scales=True):
    poses, steps = [np.eye(4)], []
    for i, img in enumerate(images):
        d = float(np.linalg.norm(gt[i][:3, 3] - gt[i - 1][:3, 3])) if i and scales else None
        s = vo.step(img, i, d)
        steps.append(s)
        if i:
            poses.append(poses[-1] @ s.T_prev_curr)
    return np.array(poses), steps


def direction_errors_deg(steps, gt):
    out = []
    for i in range(1, len(steps)):
        if not steps[i].ok:
            continue
        g = (se3_inverse(gt[i - 1]) @ gt[i])[:3, 3]
        t = steps[i].T_prev_curr[:3, 3]
        c = g @ t / np.linalg.norm(g) / np.linalg.norm(t)
        out.append(np.degrees(np.arccos(np.clip(c, -1, 1))))
    return np.array(out)


def gt_speed() -> MonoVOConfig:
    return MonoVOConfig(scale_source="gt_speed")


def test_mono_gt_speed_on_raycast_corridor(corridor):
    K, _, gt, lefts, _ = corridor
    est, steps = run_mono(MonoOdometry(K, gt_speed()), lefts, gt)
    assert all(s.ok for s in steps), [s.reason for s in steps if not s.ok]
    assert all(s.reason.startswith("scale: gt_speed") for s in steps[1:])
    t_err, r_err = end_drift(est, gt)
    assert r_err < 0.5 and t_err < 0.02, (t_err, r_err)
    assert np.median(direction_errors_deg(steps, gt)) < 1.0


def test_mono_unit_scale_leaves_scale_free(corridor):
    K, _, gt, lefts, _ = corridor
    _, steps = run_mono(MonoOdometry(K, MonoVOConfig(scale_source="unit")), lefts[:5], gt,
                        scales=True)  # given scales are ignored under "unit"
    for s in steps[1:]:
        assert s.ok and s.reason.startswith("scale: unit")
        t = s.T_prev_curr[:3, 3]
        assert abs(np.linalg.norm(t) - 1.0) < 1e-9
        u = s.T_prev_curr[:3, :3].T @ t  # translation direction in the body (tangent) frame
        var_along = u @ s.covariance[3:, 3:] @ u
        w = np.cross(u, [0.0, 1.0, 0.0])
        w /= np.linalg.norm(w)
        assert var_along > 1e5 * (w @ s.covariance[3:, 3:] @ w)
        assert var_along == pytest.approx(1e6, rel=0.05)  # (scale_sigma_rel 1e3 * |t| 1)^2


def test_mono_missing_scale_uses_previous_and_says_so(corridor):
    K, _, _, lefts, _ = corridor
    vo = MonoOdometry(K, gt_speed())
    vo.step(lefts[0], 0)
    s1 = vo.step(lefts[1], 1, 1.0)
    s2 = vo.step(lefts[2], 2, None)
    assert s1.reason == "scale: gt_speed"
    assert s2.ok and "previous" in s2.reason
    assert np.linalg.norm(s2.T_prev_curr[:3, 3]) == pytest.approx(1.0)


def test_mono_covariance_matches_monte_carlo_rotation():
    """Spread of E + recoverPose + Sampson refinement vs the predicted covariance."""
    K = np.array([[700.0, 0, 600], [0, 700.0, 180], [0, 0, 1]])
    T_true = se3_exp(np.array([0.01, 0.04, 0.0, 0.1, 0.0, 1.0]))  # T_prev_curr, |t| ~ 1 m
    rng = np.random.default_rng(7)
    errs, covs = [], []
    for k in range(80):
        X = np.c_[rng.uniform(-10, 10, 300), rng.uniform(-3, 2, 300), rng.uniform(4, 40, 300)]
        Y = transform_points(se3_inverse(T_true), X)
        p0 = X[:, :2] / X[:, 2:] * 700 + [600, 180] + rng.normal(0, 0.5, (300, 2))
        p1 = Y[:, :2] / Y[:, 2:] * 700 + [600, 180] + rng.normal(0, 0.5, (300, 2))
        cv2.setRNGSeed(k)
        E, mask = cv2.findEssentialMat(p0, p1, K, method=cv2.RANSAC, prob=0.999, threshold=1.5)
        _, R, t, mask = cv2.recoverPose(E, p0, p1, K, mask=mask)
        T_cp = np.eye(4)
        T_cp[:3, :3], T_cp[:3, 3] = R, t.ravel() * np.linalg.norm(T_true[:3, 3])
        inl = mask.ravel() > 0
        T = refine_mono(se3_inverse(T_cp), p0[inl], p1[inl], K)
        assert np.abs(sampson_residuals(T_true, p0, p1, K)).mean() < 1.0
        covs.append(mono_covariance(T, p0[inl], p1[inl], K, 0.01, 0.05))
        errs.append(se3_log(se3_inverse(T) @ T_true))
    errs = np.array(errs)
    robust_sd = 1.4826 * np.median(np.abs(errs - np.median(errs, axis=0)), axis=0)
    ratio = robust_sd / np.sqrt(np.diag(np.mean(covs, axis=0)))
    # Linearised two-view covariances are optimistic under the rotation/translation
    # (bas-relief) ambiguity; within a factor ~2 in sigma, and the scale axis (last) is
    # governed by the 1 % prior, far wider than the fixed-length estimate's spread.
    assert np.all((ratio[:5] > 0.5) & (ratio[:5] < 2.2)), ratio
    assert ratio[5] < 0.5, ratio


def test_mono_bad_frames_flagged_and_recovered(corridor):
    K, _, gt, lefts, _ = corridor
    images = list(lefts)
    nan_img = images[4].astype(np.float64)
    nan_img[0, 0] = np.nan
    bad = {2: np.zeros_like(images[2]), 4: nan_img, 6: np.full_like(images[6], 77),
           8: images[8][:, :300]}
    for i, img in bad.items():
        images[i] = img
    est, steps = run_mono(MonoOdometry(K, gt_speed()), images, gt)
    for i in bad:
        assert not steps[i].ok and steps[i].reason, i
        assert steps[i + 1].ok and "recovered" in steps[i + 1].reason, steps[i + 1].reason
    good = [i for i in range(len(steps)) if i not in bad]
    _, r_err = end_drift(est[good], gt[good])
    assert r_err < 0.5


@pytest.mark.parametrize("name", ["seq1", "seq2"])
def test_mono_kitti_with_gt_speed(name):
    K, _, gt, lefts, _ = load_kitti_snippet(name)
    est, steps = run_mono(MonoOdometry(K, gt_speed()), lefts, gt)
    assert all(s.ok for s in steps)
    rot = se3_inverse(gt[-1]) @ est[-1]
    assert np.degrees(np.linalg.norm(so3_log(rot[:3, :3]))) <= 2.0
    dirs = direction_errors_deg(steps, gt)
    assert np.median(dirs) <= 2.0 and dirs.max() <= 10.0, dirs
    t_err, _ = end_drift(est, gt)
    assert t_err <= 0.03


# -- "free" scale: no ground truth needed ----------------------------------------------------

FREE_FRAMES = [0, 1, 2, 3, 5, 7, 8, 9, 11, 13, 14, 15, 17, 19]
"""Corridor frames with gaps: the true step is 1 m or 2 m, so a fixed step length is wrong."""


def _step_ratios(est: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Estimated / true length of every step."""
    e = np.linalg.norm(np.diff(est[:, :3, 3], axis=0), axis=1)
    g = np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1)
    return e / g


def test_mono_free_scale_follows_the_speed(corridor):
    """With no scale given, "free" keeps the first step's unit: steps of 2 m come out twice as
    long as steps of 1 m (within the slow scale drift), where "unit" makes them all 1."""
    K, _, gt, lefts, _ = corridor
    images, truth = [lefts[i] for i in FREE_FRAMES], gt[FREE_FRAMES]
    est, steps = run_mono(MonoOdometry(K, MonoVOConfig(scale_source="free")), images, truth,
                          scales=False)
    assert all(s.ok for s in steps), [s.reason for s in steps if not s.ok]
    assert steps[1].reason == "scale: free (first step = 1 unit)"
    assert abs(np.linalg.norm(steps[1].T_prev_curr[:3, 3]) - 1.0) < 1e-9
    assert all(s.reason.startswith("scale: free (") for s in steps[2:]), [s.reason for s in steps]
    ratios = _step_ratios(est, truth)  # first true step is 1 m: ratio = scale factor
    assert ratios.min() >= 0.9 and ratios.max() <= 1.3, ratios
    unit, _ = run_mono(MonoOdometry(K, MonoVOConfig(scale_source="unit")), images, truth,
                       scales=False)
    unit_ratios = _step_ratios(unit, truth)
    assert unit_ratios.max() / unit_ratios.min() > 1.9  # the check above can fail


def test_mono_free_scale_on_kitti_seq1():
    """Real images: after one similarity transform (the unknown scale) the free-scale
    trajectory is within 1.5 % of the path length, and the scale drifts < 30 % in 50 frames."""
    from slam.metrics import ate

    K, _, gt, lefts, _ = load_kitti_snippet("seq1")
    est, steps = run_mono(MonoOdometry(K, MonoVOConfig(scale_source="free")), lefts, gt,
                          scales=False)
    assert all(s.ok for s in steps)
    ratios = _step_ratios(est, gt)
    assert ratios.max() / ratios.min() < 1.3, ratios
    length = np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum()
    assert ate(est, gt, align="sim3").rmse <= 0.015 * length


def test_mono_source_without_ground_truth_uses_free_scale(tmp_path):
    """The pipeline's default ("auto") picks "free" without GT poses and "gt_speed" with
    them; an explicit "gt_speed" without GT names the setting and the way out."""
    from slam.config import MonoRunConfig
    from slam.datasets.factory import load_sequence
    from slam.odometry_sources import MonoSource

    seq_dir = shared_path("kitti_stereo_snippets", "seq1")
    no_gt = load_sequence("folder", seq_dir / "image_l")
    src = MonoSource(no_gt, MonoRunConfig())
    assert src.config.scale_source == "free" and src.scale.startswith("free")
    assert src.step(no_gt[0]).reason == "first frame"
    assert src.step(no_gt[1]).reason == "scale: free (first step = 1 unit)"
    with_gt = load_sequence("kitti", seq_dir)
    assert MonoSource(with_gt, MonoRunConfig()).config.scale_source == "gt_speed"
    with pytest.raises(ValueError, match="scale_source 'gt_speed' needs ground-truth.*'free'"):
        MonoSource(no_gt, MonoRunConfig(scale_source="gt_speed"))
    with pytest.raises(ValueError, match="'external'"):
        MonoSource(no_gt, MonoRunConfig(scale_source="external"))


def test_mono_lost_reference_reinitialises_on_the_failed_frame():
    """The stereo VO's case (test_stereo_vo.py, a 60 deg turn that takes every tracked
    feature out of view) for the mono VO: only the turned frame is flagged, the next one is
    tracked from it and is on the truth, and a checkpoint taken between the two resumes
    exactly. (The steps after it face a plane, which the essential matrix resolves less well:
    only their status is asserted.)"""
    from test_stereo_vo import _turn_at_frame_10

    K, _, gt, lefts, _ = _turn_at_frame_10()
    vo, steps = MonoOdometry(K, gt_speed()), []
    for i, img in enumerate(lefts):
        steps.append(vo.step(img, i, float(np.linalg.norm(gt[i][:3, 3] - gt[i - 1][:3, 3]))
                             if i else None))
        if i == 10:
            state = vo.state_dict()
    assert [i for i, s in enumerate(steps) if not s.ok] == [10], [s.reason for s in steps]
    assert steps[11].reason.endswith("tracking lost: re-initialised on frame 10, tracked "
                                     "from there")
    err = se3_inverse(se3_inverse(gt[10]) @ gt[11]) @ steps[11].T_prev_curr
    assert np.linalg.norm(err[:3, 3]) < 0.01 and np.degrees(
        np.linalg.norm(so3_log(err[:3, :3]))) < 0.1, err
    resumed = MonoOdometry(K, gt_speed())
    resumed.load_state_dict(state)
    again = resumed.step(lefts[11], 11, float(np.linalg.norm(gt[11][:3, 3] - gt[10][:3, 3])))
    assert again.reason == steps[11].reason
    np.testing.assert_array_equal(again.T_prev_curr, steps[11].T_prev_curr)


@pytest.mark.parametrize("source", ["free", "gt_speed"])
def test_mono_stopped_camera_stays_put(source):
    """KITTI seq1 frames 0-10, then the camera stops: frame 10 twenty times more with sensor
    noise. No parallax, so each step is flagged; the guess used to go on at the last speed
    and turn rate (free scale: 20 units and 2.8 deg over the stop) and, after 5 such
    frames, dropped the reference. Now it stays put and keeps the reference, and tracking
    goes on when the camera moves again (frame 11)."""
    K, _, gt, lefts, _ = load_kitti_snippet("seq1")
    rng = np.random.default_rng(0)
    stop = [np.clip(lefts[10] + rng.normal(0, 1, lefts[10].shape), 0, 255).astype(np.uint8)
            for _ in range(20)]
    frames = [*lefts[:11], *stop, lefts[11]]
    vo = MonoOdometry(K, MonoVOConfig(scale_source=source))
    poses = [np.eye(4)]
    steps = []
    for i, img in enumerate(frames):
        k = min(i, 10) if i < 31 else 11  # the true frame shown
        speed = None if i == 0 else (0.0 if 10 < i < 31 else
                                     float(np.linalg.norm(gt[k, :3, 3] - gt[k - 1, :3, 3])))
        steps.append(vo.step(img, i, scale=speed))
        if i:
            poses.append(poses[-1] @ steps[-1].T_prev_curr)
    assert not any(s.ok for s in steps[11:31]) and steps[31].ok
    moved = se3_inverse(poses[10]) @ poses[30]
    assert np.linalg.norm(moved[:3, 3]) < 1e-9
    assert np.degrees(np.linalg.norm(so3_log(moved[:3, :3]))) < 1e-9
    assert "recovered" not in steps[31].reason  # the reference was kept through the stop
