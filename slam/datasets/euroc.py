"""EuRoC raw stereo -> undistorted, stereo-rectified grey frames with ground-truth poses.

Two layouts:
- snippet (e.g. ../shared/data/euroc_loop_pairs): `left_img_K.png`, `right_img_K.png`,
  `sensorLeft.yaml`, `sensorRight.yaml`, optional `body_poses_tum.txt` with rows
  `stem timestamp_ns tx ty tz qx qy qz qw` (body/IMU pose in the world).
- ASL: `mav0/cam0|cam1/{sensor.yaml,data.csv,data/*.png}` and optionally
  `mav0/state_groundtruth_estimate0/data.csv` (interpolated to the camera times).

Frames (conventions used throughout): EuRoC's `T_BS` maps sensor (camera) coordinates into
the body frame, `p_B = T_BS p_S`. The stereo extrinsic given to OpenCV is
`T_right_left = inv(T_BS_right) @ T_BS_left`. `cv2.stereoRectify` returns R1 with
`x_rect = R1 x_left`, so the rectified left camera has `T_left_rect = [R1^T | 0]`, and a
frame's ground truth is `T_W_rect = T_W_B @ T_BS_left @ [R1^T | 0]`. Rectification uses
alpha = 0 (only valid pixels) and keeps the input size; K is P1[:, :3], the baseline
`-P2[0, 3] / P2[0, 0]`.
"""

from __future__ import annotations

import csv
import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from slam.datasets.base import (
    Calibration,
    DatasetError,
    check_focal,
    read_opencv_yaml,
    yaml_matrix,
    yaml_resolution,
)
from slam.datasets.folder import FileSequence
from slam.datasets.images import natural_key
from slam.trajectory import check_increasing

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CameraModel:
    """One raw pinhole camera: K, radial-tangential coefficients, T_BS, (w, h), rate."""

    K: np.ndarray
    dist: np.ndarray
    T_BS: np.ndarray
    resolution: tuple[int, int]
    rate_hz: float


def read_sensor_yaml(path: str | Path) -> CameraModel:
    """Parse an EuRoC/Kalibr camera `sensor.yaml` (the `%YAML:1.0` directive is tolerated)."""
    path = Path(path)
    data = read_opencv_yaml(path)
    for key in ("intrinsics", "distortion_coefficients", "T_BS", "resolution"):
        if key not in data:
            raise DatasetError(path, f"missing key {key!r}")
    model = str(data.get("distortion_model", "radial-tangential")).lower()
    if model not in ("radial-tangential", "radtan", "plumb_bob"):
        raise DatasetError(path, f"unsupported distortion_model {model!r} (radial-tangential)")
    camera_model = str(data.get("camera_model", "pinhole")).lower()
    if camera_model != "pinhole":
        raise DatasetError(path, f"unsupported camera_model {camera_model!r} (pinhole only)")
    fu, fv, cu, cv = yaml_matrix(path, data["intrinsics"], 1, 4, "intrinsics")[0]
    try:
        dist = np.asarray(data["distortion_coefficients"], dtype=np.float64).ravel()
    except (TypeError, ValueError):
        dist = np.array([np.nan])
    if dist.size not in (4, 5) or not np.isfinite(dist).all():
        raise DatasetError(path, "distortion_coefficients must be 4 or 5 finite numbers")
    T_BS = yaml_matrix(path, data["T_BS"], 4, 4, "T_BS")
    R = T_BS[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-3 or np.linalg.det(R) < 0:
        raise DatasetError(path, "T_BS rotation is not orthonormal")
    w, h = yaml_resolution(path, data["resolution"], "resolution")
    K = check_focal(path, np.array([[fu, 0.0, cu], [0.0, fv, cv], [0.0, 0.0, 1.0]]))
    return CameraModel(K, dist, T_BS, (w, h), float(data.get("rate_hz", 20.0)))


@dataclass(frozen=True)
class StereoRectifier:
    """Undistort-and-rectify maps for a raw stereo pair (see the module docstring)."""

    K: np.ndarray
    baseline_m: float
    R_left: np.ndarray
    size: tuple[int, int]
    maps: dict[str, tuple[np.ndarray, np.ndarray]]

    @classmethod
    def from_cameras(cls, left: CameraModel, right: CameraModel) -> StereoRectifier:
        size = left.resolution
        T_rl = np.linalg.inv(right.T_BS) @ left.T_BS
        R1, R2, P1, P2, *_ = cv2.stereoRectify(
            left.K,
            left.dist,
            right.K,
            right.dist,
            size,
            T_rl[:3, :3],
            T_rl[:3, 3:].copy(),
            flags=cv2.CALIB_ZERO_DISPARITY,
            alpha=0,
        )
        maps = {
            side: cv2.initUndistortRectifyMap(cam.K, cam.dist, R, P, size, cv2.CV_32FC1)
            for side, cam, R, P in (("left", left, R1, P1), ("right", right, R2, P2))
        }
        return cls(P1[:, :3].copy(), float(-P2[0, 3] / P2[0, 0]), R1, size, maps)

    def T_left_rect(self) -> np.ndarray:
        """Pose of the rectified left camera in the raw left camera frame: [R1^T | 0]."""
        T = np.eye(4)
        T[:3, :3] = self.R_left.T
        return T

    def __call__(self, image: np.ndarray, side: str) -> np.ndarray:
        if (image.shape[1], image.shape[0]) != self.size:
            raise ValueError(
                f"{side} image is {image.shape[1]}x{image.shape[0]}, calibration expects "
                f"{self.size[0]}x{self.size[1]}"
            )
        mx, my = self.maps[side]
        return cv2.remap(image, mx, my, cv2.INTER_LINEAR)


def _pose(t: np.ndarray, q_xyzw: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(q_xyzw).as_matrix()
    T[:3, 3] = t
    return T


def read_body_poses(path: str | Path) -> dict[str, tuple[int, np.ndarray]]:
    """`stem timestamp_ns tx ty tz qx qy qz qw` rows -> {stem: (timestamp_ns, T_W_B)}."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "body pose file not found")
    out: dict[str, tuple[int, np.ndarray]] = {}
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        body = line.split("#", 1)[0].split()
        if not body:
            continue
        if len(body) != 9:
            raise DatasetError(path, f"line {lineno}: expected 9 fields, got {len(body)}")
        try:
            stamp = int(body[1])
            values = np.array([float(v) for v in body[2:]])
        except ValueError:
            raise DatasetError(path, f"line {lineno}: non-numeric value") from None
        if not np.isfinite(values).all():
            raise DatasetError(path, f"line {lineno}: NaN or infinite value")
        if abs(np.linalg.norm(values[3:]) - 1.0) > 1e-2:
            raise DatasetError(path, f"line {lineno}: quaternion is not unit length")
        out[body[0]] = (stamp, _pose(values[:3], values[3:]))
    return out


def _snippet_frames(path: Path) -> tuple[list[Path], list[Path], list[str]]:
    lefts = sorted(path.glob("left_*.png"), key=natural_key)
    if not lefts:
        raise DatasetError(path, "no left_*.png images (EuRoC snippet layout)")
    rights = [path / ("right_" + p.name[len("left_") :]) for p in lefts]
    for r in rights:
        if not r.is_file():
            raise DatasetError(r, "right image missing for its left image")
    return lefts, rights, [p.stem[len("left_") :] for p in lefts]


def _load_snippet(
    path: Path,
) -> tuple[list[Path], list[Path], np.ndarray, np.ndarray | None, CameraModel, CameraModel]:
    lefts, rights, stems = _snippet_frames(path)
    cam_l = read_sensor_yaml(path / "sensorLeft.yaml")
    cam_r = read_sensor_yaml(path / "sensorRight.yaml")
    pose_file = path / "body_poses_tum.txt"
    if not pose_file.is_file():
        return lefts, rights, np.arange(len(lefts)) / cam_l.rate_hz, None, cam_l, cam_r
    table = read_body_poses(pose_file)
    missing = [s for s in stems if s not in table]
    if missing:
        raise DatasetError(pose_file, f"no pose for image stem(s) {missing}")
    stamps = np.array([table[s][0] for s in stems], dtype=np.int64)
    return lefts, rights, stamps * 1e-9, np.stack([table[s][1] for s in stems]), cam_l, cam_r


def _read_csv_rows(path: Path) -> list[list[str]]:
    if not path.is_file():
        raise DatasetError(path, "csv file not found")
    with path.open(newline="") as fh:
        return [
            [c.strip() for c in row]
            for row in csv.reader(fh)
            if row and not row[0].lstrip().startswith("#")
        ]


def _camera_csv(cam_dir: Path) -> dict[str, int]:
    out = {}
    for k, row in enumerate(_read_csv_rows(cam_dir / "data.csv"), start=1):
        try:
            out[row[1]] = int(row[0])
        except (IndexError, ValueError):
            raise DatasetError(cam_dir / "data.csv", f"row {k}: expected 'timestamp,filename'")
    return out


def interpolate_ground_truth(path: Path, stamps_ns: np.ndarray) -> np.ndarray:
    """Body poses from `state_groundtruth_estimate0/data.csv` (t, p xyz, q wxyz, ...) at the
    given times; linear position, slerp rotation; NaN poses outside the ground-truth span."""
    rows = _read_csv_rows(path)
    try:
        table = np.array([[float(v) for v in row[:8]] for row in rows])
    except ValueError:
        raise DatasetError(path, "non-numeric ground-truth value") from None
    if table.ndim != 2 or table.shape[1] != 8 or len(table) < 2:
        raise DatasetError(path, "expected >= 2 rows of 'timestamp, px, py, pz, qw, qx, qy, qz'")
    if not np.isfinite(table).all():
        raise DatasetError(path, "NaN or infinite ground-truth value")
    check_increasing(path, table[:, 0], strict=True)  # Slerp needs strictly increasing times
    t0 = table[0, 0]
    t_gt = (table[:, 0] - t0) * 1e-9
    t = (stamps_ns.astype(np.float64) - t0) * 1e-9
    poses = np.full((len(t), 4, 4), np.nan)
    inside = (t >= t_gt[0]) & (t <= t_gt[-1])
    rot = Slerp(t_gt, Rotation.from_quat(table[:, [5, 6, 7, 4]]))(t[inside])
    poses[inside] = np.eye(4)
    poses[inside, :3, :3] = rot.as_matrix()
    for k in range(3):
        poses[inside, k, 3] = np.interp(t[inside], t_gt, table[:, 1 + k])
    return poses


def _load_asl(
    path: Path,
) -> tuple[list[Path], list[Path], np.ndarray, np.ndarray | None, CameraModel, CameraModel]:
    mav = path / "mav0" if (path / "mav0").is_dir() else path
    cam0, cam1 = mav / "cam0", mav / "cam1"
    left_csv, right_csv = _camera_csv(cam0), _camera_csv(cam1)
    names = sorted(set(left_csv) & set(right_csv), key=lambda n: left_csv[n])
    dropped = len(set(left_csv) ^ set(right_csv))
    if dropped:
        log.warning("%s: %d images without a stereo partner skipped", mav, dropped)
    if not names:
        raise DatasetError(cam0 / "data.csv", "no image listed in both cam0 and cam1")
    stamps = np.array([left_csv[n] for n in names], dtype=np.int64)
    gt_file = mav / "state_groundtruth_estimate0" / "data.csv"
    poses = interpolate_ground_truth(gt_file, stamps) if gt_file.is_file() else None
    return (
        [cam0 / "data" / n for n in names],
        [cam1 / "data" / n for n in names],
        stamps * 1e-9,
        poses,
        read_sensor_yaml(cam0 / "sensor.yaml"),
        read_sensor_yaml(cam1 / "sensor.yaml"),
    )


def load_euroc(
    path: str | Path, *, fps: float | None = None, name: str | None = None
) -> FileSequence:
    """EuRoC stereo (snippet or ASL layout), undistorted and rectified on access.

    Frames without ground truth (ASL, outside the ground-truth time span) have gt_pose None.
    Snippet frames keep the file order (img_0, img_1, ...), so their timestamps need not
    increase; ASL frames are in time order.
    fps: default the camera's rate_hz.
    """
    path = Path(path)
    if not path.is_dir():
        raise DatasetError(path, "EuRoC folder not found")
    asl = (path / "mav0").is_dir() or (path / "cam0").is_dir()
    lefts, rights, stamps, body, cam_l, cam_r = (_load_asl if asl else _load_snippet)(path)
    if cam_l.resolution != cam_r.resolution:
        raise DatasetError(path, "left and right cameras have different resolutions")
    rect = StereoRectifier.from_cameras(cam_l, cam_r)
    if not (np.isfinite(rect.baseline_m) and rect.baseline_m > 0):
        raise DatasetError(path, f"stereo baseline {rect.baseline_m:.4g} m is not positive "
                           "from the two cameras' T_BS (left and right swapped?)")
    poses = None if body is None else body @ cam_l.T_BS @ rect.T_left_rect()
    calib = Calibration(K=rect.K, baseline_m=rect.baseline_m, image_size=rect.size)
    return FileSequence(
        name=name or path.name,
        calibration=calib,
        fps=fps or cam_l.rate_hz,
        left_files=lefts,
        right_files=rights,
        poses=poses,
        timestamps=stamps,
        image_transform=rect,
    )
