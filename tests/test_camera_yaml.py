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
