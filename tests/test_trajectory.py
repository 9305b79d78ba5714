"""Pose file I/O: exact round trips, agreement with evo's readers, clear errors on bad files."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import shared_path
from scipy.spatial.transform import Rotation

from slam.datasets.base import DatasetError
from slam.trajectory import (
    associate_by_time,
    detect_format,
    read_kitti_poses,
    read_poses,
    read_timestamps,
    read_tum_poses,
    write_kitti_poses,
    write_tum_poses,
)


def random_poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    poses[:, :3, 3] = rng.normal(scale=100.0, size=(n, 3))
    return poses


def test_kitti_round_trip_is_exact(tmp_path):
    poses = random_poses(50)
    out = write_kitti_poses(tmp_path / "deep" / "dir" / "poses.txt", poses)
    assert out.exists()
    back = read_kitti_poses(out)
    assert back.shape == (50, 4, 4)
    np.testing.assert_array_equal(back, poses)


def test_tum_round_trip(tmp_path):
    poses = random_poses(40, seed=3)
    stamps = 1.6e9 + np.cumsum(np.random.default_rng(1).uniform(0.03, 0.05, 40))
    path = write_tum_poses(tmp_path / "sub" / "traj.tum", stamps, poses)
    t, back = read_tum_poses(path)
    np.testing.assert_array_equal(t, stamps)
    np.testing.assert_allclose(back, poses, atol=1e-9, rtol=0)


def test_tum_quaternion_sign_and_normalisation(tmp_path):
    R = Rotation.from_euler("xyz", [0.3, -0.2, 1.1]).as_matrix()
    q = Rotation.from_matrix(R).as_quat()
    # -q is the same rotation; 1.001 * q is slightly off unit norm and gets normalised.
    rows = [
        f"0.0 1 2 3 {' '.join(map(repr, q.tolist()))}",
        f"0.1 1 2 3 {' '.join(map(repr, (-q * 1.001).tolist()))}",
    ]
    path = tmp_path / "q.txt"
    path.write_text("\n".join(rows) + "\n")
    _, poses = read_tum_poses(path)
    np.testing.assert_allclose(poses[0, :3, :3], R, atol=1e-12)
    np.testing.assert_allclose(poses[1, :3, :3], R, atol=1e-12)
    np.testing.assert_array_equal(poses[:, :3, 3], [[1, 2, 3], [1, 2, 3]])


def test_tum_reader_matches_evo(tmp_path):
    file_interface = pytest.importorskip("evo.tools.file_interface")
    poses = random_poses(30, seed=7)
    stamps = np.arange(30) * 0.1
    path = write_tum_poses(tmp_path / "t.txt", stamps, poses)
    ref = file_interface.read_tum_trajectory_file(str(path))
    t, ours = read_tum_poses(path)
    np.testing.assert_allclose(t, ref.timestamps, rtol=0, atol=0)
    np.testing.assert_allclose(ours, np.array(ref.poses_se3), atol=1e-12, rtol=0)


def test_real_kitti_files_match_evo_reader():
    file_interface = pytest.importorskip("evo.tools.file_interface")
    folder = shared_path("kitti00_trajectories")
    for name in ("KITTI_00_gt.txt", "KITTI_00_ORB.txt"):
        ours = read_kitti_poses(folder / name)
        ref = np.array(file_interface.read_kitti_poses_file(str(folder / name)).poses_se3)
        assert ours.shape == (4541, 4, 4)
        np.testing.assert_array_equal(ours, ref)
    stamps = read_timestamps(folder / "KITTI_00_gt_times.txt")
    assert stamps.shape == (4541,) and np.all(np.diff(stamps) > 0)


def test_comments_and_blank_lines_are_skipped(tmp_path):
    path = tmp_path / "c.txt"
    path.write_text("# t x y z qx qy qz qw\n\n1.0 0 0 0 0 0 0 1  # first\n2.0 1 0 0 0 0 0 1\n")
    t, poses = read_poses(path)
    np.testing.assert_array_equal(t, [1.0, 2.0])
    assert poses[1, 0, 3] == 1.0


def test_read_poses_detects_format(tmp_path):
    kitti = write_kitti_poses(tmp_path / "k.txt", random_poses(3))
    tum = write_tum_poses(tmp_path / "t.txt", [0.0, 1.0, 2.0], random_poses(3))
    assert detect_format(kitti) == "kitti" and detect_format(tum) == "tum"
    stamps, poses = read_poses(kitti)
    assert stamps is None and poses.shape == (3, 4, 4)
    stamps, poses = read_poses(tum)
    np.testing.assert_array_equal(stamps, [0.0, 1.0, 2.0])
    bad = tmp_path / "seven.txt"
    bad.write_text("1 2 3 4 5 6 7\n")
    with pytest.raises(DatasetError, match="line 1: 7 numbers"):
        read_poses(bad)
    with pytest.raises(ValueError, match="unknown pose format"):
        read_poses(kitti, fmt="euroc")


IDENTITY_ROW = "1 0 0 0 0 1 0 0 0 0 1 0"


@pytest.mark.parametrize(
    ("bad_row", "message"),
    [
        ("1 0 0 0 0 1 0 0 0 0 1", "line 2: expected 12 numbers per KITTI pose row, got 11"),
        ("1 0 0 0 0 1 0 0 0 0 1 abc", "line 2: non-numeric"),
        ("1 0 0 0 0 1 0 0 0 0 1 nan", "line 2: NaN or infinite"),
        ("1 0 0 inf 0 1 0 0 0 0 1 0", "line 2: NaN or infinite"),
        ("2 0 0 0 0 1 0 0 0 0 1 0", "line 2: rotation is not orthonormal"),
        ("1 0 0 0 0 1 0 0 0 0 -1 0", "line 2: rotation is not orthonormal"),  # reflection
    ],
)
def test_malformed_kitti_rows_name_file_and_line(tmp_path, bad_row, message):
    path = tmp_path / "bad.txt"
    path.write_text(f"{IDENTITY_ROW}\n{bad_row}\n{IDENTITY_ROW}\n")
    with pytest.raises(DatasetError, match=message) as info:
        read_kitti_poses(path)
    assert str(path) in str(info.value) and info.value.path == path


def test_malformed_tum_rows(tmp_path):
    path = tmp_path / "bad.tum"
    path.write_text("0 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 0\n")
    with pytest.raises(DatasetError, match="line 2: quaternion norm 0"):
        read_tum_poses(path)
    path.write_text("0 0 0 0 0 0 0 1\n1 0 0 0 0 0 1\n")
    with pytest.raises(DatasetError, match="line 2: expected 8 numbers per TUM pose row, got 7"):
        read_tum_poses(path)


def test_empty_and_missing_files(tmp_path):
    empty = tmp_path / "empty.txt"
    empty.write_text("# only a comment\n\n")
    with pytest.raises(DatasetError, match="empty"):
        read_kitti_poses(empty)
    with pytest.raises(DatasetError, match="does not exist"):
        read_poses(tmp_path / "missing.txt")
    with pytest.raises(DatasetError, match="not a file"):
        read_tum_poses(tmp_path)


def test_writers_reject_bad_arrays(tmp_path):
    with pytest.raises(ValueError, match="shape"):
        write_kitti_poses(tmp_path / "a.txt", np.eye(4))
    poses = random_poses(2)
    poses[1, 0, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        write_kitti_poses(tmp_path / "a.txt", poses)
    with pytest.raises(ValueError, match="2 poses"):
        write_tum_poses(tmp_path / "a.txt", [0.0], random_poses(2))


def test_associate_by_time_known_pairs():
    gt = np.arange(10) * 0.1
    est = np.array([0.103, 0.298, 0.55, 0.7, 1.5])  # 0.55 is 0.05 from its neighbours
    i_est, i_gt = associate_by_time(est, gt, max_diff=0.01)
    np.testing.assert_array_equal(i_est, [0, 1, 3])
    np.testing.assert_array_equal(i_gt, [1, 3, 7])
    # Swapping the arguments swaps the outputs.
    i_gt2, i_est2 = associate_by_time(gt, est, max_diff=0.01)
    np.testing.assert_array_equal(i_est2, i_est)
    np.testing.assert_array_equal(i_gt2, i_gt)
    with pytest.raises(ValueError, match="not sorted"):
        associate_by_time(est[::-1], gt)


def test_associate_by_time_matches_evo():
    sync = pytest.importorskip("evo.core.sync")
    rng = np.random.default_rng(5)
    a = np.sort(rng.uniform(0, 20, 150))
    b = np.sort(rng.uniform(0, 20, 400))
    ref_a, ref_b = sync.matching_time_indices(a, b, max_diff=0.02)
    ours_a, ours_b = associate_by_time(a, b, max_diff=0.02)
    assert len(ref_a) > 50
    np.testing.assert_array_equal(ours_a, ref_a)
    np.testing.assert_array_equal(ours_b, ref_b)
