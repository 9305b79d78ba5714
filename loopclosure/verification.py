"""Image-to-image matching and geometric verification (FILD++ "Image-to-Image Matching" and
"Geometrical Verification"): brute-force k = 2 nearest neighbours on the 40-d local
descriptors with Lowe's ratio test, then a RANSAC fundamental matrix.

Convention: F maps match points to epipolar lines in the query, x_query^T F x_match = 0
(OpenCV's findFundamentalMat(p1, p2) satisfies p2^T F p1 = 0, so p1 = match, p2 = query).

The matcher is a similarity product plus two row passes (argmax, max). `kernel` "float32"
(default) is the float32 product (`match_product.py`: ONNX Runtime's Gemm); "int8"
(`match_int8.py`) ONNX Runtime's exact int8 product with a per-row rounding bound,
re-checking in float32 the rows whose ratio test the rounding could flip, so both give the
same pairs (benchmarks/match_kernels.py, match_screen.py and loop_detection.py time them;
docs/RESULTS.md says which is faster where). Time is also saved by matching fewer candidates
(detector.py) and by screening each candidate on a sample of the query's rows first
(`screened_ratio_match`).

Screening: the ratio test of a query row depends only on that row's similarities, so the
matches of a random subset of rows are exactly the full result's matches on those rows. A
candidate is only worth the remaining rows if it can have >= `need` matches (fewer cannot
give the inliers that would change the decision). If it had `need` matches, the count falling
in a uniformly random sample of n of the N rows is hypergeometric (N, need, n), so rejecting
when the sample holds fewer than its alpha quantile drops such a candidate with probability
<= alpha, whatever the data. The sample is a fixed seeded permutation (deterministic runs).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from functools import lru_cache

import cv2
import numpy as np

from loopclosure.config import MatchingConfig, RansacConfig
from loopclosure.match_int8 import resolve_kernel, top2_pairs_int8, top2_pairs_int8_many
from loopclosure.match_product import similarities
from loopclosure.second_neighbour import distinct_second
from loopclosure.types import LocalFeatures

log = logging.getLogger(__name__)

MIN_POINTS_F = 8
DEGENERATE_SPREAD_PX = 2.0  # inliers whose minor-axis spread (std, px) is below this: no F

_METHODS = {
    "FM_RANSAC": cv2.FM_RANSAC,
    "FM_LMEDS": cv2.FM_LMEDS,
    "USAC_DEFAULT": cv2.USAC_DEFAULT,
    "USAC_MAGSAC": cv2.USAC_MAGSAC,
    "USAC_ACCURATE": cv2.USAC_ACCURATE,
}


@dataclass
class Verification:
    """Matches between a query and one candidate and what RANSAC made of them.

    matches: (M, 2) int64 (query feature, match feature) indices after the ratio test (of
    the sampled rows only when screening stopped the pair).
    inliers: (M,) bool RANSAC inlier mask over `matches`; F: 3x3 (match -> query) or None.
    ransac_skipped: why RANSAC did not run ("" when it ran, or when M < 8).
    """

    matches: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))
    inliers: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    F: np.ndarray | None = None
    match_ms: float = 0.0
    ransac_ms: float = 0.0
    ransac_skipped: str = ""

    @property
    def n_matches(self) -> int:
        return int(self.matches.shape[0])

    @property
    def n_inliers(self) -> int:
        return int(self.inliers.sum())


def _check_pair(desc_q: np.ndarray, desc_m: np.ndarray) -> None:
    if desc_q.ndim != 2 or desc_m.ndim != 2 or desc_q.shape[1] != desc_m.shape[1]:
        raise ValueError(f"descriptor shapes do not match: {desc_q.shape} vs {desc_m.shape}")


def _ratio_pass(s1: np.ndarray, s2: np.ndarray, ratio: float) -> np.ndarray:
    """d1 < ratio * d2 with d = sqrt(2 - 2 s) (unit descriptors)."""
    d1 = np.sqrt(np.maximum(2.0 - 2.0 * s1, 0.0))
    d2 = np.sqrt(np.maximum(2.0 - 2.0 * s2, 0.0))
    return d1 < ratio * d2


def _top2_pairs(sim: np.ndarray, ratio: float, mutual: bool,
                distinct: Distinct | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Rows passing the ratio test on a similarity matrix and their nearest columns
    (`distinct`: the second neighbour outside a radius of the first, second_neighbour.py)."""
    rows = np.arange(sim.shape[0])
    best = np.argmax(sim, axis=1)
    s1 = sim[rows, best].copy()
    sim[rows, best] = -np.inf
    second = np.argmax(sim, axis=1)  # the value at the argmax: cheaper than a max pass here
    s2 = sim[rows, second]
    keep = _ratio_pass(s1, s2, ratio)
    if distinct is not None:
        s2 = distinct_second(sim, best, second, s2, ~keep, distinct.keypoints, distinct.radius)
        keep |= _ratio_pass(s1, s2, ratio)
    if mutual:
        sim[rows, best] = s1
        keep &= np.argmax(sim, axis=0)[best] == rows
    return rows[keep], best[keep]


@dataclass(frozen=True)
class Distinct:
    """The stored image's keypoints (N, 2) px and the radius (px) around the first neighbour
    inside which no second neighbour is taken (second_neighbour.py)."""

    keypoints: np.ndarray
    radius: float


def distinct_of(match: LocalFeatures, matching: MatchingConfig) -> Distinct | None:
    """The `Distinct` of a stored frame under `matching.distinct_px` (None: off)."""
    if matching.distinct_px is None:
        return None
    return Distinct(np.asarray(match.keypoints, np.float64).reshape(-1, 2),
                    float(matching.distinct_px))


def _float_top2(sim: np.ndarray, ratio: float) -> tuple[np.ndarray, np.ndarray]:
    return _top2_pairs(sim, ratio, mutual=False)


def _nn_pairs(desc_q: np.ndarray, desc_m: np.ndarray, ratio: float, mutual: bool,
              kernel: str, rows: np.ndarray | None = None,
              distinct: Distinct | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(query rows, columns) of `_top2_pairs(desc_q[rows] @ desc_m.T)` (rows None: all; row
    indices into desc_q) through the named kernel: the same pairs with each. The mutual check
    needs every column's argmax and the distinct second neighbour the plain second's column,
    so both always take the float32 product."""
    if not mutual and distinct is None and resolve_kernel(kernel) == "int8":
        return top2_pairs_int8(desc_q, desc_m, ratio, _float_top2, rows)
    if rows is None:
        return _top2_pairs(similarities(desc_q, desc_m), ratio, mutual, distinct)
    q, best = _top2_pairs(similarities(desc_q[rows], desc_m), ratio, mutual, distinct)
    return rows[q], best


def ratio_match(
    desc_q: np.ndarray, desc_m: np.ndarray, ratio: float = 0.7, mutual: bool = False,
    kernel: str = "float32", distinct: Distinct | None = None,
) -> np.ndarray:
    """(M, 2) index pairs whose nearest neighbour passes d1 < ratio * d2 (L2 distances).

    Descriptors are L2-normalised, so d^2 = 2 - 2 s with s the dot product. kernel: the
    similarity product ("float32", "int8"; the module doc): the same pairs with each.
    distinct: d2 of the nearest stored feature outside its radius of the first
    (second_neighbour.py; the stored features' keypoints).
    """
    desc_q = np.asarray(desc_q, np.float32)
    desc_m = np.asarray(desc_m, np.float32)
    _check_pair(desc_q, desc_m)
    if desc_q.shape[0] == 0 or desc_m.shape[0] < 2:
        return np.zeros((0, 2), np.int64)
    q, best = _nn_pairs(desc_q, desc_m, ratio, mutual, kernel, distinct=distinct)
    return np.stack([q, best], axis=1).astype(np.int64)


@lru_cache(maxsize=64)
def screen_rows(n_rows: int, fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(sampled rows, remaining rows), both sorted: a seeded uniform subset of the rows."""
    n_sample = max(1, min(n_rows, math.ceil(fraction * n_rows)))
    perm = np.random.default_rng(seed).permutation(n_rows)
    return np.sort(perm[:n_sample]), np.sort(perm[n_sample:])


@lru_cache(maxsize=4096)
def min_sample_passes(n_rows: int, n_sample: int, need: int, alpha: float) -> int:
    """Smallest count c with P(X < c) <= alpha, X ~ Hypergeometric(n_rows, need, n_sample).

    A sample holding fewer than c matches rejects the candidate (module doc); 0 never rejects.
    """
    need = min(int(need), n_rows)
    total = math.comb(n_rows, n_sample)
    cdf, c = 0.0, 0
    while c <= min(need, n_sample):
        cdf += math.comb(need, c) * math.comb(n_rows - need, n_sample - c) / total
        if cdf > alpha:
            return c
        c += 1
    return c


@dataclass(frozen=True)
class RowSample:
    """The ratio-test matches of a seeded sample of the query's rows against one candidate:
    `query_rows[k]` matches `match_cols[k]`; `rows` / `rest` are the sampled / other rows."""

    rows: np.ndarray
    rest: np.ndarray
    query_rows: np.ndarray
    match_cols: np.ndarray

    @property
    def n_matches(self) -> int:
        return len(self.query_rows)


def sample_ratio_match(desc_q: np.ndarray, desc_m: np.ndarray, ratio: float, fraction: float,
                       seed: int = 0, kernel: str = "float32",
                       distinct: Distinct | None = None) -> RowSample | None:
    """The ratio-test matches of the `screen_rows` sample; None where screening cannot apply
    (no query rows, fewer than 2 stored features, or a sample of every row)."""
    desc_q = np.asarray(desc_q, np.float32)
    desc_m = np.asarray(desc_m, np.float32)
    _check_pair(desc_q, desc_m)
    if desc_q.shape[0] == 0 or desc_m.shape[0] < 2:
        return None
    rows, rest = screen_rows(desc_q.shape[0], float(fraction), int(seed))
    if len(rest) == 0:
        return None
    q_s, best_s = _nn_pairs(desc_q, desc_m, ratio, False, kernel, rows, distinct)
    return RowSample(rows, rest, q_s, best_s)


def sample_ratio_matches(desc_q: np.ndarray, stored: list[np.ndarray], ratio: float,
                         fraction: float, seed: int = 0, kernel: str = "float32",
                         distinct: list[Distinct] | None = None) -> list[RowSample | None]:
    """`sample_ratio_match` against each stored array (a query's candidates), the int8
    kernel's products in one call: the same samples as one call per candidate. distinct:
    one per stored array (float32 product)."""
    if distinct is not None:
        return [sample_ratio_match(desc_q, m, ratio, fraction, seed, kernel, d)
                for m, d in zip(stored, distinct, strict=True)]
    if resolve_kernel(kernel) != "int8" or len(stored) < 2 or len(desc_q) == 0:
        return [sample_ratio_match(desc_q, m, ratio, fraction, seed, kernel) for m in stored]
    desc_q = np.asarray(desc_q, np.float32)
    stored = [np.asarray(m, np.float32) for m in stored]
    for m in stored:
        _check_pair(desc_q, m)
    rows, rest = screen_rows(desc_q.shape[0], float(fraction), int(seed))
    if len(rest) == 0:
        return [None] * len(stored)
    pairs = top2_pairs_int8_many(desc_q, stored, ratio, _float_top2, rows)
    return [None if m.shape[0] < 2 else RowSample(rows, rest, q_s, best_s)
            for m, (q_s, best_s) in zip(stored, pairs, strict=True)]


def complete_ratio_match(desc_q: np.ndarray, desc_m: np.ndarray, ratio: float, mutual: bool,
                         need: int, alpha: float, sample: RowSample, kernel: str = "float32",
                         distinct: Distinct | None = None) -> tuple[np.ndarray, str]:
    """Finish a sampled match: (the sample's pairs, why) when it holds fewer than the floor
    `need` sets, else the pairs of `ratio_match` exactly (same rows, same order) and ""."""
    n = desc_q.shape[0]
    floor = min_sample_passes(n, len(sample.rows), need, float(alpha))
    if sample.n_matches < floor:
        pairs = np.stack([sample.query_rows, sample.match_cols], axis=1).astype(np.int64)
        return pairs, (f"screened: {sample.n_matches} of {len(sample.rows)} sampled rows match "
                       f"(< {floor} for {need} matches)")
    if mutual:  # the column check needs every row: the full product
        return ratio_match(desc_q, desc_m, ratio, True, kernel, distinct), ""
    desc_q = np.asarray(desc_q, np.float32)
    desc_m = np.asarray(desc_m, np.float32)
    q_r, best_r = _nn_pairs(desc_q, desc_m, ratio, False, kernel, sample.rest, distinct)
    q_all = np.concatenate([sample.query_rows, q_r])
    b_all = np.concatenate([sample.match_cols, best_r])
    order = np.argsort(q_all, kind="stable")
    return np.stack([q_all[order], b_all[order]], axis=1).astype(np.int64), ""


def screened_ratio_match(
    desc_q: np.ndarray, desc_m: np.ndarray, ratio: float, mutual: bool, need: int,
    fraction: float, alpha: float, seed: int = 0, kernel: str = "float32",
    distinct: Distinct | None = None,
) -> tuple[np.ndarray, str]:
    """`ratio_match`, unless a row sample shows the pair cannot reach `need` matches.

    Returns (pairs, why screened out or ""). Screened out: the sample's pairs only. Otherwise
    the pairs equal `ratio_match`'s exactly (same rows, same order).
    """
    sample = sample_ratio_match(desc_q, desc_m, ratio, fraction, seed, kernel, distinct)
    if sample is None:
        return ratio_match(desc_q, desc_m, ratio, mutual, kernel, distinct), ""
    return complete_ratio_match(desc_q, desc_m, ratio, mutual, need, alpha, sample, kernel,
                                distinct)


# ------------------------------------------------------------------------- RANSAC


def estimate_fundamental(
    pts_query: np.ndarray, pts_match: np.ndarray, config: RansacConfig, seed: int = 0
) -> tuple[np.ndarray | None, np.ndarray]:
    """RANSAC F with x_query^T F x_match = 0; returns (F or None, inlier mask)."""
    pts_query = np.asarray(pts_query, np.float64).reshape(-1, 2)
    pts_match = np.asarray(pts_match, np.float64).reshape(-1, 2)
    n = pts_query.shape[0]
    if pts_match.shape[0] != n:
        raise ValueError(f"point counts differ: {n} vs {pts_match.shape[0]}")
    if n < MIN_POINTS_F:
        return None, np.zeros(n, bool)
    cv2.setRNGSeed(int(seed))
    try:
        F, mask = cv2.findFundamentalMat(
            pts_match,
            pts_query,
            method=_METHODS[config.method],
            ransacReprojThreshold=config.threshold_px,
            confidence=config.confidence,
            maxIters=config.max_iters,
        )
    except cv2.error as exc:  # USAC asserts on degenerate samples: no model, not a crash
        log.debug("findFundamentalMat failed on %d points: %s", n, exc)
        return None, np.zeros(n, bool)
    if F is None or F.shape != (3, 3) or mask is None:
        return None, np.zeros(n, bool)
    mask = mask.reshape(-1).astype(bool)
    if _degenerate(pts_query[mask]) or _degenerate(pts_match[mask]):
        return None, np.zeros(n, bool)
    return F, mask


def _degenerate(pts: np.ndarray, min_spread_px: float = DEGENERATE_SPREAD_PX) -> bool:
    """Inliers (nearly) on one line or point leave F undetermined: reject such models."""
    if len(pts) < MIN_POINTS_F:
        return True
    centred = pts - pts.mean(axis=0)
    minor = np.linalg.svd(centred, compute_uv=False)[-1] / np.sqrt(len(pts))
    return bool(minor < min_spread_px)


def _geometry(pairs, kp_q, kp_m, ransac, seed, t0, t1, min_matches,
              screened: str = "") -> Verification:
    """RANSAC on the matched keypoints unless screening stopped the pair (`screened`: why) or
    fewer than `min_matches` pairs exist."""
    if screened or len(pairs) < max(min_matches, MIN_POINTS_F):
        skipped = screened or (f"{len(pairs)} matches < {min_matches}"
                               if len(pairs) >= MIN_POINTS_F else "")
        ver = Verification(pairs, np.zeros(len(pairs), bool), None, (t1 - t0) * 1e3, 0.0)
        ver.ransac_skipped = skipped
        return ver
    F, mask = estimate_fundamental(kp_q[pairs[:, 0]], kp_m[pairs[:, 1]], ransac, seed)
    return Verification(pairs, mask, F, (t1 - t0) * 1e3, (time.perf_counter() - t1) * 1e3)


def verify(
    query: LocalFeatures,
    match: LocalFeatures,
    matching: MatchingConfig,
    ransac: RansacConfig,
    seed: int = 0,
    min_matches: int = MIN_POINTS_F,
    screen: tuple[float, float] | None = None,
    sample: RowSample | None = None,
) -> Verification:
    """Ratio-test matching then RANSAC F between a query and one candidate.

    RANSAC runs only with >= max(min_matches, 8) matches (the detector's pre-checks).
    screen = (row fraction, alpha): first match a row sample and stop there when it shows
    fewer than min_matches matches are likely (`screened_ratio_match`; then no RANSAC);
    `sample`: that row sample, already matched (`sample_ratio_match`, same fraction).
    """
    t0 = time.perf_counter()
    distinct = distinct_of(match, matching)
    if sample is not None and screen is not None:  # below 8 matches nothing is screened:
        need = min_matches if min_matches > MIN_POINTS_F else 0  # need 0 sets floor 0
        pairs, why = complete_ratio_match(query.descriptors, match.descriptors, matching.ratio,
                                          matching.mutual, need, screen[1], sample,
                                          matching.kernel, distinct)
    elif screen is None or min_matches <= MIN_POINTS_F:
        pairs, why = ratio_match(query.descriptors, match.descriptors, matching.ratio,
                                 matching.mutual, matching.kernel, distinct), ""
    else:
        pairs, why = screened_ratio_match(query.descriptors, match.descriptors, matching.ratio,
                                          matching.mutual, min_matches, screen[0], screen[1],
                                          seed, matching.kernel, distinct)
    t1 = time.perf_counter()
    return _geometry(pairs, query.keypoints, match.keypoints, ransac, seed, t0, t1, min_matches,
                     screened=why)


def sampson_errors(F: np.ndarray, pts_query: np.ndarray, pts_match: np.ndarray) -> np.ndarray:
    """First-order epipolar (Sampson) distance in pixels of x_query^T F x_match = 0."""
    xq = np.hstack([pts_query, np.ones((len(pts_query), 1))])
    xm = np.hstack([pts_match, np.ones((len(pts_match), 1))])
    Fx = xm @ F.T
    Ftx = xq @ F
    num = np.sum(xq * Fx, axis=1)
    den = Fx[:, 0] ** 2 + Fx[:, 1] ** 2 + Ftx[:, 0] ** 2 + Ftx[:, 1] ** 2
    return np.abs(num) / np.sqrt(np.maximum(den, 1e-300))
