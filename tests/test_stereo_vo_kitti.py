"""Stereo VO on the real KITTI snippets against their official ground truth: raw drift, the
rig offset (with its roll term), segment errors, metric geometry, a stopped camera and the
reported covariance."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from conftest import shared_path
from test_stereo_vo import end_drift, normalised_spread, run_stereo

from odometry.config import OFFSET_VO, StereoVOConfig
from odometry.geometry import se3_inverse
from odometry.stereo import StereoOdometry


def load_kitti_snippet(name: str):
    """(K, baseline, gt poses, lefts, rights) via the project's KITTI loader."""
    from slam.datasets.factory import load_sequence

    seq = load_sequence("kitti", shared_path("kitti_stereo_snippets", name))
    frames = list(seq)
    return (seq.calibration.K, seq.calibration.baseline_m, seq.gt_poses,
            [f.left for f in frames], [f.right for f in frames])


def _kitti_runs(config: StereoVOConfig | None) -> dict:
    out = {}
    for name in ("seq1", "seq2"):
        K, b, gt, lefts, rights = load_kitti_snippet(name)
        vo = StereoOdometry(K, b, config)
        est, steps = run_stereo(vo, lefts, rights)
        out[name] = (gt, est, steps, vo.rig_offset)
    return out


@pytest.fixture(scope="module")
def default_runs():
    """The default VO (rig offset `auto`, with the roll term)."""
    return _kitti_runs(None)


@pytest.fixture(scope="module")
def kitti_runs():
    """The VO with the online right-image offset (OFFSET_VO, for rigs that have one)."""
    return _kitti_runs(StereoVOConfig.model_validate(OFFSET_VO))


def test_kitti_default_vo_raw_drift(default_runs):
    """The default VO (window BA, rig offset `auto`: measured from the 4th keyframe, estimated
    once the probes show one, at once on seq2's 0.46 px, after 3 windows on seq1's 0.15 px,
    with the roll term c2; output `auto`: latest from then on) against the VO that never
    estimates it: seq1 (06) 0.83 % against 1.27 %, seq2 (01) 1.34 % against 8.25 % (KITTI 01's
    rectification offset, about 1 px, stretches its far points). Rotation <= 1 deg. The issue's
    1.5 % for seq2: `test_kitti_seq2_raw_drift_meets_the_issue_target`."""
    runs = default_runs
    never = _kitti_runs(StereoVOConfig(local_ba={"estimate_rig_offset": False}))
    for name, bound, bound_never in (("seq1", 0.010, 0.0135), ("seq2", 0.025, 0.09)):
        gt, est, steps, c = runs[name]
        assert all(s.ok for s in steps), name
        t_err, r_err = end_drift(est, gt)
        t_never = end_drift(never[name][1], gt)[0]
        print(f"default VO {name}: {100 * t_err:.2f} % {r_err:.2f} deg, offset {c}; "
              f"never estimated: {100 * t_never:.2f} %")
        assert t_err <= bound and r_err <= 1.0, (name, t_err, r_err)
        assert t_never <= bound_never and np.all(never[name][3] == 0.0)
        assert t_err < t_never
    assert 0.5 < runs["seq2"][3][0] < 1.6  # the offset the true motion asks for is about 1 px
    # the roll term has the sign and size of the right image's row tilt, measured apart from
    # the BA (v_right - v_left = ... - 1.33 xn px on seq2, - 0.80 xn on seq1: docs/RESULTS.md)
    assert 0.4 < runs["seq2"][3][2] < 1.6 and 0.2 < runs["seq1"][3][2] < 1.2


def segment_errors(est: np.ndarray, gt: np.ndarray, lengths=(10.0, 20.0, 30.0, 40.0)):
    """KITTI devkit segment errors over the short lengths a 50-frame snippet holds."""
    from slam.metrics import kitti_segment_errors

    return kitti_segment_errors(est, se3_inverse(gt[0])[None] @ gt, lengths=lengths, step=1)


def test_kitti_seq1_raw_drift_within_target(kitti_runs):
    """KITTI 06, frames 0-50, OFFSET_VO: raw (unscaled) end-point drift <= 1.0 % (was 1.35 %
    before the window BA), rotation <= 1.1 deg (0.87 deg before; the truth's heading is good to
    ~0.1 deg)."""
    gt, est, steps, c = kitti_runs["seq1"]
    assert all(s.ok for s in steps)
    t_err, r_err = end_drift(est, gt)
    seg = segment_errors(est, gt)
    print(f"seq1 end drift {100 * t_err:.2f} % {r_err:.2f} deg; segments t_rel "
          f"{seg.t_rel_percent:.2f} % r_rel {seg.r_rel_deg_per_100m:.2f} deg/100m; offset {c}")
    assert t_err <= 0.010 and r_err <= 1.1, (t_err, r_err)


def test_kitti_seq2_raw_drift(kitti_runs):
    """KITTI 01 (highway), frames 0-50, OFFSET_VO, against the official poses, unscaled
    (12.9 % end drift before the window BA). The stereo disparities disagree with the true motion by an offset of
    about 1 px in the right image (a fit with the true motion: 1.1 px + 1.5 px per unit of
    normalised x), which stretches far points most; the window BA estimates that offset
    online. With the PnP consensus polished by LM (OpenCV's EPnP re-fit lost frames 23-24 and
    gave bad poses elsewhere, see `odometry.pnp.pnp_ransac`) and the offset's roll term the raw
    drift is 1.47 % (2.15 % with the 2-term offset), asserted at <= 2.0 %. Rotation stays within
    1 deg. (The issue's 1.5 % is asserted on the default VO.)"""
    gt, est, steps, c = kitti_runs["seq2"]
    assert all(s.ok for s in steps), [(s.index, s.reason) for s in steps if not s.ok]
    t_err, r_err = end_drift(est, gt)
    seg = segment_errors(est, gt)
    print(f"seq2 end drift {100 * t_err:.2f} % {r_err:.2f} deg; segments t_rel "
          f"{seg.t_rel_percent:.2f} % r_rel {seg.r_rel_deg_per_100m:.2f} deg/100m; offset {c}")
    assert t_err <= 0.020 and r_err <= 1.0, (t_err, r_err)
    assert 0.5 < c[0] < 1.6, c  # the offset the true motion asks for is about 1 px


def test_kitti_seq2_raw_drift_meets_the_issue_target(default_runs):
    """The issue's target for KITTI 01 frames 0-50, default VO: <= 1.5 %, <= 1 deg (1.34 %).
    Without the offset's roll term (the 2-term offset of before) it is missed: 2.18 %."""
    gt, est, _steps, _c = default_runs["seq2"]
    t_err, r_err = end_drift(est, gt)
    assert t_err <= 0.015 and r_err <= 1.0, (t_err, r_err)
    two = _kitti_runs(StereoVOConfig(local_ba={"estimate_rig_roll": False}))["seq2"]
    t_two = end_drift(two[1], gt)[0]
    print(f"seq2 end drift {100 * t_err:.2f} % with the roll term, {100 * t_two:.2f} % without")
    assert t_two > 0.015 and len(two[3]) == 2


def test_kitti_seq2_stopped_camera_gives_zero_motion_and_recovers():
    """One pair repeated 10x (a stopped camera): zero motion, flagged as duplicates; the first
    moving frame after it is tracked from the last good frame and the trajectory goes on as
    without the stop (OFFSET_VO, whose seq2 drift without a stop is 1.47 %)."""
    K, b, gt, lefts, rights = load_kitti_snippet("seq2")
    idx = list(range(21)) + [20] * 10 + list(range(21, 51))
    vo = StereoOdometry(K, b, StereoVOConfig.model_validate(OFFSET_VO))
    est, steps = run_stereo(vo, [lefts[i] for i in idx],
                            [rights[i] for i in idx])
    assert all(s.ok for s in steps), [s.reason for s in steps if not s.ok]
    for s in steps[21:31]:
        assert "duplicate" in s.reason and np.allclose(s.T_prev_curr, np.eye(4))
        assert np.trace(s.covariance) < 1e-4
    first = np.linalg.norm(steps[31].T_prev_curr[:3, 3])
    true = np.linalg.norm((se3_inverse(gt[20]) @ gt[21])[:3, 3])
    assert abs(first - true) < 0.1 * true, (first, true)
    keep = [0] + [j for j in range(1, len(idx)) if idx[j] != idx[j - 1]]
    t_err, _ = end_drift(est[keep], gt)
    assert t_err <= 0.025, t_err


def camera_height_above_road(left: np.ndarray, right: np.ndarray, K: np.ndarray,
                             baseline: float) -> float:
    """Height (m) of the left camera above the road plane: SGBM disparity of the road patch in
    front of the car, back-projected with K and the baseline, RANSAC plane (5 cm band)."""
    sgbm = cv2.StereoSGBM_create(0, 128, 5, P1=200, P2=800, uniquenessRatio=10)
    disp = sgbm.compute(left, right).astype(np.float64) / 16.0
    h, w = left.shape
    v, u = np.mgrid[int(0.8 * h):h, int(0.35 * w):int(0.65 * w)]
    d = disp[v, u]
    ok = d > 5.0
    z = K[0, 0] * baseline / d[ok]
    X = np.c_[(u[ok] - K[0, 2]) * z / K[0, 0], (v[ok] - K[1, 2]) * z / K[1, 1], z]
    rng = np.random.default_rng(0)
    best = (0, 0.0)
    for _ in range(300):
        a, b, c = X[rng.choice(len(X), 3, replace=False)]
        n = np.cross(b - a, c - a)
        if np.linalg.norm(n) < 1e-9:
            continue
        n /= np.linalg.norm(n)
        support = int((np.abs((X - a) @ n) < 0.05).sum())
        if support > best[0]:
            best = (support, abs(a @ n))
    return best[1]


@pytest.mark.parametrize("name", ["seq1", "seq2"])
def test_kitti_snippet_stereo_geometry_is_metric(name):
    """Both snippets' images and calib.txt give the KITTI rig's camera height, 1.65 m above
    the road (Geiger et al., IJRR 2013): near road points (disparity 25-75 px) are metric. A
    right-image offset of about 1 px (seq2) barely moves them; it stretches far points."""
    K, b, _, lefts, rights = load_kitti_snippet(name)
    heights = [camera_height_above_road(lefts[i], rights[i], K, b) for i in range(0, 51, 10)]
    print(f"{name} camera height above the road: median {np.median(heights):.3f} m")
    assert abs(np.median(heights) - 1.65) < 0.05, heights


def test_kitti_covariance_is_calibrated_against_ground_truth(kitti_runs):
    """seq2 (held out: the floors came from seq1): per-step errors normalised by the reported
    sigma have a median spread of order one over the six axes, and no axis is over-confident
    by more than a factor 4 in sigma (the forward axis is the worst: the offset estimate's
    window-to-window changes move the newest keyframe along the track)."""
    gt, _, steps, _ = kitti_runs["seq2"]
    spread = normalised_spread(steps, gt)
    print(f"seq2 normalised per-step error spread (rx ry rz tx ty tz): {spread.round(2)}")
    assert 0.3 < np.median(spread) < 2.0, spread
    assert spread.max() < 4.0, spread
