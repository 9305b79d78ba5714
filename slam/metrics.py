"""Trajectory accuracy metrics: ATE with Umeyama alignment, RPE, KITTI segment errors.

Pure functions on (N, 4, 4) camera-to-world pose arrays; no I/O. ATE and RPE follow the
definitions of evo (Grupp 2017) so figures can be compared with published ones; the KITTI
segment errors follow the official KITTI odometry devkit (`evaluate_odometry.cpp`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from odometry.geometry import se3_inverse

KITTI_LENGTHS = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)


@dataclass(frozen=True)
class ErrorStatistics:
    """Summary statistics of a per-frame (ATE) or per-pair (RPE) error vector."""

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    errors: np.ndarray

    @staticmethod
    def of(errors: np.ndarray) -> dict[str, object]:
        errors = np.asarray(errors, dtype=np.float64)
        return {
            "rmse": float(np.sqrt(np.mean(errors**2))),
            "mean": float(np.mean(errors)),
            "median": float(np.median(errors)),
            "std": float(np.std(errors)),
            "min": float(np.min(errors)),
            "max": float(np.max(errors)),
            "errors": errors,
        }

    def summary(self) -> dict[str, float]:
        """The scalar statistics as a JSON-serialisable dict."""
        return {k: getattr(self, k) for k in ("rmse", "mean", "median", "std", "min", "max")}


@dataclass(frozen=True)
class AteResult(ErrorStatistics):
    """Absolute trajectory error (metres) after aligning the estimate to the ground truth.

    The aligned estimate position is `s * R @ p_est + t`.
    """

    align: str = "se3"
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))
    s: float = 1.0


@dataclass(frozen=True)
class RpeResult(ErrorStatistics):
    """Relative pose error over index pairs (i, j): metres (trans) or degrees (rot)."""

    kind: str = "trans"
    delta: float = 1.0
    delta_unit: str = "frames"
    pairs: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), dtype=int))


@dataclass(frozen=True)
class SegmentLengthError:
    """KITTI errors of all segments of one length."""

    length_m: float
    t_rel_percent: float
    r_rel_deg_per_100m: float
    count: int


@dataclass(frozen=True)
class KittiErrors:
    """KITTI devkit relative errors averaged over all segments of all lengths.

    segments: (M, 4) rows of (first_frame, length_m, t_err / length, r_err_rad / length).
    """

    t_rel_percent: float
    r_rel_deg_per_100m: float
    num_segments: int
    per_length: list[SegmentLengthError]
    segments: np.ndarray


def check_poses(poses: np.ndarray, name: str, min_poses: int = 1) -> np.ndarray:
    """Validate an (N, 4, 4) pose array (shape, finiteness, length); returns float64."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"{name}: expected an (N, 4, 4) pose array, got shape {poses.shape}")
    if poses.shape[0] < min_poses:
        raise ValueError(f"{name}: needs at least {min_poses} poses, got {poses.shape[0]}")
    if not np.all(np.isfinite(poses)):
        bad = int(np.flatnonzero(~np.isfinite(poses).all(axis=(1, 2)))[0])
        raise ValueError(f"{name}: pose {bad} contains NaN or infinite values")
    return poses


def _check_pair(est: np.ndarray, gt: np.ndarray, min_poses: int) -> tuple[np.ndarray, np.ndarray]:
    est = check_poses(est, "estimate", min_poses)
    gt = check_poses(gt, "ground truth", min_poses)
    if est.shape[0] != gt.shape[0]:
        raise ValueError(
            f"estimate has {est.shape[0]} poses but ground truth has {gt.shape[0]}: "
            "associate them (e.g. by timestamp) first"
        )
    return est, gt


def path_distances(poses: np.ndarray) -> np.ndarray:
    """Distance travelled along the path up to each pose, (N,), starting at 0."""
    poses = check_poses(poses, "poses")
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def umeyama_alignment(
    src: np.ndarray, dst: np.ndarray, with_scale: bool = False
) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares (R, t, s) minimising sum |dst_i - (s R src_i + t)|^2 (Umeyama 1991).

    src, dst: (3, N) point sets. s is 1 unless with_scale.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.ndim != 2 or src.shape[0] != 3 or src.shape != dst.shape:
        raise ValueError(
            f"umeyama_alignment needs two (3, N) arrays of equal shape, got {src.shape} "
            f"and {dst.shape}"
        )
    if not (np.all(np.isfinite(src)) and np.all(np.isfinite(dst))):
        raise ValueError("umeyama_alignment: points contain NaN or infinite values")
    n = src.shape[1]
    mean_src = src.mean(axis=1)
    mean_dst = dst.mean(axis=1)
    src_c = src - mean_src[:, None]
    dst_c = dst - mean_dst[:, None]
    var_src = np.sum(src_c**2) / n
    cov = dst_c @ src_c.T / n
    u, d, vt = np.linalg.svd(cov)
    if np.count_nonzero(d > np.finfo(d.dtype).eps) < 2:
        raise ValueError(
            "umeyama_alignment: the points are degenerate (all on a line or a point), "
            "so no rotation can be estimated"
        )
    S = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0.0:
        S[2, 2] = -1.0
    R = u @ S @ vt
    s = float(np.trace(np.diag(d) @ S) / var_src) if with_scale else 1.0
    t = mean_dst - s * R @ mean_src
    return R, t, s


def ate(est: np.ndarray, gt: np.ndarray, align: str = "se3") -> AteResult:
    """Absolute trajectory error of positions after SE(3)/Sim(3) Umeyama alignment or none."""
    if align not in ("se3", "sim3", "none"):
        raise ValueError(f"unknown alignment {align!r}; expected 'se3', 'sim3' or 'none'")
    est, gt = _check_pair(est, gt, min_poses=3 if align != "none" else 1)
    p_est = est[:, :3, 3]
    p_gt = gt[:, :3, 3]
    if align == "none":
        R, t, s = np.eye(3), np.zeros(3), 1.0
    else:
        R, t, s = umeyama_alignment(p_est.T, p_gt.T, with_scale=align == "sim3")
    aligned = s * p_est @ R.T + t
    errors = np.linalg.norm(aligned - p_gt, axis=1)
    return AteResult(**ErrorStatistics.of(errors), align=align, R=R, t=t, s=s)


def _pairs_by_frames(n: int, delta: int) -> np.ndarray:
    ids = np.arange(0, n, delta)
    return np.stack([ids[:-1], ids[1:]], axis=1)


def _pairs_by_path(positions: np.ndarray, delta: float) -> np.ndarray:
    """Consecutive pairs whose travelled distance first reaches delta (evo's definition)."""
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    ids = [0]
    travelled = 0.0
    for i, step in enumerate(steps, start=1):
        travelled += float(step)
        if travelled >= delta:
            ids.append(i)
            travelled = 0.0
    ids_arr = np.asarray(ids)
    return np.stack([ids_arr[:-1], ids_arr[1:]], axis=1)


def rotation_angles(R: np.ndarray) -> np.ndarray:
    """Rotation angle (rad) of each (N, 3, 3) rotation, via the nearest proper rotation."""
    return Rotation.from_matrix(R).magnitude()


def rpe(
    est: np.ndarray,
    gt: np.ndarray,
    delta: float = 1,
    delta_unit: str = "frames",
    kind: str = "trans",
    pairs_from: str = "gt",
) -> RpeResult:
    """Relative pose error over consecutive index pairs delta apart (evo's definition).

    E_ij = inv(inv(gt_i) gt_j) @ (inv(est_i) est_j); kind "trans" gives |t(E)| in metres,
    "rot" the rotation angle of E in degrees. delta_unit "frames" takes pairs
    (0, d), (d, 2d), ...; "meters" starts a new pair each time the path of `pairs_from`
    ("gt" or "est"; evo's default is "est") has covered at least delta metres.
    """
    if kind not in ("trans", "rot"):
        raise ValueError(f"unknown RPE kind {kind!r}; expected 'trans' or 'rot'")
    if delta_unit not in ("frames", "meters"):
        raise ValueError(f"unknown delta unit {delta_unit!r}; expected 'frames' or 'meters'")
    if pairs_from not in ("gt", "est"):
        raise ValueError(f"unknown pairs_from {pairs_from!r}; expected 'gt' or 'est'")
    if not np.isfinite(delta) or delta <= 0:
        raise ValueError(f"RPE delta must be a positive number, got {delta}")
    if delta_unit == "frames" and float(delta) != int(delta):
        raise ValueError(f"RPE delta in frames must be an integer, got {delta}")
    est, gt = _check_pair(est, gt, min_poses=2)
    if delta_unit == "frames":
        pairs = _pairs_by_frames(est.shape[0], int(delta))
    else:
        pairs = _pairs_by_path((gt if pairs_from == "gt" else est)[:, :3, 3], float(delta))
    if pairs.shape[0] == 0:
        raise ValueError(
            f"RPE delta {delta} {delta_unit} gives no pose pair on a trajectory of "
            f"{est.shape[0]} poses; use a smaller delta"
        )
    i, j = pairs[:, 0], pairs[:, 1]
    gt_rel = se3_inverse(gt[i]) @ gt[j]
    est_rel = se3_inverse(est[i]) @ est[j]
    E = se3_inverse(gt_rel) @ est_rel
    if kind == "trans":
        errors = np.linalg.norm(E[:, :3, 3], axis=1)
    else:
        errors = np.rad2deg(rotation_angles(E[:, :3, :3]))
    return RpeResult(
        **ErrorStatistics.of(errors),
        kind=kind,
        delta=float(delta),
        delta_unit=delta_unit,
        pairs=pairs,
    )


def kitti_segment_errors(
    est: np.ndarray,
    gt: np.ndarray,
    lengths: tuple[float, ...] = KITTI_LENGTHS,
    step: int = 10,
) -> KittiErrors:
    """KITTI odometry devkit errors: mean over all (first_frame, length) segments.

    first_frame runs 0, step, 2*step, ...; a segment ends at the first frame whose ground-truth
    path distance exceeds that of first_frame by more than the length. Per segment the error
    pose is inv(inv(est_a) est_b) @ (inv(gt_a) gt_b); t_err = |t| / length and
    r_err = angle / length (angle from the trace, as the devkit does). Results are in % and in
    degrees per 100 m.
    """
    if len(lengths) == 0 or any(not np.isfinite(v) or v <= 0 for v in lengths):
        raise ValueError(f"segment lengths must be positive numbers, got {lengths}")
    if int(step) != step or step < 1:
        raise ValueError(f"segment step must be a positive integer, got {step}")
    est, gt = _check_pair(est, gt, min_poses=2)
    dist = path_distances(gt)
    first = np.arange(0, gt.shape[0], int(step))
    rows = []
    for length in lengths:
        last = np.searchsorted(dist, dist[first] + length, side="right")
        ok = last < gt.shape[0]
        a, b = first[ok], last[ok]
        if a.size == 0:
            continue
        # General matrix inverses, as the devkit: file rotations are not exactly orthonormal.
        gt_rel = np.linalg.inv(gt[a]) @ gt[b]
        est_rel = np.linalg.inv(est[a]) @ est[b]
        err = np.linalg.inv(est_rel) @ gt_rel
        cos = 0.5 * (np.trace(err[:, :3, :3], axis1=1, axis2=2) - 1.0)
        r_err = np.arccos(np.clip(cos, -1.0, 1.0))
        t_err = np.linalg.norm(err[:, :3, 3], axis=1)
        rows.append(np.stack([a, np.full(a.shape, length), t_err / length, r_err / length], 1))
    if not rows:
        raise ValueError(
            f"ground-truth path ({dist[-1]:.1f} m) is shorter than the shortest KITTI segment "
            f"({min(lengths)} m)"
        )
    segments = np.concatenate(rows)
    per_length = []
    for length in lengths:
        sel = segments[segments[:, 1] == length]
        if sel.shape[0]:
            per_length.append(
                SegmentLengthError(
                    length_m=float(length),
                    t_rel_percent=float(sel[:, 2].mean() * 100.0),
                    r_rel_deg_per_100m=float(np.rad2deg(sel[:, 3].mean()) * 100.0),
                    count=int(sel.shape[0]),
                )
            )
    return KittiErrors(
        t_rel_percent=float(segments[:, 2].mean() * 100.0),
        r_rel_deg_per_100m=float(np.rad2deg(segments[:, 3].mean()) * 100.0),
        num_segments=int(segments.shape[0]),
        per_length=per_length,
        segments=segments,
    )
