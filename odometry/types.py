"""Results of the odometry and loop-pose stages (plain arrays, no GTSAM types).

Conventions used across fildslam:
- Poses are 4x4 homogeneous matrices. `T_a_b` maps points from frame b into frame a, so a
  camera pose `T_w_c` is camera-to-world, and a relative step is
  `T_prev_curr = inv(T_w_prev) @ T_w_curr`.
- Camera frames follow KITTI / OpenCV: x right, y down, z forward.
- 6x6 covariances are in GTSAM's Pose3 tangent order: rotation (rx, ry, rz) in rad first,
  then translation (tx, ty, tz) in metres, expressed in the body frame of the *later* pose
  (the right-hand side of the relative transform), as GTSAM's BetweenFactorPose3 expects.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class OdometryStep:
    """One frame-to-frame motion estimate.

    ok is False when tracking failed; T_prev_curr is then a fallback guess (e.g. constant
    velocity) with an inflated covariance, and `reason` says why.
    """

    index: int
    T_prev_curr: np.ndarray
    covariance: np.ndarray
    ok: bool = True
    reason: str = ""
    n_features: int = 0
    n_inliers: int = 0
    rmse_px: float = float("nan")
    timings_ms: dict[str, float] = field(default_factory=dict)
    keypoints: np.ndarray | None = None  # (M, 2) tracked points in this image, for viewers
    rig_offset_px: np.ndarray | None = None  # stereo VO: (c0, c1[, c2]) right-image offset


@dataclass
class LoopPose:
    """Metric relative pose of a verified loop: the query camera in the match camera's frame.

    ok is False when no trustworthy pose could be computed; `reason` then says why
    (too few 3-D points, degenerate geometry, PnP disagreeing with F, ...).
    For monocular estimates the translation is a unit direction and the covariance leaves
    the scale direction unconstrained (`method == "mono-essential"`).
    """

    query_index: int
    match_index: int
    T_match_query: np.ndarray
    covariance: np.ndarray
    ok: bool
    method: str
    reason: str = ""
    n_points: int = 0
    n_inliers: int = 0
    rmse_px: float = float("nan")
    icp_fitness: float | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)
