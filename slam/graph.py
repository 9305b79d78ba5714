"""Pose graph over GTSAM iSAM2: odometry chain, robust loop factors, online outlier defence.

One gtsam.Pose3 per frame (keyed by the frame index), a prior on the first, a
BetweenFactorPose3 per odometry step and per accepted loop (robust kernel on loops).
iSAM2 receives only new factors and values each update; rejected loops leave through
`removeFactorIndices`. Every loop passes the layers of `slam.outliers` first (chi-square
gate, pairwise consistency), and `recheck_gnc()` runs the batch GNC re-check on demand.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Literal

import gtsam
import numpy as np
from pydantic import BaseModel, Field

from slam.outliers import (
    ConsistencySet,
    OdometryChain,
    OutlierConfig,
    adjoint,
    chi2_bound,
    gnc_loop_weights,
    inverse,
    log_se3,
    mahalanobis2,
    transport,
)

log = logging.getLogger(__name__)

Kernel = Literal["cauchy", "huber", "geman-mcclure", "dcs", "none"]


class GraphConfig(BaseModel):
    """Back-end settings; sigmas in rad and m, kernel parameters in whitened units."""

    prior_rot_sigma: float = Field(1e-4, gt=0)
    prior_trans_sigma: float = Field(1e-4, gt=0)
    relinearize_threshold: float = Field(0.01, gt=0)
    relinearize_skip: int = Field(1, ge=1)
    loop_kernel: Kernel = "cauchy"
    loop_kernel_param: float = Field(3.0, gt=0)
    loop_iterations: int = Field(5, ge=0, description="extra iSAM2 updates after a loop joins")
    optimize_every: int = Field(1, ge=1, description="frames between iSAM2 updates")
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


@dataclass
class LoopDecision:
    """The answer of `add_loop` at the time the loop arrived (it may change later)."""

    loop_id: int
    accepted: bool
    status: str
    reason: str
    chi2: float
    factor_index: int | None


def robust_model(kind: Kernel, param: float, base: gtsam.noiseModel.Base):
    """Base noise model wrapped in the chosen M-estimator ("none": the base itself)."""
    est = gtsam.noiseModel.mEstimator
    makers = {"cauchy": est.Cauchy, "huber": est.Huber, "geman-mcclure": est.GemanMcClure,
              "dcs": est.DCS}
    if kind == "none":
        return base
    return gtsam.noiseModel.Robust.Create(makers[kind].Create(param), base)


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
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"{name}: expected a finite 4x4 pose, got shape {T.shape}")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
        raise ValueError(f"{name}: rotation block is not a rotation matrix")
    return T


class PoseGraph:
    """Online pose graph; call add_odometry/add_loop as frames arrive, then update()."""

    def __init__(self, config: GraphConfig | None = None) -> None:
        self.config = config or GraphConfig()
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self.config.relinearize_threshold)
        params.relinearizeSkip = self.config.relinearize_skip
        self._isam = gtsam.ISAM2(params)
        self._indices: list[int] = []
        self._pos: dict[int, int] = {}
        self._chain = OdometryChain()
        self._pcm = ConsistencySet(self.config.outliers)
        self._new_factors = gtsam.NonlinearFactorGraph()
        self._new_values = gtsam.Values()
        self._remove: list[int] = []
        self._factors: list[tuple[gtsam.NonlinearFactor, gtsam.NonlinearFactor]] = []
        self._owners: list[int | None] = []  # loop id per factor (None: prior / odometry)
        self._removed: set[int] = set()
        self._records: list[LoopRecord] = []
        self._frames_since_update = 0
        self._loops_changed = False

    # ----- building -------------------------------------------------------------------
    def add_odometry(self, index: int, T_prev_curr: np.ndarray, covariance: np.ndarray) -> None:
        """Add frame `index` after the previous one. The first call anchors the graph: its
        T_prev_curr is taken as the world pose of `index` (identity for a VO start) under
        the prior, and its covariance is unused."""
        index = int(index)
        if index in self._pos:
            raise ValueError(f"frame {index} is already in the graph")
        T = check_pose(T_prev_curr, f"odometry step to frame {index}")
        if not self._indices:
            cfg = self.config
            sig = [cfg.prior_rot_sigma] * 3 + [cfg.prior_trans_sigma] * 3
            prior = gtsam.PriorFactorPose3(
                index, gtsam.Pose3(T), gtsam.noiseModel.Diagonal.Sigmas(np.array(sig))
            )
            self._queue(prior, prior, None)
            self._new_values.insert(index, gtsam.Pose3(T))
            self._chain.append(None, None)
        else:
            cov = check_covariance(covariance, f"odometry covariance of frame {index}")
            prev = self._indices[-1]
            model = gtsam.noiseModel.Gaussian.Covariance(cov)
            factor = gtsam.BetweenFactorPose3(prev, index, gtsam.Pose3(T), model)
            self._queue(factor, factor, None)
            self._new_values.insert(index, self._pose3(prev).compose(gtsam.Pose3(T)))
            self._chain.append(T, cov)
        self._pos[index] = len(self._indices)
        self._indices.append(index)
        self._frames_since_update += 1

    def add_loop(
        self,
        query_index: int,
        match_index: int,
        T_match_query: np.ndarray,
        covariance: np.ndarray,
        source: str = "",
    ) -> LoopDecision:
        """Offer a loop (query later, match earlier) to the outlier defence."""
        q, m = int(query_index), int(match_index)
        for idx in (q, m):
            if idx not in self._pos:
                raise ValueError(f"loop {q}->{m}: frame {idx} is not in the graph")
        if q == m:
            raise ValueError(f"loop {q}->{m}: query and match are the same frame")
        Z = check_pose(T_match_query, f"loop {q}->{m}")
        S = check_covariance(covariance, f"loop {q}->{m}")
        rec = LoopRecord(len(self._records), q, m, Z, S, source)
        self._records.append(rec)
        if self._new_values.exists(q) or self._new_values.exists(m):
            self._push()
        out = self.config.outliers
        if out.gate:
            rec.chi2 = self._gate_chi2(rec)
            bound = chi2_bound(out.gate_probability)
            if rec.chi2 > bound:
                rec.status = "rejected"
                rec.reason = f"chi2 gate: {rec.chi2:.1f} > {bound:.1f}"
                return self._decision(rec)
        if out.pcm:
            self._pcm.add(rec.loop_id, self._pos[q], self._pos[m], Z, S, self._chain)
            self._resolve_pcm()
        else:
            self._accept(rec, "no consistency check")
        return self._decision(rec)

    def remove_loop(self, loop_id: int, reason: str = "removed by caller") -> None:
        """Take a loop out of the graph (and of the consistency set) for good."""
        rec = self._records[loop_id]
        if rec.loop_id in self._pcm.consistent:
            self._pcm.remove(rec.loop_id)
        self._reject(rec, reason)
        if self.config.outliers.pcm:
            self._resolve_pcm()

    def update(self, force: bool = False) -> None:
        """One iSAM2 update with the pending factors (every `optimize_every` frames, or at
        once when loops changed, or when forced); extra iterations after loop changes."""
        loops = self._loops_changed
        due = self._frames_since_update >= self.config.optimize_every
        if not (force or loops or due):
            return
        self._push()
        if loops:
            for _ in range(self.config.loop_iterations):
                self._isam.update()

    # ----- results --------------------------------------------------------------------
    def poses(self) -> np.ndarray:
        """Current estimate (N, 4, 4) in frame order (pending frames are flushed first)."""
        self._push()
        est = self._isam.calculateEstimate()
        return np.stack([est.atPose3(i).matrix() for i in self._indices])

    @property
    def indices(self) -> list[int]:
        return list(self._indices)

    def loops(self) -> list[LoopRecord]:
        return list(self._records)

    def factor_graph(self, robust: bool = True) -> gtsam.NonlinearFactorGraph:
        """The active factors as a batch graph; robust=False swaps in the base noise models."""
        graph = gtsam.NonlinearFactorGraph()
        for k, (factor, base) in enumerate(self._factors):
            if k not in self._removed:
                graph.add(factor if robust else base)
        return graph

    def estimate(self) -> gtsam.Values:
        self._push()
        return self._isam.calculateEstimate()

    def error(self) -> float:
        """Nonlinear cost of the active factors at the current estimate."""
        return float(self.factor_graph().error(self.estimate()))

    def optimize(self, max_iterations: int = 100) -> tuple[gtsam.Values, float]:
        """Batch Levenberg-Marquardt over the active factors from the iSAM2 estimate;
        returns (values, final cost). The online iSAM2 state is left as it is."""
        graph = self.factor_graph()
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(max_iterations)
        params.setRelativeErrorTol(1e-8)
        params.setAbsoluteErrorTol(1e-10)
        values = gtsam.LevenbergMarquardtOptimizer(graph, self.estimate(), params).optimize()
        return values, float(graph.error(values))

    def recheck_gnc(self) -> list[int]:
        """GNC re-check over the batch graph (base noise models); removes accepted loops whose
        weight drops below the threshold and returns their ids."""
        graph, slots, ids = gtsam.NonlinearFactorGraph(), [], []
        for fi, (_, base) in enumerate(self._factors):
            if fi in self._removed:
                continue
            if self._owners[fi] is not None:
                slots.append(graph.size())
                ids.append(self._owners[fi])
            graph.add(base)
        if not slots:
            return []
        weights, _ = gnc_loop_weights(graph, self.estimate(), slots, self.config.outliers)
        threshold = self.config.outliers.gnc_weight_threshold
        bad = [(i, w) for i, w in zip(ids, weights, strict=True) if w < threshold]
        for i, w in bad:
            self.remove_loop(i, f"GNC weight {w:.2f} < {threshold}")
        self.update(force=True)
        return [i for i, _ in bad]

    # ----- internals ------------------------------------------------------------------
    def _queue(self, factor, base, owner: int | None) -> None:
        """Stage a factor; its position in self._factors is its iSAM2 factor index."""
        self._new_factors.add(factor)
        self._factors.append((factor, base))
        self._owners.append(owner)

    def _push(self) -> None:
        if self._new_factors.size() == 0 and not self._remove:
            return
        first = len(self._factors) - self._new_factors.size()
        result = self._isam.update(self._new_factors, self._new_values, self._remove)
        new = list(result.getNewFactorsIndices())
        if new != list(range(first, first + len(new))):
            raise RuntimeError(f"iSAM2 factor slots {new[:3]}... differ from the local list")
        for fi in new:
            owner = self._owners[fi]
            if owner is not None:
                self._records[owner].factor_index = int(fi)
        self._removed.update(self._remove)
        self._new_factors = gtsam.NonlinearFactorGraph()
        self._new_values = gtsam.Values()
        self._remove = []
        self._frames_since_update = 0
        self._loops_changed = False

    def _pose3(self, index: int) -> gtsam.Pose3:
        if self._new_values.exists(index):
            return self._new_values.atPose3(index)
        return self._isam.calculateEstimatePose3(index)

    def _gate_chi2(self, rec: LoopRecord) -> float:
        """Mahalanobis distance of the loop residual against the estimate, covariance =
        loop covariance + relative marginal covariance of the two poses."""
        m, q = rec.match_index, rec.query_index
        T_mq = self._pose3(m).between(self._pose3(q)).matrix()
        E = inverse(rec.T_match_query) @ T_mq
        if self.config.outliers.gate_covariance == "isam2":
            jm = self._isam.jointMarginalCovariance([m, q])
            J = -adjoint(inverse(T_mq))
            S_mm, S_mq, S_qq = jm.at(m, m), jm.at(m, q), jm.at(q, q)
            rel = J @ S_mm @ J.T + J @ S_mq + S_mq.T @ J.T + S_qq
        else:
            rel = self._chain.relative(np.array([self._pos[m]]), np.array([self._pos[q]]))[1][0]
        cov = transport(inverse(E), rec.covariance) + rel
        return float(mahalanobis2(log_se3(E), cov))

    def _resolve_pcm(self) -> None:
        keep, excluded = self._pcm.accepted()
        for rec in self._records:
            if rec.loop_id not in self._pcm.consistent:
                continue
            if rec.loop_id in keep:
                if rec.status != "accepted":
                    self._accept(rec, "consistent set")
                continue
            if rec.status == "accepted":
                self._unaccept(rec)
            n_bad = len(self._pcm.inconsistent[rec.loop_id])
            n_ok = len(self._pcm.consistent[rec.loop_id] - excluded)
            if rec.loop_id in excluded:
                rec.status, rec.reason = "rejected", f"PCM: inconsistent with {n_bad} loops"
            else:
                rec.status = "pending"
                rec.reason = f"PCM: {n_ok} of {self.config.outliers.pcm_min_support} partners"

    def _accept(self, rec: LoopRecord, reason: str) -> None:
        base = gtsam.noiseModel.Gaussian.Covariance(rec.covariance)
        model = robust_model(self.config.loop_kernel, self.config.loop_kernel_param, base)
        Z = gtsam.Pose3(rec.T_match_query)
        factor = gtsam.BetweenFactorPose3(rec.match_index, rec.query_index, Z, model)
        plain = gtsam.BetweenFactorPose3(rec.match_index, rec.query_index, Z, base)
        self._queue(factor, plain, rec.loop_id)
        rec.status, rec.reason = "accepted", reason
        self._loops_changed = True

    def _unaccept(self, rec: LoopRecord) -> None:
        if rec.factor_index is not None:
            self._remove.append(rec.factor_index)
            rec.factor_index = None
        else:  # still pending in the queue: push first so it gets an index, then remove
            self._push()
            self._remove.append(rec.factor_index)
            rec.factor_index = None
        self._loops_changed = True

    def _reject(self, rec: LoopRecord, reason: str) -> None:
        if rec.status == "accepted":
            self._unaccept(rec)
        rec.status, rec.reason = "rejected", reason

    def _decision(self, rec: LoopRecord) -> LoopDecision:
        return LoopDecision(rec.loop_id, rec.status == "accepted", rec.status, rec.reason,
                            rec.chi2, rec.factor_index)

