"""Loop-closure ground truth as an N x N uint8 matrix, entry [i, j] = 1 when the later frame i
closes a loop with the earlier frame j (i > j, strictly lower triangular).

Sources: MATLAB `.mat` (BoTW-LCD `groundTruthMatrix<NAME>`), `.npy`, text pairs `i j`, or
poses (`loops_from_poses`). Files stored the other way round (upper triangular or symmetric)
are normalised: the loop relation is symmetric, so the result is `tril(M | M^T, -1)`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import scipy.io
from scipy.spatial import cKDTree

from slam.datasets.base import DatasetError

_HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"


def _nonzero(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Row and column indices of the nonzero entries, sorted by row then column; reads the
    memory in storage order (MATLAB files load column-major)."""
    order = "F" if m.flags.f_contiguous and not m.flags.c_contiguous else "C"
    flat = np.flatnonzero(m.ravel(order=order))
    i, j = np.unravel_index(flat, m.shape, order=order)
    if order == "F":
        sort = np.lexsort((j, i))
        i, j = i[sort], j[sort]
    return i, j


def normalise_loop_matrix(path: str | Path, matrix: np.ndarray) -> np.ndarray:
    """Check a square 0/1 matrix and fold it into the strictly lower triangle as uint8."""
    m = np.asarray(matrix)
    if m.ndim != 2 or m.shape[0] != m.shape[1]:
        raise DatasetError(path, f"loop matrix must be square, got shape {m.shape}")
    if m.dtype.kind not in "biuf":
        raise DatasetError(path, f"loop matrix has non-numeric dtype {m.dtype}")
    if m.dtype.kind == "f" and not np.isfinite(m).all():
        raise DatasetError(path, "loop matrix has NaN or infinite entries")
    if not ((m == 0) | (m == 1)).all():
        raise DatasetError(path, "loop matrix entries must be 0 or 1")
    i, j = _nonzero(m)  # sparse: far faster than np.tril on a dense 4541^2 matrix
    out = np.zeros(m.shape, dtype=np.uint8)
    off = i != j
    out[np.maximum(i, j)[off], np.minimum(i, j)[off]] = 1
    return out


def _load_mat(path: Path) -> np.ndarray:
    with path.open("rb") as fh:
        head = fh.read(520)
    if head[512:520] == _HDF5_MAGIC or head.startswith(_HDF5_MAGIC):
        raise DatasetError(
            path,
            "MATLAB v7.3 (HDF5) file: not readable with scipy.io.loadmat; re-save it in "
            "MATLAB with save(..., '-v7') or convert it to .npy",
        )
    try:
        data = scipy.io.loadmat(str(path))
    except (ValueError, TypeError, OSError) as exc:
        raise DatasetError(path, f"not a readable MATLAB file ({exc})") from None
    arrays = {
        k: v
        for k, v in data.items()
        if not k.startswith("__")
        and isinstance(v, np.ndarray)
        and v.ndim == 2
        and v.shape[0] == v.shape[1]
    }
    preferred = [k for k in arrays if k.startswith("groundTruthMatrix")]
    keys = preferred or list(arrays)
    if len(keys) != 1:
        raise DatasetError(
            path, f"expected one square matrix (groundTruthMatrix<NAME>), found {keys or 'none'}"
        )
    return arrays[keys[0]]


def _load_pairs(path: Path, n_frames: int | None) -> np.ndarray:
    if n_frames is None:
        raise DatasetError(path, "a text list of loop pairs needs n_frames")
    m = np.zeros((n_frames, n_frames), dtype=np.uint8)
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        body = line.split("#", 1)[0].replace(",", " ").split()
        if not body:
            continue
        try:
            i, j = (int(v) for v in body)
        except ValueError:
            raise DatasetError(path, f"line {lineno}: expected two frame indices 'i j'") from None
        if not (0 <= i < n_frames and 0 <= j < n_frames) or i == j:
            raise DatasetError(
                path, f"line {lineno}: pair ({i}, {j}) invalid for {n_frames} frames"
            )
        m[i, j] = 1
    return m


def load_loop_matrix(path: str | Path, n_frames: int | None = None) -> np.ndarray:
    """Read loop ground truth (.mat, .npy, or .txt/.csv pairs) -> (N, N) uint8, [later, earlier].

    n_frames: required for pair lists; for matrices it is checked against the file.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "loop ground-truth file not found")
    suffix = path.suffix.lower()
    if suffix == ".mat":
        raw = _load_mat(path)
    elif suffix == ".npy":
        try:
            raw = np.load(path, allow_pickle=False)
        except ValueError as exc:
            raise DatasetError(path, f"not a plain numeric .npy array ({exc})") from None
    elif suffix in (".txt", ".csv"):
        raw = _load_pairs(path, n_frames)
    else:
        raise DatasetError(path, f"unknown loop ground-truth format {suffix!r}")
    matrix = normalise_loop_matrix(path, raw)
    if n_frames is not None and matrix.shape[0] != n_frames:
        raise DatasetError(
            path,
            f"loop matrix is {matrix.shape[0]} x {matrix.shape[0]}, "
            f"the sequence has {n_frames} frames",
        )
    return matrix


def loops_from_poses(
    poses: np.ndarray,
    max_distance_m: float = 10.0,
    max_angle_deg: float | None = 60.0,
    min_gap_frames: int = 100,
) -> np.ndarray:
    """Loop matrix from camera-to-world poses: [i, j] = 1 for i - j >= min_gap_frames when the
    camera centres are within max_distance_m and the viewing directions (camera z axes) within
    max_angle_deg (None: any direction). Defaults follow the usual GPS-style 10 m criterion."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"poses must be (N, 4, 4), got {poses.shape}")
    if not np.isfinite(poses).all():
        raise ValueError("poses contain NaN or infinite values")
    if min_gap_frames < 1:
        raise ValueError("min_gap_frames must be >= 1 (a frame is no loop with itself)")
    n = len(poses)
    matrix = np.zeros((n, n), dtype=np.uint8)
    if n < 2:
        return matrix
    pairs = cKDTree(poses[:, :3, 3]).query_pairs(max_distance_m, output_type="ndarray")
    if pairs.size == 0:
        return matrix
    later, earlier = pairs.max(axis=1), pairs.min(axis=1)
    keep = later - earlier >= min_gap_frames
    if max_angle_deg is not None:
        z = poses[:, :3, 2]
        cos = np.einsum("ij,ij->i", z[later], z[earlier])
        keep &= cos >= np.cos(np.radians(max_angle_deg))
    matrix[later[keep], earlier[keep]] = 1
    return matrix


def loop_pairs(matrix: np.ndarray) -> np.ndarray:
    """(M, 2) int64 array of (query, match) pairs with query > match, sorted by query."""
    query, match = _nonzero(np.asarray(matrix))
    keep = query > match
    return np.stack([query[keep], match[keep]], axis=1).astype(np.int64)


def query_frames(matrix: np.ndarray) -> np.ndarray:
    """Indices of the frames that close at least one loop (rows with a positive entry)."""
    return np.unique(loop_pairs(matrix)[:, 0])
