"""The false-loop tests of the pose graph: pairwise loop consistency, the gate of a loop
against the estimate, and a batch GNC re-check (the decision logic: `slam.backend.defence`).

1. Pairwise consistency (PCM, Mangelson et al. 2018): two loops are consistent when the cycle
   loop_a -> odometry -> loop_b^-1 -> odometry closes within a chi-square bound, the odometry
   legs weighed by the reported covariance plus the drift model (`slam.backend.drift`), so the
   test does not depend on the odometry covariance being right. Only legs up to
   `pcm_max_leg_m` are tested: longer ones bound nothing. The consistent set is the
   complement of a greedy vertex cover of the inconsistency graph (an approximate maximum
   clique); a loop is supported once it has `pcm_min_support` consistent partners.
2. Gate: the residual of a loop against the current (corrected) estimate, weighed by the loop
   covariance plus the drift covariance of the shortest path between its two frames through
   the graph (`gate_chi2`).
3. GNC re-check (Yang et al. 2020): gtsam.GncLMOptimizer over the batch graph with the
   odometry known to be inliers; loops whose weight falls below a threshold are removed.

Pose math (`odometry.geometry`, batched) is in GTSAM's Pose3 tangent order (rx, ry, rz, tx,
ty, tz) with right perturbations T * Exp(xi), the convention of BetweenFactorPose3.
"""

from __future__ import annotations

import heapq
from functools import lru_cache

import gtsam
import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.stats import chi2

from odometry.geometry import se3_inverse, se3_log
from slam.backend.drift import DriftModel, OdometryChain, transport


class OutlierConfig(BaseModel):
    """Settings of the false-loop defence (`slam.backend.defence`)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    drift: DriftModel = Field(default_factory=DriftModel)
    pcm: bool = True
    pcm_probability: float = Field(0.999, gt=0, lt=1)
    pcm_max_leg_m: float = Field(400.0, gt=0, description="longest tested odometry leg, m")
    pcm_min_support: int = Field(1, ge=0, description="consistent partners needed to join")
    pcm_max_tests: int = Field(40, ge=1, description="partners tested per loop (shortest)")
    pcm_support_sigma_m: float = Field(
        2.0, gt=0, description="a closed cycle supports only if its position sigma is below")
    gate: bool = True
    gate_probability: float = Field(0.9999, gt=0, lt=1)
    gate_override_support: int = Field(
        3, ge=1, description="partners that let a group past a gate failed by drift alone")
    gate_override_min_sigma_m: float = Field(
        2.0, ge=0, description="the override needs an odometry path this uncertain (drift "
        "model position sigma, as pcm_support_sigma_m): a shorter path is a witness against "
        "the loop, not drift beyond the model")
    loop_floor_rot_deg: float = Field(
        0.13, ge=0, description="white rotation sigma PCM adds to a loop's covariance in "
        "its cycle tests: a loop pose is less certain than its first-order covariance says; "
        "the gate and the factor keep the reported covariance. Fitted on the fit split's "
        "real loop poses (the per-axis sigma of their median error)")
    loop_floor_trans_m: float = Field(
        0.04, ge=0, description="white translation sigma, as loop_floor_rot_deg")
    gnc_weight_threshold: float = Field(0.5, gt=0, lt=1)
    gnc_probability: float = Field(0.99, gt=0, lt=1, description="GNC inlier cost bound")
    gnc_iterations: int = Field(10, ge=0, description="iSAM2 iterations after GNC removals")


@lru_cache(maxsize=64)
def chi2_bound(probability: float, dof: int = 6) -> float:
    return float(chi2.ppf(probability, dof))


def mahalanobis2(r: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Batched r^T cov^-1 r."""
    return np.einsum("...i,...i->...", r, np.linalg.solve(cov, r[..., None])[..., 0])


def gate_chi2(T_mq: np.ndarray, Z: np.ndarray, S: np.ndarray, rel: np.ndarray) -> float:
    """Chi-square gate distance of a loop Z = T_match_query (covariance S) against the
    estimated T_mq, whose relative covariance is `rel`: Mahalanobis norm of Log(Z^-1 T_mq)
    under the loop covariance moved to the residual plus `rel`."""
    E = se3_inverse(Z) @ T_mq
    cov = transport(se3_inverse(E), S) + rel
    return float(mahalanobis2(se3_log(E), cov))


def cycle_error(
    Za: np.ndarray, Sa: np.ndarray, O1: np.ndarray, S1: np.ndarray,
    Zb: np.ndarray, Sb: np.ndarray, O2: np.ndarray, S2: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Squared Mahalanobis norm of Log(Za^-1 O1 Zb O2) under independent right
    perturbations, and the cycle's covariance.

    Za = T_ma_qa, O1 = T_ma_mb, Zb = T_mb_qb, O2 = T_qb_qa (batched over the b loops).
    """
    A = se3_inverse(Za)
    SA = transport(Za, Sa)  # (Za Exp(z))^-1 = Za^-1 Exp(-Ad_Za z)
    tail2 = O2
    tail1 = Zb @ O2
    tail0 = O1 @ tail1
    cov = (
        transport(se3_inverse(tail0), SA)
        + transport(se3_inverse(tail1), S1)
        + transport(se3_inverse(tail2), Sb)
        + S2
    )
    return mahalanobis2(se3_log(A @ tail0), cov), cov


class ConsistencySet:
    """Pairwise-consistency bookkeeping of the offered loops (PCM layer).

    Loops are stored by id with chain positions (query, match), measurement and covariance.
    `consistent` holds the tested pairs whose cycle closed, `inconsistent` those that did not.
    The excluded set (greedy vertex cover of the inconsistency graph) is kept per connected
    component of that graph, so an offer re-covers only the component it touches.
    """

    def __init__(self, config: OutlierConfig, capacity: int = 256) -> None:
        self.config = config
        self.ids: list[int] = []
        self._row: dict[int, int] = {}
        self._q = np.zeros(capacity, int)
        self._m = np.zeros(capacity, int)
        self._Z = np.zeros((capacity, 4, 4))
        self._S = np.zeros((capacity, 6, 6))
        self._alive = np.zeros(capacity, bool)
        self._id_of: list[int] = []  # loop id of each row
        self.consistent: dict[int, set[int]] = {}
        self.inconsistent: dict[int, set[int]] = {}
        self._excluded: set[int] = set()
        self._flagged: set[int] = set()  # in conflict with the corrected map (gate)

    def __contains__(self, loop_id: int) -> bool:
        return loop_id in self._row

    def _grow(self) -> None:
        for name in ("_q", "_m", "_Z", "_S", "_alive"):
            arr = getattr(self, name)
            setattr(self, name, np.concatenate([arr, np.zeros_like(arr)]))

    def add(
        self, loop_id: int, q: int, m: int, Z: np.ndarray, S: np.ndarray, chain: OdometryChain
    ) -> tuple[int, int]:
        """Test a new loop against the stored ones with short cycles; returns (ok, bad) counts."""
        ok, bad = self.consistent.setdefault(loop_id, set()), self.inconsistent.setdefault(
            loop_id, set())
        rows = np.flatnonzero(self._alive[: len(self._id_of)])
        if rows.size:
            qs, ms = self._q[rows], self._m[rows]
            dq = np.abs(chain.distance(qs) - chain.distance(q))
            dm = np.abs(chain.distance(ms) - chain.distance(m))
            near = np.flatnonzero((dq <= self.config.pcm_max_leg_m)
                                  & (dm <= self.config.pcm_max_leg_m))
            if near.size > self.config.pcm_max_tests:  # the shortest cycles are the tightest
                legs = (dq + dm)[near]
                near = near[np.argsort(legs, kind="stable")[: self.config.pcm_max_tests]]
            if near.size:
                r = rows[near]
                O1, S1 = chain.relative(np.full(r.size, m), self._m[r])
                O2, S2 = chain.relative(self._q[r], np.full(r.size, q))
                d2, cov = cycle_error(Z, S, O1, S1, self._Z[r], self._S[r], O2, S2)
                bound = chi2_bound(self.config.pcm_probability)
                # a closed cycle supports only if it could have exposed a wrong loop
                sharp = np.linalg.eigvalsh(cov[:, 3:, 3:])[:, -1] <= \
                    self.config.pcm_support_sigma_m ** 2
                for row, value, informative in zip(r, d2, sharp, strict=True):
                    other = self._id_of[row]
                    if value <= bound and not informative:
                        continue
                    side = self.consistent if value <= bound else self.inconsistent
                    side[loop_id].add(other)
                    side[other].add(loop_id)
        row = len(self._id_of)
        if row == len(self._q):
            self._grow()
        self._q[row], self._m[row], self._Z[row], self._S[row] = q, m, Z, S
        self._alive[row] = True
        self._row[loop_id] = row
        self._id_of.append(loop_id)
        self.ids.append(loop_id)
        if bad or not ok.isdisjoint(self._excluded):
            self._recover(loop_id)
        return len(ok), len(bad)

    def remove(self, loop_id: int) -> None:
        """Forget a loop (e.g. rejected by another layer)."""
        row = self._row.pop(loop_id)
        self._alive[row] = False
        self.ids.remove(loop_id)
        touched = set()
        for side in (self.consistent, self.inconsistent):
            for other in side.pop(loop_id, set()):
                side[other].discard(loop_id)
                touched.add(other)
        self._excluded.discard(loop_id)
        for other in touched:
            if other in self._row:
                self._recover(other)

    def flag(self, loop_id: int, flagged: bool) -> None:
        """Mark a loop as in conflict with the corrected map: between two loops with equal
        support per conflict, the flagged one is dropped first."""
        if (loop_id in self._flagged) == flagged:
            return
        (self._flagged.add if flagged else self._flagged.discard)(loop_id)
        if self.inconsistent.get(loop_id):
            self._recover(loop_id)

    def _neighbourhood(self, start: int) -> set[int]:
        """`start`, the loops it conflicts with, and its excluded consistent partners (whose
        support it has just raised, so they may come back)."""
        back = {k for k in self.consistent.get(start, ()) if k in self._excluded}
        return {start} | set(self.inconsistent.get(start, ())) | back

    def _recover(self, start: int) -> None:
        """Greedy weighted vertex cover around `start`: drop the loop with the least support
        per conflict, (consistent partners + 1) / conflicts with kept loops (ties: flagged
        loops first), until no conflict with a kept loop remains. A loop with many partners is not
        dropped for a crowd of unsupported ones, and a wrong loop in conflict with a whole
        group goes first. Only `start`, its conflict partners and its excluded consistent
        partners are decided again; conflicts
        with kept loops beyond them still count, so every conflict stays covered. A heap with
        lazy updates keeps it O(E log V)."""
        local = self._neighbourhood(start)
        self._excluded -= local
        excluded = self._excluded
        degree = {k: sum(1 for o in self.inconsistent[k] if o not in excluded) for k in local}
        flag = self._flagged

        def key(k: int, d: int) -> tuple:
            return ((len(self.consistent[k]) + 1) / d, k not in flag, -d, -k)

        heap = [(*key(k, d), d) for k, d in degree.items() if d]
        heapq.heapify(heap)
        while heap:
            *_, neg_k, d_then = heapq.heappop(heap)
            k = -neg_k
            d = degree[k]
            if d == 0 or k in self._excluded:
                continue
            if d != d_then:  # stale entry: push back with the current degree
                heapq.heappush(heap, (*key(k, d), d))
                continue
            self._excluded.add(k)
            for other in self.inconsistent[k]:
                if other in degree and other not in self._excluded:
                    degree[other] -= 1

    def excluded(self) -> set[int]:
        """Loops the vertex cover excludes (in conflict with more or better-supported ones)."""
        return self._excluded

    def support(self, loop_id: int) -> int:
        """Consistent partners that are not excluded."""
        return len(self.consistent[loop_id] - self._excluded)

    def verdict(self, loop_id: int) -> tuple[str, str]:
        """(status, reason) of a stored loop outside the consistent set: rejected when the
        cover excluded it, else pending until it has enough consistent partners."""
        if loop_id in self._excluded:
            return "rejected", f"PCM: inconsistent with {len(self.inconsistent[loop_id])} loops"
        return "pending", f"PCM: {self.support(loop_id)} of {self.config.pcm_min_support} partners"

    def supported(self, loop_id: int) -> bool:
        """In the consistent set with enough consistent partners."""
        return (loop_id not in self._excluded
                and self.support(loop_id) >= self.config.pcm_min_support)


def gnc_loop_weights(
    graph: gtsam.NonlinearFactorGraph,
    initial: gtsam.Values,
    loop_factor_slots: list[int],
    config: OutlierConfig,
) -> tuple[np.ndarray, gtsam.Values]:
    """GNC (TLS loss) weights of the loop factors at `loop_factor_slots` of a batch graph;
    every other factor is a known inlier. Returns (weights of those loops, GNC estimate)."""
    params = gtsam.GncLMParams()
    params.setLossType(gtsam.GncLossType.TLS)
    slots = set(loop_factor_slots)
    params.setKnownInliers([k for k in range(graph.size()) if k not in slots])
    optimizer = gtsam.GncLMOptimizer(graph, initial, params)
    optimizer.setInlierCostThresholdsAtProbability(config.gnc_probability)
    result = optimizer.optimize()
    weights = np.asarray(optimizer.getWeights())
    return weights[np.asarray(loop_factor_slots, dtype=int)], result
