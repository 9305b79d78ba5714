"""Reading grey images and listing image folders, with errors that name the file.

`cv2.imread` returns None for a missing, unreadable or corrupt file; every loader goes through
`read_grey` so that case becomes a `DatasetError` instead of a crash far downstream.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import cv2
import numpy as np

from slam.datasets.base import DatasetError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".pgm", ".ppm", ".bmp", ".tif", ".tiff")


JPEG_TAIL_BYTES = 4096  # how far before the end the end-of-image marker may lie (padding)


def truncated_jpeg(data: bytes | np.ndarray) -> bool:
    """Whether `data` is a JPEG cut short: OpenCV decodes one anyway, greying the missing
    rows, and only libjpeg's stderr says so. A JPEG ends with the EOI marker FF D9."""
    data = bytes(data[:2]) + bytes(data[-JPEG_TAIL_BYTES:])
    return data[:2] == b"\xff\xd8" and b"\xff\xd9" not in data[2:]


def read_grey(path: str | Path) -> np.ndarray:
    """Read an image file as a grey uint8 H x W array (colour is converted, 16-bit scaled)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "image file not found")
    data = np.fromfile(path, dtype=np.uint8)
    if truncated_jpeg(data):
        raise DatasetError(path, "truncated JPEG (no end-of-image marker): the file is cut short")
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if image is None or image.size == 0:
        raise DatasetError(path, "unreadable or corrupt image (OpenCV could not decode it)")
    if image.ndim == 3:
        code = cv2.COLOR_BGRA2GRAY if image.shape[2] == 4 else cv2.COLOR_BGR2GRAY
        image = cv2.cvtColor(image, code)
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    elif image.dtype != np.uint8:
        raise DatasetError(path, f"unsupported image pixel type {image.dtype}")
    return np.ascontiguousarray(image)


def image_size(path: str | Path) -> tuple[int, int]:
    """(width, height) of one image file, read once to fill a sequence's calibration."""
    image = read_grey(path)
    return int(image.shape[1]), int(image.shape[0])


def natural_key(path: Path) -> list[int | str]:
    """Sort key that orders `img_2` before `img_10` (digit runs compare as numbers)."""
    return [int(tok) if tok.isdigit() else tok for tok in re.split(r"(\d+)", path.name)]


def list_images(folder: str | Path, suffixes: tuple[str, ...] = IMAGE_SUFFIXES) -> list[Path]:
    """Image files of a folder in natural order; DatasetError if the folder is missing/empty."""
    folder = Path(folder)
    if not folder.is_dir():
        raise DatasetError(folder, "image folder not found")
    entries = [p for p in folder.iterdir() if p.suffix.lower() in suffixes]
    for p in sorted(entries, key=natural_key):
        if p.is_symlink() and not p.exists():
            raise DatasetError(p, f"dangling symlink: its target {os.readlink(p)} does not exist")
    files = [p for p in entries if p.is_file()]
    if not files:
        raise DatasetError(folder, f"no image files ({', '.join(suffixes)}) in folder")
    return sorted(files, key=natural_key)
