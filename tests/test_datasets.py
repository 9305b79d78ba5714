"""Loaders against the real data in ../shared/data and against tiny trees with known contents."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest
from conftest import shared_path
from dataset_builders import P_ROWS, TR_ROW, write_kitti_tree, write_pcd

from slam.datasets import DatasetError, load_sequence, register_loader
from slam.datasets.euroc import StereoRectifier, read_body_poses, read_sensor_yaml
from slam.datasets.images import read_grey
from slam.datasets.loop_truth import (
    load_loop_matrix,
    loop_pairs,
    loops_from_poses,
    query_frames,
)
from slam.datasets.scans import read_kitti_bin, read_pcd, read_scan

# ---------------------------------------------------------------- KITTI snippets (real)


@pytest.mark.parametrize(
    "seq, size, fx, p1_03",
    [("seq1", (1226, 370), 707.0912, -379.8145), ("seq2", (1241, 376), 718.856, -386.1448)],
)
def test_kitti_snippets(seq, size, fx, p1_03):
    path = shared_path("kitti_stereo_snippets", seq)
    s = load_sequence("kitti", path)
    assert len(s) == 51 and s.fps == 10.0
    assert s.calibration.image_size == size
    assert s.calibration.fx == pytest.approx(fx) and s.calibration.fy == pytest.approx(fx)
    assert s.calibration.baseline_m == pytest.approx(-p1_03 / fx)
    assert 0.53 < s.calibration.baseline_m < 0.55
    assert s.calibration.T_cam_lidar is None
    reference = np.loadtxt(path / "poses.txt").reshape(-1, 3, 4)
    assert s.gt_poses.shape == (51, 4, 4)
    np.testing.assert_allclose(s.gt_poses[:, :3, :], reference)
    frame = s[50]
    assert frame.index == 50 and frame.timestamp == pytest.approx(5.0)
    assert frame.left.shape == (size[1], size[0]) and frame.left.dtype == np.uint8
    assert frame.right.shape == frame.left.shape
    expected = cv2.imread(str(path / "image_r" / "000050.png"), cv2.IMREAD_GRAYSCALE)
    np.testing.assert_array_equal(frame.right, expected)
    np.testing.assert_allclose(frame.gt_pose[:3], reference[50])
    assert s[-1].index == 50
    with pytest.raises(IndexError):
        s[51]


# ---------------------------------------------------------------- KITTI odometry tree (tmp)


def test_kitti_tree_round_trip(tmp_path):
    tree = write_kitti_tree(tmp_path, n=3)
    s = load_sequence("kitti", tmp_path, sequence="00")
    assert len(s) == 3 and s.name == "kitti_00"
    np.testing.assert_allclose(s.timestamps, tree.times)
    assert s.fps == pytest.approx(1 / 0.103)
    c = s.calibration
    assert c.image_size == (40, 24)
    np.testing.assert_allclose(c.K, np.array(P_ROWS["P0"]).reshape(3, 4)[:, :3])
    assert c.baseline_m == pytest.approx(386.1448 / P_ROWS["P0"][0])
    Tr = np.vstack([np.array(TR_ROW).reshape(3, 4), [0, 0, 0, 1]])
    np.testing.assert_allclose(c.T_cam_lidar, Tr)
    np.testing.assert_allclose(s.gt_poses, tree.poses, atol=1e-12)
    for i, frame in enumerate(s):
        np.testing.assert_array_equal(frame.left, tree.images["image_0"][i])
        np.testing.assert_array_equal(frame.right, tree.images["image_1"][i])
        np.testing.assert_array_equal(frame.lidar, tree.scans[i])
        assert frame.lidar.dtype == np.float32
    # pointing at the sequence folder directly finds ../../poses/00.txt
    direct = load_sequence("kitti", tmp_path / "sequences" / "00")
    np.testing.assert_allclose(direct.gt_poses, s.gt_poses)


def test_kitti_colour_pair_geometry(tmp_path):
    """Colour pair: poses, LiDAR extrinsic and baseline follow from P2/P3 (docstring of kitti)."""
    tree = write_kitti_tree(tmp_path, n=2)
    grey = load_sequence("kitti", tmp_path)
    colour = load_sequence("kitti", tmp_path, camera="colour")
    np.testing.assert_array_equal(colour[1].left, tree.images["image_2"][1])
    np.testing.assert_array_equal(colour[1].right, tree.images["image_3"][1])
    P2, P3 = (np.array(P_ROWS[k]).reshape(3, 4) for k in ("P2", "P3"))
    # a LiDAR point projects to the same pixel through P2 @ Tr and through K2 T_cam2_lidar
    X = np.array([3.0, -1.0, 0.5, 1.0])
    Tr = grey.calibration.T_cam_lidar
    px_ref = P2 @ (Tr @ X)
    px = colour.calibration.K @ (colour.calibration.T_cam_lidar @ X)[:3]
    np.testing.assert_allclose(px[:2] / px[2], px_ref[:2] / px_ref[2], rtol=1e-9)
    # the LiDAR sits at the same place in the world whichever camera we go through
    for i in range(2):
        np.testing.assert_allclose(
            colour.gt_poses[i] @ colour.calibration.T_cam_lidar,
            grey.gt_poses[i] @ grey.calibration.T_cam_lidar,
            atol=1e-12,
        )
    # baseline = x distance of the optical centres (OpenCV's decomposition as the reference)
    c2, c3 = (cv2.decomposeProjectionMatrix(P)[2].ravel() for P in (P2, P3))
    b = c3[0] / c3[3] - c2[0] / c2[3]
    assert colour.calibration.baseline_m == pytest.approx(b, rel=1e-9) and 0.52 < b < 0.55


def test_sequence_is_lazy(tmp_path, monkeypatch):
    for i in range(300):
        cv2.imwrite(str(tmp_path / f"{i:05d}.png"), np.full((4, 6), i % 256, np.uint8))
    calls = []
    real = cv2.imdecode
    monkeypatch.setattr(cv2, "imdecode", lambda *a: calls.append(a) or real(*a))
    s = load_sequence("folder", tmp_path)
    assert len(s) == 300 and len(calls) == 1  # one image read for the size
    assert s[299].left[0, 0] == 299 % 256 and len(calls) == 2


# ---------------------------------------------------------------- image folder (real)


def test_vpr_corridor_folder():
    path = shared_path("vpr_corridor", "query")
    s = load_sequence("folder", path)
    assert len(s) == 111 and s.calibration.image_size == (160, 120)
    np.testing.assert_allclose(s.calibration.K, [[192, 0, 80], [0, 192, 60], [0, 0, 1]])
    assert s[110].left.shape == (120, 160)
    assert s[110].source["left"].endswith("0000110.jpg")
    assert s.gt_poses is None and s.calibration.baseline_m is None
    given = load_sequence("folder", path, fx=100.0, fy=101.0, cx=79.5, cy=59.5, fps=5.0)
    np.testing.assert_allclose(given.calibration.K, [[100, 0, 79.5], [0, 101, 59.5], [0, 0, 1]])
    assert given[10].timestamp == pytest.approx(2.0)
    one = load_sequence("folder", path, fx=150.0)  # one focal length: square pixels
    np.testing.assert_allclose(one.calibration.K, [[150, 0, 80], [0, 150, 60], [0, 0, 1]])


def test_folder_with_right_and_pose_files(tmp_path):
    left, right = tmp_path / "left", tmp_path / "right"
    left.mkdir(), right.mkdir()
    for i in range(3):
        cv2.imwrite(str(left / f"img_{i * 5}.png"), np.full((4, 6), i, np.uint8))
        cv2.imwrite(str(right / f"img_{i * 5}.png"), np.full((4, 6), 10 + i, np.uint8))
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[:, :3, 3] = np.arange(9).reshape(3, 3)
    (tmp_path / "p.txt").write_text("\n".join(" ".join(map(str, T[:3].ravel())) for T in poses))
    tum = "# t x y z qx qy qz qw\n" + "\n".join(
        f"{0.5 * i} {T[0, 3]} {T[1, 3]} {T[2, 3]} 0 0 0 1" for i, T in enumerate(poses)
    )
    (tmp_path / "p.tum").write_text(tum)
    s = load_sequence("folder", left, right="right", poses=tmp_path / "p.txt", baseline_m=0.2)
    assert [f.left[0, 0] for f in s] == [0, 1, 2]  # natural order: img_5 before img_10
    assert [f.right[0, 0] for f in s] == [10, 11, 12]
    np.testing.assert_allclose(s.gt_poses, poses)
    t = load_sequence("folder", left, poses=tmp_path / "p.tum")
    np.testing.assert_allclose(t.gt_poses, poses)
    np.testing.assert_allclose(t.timestamps, [0.0, 0.5, 1.0])


# ---------------------------------------------------------------- EuRoC (real)


def test_euroc_loop_pairs():
    path = shared_path("euroc_loop_pairs")
    s = load_sequence("euroc", path)
    assert len(s) == 4 and s.fps == 20.0
    c = s.calibration
    assert c.image_size == (752, 480)
    assert c.K[0, 0] == pytest.approx(c.K[1, 1]) and 400 < c.fx < 460
    assert 300 < c.cx < 450 and 200 < c.cy < 300
    left, right = (
        read_sensor_yaml(path / "sensorLeft.yaml"),
        read_sensor_yaml(path / "sensorRight.yaml"),
    )
    np.testing.assert_allclose(left.K[0], [458.654, 0, 367.215])
    # rectification keeps the distance between the optical centres
    b_ref = np.linalg.norm(left.T_BS[:3, 3] - right.T_BS[:3, 3])
    assert c.baseline_m == pytest.approx(b_ref, rel=1e-6) and 0.10 < b_ref < 0.12
    body = read_body_poses(path / "body_poses_tum.txt")
    np.testing.assert_allclose(s.timestamps[0], body["img_0"][0] * 1e-9)
    poses = s.gt_poses
    for k in range(4):  # the rectified camera centre is the raw left camera centre
        centre = body[f"img_{k}"][1] @ left.T_BS[:, 3]
        np.testing.assert_allclose(poses[k, :, 3], centre, atol=1e-12)

    def angle(a, b):
        R = poses[a, :3, :3].T @ poses[b, :3, :3]
        return np.degrees(np.arccos((np.trace(R) - 1) / 2))

    assert angle(0, 1) == pytest.approx(37.5, abs=0.1)  # docs/RESULTS.md figures
    assert angle(2, 3) == pytest.approx(15.6, abs=0.1)
    assert angle(0, 2) > 140


def test_euroc_pose_convention_matches_rectified_pixels():
    """A world point projected with (K_rect, gt_pose) lands where the raw camera model puts it
    after undistort-and-rectify, so gt_pose really is the rectified left camera's pose."""
    path = shared_path("euroc_loop_pairs")
    s = load_sequence("euroc", path)
    left, right = (
        read_sensor_yaml(path / "sensorLeft.yaml"),
        read_sensor_yaml(path / "sensorRight.yaml"),
    )
    rect = StereoRectifier.from_cameras(left, right)
    T_W_raw = read_body_poses(path / "body_poses_tum.txt")["img_0"][1] @ left.T_BS
    pts_cam = np.array([[0.5, -0.3, 3.0], [-1.0, 0.6, 4.0], [0.1, 0.2, 2.0]])
    X_w = (T_W_raw[:3, :3] @ pts_cam.T).T + T_W_raw[:3, 3]
    raw_px, _ = cv2.projectPoints(pts_cam, np.zeros(3), np.zeros(3), left.K, left.dist)
    P1 = np.hstack([rect.K, np.zeros((3, 1))])
    expected = cv2.undistortPoints(raw_px, left.K, left.dist, R=rect.R_left, P=P1).reshape(-1, 2)
    T_rect_W = np.linalg.inv(s.gt_poses[0])
    x = (s.calibration.K @ ((T_rect_W[:3, :3] @ X_w.T).T + T_rect_W[:3, 3]).T).T
    np.testing.assert_allclose(x[:, :2] / x[:, 2:], expected, atol=0.05)


def _orb_vertical_offsets(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    orb = cv2.ORB_create(1500)
    ka, da = orb.detectAndCompute(a, None)
    kb, db = orb.detectAndCompute(b, None)
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(da, db)
    d = np.array([np.subtract(ka[m.queryIdx].pt, kb[m.trainIdx].pt) for m in matches])
    d = d[(np.abs(d[:, 1]) < 25) & (d[:, 0] > -2) & (d[:, 0] < 150)]
    return np.abs(d[:, 1])


def test_euroc_images_are_rectified():
    s = load_sequence("euroc", shared_path("euroc_loop_pairs"))
    frame = s[0]
    assert frame.left.shape == (480, 752) and frame.right.shape == (480, 752)
    dy = _orb_vertical_offsets(frame.left, frame.right)
    raw = _orb_vertical_offsets(read_grey(frame.source["left"]), read_grey(frame.source["right"]))
    assert len(dy) > 300 and np.median(dy) < 0.5  # epipolar lines are image rows
    assert np.median(raw) > 5  # the raw pair is not (so the test can fail)


def test_euroc_asl_layout_matches_snippet(tmp_path):
    src = shared_path("euroc_loop_pairs")
    body = read_body_poses(src / "body_poses_tum.txt")
    mav = tmp_path / "mav0"
    gt_rows = []
    for cam, side, yaml_name in (
        ("cam0", "left", "sensorLeft.yaml"),
        ("cam1", "right", "sensorRight.yaml"),
    ):
        (mav / cam / "data").mkdir(parents=True)
        shutil.copy(src / yaml_name, mav / cam / "sensor.yaml")
        rows = ["#timestamp [ns],filename"]
        for k in range(4):
            ts = body[f"img_{k}"][0]
            shutil.copy(src / f"{side}_img_{k}.png", mav / cam / "data" / f"{ts}.png")
            rows.append(f"{ts},{ts}.png")
        late = max(b[0] for b in body.values()) + 10**9  # an image after the ground truth ends
        shutil.copy(src / f"{side}_img_0.png", mav / cam / "data" / f"{late}.png")
        rows.append(f"{late},{late}.png")
        (mav / cam / "data.csv").write_text("\n".join(rows) + "\n")
    from scipy.spatial.transform import Rotation

    for ts, T in sorted(body.values(), key=lambda v: v[0]):
        q = Rotation.from_matrix(T[:3, :3]).as_quat()  # x y z w -> EuRoC writes w x y z
        for dt in (-1_000_000, 1_000_000):
            gt_rows.append([ts + dt, *T[:3, 3], q[3], q[0], q[1], q[2]] + [0.0] * 9)
    gt = mav / "state_groundtruth_estimate0"
    gt.mkdir()
    (gt / "data.csv").write_text(
        "#timestamp,p...\n" + "\n".join(",".join(str(v) for v in row) for row in gt_rows) + "\n"
    )
    asl = load_sequence("euroc", tmp_path)
    snippet = load_sequence("euroc", src)
    assert len(asl) == 5
    order = np.argsort(snippet.timestamps)  # ASL frames come in time order
    np.testing.assert_allclose(asl.timestamps[:4], snippet.timestamps[order])
    np.testing.assert_allclose(asl.gt_poses[:4], snippet.gt_poses[order], atol=1e-6)
    np.testing.assert_array_equal(asl[0].left, snippet[int(order[0])].left)
    assert asl[4].gt_pose is None and asl[3].gt_pose is not None


# ---------------------------------------------------------------- LiDAR (real)


def test_kaist03_scans():
    path = shared_path("lidar_kaist03")
    s = load_sequence("scans", path)
    assert len(s) == 21
    rows = np.loadtxt(path / "optimized_poses.txt")[:21].reshape(-1, 3, 4)
    np.testing.assert_allclose(s.gt_poses[:, :3], rows)
    np.testing.assert_allclose(s.timestamps, np.loadtxt(path / "times.txt")[:21])
    steps = np.linalg.norm(np.diff(s.gt_poses[:, :3, 3], axis=0), axis=1)
    assert np.all((steps > 0.5) & (steps < 2.0))  # keyframes about 1 m apart (docs/RESULTS.md)
    np.testing.assert_allclose(s.calibration.T_cam_lidar, np.eye(4))
    frame = s[20]
    assert frame.left.shape == (0, 0) and frame.right is None
    assert frame.lidar.dtype == np.float32 and frame.lidar.shape[1] == 4
    sizes = [len(read_pcd(p)) for p in sorted((path / "Scans").glob("*.pcd"))]
    assert all(30_000 < n < 45_000 for n in sizes)
    assert frame.lidar.shape[0] == sizes[20]


def test_pcd_matches_open3d():
    o3d = pytest.importorskip("open3d")
    pcd = shared_path("lidar_kaist03", "Scans", "000000.pcd")
    ours = read_scan(pcd)
    ref = o3d.t.io.read_point_cloud(str(pcd))
    xyz = ref.point.positions.numpy()
    assert ours.shape == (37101, 4)
    np.testing.assert_array_equal(ours[:, :3], xyz)
    np.testing.assert_array_equal(ours[:, 3], ref.point.intensity.numpy().ravel())
    assert ours[:, 3].std() > 0


def test_kitti_bin_scans():
    path = shared_path("lidar_kitti_scans")
    raw = np.fromfile(path / "000000.bin", dtype=np.float32).reshape(-1, 4)
    ours = read_kitti_bin(path / "000000.bin")
    assert ours.shape == (124_668, 4) and ours.dtype == np.float32
    np.testing.assert_array_equal(ours, raw)
    s = load_sequence("scans", path)
    assert len(s) == 2 and s.gt_poses is None and len(s[1].lidar) == 124_605
    r = np.linalg.norm(ours[:, :2], axis=1)
    assert 0 <= ours[:, 3].min() and ours[:, 3].max() <= 1 and r.max() < 130  # HDL-64 ranges


def test_pcd_ascii_and_field_orders(tmp_path):
    rng = np.random.default_rng(1)
    pts = rng.normal(0, 5, (50, 4)).astype(np.float32)
    dt = np.dtype([("intensity", "<f4"), ("ring", "<u2"), ("z", "<f8"), ("x", "<f4"), ("y", "<f4")])
    data = np.zeros(50, dtype=dt)
    data["x"], data["y"], data["z"], data["intensity"] = pts.T
    data["ring"] = np.arange(50)
    fields = [("intensity", "F", 4), ("ring", "U", 2), ("z", "F", 8), ("x", "F", 4), ("y", "F", 4)]
    for mode in ("binary", "ascii"):
        write_pcd(tmp_path / f"{mode}.pcd", fields, data, mode)
        np.testing.assert_array_equal(read_scan(tmp_path / f"{mode}.pcd"), pts)
    data["x"][3] = np.nan  # PCL's invalid point is dropped
    write_pcd(tmp_path / "nan.pcd", fields, data)
    np.testing.assert_array_equal(read_pcd(tmp_path / "nan.pcd"), np.delete(pts, 3, axis=0))
    xyz = np.zeros(5, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    xyz["x"] = 1.0
    write_pcd(tmp_path / "xyz.pcd", [("x", "F", 4), ("y", "F", 4), ("z", "F", 4)], xyz)
    np.testing.assert_array_equal(read_pcd(tmp_path / "xyz.pcd")[:, [0, 3]], [[1, 0]] * 5)


# ---------------------------------------------------------------- loop ground truth (real)


def test_kitti00_loop_matrix():
    path = shared_path("loop_ground_truth", "groundTruthKITTI00.mat")
    m = load_loop_matrix(path, n_frames=4541)
    assert m.shape == (4541, 4541) and m.dtype == np.uint8
    assert int(m.sum()) == 34_648 and len(query_frames(m)) == 851
    pairs = loop_pairs(m)
    assert pairs.shape == (34_648, 2) and np.all(pairs[:, 0] > pairs[:, 1])
    with pytest.raises(DatasetError, match="4541"):
        load_loop_matrix(path, n_frames=4000)


def test_all_loop_files_load():
    folder = shared_path("loop_ground_truth")
    sizes = {
        "CityCentre": 1237,
        "EuRoc": 2273,
        "KITTI02": 4661,
        "KITTI05": 2761,
        "KITTI06": 1101,
        "Lip6O": 1063,
        "Malaga6L": 3474,
        "NC": 2624,
    }
    for name, n in sizes.items():
        m = load_loop_matrix(folder / f"groundTruth{name}.mat")
        assert m.shape == (n, n) and m.sum() > 1000 and not np.triu(m).any()


def test_loop_matrix_orientation_and_formats(tmp_path):
    lower = np.zeros((6, 6), np.uint8)
    lower[4, 1] = lower[5, 0] = 1
    np.save(tmp_path / "upper.npy", lower.T.astype(bool))
    np.testing.assert_array_equal(load_loop_matrix(tmp_path / "upper.npy"), lower)
    np.save(tmp_path / "sym.npy", (lower | lower.T).astype(np.float64))
    np.testing.assert_array_equal(load_loop_matrix(tmp_path / "sym.npy"), lower)
    (tmp_path / "pairs.txt").write_text("# query match\n4 1\n0 5\n")
    np.testing.assert_array_equal(load_loop_matrix(tmp_path / "pairs.txt", n_frames=6), lower)
    np.testing.assert_array_equal(loop_pairs(lower), [[4, 1], [5, 0]])
    np.testing.assert_array_equal(query_frames(lower), [4, 5])


def test_loops_from_poses_against_brute_force():
    poses = np.tile(np.eye(4), (60, 1, 1))
    rng = np.random.default_rng(3)
    poses[:, :3, 3] = rng.uniform(0, 20, (60, 3))
    from scipy.spatial.transform import Rotation

    poses[:, :3, :3] = Rotation.random(60, random_state=4).as_matrix()
    m = loops_from_poses(poses, max_distance_m=6.0, max_angle_deg=70.0, min_gap_frames=5)
    ref = np.zeros_like(m)
    for i in range(60):
        for j in range(i - 4):
            close = np.linalg.norm(poses[i, :3, 3] - poses[j, :3, 3]) <= 6.0
            cos = poses[i, :3, 2] @ poses[j, :3, 2]
            ref[i, j] = close and cos >= np.cos(np.radians(70.0))
    assert ref.sum() > 10
    np.testing.assert_array_equal(m, ref)


def test_loops_from_kitti00_poses_agree_with_hand_labels():
    m = load_loop_matrix(shared_path("loop_ground_truth", "groundTruthKITTI00.mat"))
    from slam.trajectory import read_kitti_poses

    gt = read_kitti_poses(shared_path("kitti00_trajectories", "KITTI_00_gt.txt"))
    pairs = loop_pairs(m)
    dist = np.linalg.norm(gt[pairs[:, 0], :3, 3] - gt[pairs[:, 1], :3, 3], axis=1)
    assert np.median(dist) < 10 and np.percentile(dist, 99) < 30  # same frame indexing
    auto = loops_from_poses(gt, max_distance_m=5.0, max_angle_deg=30.0, min_gap_frames=100)
    precision = (auto & m).sum() / auto.sum()
    assert auto.sum() > 5000 and precision > 0.95


# ---------------------------------------------------------------- factory


def test_factory_registry_and_options(tmp_path):
    with pytest.raises(ValueError, match="unknown dataset kind"):
        load_sequence("nope", tmp_path)
    write_kitti_tree(tmp_path, n=1)
    with pytest.raises(ValueError, match="sequnce"):
        load_sequence("kitti", tmp_path, sequnce="00")
    seen = []

    def fake(path, *, flag=False):
        seen.append((path, flag))
        return load_sequence("kitti", path)

    register_loader("fake_kind", fake)
    assert len(load_sequence("fake_kind", tmp_path, flag=True)) == 1
    assert seen == [(tmp_path, True)]
    with pytest.raises(DatasetError, match="07: KITTI sequence folder not found"):
        load_sequence("kitti", tmp_path, sequence="07")


def test_sensor_yaml_with_opencv_tags(tmp_path):
    src = shared_path("euroc_loop_pairs", "sensorLeft.yaml")
    text = src.read_text().replace("T_BS:\n", "T_BS: !!opencv-matrix\n  dt: d\n")
    (tmp_path / "tagged.yaml").write_text(text)
    tagged, plain = read_sensor_yaml(tmp_path / "tagged.yaml"), read_sensor_yaml(src)
    np.testing.assert_array_equal(tagged.T_BS, plain.T_BS)
    assert plain.T_BS[0, 3] == pytest.approx(-0.0216401454975)
    np.testing.assert_allclose(plain.dist, [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05])
    assert plain.resolution == (752, 480) and plain.rate_hz == 20
