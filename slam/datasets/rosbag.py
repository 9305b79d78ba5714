"""ROS bags (ROS1 `.bag`, ROS2 sqlite3 `.db3` or `.mcap`) as a lazy `Sequence`, via `rosbags`.

Pure Python, no ROS install. Opening a bag reads every header once (image, camera_info and
PointCloud2 topics) to build the frame index; each frame's messages are read again from the
bag when the frame is accessed (one reader, behind a lock: the pipeline reads from threads).

- Frames: one per left image, stamped with its `header.stamp`; with a right topic, the right
  image with the nearest stamp within `sync_tolerance_s` (lefts without one are dropped, with
  a warning). LiDAR-only bags: one frame per PointCloud2, like the `scans` loader (empty
  image, identity K and T_cam_lidar).
- Intrinsics from the left camera_info: P[:, :3] when P is set (the rectified camera), else
  K. Stereo baseline from the two P matrices (right P[0, 3] = -fx * B). The images are used
  as they are: a camera_info with distortion beside a topic whose name has no "rect" is
  logged as a warning (rectify first, or give the image_rect topic).
- Topics are options (`left`, `right`, `info_left`, `info_right`, `lidar`); left out, they
  are detected (see `choose_topics` in slam/datasets/ros_topics.py).
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from slam.datasets.base import Calibration, DatasetError, Frame, Sequence
from slam.datasets.ros_messages import (
    MessageError,
    camera_matrices,
    decode_compressed,
    decode_image,
    decode_pointcloud2,
    intrinsics,
    stereo_baseline,
)
from slam.datasets.ros_topics import CLOUD, COMPRESSED, IMAGE, INFO, Topics, choose_topics

log = logging.getLogger(__name__)

DEFAULT_FPS = 10.0


@dataclass(frozen=True)
class MessageRef:
    """Where one message is: its topic, bag (log) time in ns and header stamp in ns."""

    topic: str
    log_ns: int
    stamp_ns: int

    @property
    def stamp(self) -> float:
        return self.stamp_ns * 1e-9


def bag_paths(path: Path) -> list[Path]:
    """The path(s) rosbags' AnyReader opens: a ROS1 .bag file, or the ROS2 bag folder (a
    .db3/.mcap file inside a folder with metadata.yaml stands for its folder)."""
    if not path.exists():
        raise DatasetError(path, "bag not found")
    if path.is_file() and path.suffix in (".db3", ".mcap") and (
            path.parent / "metadata.yaml").is_file():
        return [path.parent]
    if path.is_dir() and not (path / "metadata.yaml").is_file():
        raise DatasetError(path, "folder without metadata.yaml: not a ROS2 bag")
    return [path]


class BagReader:
    """A rosbags AnyReader kept open, with typed access by topic; thread-safe."""

    def __init__(self, path: Path):
        from rosbags.highlevel import AnyReader, AnyReaderError
        from rosbags.typesys import Stores, get_typestore

        self.path = path
        paths = bag_paths(path)
        store = Stores.ROS1_NOETIC if paths[0].suffix == ".bag" else Stores.ROS2_HUMBLE
        self._errors = (AnyReaderError, *_reader_errors())
        try:
            self._reader = AnyReader(paths, default_typestore=get_typestore(store))
            self._reader.open()
        except (*self._errors, OSError, ValueError) as exc:
            raise DatasetError(path, f"not a readable ROS bag: {exc}") from None
        self._lock = threading.Lock()
        self.connections: dict[str, list] = {}
        for c in self._reader.connections:
            self.connections.setdefault(c.topic, []).append(c)
        self.types = {t: cs[0].msgtype for t, cs in self.connections.items()}

    def close(self) -> None:
        with self._lock:
            if self._reader.stack is not None:
                self._reader.close()

    def iter_messages(self, topics: list[str]):
        """(topic, log_ns, message) of the topics, in bag order (the whole bag once)."""
        conns = [c for t in topics for c in self.connections[t]]
        with self._lock:
            for conn, log_ns, raw in self._reader.messages(connections=conns):
                yield conn.topic, log_ns, self._decode(raw, conn, log_ns)

    def read(self, ref: MessageRef):
        """The message `ref` points at (same topic, log time and header stamp)."""
        conns = self.connections[ref.topic]
        with self._lock:
            for conn, log_ns, raw in self._reader.messages(
                    connections=conns, start=ref.log_ns, stop=ref.log_ns + 1):
                msg = self._decode(raw, conn, log_ns)
                if stamp_ns(msg) == ref.stamp_ns:
                    return msg
        raise DatasetError(self.path, f"topic {ref.topic}: message at bag time {ref.log_ns} ns "
                           f"(stamp {ref.stamp:.9f} s) vanished from the bag")

    def _decode(self, raw: bytes, conn, log_ns: int):
        try:
            return self._reader.deserialize(raw, conn.msgtype)
        except (*self._errors, ValueError, IndexError, KeyError) as exc:
            raise DatasetError(self.path, f"topic {conn.topic}: malformed {conn.msgtype} "
                               f"message at bag time {log_ns} ns ({exc})") from None


def _reader_errors() -> tuple[type[Exception], ...]:
    from rosbags.rosbag1 import ReaderError as Reader1Error
    from rosbags.rosbag2 import ReaderError as Reader2Error

    return Reader1Error, Reader2Error


def stamp_ns(msg: object) -> int:
    """header.stamp as integer nanoseconds."""
    stamp = msg.header.stamp
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _nearest(stamps: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Index into sorted `stamps` of the nearest entry to each target."""
    j = np.clip(np.searchsorted(stamps, targets), 1, len(stamps) - 1) if len(stamps) > 1 else (
        np.zeros(len(targets), dtype=np.int64))
    if len(stamps) > 1:
        j = np.where(np.abs(stamps[j - 1] - targets) <= np.abs(stamps[j] - targets), j - 1, j)
    return j


def _fps(stamps: np.ndarray) -> float:
    steps = np.diff(stamps)
    med = float(np.median(steps)) if steps.size else 0.0
    return 1.0 / med if med > 0 else DEFAULT_FPS


class RosbagSequence(Sequence):
    """Frames of a bag: left (+ right) images and LiDAR scans, read from the bag on access."""

    def __init__(self, reader: BagReader, topics: Topics, name: str, calibration: Calibration,
                 fps: float, left: list[MessageRef] | None, right: list[MessageRef] | None,
                 lidar: list[MessageRef | None] | None, poses: np.ndarray | None = None):
        self.reader = reader
        self.topics = topics
        self.name = name
        self.calibration = calibration
        self.fps = float(fps)
        self._left, self._right, self._lidar = left, right, lidar
        driver = left if left is not None else lidar
        self._length = len(driver)
        self._timestamps = np.array([r.stamp for r in driver], dtype=np.float64)
        self._poses = poses

    def __len__(self) -> int:
        return self._length

    @property
    def timestamps(self) -> np.ndarray:
        return self._timestamps.copy()

    @property
    def gt_poses(self) -> np.ndarray | None:
        return None if self._poses is None else self._poses.copy()

    def close(self) -> None:
        """Close the bag (frames cannot be read afterwards)."""
        self.reader.close()

    def _decoded(self, ref: MessageRef, index: int, decode):
        msg = self.reader.read(ref)
        try:
            return decode(msg)
        except MessageError as exc:
            raise DatasetError(self.reader.path, f"topic {ref.topic}, message stamped "
                               f"{ref.stamp:.9f} s (frame {index}): {exc}") from None

    def _image(self, ref: MessageRef, index: int) -> np.ndarray:
        kind = self.reader.types[ref.topic]
        return self._decoded(ref, index, decode_compressed if kind == COMPRESSED else decode_image)

    def __getitem__(self, index: int) -> Frame:
        i = self._check_index(index)
        source: dict[str, str] = {}
        left = np.zeros((0, 0), dtype=np.uint8)  # LiDAR-only bag: no camera (see scans.py)
        right = lidar = None
        bag = str(self.reader.path)
        if self._left is not None:
            left = self._image(self._left[i], i)
            source["left"] = f"{bag}:{self._left[i].topic}@{self._left[i].stamp_ns}"
        if self._right is not None:
            right = self._image(self._right[i], i)
            source["right"] = f"{bag}:{self._right[i].topic}@{self._right[i].stamp_ns}"
            if right.shape != left.shape:
                raise DatasetError(self.reader.path, f"frame {i}: right image {right.shape} "
                                   f"differs in size from the left image {left.shape}")
        if self._lidar is not None and self._lidar[i] is not None:
            lidar = self._decoded(self._lidar[i], i, decode_pointcloud2)
            source["lidar"] = f"{bag}:{self._lidar[i].topic}@{self._lidar[i].stamp_ns}"
        pose = None
        if self._poses is not None and np.isfinite(self._poses[i]).all():
            pose = self._poses[i].copy()
        return Frame(index=i, timestamp=float(self._timestamps[i]), left=left, right=right,
                     lidar=lidar, gt_pose=pose, source=source)


def _index(reader: BagReader, topics: Topics) -> tuple[dict[str, list[MessageRef]], dict]:
    """Message references per data topic (sorted by stamp) and the first camera_info each."""
    data = [t for t in (topics.left, topics.right, topics.lidar) if t]
    infos = [t for t in (topics.info_left, topics.info_right) if t]
    refs: dict[str, list[MessageRef]] = {t: [] for t in data}
    first_info: dict[str, object] = {}
    for topic, log_ns, msg in reader.iter_messages(data + infos):
        if topic in refs:
            refs[topic].append(MessageRef(topic, log_ns, stamp_ns(msg)))
        else:
            first_info.setdefault(topic, msg)
    for topic, lst in refs.items():
        lst.sort(key=lambda r: r.stamp_ns)
        stamps = [r.stamp_ns for r in lst]
        if len(set(stamps)) != len(stamps):
            raise DatasetError(reader.path, f"topic {topic}: {len(stamps) - len(set(stamps))} "
                               "messages repeat another message's header stamp")
        if not lst:
            raise DatasetError(reader.path, f"topic {topic} has no messages")
    for topic in infos:
        if topic not in first_info:
            raise DatasetError(reader.path, f"topic {topic} has no camera_info messages")
    return refs, first_info


def _pair(reader: BagReader, left: list[MessageRef], others: list[MessageRef],
          tolerance: float, what: str) -> list[MessageRef | None]:
    """For each left ref, the nearest `others` ref within `tolerance` seconds, or None."""
    stamps = np.array([r.stamp_ns for r in others], dtype=np.int64)
    targets = np.array([r.stamp_ns for r in left], dtype=np.int64)
    j = _nearest(stamps, targets)
    ok = np.abs(stamps[j] - targets) <= tolerance * 1e9
    if not ok.any():
        raise DatasetError(reader.path, f"no {what} message within {tolerance:.4f} s of any "
                           f"{left[0].topic} message (set sync_tolerance_s)")
    return [others[k] if good else None for k, good in zip(j, ok, strict=True)]


def _camera(reader: BagReader, topics: Topics, info: dict, stereo: bool,
            baseline_m: float | None) -> tuple[np.ndarray, float | None]:
    try:
        K = intrinsics(info[topics.info_left])
        D = camera_matrices(info[topics.info_left])[2]
    except MessageError as exc:
        raise DatasetError(reader.path, f"topic {topics.info_left}: {exc}") from None
    if np.any(np.abs(D) > 1e-12) and "rect" not in topics.left:
        log.warning("%s: %s has distortion %s and %s does not look rectified: the images are "
                    "used as they are, with the rectified intrinsics; rectify them first "
                    "(image_proc) or give the image_rect topic (--topic left=...)",
                    reader.path, topics.info_left, np.round(D, 4).tolist(), topics.left)
    if not stereo:
        return K, None
    if baseline_m is not None:
        if not baseline_m > 0:
            raise DatasetError(reader.path, f"baseline_m must be positive, got {baseline_m}")
        return K, float(baseline_m)
    try:
        return K, stereo_baseline(info[topics.info_left], info[topics.info_right])
    except MessageError as exc:
        raise DatasetError(reader.path, f"topic {topics.info_right}: {exc}") from None


def load_rosbag(path: str | Path, *, left: str | None = None, right: str | None = None,
                info_left: str | None = None, info_right: str | None = None,
                lidar: str | None = None, mono: bool = False, fps: float | None = None,
                sync_tolerance_s: float | None = None, baseline_m: float | None = None,
                T_cam_lidar: np.ndarray | list[float] | None = None,
                poses: str | Path | None = None, name: str | None = None) -> RosbagSequence:
    """A ROS1/ROS2 bag as a sequence (see the module docstring).

    left/right/info_left/info_right/lidar: topic names; detected when left out (`lidar=""`
    turns LiDAR off). mono: ignore a right camera. sync_tolerance_s: the most a right image
    (default a quarter frame) or a scan (default half a frame) may be off its left image.
    baseline_m overrides the right camera_info. T_cam_lidar: 4x4 (or 16 numbers) LiDAR to
    camera. poses: a KITTI/TUM pose file, one pose per frame.
    """
    path = Path(path)
    reader = BagReader(path)
    try:
        return _load(reader, path, left, right, info_left, info_right, lidar, mono, fps,
                     sync_tolerance_s, baseline_m, T_cam_lidar, poses, name)
    except BaseException:
        reader.close()
        raise


def _load(reader, path, left, right, info_left, info_right, lidar, mono, fps, sync_tolerance_s,
          baseline_m, T_cam_lidar, poses, name) -> RosbagSequence:
    topics = choose_topics(path, reader.types, left=left, right=right, info_left=info_left,
                           info_right=info_right, lidar=lidar, mono=mono)
    log.info("%s: topics %s", path, topics)
    refs, info = _index(reader, topics)
    driver = refs[topics.left] if topics.left else refs[topics.lidar]
    rate = _fps(np.array([r.stamp for r in driver]))
    left_refs = right_refs = lidar_refs = None
    if topics.left:
        left_refs = refs[topics.left]
        if topics.right:
            tol = 0.25 / rate if sync_tolerance_s is None else sync_tolerance_s
            paired = _pair(reader, left_refs, refs[topics.right], tol, topics.right)
            keep = [k for k, r in enumerate(paired) if r is not None]
            if len(keep) < len(left_refs):
                log.warning("%s: %d of %d %s images have no %s image within %.4f s; dropped",
                            path, len(left_refs) - len(keep), len(left_refs), topics.left,
                            topics.right, tol)
            left_refs = [left_refs[k] for k in keep]
            right_refs = [paired[k] for k in keep]
        if topics.lidar:
            tol = 0.5 / rate if sync_tolerance_s is None else sync_tolerance_s
            lidar_refs = _pair(reader, left_refs, refs[topics.lidar], tol, topics.lidar)
    else:
        lidar_refs = list(refs[topics.lidar])
    n = len(left_refs if left_refs is not None else lidar_refs)
    if topics.left:
        K, baseline = _camera(reader, topics, info, topics.right is not None, baseline_m)
    else:
        K, baseline = np.eye(3), None
    X = None
    if T_cam_lidar is not None:
        X = np.asarray(T_cam_lidar, dtype=np.float64).reshape(4, 4)
    elif topics.lidar and not topics.left:
        X = np.eye(4)
    elif topics.lidar:
        log.warning("%s: no T_cam_lidar given; LiDAR steps are used as camera steps", path)
    pose_array = None
    if poses is not None:
        from slam.trajectory import read_poses

        _, pose_array = read_poses(Path(poses))
        if len(pose_array) != n:
            raise DatasetError(Path(poses), f"{len(pose_array)} poses but {n} frames in {path}")
    calib = Calibration(K=K, baseline_m=baseline, T_cam_lidar=X)
    stamps = np.array([r.stamp for r in (left_refs if left_refs is not None else lidar_refs)])
    seq = RosbagSequence(reader, topics, name or path.stem, calib,
                         fps if fps is not None else _fps(stamps),
                         left_refs, right_refs, lidar_refs, pose_array)
    if topics.left:
        h, w = seq._image(left_refs[0], 0).shape
        seq.calibration = replace(calib, image_size=(w, h))
        cam = info[topics.info_left]
        if int(cam.width) and (int(cam.width), int(cam.height)) != (w, h):
            log.warning("%s: %s says %d x %d px but %s images are %d x %d", path,
                        topics.info_left, cam.width, cam.height, topics.left, w, h)
    return seq


__all__ = ["CLOUD", "COMPRESSED", "IMAGE", "INFO", "BagReader", "MessageRef", "RosbagSequence",
           "load_rosbag"]
