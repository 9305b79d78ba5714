"""Stereo VO and its geometry against known truth: Monte Carlo covariances, a ray-cast
corridor with exact poses, KITTI snippets with ground truth, the synthetic world, bad input."""

from __future__ import annotations

import logging

import cv2
import numpy as np
import pytest
from conftest import shared_path

from odometry.config import OFFSET_VO, StereoVOConfig
from odometry.geometry import (
    se3_exp,
    se3_inverse,
    se3_log,
    so3_log,
)
from odometry.stereo import StereoOdometry
from slam.datasets.synthetic.rig_offset import offset_right_images

# -- a tiny ray-cast world: textured ground, two walls, far wall; exact poses ---------------

PLANES = [  # (normal, offset, texture axes) in the world frame, n . X = d, y down
    (np.array([0.0, 1.0, 0.0]), 1.6, (0, 2)),
    (np.array([1.0, 0.0, 0.0]), -4.0, (2, 1)),
    (np.array([1.0, 0.0, 0.0]), 4.0, (2, 1)),
    (np.array([0.0, 0.0, 1.0]), 80.0, (0, 1)),
]


def _texture(seed: int, size: int = 1024) -> np.ndarray:
    rng = np.random.default_rng(seed)
    tex = np.zeros((size, size), np.float32)
    for s in (2, 4, 8, 16, 32):
        noise = rng.normal(0, 1, (size // s, size // s)).astype(np.float32)
        tex += cv2.resize(noise, (size, size), interpolation=cv2.INTER_CUBIC) * s**0.5
    return ((tex - tex.min()) / np.ptp(tex) * 220 + 20).astype(np.float32)


def render(T_w_c: np.ndarray, K: np.ndarray, w: int, h: int, tex: np.ndarray) -> np.ndarray:
    """Grey image of the corridor seen by a camera at T_w_c (nearest plane per pixel)."""
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    dw, o = rays @ T_w_c[:3, :3].T, T_w_c[:3, 3]
    best = np.full((h, w), np.inf)
    mx, my = np.zeros((h, w), np.float32), np.zeros((h, w), np.float32)
    for k, (n, d, (ia, ib)) in enumerate(PLANES):
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = (d - o @ n) / (dw @ n)
        hit = (lam > 0.1) & (lam < best)
        P = o + dw * np.where(hit, lam, 0.0)[..., None]
        best = np.where(hit, lam, best)
        mx = np.where(hit, (P[..., ia] * 60.0 + 300 * k) % tex.shape[1], mx).astype(np.float32)
        my = np.where(hit, (P[..., ib] * 60.0) % tex.shape[0], my).astype(np.float32)
    img = cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    return np.clip(img, 0, 255).astype(np.uint8)


def corridor_sequence(n: int = 20, w: int = 640, h: int = 192, seed: int = 0):
    """(K, baseline, gt poses T_w_c, lefts, rights): a weaving drive at 1 m per frame."""
    K = np.array([[370.0, 0.0, w / 2], [0.0, 370.0, h / 2], [0.0, 0.0, 1.0]])
    baseline, tex = 0.54, _texture(seed)
    poses, lefts, rights = [], [], []
    for i in range(n):
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(np.array([0.0, 0.05 * np.sin(i / 6.0), 0.0]))[0]
        T[:3, 3] = [0.6 * np.sin(i / 8.0), 0.0, 1.0 * i]
        T_right = T @ se3_exp(np.r_[0, 0, 0, baseline, 0, 0])
        poses.append(T)
        lefts.append(render(T, K, w, h, tex))
        rights.append(render(T_right, K, w, h, tex))
    return K, baseline, np.array(poses), lefts, rights


@pytest.fixture(scope="module")
def corridor():
    return corridor_sequence()


def run_stereo(vo: StereoOdometry, lefts, rights):
    """Chain the steps into camera-to-world poses (world = first camera)."""
    poses, steps = [np.eye(4)], []
    for i, (left, right) in enumerate(zip(lefts, rights)):
        s = vo.step(left, right, i)
        steps.append(s)
        if i:
            poses.append(poses[-1] @ s.T_prev_curr)
    return np.array(poses), steps


def end_drift(est: np.ndarray, gt: np.ndarray) -> tuple[float, float]:
    """(end-point translation error / path length, end rotation error in degrees)."""
    gt = se3_inverse(gt[0])[None] @ gt
    length = np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum()
    err = se3_inverse(gt[-1]) @ est[-1]
    t_err = np.linalg.norm(est[-1][:3, 3] - gt[-1][:3, 3]) / length
    return float(t_err), float(np.degrees(np.linalg.norm(so3_log(err[:3, :3]))))


# -- stereo VO on exact synthetic truth --------------------------------------------------------


def test_stereo_vo_on_raycast_corridor(corridor):
    K, b, gt, lefts, rights = corridor
    vo = StereoOdometry(K, b)
    est, steps = run_stereo(vo, lefts, rights)
    assert steps[0].ok and np.allclose(steps[0].T_prev_curr, np.eye(4))
    assert all(s.ok for s in steps), [s.reason for s in steps if not s.ok]
    t_err, r_err = end_drift(est, gt)
    assert t_err < 0.01 and r_err < 0.5, (t_err, r_err)
    for s in steps[1:]:
        assert s.covariance.shape == (6, 6)
        assert np.all(np.linalg.eigvalsh(s.covariance) > 0)
        assert s.n_inliers >= 30 and s.rmse_px < 1.0


def test_stereo_covariance_grows_with_image_noise(corridor):
    """Front end: the two-view covariance follows the fitted sigma^2. With the window BA the
    keyframe steps' covariance grows too, less than sigma^2: its robust fit drops the worst
    observations. (The per-metre floors for unmodelled errors are off: they see no noise.)"""
    K, b, _, lefts, rights = corridor
    rng = np.random.default_rng(6)

    def noisy(img):
        return np.clip(img + rng.normal(0, 12, img.shape), 0, 255).astype(np.uint8)

    dirty_l, dirty_r = [noisy(x) for x in lefts[:6]], [noisy(x) for x in rights[:6]]
    for ba, factor in ((False, 0.8), (True, 0.4)):
        cfg = StereoVOConfig(step_rot_sigma_rad_per_m=0.0, step_trans_sigma_rel=0.0,
                             local_ba={"enabled": ba})
        clean = run_stereo(StereoOdometry(K, b, cfg), lefts[:6], rights[:6])[1]
        dirty = run_stereo(StereoOdometry(K, b, cfg), dirty_l, dirty_r)[1]
        tr_clean = np.mean([np.trace(s.covariance) for s in clean[1:]])
        tr_dirty = np.mean([np.trace(s.covariance) for s in dirty[1:]])
        rmse_clean = np.mean([s.rmse_px for s in clean[1:]])
        rmse_dirty = np.mean([s.rmse_px for s in dirty[1:]])
        assert all(s.ok for s in dirty)
        assert rmse_dirty > 1.3 * rmse_clean, (rmse_clean, rmse_dirty)
        assert tr_dirty > 1.2 * tr_clean, (ba, tr_clean, tr_dirty)
        # variance follows the fitted sigma^2 (fewer inliers on noisy frames push it up too)
        need = factor * (rmse_dirty / rmse_clean) ** 2 * tr_clean
        assert tr_dirty > need, (ba, tr_clean, tr_dirty, need)


def test_bad_frames_are_flagged_and_the_run_recovers(corridor, caplog):
    K, b, gt, lefts, rights = corridor
    lefts, rights = list(lefts), list(rights)
    nan_img = lefts[6].astype(np.float32)
    nan_img[50:60, 100:200] = np.nan
    bad = {
        3: (np.zeros_like(lefts[3]), rights[3], "no texture"),
        5: (np.full_like(lefts[5], 128), rights[5], "no texture"),
        7: (nan_img, rights[7], "non-finite"),
        9: (lefts[9][:100], rights[9], "wrong shape"),
        11: (lefts[11], rights[11][:, :, None].repeat(3, axis=2), "wrong shape"),
    }
    for i, (left, right, _) in bad.items():
        lefts[i], rights[i] = left, right
    vo = StereoOdometry(K, b)
    with caplog.at_level(logging.WARNING, logger="odometry.stereo"):
        est, steps = run_stereo(vo, lefts, rights)
    for i, (_, _, why) in bad.items():
        assert not steps[i].ok and why in steps[i].reason, (i, steps[i].reason)
        assert np.trace(steps[i].covariance) > 100 * np.trace(steps[i - 1].covariance)
        assert steps[i + 1].ok and "recovered" in steps[i + 1].reason
    assert len([r for r in caplog.records if r.levelno == logging.WARNING]) >= len(bad)
    # Bridging the bad frames keeps the chained trajectory on the truth.
    good = [i for i in range(len(steps)) if i not in bad]
    t_err, r_err = end_drift(est[good], gt[good])
    assert t_err < 0.01 and r_err < 0.5, (t_err, r_err)


def test_repeated_frames_give_zero_motion_then_tracking_goes_on(corridor):
    """A pair repeated 10x (stopped camera, duplicated frames), then a black and a
    textureless frame: the repeats are flagged as duplicates with exactly zero motion, the
    bad ones fail, and the first moving frame is tracked again (steps of the true length)."""
    K, b, gt, lefts, rights = corridor
    seq = list(range(9)) + [8] * 10 + list(range(9, 20))
    L, R = [lefts[i] for i in seq], [rights[i] for i in seq]
    L[24], L[25] = np.zeros_like(L[24]), np.full_like(L[25], 90)
    est, steps = run_stereo(StereoOdometry(K, b), L, R)
    for s in steps[9:19]:
        assert s.ok and "duplicate" in s.reason and np.allclose(s.T_prev_curr, np.eye(4))
    assert not steps[24].ok and not steps[25].ok and "no texture" in steps[25].reason
    assert steps[19].ok and steps[19].reason == ""
    assert abs(np.linalg.norm(steps[19].T_prev_curr[:3, 3]) - 1.0) < 0.05
    assert steps[26].ok and "recovered" in steps[26].reason
    good = [j for j in range(len(seq)) if j not in (24, 25) and (j < 9 or j > 18)]
    t_err, r_err = end_drift(est[good], gt[[seq[j] for j in good]])
    assert t_err < 0.01 and r_err < 0.5, (t_err, r_err)


def test_first_frame_bad_then_good_starts_cleanly(corridor):
    K, b, _, lefts, rights = corridor
    vo = StereoOdometry(K, b)
    s0 = vo.step(np.zeros((10, 10), np.uint8), rights[0], 0)
    assert not s0.ok and np.allclose(s0.T_prev_curr, np.eye(4))
    s1 = vo.step(lefts[0], rights[0], 1)
    s2 = vo.step(lefts[1], rights[1], 2)
    assert s1.ok and s2.ok
    assert abs(np.linalg.norm(s2.T_prev_curr[:3, 3]) - 1.0) < 0.05


def test_rejects_bad_construction_arguments():
    with pytest.raises(ValueError, match="baseline"):
        StereoOdometry(np.eye(3), 0.0)
    with pytest.raises(ValueError, match="K"):
        StereoOdometry(np.eye(4), 0.5)


# -- real data: KITTI snippets -----------------------------------------------------------------
# Selection (honest evaluation): the window BA, keyframe rule, rig-offset prior, iterations and
# the covariance scales were chosen on the seed-1 (and seed-2/3) synthetic worlds, with and
# without an injected rig offset; the per-metre covariance floors on KITTI seq1 (sequence 06).
# seq2 (sequence 01) and the seed-0 world chose nothing; seq1's drift test checks data that
# chose only the covariance floors.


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
def kitti_runs():
    """The VO with the online right-image offset (OFFSET_VO, for rigs that have one)."""
    return _kitti_runs(StereoVOConfig.model_validate(OFFSET_VO))


def test_kitti_default_vo_raw_drift():
    """The default VO (window BA, rig offset `auto`: measured from the 4th keyframe, estimated
    once the probes show one, at once on seq2's 0.46 px, after 3 windows on seq1's 0.15 px,
    with the roll term c2; output `auto`: latest from then on) against the VO that never
    estimates it: seq1 (06) 0.83 % against 1.27 %, seq2 (01) 1.34 % against 8.25 % (KITTI 01's
    rectification offset, about 1 px, stretches its far points). Rotation <= 1 deg. The issue's
    1.5 % for seq2: `test_kitti_seq2_raw_drift_meets_the_issue_target`."""
    runs = _kitti_runs(None)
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


def test_auto_output_is_relative_until_the_offset_is_estimated_then_latest():
    """output auto: on the clean corridor (offset never estimated) relative's poses bit for
    bit; on the shifted corridor relative's steps before the keyframe that starts the offset
    estimate and latest's from it on (the output mode only changes what is reported)."""
    K, b, _gt, lefts, rights = corridor_sequence(n=30)

    def steps(output, images):
        vo = StereoOdometry(K, b, StereoVOConfig(output=output))
        out, start = [], None
        for i, (left, right) in enumerate(zip(lefts, images, strict=True)):
            out.append(vo.step(left, right, i).T_prev_curr)
            if start is None and vo.window.offset_status == "estimating":
                start = i
        return np.array(out), start

    auto, start = steps("auto", rights)
    assert start is None and np.array_equal(auto, steps("relative", rights)[0])
    shifted = offset_right_images(rights, K)
    auto, start = steps("auto", shifted)
    relative, latest = steps("relative", shifted)[0], steps("latest", shifted)[0]
    assert start is not None and 3 <= start < len(lefts) - 5
    assert np.array_equal(auto[:start], relative[:start])
    np.testing.assert_allclose(auto[start:], latest[start:], atol=1e-9)  # up to rounding
    assert not np.allclose(auto[start:], relative[start:])


def test_auto_rig_offset_leaves_an_offset_free_rig_alone_and_finds_an_injected_one():
    """auto on the offset-free corridor: the probe window(s), then off, poses identical to never
    estimating; on right images shifted as by c = (1, 1) px it starts estimating and the
    drift falls to the clean level (the OFFSET_VO test below)."""
    K, b, gt, lefts, rights = corridor_sequence(n=30)
    auto = StereoOdometry(K, b)
    est_auto, _ = run_stereo(auto, lefts, rights)
    est_never, _ = run_stereo(
        StereoOdometry(K, b, StereoVOConfig(local_ba={"estimate_rig_offset": False})), lefts,
        rights)
    probes = StereoVOConfig().local_ba.rig_offset_probe_windows
    assert auto.window.probe_windows == probes and auto.window.offset_status == "off"
    assert np.array_equal(est_auto, est_never) and np.all(auto.rig_offset == 0.0)
    shifted = offset_right_images(rights, K)
    auto = StereoOdometry(K, b)
    est, _ = run_stereo(auto, lefts, shifted)
    assert auto.window.offset_status == "estimating"
    est_never, _ = run_stereo(
        StereoOdometry(K, b, StereoVOConfig(local_ba={"estimate_rig_offset": False})), lefts,
        shifted)
    t_auto, t_never = end_drift(est, gt)[0], end_drift(est_never, gt)[0]
    print(f"shifted corridor: auto {auto.rig_offset} {100 * t_auto:.2f} %, never "
          f"{100 * t_never:.2f} %")
    np.testing.assert_allclose(auto.rig_offset, [1.0, 1.0, 0.0], atol=0.25)
    # 30 frames: the frames before the decision keep the stretch (OFFSET_VO: 0.08 %)
    assert t_auto < 0.7 * t_never and t_never > 0.02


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


def test_kitti_seq2_raw_drift_meets_the_issue_target():
    """The issue's target for KITTI 01 frames 0-50, default VO: <= 1.5 %, <= 1 deg (1.34 %).
    Without the offset's roll term (the 2-term offset of before) it is missed: 2.18 %."""
    gt, est, _steps, _c = _kitti_runs(None)["seq2"]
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


def normalised_spread(steps, gt) -> np.ndarray:
    """Per-axis std of (per-step error / reported sigma), GTSAM order."""
    z = []
    for i in range(1, len(steps)):
        err = se3_log(se3_inverse(steps[i].T_prev_curr) @ se3_inverse(gt[i - 1]) @ gt[i])
        z.append(err / np.sqrt(np.diag(steps[i].covariance)))
    return np.std(np.array(z), axis=0)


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


# -- synthetic world -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def synthetic_600(tmp_path_factory):
    """The seed-0 synthetic town, 600 frames, stereo only (rendered once per test run into
    lossless PNGs and read back: the same pixels as rendering in memory)."""
    from conftest import _write_synthetic

    from slam.datasets.factory import load_sequence

    root = _write_synthetic(tmp_path_factory, "synthetic_600",
                            {"n_frames": 600, "seed": 0, "lidar": False})
    seq = load_sequence("kitti", root, sequence="00")
    frames = [seq[i] for i in range(len(seq))]
    return (seq.calibration.K, seq.calibration.baseline_m, seq.gt_poses,
            [f.left for f in frames], [f.right for f in frames])


@pytest.mark.slow
def test_synthetic_world_600_frames_drift_and_covariance(synthetic_600):
    """Seed 0 (held out; seed 1-3 chose the settings): raw end drift <= 0.3 % over 600 frames
    (377 m) and a per-step error spread at most of order one (conservative, not over-confident:
    the floors come from real KITTI errors)."""
    K, b, gt, lefts, rights = synthetic_600
    vo = StereoOdometry(K, b)
    est, steps = run_stereo(vo, lefts, rights)
    assert all(s.ok for s in steps), [s.reason for s in steps if not s.ok]
    t_err, r_err = end_drift(est, gt)
    spread = normalised_spread(steps, gt)
    print(f"synthetic 600: {100 * t_err:.3f} % {r_err:.2f} deg, offset {vo.rig_offset}, "
          f"spread {spread.round(2)}")
    assert t_err <= 0.003 and r_err <= 1.0, (t_err, r_err)
    assert np.all(np.abs(vo.rig_offset) < 0.3), vo.rig_offset  # the synthetic rig has none
    assert np.median(spread) < 1.5 and spread.max() < 4.0, spread


def test_injected_rig_offset_is_estimated_and_removed():
    """Right images shifted as by a rig offset c = (1, 1) px (principal point and focal
    error): the window BA finds it and the drift stays at the clean level; without the
    estimate (or without the window) the translation is stretched by several per cent."""
    K, b, gt, lefts, rights = corridor_sequence(n=30)
    shifted = offset_right_images(rights, K)
    vo = StereoOdometry(K, b, StereoVOConfig.model_validate(OFFSET_VO))
    est, steps = run_stereo(vo, lefts, shifted)
    assert all(s.ok for s in steps)
    t_err, _ = end_drift(est, gt)
    assert t_err < 0.005, t_err
    np.testing.assert_allclose(vo.rig_offset, [1.0, 1.0, 0.0], atol=0.2)
    for off in ({"estimate_rig_offset": False}, {"enabled": False}):
        est, _ = run_stereo(StereoOdometry(K, b, StereoVOConfig(local_ba=off)), lefts, shifted)
        assert end_drift(est, gt)[0] > 0.02, off


def test_injected_rig_roll_is_estimated_and_removed():
    """Right images resampled as by c = (1, 1, 1) px: a (1, 1) px offset and a roll of the
    right camera (columns shifted by c2 (v - cy) / fy, rows tilted). The default VO estimates
    all three terms and keeps the drift at the clean level; the 2-term offset cannot absorb
    the roll and leaves several times the drift."""
    K, b, gt, lefts, rights = corridor_sequence(n=30)
    shifted = offset_right_images(rights, K, (1.0, 1.0, 1.0))
    vo = StereoOdometry(K, b)
    est, steps = run_stereo(vo, lefts, shifted)
    assert all(s.ok for s in steps) and vo.window.offset_status == "estimating"
    t_err = end_drift(est, gt)[0]
    two, _ = run_stereo(StereoOdometry(K, b, StereoVOConfig(local_ba={"estimate_rig_roll": False})),
                        lefts, shifted)
    t_two = end_drift(two, gt)[0]
    print(f"rolled corridor: c {vo.rig_offset} drift {100 * t_err:.3f} %, 2 terms "
          f"{100 * t_two:.3f} %")
    np.testing.assert_allclose(vo.rig_offset, [1.0, 1.0, 1.0], atol=0.2)
    assert t_err < 0.002 and t_two > 3 * t_err, (t_err, t_two)


def test_large_first_motion_and_frame_skips_are_tracked(corridor):
    """Every third frame (3 m steps, no motion prior at the start) still tracks."""
    K, b, gt, lefts, rights = corridor
    idx = list(range(0, len(lefts), 3))
    est, steps = run_stereo(StereoOdometry(K, b), [lefts[i] for i in idx],
                            [rights[i] for i in idx])
    assert all(s.ok for s in steps), [s.reason for s in steps if not s.ok]
    t_err, r_err = end_drift(est, gt[idx])
    assert t_err < 0.02 and r_err < 0.5, (t_err, r_err)
