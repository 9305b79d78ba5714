"""LiDAR scans: KITTI `.bin` and PCD (ascii/binary) -> N x 4 float32 (x, y, z, intensity).

Plus `load_scans`, a LiDAR-only sequence (e.g. MulRan/SC-A-LOAM `Scans/*.pcd` with
`optimized_poses.txt` and `times.txt`). Such frames have no camera: `Frame.left` is an empty
(0, 0) uint8 array, the calibration's K is the identity (there is no camera) and
`T_cam_lidar` is the identity, so the "camera" frame is the LiDAR frame and `gt_pose` is the
LiDAR-to-world pose.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from slam.datasets.base import Calibration, DatasetError

if TYPE_CHECKING:
    from slam.datasets.folder import FileSequence

log = logging.getLogger(__name__)

SCAN_SUFFIXES = (".bin", ".pcd")
_PCD_TYPES = {
    ("F", 4): "<f4",
    ("F", 8): "<f8",
    ("I", 1): "<i1",
    ("I", 2): "<i2",
    ("I", 4): "<i4",
    ("I", 8): "<i8",
    ("U", 1): "<u1",
    ("U", 2): "<u2",
    ("U", 4): "<u4",
    ("U", 8): "<u8",
}
_INTENSITY_NAMES = ("intensity", "i", "reflectance", "remission", "reflectivity")


def read_kitti_bin(path: str | Path) -> np.ndarray:
    """KITTI Velodyne `.bin`: packed float32 (x, y, z, reflectance) records."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "scan file not found")
    size = path.stat().st_size
    if size % 16:
        raise DatasetError(
            path, f"truncated KITTI scan: {size} bytes is not a multiple of 16 (4 x float32)"
        )
    return np.fromfile(path, dtype="<f4").reshape(-1, 4).astype(np.float32, copy=False)


def _parse_pcd_header(path: Path, raw: bytes) -> tuple[dict[str, list[str]], int]:
    """Header keys -> tokens, and the byte offset where the data starts."""
    header: dict[str, list[str]] = {}
    pos = 0
    while True:
        end = raw.find(b"\n", pos)
        if end < 0:
            raise DatasetError(path, "PCD header has no DATA line")
        line = raw[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        header[key.upper()] = values
        if key.upper() == "DATA":
            return header, pos


def _pcd_dtype(path: Path, header: dict[str, list[str]]) -> np.dtype:
    try:
        fields = header["FIELDS"]
        sizes = [int(s) for s in header["SIZE"]]
        types = [t.upper() for t in header["TYPE"]]
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(fields))]
    except (KeyError, ValueError) as exc:
        raise DatasetError(path, f"PCD header lacks or garbles FIELDS/SIZE/TYPE/COUNT ({exc})")
    if not len(fields) == len(sizes) == len(types) == len(counts):
        raise DatasetError(
            path,
            f"unknown PCD field layout: {len(fields)} FIELDS, {len(sizes)} SIZE, "
            f"{len(types)} TYPE, {len(counts)} COUNT entries",
        )
    if not {"x", "y", "z"} <= set(fields):
        raise DatasetError(path, f"unknown PCD field layout: no x/y/z among fields {fields}")
    entries = []
    for k, (name, size, typ, count) in enumerate(zip(fields, sizes, types, counts, strict=True)):
        if (typ, size) not in _PCD_TYPES or count < 1:
            raise DatasetError(
                path,
                f"unknown PCD field layout: field {name!r} has TYPE {typ} SIZE {size} "
                f"COUNT {count}",
            )
        if name in ("x", "y", "z") and count != 1:
            raise DatasetError(path, f"unknown PCD field layout: field {name!r} has COUNT {count}")
        name = name if name != "_" else f"_pad{k}"  # "_" marks padding in PCL files
        entries.append((name, _PCD_TYPES[(typ, size)], (count,) if count > 1 else ()))
    return np.dtype(entries)


def _read_ascii(path: Path, text: bytes, dtype: np.dtype, n_points: int) -> np.ndarray:
    """ASCII PCD rows -> structured array with `dtype`'s fields (values kept as float64)."""
    try:
        table = np.loadtxt(text.decode("ascii").splitlines(), dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise DatasetError(path, f"malformed ascii PCD data ({exc})") from None
    width = sum(max(1, int(np.prod(dtype[n].shape))) for n in dtype.names)
    if table.shape != (n_points, width) and not (n_points == 0 and table.size == 0):
        raise DatasetError(
            path,
            f"ascii PCD data is {table.shape[0]} x {table.shape[1]} values, header "
            f"says {n_points} points x {width} values",
        )
    out = np.zeros(n_points, dtype=[(n, "<f8", dtype[n].shape) for n in dtype.names])
    col = 0
    for n in dtype.names:
        k = max(1, int(np.prod(dtype[n].shape)))
        out[n] = table[:, col : col + k].reshape(out[n].shape)
        col += k
    return out


def read_pcd(path: str | Path) -> np.ndarray:
    """PCD v0.7 (DATA ascii or binary) -> N x 4 float32 (x, y, z, intensity).

    Intensity comes from the first of intensity/i/reflectance/remission/reflectivity; zeros
    when the file has none. Non-finite points (PCL's marker for invalid returns) are dropped.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "scan file not found")
    raw = path.read_bytes()
    header, offset = _parse_pcd_header(path, raw)
    dtype = _pcd_dtype(path, header)
    try:
        if "POINTS" in header:
            n_points = int(header["POINTS"][0])
        else:
            n_points = int(header["WIDTH"][0]) * int(header.get("HEIGHT", ["1"])[0])
    except (KeyError, ValueError, IndexError):
        raise DatasetError(path, "PCD header has no valid POINTS or WIDTH/HEIGHT") from None
    mode = header["DATA"][0].lower() if header["DATA"] else ""
    if mode == "binary":
        need = n_points * dtype.itemsize
        if len(raw) - offset < need:
            raise DatasetError(
                path,
                f"truncated binary PCD: {len(raw) - offset} data bytes, "
                f"{n_points} points x {dtype.itemsize} bytes = {need} expected",
            )
        data = np.frombuffer(raw, dtype=dtype, count=n_points, offset=offset)
    elif mode == "ascii":
        data = _read_ascii(path, raw[offset:], dtype, n_points)
    elif mode == "binary_compressed":
        raise DatasetError(
            path,
            "PCD DATA binary_compressed (LZF) is not supported; re-save it as binary "
            "(e.g. pcl_convert_pcd_ascii_binary in.pcd out.pcd 1)",
        )
    else:
        raise DatasetError(path, f"unknown PCD DATA mode {mode!r} (expected ascii or binary)")
    out = np.zeros((n_points, 4), dtype=np.float32)
    for col, name in enumerate("xyz"):
        out[:, col] = data[name]
    inten = next((n for n in _INTENSITY_NAMES if n in dtype.names), None)
    if inten is None:
        log.info("%s: PCD has no intensity field, using zeros", path)
    else:
        out[:, 3] = data[inten].reshape(n_points, -1)[:, 0]
    finite = np.isfinite(out).all(axis=1)
    if not finite.all():
        log.debug("%s: dropped %d non-finite points", path, int((~finite).sum()))
        out = out[finite]
    return out


def read_scan(path: str | Path) -> np.ndarray:
    """Read a `.bin` (KITTI) or `.pcd` scan by its suffix -> N x 4 float32."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".bin":
        return read_kitti_bin(path)
    if suffix == ".pcd":
        return read_pcd(path)
    raise DatasetError(path, f"unknown scan format {suffix!r} (expected .bin or .pcd)")


def list_scans(folder: str | Path) -> list[Path]:
    """`.bin`/`.pcd` files of a folder, naturally sorted; DatasetError if missing or empty."""
    from slam.datasets.images import natural_key

    folder = Path(folder)
    if not folder.is_dir():
        raise DatasetError(folder, "scan folder not found")
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in SCAN_SUFFIXES]
    if not files:
        raise DatasetError(folder, "no .bin or .pcd scans in folder")
    return sorted(files, key=natural_key)


def scan_rows(files: list[Path]) -> tuple[np.ndarray, bool]:
    """Row of each scan in per-keyframe text files: its numeric stem, else its position;
    and whether the rows came from the names."""
    if all(p.stem.isdigit() for p in files):
        return np.array([int(p.stem) for p in files]), True
    return np.arange(len(files)), False


def _rows_of(path: Path, table: np.ndarray, rows: np.ndarray, what: str,
             by_name: bool) -> np.ndarray:
    if not by_name and len(table) != len(rows):
        raise DatasetError(
            path,
            f"{len(table)} {what} rows for {len(rows)} scans whose names are not frame "
            "numbers: rows follow the sorted scans, so one row per scan is needed (a missing "
            "scan would shift every later row)",
        )
    if rows.max() >= len(table):
        raise DatasetError(
            path,
            f"{len(table)} {what} rows, but the scan named {rows.max()} needs row "
            f"{rows.max()} (0-based)",
        )
    return table[rows]


def _first_existing(folder: Path, names: tuple[str, ...]) -> Path | None:
    return next((folder / n for n in names if (folder / n).is_file()), None)


def _scan_folder(path: Path) -> Path:
    """`path` itself when it holds scans, else `path/Scans` or `path/velodyne`."""
    if any(p.suffix.lower() in SCAN_SUFFIXES for p in path.iterdir()):
        return path
    return next((path / d for d in ("Scans", "velodyne") if (path / d).is_dir()), path / "Scans")


def load_scans(
    path: str | Path,
    *,
    scans: str | Path | None = None,
    poses: str | Path | None = None,
    times: str | Path | None = None,
    fps: float | None = None,
    name: str | None = None,
) -> FileSequence:
    """LiDAR-only sequence from a folder of scans (+ optional KITTI pose file and times file).

    scans: scan folder (relative to `path`); default `path` itself if it holds scans, else
    `path/Scans` or `path/velodyne`. poses/times (paths as given) default to `optimized_poses.txt`/`poses.txt` and `times.txt`
    in `path` when present. Numeric scan names (000123.pcd) select that row of the pose and
    times files (keyframe subsets); otherwise rows follow the sorted order. fps: default from
    the median time step, else 10.
    """
    from slam.datasets.folder import FileSequence
    from slam.trajectory import read_kitti_poses, read_timestamps

    path = Path(path)
    if not path.is_dir():
        raise DatasetError(path, "scan sequence folder not found")
    files = list_scans(_scan_folder(path) if scans is None else path / scans)
    rows, by_name = scan_rows(files)
    pose_path = (
        Path(poses) if poses else _first_existing(path, ("optimized_poses.txt", "poses.txt"))
    )
    pose_array = None
    if pose_path is not None:
        pose_array = _rows_of(pose_path, read_kitti_poses(pose_path), rows, "pose",
                              by_name)
    time_path = Path(times) if times else _first_existing(path, ("times.txt",))
    stamps = None
    if time_path is not None:
        stamps = _rows_of(time_path, read_timestamps(time_path), rows, "timestamp",
                          by_name)
    if fps is None:
        steps = np.diff(stamps) if stamps is not None and len(stamps) > 1 else np.array([])
        fps = 1.0 / float(np.median(steps)) if steps.size and np.median(steps) > 0 else 10.0
    calib = Calibration(K=np.eye(3), baseline_m=None, T_cam_lidar=np.eye(4), image_size=None)
    return FileSequence(
        name=name or path.name,
        calibration=calib,
        fps=fps,
        left_files=None,
        lidar_files=list(files),
        poses=pose_array,
        timestamps=stamps,
    )
