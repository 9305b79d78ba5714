"""A rectification offset injected into a stereo rig's right images (tests and benchmarks).

The stereo VO models `u_r = u_r_ideal + c0 + c1 (u_r_ideal - cx) / fx` (odometry.local_ba),
optionally `+ c2 (v - cy) / fy`: the column shift of a right camera rolled about its optical
axis, whose rows then also tilt, `v_r = v - c2 (u - cx) / fx` (the stereo VO does not model
that part: its BA takes v from the left image). `offset_right_images` resamples ideal right
images so they carry that offset; `offset_world_right_images` does it in place to a world
written by `fildslam synth`; `write_offset_world` renders such a world with its offset (the
benchmarks' offset towns), once.
"""

from __future__ import annotations

import contextlib
import io
import json
import shutil
from pathlib import Path

import cv2
import numpy as np


def offset_right_images(rights: list[np.ndarray], K: np.ndarray,
                        c: tuple[float, ...] = (1.0, 1.0)) -> list[np.ndarray]:
    """Right images resampled as by a rig offset c = (c0, c1[, c2]) px (principal point,
    focal, and with c2 a roll: columns and rows, to first order)."""
    if len(c) not in (2, 3):
        raise ValueError(f"rig offset: expected (c0, c1) or (c0, c1, c2), got {c}")
    h, w = rights[0].shape
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    u = np.arange(w, dtype=np.float32)
    map_x = np.repeat((cx + (u - cx - c[0]) / (1 + c[1] / fx))[None], h, 0).astype(np.float32)
    map_y = np.repeat(np.arange(h, dtype=np.float32)[:, None], w, 1)
    if len(c) > 2 and c[2]:
        v = np.arange(h, dtype=np.float64)[:, None]
        map_x = (map_x - c[2] * (v - cy) / fy / (1 + c[1] / fx)).astype(np.float32)
        map_y = (map_y + c[2] * (u[None].astype(np.float64) - cx) / fx).astype(np.float32)
    return [cv2.remap(r, map_x, map_y, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
            for r in rights]


def offset_world_right_images(root: str | Path, K: np.ndarray, sequence: str = "00",
                              c: tuple[float, ...] = (1.0, 1.0)) -> None:
    """Resample the right images (`image_1`) of a KITTI-layout world in place by offset c."""
    files = sorted((Path(root) / "sequences" / sequence / "image_1").glob("*.png"))
    if not files:
        raise FileNotFoundError(f"{root}: no right images under sequences/{sequence}/image_1")
    rights = [cv2.imread(str(f), cv2.IMREAD_UNCHANGED) for f in files]
    for f, img in zip(files, offset_right_images(rights, K, c), strict=True):
        if not cv2.imwrite(str(f), img):
            raise OSError(f"{f}: could not write the offset right image")


def write_offset_world(root: str | Path, seed: int, frames: int,
                       c: tuple[float, ...] | None = (1.0, 1.0), **synth) -> Path:
    """Synthetic town `seed` (`fildslam synth` layout; `synth`: its other arguments, e.g.
    lidar) in root, right images resampled by the rig offset c (None: as rendered).
    A finished world records its arguments in `rig_offset.json` and a later call with the
    same ones reuses it; anything else in root (another world, or one a kill left half
    offset) is rendered again."""
    from slam.datasets.factory import load_sequence
    from slam.datasets.synthetic.write import synth_command
    from slam.run_folder import atomic_write_text

    root = Path(root)
    spec = {"seed": seed, "frames": frames, "c": None if c is None else list(c), **synth}
    marker = root / "rig_offset.json"
    try:
        if json.loads(marker.read_text()) == spec:
            return root
    except (OSError, json.JSONDecodeError):
        pass
    shutil.rmtree(root, ignore_errors=True)
    with contextlib.redirect_stdout(io.StringIO()):
        synth_command(root, frames=frames, seed=seed, progress=False, **synth)
    if c is not None:
        K = load_sequence("kitti", root, sequence="00").calibration.K
        offset_world_right_images(root, K, c=tuple(c))
    atomic_write_text(marker, json.dumps(spec))
    return root
