"""Which topics of a bag the rosbag loader reads: given ones are checked, missing ones found.

Detection rules (each ambiguity is an error that lists the candidates):
- left/right: the only image topic is mono; else a pair of image topics that differ only by
  left/right, cam0/cam1, image_0/image_1 or camera_0/camera_1 (rectified topics first, raw
  `Image` before `CompressedImage`); a given left's partner by the same substitution.
- camera_info: `NS/camera_info` for the image topic's namespace or any parent namespace
  (`/cam/left/image_rect/compressed` -> `/cam/left/camera_info`), else the only one.
- lidar: the only PointCloud2 topic (several: none, with a warning); `lidar=""` turns it off.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

from slam.datasets.base import DatasetError

log = logging.getLogger(__name__)

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
INFO = "sensor_msgs/msg/CameraInfo"
CLOUD = "sensor_msgs/msg/PointCloud2"
STEREO_TOKENS = (("left", "right"), ("cam0", "cam1"), ("image_0", "image_1"),
                 ("camera_0", "camera_1"))


@dataclass(frozen=True)
class Topics:
    """The topics a sequence is read from (None: not used)."""

    left: str | None
    right: str | None
    info_left: str | None
    info_right: str | None
    lidar: str | None


def _of(types: dict[str, str], *kinds: str) -> list[str]:
    return sorted(t for t, k in types.items() if k in kinds)


def _check(path: Path, types: dict[str, str], topic: str, kinds: tuple[str, ...],
           what: str) -> str:
    if topic not in types:
        have = _of(types, *kinds)
        raise DatasetError(path, f"{what} topic {topic!r} is not in the bag; its "
                           f"{'/'.join(k.rsplit('/', 1)[-1] for k in kinds)} topics: "
                           f"{', '.join(have) or 'none'}")
    if types[topic] not in kinds:
        raise DatasetError(path, f"{what} topic {topic!r} carries {types[topic]}, not "
                           f"{' or '.join(kinds)}")
    return topic


def partner(topic: str, images: list[str]) -> str | None:
    """The right-camera topic of a left-camera topic, by STEREO_TOKENS, if in `images`."""
    for a, b in STEREO_TOKENS:
        if a in topic and (other := topic.replace(a, b)) in images and other != topic:
            return other
    return None


def _rank(topic: str, types: dict[str, str]) -> tuple[bool, bool]:
    return "rect" not in topic, types[topic] == COMPRESSED


def _stereo_pair(path: Path, types: dict[str, str], images: list[str]) -> tuple[str, str] | None:
    pairs = [(t, p) for t in images if (p := partner(t, images)) is not None]
    if not pairs:
        return None
    pairs.sort(key=lambda lr: _rank(lr[0], types))
    if len(pairs) > 1 and _rank(pairs[0][0], types) == _rank(pairs[1][0], types):
        raise DatasetError(path, "several stereo image pairs: " + "; ".join(
            f"{a} + {b}" for a, b in pairs) + " (choose one with left=... and right=...)")
    return pairs[0]


def camera_info_for(image_topic: str, infos: list[str]) -> str | None:
    """NS/camera_info for the image topic's namespace or the nearest parent that has one."""
    ns = image_topic
    while "/" in ns.strip("/"):
        ns = ns.rsplit("/", 1)[0]
        if f"{ns}/camera_info" in infos:
            return f"{ns}/camera_info"
    return None


def _info(path: Path, types: dict[str, str], image: str, given: str | None, infos: list[str],
          only_one_camera: bool, side: str) -> str:
    if given is not None:
        return _check(path, types, given, (INFO,), f"{side} camera_info")
    found = camera_info_for(image, infos)
    if found is None and only_one_camera and len(infos) == 1:
        found = infos[0]
    if found is None:
        raise DatasetError(path, f"no camera_info topic found for {image} (camera_info "
                           f"topics: {', '.join(infos) or 'none'}); pass info_{side}=TOPIC")
    return found


def _cameras(path: Path, types: dict[str, str], left: str | None, right: str | None,
             mono: bool) -> tuple[str | None, str | None]:
    images = _of(types, IMAGE, COMPRESSED)
    if left is not None:
        _check(path, types, left, (IMAGE, COMPRESSED), "left image")
        if right is None and not mono:
            right = partner(left, images)
    elif right is not None:
        raise DatasetError(path, f"right={right!r} given without left=...")
    elif len(images) == 1:
        left = images[0]
    elif images:
        pair = _stereo_pair(path, types, images)
        if pair is None:
            raise DatasetError(path, f"several image topics and no stereo pair among them: "
                               f"{', '.join(images)} (choose one with left=...)")
        left, right = pair
    if mono:
        right = None
    if right is not None:
        _check(path, types, right, (IMAGE, COMPRESSED), "right image")
    return left, right


def choose_topics(path: Path, types: dict[str, str], *, left: str | None = None,
                  right: str | None = None, info_left: str | None = None,
                  info_right: str | None = None, lidar: str | None = None,
                  mono: bool = False) -> Topics:
    """Check the given topics against the bag's `types` (topic -> msgtype), detect the rest."""
    left, right = _cameras(path, types, left, right, mono)
    clouds = _of(types, CLOUD)
    if lidar is None:
        if len(clouds) == 1:
            lidar = clouds[0]
        elif len(clouds) > 1:
            log.warning("%s: several PointCloud2 topics (%s), reading none; pass lidar=TOPIC",
                        path, ", ".join(clouds))
    elif lidar == "":
        lidar = None
    else:
        _check(path, types, lidar, (CLOUD,), "LiDAR")
    if left is None and lidar is None:
        raise DatasetError(path, "no Image, CompressedImage or PointCloud2 topic to read "
                           f"(topics: {', '.join(f'{t} [{k}]' for t, k in sorted(types.items()))})")
    infos = _of(types, INFO)
    if left is None:
        return Topics(None, None, None, None, lidar)
    info_l = _info(path, types, left, info_left, infos, right is None, "left")
    info_r = None if right is None else _info(path, types, right, info_right, infos, False,
                                              "right")
    if info_r is not None and info_r == info_l:
        raise DatasetError(path, f"left and right images share the camera_info {info_l}; "
                           "pass info_right=TOPIC (or baseline_m)")
    return Topics(left, right, info_l, info_r, lidar)
