"""Metric loop relative poses against ground truth, and their rejection reasons."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import shared_path

from odometry.geometry import se3_exp, se3_inverse, se3_log, so3_log
from odometry.loop_config import LoopPoseConfig
from odometry.loop_matching import epipolar_distance, orb_fundamental_matches, pose_fundamental
from odometry.loop_pose import estimate_loop_pose, refine_with_icp, stereo_pnp_covariance
from odometry.pnp import pnp_ransac_refine
from odometry.types import LoopPose


def rot_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(so3_log(R))))


@pytest.fixture(scope="module")
def euroc():
    from slam.datasets.factory import load_sequence

    return load_sequence("euroc", shared_path("euroc_loop_pairs"))


def euroc_loop(seq, q: int, m: int, **kw) -> tuple[LoopPose, np.ndarray]:
    fq, fm = seq[q], seq[m]
    orb = orb_fundamental_matches(fq.left, fm.left)
    kq, km, F = orb.query, orb.match, orb.F
    cal = seq.calibration
    lp = estimate_loop_pose(q, m, kq, km, cal.K, baseline_m=cal.baseline_m, match_left=fm.left,
                            match_right=fm.right, F=F, **kw)
    return lp, se3_inverse(fm.gt_pose) @ fq.gt_pose


@pytest.mark.parametrize("q,m", [(0, 1), (2, 3)])
@pytest.mark.parametrize("extra", [False, True])
def test_euroc_true_loops_within_3deg_15cm(euroc, q, m, extra):
    """img_0 <-> img_1 (0.41 m, 37.5 deg) and img_2 <-> img_3 (0.32 m, 15.6 deg) vs Vicon."""
    kw = {"query_left": euroc[q].left} if extra else {}
    lp, gt = euroc_loop(euroc, q, m, **kw)
    assert lp.ok, lp.reason
    assert lp.method == "stereo" and lp.n_inliers >= 100
    assert rot_deg(lp.T_match_query[:3, :3].T @ gt[:3, :3]) < 3.0
    assert np.linalg.norm(lp.T_match_query[:3, 3] - gt[:3, 3]) < 0.15
    assert lp.rmse_px < 1.5
    ev = np.linalg.eigvalsh(lp.covariance)
    assert np.all(ev > 0) and np.sqrt(ev.max()) < 0.05


def test_euroc_non_loop_is_rejected(euroc):
    """img_0 vs img_2 (3.4 m, 152 deg apart) is not a loop."""
    lp, _ = euroc_loop(euroc, 0, 2, query_left=euroc[0].left)
    assert not lp.ok and lp.reason
    assert np.all(np.diag(lp.covariance) >= 1e5)


def test_euroc_rejection_reasons(euroc):
    f0, f1 = euroc[0], euroc[1]
    cal = euroc.calibration
    orb = orb_fundamental_matches(f0.left, f1.left)
    kq, km, F = orb.query, orb.match, orb.F
    stereo = {"baseline_m": cal.baseline_m, "match_left": f1.left, "match_right": f1.right}

    few = estimate_loop_pose(0, 1, kq[:12], km[:12], cal.K, F=F, **stereo)
    assert not few.ok and "too few 3-D points" in few.reason

    band = np.abs(kq[:, 1] - np.median(kq[:, 1])) < 4  # one image row band
    flat = estimate_loop_pose(0, 1, kq[band], km[band], cal.K, F=F, **stereo)
    assert not flat.ok and "degenerate geometry" in flat.reason, flat.reason

    # F of a different motion: the pairs are not its inliers / PnP disagrees with it
    wrong_F = pose_fundamental(se3_exp([0.0, 0.3, 0.0, 0.3, 0.0, 0.0]), cal.K)
    bad_f = estimate_loop_pose(0, 1, kq, km, cal.K, F=wrong_F, **stereo)
    assert not bad_f.ok and "PnP disagrees with F" in bad_f.reason, bad_f.reason

    rng = np.random.default_rng(0)
    noisy = estimate_loop_pose(0, 1, kq + rng.normal(0, 6.0, kq.shape), km, cal.K, **stereo)
    assert not noisy.ok
    assert "PnP" in noisy.reason or "RMSE" in noisy.reason, noisy.reason

    with pytest.raises(ValueError, match="query_keypoints"):
        estimate_loop_pose(0, 1, kq[:, :1], km, cal.K)
    with pytest.raises(ValueError, match="differ in length"):
        estimate_loop_pose(0, 1, kq[:5], km, cal.K)
    with pytest.raises(ValueError, match="match_right"):
        estimate_loop_pose(0, 1, kq, km, cal.K, baseline_m=0.11, match_left=f1.left,
                           match_right=f1.right[:100])


def two_view(rng: np.random.Generator, T_match_query: np.ndarray, K: np.ndarray, n: int = 300,
             noise_px: float = 0.5):
    """Random 3-D points seen by both cameras, projected with pixel noise."""
    X = np.c_[rng.uniform(-8, 8, n), rng.uniform(-3, 3, n), rng.uniform(6, 30, n)]  # match
    Y = X @ se3_inverse(T_match_query)[:3, :3].T + se3_inverse(T_match_query)[:3, 3]
    keep = Y[:, 2] > 1
    X, Y = X[keep], Y[keep]

    def proj(P):
        uv = P[:, :2] / P[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
        return uv + rng.normal(0, noise_px, uv.shape)

    return proj(Y), proj(X)


def test_mono_essential_direction_and_free_scale():
    rng = np.random.default_rng(1)
    K = np.array([[718.9, 0, 607.2], [0, 718.9, 185.2], [0, 0, 1.0]])
    T = se3_exp([0.02, -0.25, 0.03, 1.5, 0.1, -2.0])  # 14 deg yaw, 2.5 m
    kq, km = two_view(rng, T, K)
    lp = estimate_loop_pose(5, 1, kq, km, K)
    assert lp.ok and lp.method == "mono-essential", lp.reason
    assert rot_deg(lp.T_match_query[:3, :3].T @ T[:3, :3]) < 0.5
    t = lp.T_match_query[:3, 3]
    assert abs(np.linalg.norm(t) - 1.0) < 1e-9
    assert np.degrees(np.arccos(t @ T[:3, 3] / np.linalg.norm(T[:3, 3]))) < 3.0
    # scale direction (translation direction in the query frame) is unconstrained
    u = lp.T_match_query[:3, :3].T @ t
    assert u @ lp.covariance[3:, 3:] @ u > 1e5
    w, V = np.linalg.eigh(lp.covariance)
    assert abs(abs(V[3:, -1] @ u) - 1) < 1e-6 and w[-2] < 1e-2
    # same answer from the fundamental matrix when given
    lp_f = estimate_loop_pose(5, 1, kq, km, K, F=pose_fundamental(T, K))
    assert lp_f.ok and rot_deg(lp_f.T_match_query[:3, :3].T @ T[:3, :3]) < 0.5


@pytest.fixture(scope="module")
def kaist_pair():
    from slam.datasets.scans import read_pcd
    from slam.trajectory import read_kitti_poses

    root = shared_path("lidar_kaist03")
    poses = read_kitti_poses(root / "optimized_poses.txt")
    return (read_pcd(root / "Scans" / "000010.pcd"), read_pcd(root / "Scans" / "000006.pcd"),
            se3_inverse(poses[6]) @ poses[10])


def test_icp_refines_a_visual_estimate_on_real_scans(kaist_pair):
    """Scan 10 against scan 6 (4.7 m apart): ICP from a 0.3 m / 3 deg-off initial guess."""
    q_scan, m_scan, gt = kaist_pair
    init = gt @ se3_exp([0.01, -0.03, 0.04, 0.2, -0.2, 0.1])
    vis = LoopPose(10, 6, init, np.eye(6) * 1e-2, True, "stereo")
    out = refine_with_icp(vis, q_scan, m_scan)
    assert out.ok and out.method == "stereo+icp" and out.icp_fitness > 0.5
    assert np.linalg.norm(out.T_match_query[:3, 3] - gt[:3, 3]) < 0.05
    assert rot_deg(out.T_match_query[:3, :3].T @ gt[:3, :3]) < 0.3
    assert np.all(np.linalg.eigvalsh(out.covariance) > 0)
    assert np.sqrt(np.diag(out.covariance)[3:]).max() < 0.1
    # with a camera extrinsic the same refinement comes back in the camera frame
    X = se3_exp([1.2, -1.2, 1.2, 0.1, -0.3, 0.2])
    vis_c = LoopPose(10, 6, X @ init @ se3_inverse(X), np.eye(6), True, "stereo")
    out_c = refine_with_icp(vis_c, q_scan, m_scan, T_cam_lidar=X)
    np.testing.assert_allclose(out_c.T_match_query, X @ out.T_match_query @ se3_inverse(X),
                               atol=1e-3)
    # a wrong visual estimate (10 m off) finds no overlap: rejected
    far = LoopPose(10, 6, gt @ se3_exp([0, 0, 0, 10.0, 0, 0]), np.eye(6), True, "stereo")
    bad = refine_with_icp(far, q_scan, m_scan, config=LoopPoseConfig(icp_max_distance_m=0.5))
    assert not bad.ok and "ICP fitness" in bad.reason


def test_synthetic_loops_within_1deg_5pct(synthetic_kitti):
    """20 ground-truth loops of the synthetic town (loops/00.npy), ORB+F keypoints; every 4th
    also refined by ICP on the two LiDAR scans. Translation tolerance: 5 % of the loop's
    length, at least 5 cm (some loops are only centimetres long)."""
    from slam.datasets.factory import load_sequence

    seq = load_sequence("kitti", synthetic_kitti, sequence="00")
    cal = seq.calibration
    loops = np.argwhere(np.load(synthetic_kitti / "loops" / "00.npy") > 0)
    rng = np.random.default_rng(0)
    pairs = loops[np.sort(rng.choice(len(loops), 20, replace=False))]
    gt = seq.gt_poses
    good = 0
    for k, (q, m) in enumerate(pairs):
        fq, fm = seq[int(q)], seq[int(m)]
        orb = orb_fundamental_matches(fq.left, fm.left)
        kq, km, F = orb.query, orb.match, orb.F
        kw = {}
        if k % 4 == 0:
            kw = {"query_scan": fq.lidar, "match_scan": fm.lidar, "T_cam_lidar": cal.T_cam_lidar}
        lp = estimate_loop_pose(int(q), int(m), kq, km, cal.K, baseline_m=cal.baseline_m,
                                match_left=fm.left, match_right=fm.right, F=F, **kw)
        assert lp.ok, (q, m, lp.reason)
        assert lp.method == ("stereo+icp" if kw else "stereo")
        T = se3_inverse(gt[m]) @ gt[q]
        assert rot_deg(lp.T_match_query[:3, :3].T @ T[:3, :3]) < 1.0, (q, m)
        tol = max(0.05 * np.linalg.norm(T[:3, 3]), 0.05)
        good += np.linalg.norm(lp.T_match_query[:3, 3] - T[:3, 3]) < tol
    assert good >= 18, good


def test_orb_fundamental_matches_against_a_synthetic_pair_with_known_geometry():
    """Frames 14 and 10 of a synthetic drive (3.6 m apart; exact poses, K and depth): the ORB
    pairs lie on the true epipolar lines, the recovered F fits the true correspondences of the
    match keypoints (back-projected through the depth map), and no texture gives no F."""
    from slam.datasets.synthetic import make_sequence

    seq = make_sequence(n_frames=20, seed=0, lidar=False)
    K, gt = seq.calibration.K, seq.gt_poses
    q, m = 14, 10
    orb = orb_fundamental_matches(seq[q].left, seq[m].left)
    assert orb.ok and orb.reason == "" and len(orb.query) >= 100
    assert orb.query.dtype == np.float32 and orb.query.shape == orb.match.shape
    d_true = epipolar_distance(pose_fundamental(se3_inverse(gt[m]) @ gt[q], K), orb.query,
                               orb.match)
    assert np.median(d_true) < 0.6 and np.mean(d_true < 1.5) > 0.85
    # true query pixel of each match keypoint, from the match camera's depth map
    _, (depth, _) = seq.render_views(m)
    xm = orb.match.astype(np.float64)
    z = depth[np.rint(xm[:, 1]).astype(int), np.rint(xm[:, 0]).astype(int)]
    X = np.c_[(xm - K[:2, 2]) / [K[0, 0], K[1, 1]] * z[:, None], z]
    T_qm = se3_inverse(gt[q]) @ gt[m]
    Y = X @ T_qm[:3, :3].T + T_qm[:3, 3]
    xq = Y[:, :2] / Y[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
    d_est = epipolar_distance(orb.F, xq, xm)
    assert np.median(d_est) < 0.6 and np.mean(d_est < 1.5) >= 0.95
    # a textureless image: no pairs, no F, and the reason says so
    blank = np.full_like(seq[q].left, 128)
    none = orb_fundamental_matches(blank, seq[m].left)
    assert not none.ok and none.F is None and "too few" in none.reason
    with pytest.raises(ValueError, match="query"):
        orb_fundamental_matches(np.dstack([blank] * 3), seq[m].left)


@pytest.mark.parametrize("q,m", [(0, 1), (1, 0), (2, 3), (3, 2)])
def test_mono_on_euroc_is_rejected_or_right(euroc, q, m):
    """The Vicon room's pairs are near-planar for two-view geometry: E fits them to ~1 px with a
    rotation up to 12 deg off while the Sampson Hessian reports 0.2 deg. The half-sample check
    must catch that: every mono pose is either rejected as degenerate or within 3 deg."""
    fq, fm = euroc[q], euroc[m]
    orb = orb_fundamental_matches(fq.left, fm.left)
    lp = estimate_loop_pose(q, m, orb.query, orb.match, euroc.calibration.K, F=orb.F)
    gt = se3_inverse(fm.gt_pose) @ fq.gt_pose
    assert lp.method == "mono-essential"
    if lp.ok:
        assert rot_deg(lp.T_match_query[:3, :3].T @ gt[:3, :3]) < 3.0
    else:
        assert "degenerate geometry" in lp.reason, lp.reason


def test_mono_without_the_half_sample_check_is_confidently_wrong_on_euroc(euroc):
    """Why the check exists: with it off, img_2 -> img_3 is accepted about 12 deg off while
    the Sampson Hessian reports well under 1 deg."""
    fq, fm = euroc[2], euroc[3]
    orb = orb_fundamental_matches(fq.left, fm.left)
    lp = estimate_loop_pose(2, 3, orb.query, orb.match, euroc.calibration.K, F=orb.F,
                            config=LoopPoseConfig(mono_resamples=0))
    gt = se3_inverse(fm.gt_pose) @ fq.gt_pose
    err = rot_deg(lp.T_match_query[:3, :3].T @ gt[:3, :3])
    sd = np.degrees(np.sqrt(np.diag(lp.covariance)[:3]).max())
    print(f"mono img_2->img_3 without the check: rotation error {err:.2f} deg, sd {sd:.2f} deg")
    assert lp.ok and err > 5.0 and sd < 1.0, (lp.ok, err, sd)


def test_mono_on_synthetic_loops(synthetic_kitti):
    """Monocular loop poses on 16 ground-truth loops of the synthetic town: most pass the
    half-sample check, and those that do are within 1 deg, with the translation direction
    within 10 deg for loops over 1 m long."""
    from slam.datasets.factory import load_sequence

    seq = load_sequence("kitti", synthetic_kitti, sequence="00")
    loops = np.argwhere(np.load(synthetic_kitti / "loops" / "00.npy") > 0)
    pairs = loops[np.sort(np.random.default_rng(0).choice(len(loops), 16, replace=False))]
    accepted, worst = 0, 0.0
    for q, m in pairs:
        orb = orb_fundamental_matches(seq[int(q)].left, seq[int(m)].left)
        lp = estimate_loop_pose(int(q), int(m), orb.query, orb.match, seq.calibration.K, F=orb.F)
        if not lp.ok:
            continue
        accepted += 1
        T = se3_inverse(seq.gt_poses[m]) @ seq.gt_poses[q]
        err = rot_deg(lp.T_match_query[:3, :3].T @ T[:3, :3])
        worst = max(worst, err)
        assert err < 1.0, (q, m)
        d = np.linalg.norm(T[:3, 3])
        if d > 1.0:
            cos = lp.T_match_query[:3, 3] @ T[:3, 3] / d
            assert np.degrees(np.arccos(np.clip(cos, -1, 1))) < 10.0, (q, m)
    print(f"mono synthetic loops: {accepted}/16 accepted, worst rotation {worst:.2f} deg")
    assert accepted >= 10, accepted


def test_vo_rig_offset_removes_the_loop_pose_stretch_on_kitti_01():
    """KITTI 01's rectified right image is offset by about 1 px, which stretches far depths
    (and so every loop translation). The loop pose corrected by the stereo VO's running
    offset estimate, as the pipeline passes it, keeps the true step length; without it the
    poses of frames 3 apart come out about 13 % long (benchmarks/loop_pose_real.py)."""
    from odometry.loop_matching import orb_fundamental_matches
    from odometry.stereo import StereoOdometry
    from slam.datasets.factory import load_sequence

    seq = load_sequence("kitti", shared_path("kitti_stereo_snippets", "seq2"))
    cal = seq.calibration
    vo = StereoOdometry(cal.K, cal.baseline_m)
    offsets = []
    for i in range(len(seq)):
        vo.step(seq[i].left, seq[i].right, i)
        offsets.append(vo.rig_offset)
    scale = {False: [], True: []}
    for q in range(12, len(seq), 3):
        fq, fm = seq[q], seq[q - 3]
        orb = orb_fundamental_matches(fq.left, fm.left)
        true_length = np.linalg.norm((se3_inverse(fm.gt_pose) @ fq.gt_pose)[:3, 3])
        for use, found in scale.items():
            lp = estimate_loop_pose(q, q - 3, orb.query, orb.match, cal.K,
                                    baseline_m=cal.baseline_m, match_left=fm.left,
                                    match_right=fm.right, F=orb.F,
                                    right_offset_px=offsets[q] if use else None)
            if lp.ok:
                found.append(np.linalg.norm(lp.T_match_query[:3, 3]) / true_length)
    assert len(scale[True]) >= 10 and len(scale[False]) >= 10
    corrected, raw = abs(np.median(scale[True]) - 1), abs(np.median(scale[False]) - 1)
    assert corrected < 0.04 and raw > 3 * corrected, (corrected, raw)


def test_right_offset_must_be_two_or_three_finite_numbers(euroc):
    f1 = euroc[1]
    kq = np.array([[100.0, 100.0], [200.0, 150.0]])
    for bad in ([1.0], [np.nan, 0.0], [0.0, 0.0, 0.0, 0.0], [0.0, 0.0, np.inf]):
        with pytest.raises(ValueError, match="right_offset_px"):
            estimate_loop_pose(0, 1, kq, kq, euroc.calibration.K,
                               baseline_m=euroc.calibration.baseline_m, match_left=f1.left,
                               match_right=f1.right, right_offset_px=bad)


def test_stereo_loop_covariance_matches_a_monte_carlo_of_the_pnp_pose():
    """The stereo loop pose's covariance against the spread of PnP poses re-solved from
    noisy stereo points (match: pixel and disparity noise) and noisy query pixels, at
    KITTI-like intrinsics and loop depths. The rotation-translation correlation is large
    here (ry-tx about -0.8); with the rotation Jacobian's sign flipped (a bug until
    2026-12-24) the cross terms had the wrong sign and the true errors' mean chi2 was 47
    instead of about 6, so PCM and the gate over-penalised true loops."""
    rng = np.random.default_rng(0)
    K = np.array([[718.0, 0, 607], [0, 718.0, 185], [0, 0, 1]])
    baseline, sigma = 0.54, 0.5
    T = se3_exp(np.r_[0.02, 0.15, 0.01, 1.0, 0.1, -4.0])  # T_match_query
    Xm = np.c_[rng.uniform(-12, 12, 120), rng.uniform(-3, 2, 120), rng.uniform(6, 35, 120)]
    Xq = (se3_inverse(T) @ np.c_[Xm, np.ones(len(Xm))].T).T[:, :3]
    keep = Xq[:, 2] > 2
    Xm, Xq = Xm[keep], Xq[keep]

    def project(P):
        return (K @ (P / P[:, 2:]).T).T[:, :2]

    um, uq, dm = project(Xm), project(Xq), K[0, 0] * baseline / Xm[:, 2]
    errors = []
    for trial in range(150):
        u = um + rng.normal(0, sigma, um.shape)
        Z = K[0, 0] * baseline / (dm + rng.normal(0, np.sqrt(2) * sigma, len(dm)))
        X = np.c_[(u[:, 0] - K[0, 2]) * Z / K[0, 0], (u[:, 1] - K[1, 2]) * Z / K[1, 1], Z]
        q = uq + rng.normal(0, sigma, uq.shape)
        res = pnp_ransac_refine(X, q, K, reproj_threshold_px=3.0, ransac_iterations=200,
                                min_inliers=10, seed=trial)
        errors.append(se3_log(se3_inverse(T) @ res.T))
    errors = np.array(errors)
    C = stereo_pnp_covariance(T, Xm, uq, K, baseline, sigma, np.sqrt(2) * sigma)
    chi2 = np.einsum("ni,ij,nj->n", errors, np.linalg.inv(C), errors)
    assert 4.0 < chi2.mean() < 9.0, chi2.mean()  # 6 for a calibrated 6-dof covariance
    emp = np.cov(errors.T)
    corr = emp[1, 3] / np.sqrt(emp[1, 1] * emp[3, 3])
    pred = C[1, 3] / np.sqrt(C[1, 1] * C[3, 3])
    assert corr < -0.6 and abs(pred - corr) < 0.2, (corr, pred)
