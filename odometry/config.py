"""Typed configuration of the visual odometry front ends (stereo and monocular).

Defaults are tuned for KITTI-like rectified imagery (~1240x376, 10 Hz) and also work at the
synthetic world's 640x192. LiDAR and loop-pose configs live in their own modules.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, PositiveFloat


class TrackingConfig(BaseModel):
    """Corner detection (FAST, bucketed) and KLT tracking shared by stereo and mono VO."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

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


class LocalBAConfig(BaseModel):
    """Sliding-window stereo bundle adjustment over keyframes (`odometry.local_ba`).

    Residuals are the stereo reprojections (u_left, v, u_right) in pixels; the right image's
    x may carry a rig offset `u_r = u_r_ideal + c0 + c1 (u_r_ideal - cx) / fx + c2 (v - cy) / fy`
    (a principal point shift, a focal-length error and a roll of the rectified right camera),
    estimated online.
    Window length, keyframe spacing, fixed keyframes, iterations and the offset prior were
    chosen on the seed-1/2/3 synthetic worlds, with and without an injected offset of
    (1, 1) px; KITTI snippets and the seed-0 world are held out.
    """

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    enabled: bool = Field(True, description="run the window BA on every keyframe")
    window_keyframes: int = Field(7, ge=2, description="keyframes in one window solve")
    fixed_keyframes: int = Field(
        2, ge=1, description="oldest keyframes held fixed once the window is full (before, "
        "only the first: the gauge); 2 keeps the scale earlier windows gave the oldest pair"
    )
    max_points: int = Field(
        700, ge=10, description="cap on BA points (tracks seen in the most keyframes first)"
    )
    iterations: int = Field(2, ge=1, description="Levenberg-Marquardt iterations with Huber")
    refit_iterations: int = Field(
        1, ge=0, description="further iterations after dropping chi2 outliers"
    )
    sigma_px: float = Field(1.0, gt=0, description="assumed pixel noise of one coordinate")
    huber_k: float = Field(
        1.0, gt=0, description="Huber threshold on the whitened observation norm (sigmas)"
    )
    chi2_stereo: float = Field(
        7.815, gt=0, description="outlier if the whitened 3-dof residual^2 exceeds this (95 %)"
    )
    chi2_mono: float = Field(
        5.991, gt=0, description="outlier if the whitened 2-dof residual^2 exceeds this (95 %)"
    )
    dynamic_outlier_fraction: float = Field(
        0.5, gt=0, le=1,
        description="a track with this share of its window observations rejected is treated "
        "as moving and dropped from tracking",
    )
    estimate_rig_offset: bool | Literal["auto"] = Field(
        "auto", description="estimate the right-image offset (c0, c1, and c2 with "
        "`estimate_rig_roll`) online in the window. "
        "True: from the first window of `rig_offset_min_keyframes` (OFFSET_VO below); False: "
        "never (on a rig without an offset the running estimate wanders and the "
        "loop-corrected demo got worse); auto: the first `rig_offset_probe_windows` windows "
        "only measure it (not applied: the poses are those of False) and estimation starts "
        "when their mean |c0| reaches `rig_offset_gate_px` (figures: docs/RESULTS.md, Stereo VO)"
    )
    rig_offset_probe_windows: int = Field(
        3, ge=1, description="auto: windows that measure the offset before the decision")
    rig_offset_fast_gate_px: float | None = Field(
        0.3, gt=0, description="auto: decide (and estimate) at once when the probe mean |c0| "
        "reaches this, before `rig_offset_probe_windows`; None: always wait for them. Chosen "
        "on the select towns (seeds 3-6, benchmarks/rig_offset_probe.py): with it a (1, 1) px "
        "offset is caught after one window, and the clean worlds' one-window |c0| stays "
        "below half of it; one probe window alone was fragile (a clean test corridor gives "
        "0.11 px in its first window)")
    rig_offset_gate_px: float = Field(
        0.1, gt=0, description="auto: estimate the offset when the probe windows' mean |c0| "
        "reaches this. A round number between the select worlds' |c0| without an offset and "
        "with an injected (1, 1) px one (benchmarks/results/rig_offset_probe.json), not tuned "
        "further")
    estimate_rig_scale: bool = Field(
        True, description="estimate c1 too (else only the shift c0; c1 stays at its initial value)"
    )
    estimate_rig_roll: bool = Field(
        True, description="the offset's third term c2 (v - cy) / fy: the column shift of a "
        "right camera rolled about its optical axis after rectification, estimated with c0 "
        "and c1 (so never on a rig where `auto` finds no offset). Chosen on the select towns "
        "(benchmarks/rig_roll_select.py; figures in docs/RESULTS.md, Stereo VO); False: the "
        "2-term offset of before")
    rig_roll_prior_px: float = Field(
        2.0, gt=0, description="prior sigma of c2 in px in the first window that estimates it")
    rig_offset_initial_px: tuple[float, float] = Field(
        (0.0, 0.0), description="(c0, c1) to start from, e.g. the estimate of an earlier run"
    )
    rig_offset_prior_px: tuple[float, float] = Field(
        (2.0, 2.0), description="prior sigma of (c0, c1) in px in the first window that estimates it"
    )
    rig_offset_mode: Literal["running", "window"] = Field(
        "running",
        description="'running': every window solves with the offset held at a running "
        "estimate, which moves by a gain times the window's own Gauss-Newton step (a window's "
        "offset is confounded with its scale, so a free per-window estimate random-walks the "
        "scale); 'window': each window re-estimates it jointly",
    )
    rig_offset_gain_min: float = Field(
        0.1, gt=0, le=1,
        description="'running': gain 1/n of the n-th estimating window, never below this. "
        "Chosen on the select towns 3-6 with a (1, 1) px offset (benchmarks/rig_offset_probe.py "
        "--gain-sweep: lowest mean t_rel of 0.05 / 0.1 / 0.2 / 0.35 / 0.5 and the window mode); "
        "it was 0.2, from seeds 1-3 (seed 2 is test data now)",
    )
    rig_offset_window_sigma_px: float = Field(
        1.0, gt=0,
        description="'window': prior sigma of (c0, c1) around the previous window's estimate",
    )
    rig_offset_min_keyframes: int = Field(
        4, ge=2, description="estimate the offset only in windows of at least this many keyframes"
    )
    keyframe_baselines: float = Field(
        4.5, ge=0,
        description="new keyframe after this many stereo baselines of travel since the last "
        "one: the window's motion baselines then exceed the rig's, so far points take their "
        "depth from parallax (4.5 = 2.4 m on KITTI, every third frame at highway speed)",
    )
    keyframe_rotation_deg: float = Field(
        2.0, ge=0, description="new keyframe after this much rotation since the last one"
    )
    keyframe_tracked_ratio: float = Field(
        0.3, ge=0, le=1,
        description="new keyframe when fewer of the last keyframe's features are still tracked "
        "(the synthetic selection worlds never trigger it at 0.3-0.6; on KITTI ~40 % of tracks "
        "end per frame, so 0.6 would make every frame a keyframe)",
    )
    keyframe_max_frames: int = Field(
        10, ge=1, description="new keyframe at least every this many good frames"
    )


class StereoVOConfig(BaseModel):
    """Stereo VO: KLT tracks, KLT stereo disparity, PnP RANSAC + two-view BA per frame, a
    sliding-window stereo BA on keyframes (`local_ba`)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    tracking: TrackingConfig = Field(default_factory=TrackingConfig)
    stereo_levels: int = Field(4, ge=0, description="KLT levels for new corners' disparity")
    stereo_guided_levels: int = Field(
        1, ge=0, description="KLT levels for tracked corners (disparity predicted from motion)"
    )
    stereo_fb_check_px: float = Field(
        0.0, ge=0, description="right->left consistency (0 disables; row check always on)"
    )
    stereo_row_tol_px: float = Field(1.0, gt=0, description="max |y_left - y_right|")
    min_disparity_px: float = Field(
        0.25, gt=0,
        description="reject farther points. A track lives only while every frame's disparity "
        "passes, so points near the cut survive when noise made them look nearer: a bias the "
        "window's offset estimate would absorb (1 px gave 0.45 % too long a path on the "
        "synthetic worlds, chosen on seeds 1-3)",
    )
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
        3.0, gt=0,
        description="multiplies the two-view covariance of a step without a window solve; "
        "chosen on the seed-1 synthetic world for unit median normalised error",
    )
    local_ba: LocalBAConfig = Field(default_factory=LocalBAConfig)
    output: Literal["latest", "relative", "auto"] = Field(
        "auto",
        description="'latest': report the window's newest pose (its corrections of older "
        "frames enter the step); 'relative': chain the window's keyframe-to-keyframe motions; "
        "'auto': relative until the window estimates a rig offset, latest from then on. "
        "Chosen on the select towns (seeds 3-6) by the loop-corrected ATE of `fildslam run` "
        "(stereo + LiDAR loop poses): on clean rigs relative 0.066 / 0.063 / 0.079 / 0.094 m "
        "against latest 0.052 / 0.087 / 0.108 / 0.099 m (auto is relative there: the offset "
        "is never estimated); with a (1, 1) px offset auto = latest 0.184 / 0.128 / 0.181 / "
        "0.255 m against relative 0.270 / 0.142 / 0.234 / 0.342 m "
        "(benchmarks/vo_output_select.py, docs/RESULTS.md)",
    )
    track_against_map: bool = Field(
        True, description="track against the window's refined points where it has them"
    )
    ba_covariance_scale: float = Field(
        3.0, gt=0,
        description="multiplies the window's relative covariance (x fitted variance) of a "
        "keyframe step; chosen on the seed-1 synthetic world for unit median normalised error",
    )
    step_rot_sigma_rad_per_m: float = Field(
        6e-4, ge=0,
        description="added rotation sigma per axis and metre of the step: per-step errors "
        "that no fit sees (KITTI seq1's rms per-step error)",
    )
    step_trans_sigma_rel: float = Field(
        8e-3, ge=0,
        description="added translation sigma per axis as a fraction of the step length "
        "(KITTI seq1's rms per-step error)",
    )
    duplicate_rot_sigma_rad: float = Field(
        1e-4, gt=0, description="sigma of the zero motion reported for a repeated frame"
    )
    duplicate_trans_sigma_m: float = Field(
        1e-3, gt=0, description="sigma of the zero motion reported for a repeated frame"
    )
    max_step_m: float = Field(5.0, gt=0, description="larger per-frame motion = failure")
    max_gap_frames: int = Field(
        5, ge=1, description="after this many failed frames, re-initialise instead of bridging"
    )
    fallback_rot_sigma_rad: float = Field(0.05, gt=0, description="sigma of a failed step")
    fallback_trans_sigma_m: float = Field(1.0, gt=0, description="sigma of a failed step")


SCALE_SIGMA_REL: dict[str, float] = {"gt_speed": 0.01, "external": 0.05, "unit": 1e3,
                                     "free": 0.05}
"""Default 1-sigma of a mono step's length along t, relative to |t|, per scale source."""


class MonoVOConfig(BaseModel):
    """Monocular VO: KLT tracks, essential matrix RANSAC + recoverPose, user-named scale."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    tracking: TrackingConfig = Field(
        default_factory=lambda: TrackingConfig(fb_check_px=1.0),
        description="forward-backward check on: the essential matrix degenerates on bad tracks",
    )
    scale_source: Literal["gt_speed", "external", "unit", "free"] = Field(
        "unit", description="where step(scale=...) comes from; 'unit' ignores it (|t| = 1); "
        "'free' ignores it too: the first step is 1 unit and later steps keep that scale by "
        "triangulation (odometry/mono_scale.py)"
    )
    ransac_threshold_px: float = Field(1.0, gt=0)
    ransac_confidence: float = Field(0.999, gt=0, lt=1)
    min_inliers: int = Field(30, ge=8)
    refine_iterations: int = Field(5, ge=0, description="Gauss-Newton steps on Sampson error")
    huber_px: float = Field(1.0, gt=0)
    min_parallax_px: float = Field(
        1.0, ge=0, description="median flow below this: no reliable translation direction"
    )
    scale_sigma_rel: dict[Literal["gt_speed", "external", "unit", "free"], PositiveFloat] = Field(
        default_factory=lambda: dict(SCALE_SIGMA_REL),
        description="1-sigma of the step length along t, relative to |t|, per scale source "
        "(a source left out takes its SCALE_SIGMA_REL default)",
    )
    free_min_points: int = Field(
        20, ge=3, description="'free' scale: fewer tracks with a depth from the previous step "
        "than this, and the step keeps the previous step's length")
    free_min_angle_deg: float = Field(
        0.3, ge=0, description="'free' scale: rays meeting at less than this give no depth")
    sigma_floor_px: float = Field(0.05, gt=0)
    max_gap_frames: int = Field(
        5, ge=1, description="after this many failed frames, re-initialise instead of bridging"
    )
    fallback_rot_sigma_rad: float = Field(0.05, gt=0)
    fallback_trans_sigma_m: float = Field(1.0, gt=0)


OFFSET_VO: dict = {"output": "latest", "local_ba": {"estimate_rig_offset": True}}
"""StereoVOConfig overrides for a rig known to carry a rectification offset in its right
image (`StereoVOConfig.model_validate(OFFSET_VO)`, or `stereo_vo:` in a run's YAML): the window
estimates it from its first window instead of after the `auto` probe (drift with and without
it: docs/RESULTS.md, tests/test_stereo_vo.py)."""

