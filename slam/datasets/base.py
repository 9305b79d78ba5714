"""Frames, calibration and the lazy `Sequence` every loader returns.

A `Sequence` is the one thing the pipeline, the detector CLI and the tests iterate over:
frames are read from disk on access, so a 50k-frame sequence costs no memory up front.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml


@dataclass(frozen=True)
class Calibration:
    """Rectified-camera calibration shared by all frames of a sequence.

    K: 3x3 intrinsics of the (rectified) left camera.
    baseline_m: stereo baseline in metres (None for monocular).
    T_cam_lidar: 4x4 transform taking LiDAR points into the left camera frame (None if no LiDAR).
    image_size: (width, height) of the left image in pixels.
    """

    K: np.ndarray
    baseline_m: float | None = None
    T_cam_lidar: np.ndarray | None = None
    image_size: tuple[int, int] | None = None

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])


@dataclass
class Frame:
    """One time step of a sequence.

    left/right: grey uint8 images (H x W), right is None for monocular data.
    lidar: N x 4 float32 (x, y, z, intensity) in the LiDAR frame, or None.
    gt_pose: 4x4 camera-to-world pose of the left camera, or None.
    """

    index: int
    timestamp: float
    left: np.ndarray
    right: np.ndarray | None = None
    lidar: np.ndarray | None = None
    gt_pose: np.ndarray | None = None
    source: dict[str, str] = field(default_factory=dict)


class DatasetError(ValueError):
    """Malformed or missing input; the message names the file and the problem."""

    def __init__(self, path: str | Path, problem: str):
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{path}: {problem}")


class Sequence(ABC):
    """Random-access, lazily loaded sequence of frames with one calibration."""

    name: str
    calibration: Calibration
    fps: float

    @abstractmethod
    def __len__(self) -> int: ...

    @abstractmethod
    def __getitem__(self, index: int) -> Frame: ...

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    @property
    def gt_poses(self) -> np.ndarray | None:
        """All ground-truth poses as an (N, 4, 4) array, or None when the sequence has none."""
        return None

    @property
    def timestamps(self) -> np.ndarray:
        return np.arange(len(self), dtype=np.float64) / self.fps

    @property
    def timestamps_invented(self) -> bool:
        """True when the timestamps are index / fps, not read from the data."""
        return type(self).timestamps is Sequence.timestamps

    @property
    def has_camera(self) -> bool:
        """False for a LiDAR-only sequence (its frames' `left` is an empty image)."""
        return True

    @property
    def has_right(self) -> bool:
        """Whether frames carry a right (stereo) image."""
        return self.calibration.baseline_m is not None

    def _check_index(self, index: int) -> int:
        n = len(self)
        if index < 0:
            index += n
        if not 0 <= index < n:
            raise IndexError(f"{self.name}: frame {index} out of range 0..{n - 1}")
        return index


def yaml_matrix(path: Path, value, rows: int, cols: int, key: str) -> np.ndarray:
    """A rows x cols float matrix from a YAML value (a list, or OpenCV's {data: [...]});
    DatasetError naming the file and key when it is not one or holds NaN / inf."""
    if isinstance(value, dict):
        value = value.get("data")
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(rows, cols)
    except (TypeError, ValueError):
        raise DatasetError(path, f"{key} is not a {rows}x{cols} matrix") from None
    if not np.isfinite(arr).all():
        raise DatasetError(path, f"{key} has NaN or infinite values")
    return arr


def yaml_resolution(path: Path, value, key: str) -> tuple[int, int]:
    """(width, height) from a YAML [w, h]; DatasetError naming the file and key otherwise."""
    try:
        w, h = (float(v) for v in value)
    except (TypeError, ValueError):
        raise DatasetError(path, f"{key} is not [width, height], got {value!r}") from None
    if not (w.is_integer() and h.is_integer() and w > 0 and h > 0):
        raise DatasetError(path, f"{key} must be two positive whole numbers, got {value!r}")
    return int(w), int(h)


def check_focal(path: Path, K: np.ndarray) -> np.ndarray:
    """K itself when it is finite with positive focal lengths (a negative one mirrors the
    image on rectification); DatasetError naming the file otherwise."""
    K = np.asarray(K, dtype=np.float64)
    if not np.isfinite(K).all() or not (K[0, 0] > 0 and K[1, 1] > 0):
        raise DatasetError(path, f"intrinsics must be finite with positive focal lengths, got "
                           f"fx={K[0, 0]}, fy={K[1, 1]}, cx={K[0, 2]}, cy={K[1, 2]}")
    return K


class _TolerantLoader(yaml.SafeLoader):
    """SafeLoader that reads OpenCV / Kalibr tags (e.g. `!!opencv-matrix`) as plain data."""


def _construct_any(loader: yaml.SafeLoader, node: yaml.Node):
    if isinstance(node, yaml.MappingNode):
        return loader.construct_mapping(node, deep=True)
    if isinstance(node, yaml.SequenceNode):
        return loader.construct_sequence(node, deep=True)
    return loader.construct_scalar(node)


_TolerantLoader.add_constructor(None, _construct_any)


def read_opencv_yaml(path: str | Path, what: str = "camera yaml") -> dict:
    """A YAML mapping as OpenCV, Kalibr and ORB-SLAM write them (the `%YAML:1.0` directive
    and tags such as `!!opencv-matrix` tolerated, read as plain data; safe loading only);
    DatasetError naming the file when it is missing, not YAML or not a mapping."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, f"{what} not found" if not path.exists()
                           else f"{what} path is not a file")
    text = "\n".join(ln for ln in path.read_text().splitlines()
                     if not ln.lstrip().startswith("%YAML"))
    try:
        data = yaml.load(text, Loader=_TolerantLoader)
    except yaml.YAMLError as exc:
        raise DatasetError(path, f"not valid YAML ({exc})") from None
    if not isinstance(data, dict):
        raise DatasetError(path, f"{what} is not a mapping")
    return data
