"""The detector's per-query decision: the acceptance rule (acceptance.py) and the temporal check.

Pure: given the config, the recent query history and one query's verified candidates, it
returns the LoopResult and the history entry the caller appends when the query commits.
Temporal check (paper, after Tsintotas et al. 2018): a query is accepted when it and the
beta - 1 queries just before it were all verified and each match lies within
`tolerance_frames` of the previous one's; `temporal=False` (query-only calls) skips it.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from loopclosure.acceptance import keypoint_extent, log10_nfa, pair_inlier_cells
from loopclosure.config import DetectorConfig
from loopclosure.types import Candidate, LoopResult
from loopclosure.verification import Verification


def image_extent(local) -> tuple[int, int]:
    """(W, H) covered by a feature set's keypoints: the image size when it is not known
    (smaller than the image, so the nfa rule is then stricter, never looser)."""
    return keypoint_extent(local.keypoints)


def relative_tau(config: DetectorConfig, reference_inliers: int | None) -> int:
    """The relative rule's tau for one query: max(floor, min(tau, alpha x k_ref)); tau
    itself without a reference."""
    if reference_inliers is None:
        return config.min_inliers
    acc = config.acceptance
    scaled = int(np.ceil(acc.relative_alpha * reference_inliers))
    return max(acc.min_inliers, min(config.min_inliers, scaled))


def acceptance_test(config: DetectorConfig, best: Candidate, image_size,
                    tau: int | None = None, cells: int = 0) -> tuple[bool, str]:
    """(accepted, why not) of the best verified candidate under the configured rule; tau:
    this query's threshold for the inliers / relative rules (default min_inliers); cells:
    its inliers' grid cells (`pair_inlier_cells`), the coverage rule's score."""
    acc = config.acceptance
    if acc.rule in ("inliers", "relative"):
        tau = config.min_inliers if tau is None else tau
        return best.n_inliers >= tau, f"too few inliers ({best.n_inliers} < tau={tau})"
    if best.n_inliers < acc.min_inliers:
        return False, f"too few inliers ({best.n_inliers} < {acc.min_inliers})"
    if acc.rule == "coverage":
        g = acc.coverage_grid
        return cells >= acc.min_cells, (f"inliers in too few cells ({cells} of {g}x{g} < "
                                        f"{acc.min_cells})")
    w, h = image_size
    nfa = log10_nfa(best.n_matches, best.n_inliers, w, h, config.ransac.threshold_px)
    return nfa <= acc.max_log10_nfa, (f"not significant ({best.n_inliers} inliers of "
                                      f"{best.n_matches} matches: log10 NFA {nfa:.1f} > "
                                      f"{acc.max_log10_nfa:g})")


def rule_score(config: DetectorConfig, n_inliers, n_inlier_cells) -> np.ndarray:
    """What the configured rule thresholds, per query, for PR sweeps: the inlier grid cells
    (coverage rule; 0 under its inlier floor), else the inlier count (inliers rule; the
    relative and nfa rules are swept over it too)."""
    n = np.asarray(n_inliers, np.float64)
    if config.acceptance.rule != "coverage":
        return n
    cells = np.asarray(n_inlier_cells, np.float64)
    return np.where(n >= config.acceptance.min_inliers, cells, 0.0)


def rule_threshold(config: DetectorConfig) -> float:
    """The threshold on `rule_score` at which a sweep reproduces the detector (coverage:
    min_cells; inliers: tau)."""
    if config.acceptance.rule == "coverage":
        return float(config.acceptance.min_cells)
    return float(config.min_inliers)


def decide(config: DetectorConfig, history: list[tuple[int, int]], index, hits, candidates,
           best, ver, match_kp, local, temporal: bool = True, image_size=None,
           tau: int | None = None, rank: Callable[[int], int] | None = None,
           ) -> tuple[LoopResult, tuple[int, int]]:
    """(LoopResult, (index, match or -1)) of one query; image_size (W, H) of the query image
    for the nfa rule (default: its keypoints' extent); tau: the query's own threshold (the
    relative rule), default the configured one; rank: a frame id's position among the map's
    frames (`PlaceDatabase.rank`), which the temporal tolerance counts (default: the id)."""
    rank = rank or int
    tau = config.inlier_floor() if tau is None else tau
    beta = config.temporal.beta if temporal else 1
    tol = config.temporal.tolerance_frames
    result = LoopResult(query_index=int(index), accepted=False, candidates=candidates)
    why_not = ""
    verified = False
    cells = 0
    if best is not None:  # once per query, for the kept candidate only
        cells = pair_inlier_cells(ver.matches[ver.inliers], local.keypoints, match_kp,
                                  config.acceptance.coverage_grid)
        verified, why_not = acceptance_test(config, best, image_size or image_extent(local),
                                            tau, cells)
    entry = (int(index), best.index if verified else -1)
    chain = history[-(beta - 1):] if beta > 1 else []
    if best is None:
        if not hits:
            result.reason = "no candidates (non-search window: database empty)"
        elif any(c.status.startswith("ransac skipped") for c in candidates):
            need = config.verification.ransac_min_matches or tau
            most = max(c.n_matches for c in candidates)
            screened = sum("screened" in c.status for c in candidates)
            note = f"; {screened} stopped on a row sample" if screened else ""
            result.reason = f"too few matches for RANSAC (at most {most} < {need}{note})"
        else:
            result.reason = "geometric verification failed for all candidates"
        return result, entry
    result.match_index, result.similarity = best.index, best.similarity
    result.n_inliers = best.n_inliers
    result.n_inlier_cells = cells
    result.match_rank = rank(best.index)
    _fill_geometry(result, ver, match_kp, local)
    if not verified:
        result.reason = why_not
        return result, entry
    if len(chain) < beta - 1 or any(m < 0 for _, m in chain):
        result.reason = f"temporal check pending (needs {beta} consecutive verified queries)"
        return result, entry
    matches = [m for _, m in chain] + [best.index]
    if np.any(np.abs(np.diff([rank(m) for m in matches])) > tol):
        result.reason = f"temporally inconsistent (matches {matches}, tolerance {tol})"
        return result, entry
    result.accepted = True
    result.reason = "accepted" if temporal else "verified (query only: no temporal check)"
    return result, entry


def _fill_geometry(result: LoopResult, ver: Verification, match_kp: np.ndarray, query) -> None:
    pairs = ver.matches[ver.inliers]
    result.query_keypoints = np.asarray(query.keypoints, np.float32)[pairs[:, 0]]
    result.match_keypoints = np.asarray(match_kp, np.float32)[pairs[:, 1]]
    result.F = None if ver.F is None else np.asarray(ver.F, np.float64)
