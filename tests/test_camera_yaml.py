"""`--camera FILE`: Kalibr, OpenCV/ROS and ORB-SLAM camera YAMLs give the folder loader the
same intrinsics and baseline as KITTI seq1's calib.txt does the `kitti` loader."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import shared_path

from slam.datasets import load_sequence
from slam.datasets.camera_yaml import read_camera_yaml


@pytest.fixture(scope="module")
def seq1():
    path = shared_path("kitti_stereo_snippets", "seq1")
    return path, load_sequence("kitti", path).calibration


def _styles(fx, fy, cx, cy, b, w, h) -> dict[str, str]:
    return {
        "kalibr": (
            "cam0:\n  camera_model: pinhole\n  intrinsics: [{fx!r}, {fy!r}, {cx!r}, {cy!r}]\n"
            "  distortion_model: radtan\n  distortion_coeffs: [0.0, 0.0, 0.0, 0.0]\n"
            "  resolution: [{w}, {h}]\n  rostopic: /cam0/image_raw\n"
            "cam1:\n  camera_model: pinhole\n  intrinsics: [{fx!r}, {fy!r}, {cx!r}, {cy!r}]\n"
            "  distortion_coeffs: [0.0, 0.0, 0.0, 0.0]\n  resolution: [{w}, {h}]\n"
            "  T_cn_cnm1:\n  - [1.0, 0.0, 0.0, {mb!r}]\n  - [0.0, 1.0, 0.0, 0.0]\n"
            "  - [0.0, 0.0, 1.0, 0.0]\n  - [0.0, 0.0, 0.0, 1.0]\n"),
        "opencv": (
            "%YAML:1.0\n---\nimage_width: {w}\nimage_height: {h}\n"
            "camera_matrix: !!opencv-matrix\n  rows: 3\n  cols: 3\n  dt: d\n"
            "  data: [{fx!r}, 0., {cx!r}, 0., {fy!r}, {cy!r}, 0., 0., 1.]\n"
            "distortion_coefficients: !!opencv-matrix\n  rows: 1\n  cols: 5\n  dt: d\n"
            "  data: [0., 0., 0., 0., 0.]\n"),
        "ros_right": (
            "image_width: {w}\nimage_height: {h}\ncamera_name: right\n"
            "camera_matrix:\n  rows: 3\n  cols: 3\n  data: [{fx!r}, 0, {cx!r}, 0, {fy!r}, {cy!r},"
            " 0, 0, 1]\ndistortion_model: plumb_bob\ndistortion_coefficients:\n  rows: 1\n"
            "  cols: 5\n  data: [-0.3, 0.1, 0, 0, 0]\nprojection_matrix:\n  rows: 3\n  cols: 4\n"
            "  data: [{fx!r}, 0, {cx!r}, {p03!r}, 0, {fy!r}, {cy!r}, 0, 0, 0, 1, 0]\n"),
        "orbslam": (
            "%YAML:1.0\nCamera.fx: {fx!r}\nCamera.fy: {fy!r}\nCamera.cx: {cx!r}\n"
            "Camera.cy: {cy!r}\nCamera.k1: 0.0\nCamera.k2: 0.0\nCamera.p1: 0.0\n"
            "Camera.p2: 0.0\nCamera.width: {w}\nCamera.height: {h}\nCamera.fps: 10.0\n"
            "Camera.bf: {bf!r}\n"),
    }


@pytest.mark.parametrize("style", ["kalibr", "opencv", "ros_right", "orbslam"])
def test_camera_yaml_styles_match_kitti_calib(seq1, tmp_path, style):
    path, cal = seq1
    w, h = cal.image_size
    text = _styles(cal.fx, cal.fy, cal.cx, cal.cy, cal.baseline_m, w, h)[style].format(
        fx=cal.fx, fy=cal.fy, cx=cal.cx, cy=cal.cy, w=w, h=h, mb=-cal.baseline_m,
        p03=-cal.fx * cal.baseline_m, bf=cal.fx * cal.baseline_m)
    cam_file = tmp_path / f"{style}.yaml"
    cam_file.write_text(text)
    cam = read_camera_yaml(cam_file)
    np.testing.assert_allclose(cam.K, cal.K, rtol=0, atol=1e-12)
    if style == "opencv":  # one camera, no stereo
        assert cam.baseline_m is None
    else:
        assert cam.baseline_m == pytest.approx(cal.baseline_m, rel=1e-12)
    seq = load_sequence("folder", path / "image_l", right=path / "image_r", camera_file=cam_file)
    np.testing.assert_allclose(seq.calibration.K, cal.K, rtol=0, atol=1e-12)
    assert seq.calibration.baseline_m == cam.baseline_m
    # explicit options win over the file
    seq = load_sequence("folder", path / "image_l", camera_file=cam_file, fx=500.0,
                        baseline_m=0.3)
    assert seq.calibration.fx == 500.0 and seq.calibration.fy == cal.fy
    assert seq.calibration.baseline_m == 0.3


def _euroc_camchain(tmp_path):
    """The EuRoC pair's sensor files written as one Kalibr camchain (cam1 from cam0 =
    T_BS_right^-1 T_BS_left), the raw images linked into left/ and right/ folders and the raw
    left camera's poses (body pose x T_BS_left) in a KITTI file."""
    from slam.datasets.euroc import read_body_poses, read_sensor_yaml
    from slam.trajectory import write_kitti_poses

    root = shared_path("euroc_loop_pairs")
    left, right = (read_sensor_yaml(root / f"sensor{s}.yaml") for s in ("Left", "Right"))
    T = np.linalg.inv(right.T_BS) @ left.T_BS

    def cam(c, extra=""):
        k = [float(c.K[0, 0]), float(c.K[1, 1]), float(c.K[0, 2]), float(c.K[1, 2])]
        return (f"  camera_model: pinhole\n  intrinsics: {k}\n  distortion_model: radtan\n"
                "  distortion_coeffs: "
                f"{[float(v) for v in c.dist]}\n  resolution: [{c.resolution[0]}, "
                f"{c.resolution[1]}]\n{extra}")

    rows = "".join(f"  - {[float(v) for v in row]}\n" for row in T)
    (tmp_path / "camchain.yaml").write_text("cam0:\n" + cam(left) + "cam1:\n"
                                            + cam(right, "  T_cn_cnm1:\n" + rows))
    for side, d in (("left", "l"), ("right", "r")):
        (tmp_path / d).mkdir()
        for k in range(4):
            (tmp_path / d / f"{k:06d}.png").symlink_to(root / f"{side}_img_{k}.png")
    body = read_body_poses(root / "body_poses_tum.txt")
    raw = np.stack([body[f"img_{k}"][1] @ left.T_BS for k in range(4)])
    write_kitti_poses(tmp_path / "poses.txt", raw)
    return root


def test_raw_kalibr_camchain_is_rectified_as_the_euroc_loader_does(tmp_path):
    """A raw stereo camchain (k1 = -0.28, cam1 rotated): the folder loader undistorts and
    rectifies like the EuRoC loader (the reference): the same K, baseline, pixels and the
    poses moved to the rectified left camera."""
    root = _euroc_camchain(tmp_path)
    euroc = load_sequence("euroc", root)
    folder = load_sequence("folder", tmp_path / "l", right=tmp_path / "r",
                           camera_file=tmp_path / "camchain.yaml", poses=tmp_path / "poses.txt")
    np.testing.assert_allclose(folder.calibration.K, euroc.calibration.K, atol=1e-9)
    assert folder.calibration.baseline_m == pytest.approx(euroc.calibration.baseline_m, abs=1e-12)
    for k in range(4):
        a, b = folder[k], euroc[k]
        assert np.array_equal(a.left, b.left) and np.array_equal(a.right, b.right)
        np.testing.assert_allclose(a.gt_pose, b.gt_pose, atol=1e-9)
    raw = load_sequence("folder", tmp_path / "l").__getitem__(0).left
    assert not np.array_equal(raw, folder[0].left)  # the images did change


def test_distorted_mono_camera_is_undistorted(tmp_path):
    """An OpenCV camera_info with K and D (no projection matrix): images undistorted with
    OpenCV's maps (alpha 0), the calibration is the new camera matrix."""
    import cv2

    root = shared_path("euroc_loop_pairs")
    (tmp_path / "l").mkdir()
    (tmp_path / "l" / "000000.png").symlink_to(root / "left_img_0.png")
    K = np.array([[458.654, 0, 367.215], [0, 457.296, 248.375], [0, 0, 1]])
    D = np.array([-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05])
    (tmp_path / "cam.yaml").write_text(
        "image_width: 752\nimage_height: 480\ncamera_matrix:\n  rows: 3\n  cols: 3\n  data: "
        f"{K.ravel().tolist()}\ndistortion_model: plumb_bob\ndistortion_coefficients:\n"
        f"  rows: 1\n  cols: 4\n  data: {D.tolist()}\n")
    seq = load_sequence("folder", tmp_path / "l", camera_file=tmp_path / "cam.yaml")
    new_K, _ = cv2.getOptimalNewCameraMatrix(K, D, (752, 480), 0)
    np.testing.assert_allclose(seq.calibration.K, new_K, atol=1e-9)
    raw = cv2.imread(str(root / "left_img_0.png"), cv2.IMREAD_GRAYSCALE)
    ref = cv2.undistort(raw, K, D, None, new_K)
    diff = np.abs(seq[0].left.astype(int) - ref.astype(int))
    assert np.median(diff) == 0 and diff.mean() < 1.0  # remap vs undistort: the same maps
