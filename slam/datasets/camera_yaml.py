"""Camera YAML files for the `folder` loader (`--camera FILE`): intrinsics and stereo baseline.

Accepted styles (the `%YAML:1.0` directive and `!!opencv-matrix` tags are tolerated):
- Kalibr camchain: `cam0: {camera_model: pinhole, intrinsics: [fu, fv, pu, pv],
  distortion_coeffs, resolution: [w, h]}`, optional `cam1` with `T_cn_cnm1` (cam1 from cam0,
  rectified: rotation = I, baseline = -T_cn_cnm1[0, 3]);
- Kalibr / EuRoC single camera: `intrinsics`, `distortion_coefficients`, `resolution` at the top;
- OpenCV / ROS camera_info: `camera_matrix` (or `K`), optional `projection_matrix` (or `P`, a
  rectified camera: K = P[:, :3], baseline = -P[0, 3] / P[0, 0] when non-zero), `P1`/`P2` of
  `cv::stereoRectify`, `distortion_coefficients` (or `D`), `image_width`, `image_height`;
- ORB-SLAM: `Camera.fx/fy/cx/cy` (or `Camera1.*`), `Camera.bf` (= baseline * fx) or `Stereo.b`,
  `Camera.width/height`.

Raw cameras: a Kalibr camera or camchain with radial-tangential distortion, or an unrectified
camchain (cam1 rotated, or with its own intrinsics), and an OpenCV / ROS file with `K` and
non-zero `D` but no projection matrix, give a `rectifier`: the folder loader undistorts (and
for a pair, stereo-rectifies, as the EuRoC loader does: `cv2.stereoRectify`, alpha 0) every
image, and the calibration is the rectified camera's. Other distortion models, and an ORB-SLAM
file with non-zero k1/k2/p1/p2, are refused naming the file: undistort first.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from slam.datasets.base import (
    DatasetError,
    check_focal,
    read_opencv_yaml,
    yaml_matrix,
    yaml_resolution,
)

RADTAN = ("radtan", "radial-tangential", "plumb_bob")


@dataclass(frozen=True)
class CameraFile:
    """What a camera YAML gives: K, the stereo baseline (m, or None) and (w, h) if stated.
    For a raw camera (distorted or an unrectified pair), K and the baseline are the
    rectified camera's, `rectifier(image, side)` makes the images to match, and
    `T_raw_rect` is the rectified left camera's pose in the raw one (ground-truth poses of
    the raw camera times it)."""

    K: np.ndarray
    baseline_m: float | None
    image_size: tuple[int, int] | None
    style: str
    rectifier: Callable[[np.ndarray, str], np.ndarray] | None = None
    T_raw_rect: np.ndarray | None = None


@dataclass(frozen=True)
class Undistorter:
    """Undistortion maps of one raw camera (alpha 0: valid pixels only, the input size)."""

    K: np.ndarray
    size: tuple[int, int]
    maps: tuple[np.ndarray, np.ndarray]

    @classmethod
    def from_camera(cls, K: np.ndarray, dist: np.ndarray, size: tuple[int, int]) -> Undistorter:
        new_K, _ = cv2.getOptimalNewCameraMatrix(K, dist, size, 0)
        return cls(new_K, size, cv2.initUndistortRectifyMap(K, dist, None, new_K, size,
                                                            cv2.CV_32FC1))

    def __call__(self, image: np.ndarray, side: str) -> np.ndarray:
        if (image.shape[1], image.shape[0]) != self.size:
            raise ValueError(f"{side} image is {image.shape[1]}x{image.shape[0]}, calibration "
                             f"expects {self.size[0]}x{self.size[1]}")
        return cv2.remap(image, *self.maps, cv2.INTER_LINEAR)


def _K(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _no_distortion(path: Path, coeffs, key: str) -> None:
    """ORB-SLAM's k1/k2/p1/p2: the folder loader does not undistort those."""
    values = _distortion(path, coeffs, key)
    if values is not None:
        raise DatasetError(path, f"{key} {values.tolist()} is not zero: undistort / rectify the "
                           "images first (or give a Kalibr / OpenCV camera file, which the "
                           "folder loader undistorts)")


def _size(path: Path, data: dict, wkey: str, hkey: str) -> tuple[int, int] | None:
    if wkey in data and hkey in data:
        return yaml_resolution(path, (data[wkey], data[hkey]), f"{wkey}/{hkey}")
    return None


def _distortion(path: Path, coeffs, key: str) -> np.ndarray | None:
    """Radial-tangential coefficients (4, 5 or 8 numbers), or None when absent or all zero."""
    if coeffs is None:
        return None
    if isinstance(coeffs, dict):
        coeffs = coeffs.get("data")
    try:
        values = np.asarray(coeffs, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        raise DatasetError(path, f"{key} is not a list of numbers") from None
    if values.size not in (4, 5, 8) or not np.isfinite(values).all():
        raise DatasetError(path, f"{key} must be 4, 5 or 8 finite numbers (radial-tangential), "
                           f"got {values.tolist()}")
    return values if np.any(np.abs(values) > 1e-12) else None


def _kalibr_camera(path: Path, cam: dict, key: str):
    """(K, (w, h) or None, radial-tangential coefficients or None) of one Kalibr camera."""
    model = str(cam.get("camera_model", "pinhole")).lower()
    if model != "pinhole":
        raise DatasetError(path, f"{key}.camera_model {model!r} is not supported (pinhole only)")
    fu, fv, pu, pv = yaml_matrix(path, cam["intrinsics"], 1, 4, f"{key}.intrinsics")[0]
    dkey = "distortion_coeffs" if "distortion_coeffs" in cam else "distortion_coefficients"
    dist = _distortion(path, cam.get(dkey), f"{key}.{dkey}")
    dmodel = str(cam.get("distortion_model", "radtan")).lower()
    if dist is not None and dmodel not in RADTAN:
        raise DatasetError(path, f"{key}.distortion_model {dmodel!r} is not supported "
                           "(radtan only): undistort the images first")
    res = cam.get("resolution")
    size = None if res is None else yaml_resolution(path, res, f"{key}.resolution")
    return _K(fu, fv, pu, pv), size, dist


def _raw_size(path: Path, size, what: str) -> tuple[int, int]:
    if size is None:
        raise DatasetError(path, f"{what}: the resolution is needed to undistort / rectify")
    return size


def _undistorted(path: Path, K, size, dist, style: str) -> CameraFile:
    und = Undistorter.from_camera(K, dist, _raw_size(path, size, "a distorted camera"))
    return CameraFile(und.K, None, size, f"{style}, undistorted", und, np.eye(4))


def _kalibr(path: Path, data: dict) -> CameraFile:
    if not isinstance(data["cam0"], dict) or "intrinsics" not in data["cam0"]:
        raise DatasetError(path, "cam0 has no intrinsics")
    K, size, dist = _kalibr_camera(path, data["cam0"], "cam0")
    cam1 = data.get("cam1")
    if not isinstance(cam1, dict):
        if dist is not None:
            return _undistorted(path, K, size, dist, "kalibr camchain")
        return CameraFile(K, None, size, "kalibr camchain")
    if "T_cn_cnm1" not in cam1:
        raise DatasetError(path, "cam1 has no T_cn_cnm1 (cam1 from cam0)")
    if "intrinsics" not in cam1:
        raise DatasetError(path, "cam1 has no intrinsics")
    K1, size1, dist1 = _kalibr_camera(path, cam1, "cam1")
    if size is not None and size1 is not None and size1 != size:
        raise DatasetError(path, f"cam0 is {size[0]}x{size[1]}, cam1 {size1[0]}x{size1[1]}")
    T = yaml_matrix(path, cam1["T_cn_cnm1"], 4, 4, "cam1.T_cn_cnm1")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-3 or np.linalg.det(R) < 0:
        raise DatasetError(path, "cam1.T_cn_cnm1 rotation is not orthonormal")
    rectified = (np.abs(R - np.eye(3)).max() <= 1e-6 and np.abs(T[1:3, 3]).max() <= 1e-6
                 and np.abs(K1 - K).max() <= 1e-6)
    if rectified and dist is None and dist1 is None:
        return CameraFile(K, float(-T[0, 3]), size, "kalibr camchain")
    from slam.datasets.euroc import CameraModel, StereoRectifier

    size = _raw_size(path, size or size1, "a raw stereo pair")
    zero = np.zeros(4)
    rect = StereoRectifier.from_cameras(
        CameraModel(K, zero if dist is None else dist, np.eye(4), size, 0.0),
        CameraModel(K1, zero if dist1 is None else dist1, np.linalg.inv(T), size, 0.0))
    return CameraFile(rect.K, rect.baseline_m, size, "kalibr camchain, rectified", rect,
                      rect.T_left_rect())


def _opencv(path: Path, data: dict) -> CameraFile:
    size = _size(path, data, "image_width", "image_height")
    for pk in ("P1", "projection_matrix", "P"):
        if pk in data:
            P = yaml_matrix(path, data[pk], 3, 4, pk)
            baseline = None
            if pk == "P1" and "P2" in data:
                P2 = yaml_matrix(path, data["P2"], 3, 4, "P2")
                baseline = float(-P2[0, 3] / P2[0, 0])
            elif abs(P[0, 3]) > 1e-12:
                baseline = float(-P[0, 3] / P[0, 0])
            return CameraFile(P[:, :3].copy(), baseline, size, f"opencv ({pk})")
    key = next(k for k in ("camera_matrix", "K", "cameraMatrix") if k in data)
    K = yaml_matrix(path, data[key], 3, 3, key)
    dk = next((k for k in ("distortion_coefficients", "D", "dist_coeffs", "distCoeffs")
               if k in data), None)
    dist = None if dk is None else _distortion(path, data[dk], dk)
    model = str(data.get("distortion_model", "plumb_bob")).lower()
    if dist is not None and model not in RADTAN:
        raise DatasetError(path, f"distortion_model {model!r} is not supported (plumb_bob / "
                           "radtan only): undistort the images first")
    if dist is not None:
        return _undistorted(path, K, size, dist, f"opencv ({key})")
    return CameraFile(K, None, size, f"opencv ({key})")


def _orbslam(path: Path, data: dict, prefix: str) -> CameraFile:
    try:
        fx, fy, cx, cy = (float(data[f"{prefix}.{k}"]) for k in ("fx", "fy", "cx", "cy"))
    except KeyError as exc:
        raise DatasetError(path, f"missing key {exc.args[0]!r}") from None
    except (TypeError, ValueError):
        raise DatasetError(path, f"{prefix}.fx/fy/cx/cy must be numbers") from None
    _no_distortion(path, [data.get(f"{prefix}.{k}", 0.0) for k in ("k1", "k2", "p1", "p2")],
                   f"{prefix}.k1/k2/p1/p2")
    baseline = None
    try:
        if f"{prefix}.bf" in data:
            baseline = float(data[f"{prefix}.bf"]) / fx
        elif "Stereo.b" in data:
            baseline = float(data["Stereo.b"])
    except (TypeError, ValueError):
        raise DatasetError(path, f"{prefix}.bf / Stereo.b must be a number") from None
    size = _size(path, data, f"{prefix}.width", f"{prefix}.height") or _size(
        path, data, "Camera.width", "Camera.height")
    return CameraFile(_K(fx, fy, cx, cy), baseline, size, "orb-slam")


def read_camera_yaml(path: str | Path) -> CameraFile:
    """Intrinsics (and baseline) of a Kalibr, OpenCV/ROS or ORB-SLAM camera YAML."""
    path = Path(path)
    data = read_opencv_yaml(path)
    if "cam0" in data:
        cam = _kalibr(path, data)
    elif "intrinsics" in data:
        K, size, dist = _kalibr_camera(path, data, "camera")
        cam = (CameraFile(K, None, size, "kalibr camera") if dist is None
               else _undistorted(path, K, size, dist, "kalibr camera"))
    elif any(k in data for k in ("camera_matrix", "K", "cameraMatrix", "projection_matrix",
                                 "P", "P1")):
        cam = _opencv(path, data)
    elif "Camera.fx" in data or "Camera1.fx" in data:
        cam = _orbslam(path, data, "Camera" if "Camera.fx" in data else "Camera1")
    else:
        raise DatasetError(path, "no camera found: expected a Kalibr (cam0 / intrinsics), "
                           "OpenCV (camera_matrix / projection_matrix) or ORB-SLAM (Camera.fx) "
                           "camera yaml")
    check_focal(path, cam.K)
    if cam.baseline_m is not None and not (np.isfinite(cam.baseline_m) and cam.baseline_m > 0):
        raise DatasetError(path, f"stereo baseline {cam.baseline_m} m is not positive (is the "
                           "right camera's offset of the wrong sign, left and right swapped?)")
    return cam
