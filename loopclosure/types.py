"""Results of the loop-closure detector (plain arrays)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class LocalFeatures:
    """Local features of one image, keypoints in original-image pixels (x, y).

    descriptors: (N, D) float32, L2-normalised; scores: (N,) attention / detector scores.
    """

    keypoints: np.ndarray
    descriptors: np.ndarray
    scores: np.ndarray

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])


@dataclass
class Candidate:
    """One retrieved neighbour and what verification made of it.

    status: "verified" (matched, RANSAC run or fewer than 8 matches), "ransac skipped: ..."
    (too few matches to reach tau or to beat a better candidate, or "screened: ..." when a
    row sample showed that: n_inliers is then 0 and not computed, and a screened candidate's
    n_matches counts the sampled rows only) or "not matched: ..." (after an early stop, or
    below the lazy similarity floor).
    """

    index: int
    similarity: float
    n_matches: int = 0
    n_inliers: int = 0
    status: str = "verified"


@dataclass
class LoopResult:
    """The detector's answer for one query frame.

    accepted: a verified, temporally consistent loop (query_index -> match_index).
    When not accepted, `reason` says why (in non-search window, no candidates, too few
    inliers, temporal check pending, ...), and match_index is the best candidate, if any.
    query_keypoints / match_keypoints: (M, 2) float32 RANSAC inlier pairs in original
    pixels of the query and match images. F: 3x3 fundamental matrix (match -> query) or None.
    timings_ms: per stage (global, local, deferred, add, search, match, ransac, total);
    `deferred` is the local passes of stored frames run during this query (lazy mode).
    local_computed: the query's own local pass ran now (False when deferred, lazy mode);
    deferred: stored frames whose local features were computed during this query;
    z_max: the largest normalised global similarity of the candidates (lazy mode), or None;
    reference_inliers / tau: the relative acceptance rule's same-place reference and the
    threshold the query was held to (None under the other rules);
    n_inlier_cells: grid cells holding one of the match's inliers, the smaller count of the
    two images (the coverage rule's score, loopclosure/acceptance.py; 0 without a match);
    match_rank: the match's position among the map's frames in id order when it was decided
    (what the temporal tolerance counts: keyframe ids need not be consecutive), or None.
    """

    query_index: int
    accepted: bool
    match_index: int | None = None
    similarity: float = 0.0
    n_inliers: int = 0
    query_keypoints: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float32))
    match_keypoints: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float32))
    F: np.ndarray | None = None
    candidates: list[Candidate] = field(default_factory=list)
    reason: str = ""
    timings_ms: dict[str, float] = field(default_factory=dict)
    local_computed: bool = True
    deferred: list[int] = field(default_factory=list)
    z_max: float | None = None
    reference_inliers: int | None = None
    tau: int | None = None
    n_inlier_cells: int = 0
    match_rank: int | None = None


@dataclass
class LocalPassCounts:
    """Local passes of a detector run (lazy mode saves those of frames never needed).

    frames: frames processed; at_query: passes run at the frame's own query; deferred: run
    when a stored frame first became a candidate; evicted: run because the frame's cached
    image had to leave the bounded image cache; pending: frames still without local features.
    """

    frames: int = 0
    at_query: int = 0
    deferred: int = 0
    evicted: int = 0
    pending: int = 0

    @property
    def passes(self) -> int:
        return self.at_query + self.deferred + self.evicted

    @property
    def saved_fraction(self) -> float:
        return 1.0 - self.passes / self.frames if self.frames else 0.0
