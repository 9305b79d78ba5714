"""Writers of small ROS1/ROS2 bags with known contents (rosbags' own writers and typestores)."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import cv2
import numpy as np

TIME_BASE_NS = 1_600_000_000 * 10**9  # bag (log) times: a realistic epoch, unlike the stamps


def typestore(ros: int):
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC if ros == 1 else Stores.ROS2_HUMBLE)


def make(ts, msgtype: str, **fields):
    """A message of `msgtype`; field names match case-insensitively (ROS1 `K` = ROS2 `k`)."""
    names = [n for n, _ in ts.fielddefs[msgtype][1]]
    by_lower = {n.lower(): n for n in names}
    values = {by_lower[k.lower()]: v for k, v in fields.items()}
    missing = set(names) - set(values)
    if missing:
        raise TypeError(f"{msgtype}: fields {sorted(missing)} not given")
    return ts.types[msgtype](**values)


def header(ts, stamp_ns: int, frame_id: str = "camera"):
    stamp = ts.types["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9,
                                                   nanosec=stamp_ns % 10**9)
    fields = {"stamp": stamp, "frame_id": frame_id}
    if "seq" in [n for n, _ in ts.fielddefs["std_msgs/msg/Header"][1]]:
        fields["seq"] = 0
    return ts.types["std_msgs/msg/Header"](**fields)


def image_msg(ts, image: np.ndarray, stamp_ns: int, encoding: str = "mono8", pad: int = 0):
    """sensor_msgs/Image; colour encodings take an H x W x 3 array; `pad` bytes per row."""
    h, w = image.shape[:2]
    rows = image.reshape(h, -1).view(np.uint8)
    if pad:
        rows = np.hstack([rows, np.full((h, pad), 7, np.uint8)])
    return make(ts, "sensor_msgs/msg/Image", header=header(ts, stamp_ns), height=h, width=w,
                encoding=encoding, is_bigendian=0, step=rows.shape[1],
                data=np.ascontiguousarray(rows).reshape(-1))


def compressed_msg(ts, image: np.ndarray, stamp_ns: int, fmt: str = "png"):
    ok, buf = cv2.imencode(f".{fmt}", image)
    assert ok
    return make(ts, "sensor_msgs/msg/CompressedImage", header=header(ts, stamp_ns),
                format=fmt, data=buf.reshape(-1).astype(np.uint8))


def camera_info_msg(ts, P: np.ndarray, size: tuple[int, int], stamp_ns: int, d=None):
    """sensor_msgs/CameraInfo of a rectified camera with projection matrix P (3x4) (and
    distortion `d` of the raw camera, default none)."""
    P = np.asarray(P, dtype=np.float64).reshape(3, 4)
    d = np.zeros(5) if d is None else np.asarray(d, dtype=np.float64)
    roi = make(ts, "sensor_msgs/msg/RegionOfInterest", x_offset=0, y_offset=0, height=0,
               width=0, do_rectify=False)
    return make(ts, "sensor_msgs/msg/CameraInfo", header=header(ts, stamp_ns), height=size[1],
                width=size[0], distortion_model="plumb_bob", d=d,
                k=P[:, :3].reshape(-1).copy(), r=np.eye(3).reshape(-1), p=P.reshape(-1).copy(),
                binning_x=0, binning_y=0, roi=roi)


def pointcloud2_msg(ts, points: np.ndarray, stamp_ns: int, point_step: int = 32,
                    height: int = 1, row_pad: int = 0):
    """PointCloud2 of N x 4 (x, y, z, intensity) float32 with padding in each point (and
    `row_pad` bytes after each of `height` rows); an extra uint16 `ring` field at 16."""
    n = len(points)
    width = n // height
    dtype = np.dtype({"names": ["x", "y", "z", "intensity", "ring"],
                      "formats": ["<f4"] * 4 + ["<u2"], "offsets": [0, 4, 8, 12, 16],
                      "itemsize": point_step})
    arr = np.zeros(n, dtype=dtype)
    for k, name in enumerate(("x", "y", "z", "intensity")):
        arr[name] = points[:, k]
    arr["ring"] = np.arange(n) % 64
    rows = arr.view(np.uint8).reshape(height, width * point_step)
    rows = np.hstack([rows, np.zeros((height, row_pad), np.uint8)])
    field = ts.types["sensor_msgs/msg/PointField"]
    fields = [field(name=nm, offset=off, datatype=dt, count=1)
              for nm, off, dt in (("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 12, 7),
                                  ("ring", 16, 4))]
    return make(ts, "sensor_msgs/msg/PointCloud2", header=header(ts, stamp_ns, "lidar"),
                height=height, width=width, fields=fields, is_bigendian=False,
                point_step=point_step, row_step=rows.shape[1],
                data=np.ascontiguousarray(rows).reshape(-1), is_dense=True)


def write_bag(path: Path, ros: int, messages: Iterable[tuple[str, str, int, object]],
              storage: str = "sqlite3") -> Path:
    """Write (topic, msgtype, log_ns, message) records; ros 1 (.bag) or 2 (sqlite3/mcap)."""
    ts = typestore(ros)
    messages = sorted(messages, key=lambda m: m[2])
    if ros == 1:
        from rosbags.rosbag1 import Writer

        writer, serialize = Writer(path), ts.serialize_ros1
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        writer = Writer(path, version=9, storage_plugin=plugin)
        serialize = ts.serialize_cdr
    conns: dict[str, object] = {}
    with writer:
        for topic, msgtype, log_ns, msg in messages:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=ts)
            writer.write(conns[topic], log_ns, serialize(msg, msgtype))
    return path


def kitti_messages(seq, P_left: np.ndarray, P_right: np.ndarray, ros: int, n: int,
                   compressed: bool = False, prefix: str = "/kitti",
                   right_delay_ns: int = 1_000_000) -> list[tuple[str, str, int, object]]:
    """The first n stereo frames of a KITTI `Sequence` as left/right image and camera_info
    (P_left, P_right: its calib.txt rows) messages; header stamps = the sequence's
    timestamps, right images logged a bit later than the left ones."""
    ts = typestore(ros)
    calib = seq.calibration
    kind = "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"
    suffix = "/image_rect/compressed" if compressed else "/image_rect"
    out = []
    for i in range(n):
        frame = seq[i]
        stamp = round(frame.timestamp * 1e9)
        log_ns = TIME_BASE_NS + stamp
        for side, image, P, delay in (("left", frame.left, P_left, 0),
                                      ("right", frame.right, P_right, right_delay_ns)):
            msg = (compressed_msg(ts, image, stamp) if compressed else image_msg(ts, image, stamp))
            out.append((f"{prefix}/{side}{suffix}", kind, log_ns + delay, msg))
            out.append((f"{prefix}/{side}/camera_info", "sensor_msgs/msg/CameraInfo",
                        log_ns + delay, camera_info_msg(ts, P, calib.image_size, stamp)))
    return out
