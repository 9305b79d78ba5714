"""KITTI odometry layout and the two-row-calib "snippet" layout.

Odometry: `ROOT/sequences/XX/{image_0,image_1 | image_2,image_3}/NNNNNN.png`, `calib.txt` with
`P0:`..`P3:` and `Tr:` rows, `times.txt`, optional `velodyne/NNNNNN.bin` and
`ROOT/poses/XX.txt`. Snippet: `SEQ/{image_l,image_r}`, `calib.txt` = two unlabelled 3x4 rows
(P0, P1), `SEQ/poses.txt`, no times (fps 10).

KITTI poses are those of camera 0. Rectified camera i has P_i = K [I | t_i], so
x_i = x_0 + t_i with t_i = K^-1 P_i[:, 3]. For the colour pair (cameras 2, 3)
`T_w_cam2 = T_w_cam0 @ inv(T_cam2_cam0)` with `T_cam2_cam0 = [I | t2]`, and
`T_cam2_lidar = T_cam2_cam0 @ Tr`. The baseline is `t_left[0] - t_right[0]`, which is
`-P1[0, 3] / P1[0, 0]` for the grey pair.
"""

from __future__ import annotations

import logging
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slam.datasets.base import Calibration, DatasetError
from slam.datasets.folder import FileSequence
from slam.datasets.images import image_size, list_images
from slam.trajectory import read_kitti_poses, read_timestamps

log = logging.getLogger(__name__)

DEFAULT_FPS = 10.0
_CAMERAS = {"grey": ("P0", "P1"), "colour": ("P2", "P3")}
_FOLDERS = {"grey": ("image_0", "image_1"), "colour": ("image_2", "image_3")}


@dataclass(frozen=True)
class KittiCalib:
    """Projection matrices P0..P3 (3x4, those present) and Tr (4x4 LiDAR->camera 0, or None)."""

    P: dict[str, np.ndarray]
    Tr: np.ndarray | None

    def camera_offset(self, name: str) -> np.ndarray:
        """t = K^-1 P[:, 3], the translation of T_cam_cam0 (x_cam = x_cam0 + t)."""
        P = self.P[name]
        return np.linalg.solve(P[:, :3], P[:, 3])

    def T_cam_cam0(self, name: str) -> np.ndarray:
        T = np.eye(4)
        T[:3, 3] = self.camera_offset(name)
        return T


def _numbers(path: Path, lineno: int, text: str, count: int, label: str) -> np.ndarray:
    try:
        values = np.array([float(v) for v in text.split()], dtype=np.float64)
    except ValueError:
        raise DatasetError(path, f"line {lineno} ({label}): non-numeric value") from None
    if values.size != count:
        raise DatasetError(
            path, f"line {lineno} ({label}): expected {count} numbers, got {values.size}"
        )
    if not np.isfinite(values).all():
        raise DatasetError(path, f"line {lineno} ({label}): NaN or infinite value")
    return values


def read_kitti_calib(path: str | Path) -> KittiCalib:
    """Parse a labelled (`P0: ...`, `Tr: ...`) or unlabelled (rows P0, P1, ...) calib.txt."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "calibration file not found")
    lines = [(i, ln.strip()) for i, ln in enumerate(path.read_text().splitlines(), 1)]
    lines = [(i, ln) for i, ln in lines if ln and not ln.startswith("#")]
    labelled = [(i, ln) for i, ln in lines if ":" in ln]
    rows: dict[str, np.ndarray] = {}
    if labelled:
        for i, ln in labelled:
            key, _, rest = ln.partition(":")
            key = key.strip()
            if key in ("P0", "P1", "P2", "P3", "Tr", "Tr_velo_to_cam"):
                rows["Tr" if key.startswith("Tr") else key] = _numbers(path, i, rest, 12, key)
    else:
        if len(lines) > 4:
            raise DatasetError(path, f"{len(lines)} unlabelled rows; expected 2 to 4 (P0..P3)")
        for k, (i, ln) in enumerate(lines):
            rows[f"P{k}"] = _numbers(path, i, ln, 12, f"P{k}")
    if "P0" not in rows:
        raise DatasetError(path, "no P0 projection matrix (expected a 'P0:' row or first row)")
    P = {k: v.reshape(3, 4) for k, v in rows.items() if k.startswith("P")}
    for name, mat in P.items():
        if abs(np.linalg.det(mat[:, :3])) < 1e-9:
            raise DatasetError(path, f"{name} has a singular 3x3 part")
    Tr = None
    if "Tr" in rows:
        Tr = np.eye(4)
        Tr[:3, :] = rows["Tr"].reshape(3, 4)
    return KittiCalib(P=P, Tr=Tr)


@dataclass(frozen=True)
class _Layout:
    seq_dir: Path
    left_dir: Path
    right_dir: Path | None
    pose_file: Path | None
    name: str


def _detect_layout(path: Path, sequence: str, camera: str) -> _Layout:
    if camera not in _FOLDERS:
        raise ValueError(f"camera must be 'grey' or 'colour', got {camera!r}")
    if (path / "sequences").is_dir():
        seq_dir = path / "sequences" / sequence
        pose_file = path / "poses" / f"{sequence}.txt"
    else:
        seq_dir = path
        pose_file = path.parent.parent / "poses" / f"{path.name}.txt"
        if (path / "poses.txt").exists():
            pose_file = path / "poses.txt"
    if pose_file.exists() and not pose_file.is_file():
        raise DatasetError(pose_file, "is a folder, not a pose file (KITTI pose format, one "
                           "3x4 row per frame)")
    if not seq_dir.is_dir():
        raise DatasetError(seq_dir, "KITTI sequence folder not found")
    left_name, right_name = _FOLDERS[camera]
    if camera == "grey" and not (seq_dir / left_name).is_dir() and (seq_dir / "image_l").is_dir():
        left_name, right_name = "image_l", "image_r"
    if not (seq_dir / left_name).is_dir():
        raise DatasetError(seq_dir / left_name, "image folder not found")
    right_dir = seq_dir / right_name
    return _Layout(
        seq_dir=seq_dir,
        left_dir=seq_dir / left_name,
        right_dir=right_dir if right_dir.is_dir() else None,
        pose_file=pose_file if pose_file.is_file() else None,
        name=f"kitti_{seq_dir.name}",
    )


def _lidar_files(seq_dir: Path, left_files: list[Path]) -> list[Path | None] | None:
    velo = seq_dir / "velodyne"
    if not velo.is_dir():
        return None
    files = [velo / f"{p.stem}.bin" for p in left_files]
    out = [f if f.is_file() else None for f in files]
    missing = sum(f is None for f in out)
    if missing:
        log.warning("%s: %d of %d frames have no scan (lidar=None)", velo, missing, len(out))
    return out


def load_kitti(
    path: str | Path,
    *,
    sequence: str = "00",
    camera: str = "grey",
    fps: float | None = None,
    name: str | None = None,
) -> FileSequence:
    """KITTI odometry sequence (root with `sequences/`, or a sequence/snippet folder directly).

    camera: "grey" (image_0/image_1 with P0/P1, or image_l/image_r) or "colour" (image_2/
    image_3 with P2/P3, read as grey). fps: default from times.txt, else 10.
    """
    path = Path(path)
    layout = _detect_layout(path, sequence, camera)
    calib = read_kitti_calib(layout.seq_dir / "calib.txt")
    p_left, p_right = _CAMERAS[camera]
    for key in (p_left, p_right) if layout.right_dir else (p_left,):
        if key not in calib.P:
            raise DatasetError(layout.seq_dir / "calib.txt", f"no {key} projection matrix")
    left_files = list_images(layout.left_dir)
    right_files = None
    if layout.right_dir is not None:
        right_files = list_images(layout.right_dir)
        if [p.stem for p in right_files] != [p.stem for p in left_files]:
            raise DatasetError(
                layout.right_dir,
                f"right images ({len(right_files)}) do not match the left "
                f"images ({len(left_files)}) name for name",
            )
    n = len(left_files)
    T_left_cam0 = calib.T_cam_cam0(p_left)
    poses = None
    if layout.pose_file is not None:
        poses = read_kitti_poses(layout.pose_file)
        if len(poses) != n:
            raise DatasetError(layout.pose_file, f"{len(poses)} poses but {n} images")
        poses = poses @ np.linalg.inv(T_left_cam0)
    stamps = None
    times_file = layout.seq_dir / "times.txt"
    if times_file.is_file():
        stamps = read_timestamps(times_file)
        if len(stamps) != n:
            raise DatasetError(times_file, f"{len(stamps)} timestamps but {n} images")
    if fps is None:
        steps = np.diff(stamps) if stamps is not None and n > 1 else np.array([])
        fps = 1.0 / float(np.median(steps)) if steps.size and np.median(steps) > 0 else DEFAULT_FPS
    baseline = None
    if right_files is not None:
        baseline = float(calib.camera_offset(p_left)[0] - calib.camera_offset(p_right)[0])
        if not baseline > 0:
            P = calib.P[p_right]
            raise DatasetError(
                layout.seq_dir / "calib.txt",
                f"{p_right} gives a stereo baseline of {baseline:.6g} m ({p_right}[0,3] = "
                f"{P[0, 3]:.6g}); it must be positive: {p_right}[0,3] = -fx * baseline is "
                f"negative for a right camera (are the left and right rows swapped?)")
    lidar_files = _lidar_files(layout.seq_dir, left_files)
    T_cam_lidar = None
    if lidar_files is not None or calib.Tr is not None:
        if calib.Tr is None:
            raise DatasetError(layout.seq_dir / "calib.txt", "velodyne/ present but no Tr row")
        T_cam_lidar = T_left_cam0 @ calib.Tr
    calibration = Calibration(
        K=calib.P[p_left][:, :3].copy(),
        baseline_m=baseline,
        T_cam_lidar=T_cam_lidar,
        image_size=image_size(left_files[0]),
    )
    return FileSequence(
        name=name or layout.name,
        calibration=calibration,
        fps=fps,
        left_files=left_files,
        right_files=right_files,
        lidar_files=lidar_files,
        poses=poses,
        timestamps=stamps,
    )


def link_kitti_slice(root: str | Path, out: str | Path, start: int, stop: int,
                     sequence: str = "00") -> Path:
    """A KITTI-layout copy of frames start..stop-1 of `root`'s sequence (stereo images as
    symbolic links, calib, times and poses rows cut) as sequence `sequence` of `out`: one
    recording split into sessions (multi-session tests and benchmarks)."""
    root, out = Path(root), Path(out)
    src, dst = root / "sequences" / sequence, out / "sequences" / sequence
    for cam in ("image_0", "image_1"):
        (dst / cam).mkdir(parents=True)
        for k, i in enumerate(range(start, stop)):
            os.symlink(src / cam / f"{i:06d}.png", dst / cam / f"{k:06d}.png")
    shutil.copy(src / "calib.txt", dst / "calib.txt")
    for name, target in ((f"sequences/{sequence}/times.txt", dst / "times.txt"),
                         (f"poses/{sequence}.txt", out / "poses" / f"{sequence}.txt")):
        rows = (root / name).read_text().splitlines()[start:stop]
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text("\n".join(rows) + "\n")
    return out
