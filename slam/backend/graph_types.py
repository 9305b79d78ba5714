"""Pose-graph vocabulary: the back-end config, loop records and decisions, input checks,
the GTSAM settings / factors built from a config, and the loop list file: the stateless
parts of `slam.backend.graph` (which keeps the iSAM2 state and the online loop bookkeeping).

`GraphConfig` is composed into `slam.config.SlamConfig`; `LoopRecord` / `LoopDecision` are what
`PoseGraph.add_loop` / `PoseGraph.loops` hand out; `loop_row` is a record as a row of the common
loops.csv schema (slam/loop_table.py) that `write_loop_list` writes as .csv or .json.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import gtsam
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from slam.backend.outliers import OutlierConfig
from slam.loop_table import LoopRow, sigmas_of, write_loops_csv, write_loops_json

Kernel = Literal["cauchy", "huber", "geman-mcclure", "dcs", "none"]


class GraphConfig(BaseModel):
    """Back-end settings; sigmas in rad and m, kernel parameters in whitened units."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    prior_rot_sigma: float = Field(1e-4, gt=0)
    prior_trans_sigma: float = Field(1e-4, gt=0)
    relinearize_threshold: float = Field(0.1, gt=0, description="rotation delta, rad")
    relinearize_threshold_trans: float | None = Field(
        0.5, gt=0, description="translation delta, m (None: relinearize_threshold)")
    relinearize_skip: int = Field(10, ge=1)
    partial_relinearization_check: bool = Field(
        False, description="iSAM2: check deltas only where the tree was touched (faster)")
    factorization: Literal["QR", "CHOLESKY"] = Field(
        "QR", description="QR: stable on long loop-free chains, where Cholesky can fail")
    loop_kernel: Kernel = Field(
        "none", description="loops are Gaussian: the defence decides, a kernel only slows "
        "convergence (iSAM2 reweights at relinearization) and biases true loops")
    loop_kernel_param: float = Field(3.0, gt=0)
    converge_max_iterations: int = Field(
        20, ge=0, description="iSAM2 iterations after loops change, at most")
    loop_warm_start: float = Field(
        3.0, ge=0, description="insert Gaussian while whitened residual > this x kernel param")
    odometry_floor_rot_deg_per_m: float = Field(
        0.01, ge=0, description="white rotation noise added per metre to odometry factors")
    odometry_floor_trans_per_m: float = Field(
        0.01, ge=0, description="white translation noise added per metre to odometry factors")
    loop_floor_rot_deg_per_m: float = Field(
        0.0, ge=0, description="white rotation noise added to a loop per metre of its "
        "translation (the two frames' separation)")
    loop_floor_trans_per_m: float = Field(
        0.0, ge=0, description="white translation noise added to a loop per metre of its "
        "translation")
    loop_spacing_frames: int = Field(
        3, ge=0, description="wants_loop: a loop whose two ends are both within this many "
        "frames of an accepted loop's adds nothing (0: every loop is wanted)")
    optimize_every: int = Field(1, ge=1, description="frames between iSAM2 updates")
    loop_batch_frames: int = Field(20, ge=1, description="frames between loop insertions")
    outliers: OutlierConfig = Field(default_factory=OutlierConfig)


@dataclass
class LoopRecord:
    """A loop the graph was given and what became of it (status: accepted/pending/rejected)."""

    loop_id: int
    query_index: int
    match_index: int
    T_match_query: np.ndarray
    covariance: np.ndarray
    source: str
    status: str = "pending"
    reason: str = ""
    chi2: float = float("nan")
    factor_index: int | None = None


EDGE_KINDS = ("odometry", "loop", "cross")
FRAME_KEY_LIMIT = 1 << 56
"""Keys below this are frame indices; gtsam symbols (a session anchor, a map's poses) lie
above it (their character sits in the top byte)."""


@dataclass(frozen=True)
class GraphEdge:
    """One relative-pose constraint of a pose graph as inserted (its Gaussian model): the
    measured pose T_i_j of frame j in frame i and its 6x6 covariance (rotation first, the
    GTSAM Pose3 order); kind "odometry", "loop" or "cross" (a cross-session loop). A saved
    session map keeps its graph as these (slam/maps/session.py)."""

    i: int
    j: int
    T_ij: np.ndarray
    covariance: np.ndarray
    kind: str

    def factor(self, key_i: int, key_j: int) -> gtsam.BetweenFactorPose3:
        return gtsam.BetweenFactorPose3(key_i, key_j, gtsam.Pose3(self.T_ij),
                                        gtsam.noiseModel.Gaussian.Covariance(self.covariance))


@dataclass
class LoopDecision:
    """The answer of `add_loop` at the time the loop arrived (it may change later)."""

    loop_id: int
    accepted: bool
    status: str
    reason: str
    chi2: float
    factor_index: int | None


# ----- input checks -----------------------------------------------------------------------
_I3 = np.eye(3)


def _det3(a: list[list[float]]) -> float:
    return (a[0][0] * (a[1][1] * a[2][2] - a[1][2] * a[2][1])
            - a[0][1] * (a[1][0] * a[2][2] - a[1][2] * a[2][0])
            + a[0][2] * (a[1][0] * a[2][1] - a[1][1] * a[2][0]))


def check_covariance(cov: np.ndarray, name: str) -> np.ndarray:
    """6x6 symmetric positive-definite float64 covariance, or ValueError naming it."""
    cov = np.asarray(cov, dtype=np.float64)
    if cov.shape != (6, 6) or not np.all(np.isfinite(cov)):
        raise ValueError(f"{name}: expected a finite 6x6 covariance, got shape {cov.shape}")
    cov = 0.5 * (cov + cov.T)
    try:
        np.linalg.cholesky(cov)
    except np.linalg.LinAlgError as err:
        raise ValueError(f"{name}: covariance is not positive definite") from err
    return cov


def check_pose(T: np.ndarray, name: str) -> np.ndarray:
    """Finite 4x4 float64 pose with a proper rotation block, or ValueError naming it."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"{name}: expected a finite 4x4 pose, got shape {T.shape}")
    R = T[:3, :3]
    if np.abs(R.T @ R - _I3).max() > 1e-6 or _det3(R.tolist()) < 0:
        raise ValueError(f"{name}: rotation block is not a rotation matrix")
    return T


# ----- GTSAM objects of a config ----------------------------------------------------------
def relinearize_thresholds(cfg: GraphConfig):
    """iSAM2 threshold: one float, or per tangent dimension for the integer (char 0) keys."""
    if cfg.relinearize_threshold_trans is None:
        return cfg.relinearize_threshold
    thresholds = gtsam.ISAM2ThresholdMap()
    thresholds.insert(("\x00", np.array([cfg.relinearize_threshold] * 3
                                         + [cfg.relinearize_threshold_trans] * 3)))
    return thresholds


def isam2_params(cfg: GraphConfig) -> gtsam.ISAM2Params:
    """iSAM2 settings of a GraphConfig."""
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(relinearize_thresholds(cfg))
    params.relinearizeSkip = cfg.relinearize_skip
    params.setFactorization(cfg.factorization)
    params.enablePartialRelinearizationCheck = cfg.partial_relinearization_check
    return params


def prior_factor(index: int, T: np.ndarray, cfg: GraphConfig) -> gtsam.PriorFactorPose3:
    """The prior that anchors the first pose at T (sigmas of the config)."""
    sig = [cfg.prior_rot_sigma] * 3 + [cfg.prior_trans_sigma] * 3
    return gtsam.PriorFactorPose3(
        index, gtsam.Pose3(T), gtsam.noiseModel.Diagonal.Sigmas(np.array(sig))
    )


def odometry_covariance(cov: np.ndarray, T: np.ndarray, cfg: GraphConfig) -> np.ndarray:
    """The covariance an odometry factor carries: the reported one plus the white floor per
    metre of the step (`odometry_floor_*`), so an over-confident VO cannot make the chain too
    stiff for a loop to correct."""
    s = float(np.linalg.norm(T[:3, 3]))
    r = np.radians(cfg.odometry_floor_rot_deg_per_m) * s
    t = cfg.odometry_floor_trans_per_m * s
    return cov + np.diag([r * r] * 3 + [t * t] * 3)


def loop_covariance(cov: np.ndarray, T_match_query: np.ndarray, cfg: GraphConfig) -> np.ndarray:
    """The covariance a loop factor (and the defence) uses: the reported one plus the white
    floor per metre of the loop's translation (`loop_floor_*`), for loop poses whose error
    grows with the frames' separation while their reported covariance does not. Off by
    default: on the select towns it made far loops' covariances honest without lowering the
    ATE (docs/RESULTS.md, "Back end under real drift")."""
    d = float(np.linalg.norm(T_match_query[:3, 3]))
    r = np.radians(cfg.loop_floor_rot_deg_per_m) * d
    t = cfg.loop_floor_trans_per_m * d
    if r == 0.0 and t == 0.0:
        return cov
    return cov + np.diag([r * r] * 3 + [t * t] * 3)


def robust_model(kind: Kernel, param: float, base: gtsam.noiseModel.Base):
    """Base noise model wrapped in the chosen M-estimator ("none": the base itself)."""
    est = gtsam.noiseModel.mEstimator
    makers = {"cauchy": est.Cauchy, "huber": est.Huber, "geman-mcclure": est.GemanMcClure,
              "dcs": est.DCS}
    if kind == "none":
        return base
    return gtsam.noiseModel.Robust.Create(makers[kind].Create(param), base)


def loop_factors(rec: LoopRecord, cfg: GraphConfig, robust: bool):
    """(factor, base) of a loop: BetweenFactorPose3 with the robust model (robust=True) or
    the Gaussian one, and the Gaussian one (what g2o export and GNC use)."""
    base = gtsam.noiseModel.Gaussian.Covariance(rec.covariance)
    Z = gtsam.Pose3(rec.T_match_query)
    plain = gtsam.BetweenFactorPose3(rec.match_index, rec.query_index, Z, base)
    if not robust:
        return plain, plain
    model = robust_model(cfg.loop_kernel, cfg.loop_kernel_param, base)
    return gtsam.BetweenFactorPose3(rec.match_index, rec.query_index, Z, model), plain


# ----- loop list --------------------------------------------------------------------------
def loop_row(rec: LoopRecord) -> LoopRow:
    """One loop record as a row of the common loops.csv schema (slam/loop_table.py): the
    graph's verdict and status, the source as method, T_match_query and its sigmas."""
    return LoopRow(query=rec.query_index, match=rec.match_index,
                   graph_accepted=rec.status == "accepted", graph_status=rec.status,
                   reason=rec.reason, method=rec.source, T_match_query=rec.T_match_query,
                   sigmas=sigmas_of(rec.covariance),
                   chi2=None if np.isnan(rec.chi2) else float(rec.chi2))


def write_loop_list(path: str | Path, records: list[LoopRecord]) -> Path:
    """Loop records as loops.csv (the common schema) or the same rows as .json."""
    path = Path(path)
    rows = [loop_row(r) for r in records]
    if path.suffix.lower() == ".json":
        return write_loops_json(path, rows)
    if path.suffix.lower() != ".csv":
        raise ValueError(f"{path}: loop list must end in .csv or .json")
    return write_loops_csv(path, rows)
