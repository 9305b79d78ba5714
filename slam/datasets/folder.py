"""`FileSequence` (the lazy sequence every file-based loader returns) and the image-folder loader.

Construction only lists files and reads the small text files (poses, times) plus one image for
its size; each frame's images and scan are read when that frame is accessed.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

import numpy as np

from slam.datasets.base import Calibration, DatasetError, Frame, Sequence
from slam.datasets.images import image_size, list_images, read_grey
from slam.datasets.scans import read_scan
from slam.trajectory import read_poses, read_timestamps

log = logging.getLogger(__name__)

#: Focal length guess for unknown cameras, as a multiple of the larger image side (COLMAP's
#: default prior, about a 45 degree horizontal field of view).
DEFAULT_FOCAL_FACTOR = 1.2

DEFAULT_FPS = 10.0
"""Frame rate of a folder without timestamps (and without --fps)."""

ImageTransform = Callable[[np.ndarray, str], np.ndarray]


class FileSequence(Sequence):
    """Frames backed by lists of files; images/scans are read on access.

    image_transform(image, side) is applied to each image after reading (side "left"/"right"),
    e.g. EuRoC undistortion + rectification. A pose row of NaNs means "no ground truth for this
    frame": that frame's gt_pose is None (gt_poses keeps the NaN row).
    """

    def __init__(
        self,
        name: str,
        calibration: Calibration,
        fps: float,
        left_files: list[Path] | None,
        right_files: list[Path] | None = None,
        lidar_files: list[Path | None] | None = None,
        poses: np.ndarray | None = None,
        timestamps: np.ndarray | None = None,
        image_transform: ImageTransform | None = None,
    ):
        lengths = {len(x) for x in (left_files, right_files, lidar_files) if x is not None}
        if poses is not None:
            lengths.add(len(poses))
        if timestamps is not None:
            lengths.add(len(timestamps))
        if len(lengths) != 1:
            raise ValueError(f"{name}: file lists, poses and timestamps differ in length")
        if not fps > 0:
            raise ValueError(f"{name}: fps must be positive, got {fps}")
        self.name = name
        self.calibration = calibration
        self.fps = float(fps)
        self.left_files = left_files
        self.right_files = right_files
        self.lidar_files = lidar_files
        self._poses = None if poses is None else np.asarray(poses, dtype=np.float64)
        self._length = lengths.pop()
        self._invented = timestamps is None
        self._timestamps = (
            np.arange(self._length, dtype=np.float64) / self.fps
            if timestamps is None
            else np.asarray(timestamps, dtype=np.float64)
        )
        self.image_transform = image_transform

    def __len__(self) -> int:
        return self._length

    @property
    def gt_poses(self) -> np.ndarray | None:
        return None if self._poses is None else self._poses.copy()

    @property
    def timestamps(self) -> np.ndarray:
        return self._timestamps.copy()

    @property
    def timestamps_invented(self) -> bool:
        return self._invented

    @property
    def has_camera(self) -> bool:
        return self.left_files is not None

    @property
    def has_right(self) -> bool:
        return self.right_files is not None

    def _image(self, files: list[Path] | None, index: int, side: str) -> np.ndarray | None:
        if files is None:
            return None
        image = read_grey(files[index])
        if self.image_transform is None:
            return image
        try:
            return self.image_transform(image, side)
        except ValueError as exc:
            raise DatasetError(files[index], str(exc)) from None

    def _pose(self, i: int) -> np.ndarray | None:
        if self._poses is None or not np.isfinite(self._poses[i]).all():
            return None
        return self._poses[i].copy()

    def __getitem__(self, index: int) -> Frame:
        i = self._check_index(index)
        source: dict[str, str] = {}
        left = self._image(self.left_files, i, "left")
        if left is None:  # LiDAR-only sequence: documented empty image, see scans.py
            left = np.zeros((0, 0), dtype=np.uint8)
        else:
            source["left"] = str(self.left_files[i])
        right = self._image(self.right_files, i, "right")
        if right is not None:
            source["right"] = str(self.right_files[i])
        lidar = None
        if self.lidar_files is not None and self.lidar_files[i] is not None:
            lidar = read_scan(self.lidar_files[i])
            source["lidar"] = str(self.lidar_files[i])
        return Frame(
            index=i,
            timestamp=float(self._timestamps[i]),
            left=left,
            right=right,
            lidar=lidar,
            gt_pose=self._pose(i),
            source=source,
        )


def guess_K(width: int, height: int) -> np.ndarray:
    """Intrinsics guess for an unknown camera: f = 1.2 * max(w, h), principal point at centre."""
    f = DEFAULT_FOCAL_FACTOR * max(width, height)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def _resolve(path: Path, other: str | Path) -> Path:
    other = Path(other)
    if other.is_absolute() or other.exists():
        return other
    return path.parent / other


def _positive(name: str, value: float | None) -> float | None:
    """A finite positive option, or ValueError naming it."""
    if value is None:
        return None
    value = float(value)
    if not (np.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a finite number > 0, got {value}")
    return value


def fps_from_stamps(stamps: np.ndarray | None) -> float | None:
    """1 / median frame interval, or None when the stamps cannot give one."""
    if stamps is None or len(stamps) < 2:
        return None
    step = float(np.median(np.diff(stamps)))
    return 1.0 / step if step > 0 else None


def load_folder(
    path: str | Path,
    *,
    right: str | Path | None = None,
    poses: str | Path | None = None,
    pose_format: str = "auto",
    fps: float | None = None,
    times: str | Path | None = None,
    camera_file: str | Path | None = None,
    fx: float | None = None,
    fy: float | None = None,
    cx: float | None = None,
    cy: float | None = None,
    baseline_m: float | None = None,
    name: str | None = None,
) -> FileSequence:
    """Sorted image folder (png/jpg/...) as a sequence.

    right: optional right-image folder (relative paths are tried as given, then next to `path`;
    the same for `poses`, `times` and `camera_file`).
    poses: optional KITTI/TUM pose file (camera-to-world, one per image).
    times: optional file of one timestamp (s) per image, increasing; else TUM pose times.
    fps: default from the timestamps (median interval), else 10; without timestamps the
    frame times are index / fps (`timestamps_invented`).
    camera_file: a Kalibr / OpenCV / ORB-SLAM camera YAML (slam/datasets/camera_yaml.py) giving
    K and, for stereo, the baseline. fx, fy, cx, cy, baseline_m override it; any intrinsic
    still missing comes from `guess_K` (f = 1.2 * max(w, h), centre). A raw camera (distorted,
    or an unrectified pair) is undistorted / rectified on read; its poses are taken as the
    raw left camera's and moved to the rectified one; it takes no override.
    """
    path = Path(path)
    fx, fy = _positive("fx (--fx)", fx), _positive("fy (--fy)", fy)
    baseline_m = _positive("baseline (--baseline, metres)", baseline_m)
    fps = _positive("fps (--fps)", fps)
    for label, value in (("cx (--cx)", cx), ("cy (--cy)", cy)):
        if value is not None and not np.isfinite(float(value)):
            raise ValueError(f"{label} must be a finite number, got {value}")
    left_files = list_images(path)
    right_files = None
    if right is not None:
        right_dir = _resolve(path, right)
        right_files = list_images(right_dir)
        if len(right_files) != len(left_files):
            raise DatasetError(
                right_dir, f"{len(right_files)} right images but {len(left_files)} left images"
            )
    width, height = image_size(left_files[0])
    K = guess_K(width, height)
    cam = None
    if camera_file is not None:
        from slam.datasets.camera_yaml import read_camera_yaml

        camera_file = _resolve(path, camera_file)
        cam = read_camera_yaml(camera_file)
        if cam.image_size is not None and cam.image_size != (width, height):
            raise DatasetError(camera_file, f"camera resolution {cam.image_size[0]}x"
                               f"{cam.image_size[1]} but the images in {path} are "
                               f"{width}x{height}")
        K = cam.K.copy()
        if cam.rectifier is not None:
            given = [n for n, v in (("--fx", fx), ("--fy", fy), ("--cx", cx), ("--cy", cy),
                                    ("--baseline", baseline_m)) if v is not None]
            if given:
                raise DatasetError(camera_file, f"{' '.join(given)} cannot override a camera "
                                   "that the loader undistorts / rectifies: its calibration is "
                                   "the rectified camera's")
            log.info("%s: %s; images undistorted / rectified on read", camera_file, cam.style)
        if baseline_m is None:
            baseline_m = cam.baseline_m
    if cam is None and (fx is None) != (fy is None):  # square pixels, not a guess for one
        fx = fy = fx if fy is None else fy
        log.info("%s: one focal length given; fx = fy = %g px (square pixels)", path, fx)
    for (r, c), value in {(0, 0): fx, (1, 1): fy, (0, 2): cx, (1, 2): cy}.items():
        if value is not None:
            K[r, c] = float(value)
    if cam is None and fx is None:
        log.warning("%s: no focal length given (--fx/--fy or --camera), guessing fx=fy=%.1f px"
                    " (1.2 x the larger image side)", path, K[0, 0])
    stamps = pose_array = None
    if poses is not None:
        pose_path = _resolve(path, poses)
        stamps, pose_array = read_poses(pose_path, pose_format)
        if len(pose_array) != len(left_files):
            raise DatasetError(
                pose_path, f"{len(pose_array)} poses but {len(left_files)} images in {path}"
            )
        if cam is not None and cam.T_raw_rect is not None:  # the raw camera's poses
            pose_array = pose_array @ cam.T_raw_rect
    if times is not None:
        times_path = _resolve(path, times)
        stamps = read_timestamps(times_path)
        if len(stamps) != len(left_files):
            raise DatasetError(
                times_path, f"{len(stamps)} timestamps but {len(left_files)} images in {path}"
            )
    if fps is None:
        fps = fps_from_stamps(stamps) or DEFAULT_FPS
    calib = Calibration(K=K, baseline_m=baseline_m, image_size=(width, height))
    return FileSequence(
        name=name or path.name,
        calibration=calib,
        fps=fps,
        left_files=left_files,
        right_files=right_files,
        poses=pose_array,
        timestamps=stamps,
        image_transform=None if cam is None else cam.rectifier,
    )
