"""Stereo VO and its geometry against known truth: Monte Carlo covariances, a ray-cast
corridor with exact poses, injected rig offsets, the synthetic world, bad input (the KITTI
snippets: test_stereo_vo_kitti.py)."""

from __future__ import annotations

import logging

import cv2
import numpy as np
import pytest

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


def normalised_spread(steps, gt) -> np.ndarray:
    """Per-axis std of (per-step error / reported sigma), GTSAM order."""
    z = []
    for i in range(1, len(steps)):
        err = se3_log(se3_inverse(steps[i].T_prev_curr) @ se3_inverse(gt[i - 1]) @ gt[i])
        z.append(err / np.sqrt(np.diag(steps[i].covariance)))
    return np.std(np.array(z), axis=0)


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


def _turn_at_frame_10(deg: float = 60.0):
    """(K, baseline, poses, lefts, rights): 10 frames down the corridor, then the camera
    turned `deg` at once, 6 frames on at 0.3 m along its new heading: nothing the reference
    tracks is in view after the turn."""
    w, h = 640, 192
    K = np.array([[370.0, 0.0, w / 2], [0.0, 370.0, h / 2], [0.0, 0.0, 1.0]])
    baseline, tex = 0.54, _texture(0)
    poses = [np.eye(4) for _ in range(16)]
    R = cv2.Rodrigues(np.array([0.0, np.radians(deg), 0.0]))[0]
    for i, T in enumerate(poses):
        if i < 10:
            T[:3, 3] = [0.0, 0.0, float(i)]
        else:
            T[:3, :3] = R
            T[:3, 3] = np.array([0.0, 0.0, 9.5]) + R @ np.array([0.0, 0.0, 0.3 * (i - 10)])
    lefts = [render(T, K, w, h, tex) for T in poses]
    rights = [render(T @ se3_exp(np.r_[0, 0, 0, baseline, 0, 0]), K, w, h, tex) for T in poses]
    return K, baseline, np.array(poses), lefts, rights


def test_lost_reference_reinitialises_on_the_failed_frame():
    """A turn that takes every tracked feature out of view: the turned frame fails (no
    bridge can measure it), the next one is tracked from it (the VO re-initialises on the
    failed frame at its reported pose), so one step is guessed, not every step until
    `max_gap_frames`, and the steps after it are on the truth."""
    K, b, gt, lefts, rights = _turn_at_frame_10()
    _, steps = run_stereo(StereoOdometry(K, b), lefts, rights)
    assert [i for i, s in enumerate(steps) if not s.ok] == [10], [s.reason for s in steps]
    assert steps[11].reason == "tracking lost: re-initialised on frame 10, tracked from there"
    for i in range(11, 16):
        err = se3_inverse(se3_inverse(gt[i - 1]) @ gt[i]) @ steps[i].T_prev_curr
        assert np.linalg.norm(err[:3, 3]) < 0.01, (i, err)
        assert np.degrees(np.linalg.norm(so3_log(err[:3, :3]))) < 0.1, (i, err)


def test_the_failed_frame_kept_to_reinitialise_on_survives_a_checkpoint():
    """A checkpoint taken right after the failed frame resumes exactly as the uninterrupted
    VO: the kept frame is part of the state."""
    K, b, _, lefts, rights = _turn_at_frame_10()
    a = StereoOdometry(K, b)
    for i in range(11):
        a.step(lefts[i], rights[i], i)
    state = a.state_dict()
    assert "spare.left" in state
    c = StereoOdometry(K, b)
    c.load_state_dict(state)
    for i in range(11, 16):
        sa, sc = a.step(lefts[i], rights[i], i), c.step(lefts[i], rights[i], i)
        assert sa.ok and sc.reason == sa.reason
        np.testing.assert_array_equal(sa.T_prev_curr, sc.T_prev_curr)


def test_reinitialisation_spans_a_bad_frame_after_the_lost_one():
    """The turned frame fails, the next one is blank: the frame after is tracked from the
    turned one (kept with its own reported pose, not the blank frame's guess), and the
    motion between the two is measured."""
    K, b, gt, lefts, rights = _turn_at_frame_10()
    lefts = list(lefts)
    lefts[11] = np.zeros_like(lefts[11])
    est, steps = run_stereo(StereoOdometry(K, b), lefts, rights)
    assert [i for i, s in enumerate(steps) if not s.ok] == [10, 11]
    assert "no texture" in steps[11].reason
    assert steps[12].reason == "tracking lost: re-initialised on frame 10, tracked from there"
    err = se3_inverse(se3_inverse(gt[10]) @ gt[12]) @ (se3_inverse(est[10]) @ est[12])
    assert np.linalg.norm(err[:3, 3]) < 0.02, err
    assert np.degrees(np.linalg.norm(so3_log(err[:3, :3]))) < 0.2, err
