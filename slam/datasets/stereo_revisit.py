"""A stereo revisit: one stereo drive replayed as two traverses of the same road.

The left camera's frames (every second one) form the first traverse; the right camera's
frames in between, played `gap_s` later, revisit it. The images are real and the truth is
exact (ground-truth poses plus the rig's baseline), which no real revisit set at hand offers
at a resolution the geometry can verify. It is easier than a real revisit: the same moment
of the same drive, so no change of light or traffic, and a viewpoint change of one baseline
sideways plus a frame's travel along the road. Frames of another place may come first as
distractors: any detection of one is false.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slam.datasets.base import DatasetError, Sequence
from slam.datasets.loop_truth import loops_from_poses


@dataclass(frozen=True)
class RevisitStream:
    """Images in stream order with their times and loop truth ([i, j] = 1: the later frame i
    revisits the earlier frame j; only query-to-database pairs)."""

    images: list[np.ndarray]
    timestamps: list[float]
    loop_matrix: np.ndarray
    n_database: int  # frames before the first query (distractors + first traverse)
    source_frames: list[tuple[str, str, int]]  # (sequence name, "left" | "right", frame)


def _poses(seq: Sequence, indices: range) -> np.ndarray:
    all_poses = seq.gt_poses
    if all_poses is None:
        raise DatasetError(seq.name, "no ground-truth poses: a stereo revisit needs them")
    poses = np.asarray(all_poses, np.float64)[list(indices)]
    bad = [i for i, p in zip(indices, poses, strict=True) if not np.isfinite(p).all()]
    if bad:
        raise DatasetError(seq.name, f"frames {bad[:5]} have no ground-truth pose")
    return poses


def stereo_revisit_stream(
    seq: Sequence,
    distractors: Sequence | None = None,
    *,
    gap_s: float = 1000.0,
    max_distance_m: float = 6.0,
    max_angle_deg: float = 40.0,
) -> RevisitStream:
    """The stream [distractors' left frames, seq's even left frames, seq's odd right frames],
    the database 1/fps apart, the queries 2/fps apart from `gap_s` after the last database
    frame; truth by `loops_from_poses` (the towns' 6 m / 40 deg rule) on seq's frames, the
    right camera's centre one baseline along the left camera's x axis."""
    n = len(seq)
    if n < 4:
        raise DatasetError(seq.name, f"{n} frames: a stereo revisit needs at least 4")
    baseline = seq.calibration.baseline_m
    if baseline is None or not np.isfinite(baseline) or baseline <= 0:
        raise DatasetError(seq.name, "no stereo baseline in the calibration")
    dt = 1.0 / seq.fps
    images, times, frames = [], [], []
    for k in range(len(distractors) if distractors is not None else 0):
        images.append(distractors[k].left)
        times.append(k * dt)
        frames.append((distractors.name, "left", k))
    first, second = range(0, n, 2), range(1, n, 2)
    poses = _poses(seq, range(n))
    for k in first:
        images.append(seq[k].left)
        times.append(len(times) * dt)
        frames.append((seq.name, "left", k))
    n_database = len(images)
    start = times[-1] + gap_s
    for j, k in enumerate(second):
        right = seq[k].right
        if right is None:
            raise DatasetError(seq.name, f"frame {k} has no right image")
        images.append(right)
        times.append(start + 2 * j * dt)
        frames.append((seq.name, "right", k))
    to_right = np.eye(4)
    to_right[0, 3] = baseline
    poses = np.concatenate([poses[list(first)], poses[list(second)] @ to_right])
    own = loops_from_poses(poses, max_distance_m, max_angle_deg, min_gap_frames=1)
    own[:len(first)] = 0  # truth for the queries only,
    own[:, len(first):] = 0  # and in the first traverse only
    offset = n_database - len(first)
    matrix = np.zeros((len(images), len(images)), np.uint8)
    matrix[offset:, offset:] = own
    return RevisitStream(images, times, matrix, n_database, frames)
