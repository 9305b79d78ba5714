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
    """One retrieved neighbour and what verification made of it."""

    index: int
    similarity: float
    n_matches: int = 0
    n_inliers: int = 0


@dataclass
class LoopResult:
    """The detector's answer for one query frame.

    accepted: a verified, temporally consistent loop (query_index -> match_index).
    When not accepted, `reason` says why (in non-search window, no candidates, too few
    inliers, temporal check pending, ...), and match_index is the best candidate, if any.
    query_keypoints / match_keypoints: (M, 2) float32 RANSAC inlier pairs in original
    pixels of the query and match images. F: 3x3 fundamental matrix (match -> query) or None.
    timings_ms: per stage (global, local, add, search, match, ransac, total).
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
