"""The false-loop defence: which offered loops enter the pose graph, and which leave it.

Decisions for each offered loop, in this order (the design and why: docs/RESULTS.md, "Back end"):
1. Consistency among loops first (`slam.backend.outliers.ConsistencySet`): PCM over cycles
   whose odometry legs are short, weighed by the reported covariances plus the drift model
   (odometry) and the loop floor (`loop_floor_*`, loops), so a group of true loops is
   recognised however far the odometry has drifted and however over-confident the loop
   poses' covariances are. A loop needs
   `pcm_min_support` consistent partners and must survive the vertex cover.
2. Then the gate against the corrected estimate, weighed by the drift model along the
   shortest path between the loop's two frames through the graph (odometry legs plus loops
   already inserted, `LoopPaths`): near an inserted loop the path is short and the gate tight,
   far from any it is as loose as the drift allows.
   - A failed gate whose path holds no inserted loop and is long enough to drift (its
     position sigma under the drift model at least `gate_override_min_sigma_m`) says only that
     the drift exceeds the model: a group with `gate_override_support` partners is accepted
     all the same, so no gate can lock the graph out (the cliff of a covariance-based gate).
     Over a shorter path the odometry is a witness: the loop waits, as below.
   - A failed gate through inserted loops is a conflict with the corrected map: the loop waits
     and is tried again whenever the map changes (`retest`).
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from slam.backend.drift import OdometryChain, path_covariance
from slam.backend.graph_types import LoopRecord
from slam.backend.outliers import ConsistencySet, OutlierConfig, chi2_bound, gate_chi2

log = logging.getLogger(__name__)

Estimate = Callable[[int], np.ndarray]  # frame index -> current 4x4 world pose


class LoopPaths:
    """Shortest paths between chain positions over odometry legs and inserted loops.

    The graph of the inserted loops' end positions (odometry edges between neighbouring
    positions, a loop edge between the two ends of each loop) is rebuilt only when the loops
    change; a query enters it through the neighbouring positions of its two ends.
    """

    def __init__(self, chain: OdometryChain) -> None:
        self.chain = chain
        self._loops: dict[int, tuple[int, int, float]] = {}  # id -> (pos_q, pos_m, metres)
        self._cache: tuple | None = None

    def insert(self, loop_id: int, pos_q: int, pos_m: int, length_m: float) -> None:
        self._loops[loop_id] = (pos_q, pos_m, float(length_m))
        self._cache = None

    def remove(self, loop_id: int) -> None:
        if self._loops.pop(loop_id, None) is not None:
            self._cache = None

    def _graph(self):
        if self._cache is None:
            ids = list(self._loops)
            lq = np.array([self._loops[i][0] for i in ids])
            lm = np.array([self._loops[i][1] for i in ids])
            length = np.array([self._loops[i][2] for i in ids]) + 1e-6
            nodes = np.unique(np.concatenate([lq, lm]))
            s = self.chain.distance(nodes)
            n = len(nodes)
            iq, im = np.searchsorted(nodes, lq), np.searchsorted(nodes, lm)
            odo = np.diff(s) + 1e-3 * np.diff(nodes)
            loop_edge: dict[tuple[int, int], tuple[float, int]] = {}
            for a, b, w, lid in zip(np.minimum(iq, im), np.maximum(iq, im), length, ids,
                                    strict=True):
                key = (int(a), int(b))
                if key not in loop_edge or w < loop_edge[key][0]:
                    loop_edge[key] = (float(w), lid)
            weight = {(k, k + 1): float(w) for k, w in enumerate(odo)}
            for key, (w, _) in loop_edge.items():
                weight[key] = min(w, weight.get(key, np.inf))
            keys = np.array(list(weight), dtype=int).reshape(-1, 2)
            csr = coo_matrix((np.array(list(weight.values())), (keys[:, 0], keys[:, 1])),
                             shape=(n, n)).tocsr()
            self._cache = (nodes, s, csr, loop_edge, odo)
        return self._cache

    def _entries(self, nodes: np.ndarray, p: int) -> list[tuple[int, float, int]]:
        """(node, metres, frames) of the neighbouring graph positions of chain position p."""
        k = int(np.searchsorted(nodes, p))
        out = []
        for j in (k - 1, k):
            if 0 <= j < len(nodes):
                out.append((j, abs(float(self.chain.distance(nodes[j]) - self.chain.distance(p))),
                            abs(int(nodes[j]) - p)))
        return out

    def shortest(self, a: int, b: int) -> tuple[float, int, list[int]]:
        """(metres of odometry, frames of odometry, inserted loops) on the shortest path
        from position a to position b (by metres, frames breaking ties)."""
        best = (abs(float(self.chain.distance(b) - self.chain.distance(a))), abs(b - a), [])
        if not self._loops:
            return best
        nodes, s, csr, loop_edge, odo = self._graph()
        ea, eb = self._entries(nodes, a), self._entries(nodes, b)
        dist, pred = dijkstra(csr, directed=False, indices=[e[0] for e in ea],
                              return_predecessors=True)
        best_w, choice = best[0] + 1e-3 * best[1], None
        for ia, (na, ma, fa) in enumerate(ea):
            for nb, mb, fb in eb:
                w = ma + 1e-3 * fa + dist[ia, nb] + mb + 1e-3 * fb
                if w < best_w:
                    best_w, choice = w, (ia, na, ma, fa, nb, mb, fb)
        if choice is None:
            return best
        ia, na, ma, fa, nb, mb, fb = choice
        metres, frames, anchors, node = ma + mb, fa + fb, [], nb
        while node != na:
            prev = int(pred[ia, node])
            lo, hi = min(prev, node), max(prev, node)
            loop = loop_edge.get((lo, hi))
            if hi == lo + 1 and (loop is None or odo[lo] <= loop[0]):
                metres += float(s[hi] - s[lo])
                frames += int(nodes[hi] - nodes[lo])
            else:
                anchors.append(loop[1])
            node = prev
        return metres, frames, anchors


class LoopDefence:
    """Decides the status of every offered loop; the graph inserts and removes the factors.

    `offer` and `retest` return (loops to insert, loops to take out of the graph); statuses
    and reasons are set on the records themselves.
    """

    def __init__(self, config: OutlierConfig, chain: OdometryChain,
                 records: list[LoopRecord], positions: dict[int, int]) -> None:
        self.config = config
        self.chain = chain
        self.records = records
        self.pos = positions
        self.pcm = ConsistencySet(config)
        self.paths = LoopPaths(chain)
        self._held: set[int] = set()  # supported, but in conflict with the corrected map
        self._accepted: set[int] = set()

    # ----- bookkeeping from the graph ----------------------------------------------------
    def inserted(self, rec: LoopRecord) -> None:
        """The loop's factor is now in the graph (it may anchor gate paths)."""
        self.paths.insert(rec.loop_id, self.pos[rec.query_index], self.pos[rec.match_index],
                          float(np.linalg.norm(rec.T_match_query[:3, 3])))

    def removed(self, rec: LoopRecord) -> None:
        self.paths.remove(rec.loop_id)

    # ----- decisions -----------------------------------------------------------------------
    def offer(self, rec: LoopRecord, estimate: Estimate):
        """Decide on a new loop (and on the loops whose consistency it changed)."""
        cfg = self.config
        if not cfg.pcm:
            self._try_accept(rec, estimate, support=None)
            return ([rec], []) if rec.status == "accepted" else ([], [])
        before = set(self.pcm.excluded())
        self.pcm.add(rec.loop_id, self.pos[rec.query_index], self.pos[rec.match_index],
                     rec.T_match_query, self._tested(rec), self.chain)
        toggled = before ^ self.pcm.excluded()
        waiting = {p for p in self.pcm.consistent[rec.loop_id] if p not in self._accepted}
        changed = {rec.loop_id} | waiting | toggled
        for lid in toggled:
            changed |= self.pcm.consistent.get(lid, set())
        return self._resolve(changed, estimate)

    def retest(self, estimate: Estimate):
        """Try the held loops again against the (changed) corrected map."""
        return self._resolve(set(self._held), estimate)

    def remove(self, rec: LoopRecord, reason: str):
        """Take a loop out for good (caller or GNC); returns the loops to take out."""
        out = [rec] if rec.loop_id in self._accepted else []
        self._accepted.discard(rec.loop_id)
        self._held.discard(rec.loop_id)
        rec.status, rec.reason = "rejected", reason
        if rec.loop_id in self.pcm:
            partners = self.pcm.consistent[rec.loop_id] | self.pcm.inconsistent[rec.loop_id]
            self.pcm.remove(rec.loop_id)
            return out, partners
        return out, set()

    def resolve(self, loop_ids: set[int], estimate: Estimate):
        """Re-decide these loops (e.g. the partners of a removed one)."""
        return self._resolve(loop_ids, estimate)

    def _resolve(self, changed: set[int], estimate: Estimate):
        """Re-decide the changed loops, and those whose exclusion the decisions toggled,
        until nothing toggles; returns (newly accepted, no longer accepted) records."""
        initial = set(self._accepted)
        todo = set(changed)
        for _ in range(20):
            before = set(self.pcm.excluded())
            for lid in sorted(todo):
                self._decide(lid, estimate)
            toggled = before ^ self.pcm.excluded()
            if not toggled:
                break
            todo = set(toggled)
            for lid in toggled:
                todo |= self.pcm.consistent.get(lid, set())
        insert = [self.records[i] for i in sorted(self._accepted - initial)]
        take_out = [self.records[i] for i in sorted(initial - self._accepted)]
        return insert, take_out

    def _decide(self, lid: int, estimate: Estimate) -> None:
        rec = self.records[lid]
        if lid not in self.pcm:
            return
        if self.pcm.supported(lid):
            if lid not in self._accepted:
                self._try_accept(rec, estimate, self.pcm.support(lid))
            return
        if lid in self._accepted:
            self._accepted.discard(lid)
            log.info("loop %d->%d taken out of the graph by PCM", rec.query_index,
                     rec.match_index)
        self._held.discard(lid)
        rec.status, rec.reason = self.pcm.verdict(lid)

    def _tested(self, rec: LoopRecord) -> np.ndarray:
        """The loop's covariance in PCM's cycle tests: the factor's plus the white floor
        (`loop_floor_*`), as the drift model adds to the odometry's. (The gate keeps the
        reported one: with the floor, a loop 1.2 deg off over 3 m of odometry passed it.)"""
        r, t = np.radians(self.config.loop_floor_rot_deg), self.config.loop_floor_trans_m
        if r == 0.0 and t == 0.0:
            return rec.covariance
        return rec.covariance + np.diag([r * r] * 3 + [t * t] * 3)

    def _try_accept(self, rec: LoopRecord, estimate: Estimate, support: int | None) -> None:
        """Gate the loop against the corrected estimate; accept, hold or reject it."""
        cfg = self.config
        if cfg.gate:
            q, m = rec.query_index, rec.match_index
            metres, frames, anchors = self.paths.shortest(self.pos[m], self.pos[q])
            rel = path_covariance(metres, frames, cfg.drift)
            T_mq = np.linalg.inv(estimate(m)) @ estimate(q)
            rec.chi2 = gate_chi2(T_mq, rec.T_match_query, rec.covariance, rel)
            bound = chi2_bound(cfg.gate_probability)
            if rec.chi2 > bound:
                long_path = np.sqrt(rel[3, 3]) >= cfg.gate_override_min_sigma_m
                overridable = not anchors and long_path and support is not None \
                    and support >= cfg.gate_override_support
                if not overridable:
                    where = f"through {len(anchors)} inserted loops" if anchors else \
                        "by odometry alone"
                    reason = f"gate: chi2 {rec.chi2:.1f} > {bound:.1f} over {metres:.0f} m {where}"
                    if support is None:
                        rec.status, rec.reason = "rejected", reason
                    else:
                        rec.status, rec.reason = "pending", reason
                        self._held.add(rec.loop_id)
                        self.pcm.flag(rec.loop_id, True)
                    return
                reason = f"group of {support + 1}: drift beyond the model (chi2 {rec.chi2:.1f})"
            else:
                reason = "consistent set" if support is not None else "gate"
        else:
            reason = "consistent set" if support is not None else "no consistency check"
        self._held.discard(rec.loop_id)
        if rec.loop_id in self.pcm:
            self.pcm.flag(rec.loop_id, False)
        self._accepted.add(rec.loop_id)
        rec.status, rec.reason = "accepted", reason
