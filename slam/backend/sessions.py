"""Two sessions in one pose graph: a saved map and a new session, linked by the loops
between them (cross-session loops).

Keys. The map's frames are keys 0..offset-1, the new session's frame i is key offset + i.
The new session is a `PoseGraph` chain as usual (its first pose anchored at the identity:
the session frame), with its own loops and false-loop defence. The map's poses are fixed at
its saved trajectory (the map frame): they are constants, not variables. One extra variable,
the anchor A = T_session_map (key `ANCHOR`), relates the two frames; it has no prior (the
relation is unknown) and enters the graph only when the first group of cross-session loops
is accepted, initialised from them. A cross-session loop Z = T_a_b (map frame a, new frame b)
says that the map pose of b is P_b = M_a Z, i.e. a BetweenFactorPose3(ANCHOR, b) with
measurement P_b: A^-1 X_b = T_map_session X_b is b's pose in the map frame. Several such
loops also bend the new chain onto the map, as loops do within a session. That is
`map: fixed`; the default `map: chain` makes the map's poses variables too (keys
`map_key(i)`), tied together by the map's own graph as it was saved (`GraphEdge`s: the first
session's odometry factors and accepted loops, with their covariances), so that the merged
graph holds what both sessions' graphs held: a cross-session loop is then a
BetweenFactorPose3(map_key(a), b).

Consistency. The odometry-path PCM cannot test a cross-session loop (no path joins the
sessions). Two cross-session loops (a_i, b_i), (a_j, b_j) are consistent when the cycle
b_i -> a_i -> (map) a_j -> b_j -> (odometry) b_i closes within the chi-square bound
(`pcm_probability`): the map leg from the saved poses with a drift allowance over its length,
the odometry leg with the reported covariance plus the drift model (`slam.backend.drift`).
A pair whose cycle is too loose to expose a wrong loop (`pcm_support_sigma_m`) or longer
than `pcm_max_leg_m` is not tested. The accepted set is the largest clique of consistent
loops (exact, Bron-Kerbosch), and only when it has at least `min_group` loops; it is
recomputed with every new loop, so a loop can join or leave it.
"""

from __future__ import annotations

import logging
from typing import Literal

import gtsam
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from odometry.geometry import se3_inverse
from slam.backend.drift import path_covariance
from slam.backend.graph import PoseGraph
from slam.backend.graph_types import (
    GraphConfig,
    GraphEdge,
    LoopDecision,
    LoopRecord,
    check_covariance,
    check_pose,
    isam2_params,
    loop_covariance,
)
from slam.backend.outliers import chi2_bound, cycle_error

log = logging.getLogger(__name__)

ANCHOR = gtsam.symbol("s", 1)  # T_session_map of the new session
ANCHOR_PRIOR_SIGMAS = np.array([10.0] * 3 + [1e4] * 3)


def map_key(index: int) -> int:
    """Key of map frame `index` as a variable (map: chain)."""
    return gtsam.symbol("m", int(index))


class CrossSessionConfig(BaseModel):
    """Acceptance of cross-session loops (the chi-square settings are the graph's PCM ones)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    min_group: int = Field(3, ge=1, description="consistent cross-session loops needed to "
                           "link the sessions (and to accept any)")
    map: Literal["chain", "fixed"] = Field(
        "chain", description="chain: the map's poses become variables tied to the map frame "
        "at its first pose and to each other by the map's own graph (its odometry and loop "
        "factors, saved with it), so the cross-session loops also correct the map; fixed: "
        "the saved poses are constants")
    map_rot_deg_per_m: float = Field(0.05, gt=0, description="chain, map saved without its "
                                     "graph (version < 3): rotation sigma of a map step per "
                                     "metre")
    map_trans_per_m: float = Field(0.015, gt=0, description="chain, map saved without its "
                                   "graph: translation sigma of a map step per metre")
    map_step_floor_m: float = Field(0.002, gt=0, description="chain, map saved without its "
                                    "graph: least translation sigma of a map step "
                                    "(rotation: this / 10 rad)")
    map_floor_m: float = Field(0.05, ge=0, description="position sigma of the saved map's "
                               "poses, added to every map leg")


def max_clique(nodes: list[int], adjacent: dict[int, set[int]], prefer: set[int]) -> set[int]:
    """Largest clique (Bron-Kerbosch with pivoting); ties go to the clique holding the most
    of `prefer` (the current group), then to the one with the smallest ids."""
    best: list[set[int]] = [set()]

    def key(c: set[int]) -> tuple:
        return (len(c), len(c & prefer), [-k for k in sorted(c)])

    def expand(r: set[int], p: set[int], x: set[int]) -> None:
        if not p and not x:
            if key(r) > key(best[0]):
                best[0] = set(r)
            return
        if len(r) + len(p) < len(best[0]):
            return
        pivot = max(p | x, key=lambda u: len(adjacent[u] & p))
        for v in sorted(p - adjacent[pivot]):
            expand(r | {v}, p & adjacent[v], x & adjacent[v])
            p = p - {v}
            x = x | {v}

    expand(set(), set(nodes), set())
    return best[0]


def chain_edges(poses: np.ndarray, cfg: CrossSessionConfig) -> list[GraphEdge]:
    """The steps of a saved trajectory as odometry edges with sigmas per metre travelled
    (`map_trans_per_m`, `map_rot_deg_per_m`, floored): the map's shape when the map was
    saved without its graph (session maps before version 3)."""
    edges = []
    for i in range(len(poses) - 1):
        step = se3_inverse(poses[i]) @ poses[i + 1]
        d = float(np.linalg.norm(step[:3, 3]))
        t = max(cfg.map_trans_per_m * d, cfg.map_step_floor_m)
        r = max(np.radians(cfg.map_rot_deg_per_m) * d, cfg.map_step_floor_m / 10)
        edges.append(GraphEdge(i, i + 1, step, np.diag([r * r] * 3 + [t * t] * 3),
                               "odometry"))
    return edges


def _params(cfg: GraphConfig) -> gtsam.ISAM2Params:
    """The graph's iSAM2 settings, with the per-dimension thresholds for the anchor too."""
    params = isam2_params(cfg)
    if cfg.relinearize_threshold_trans is not None:
        thresholds = gtsam.ISAM2ThresholdMap()
        vec = np.array([cfg.relinearize_threshold] * 3 + [cfg.relinearize_threshold_trans] * 3)
        for char in ("\x00", "s", "m"):
            thresholds.insert((char, vec))
        params.setRelinearizeThreshold(thresholds)
    return params


class SessionGraph(PoseGraph):
    """The new session's pose graph on a fixed saved map (module doc); `map_poses` (N, 4, 4)
    are the map frames 0..N-1 in the map frame, the new session's keys start at N."""

    def __init__(self, map_poses: np.ndarray, config: GraphConfig | None = None,
                 cross: CrossSessionConfig | None = None,
                 map_edges: list[GraphEdge] | None = None) -> None:
        super().__init__(config)
        self._isam = gtsam.ISAM2(_params(self.config))
        self.map_poses = np.asarray(map_poses, np.float64)
        self.offset = len(self.map_poses)
        self.cross = cross or CrossSessionConfig()
        if map_edges is None and self.cross.map == "chain":
            log.info("the map was saved without its pose graph (session map version < 3): "
                     "its poses are tied by per-metre sigmas (sessions.map_trans_per_m, "
                     "map_rot_deg_per_m)")
        self.map_edges = (list(map_edges) if map_edges is not None
                          else chain_edges(self.map_poses, self.cross))
        steps = np.linalg.norm(np.diff(self.map_poses[:, :3, 3], axis=0), axis=1)
        self._map_s = np.concatenate([[0.0], np.cumsum(steps)])
        self._cross_records: list[LoopRecord] = []
        self._consistent: dict[int, set[int]] = {}
        self._inconsistent: dict[int, set[int]] = {}
        self._group: set[int] = set()
        self._slot: dict[int, int] = {}  # accepted loop -> its iSAM2 factor slot
        self._queued: dict[int, int] = {}  # accepted loop -> its position in _pending
        self._cross_changed = False
        self.linked = False

    # ----- cross-session loops ---------------------------------------------------------
    def is_cross(self, match_index: int) -> bool:
        return int(match_index) < self.offset

    def add_loop(self, query_index: int, match_index: int, T_match_query: np.ndarray,
                 covariance: np.ndarray, source: str = "") -> LoopDecision:
        """A loop within the new session goes to the `PoseGraph` defence; one whose match is
        a map frame to the cross-session check (module doc)."""
        q, m = int(query_index), int(match_index)
        if not self.is_cross(m):
            return super().add_loop(q, m, T_match_query, covariance, source)
        if q not in self._pos:
            raise ValueError(f"loop {q}->{m}: frame {q} is not in the graph")
        if m < 0:
            raise ValueError(f"loop {q}->{m}: no map frame {m}")
        Z = check_pose(T_match_query, f"cross-session loop {q}->{m}")
        S = check_covariance(covariance, f"cross-session loop {q}->{m}")
        rec = LoopRecord(len(self._cross_records), q, m, Z,
                         loop_covariance(S, Z, self.config), source)
        self._cross_records.append(rec)
        self._test_pairs(rec)
        self._regroup()
        return LoopDecision(rec.loop_id, rec.status == "accepted", rec.status, rec.reason,
                            rec.chi2, None)

    def wants_loop(self, query_index: int, match_index: int) -> bool:
        if not self.is_cross(match_index):
            return super().wants_loop(query_index, match_index)
        k, q, m = self.config.loop_spacing_frames, int(query_index), int(match_index)
        return k == 0 or not any(abs(self._cross_records[i].query_index - q) <= k
                                 and abs(self._cross_records[i].match_index - m) <= k
                                 for i in self._group)

    def cross_loops(self) -> list[LoopRecord]:
        """Every cross-session loop offered, with its status and reason."""
        return list(self._cross_records)

    def loops(self) -> list[LoopRecord]:
        return super().loops() + self.cross_loops()

    def T_map_session(self) -> np.ndarray | None:
        """The new session's frame in the map frame (None until the sessions are linked)."""
        if not self.linked:
            return None
        est = self.estimate()
        return se3_inverse(est.atPose3(ANCHOR).matrix())

    def map_frame_poses(self) -> np.ndarray | None:
        """The new session's poses (N, 4, 4) in the map frame, None until linked."""
        T = self.T_map_session()
        return None if T is None else T @ self.poses()

    def map_poses_estimate(self) -> np.ndarray:
        """The map's poses in the map frame: as saved (fixed, or not linked yet) or as the
        cross-session loops corrected them (map: chain)."""
        if not self.linked or self.cross.map == "fixed":
            return self.map_poses.copy()
        est = self.estimate()
        T = se3_inverse(est.atPose3(ANCHOR).matrix())
        return np.stack([T @ est.atPose3(map_key(i)).matrix() for i in range(self.offset)])

    def _test_pairs(self, rec: LoopRecord) -> None:
        """Pairwise cycle test of a new cross-session loop against the earlier ones."""
        lid, cfg = rec.loop_id, self.config.outliers
        self._consistent[lid], self._inconsistent[lid] = set(), set()
        others = [r for r in self._cross_records[:-1]]
        if not others:
            return
        chain = self._chain
        pq = self._pos[rec.query_index]
        pos = np.array([self._pos[r.query_index] for r in others])
        am = np.array([r.match_index for r in others])
        dq = np.abs(chain.distance(pos) - chain.distance(pq))
        dm = np.abs(self._map_s[am] - self._map_s[rec.match_index])
        near = np.flatnonzero((dq <= cfg.pcm_max_leg_m) & (dm <= cfg.pcm_max_leg_m))
        if not near.size:
            return
        floor = np.diag([0.0] * 3 + [2 * self.cross.map_floor_m ** 2] * 3)
        M_a = self.map_poses[rec.match_index]
        O1 = se3_inverse(M_a)[None] @ self.map_poses[am[near]]
        S1 = np.stack([path_covariance(dm[k], abs(int(am[k]) - rec.match_index), cfg.drift)
                       + floor for k in near])
        O2, S2 = chain.relative(pos[near], np.full(near.size, pq))
        Zb = np.stack([others[k].T_match_query for k in near])
        Sb = np.stack([others[k].covariance for k in near])
        d2, cov = cycle_error(rec.T_match_query, rec.covariance, O1, S1, Zb, Sb, O2, S2)
        bound = chi2_bound(cfg.pcm_probability)
        sharp = np.linalg.eigvalsh(cov[:, 3:, 3:])[:, -1] <= cfg.pcm_support_sigma_m ** 2
        for k, value, informative in zip(near, d2, sharp, strict=True):
            if not informative:
                continue
            other = others[k].loop_id
            side = self._consistent if value <= bound else self._inconsistent
            side[lid].add(other)
            side[other].add(lid)

    def _regroup(self) -> None:
        """Accept the largest consistent clique (if big enough); queue the factor changes."""
        group = self._largest_group()
        for lid in sorted(self._group - group):
            self._take_out(lid)
        new = sorted(group - self._group)
        self._group = group
        if new and not self.linked:
            self._link(group)
        for lid in new:
            self._put_in(lid)
        self._cross_changed |= bool(new)
        n = len(group)
        for rec in self._cross_records:
            lid = rec.loop_id
            if lid in group:
                rec.status, rec.reason = "accepted", f"cross-session group of {n}"
            elif self._inconsistent[lid] & group:
                rec.status = "rejected"
                rec.reason = (f"cross-session: inconsistent with "
                              f"{len(self._inconsistent[lid] & group)} of the group of {n}")
            else:
                rec.status = "pending"
                rec.reason = (f"cross-session: {len(self._consistent[lid])} consistent "
                              f"partners, a group needs {self.cross.min_group}" if not n else
                              "cross-session: not consistent with the whole group yet")

    def _largest_group(self) -> set[int]:
        """The largest set of mutually compatible loops (no failed test between any two)
        in which every loop has a consistent partner, if it has `min_group` loops."""
        nodes = {r.loop_id for r in self._cross_records}
        while True:
            compatible = {i: (nodes - self._inconsistent[i]) - {i} for i in nodes}
            group = max_clique(sorted(nodes), compatible, self._group)
            alone = {i for i in group if not self._consistent[i] & group}
            if not alone:
                break
            nodes -= alone
        return group if len(group) >= self.cross.min_group else set()

    def _measurement(self, rec: LoopRecord) -> np.ndarray:
        """P_b = M_a Z: the map pose of the loop's new-session frame."""
        return self.map_poses[rec.match_index] @ rec.T_match_query

    def _link(self, group: set[int]) -> None:
        """First accepted group: the anchor from its best-measured loop. Its prior is only
        there so that iSAM2 stays well posed should the group later dissolve: sigmas of
        ANCHOR_PRIOR_SIGMAS (rad, m) carry no information next to a loop's. map: chain also
        brings in the map's poses (initialised through the anchor) and their factors."""
        best = min(group, key=lambda i: np.trace(self._cross_records[i].covariance))
        rec = self._cross_records[best]
        A = self._pose(rec.query_index) @ se3_inverse(self._measurement(rec))
        self._new_values.insert(ANCHOR, gtsam.Pose3(A))
        self._add(gtsam.PriorFactorPose3(ANCHOR, gtsam.Pose3(A),
                                         gtsam.noiseModel.Diagonal.Sigmas(ANCHOR_PRIOR_SIGMAS)))
        if self.cross.map == "chain":
            self._add_map_chain(A)
        self.linked = True
        log.info("sessions linked by %d cross-session loops", len(group))

    def _add_map_chain(self, A: np.ndarray) -> None:
        """The map's poses as variables: A M_i initially; the first tied to the map frame
        (through the anchor, with the graph's prior sigmas), the rest by the map's own graph
        (its odometry and loops, saved with it) or, for a map saved without one, by
        `chain_edges`."""
        M = self.map_poses
        for i, T in enumerate(M):
            self._new_values.insert(map_key(i), gtsam.Pose3(A @ T))
        sig = [self.config.prior_rot_sigma] * 3 + [self.config.prior_trans_sigma] * 3
        self._add(gtsam.BetweenFactorPose3(ANCHOR, map_key(0), gtsam.Pose3(M[0]),
                                           gtsam.noiseModel.Diagonal.Sigmas(np.array(sig))))
        for e in self.map_edges:
            self._add(e.factor(map_key(e.i), map_key(e.j)))

    def edges(self) -> list[GraphEdge]:
        """Both sessions' constraints in merged-map indices (map frame i, new frame offset +
        i): the map's edges, the new session's own, and the accepted cross-session loops."""
        cross = [GraphEdge(r.match_index, r.query_index, r.T_match_query, r.covariance,
                           "cross")
                 for r in (self._cross_records[i] for i in sorted(self._group))]
        return self.map_edges + super().edges() + cross

    def _add(self, factor) -> None:
        self._pending.append((factor, factor, None))

    def _put_in(self, lid: int) -> None:
        rec = self._cross_records[lid]
        noise = gtsam.noiseModel.Gaussian.Covariance(rec.covariance)
        if self.cross.map == "chain":
            factor = gtsam.BetweenFactorPose3(map_key(rec.match_index), rec.query_index,
                                              gtsam.Pose3(rec.T_match_query), noise)
        else:
            factor = gtsam.BetweenFactorPose3(ANCHOR, rec.query_index,
                                              gtsam.Pose3(self._measurement(rec)), noise)
        self._queued[lid] = len(self._pending)
        self._add(factor)

    def _take_out(self, lid: int) -> None:
        if lid in self._slot:
            self._remove.append(self._slot.pop(lid))
        elif lid in self._queued:  # not yet in iSAM2: drop it from the pending list
            k = self._queued.pop(lid)
            self._pending[k] = None  # type: ignore[call-overload]
        self._cross_changed = True

    # ----- iSAM2 bookkeeping ------------------------------------------------------------
    def _push(self, with_loops: bool) -> None:
        """As `PoseGraph._push`; records the slots of the cross-session factors it inserts."""
        if None in self._pending:
            keep = [k for k, item in enumerate(self._pending) if item is not None]
            where = {old: new for new, old in enumerate(keep)}
            self._pending = [self._pending[k] for k in keep]
            self._queued = {lid: where[k] for lid, k in self._queued.items()}
        first, queued = len(self._factors), dict(self._queued)
        had_pending = bool(self._pending)
        super()._push(with_loops)
        if had_pending and not self._pending:
            self._slot.update({lid: first + k for lid, k in queued.items()})
            self._queued = {}

    def update(self, force: bool = False) -> None:
        """As `PoseGraph.update`; after cross-session factors change, iterate to convergence
        (the first ones move the whole new chain onto the map)."""
        super().update(force)
        if self._cross_changed and not self._pending and not self._remove:
            self._cross_changed = False
            self._converge()
