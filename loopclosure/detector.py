"""LoopDetector: FILD++ Algorithm 1, one frame at a time.

Per query i: extract global + local features; release frames that left the non-search window
from the FIFO into HNSW; retrieve the top-n neighbours; ratio-test matching + RANSAC F per
candidate; the candidate with most inliers is "verified" when it has >= tau inliers; then the
temporal consistency check; finally push query i into the FIFO.

Temporal check (paper: the conditions must hold for beta consecutive camera measurements,
after Tsintotas et al. 2018): query i is accepted when it *and* the beta - 1 queries
processed just before it were all verified and each one's match lies within
`tolerance_frames` of the previous one's match. With beta = 2 the first query of a revisit is
therefore never reported; the second is. beta = 1 disables the check. The same rule is
`evaluation.temporal_scores`, so a PR sweep over tau reproduces the detector's decisions.
"""

from __future__ import annotations

import time
from collections import deque

import numpy as np

from loopclosure.config import DetectorConfig
from loopclosure.database import PlaceDatabase
from loopclosure.types import Candidate, LocalFeatures, LoopResult
from loopclosure.verification import Verification, verify

STAGES = ("global", "local", "add", "search", "match", "ransac", "total")


def _check_image(image: np.ndarray, index: int) -> np.ndarray:
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 2 or min(image.shape) < 8:
        raise ValueError(
            f"frame {index}: expected a grey uint8 H x W image, got {image.dtype} {image.shape}"
        )
    return image


class LoopDetector:
    """Incremental loop-closure detector over a stream of frames."""

    def __init__(self, config: DetectorConfig, fps: float, extractor=None):
        self.config = config
        self.fps = float(fps)
        if extractor is None:
            from loopclosure.features import build_extractor

            extractor = build_extractor(config.features)
        self.extractor = extractor
        self._db: PlaceDatabase | None = None
        self._history: deque[tuple[int, int]] = deque(maxlen=max(config.temporal.beta - 1, 1))

    @property
    def database(self) -> PlaceDatabase | None:
        return self._db

    def _database(self, dim: int, local_dim: int) -> PlaceDatabase:
        if self._db is None:
            self._db = PlaceDatabase(dim, self.config, self.fps, local_dim=local_dim)
        elif self._db.dim != dim:
            raise ValueError(f"global descriptor dim {dim} != database dim {self._db.dim}")
        return self._db

    def process(self, image: np.ndarray, index: int) -> LoopResult:
        """Run Algorithm 1 on one grey image with frame number `index`."""
        image = _check_image(image, index)
        t0 = time.perf_counter()
        global_desc = self.extractor.extract_global(image)
        t1 = time.perf_counter()
        local = self.extractor.extract_local(image)
        t2 = time.perf_counter()
        result = self.process_features(global_desc, local, index)
        result.timings_ms["global"] = (t1 - t0) * 1e3
        result.timings_ms["local"] = (t2 - t1) * 1e3
        result.timings_ms["total"] += (t2 - t0) * 1e3
        return result

    def process_features(
        self, global_desc: np.ndarray, local: LocalFeatures, index: int
    ) -> LoopResult:
        """Algorithm 1 from precomputed features (global (D,), local 40-d)."""
        t_start = time.perf_counter()
        global_desc = np.asarray(global_desc, np.float32).reshape(-1)
        db = self._database(global_desc.shape[0], int(np.shape(local.descriptors)[1]))
        timings = dict.fromkeys(STAGES, 0.0)

        t0 = time.perf_counter()
        db.release()
        t1 = time.perf_counter()
        hits = db.search(global_desc, self.config.n_neighbours)
        t2 = time.perf_counter()
        timings["add"], timings["search"] = (t1 - t0) * 1e3, (t2 - t1) * 1e3

        candidates, best, best_ver, best_local = [], None, None, None
        for cand_index, similarity in hits:
            t3 = time.perf_counter()
            stored = db.local(cand_index)
            timings["match"] += (time.perf_counter() - t3) * 1e3
            ver = verify(local, stored, self.config.matching, self.config.ransac, self.config.seed)
            timings["match"] += ver.match_ms
            timings["ransac"] += ver.ransac_ms
            cand = Candidate(cand_index, similarity, ver.n_matches, ver.n_inliers)
            candidates.append(cand)
            if ver.F is not None and (best is None or cand.n_inliers > best.n_inliers):
                best, best_ver, best_local = cand, ver, stored

        result = self._decide(index, hits, candidates, best, best_ver, best_local, local)
        db.push(index, global_desc, local)
        timings["total"] = (time.perf_counter() - t_start) * 1e3
        result.timings_ms = timings
        return result

    def _decide(self, index, hits, candidates, best, ver, match_local, local) -> LoopResult:
        """Verification threshold and temporal consistency; fills the LoopResult."""
        tau = self.config.min_inliers
        beta, tol = self.config.temporal.beta, self.config.temporal.tolerance_frames
        result = LoopResult(query_index=int(index), accepted=False, candidates=candidates)
        verified = best is not None and best.n_inliers >= tau
        chain = list(self._history)[-(beta - 1):] if beta > 1 else []
        self._history.append((int(index), best.index if verified else -1))
        if best is None:
            result.reason = (
                "no candidates (non-search window: database empty)"
                if not hits
                else "geometric verification failed for all candidates"
            )
            return result
        result.match_index, result.similarity = best.index, best.similarity
        result.n_inliers = best.n_inliers
        self._fill_geometry(result, ver, match_local, local)
        if not verified:
            result.reason = f"too few inliers ({best.n_inliers} < tau={tau})"
            return result
        if len(chain) < beta - 1 or any(m < 0 for _, m in chain):
            result.reason = f"temporal check pending (needs {beta} consecutive verified queries)"
            return result
        matches = [m for _, m in chain] + [best.index]
        if np.any(np.abs(np.diff(matches)) > tol):
            result.reason = f"temporally inconsistent (matches {matches}, tolerance {tol})"
            return result
        result.accepted = True
        result.reason = "accepted"
        return result

    @staticmethod
    def _fill_geometry(result: LoopResult, ver: Verification, match: LocalFeatures, query):
        pairs = ver.matches[ver.inliers]
        result.query_keypoints = np.asarray(query.keypoints, np.float32)[pairs[:, 0]]
        result.match_keypoints = np.asarray(match.keypoints, np.float32)[pairs[:, 1]]
        result.F = None if ver.F is None else np.asarray(ver.F, np.float64)
