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

The folder loader reads images as they are, so they must be rectified / undistorted: without a
projection matrix any non-zero distortion coefficient is an error naming the file.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slam.datasets.base import DatasetError, read_opencv_yaml, yaml_matrix


@dataclass(frozen=True)
class CameraFile:
    """What a camera YAML gives: K, the stereo baseline (m, or None) and (w, h) if stated."""

    K: np.ndarray
    baseline_m: float | None
    image_size: tuple[int, int] | None
    style: str


def _K(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _no_distortion(path: Path, coeffs, key: str) -> None:
    if coeffs is None:
        return
    if isinstance(coeffs, dict):
        coeffs = coeffs.get("data")
    try:
        values = np.asarray(coeffs, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        raise DatasetError(path, f"{key} is not a list of numbers") from None
    if np.any(np.abs(values) > 1e-12):
        raise DatasetError(path, f"{key} {values.tolist()} is not zero: the folder loader reads "
                           "images as they are, so they must be undistorted / rectified first "
                           "(or give a projection_matrix of the rectified camera)")


def _size(data: dict, wkey: str, hkey: str) -> tuple[int, int] | None:
    if wkey in data and hkey in data:
        return int(data[wkey]), int(data[hkey])
    return None


def _kalibr_camera(path: Path, cam: dict, key: str) -> tuple[np.ndarray, tuple[int, int] | None]:
    model = str(cam.get("camera_model", "pinhole")).lower()
    if model != "pinhole":
        raise DatasetError(path, f"{key}.camera_model {model!r} is not supported (pinhole only)")
    fu, fv, pu, pv = yaml_matrix(path, cam["intrinsics"], 1, 4, f"{key}.intrinsics")[0]
    _no_distortion(path, cam.get("distortion_coeffs", cam.get("distortion_coefficients")),
                   f"{key}.distortion_coeffs")
    res = cam.get("resolution")
    return _K(fu, fv, pu, pv), None if res is None else (int(res[0]), int(res[1]))


def _kalibr(path: Path, data: dict) -> CameraFile:
    if not isinstance(data["cam0"], dict) or "intrinsics" not in data["cam0"]:
        raise DatasetError(path, "cam0 has no intrinsics")
    K, size = _kalibr_camera(path, data["cam0"], "cam0")
    baseline = None
    cam1 = data.get("cam1")
    if isinstance(cam1, dict):
        if "T_cn_cnm1" not in cam1:
            raise DatasetError(path, "cam1 has no T_cn_cnm1 (cam1 from cam0)")
        T = yaml_matrix(path, cam1["T_cn_cnm1"], 4, 4, "cam1.T_cn_cnm1")
        if np.abs(T[:3, :3] - np.eye(3)).max() > 1e-6 or np.abs(T[1:3, 3]).max() > 1e-6:
            raise DatasetError(path, "cam1.T_cn_cnm1 is not a rectified pair (rotation must be "
                               "the identity, translation along x only)")
        baseline = float(-T[0, 3])
    return CameraFile(K, baseline, size, "kalibr camchain")


def _opencv(path: Path, data: dict) -> CameraFile:
    size = _size(data, "image_width", "image_height")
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
    for dk in ("distortion_coefficients", "D", "dist_coeffs", "distCoeffs"):
        _no_distortion(path, data.get(dk), dk)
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
    if f"{prefix}.bf" in data:
        baseline = float(data[f"{prefix}.bf"]) / fx
    elif "Stereo.b" in data:
        baseline = float(data["Stereo.b"])
    size = _size(data, f"{prefix}.width", f"{prefix}.height") or _size(
        data, "Camera.width", "Camera.height")
    return CameraFile(_K(fx, fy, cx, cy), baseline, size, "orb-slam")


def read_camera_yaml(path: str | Path) -> CameraFile:
    """Intrinsics (and baseline) of a Kalibr, OpenCV/ROS or ORB-SLAM camera YAML."""
    path = Path(path)
    data = read_opencv_yaml(path)
    if "cam0" in data:
        cam = _kalibr(path, data)
    elif "intrinsics" in data:
        K, size = _kalibr_camera(path, data, "camera")
        cam = CameraFile(K, None, size, "kalibr camera")
    elif any(k in data for k in ("camera_matrix", "K", "cameraMatrix", "projection_matrix",
                                 "P", "P1")):
        cam = _opencv(path, data)
    elif "Camera.fx" in data or "Camera1.fx" in data:
        cam = _orbslam(path, data, "Camera" if "Camera.fx" in data else "Camera1")
    else:
        raise DatasetError(path, "no camera found: expected a Kalibr (cam0 / intrinsics), "
                           "OpenCV (camera_matrix / projection_matrix) or ORB-SLAM (Camera.fx) "
                           "camera yaml")
    K = cam.K
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise DatasetError(path, f"focal lengths must be positive, got fx={K[0, 0]}, "
                           f"fy={K[1, 1]}")
    if cam.baseline_m is not None and not (np.isfinite(cam.baseline_m) and cam.baseline_m > 0):
        raise DatasetError(path, f"stereo baseline {cam.baseline_m} m is not positive (is the "
                           "right camera's offset of the wrong sign, left and right swapped?)")
    return cam
