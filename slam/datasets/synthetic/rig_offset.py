"""A rectification offset injected into a stereo rig's right images (tests and benchmarks).

The stereo VO models `u_r = u_r_ideal + c0 + c1 (u_r_ideal - cx) / fx` (odometry.local_ba);
`offset_right_images` resamples ideal right images so they carry that offset;
`offset_world_right_images` does it in place to a world written by `fildslam synth`.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


def offset_right_images(rights: list[np.ndarray], K: np.ndarray,
                        c: tuple[float, float] = (1.0, 1.0)) -> list[np.ndarray]:
    """Right images resampled as by a rig offset c = (c0, c1) px (principal point and focal)."""
    h, w = rights[0].shape
    fx, cx = float(K[0, 0]), float(K[0, 2])
    u = np.arange(w, dtype=np.float32)
    map_x = np.repeat((cx + (u - cx - c[0]) / (1 + c[1] / fx))[None], h, 0).astype(np.float32)
    map_y = np.repeat(np.arange(h, dtype=np.float32)[:, None], w, 1)
    return [cv2.remap(r, map_x, map_y, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
            for r in rights]


def offset_world_right_images(root: str | Path, K: np.ndarray, sequence: str = "00",
                              c: tuple[float, float] = (1.0, 1.0)) -> None:
    """Resample the right images (`image_1`) of a KITTI-layout world in place by offset c."""
    files = sorted((Path(root) / "sequences" / sequence / "image_1").glob("*.png"))
    if not files:
        raise FileNotFoundError(f"{root}: no right images under sequences/{sequence}/image_1")
    rights = [cv2.imread(str(f), cv2.IMREAD_UNCHANGED) for f in files]
    for f, img in zip(files, offset_right_images(rights, K, c), strict=True):
        if not cv2.imwrite(str(f), img):
            raise OSError(f"{f}: could not write the offset right image")
