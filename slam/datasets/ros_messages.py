"""Decoding of the ROS messages the rosbag loader reads, from rosbags' deserialised objects.

sensor_msgs/Image (raw), sensor_msgs/CompressedImage, sensor_msgs/CameraInfo and
sensor_msgs/PointCloud2, with ROS1 (`K`, `P`) and ROS2 (`k`, `p`) field names alike. Every
decoder raises `MessageError` with the problem; the loader adds the bag, topic and message.
No ROS install and no rosbags import is needed here: the messages are duck-typed.
"""

from __future__ import annotations

import cv2
import numpy as np

from slam.datasets.images import truncated_jpeg

#: Raw image encodings read, with their channel count and numpy dtype.
RAW_ENCODINGS = {
    "mono8": (1, np.uint8), "8uc1": (1, np.uint8), "mono16": (1, np.uint16),
    "16uc1": (1, np.uint16), "bgr8": (3, np.uint8), "rgb8": (3, np.uint8),
    "8uc3": (3, np.uint8), "bgra8": (4, np.uint8), "rgba8": (4, np.uint8),
}
_TO_GREY = {"bgr8": cv2.COLOR_BGR2GRAY, "8uc3": cv2.COLOR_BGR2GRAY, "rgb8": cv2.COLOR_RGB2GRAY,
            "bgra8": cv2.COLOR_BGRA2GRAY, "rgba8": cv2.COLOR_RGBA2GRAY}
#: PointCloud2 PointField datatypes (1..8) as numpy dtype strings (little-endian).
POINT_FIELD_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
INTENSITY_NAMES = ("intensity", "i", "reflectance", "remission", "reflectivity")


class MessageError(ValueError):
    """A message that cannot be decoded; the text says which field is wrong."""


def _field(msg: object, name: str):
    """ROS2 lower-case field (`k`) or its ROS1 upper-case spelling (`K`)."""
    if hasattr(msg, name):
        return getattr(msg, name)
    return getattr(msg, name.upper())


def stamp_seconds(msg: object) -> float:
    """header.stamp in seconds (sec + nanosec * 1e-9)."""
    stamp = msg.header.stamp
    return float(stamp.sec) + 1e-9 * float(stamp.nanosec)


def _to_grey(image: np.ndarray, code: int | None) -> np.ndarray:
    if code is not None:
        image = cv2.cvtColor(image, code)
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    return np.ascontiguousarray(image)


def decode_image(msg: object) -> np.ndarray:
    """sensor_msgs/Image -> grey uint8 H x W (colour converted, 16-bit scaled by >> 8)."""
    encoding = str(msg.encoding).lower()
    if encoding not in RAW_ENCODINGS:
        raise MessageError(f"unsupported image encoding {msg.encoding!r} (supported: "
                           f"{', '.join(RAW_ENCODINGS)})")
    channels, dtype = RAW_ENCODINGS[encoding]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    itemsize = np.dtype(dtype).itemsize
    data = np.asarray(msg.data, dtype=np.uint8)
    if h == 0 or w == 0:
        raise MessageError(f"empty image ({w} x {h})")
    if step < w * channels * itemsize or data.size < step * h:
        raise MessageError(f"image data of {data.size} bytes does not hold {h} rows of step "
                           f"{step} ({w} x {channels} x {itemsize} bytes per row)")
    rows = data[: step * h].reshape(h, step)[:, : w * channels * itemsize]
    order = ">" if int(msg.is_bigendian) and itemsize > 1 else "<"
    image = rows.copy().view(np.dtype(dtype).newbyteorder(order)).astype(dtype)
    image = image.reshape(h, w, channels) if channels > 1 else image.reshape(h, w)
    return _to_grey(image, _TO_GREY.get(encoding))


def decode_compressed(msg: object) -> np.ndarray:
    """sensor_msgs/CompressedImage (jpeg/png/...) -> grey uint8 H x W."""
    fmt = str(msg.format)
    if "compresseddepth" in fmt.lower():
        raise MessageError(f"compressedDepth images are not supported (format {fmt!r})")
    data = np.asarray(msg.data, dtype=np.uint8)
    if truncated_jpeg(data):
        raise MessageError(f"truncated JPEG: the {data.size}-byte image has no end-of-image "
                           "marker")
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if image is None or image.size == 0:
        raise MessageError(f"OpenCV could not decode the {data.size}-byte image "
                           f"(format {fmt!r})")
    code = None
    if image.ndim == 3:
        code = cv2.COLOR_BGRA2GRAY if image.shape[2] == 4 else cv2.COLOR_BGR2GRAY
    if image.dtype not in (np.uint8, np.uint16):
        raise MessageError(f"unsupported pixel type {image.dtype} (format {fmt!r})")
    return _to_grey(image, code)


def camera_matrices(msg: object) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """sensor_msgs/CameraInfo -> (K 3x3, P 3x4 or None when all zero, D distortion)."""
    K = np.asarray(_field(msg, "k"), dtype=np.float64).reshape(-1)
    P = np.asarray(_field(msg, "p"), dtype=np.float64).reshape(-1)
    D = np.asarray(_field(msg, "d"), dtype=np.float64).reshape(-1)
    if K.size != 9 or P.size != 12:
        raise MessageError(f"camera_info K has {K.size} values (9 expected), P {P.size} (12)")
    if not (np.isfinite(K).all() and np.isfinite(P).all()):
        raise MessageError("camera_info K or P holds NaN or infinite values")
    P3 = P.reshape(3, 4) if P.any() else None
    return K.reshape(3, 3), P3, D


def intrinsics(msg: object) -> np.ndarray:
    """The rectified intrinsics: P[:, :3] when P is set (ROS's rule for rectified images),
    else K. Raises when neither has a positive focal length."""
    K, P, _ = camera_matrices(msg)
    out = (P[:, :3] if P is not None else K).copy()
    if not (out[0, 0] > 0 and out[1, 1] > 0):
        raise MessageError(f"camera_info has no positive focal length (fx={out[0, 0]}, "
                           f"fy={out[1, 1]})")
    return out


def camera_offset(P: np.ndarray) -> np.ndarray:
    """t = inv(P[:, :3]) P[:, 3]: the rectified camera's offset from the reference camera."""
    return np.linalg.solve(P[:, :3], P[:, 3])


def stereo_baseline(left_info: object, right_info: object) -> float:
    """Baseline in metres from the two P matrices (right P[0, 3] = -fx * B)."""
    _, P_left, _ = camera_matrices(left_info)
    _, P_right, _ = camera_matrices(right_info)
    if P_right is None:
        raise MessageError("right camera_info has no P matrix, so no baseline")
    left = camera_offset(P_left)[0] if P_left is not None else 0.0
    baseline = float(left - camera_offset(P_right)[0])
    if not baseline > 0:
        raise MessageError(f"right camera_info P[0, 3] = {P_right[0, 3]} gives baseline "
                           f"{baseline} m; expected P[0, 3] = -fx * B < 0")
    return baseline


def pointcloud_dtype(msg: object) -> np.dtype:
    """Structured dtype of one PointCloud2 point (offsets, padding to point_step)."""
    order = ">" if int(msg.is_bigendian) else "<"
    names, formats, offsets = [], [], []
    for f in msg.fields:
        if int(f.datatype) not in POINT_FIELD_TYPES:
            raise MessageError(f"field {f.name!r} has unknown PointField datatype {f.datatype}")
        count = max(1, int(f.count))
        base = order + POINT_FIELD_TYPES[int(f.datatype)]
        names.append(str(f.name))
        formats.append((base, (count,)) if count > 1 else base)
        offsets.append(int(f.offset))
    if not {"x", "y", "z"} <= set(names):
        raise MessageError(f"PointCloud2 has no x/y/z fields (fields: {names})")
    step = int(msg.point_step)
    try:
        return np.dtype({"names": names, "formats": formats, "offsets": offsets,
                         "itemsize": step})
    except ValueError as exc:
        raise MessageError(f"PointCloud2 fields do not fit point_step {step}: {exc}") from None


def decode_pointcloud2(msg: object) -> np.ndarray:
    """sensor_msgs/PointCloud2 -> N x 4 float32 (x, y, z, intensity); non-finite points
    dropped; intensity zeros when the cloud has none of INTENSITY_NAMES."""
    dtype = pointcloud_dtype(msg)
    h, w, row_step = int(msg.height), int(msg.width), int(msg.row_step)
    data = np.asarray(msg.data, dtype=np.uint8)
    if row_step < w * dtype.itemsize or data.size < h * row_step:
        raise MessageError(f"PointCloud2 data of {data.size} bytes does not hold {h} rows of "
                           f"row_step {row_step} ({w} points x point_step {dtype.itemsize})")
    rows = data[: h * row_step].reshape(h, row_step)[:, : w * dtype.itemsize]
    points = np.ascontiguousarray(rows).view(dtype).reshape(-1)
    out = np.zeros((points.size, 4), dtype=np.float32)
    for col, name in enumerate("xyz"):
        out[:, col] = points[name]
    inten = next((n for n in INTENSITY_NAMES if n in dtype.names), None)
    if inten is not None:
        out[:, 3] = points[inten].reshape(points.size, -1)[:, 0]
    return out[np.isfinite(out).all(axis=1)]
