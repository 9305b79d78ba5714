"""kiss-icp LiDAR odometry adapter against ground truth, frames, covariance and bad input."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from conftest import shared_path

from odometry.geometry import se3_inverse, so3_log
from odometry.lidar import LidarOdometry, LidarOdometryConfig, voxel_centroids

# KITTI 00 velodyne-to-camera extrinsic (calib.txt Tr), a realistic non-trivial T_cam_lidar.
TR_KITTI = np.array([
    [4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02],
    [-7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02],
    [9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01],
    [0.0, 0.0, 0.0, 1.0]])
CFG = LidarOdometryConfig(max_num_threads=2)


@pytest.fixture(scope="module")
def kaist03():
    """The 21 MulRan KAIST03 keyframe scans and their LiDAR-frame SLAM poses."""
    from slam.datasets.scans import read_pcd
    from slam.trajectory import read_kitti_poses

    root = shared_path("lidar_kaist03")
    files = sorted((root / "Scans").glob("*.pcd"))
    assert len(files) == 21
    poses = read_kitti_poses(root / "optimized_poses.txt")[:21]
    return [read_pcd(f) for f in files], poses


def rel(poses: np.ndarray, i: int) -> np.ndarray:
    return se3_inverse(poses[i - 1]) @ poses[i]


def rot_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(so3_log(R))))


@pytest.fixture(scope="module")
def kaist_run(kaist03):
    scans, _ = kaist03
    odo = LidarOdometry(CFG, T_cam_lidar=TR_KITTI)
    steps = [odo.step(s, i) for i, s in enumerate(scans)]
    return odo, steps


def test_kaist03_relative_steps_match_slam_poses(kaist03, kaist_run):
    _, gt = kaist03
    odo, steps = kaist_run
    assert all(s.ok for s in steps), [s.reason for s in steps if not s.ok]
    np.testing.assert_allclose(steps[0].T_prev_curr, np.eye(4))
    X, Xi = TR_KITTI, se3_inverse(TR_KITTI)
    # optimized_poses.txt are LiDAR-frame poses: compare in the LiDAR frame.
    lidar_steps = [Xi @ s.T_prev_curr @ X for s in steps[1:]]
    t_err = [np.linalg.norm(T[:3, 3] - rel(gt, i)[:3, 3]) for i, T in enumerate(lidar_steps, 1)]
    r_err = [rot_deg(T[:3, :3].T @ rel(gt, i)[:3, :3]) for i, T in enumerate(lidar_steps, 1)]
    print(f"KAIST03 mean per-step error {100 * np.mean(t_err):.2f} cm")
    assert np.mean(t_err) <= 0.10, t_err
    assert np.mean(r_err) <= 0.5, r_err
    # the camera-frame trajectory is the extrinsic-conjugated LiDAR trajectory
    P = odo.poses
    assert P.shape == (21, 4, 4)
    for i in range(1, 21):
        np.testing.assert_allclose(se3_inverse(P[i - 1]) @ P[i], steps[i].T_prev_curr, atol=1e-7)
    np.testing.assert_allclose(P, X @ odo.lidar_poses @ Xi, atol=1e-7)


def test_covariance_is_valid_and_grows_with_fewer_points(kaist03, kaist_run):
    scans, gt = kaist03
    _, steps = kaist_run
    for s in steps[1:]:
        assert s.covariance.shape == (6, 6)
        np.testing.assert_allclose(s.covariance, s.covariance.T, atol=1e-15)
        assert np.all(np.linalg.eigvalsh(s.covariance) > 0)
        assert s.n_inliers > 500
    # Predicted per-axis translation std covers the observed error (conservative, not absurd).
    X, Xi = TR_KITTI, se3_inverse(TR_KITTI)
    errs = np.array([(Xi @ s.T_prev_curr @ X)[:3, 3] - rel(gt, i)[:3, 3]
                     for i, s in enumerate(steps[2:], 2)])
    sd = np.array([np.sqrt(np.diag(s.covariance)[3:]).mean() for s in steps[2:]])
    assert np.sqrt(np.mean(errs**2)) < np.median(sd) < 20 * np.sqrt(np.mean(errs**2))
    # A scan thinned to 1 % of its points gives a less certain step.
    rng = np.random.default_rng(0)
    odo = LidarOdometry(CFG)
    odo.step(scans[0], 0)
    full = odo.step(scans[1], 1)
    odo2 = LidarOdometry(CFG)
    odo2.step(scans[0], 0)
    thin = odo2.step(scans[1][rng.random(len(scans[1])) < 0.01], 1)
    assert thin.ok and thin.n_inliers < full.n_inliers
    assert np.trace(thin.covariance[3:, 3:]) > 2 * np.trace(full.covariance[3:, 3:])


def test_bad_scans_are_flagged_not_fatal(kaist03, caplog):
    scans, gt = kaist03
    odo = LidarOdometry(CFG)
    s0 = odo.step(scans[0], 0)
    s1 = odo.step(scans[1][:, :3], 1)  # (N, 3) input works too
    assert s0.ok and s1.ok
    nan_scan = scans[2].copy()
    nan_scan[::50, 1] = np.nan
    nan_scan[7, :] = np.inf
    with caplog.at_level(logging.WARNING, logger="odometry.lidar"):
        s2 = odo.step(nan_scan, 2)
    assert "non-finite" in s2.reason and "non-finite" in caplog.text
    assert s2.ok  # enough points remain: still registered, and still right
    assert np.linalg.norm(s2.T_prev_curr[:3, 3] - rel(gt, 2)[:3, 3]) < 0.1
    # all points invalid: flagged, constant-velocity fallback
    s3 = odo.step(np.full((1000, 4), np.nan, np.float32), 3)
    assert not s3.ok and "non-finite" in s3.reason and "valid points" in s3.reason
    np.testing.assert_allclose(s3.T_prev_curr, s2.T_prev_curr, atol=1e-9)
    assert np.all(np.diag(s3.covariance) >= np.diag(s2.covariance))
    s4 = odo.step(np.zeros((0, 4), np.float32), 4)
    assert not s4.ok and "empty scan" in s4.reason
    # tracking resumes on the next good scan (two skipped keyframes, ~3.5 m gap)
    s5 = odo.step(scans[5], 5)
    assert s5.ok
    assert len(odo.poses) == 6
    gap = se3_inverse(gt[2]) @ gt[5]
    est = se3_inverse(odo.poses[2]) @ odo.poses[5]
    assert np.linalg.norm(est[:3, 3] - gap[:3, 3]) < 0.15
    with pytest.raises(ValueError, match="scan 6"):
        odo.step(np.zeros((10, 5), np.float32), 6)
    with pytest.raises(ValueError, match="scan 6"):
        odo.step(np.zeros(40, np.float32), 6)
    with pytest.raises(ValueError, match="T_cam_lidar"):
        LidarOdometry(CFG, T_cam_lidar=np.eye(3))


def box_scene(rng: np.random.Generator, closed: bool, n: int = 40000) -> np.ndarray:
    """Points of a 6 m wide corridor along x (ground + two walls), optionally closed by end
    walls at x = -15 and 25 m: uniformly resampled each call, like a new scan."""
    k = n // 4
    ground = np.c_[rng.uniform(-15, 25, k), rng.uniform(-3, 3, k), np.zeros(k)]
    wall_l = np.c_[rng.uniform(-15, 25, k), np.full(k, 3.0), rng.uniform(0, 3, k)]
    wall_r = np.c_[rng.uniform(-15, 25, k), np.full(k, -3.0), rng.uniform(0, 3, k)]
    parts = [ground, wall_l, wall_r]
    if closed:
        ends = np.c_[np.where(rng.random(k) < 0.5, -15.0, 25.0), rng.uniform(-3, 3, k),
                     rng.uniform(0, 3, k)]
        parts.append(ends)
    return np.concatenate(parts).astype(np.float32)


@pytest.mark.parametrize("closed", [False, True])
def test_corridor_degeneracy_shows_in_the_covariance(closed):
    """Along an open corridor the motion is unobservable: the step must say so."""
    rng = np.random.default_rng(3)
    odo = LidarOdometry(LidarOdometryConfig(max_num_threads=2, voxel_size=0.5))
    steps = []
    for i in range(4):  # sensor moves +1 m along x per scan
        steps.append(odo.step(box_scene(rng, closed) - np.float32([i * 1.0, 0.0, 1.5]), i))
    last = steps[-1]
    sd = np.sqrt(np.diag(last.covariance))
    if closed:
        assert last.ok, last.reason
        assert np.linalg.norm(last.T_prev_curr[:3, 3] - [1.0, 0, 0]) < 0.05
        assert sd[3] < 0.05
    else:
        assert not last.ok and "degenerate" in last.reason
        assert sd[3] > 20 * max(sd[4], sd[5])  # only x, the corridor's axis, is unconstrained


def test_synthetic_drift_below_one_percent(synthetic_kitti):
    """kiss-icp over 200 frames (~130 m) of the synthetic town, 64-beam noise-free LiDAR, from
    frame 0: the largest position error over the path length, and the rotation error."""
    from slam.datasets.factory import load_sequence

    seq = load_sequence("kitti", synthetic_kitti, sequence="00")
    n = 200
    odo = LidarOdometry(CFG, T_cam_lidar=seq.calibration.T_cam_lidar)
    steps = [odo.step(seq[i].lidar, i) for i in range(n)]
    P = odo.poses
    gt = se3_inverse(seq.gt_poses[0]) @ seq.gt_poses[:n]
    path = np.sum(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1))
    drift = np.linalg.norm(P[:, :3, 3] - gt[:, :3, 3], axis=1).max() / path
    print(f"synthetic LiDAR drift from frame 0: {100 * drift:.2f} % of {path:.0f} m")
    assert path > 100 and drift <= 0.01, (path, drift)
    assert max(rot_deg(a[:3, :3].T @ b[:3, :3]) for a, b in zip(P, gt)) < 1.0
    assert sum(s.ok for s in steps) >= 0.9 * n
    assert all("bootstrap" in s.reason for s in steps[1:1 + CFG.bootstrap_frames])


def test_bootstrap_fixes_the_first_steps(synthetic_kitti):
    """From zero velocity against a one-scan map kiss-icp's point-to-point ICP aliases on the
    flat ground's scan rings and falls short of the 0.9 m steps; the point-to-plane bootstrap
    gets each of the first steps within 10 % of the truth."""
    from slam.datasets.factory import load_sequence

    seq = load_sequence("kitti", synthetic_kitti, sequence="00")
    scans = [seq[i].lidar for i in range(4)]
    gt_steps = [np.linalg.norm(rel(seq.gt_poses, i)[:3, 3]) for i in range(1, 4)]
    errors = {}
    for k in (0, 3):
        odo = LidarOdometry(CFG.model_copy(update={"bootstrap_frames": k}),
                            T_cam_lidar=seq.calibration.T_cam_lidar)
        steps = [odo.step(s, i) for i, s in enumerate(scans)]
        errors[k] = np.array([abs(np.linalg.norm(s.T_prev_curr[:3, 3]) - g) / g
                              for s, g in zip(steps[1:], gt_steps)])
        print(f"bootstrap_frames={k}: first steps",
              [round(float(np.linalg.norm(s.T_prev_curr[:3, 3])), 2) for s in steps[1:]],
              "m, truth", [round(float(g), 2) for g in gt_steps])
    assert errors[3].max() < 0.1, errors
    assert errors[0].max() > 2 * errors[3].max(), errors


def _voxel_centroids_rowwise(xyz: np.ndarray, voxel: float) -> np.ndarray:
    """The reference: np.unique over the cells' rows, then per-cell means."""
    _, inv, cnt = np.unique(np.floor(xyz / voxel).astype(np.int64), axis=0,
                            return_inverse=True, return_counts=True)
    inv = inv.ravel()
    return np.stack([np.bincount(inv, xyz[:, k]) / cnt for k in range(3)], axis=1)


def test_voxel_centroids_equal_the_rowwise_unique_exactly():
    """Same cells, same order, same bits: on a real-sized cloud around the origin (negative
    cells included) and on one wider than the packed key allows (the row-wise fallback)."""
    rng = np.random.default_rng(3)
    cloud = rng.normal(0, 30, (50_000, 3))
    assert np.array_equal(voxel_centroids(cloud, 0.5), _voxel_centroids_rowwise(cloud, 0.5))
    wide = np.vstack([cloud[:1000], cloud[:10] + [2.0**22, 0, 0]])
    assert np.array_equal(voxel_centroids(wide, 0.5), _voxel_centroids_rowwise(wide, 0.5))
    assert voxel_centroids(np.zeros((0, 3)), 0.5).shape == (0, 3)


def test_a_dropped_scan_early_on_costs_no_drift(kaist03):
    """Scan 2 empty (constant-velocity fallback): the next, bootstrap, step registers against
    scan 1 from the pose scan 1 was taken at. It used to start from the fallback's guess and
    add that guess on top, a whole extra step (2.38 m for 1.21 m, ok=True, sigma 4 cm), and
    the position error went from 0.1 to 0.9 m for good. Scan 5 empty: step 6's covariance
    uses the motion from scan 4, not from the guess (its sigma was 3-4x too large)."""
    scans, gt = kaist03
    G = se3_inverse(gt[0]) @ gt[:9]

    def run(drop):
        odo = LidarOdometry(CFG)
        steps = [odo.step(s[:0] if i == drop else s, i) for i, s in enumerate(scans[:9])]
        err = np.linalg.norm(np.stack(odo.poses)[:, :3, 3] - G[:, :3, 3], axis=1)
        return steps, err

    clean, err_clean = run(None)
    steps, err = run(2)
    assert not steps[2].ok and steps[3].ok
    assert np.all(err[3:] < err_clean[3:] + 0.05), (err, err_clean)
    steps, _ = run(5)
    sigma = [np.sqrt(np.diag(s.covariance)[3:]) for s in (clean[6], steps[6])]
    assert np.all(sigma[1] < 1.5 * sigma[0]), sigma


def test_a_missing_scan_is_a_flagged_frame_and_no_scans_at_all_an_error(tmp_path):
    """The KITTI loader allows frames without a scan (lidar=None): LiDAR odometry takes its
    empty-scan fallback there (ok=False) instead of stopping the run; a dataset without any
    scan is refused when the source is built, naming it."""
    import shutil

    from dataset_builders import write_kitti_tree

    from slam.datasets import load_sequence
    from slam.odometry_sources import LidarSource

    write_kitti_tree(tmp_path / "a", n=3)
    (tmp_path / "a" / "sequences" / "00" / "velodyne" / "000002.bin").unlink()
    seq = load_sequence("kitti", tmp_path / "a")
    assert seq[2].lidar is None
    source = LidarSource(seq)
    steps = [source.step(seq[i]) for i in range(3)]
    assert not steps[2].ok and "empty scan" in steps[2].reason
    write_kitti_tree(tmp_path / "b", n=3)
    shutil.rmtree(tmp_path / "b" / "sequences" / "00" / "velodyne")
    with pytest.raises(ValueError, match="needs LiDAR scans and the dataset has none"):
        LidarSource(load_sequence("kitti", tmp_path / "b"))
