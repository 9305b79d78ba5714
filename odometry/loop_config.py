"""Settings of the loop-pose stage (`odometry.loop_pose`) and the helpers its methods share.

`LoopPoseConfig` holds the thresholds of every method (stereo, stereo+icp, mono-essential,
the extra ORB correspondences); `rejected_pose` is the one form of a rejection: identity pose,
`REJECTED_COVARIANCE`, ok False and the reason.
"""

from __future__ import annotations

import time

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, PositiveInt

from odometry.types import LoopPose


class LoopPoseConfig(BaseModel):
    """Thresholds of the loop-pose stage (pixels, metres, degrees)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    min_points: int = Field(20, ge=6)  # 3-D points needed before PnP
    # Pairs triangulated for PnP: at most this many, spread over the match image (an 8 x 8
    # grid, round robin; None: all). The stereo block matching of each pair is most of a
    # loop pose's time when ORB gives many pairs, and PnP needs far fewer. Set before
    # measuring; checked on the select towns (docs/RESULTS.md, "loops at KITTI resolution").
    max_stereo_points: PositiveInt | None = 500
    min_inliers: int = Field(15, ge=6)  # PnP inliers needed
    reproj_threshold_px: float = Field(3.0, gt=0)
    max_rmse_px: float = Field(2.0, gt=0)
    min_sigma_px: float = Field(0.5, gt=0)  # floor of the keypoint noise in the covariance
    ransac_iterations: int = Field(500, ge=10)
    # stereo correspondence of the match keypoints (ZNCC block matching along the row)
    block_size: int = Field(11, ge=3)
    max_disparity_px: int = Field(160, ge=8)
    min_ncc: float = Field(0.8, ge=-1, le=1)
    uniqueness: float = Field(0.95, gt=0, le=1)  # 2nd peak (beyond +-2 px) below this x best
    max_lr_error_px: float = Field(1.0, gt=0)
    min_disparity_px: float = Field(1.0, gt=0)
    max_depth_m: float = Field(80.0, gt=0)
    # degeneracy: singular values s1 >= s2 >= s3 of the centred 3-D points, and the spread
    # of the query keypoints as a fraction of the image size (2 cx, 2 cy)
    min_line_ratio: float = Field(0.05, ge=0)  # s2 / s1 below: nearly collinear
    min_plane_ratio: float = Field(0.002, ge=0)  # s3 / s1 below: nearly exactly coplanar
    min_image_spread: float = Field(0.03, ge=0)  # std of x and of y over W and H
    # agreement of PnP with the epipolar geometry of the keypoint pairs
    epipolar_agreement_px: float = Field(3.0, gt=0)
    min_epipolar_agreement: float = Field(0.6, ge=0, le=1)
    # Which pairs are PnP measurements. The detector's pairs are cell centres of its CNN's
    # stride-16 grid (11.4 px apart at the default local scale: up to 5.7 px off, wider than
    # reproj_threshold_px), and CNN features of the same cell of two images often match
    # whatever the content (road, zebra crossings). Such "stationary" pairs fit T = I at any
    # depth, so PnP, F and the RMSE all agree on a pose that is the match's own. Off (default):
    # when ORB pairs exist (query_left given, extra_features on) only they are measurements;
    # the detector's pairs still give F, which the ORB pairs must fit. Without ORB pairs the
    # detector's are used. Seed-1 synthetic world, psi 3 s: all 7 wrong loop poses that came
    # back ok (19-84 m off) rested on such pairs; without them none does, and 53 of 53 true
    # loops still pass (benchmarks/results/loop_pose_checks.json).
    pnp_detector_keypoints: bool = False
    # Inlier coverage: cells of a coverage_grid (columns, rows) over the image that hold at
    # least one PnP inlier, in the query and in the match image. Aliased matches (a repeated
    # facade, a zebra crossing) cluster on the repeated pattern. Chosen on the seed-1 world
    # (fewest cells of a true loop: 5 of 16) and the KITTI seq2 snippet's detector loops at
    # psi 1 s (wrong by 2 m: 1 cell): the midpoint, 3.
    coverage_grid: tuple[PositiveInt, PositiveInt] = (4, 4)
    min_inlier_cells: int = Field(3, ge=1)
    # extra ORB correspondences between the two left images
    extra_features: bool = True
    orb_features: int = Field(2000, ge=0)
    ratio_test: float = Field(0.8, gt=0, le=1)
    epipolar_px: float = Field(2.0, gt=0)
    # LiDAR refinement
    icp_voxel_m: float = Field(0.5, gt=0)
    icp_max_distance_m: float = Field(1.0, gt=0)
    icp_iterations: int = Field(50, ge=1)
    min_icp_fitness: float = Field(0.3, ge=0, le=1)
    icp_covariance_inflation: float = Field(4.0, gt=0)
    # The fitness above counts the ground, which matches under any pose at the sensor's own
    # height (synthetic town: ~60 % of the voxelised scan; the seed-1 wrong loops, 19-84 m
    # off, scored 0.54-0.70). Structure fitness: the same share over the points off each
    # scan's dominant plane (RANSAC band icp_plane_band_m). Seed-1 world: wrong loops
    # 0.06-0.47, true 0.88-1.0; the bound sits between them (real KAIST03 scans 5-12 m apart:
    # 0.73-0.77).
    icp_plane_band_m: float = Field(0.25, gt=0)
    min_icp_structure_fitness: float = Field(0.6, ge=0, le=1)
    # Residuals spread uniformly over the icp_max_distance_m band give an RMSE of 0.58 x
    # that band: an alignment no better than chance. Default 0.5 of the 1 m band.
    max_icp_rmse_m: float = Field(0.5, gt=0)
    # The ICP correction xi = log(T_visual^-1 T_icp) must be explained by the covariances:
    # xi^T (C_visual + C_icp + C_floor)^-1 xi <= max_icp_correction_chi2 (chi-square, 6 dof,
    # p = 0.999). C_floor = diag of icp_check_floor_deg (rotation) and icp_check_floor_m
    # (translation) squared, because both covariances are over-confident: on the seed-1
    # world's true loops the visual pose's NEES against the truth is 5-900 (6 if calibrated)
    # and its largest errors are 0.30 deg and 0.13 m, the order of the floors. When the test
    # fails the camera and the LiDAR disagree and the stage cannot tell which is wrong:
    # rejected, not a fallback to either (a missed loop costs one constraint, a wrong one
    # bends the map). With the floors a single-axis correction beyond ~0.47 m / 2.4 deg fails.
    max_icp_correction_chi2: float = Field(22.46, gt=0)
    icp_check_floor_deg: float = Field(0.5, ge=0)
    icp_check_floor_m: float = Field(0.1, ge=0)
    # monocular
    mono_scale_variance: float = Field(1e6, gt=0)
    mono_refine_iterations: int = Field(10, ge=0)
    # Resampling check: E is re-estimated on `mono_resamples` random halves of the inliers. On
    # near-planar or low-parallax pairs the Sampson Hessian is confident about a wrong minimum
    # (EuRoC V1: 12 deg rotation error at 0.2 deg reported sd); there the halves disagree.
    # Rotation spread above the bound: rejected; otherwise their scatter is added to the
    # covariance (half samples: about twice the full-sample variance, so conservative).
    mono_resamples: int = Field(10, ge=0)
    mono_max_rotation_spread_deg: float = Field(3.0, gt=0)
    # The pipeline hands the loop pose the stereo VO's running rig-offset estimate (the
    # right image's x offset, odometry.local_ba), so loop and odometry triangulate alike;
    # False: the match frame's stereo is taken as rectified exactly.
    use_rig_offset: bool = True
    seed: int = 0


REJECTED_COVARIANCE = np.eye(6) * 1e6


def elapsed_ms(t0: float) -> float:
    """Milliseconds since the perf_counter reading t0."""
    return 1e3 * (time.perf_counter() - t0)


def rejected_pose(qi: int, mi: int, method: str, reason: str, **kw) -> LoopPose:
    """A rejected loop pose: identity, REJECTED_COVARIANCE, ok False, with the reason."""
    return LoopPose(qi, mi, np.eye(4), REJECTED_COVARIANCE.copy(), False, method, reason, **kw)
