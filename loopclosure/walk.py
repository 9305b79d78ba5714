"""The verification walk of one query: which candidates are matched, in which order, and
which is kept (detector.py's module docstring says why).

Every candidate's row sample is matched first (`screen_fraction`), then the candidates are
completed in order of sampled matches, ties in similarity order. Each must beat the best so
far (one more inlier, or a tie from a more similar rank) to be kept, so RANSAC runs only where
it can change the decision, and the kept candidate equals verifying every candidate (up to
screening's alpha). `early_stop_tau_factor` (off by default) stops at that many times tau.
"""

from __future__ import annotations

import time

import numpy as np

from loopclosure.config import DetectorConfig
from loopclosure.types import Candidate, LocalFeatures
from loopclosure.verification import (
    MIN_POINTS_F,
    Verification,
    distinct_of,
    sample_ratio_matches,
    verify,
)


def verification_walk(
    config: DetectorConfig,
    local: LocalFeatures,
    stored: list[tuple[int, float, LocalFeatures]],
    timings: dict[str, float],
    tau: int | None = None,
) -> tuple[list[Candidate], Candidate | None, Verification | None, np.ndarray | None]:
    """Verify the query's candidates, given as (frame index, similarity, local features) in
    similarity order: (candidates in that order, kept one or None, its Verification, its
    keypoints). tau: the query's own threshold (relative rule), default the config's floor.
    Adds the match and RANSAC milliseconds to `timings`."""
    cfg = config
    tau = cfg.inlier_floor() if tau is None else tau
    min_m = cfg.verification.ransac_min_matches or tau
    factor = cfg.verification.early_stop_tau_factor
    stop = None if factor is None else factor * tau
    frac = cfg.verification.screen_fraction
    screen = None if frac is None else (frac, cfg.verification.screen_alpha)
    t0 = time.perf_counter()
    distinct = None if cfg.matching.distinct_px is None else [
        distinct_of(features, cfg.matching) for _, _, features in stored]
    samples = [None] * len(stored) if screen is None else sample_ratio_matches(
        local.descriptors, [features.descriptors for _, _, features in stored],
        cfg.matching.ratio, frac, cfg.seed, cfg.matching.kernel, distinct)
    timings["match"] += (time.perf_counter() - t0) * 1e3
    prepared = [(rank, cand_index, similarity, features, sample) for rank, (
        (cand_index, similarity, features), sample) in enumerate(zip(stored, samples,
                                                                      strict=True))]
    # most sampled matches first, ties in similarity order: a strong candidate early raises
    # what the others need, so their samples screen them out
    prepared.sort(key=lambda p: (-(p[4].n_matches if p[4] is not None else 0), p[0]))
    candidates: list[Candidate | None] = [None] * len(stored)
    best, best_rank, best_ver, best_kp = None, len(stored), None, None
    for rank, cand_index, similarity, features, sample in prepared:
        if stop is not None and best is not None and best.n_inliers >= stop:
            candidates[rank] = Candidate(cand_index, similarity,
                                         status=f"not matched: early stop (>= {stop:g})")
            continue
        # to be kept it must beat the best so far, or tie it from a more similar rank
        need = max(min_m, MIN_POINTS_F if best is None
                   else best.n_inliers + int(rank > best_rank))
        ver = verify(local, features, cfg.matching, cfg.ransac, cfg.seed, min_matches=need,
                     screen=screen, sample=sample)
        timings["match"] += ver.match_ms
        timings["ransac"] += ver.ransac_ms
        status = f"ransac skipped: {ver.ransac_skipped}" if ver.ransac_skipped else "verified"
        cand = Candidate(cand_index, similarity, ver.n_matches, ver.n_inliers, status)
        candidates[rank] = cand
        if ver.F is not None and (best is None or cand.n_inliers > best.n_inliers
                                  or (cand.n_inliers == best.n_inliers and rank < best_rank)):
            best, best_rank, best_ver, best_kp = cand, rank, ver, features.keypoints
    return candidates, best, best_ver, best_kp
