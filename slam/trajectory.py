"""Read and write trajectory files in the KITTI and TUM formats.

KITTI: one pose per line, 12 numbers = the first three rows of the 4x4 camera-to-world matrix,
row-major. TUM: `timestamp tx ty tz qx qy qz qw` per line, `#` starts a comment.
Every malformed row raises `DatasetError` naming the file and the 1-based line number, so a
bad file never turns into a silently wrong trajectory. Rotations are checked for
orthonormality (tolerance `ROTATION_TOL`, loose enough for single-precision files such as the
published ORB-SLAM2 estimates) but kept exactly as written.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from slam.datasets.base import DatasetError
from slam.run_folder import atomic_write_text

ROTATION_TOL = 1e-3
"""Largest allowed |R^T R - I| entry and |det R - 1| of a rotation read from a file."""

QUAT_NORM_TOL = 1e-2
"""Largest allowed |norm(q) - 1| of a TUM quaternion (it is normalised after the check)."""

KITTI_COLUMNS = 12
TUM_COLUMNS = 8


def _numeric_rows(path: Path) -> list[tuple[int, np.ndarray]]:
    """(line number, values) of every non-blank, non-comment line; errors name the line."""
    if not path.exists():
        raise DatasetError(path, "pose file does not exist")
    if not path.is_file():
        raise DatasetError(path, "pose path is not a file")
    try:
        text = path.read_text()
    except UnicodeDecodeError as exc:
        raise DatasetError(path, f"pose file is not text ({exc})") from exc
    rows: list[tuple[int, np.ndarray]] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        body = line.split("#", 1)[0].replace(",", " ").strip()
        if not body:
            continue
        try:
            values = np.array([float(tok) for tok in body.split()], dtype=np.float64)
        except ValueError as exc:
            raise DatasetError(path, f"line {lineno}: non-numeric value ({exc})") from exc
        if not np.all(np.isfinite(values)):
            raise DatasetError(path, f"line {lineno}: NaN or infinite value")
        rows.append((lineno, values))
    if not rows:
        raise DatasetError(path, "pose file is empty (no pose rows)")
    return rows


def _check_columns(path: Path, rows: list[tuple[int, np.ndarray]], expected: int, fmt: str):
    for lineno, values in rows:
        if values.size != expected:
            raise DatasetError(
                path,
                f"line {lineno}: expected {expected} numbers per {fmt} pose row, got {values.size}",
            )


def _check_rotation(path: Path, lineno: int, R: np.ndarray) -> None:
    ortho = np.abs(R.T @ R - np.eye(3)).max()
    det = np.linalg.det(R)
    if ortho > ROTATION_TOL or abs(det - 1.0) > ROTATION_TOL:
        raise DatasetError(
            path,
            f"line {lineno}: rotation is not orthonormal "
            f"(max |R^T R - I| = {ortho:.3g}, det = {det:.6g}, tolerance {ROTATION_TOL:g})",
        )


def read_kitti_poses(path: str | Path) -> np.ndarray:
    """Read a KITTI pose file into an (N, 4, 4) float64 array of camera-to-world poses."""
    path = Path(path)
    rows = _numeric_rows(path)
    _check_columns(path, rows, KITTI_COLUMNS, "KITTI")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    for k, (lineno, values) in enumerate(rows):
        poses[k, :3, :] = values.reshape(3, 4)
        _check_rotation(path, lineno, poses[k, :3, :3])
    return poses


def read_tum_poses(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM file into (timestamps (N,), poses (N, 4, 4)); quaternions are x y z w."""
    path = Path(path)
    rows = _numeric_rows(path)
    _check_columns(path, rows, TUM_COLUMNS, "TUM")
    data = np.stack([values for _, values in rows])
    quats = data[:, 4:8]
    norms = np.linalg.norm(quats, axis=1)
    bad = np.flatnonzero(np.abs(norms - 1.0) > QUAT_NORM_TOL)
    if bad.size:
        k = int(bad[0])
        raise DatasetError(
            path,
            f"line {rows[k][0]}: quaternion norm {norms[k]:.6g} is not 1 "
            f"(tolerance {QUAT_NORM_TOL:g}), so it is no rotation",
        )
    check_increasing(path, data[:, 0], [lineno for lineno, _ in rows], strict=True)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :3] = Rotation.from_quat(quats / norms[:, None]).as_matrix()
    poses[:, :3, 3] = data[:, 1:4]
    return data[:, 0].copy(), poses


def _check_poses(poses: np.ndarray, name: str) -> np.ndarray:
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"{name}: expected an (N, 4, 4) pose array, got shape {poses.shape}")
    if not np.all(np.isfinite(poses)):
        raise ValueError(f"{name}: poses contain NaN or infinite values")
    return poses


def _fmt(x: float) -> str:
    return repr(float(x))


def write_kitti_poses(path: str | Path, poses: np.ndarray) -> Path:
    """Write (N, 4, 4) poses as a KITTI pose file at full (repr) precision; returns the path."""
    path = Path(path)
    poses = _check_poses(poses, str(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [" ".join(_fmt(v) for v in T[:3, :].ravel()) for T in poses]
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path


def write_tum_poses(path: str | Path, timestamps: np.ndarray, poses: np.ndarray) -> Path:
    """Write a TUM file (`t tx ty tz qx qy qz qw`) at full precision; returns the path."""
    path = Path(path)
    poses = _check_poses(poses, str(path))
    timestamps = np.asarray(timestamps, dtype=np.float64).ravel()
    if timestamps.shape[0] != poses.shape[0]:
        raise ValueError(f"{path}: {timestamps.shape[0]} timestamps for {poses.shape[0]} poses")
    if not np.all(np.isfinite(timestamps)):
        raise ValueError(f"{path}: timestamps contain NaN or infinite values")
    quats = Rotation.from_matrix(poses[:, :3, :3]).as_quat()  # x y z w
    quats[quats[:, 3] < 0] *= -1.0  # one sign convention: w >= 0
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for t, T, q in zip(timestamps, poses, quats, strict=True):
        lines.append(" ".join(_fmt(v) for v in (t, *T[:3, 3], *q)))
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path


def detect_format(path: str | Path) -> str:
    """'kitti' (12 numbers per row) or 'tum' (8 numbers per row), from the first pose row."""
    path = Path(path)
    rows = _numeric_rows(path)
    lineno, first = rows[0]
    if first.size == KITTI_COLUMNS:
        return "kitti"
    if first.size == TUM_COLUMNS:
        return "tum"
    raise DatasetError(
        path,
        f"line {lineno}: {first.size} numbers per row is neither KITTI ({KITTI_COLUMNS}) "
        f"nor TUM ({TUM_COLUMNS})",
    )


def read_poses(path: str | Path, fmt: str = "auto") -> tuple[np.ndarray | None, np.ndarray]:
    """Read a KITTI or TUM file: (timestamps or None for KITTI, poses (N, 4, 4)).

    fmt: "auto" (by column count of the first row), "kitti" or "tum".
    """
    if fmt not in ("auto", "kitti", "tum"):
        raise ValueError(f"unknown pose format {fmt!r}; expected 'auto', 'kitti' or 'tum'")
    if fmt == "auto":
        fmt = detect_format(path)
    if fmt == "kitti":
        return None, read_kitti_poses(path)
    return read_tum_poses(path)


def read_timestamps(path: str | Path, strict: bool = False) -> np.ndarray:
    """Read a timestamp file (one number per line, e.g. KITTI `times.txt`) into (N,) seconds;
    `strict` refuses a repeated stamp too (times that pair poses: check_increasing)."""
    path = Path(path)
    rows = _numeric_rows(path)
    _check_columns(path, rows, 1, "timestamp")
    stamps = np.array([values[0] for _, values in rows])
    check_increasing(path, stamps, [lineno for lineno, _ in rows], strict=strict)
    return stamps


def check_increasing(path: str | Path, stamps: np.ndarray,
                     linenos: list[int] | None = None, strict: bool = False) -> None:
    """DatasetError naming the file and line (or data row) of the first timestamp earlier
    than the one before it; `strict` (pose files) refuses a repeat too, which would pair
    two poses with one pose of the other trajectory."""
    stamps = np.asarray(stamps, dtype=np.float64)
    bad = np.flatnonzero(np.diff(stamps) <= 0 if strict else np.diff(stamps) < 0)
    if bad.size:
        k = int(bad[0]) + 1
        where = f"line {linenos[k]}" if linenos is not None else f"row {k + 1}"
        what = "repeats" if stamps[k] == stamps[k - 1] else "is earlier than"
        raise DatasetError(
            path, f"{where}: timestamp {stamps[k]!r} {what} the one before it "
            f"({stamps[k - 1]!r}); timestamps must increase")


def associate_by_time(
    stamps_a: np.ndarray, stamps_b: np.ndarray, max_diff: float = 0.01
) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (ia, ib) of nearest timestamps within max_diff seconds (like evo's sync).

    Every stamp of the shorter list is matched to its nearest stamp in the longer one (ties
    go to the earlier stamp); unmatched stamps are dropped. Both lists must be increasing.
    """
    a = np.asarray(stamps_a, dtype=np.float64).ravel()
    b = np.asarray(stamps_b, dtype=np.float64).ravel()
    for name, s in (("first", a), ("second", b)):
        if s.size == 0 or not np.all(np.isfinite(s)):
            raise ValueError(f"{name} timestamp list is empty or has NaN/inf values")
        if np.any(np.diff(s) < 0):
            raise ValueError(f"{name} timestamp list is not sorted in increasing order")
    swap = b.size < a.size
    short, long_ = (b, a) if swap else (a, b)
    hi = np.clip(np.searchsorted(long_, short, side="right"), 0, long_.size - 1)
    lo = np.clip(hi - 1, 0, long_.size - 1)
    d_hi = np.abs(long_[hi] - short)
    d_lo = np.abs(short - long_[lo])
    nearest = np.where(d_lo <= d_hi, lo, hi)
    ok = np.abs(long_[nearest] - short) <= max_diff
    i_short = np.flatnonzero(ok)
    i_long = nearest[ok]
    return (i_long, i_short) if swap else (i_short, i_long)
