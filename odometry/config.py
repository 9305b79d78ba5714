"""Typed configuration of the visual odometry front ends (stereo and monocular).

Defaults are tuned for KITTI-like rectified imagery (~1240x376, 10 Hz) and also work at the
synthetic world's 640x192. LiDAR and loop-pose configs live in their own modules.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class TrackingConfig(BaseModel):
    """Corner detection (FAST, bucketed) and KLT tracking shared by stereo and mono VO."""

    model_config = ConfigDict(extra="forbid")

    max_features: int = Field(1500, gt=0, description="cap on tracked features per frame")
    redetect_below: int = Field(1000, ge=0, description="re-detect when fewer are tracked")
    grid_cols: int = Field(16, gt=0, description="bucketing grid columns")
    grid_rows: int = Field(5, gt=0, description="bucketing grid rows")
    fast_threshold: int = Field(20, gt=0, description="FAST corner intensity threshold")
    min_distance_px: float = Field(10.0, ge=0, description="new corners keep this far apart")
    border_px: int = Field(12, ge=0, description="ignore corners this close to the border")
    klt_window: int = Field(11, ge=5, description="KLT window side in px")
    klt_levels: int = Field(4, ge=0, description="KLT pyramid levels above the base")
    klt_iterations: int = Field(10, gt=0)
    klt_epsilon: float = Field(0.03, gt=0)
    fb_check_px: float = Field(
        0.0, ge=0, description="forward-backward KLT consistency (0 disables the check)"
    )
    min_texture_std: float = Field(
        3.0, ge=0, description="frames whose grey-level std is below this are 'no texture'"
    )
    seed: int = 0


class StereoVOConfig(BaseModel):
    """Frame-to-frame stereo VO: KLT tracks, KLT stereo disparity, PnP RANSAC + Gauss-Newton."""

    model_config = ConfigDict(extra="forbid")

    tracking: TrackingConfig = Field(default_factory=TrackingConfig)
    stereo_levels: int = Field(4, ge=0, description="KLT levels for new corners' disparity")
    stereo_guided_levels: int = Field(
        1, ge=0, description="KLT levels for tracked corners (disparity predicted from motion)"
    )
    stereo_fb_check_px: float = Field(
        0.0, ge=0, description="right->left consistency (0 disables; row check always on)"
    )
    stereo_row_tol_px: float = Field(1.0, gt=0, description="max |y_left - y_right|")
    min_disparity_px: float = Field(1.0, gt=0, description="reject farther points")
    max_disparity_px: float = Field(200.0, gt=0, description="reject nearer points")
    ransac_threshold_px: float = Field(2.0, gt=0)
    ransac_iterations: int = Field(200, gt=0)
    ransac_confidence: float = Field(0.999, gt=0, lt=1)
    min_inliers: int = Field(30, ge=6, description="fewer PnP inliers = tracking failure")
    refine_iterations: int = Field(10, gt=0)
    ba_iterations: int = Field(3, gt=0, description="two-view bundle adjustment iterations")
    two_view_ba: bool = Field(
        True, description="refine pose and points over both stereo frames (else PnP only)"
    )
    huber_px: float = Field(1.0, gt=0)
    sigma_floor_px: float = Field(0.05, gt=0, description="lower bound on the fitted sigma")
    covariance_scale: float = Field(
        50.0, gt=0,
        description="multiplies the fitted covariance for unmodelled, correlated errors "
        "(calibration, KLT bias): 50 gives ~unit normalised per-step error on KITTI",
    )
    max_step_m: float = Field(5.0, gt=0, description="larger per-frame motion = failure")
    max_gap_frames: int = Field(
        5, ge=1, description="after this many failed frames, re-initialise instead of bridging"
    )
    fallback_rot_sigma_rad: float = Field(0.05, gt=0, description="sigma of a failed step")
    fallback_trans_sigma_m: float = Field(1.0, gt=0, description="sigma of a failed step")


class MonoVOConfig(BaseModel):
    """Monocular VO: KLT tracks, essential matrix RANSAC + recoverPose, user-named scale."""

    model_config = ConfigDict(extra="forbid")

    tracking: TrackingConfig = Field(
        default_factory=lambda: TrackingConfig(fb_check_px=1.0),
        description="forward-backward check on: the essential matrix degenerates on bad tracks",
    )
    scale_source: Literal["gt_speed", "external", "unit"] = Field(
        "unit", description="where step(scale=...) comes from; 'unit' ignores it (|t| = 1)"
    )
    ransac_threshold_px: float = Field(1.0, gt=0)
    ransac_confidence: float = Field(0.999, gt=0, lt=1)
    min_inliers: int = Field(30, ge=8)
    refine_iterations: int = Field(5, ge=0, description="Gauss-Newton steps on Sampson error")
    huber_px: float = Field(1.0, gt=0)
    min_parallax_px: float = Field(
        1.0, ge=0, description="median flow below this: no reliable translation direction"
    )
    scale_sigma_rel: dict[str, float] = Field(
        default_factory=lambda: {"gt_speed": 0.01, "external": 0.05, "unit": 1e3},
        description="1-sigma of the step length along t, relative to |t|, per scale source",
    )
    sigma_floor_px: float = Field(0.05, gt=0)
    max_gap_frames: int = Field(
        5, ge=1, description="after this many failed frames, re-initialise instead of bridging"
    )
    fallback_rot_sigma_rad: float = Field(0.05, gt=0)
    fallback_trans_sigma_m: float = Field(1.0, gt=0)
