"""Writers of tiny on-disk datasets (KITTI odometry layout, PCD files) with known contents."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

# KITTI 00's real calibration (calib.txt of sequence 00), used as the tiny tree's truth.
FX, CX, CY = 718.856, 607.1928, 185.2157
P_ROWS = {
    "P0": [FX, 0, CX, 0, 0, FX, CY, 0, 0, 0, 1, 0],
    "P1": [FX, 0, CX, -386.1448, 0, FX, CY, 0, 0, 0, 1, 0],
    "P2": [FX, 0, CX, 45.38225, 0, FX, CY, -0.1130887, 0, 0, 1, 0.003779761],
    "P3": [FX, 0, CX, -337.2877, 0, FX, CY, 2.369057, 0, 0, 1, 0.004915215],
}
TR_ROW = [
    4.276802e-04,
    -9.999672e-01,
    -8.084491e-03,
    -1.198459e-02,
    -7.210626e-03,
    8.081198e-03,
    -9.999413e-01,
    -5.403984e-02,
    9.999738e-01,
    4.859485e-04,
    -7.206933e-03,
    -2.921968e-01,
]


@dataclass
class KittiTree:
    root: Path
    images: dict[str, list[np.ndarray]]  # folder name -> grey images
    scans: list[np.ndarray]
    poses: np.ndarray  # camera-0 poses (N, 4, 4)
    times: np.ndarray


def fmt_row(values) -> str:
    return " ".join(f"{float(v):.12e}" for v in values)


def random_poses(n: int, rng: np.random.Generator) -> np.ndarray:
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.2, (n, 3))).as_matrix()
    poses[:, :3, 3] = np.cumsum(rng.normal(0, 1.0, (n, 3)), axis=0)
    poses[0] = np.eye(4)
    return poses


def write_kitti_tree(
    root: Path, n: int = 3, size: tuple[int, int] = (40, 24), seed: int = 0, sequence: str = "00"
) -> KittiTree:
    """KITTI odometry layout: sequences/XX/{image_0..3, velodyne, calib.txt, times.txt} and
    poses/XX.txt, with random images, scans and poses."""
    rng = np.random.default_rng(seed)
    seq = root / "sequences" / sequence
    images: dict[str, list[np.ndarray]] = {}
    for folder in ("image_0", "image_1", "image_2", "image_3"):
        (seq / folder).mkdir(parents=True)
        images[folder] = []
        for i in range(n):
            img = rng.integers(0, 256, (size[1], size[0]), dtype=np.uint8)
            if folder in ("image_2", "image_3"):  # colour files: write BGR, expect its grey
                bgr = rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8)
                cv2.imwrite(str(seq / folder / f"{i:06d}.png"), bgr)
                img = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
            else:
                cv2.imwrite(str(seq / folder / f"{i:06d}.png"), img)
            images[folder].append(img)
    (seq / "velodyne").mkdir()
    scans = []
    for i in range(n):
        pts = rng.normal(0, 10, (100 + i, 4)).astype(np.float32)
        pts.tofile(seq / "velodyne" / f"{i:06d}.bin")
        scans.append(pts)
    lines = [f"{k}: {fmt_row(v)}" for k, v in P_ROWS.items()] + [f"Tr: {fmt_row(TR_ROW)}"]
    (seq / "calib.txt").write_text("\n".join(lines) + "\n")
    times = np.arange(n) * 0.103 + 0.5
    (seq / "times.txt").write_text("\n".join(f"{t:.6e}" for t in times) + "\n")
    poses = random_poses(n, rng)
    (root / "poses").mkdir()
    (root / "poses" / f"{sequence}.txt").write_text(
        "\n".join(fmt_row(T[:3].ravel()) for T in poses) + "\n"
    )
    return KittiTree(root, images, scans, poses, times)


def write_pcd(
    path: Path, fields: list[tuple[str, str, int]], data: np.ndarray, mode: str = "binary"
) -> None:
    """PCD v0.7 file; fields = [(name, TYPE, SIZE)], data a structured array with those names."""
    header = [
        "# .PCD v0.7 - Point Cloud Data file format",
        "VERSION 0.7",
        "FIELDS " + " ".join(f[0] for f in fields),
        "SIZE " + " ".join(str(f[2]) for f in fields),
        "TYPE " + " ".join(f[1] for f in fields),
        "COUNT " + " ".join("1" for _ in fields),
        f"WIDTH {len(data)}",
        "HEIGHT 1",
        "VIEWPOINT 0 0 0 1 0 0 0",
        f"POINTS {len(data)}",
        f"DATA {mode}",
    ]
    head = ("\n".join(header) + "\n").encode()
    if mode == "ascii":
        body = "\n".join(" ".join(repr(v.item()) for v in row) for row in data).encode() + b"\n"
    else:
        body = data.tobytes()
    path.write_bytes(head + body)
