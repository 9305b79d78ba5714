"""Pose graph over GTSAM iSAM2: odometry chain, loop factors, online false-loop defence.

One gtsam.Pose3 per frame (keyed by the frame index), a prior on the first, a
BetweenFactorPose3 per odometry step and per accepted loop. iSAM2 receives only new factors
and values each update; loops that leave go out through `removeFactorIndices`. Which loops
enter and leave is decided by `slam.backend.defence.LoopDefence`; this class applies it.

- Odometry factors carry the reported covariance plus a white floor per metre travelled:
  a VO's covariance is over-confident, and a chain that is too stiff cannot absorb a loop's
  correction (the loop then keeps a large residual and the map stays bent).
- Loops go in batches every `loop_batch_frames` frames; after a batch that changes loops,
  iSAM2 iterates (relinearizing) until no variable is left to relinearize, so the estimate
  `update()` leaves is converged, not one step along.
- A loop that closes a large drift goes in with its Gaussian model first and is swapped to
  the robust one once its residual is small (a redescending kernel would null it).
Config, records, checks and factor builders: `slam.backend.graph_types`.
"""

from __future__ import annotations

import logging
from pathlib import Path

import gtsam
import numpy as np

from odometry.geometry import se3_inverse, se3_log
from slam.backend.defence import LoopDefence
from slam.backend.drift import OdometryChain
from slam.backend.graph_types import (
    FRAME_KEY_LIMIT,
    GraphConfig,
    GraphEdge,
    LoopDecision,
    LoopRecord,
    check_covariance,
    check_pose,
    isam2_params,
    loop_covariance,
    loop_factors,
    odometry_covariance,
    prior_factor,
    write_loop_list,
)
from slam.backend.outliers import gnc_loop_weights, mahalanobis2
from slam.run_folder import atomic_path
from slam.trajectory import write_kitti_poses, write_tum_poses

log = logging.getLogger(__name__)


class PoseGraph:
    """Online pose graph; call add_odometry/add_loop as frames arrive, then update()."""

    def __init__(self, config: GraphConfig | None = None) -> None:
        self.config = config or GraphConfig()
        self._isam = gtsam.ISAM2(isam2_params(self.config))
        self._indices: list[int] = []
        self._pos: dict[int, int] = {}
        self._records: list[LoopRecord] = []
        self._chain = OdometryChain(self.config.outliers.drift)
        self._defence = LoopDefence(self.config.outliers, self._chain, self._records, self._pos)
        self._pending: list[tuple[gtsam.NonlinearFactor, gtsam.NonlinearFactor, None]] = []
        self._new_values = gtsam.Values()
        self._loop_queue: dict[int, tuple[gtsam.NonlinearFactor, gtsam.NonlinearFactor]] = {}
        self._remove: list[int] = []
        self._factors: list[tuple[gtsam.NonlinearFactor, gtsam.NonlinearFactor]] = []
        self._owners: list[int | None] = []  # loop id per factor (None: prior / odometry)
        self._removed: set[int] = set()
        self._frames_since_update = 0
        self._frames_since_loops = 0
        self._warm: set[int] = set()  # loops inserted Gaussian, robust model still to come
        self._latest = gtsam.Pose3()  # estimate of the newest pose (refreshed after loops)
        self._snapshot = gtsam.Values()  # full estimate as of the last loop update
        self._last_cov: tuple | None = None
        self.converge_iterations: list[int] = []  # iSAM2 iterations per loop batch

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
            prior = prior_factor(index, T, self.config)
            self._pending.append((prior, prior, None))
            self._latest = gtsam.Pose3(T)
            self._new_values.insert(index, self._latest)
            self._chain.append(None, None)
        else:
            cov = self._checked_covariance(covariance, index)
            model = gtsam.noiseModel.Gaussian.Covariance(odometry_covariance(cov, T, self.config))
            prev = self._indices[-1]
            factor = gtsam.BetweenFactorPose3(prev, index, gtsam.Pose3(T), model)
            self._pending.append((factor, factor, None))
            self._latest = self._latest.compose(gtsam.Pose3(T))
            self._new_values.insert(index, self._latest)
            self._chain.append(T, cov)
        self._pos[index] = len(self._indices)
        self._indices.append(index)
        self._frames_since_update += 1
        self._frames_since_loops += 1

    def add_loop(
        self,
        query_index: int,
        match_index: int,
        T_match_query: np.ndarray,
        covariance: np.ndarray,
        source: str = "",
    ) -> LoopDecision:
        """Offer a loop (query later, match earlier) to the false-loop defence."""
        q, m = int(query_index), int(match_index)
        for idx in (q, m):
            if idx not in self._pos:
                raise ValueError(f"loop {q}->{m}: frame {idx} is not in the graph")
        if q == m:
            raise ValueError(f"loop {q}->{m}: query and match are the same frame")
        Z = check_pose(T_match_query, f"loop {q}->{m}")
        S = loop_covariance(check_covariance(covariance, f"loop {q}->{m}"), Z, self.config)
        rec = LoopRecord(len(self._records), q, m, Z, S, source)
        self._records.append(rec)
        self._apply(*self._defence.offer(rec, self._pose))
        return self._decision(rec)

    def wants_loop(self, query_index: int, match_index: int) -> bool:
        """Whether a loop between these frames could change the graph: False when an
        accepted loop already ties frames within `loop_spacing_frames` of both ends, so a
        caller can skip the loop's (costly) metric pose."""
        k = self.config.loop_spacing_frames
        if k == 0:
            return True
        q, m = int(query_index), int(match_index)
        for rec in reversed(self._records):  # the newest loops are the likeliest neighbours
            if rec.query_index < q - k:
                break
            if (rec.status == "accepted" and abs(rec.query_index - q) <= k
                    and abs(rec.match_index - m) <= k):
                return False
        return True

    def remove_loop(self, loop_id: int, reason: str = "removed by caller") -> None:
        """Take a loop out of the graph (and of the consistency set) for good."""
        rec = self._records[loop_id]
        take_out, partners = self._defence.remove(rec, reason)
        self._apply([], take_out)
        if partners:
            self._apply(*self._defence.resolve(partners, self._pose))

    def update(self, force: bool = False) -> None:
        """One iSAM2 update with the pending factors: odometry every `optimize_every` frames,
        loop insertions/removals every `loop_batch_frames` frames (both at once when forced).
        After a loop change it iterates to convergence and retries the held loops."""
        cfg = self.config
        has_loops = bool(self._loop_queue or self._remove)
        loops_due = has_loops and (force or self._frames_since_loops >= cfg.loop_batch_frames)
        odo_due = force or self._frames_since_update >= cfg.optimize_every
        if not (loops_due or odo_due):
            return
        self._push(with_loops=loops_due)
        if not loops_due:
            return
        for _ in range(3):  # swaps and retried loops settle within a few rounds
            self._converge()
            self._finish_warm_starts()
            self._apply(*self._defence.retest(self._pose))
            if not (self._loop_queue or self._remove):
                break
            self._push(with_loops=True)
        else:  # the third round's push is converged too, not left one step short
            self._converge()

    def iterate(self, n: int, force: bool = True) -> None:
        """n extra iSAM2 iterations (no new factors); force: relinearize despite the skip."""
        self._push(with_loops=True)
        for _ in range(n):
            self._isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(),
                              force_relinearize=force)
        self._refresh()

    # ----- results --------------------------------------------------------------------
    def current_poses(self) -> np.ndarray:
        """The estimate (N, 4, 4) as it stands, pending factors left pending: reading it
        changes nothing (for viewers; `poses()` flushes first)."""
        if not self._indices:
            return np.zeros((0, 4, 4))
        est = self._isam.calculateEstimate()
        return np.stack([(est.atPose3(i) if est.exists(i) else self._pose3(i)).matrix()
                         for i in self._indices])

    def poses(self) -> np.ndarray:
        """Current estimate (N, 4, 4) in frame order (everything pending is flushed first)."""
        self.update(force=True)
        est = self._isam.calculateEstimate()
        return np.stack([est.atPose3(i).matrix() for i in self._indices])

    @property
    def indices(self) -> list[int]:
        return list(self._indices)

    def loops(self) -> list[LoopRecord]:
        return list(self._records)

    def factor_graph(self, robust: bool = True) -> gtsam.NonlinearFactorGraph:
        """The active factors as a batch graph; robust=False swaps in the base noise models."""
        self.update(force=True)
        graph = gtsam.NonlinearFactorGraph()
        for k, (factor, base) in enumerate(self._factors):
            if k not in self._removed:
                graph.add(factor if robust else base)
        return graph

    def edges(self) -> list[GraphEdge]:
        """The active relative-pose factors between frames (odometry, accepted loops) with
        their Gaussian covariances: what a saved map keeps of this graph."""
        self.update(force=True)
        out = []
        for k, (_, base) in enumerate(self._factors):
            if k in self._removed or not isinstance(base, gtsam.BetweenFactorPose3):
                continue
            a, b = (int(x) for x in base.keys())  # noqa: SIM118
            if max(a, b) >= FRAME_KEY_LIMIT:
                continue
            out.append(GraphEdge(a, b, base.measured().matrix(),
                                 np.asarray(base.noiseModel().covariance()),
                                 "odometry" if self._owners[k] is None else "loop"))
        return out

    def estimate(self) -> gtsam.Values:
        self.update(force=True)
        return self._isam.calculateEstimate()

    def error(self) -> float:
        """Nonlinear cost of the active factors at the current estimate."""
        return float(self.factor_graph().error(self.estimate()))

    def optimize(self, max_iterations: int = 100) -> tuple[gtsam.Values, float]:
        """Batch Levenberg-Marquardt over the active factors from the iSAM2 estimate;
        returns (values, final cost). The online iSAM2 state is left as it is."""
        self.update(force=True)  # queued loops into the factors first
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
        self.update(force=True)  # queued loops are checked too, against a current estimate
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
        if bad:
            self.iterate(self.config.outliers.gnc_iterations)
        return [i for i, _ in bad]

    # ----- export -------------------------------------------------------------------
    def write_g2o(self, path: str | Path) -> Path:
        """g2o file of the active factors at the current estimate. gtsam.writeG2o rejects
        robust noise models, so loops are written with their base Gaussian models."""
        path = Path(path)
        with atomic_path(path) as tmp:
            gtsam.writeG2o(self.factor_graph(robust=False), self.estimate(), str(tmp))
        return path

    def write_poses(self, path: str | Path, fmt: str = "kitti",
                    timestamps: np.ndarray | None = None) -> Path:
        """Current poses as a KITTI or TUM file (TUM timestamps default to frame indices)."""
        poses = self.poses()
        if fmt == "kitti":
            return write_kitti_poses(path, poses)
        if fmt == "tum":
            ts = np.asarray(self._indices, float) if timestamps is None else timestamps
            return write_tum_poses(path, ts, poses)
        raise ValueError(f"unknown pose format {fmt!r}; expected 'kitti' or 'tum'")

    def write_loops(self, path: str | Path) -> Path:
        """Loop list (every loop offered, with status and reason) as .csv or .json."""
        return write_loop_list(path, self._records)

    # ----- internals ------------------------------------------------------------------
    def _apply(self, insert: list[LoopRecord], take_out: list[LoopRecord]) -> None:
        """Queue the defence's decisions: loop factors in, loop factors out."""
        for rec in take_out:
            self._unaccept(rec)
        for rec in insert:
            self._accept(rec)

    def _push(self, with_loops: bool) -> None:
        """iSAM2 update with the pending odometry (and the queued loop changes); the local
        factor list grows in the order iSAM2 numbers its factor slots."""
        batch = list(self._pending)
        remove: list[int] = []
        if with_loops:
            batch += [(f, b, lid) for lid, (f, b) in self._loop_queue.items()]
            remove = self._remove
        if not batch and not remove:
            return
        graph = gtsam.NonlinearFactorGraph()
        for factor, _, _ in batch:
            graph.add(factor)
        first = len(self._factors)
        result = self._isam.update(graph, self._new_values, remove)
        new = list(result.getNewFactorsIndices())
        if new != list(range(first, first + len(batch))):
            raise RuntimeError(f"iSAM2 factor slots {new[:3]}... differ from the local list")
        for fi in remove:
            owner = self._owners[fi]
            if owner is not None and self._records[owner].status != "accepted":
                self._defence.removed(self._records[owner])
        for fi, (factor, base, owner) in zip(new, batch, strict=True):
            self._factors.append((factor, base))
            self._owners.append(owner)
            if owner is not None:
                self._records[owner].factor_index = int(fi)
                self._defence.inserted(self._records[owner])
        self._removed.update(remove)
        self._pending, self._new_values = [], gtsam.Values()
        self._frames_since_update = 0
        if with_loops:
            self._loop_queue, self._remove = {}, []
            self._frames_since_loops = 0

    def _converge(self) -> None:
        """Iterate iSAM2, relinearizing, until no variable's delta exceeds the relinearization
        thresholds: from then on iSAM2's estimate cannot move (at most
        `converge_max_iterations`)."""
        done = 0
        for done in range(1, self.config.converge_max_iterations + 1):
            result = self._isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(),
                                       force_relinearize=True)
            if result.getVariablesRelinearized() == 0:
                break
        self.converge_iterations.append(done)
        self._refresh()

    def _refresh(self) -> None:
        if self._indices:  # loops moved the estimate: new poses start from the moved one
            self._snapshot = self._isam.calculateEstimate()
            self._latest = self._snapshot.atPose3(self._indices[-1])

    def _checked_covariance(self, covariance: np.ndarray, index: int) -> np.ndarray:
        """Checked odometry covariance; the check is skipped while the covariance repeats."""
        last = self._last_cov
        if last is not None and np.array_equal(covariance, last[0]):
            return last[1]
        cov = check_covariance(covariance, f"odometry covariance of frame {index}")
        self._last_cov = (np.array(covariance, dtype=np.float64, copy=True), cov)
        return cov

    def _pose(self, index: int) -> np.ndarray:
        """Current estimate of one pose as a 4x4 matrix (newest from the cache)."""
        return self._pose3(index).matrix()

    def _pose3(self, index: int) -> gtsam.Pose3:
        if index == self._indices[-1]:
            return self._latest
        if self._new_values.exists(index):
            return self._new_values.atPose3(index)
        if self._snapshot.exists(index):
            return self._snapshot.atPose3(index)
        return self._isam.calculateEstimatePose3(index)

    def _accept(self, rec: LoopRecord) -> None:
        """Queue the loop factor: robust, or Gaussian first (warm start) while its whitened
        residual is beyond the kernel's reach, so a redescending kernel cannot null a true
        loop that closes a large drift; `_finish_warm_starts` swaps in the robust one."""
        cfg = self.config
        warm = cfg.loop_kernel != "none" and cfg.loop_warm_start > 0 and (
            self._whitened2(rec) > (cfg.loop_warm_start * cfg.loop_kernel_param) ** 2)
        self._loop_queue[rec.loop_id] = loop_factors(rec, cfg, robust=not warm)
        self._warm.discard(rec.loop_id)
        if warm:
            self._warm.add(rec.loop_id)

    def _whitened2(self, rec: LoopRecord) -> float:
        """Squared whitened residual of the loop alone at the current estimate."""
        T_mq = self._pose3(rec.match_index).between(self._pose3(rec.query_index)).matrix()
        r = se3_log(se3_inverse(rec.T_match_query) @ T_mq)
        return float(mahalanobis2(r, rec.covariance))

    def _finish_warm_starts(self) -> None:
        """Swap warm-started loops whose residual is now within reach to the robust model."""
        cfg = self.config
        bound = (cfg.loop_warm_start * cfg.loop_kernel_param) ** 2
        for lid in sorted(self._warm):
            rec = self._records[lid]
            if rec.factor_index is None or rec.status != "accepted":
                continue
            if self._whitened2(rec) <= bound:
                self._remove.append(rec.factor_index)
                rec.factor_index = None
                self._loop_queue[lid] = loop_factors(rec, cfg, robust=True)
                self._warm.discard(lid)

    def _unaccept(self, rec: LoopRecord) -> None:
        self._warm.discard(rec.loop_id)
        if rec.factor_index is not None:
            self._remove.append(rec.factor_index)
            rec.factor_index = None
        else:  # accepted but still queued: drop it from the queue
            self._loop_queue.pop(rec.loop_id, None)

    def _decision(self, rec: LoopRecord) -> LoopDecision:
        return LoopDecision(rec.loop_id, rec.status == "accepted", rec.status, rec.reason,
                            rec.chi2, rec.factor_index)
