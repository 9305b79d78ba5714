"""Whether a verified candidate is a loop: a rule that transfers across cameras and scenes.

A fixed inlier count (the paper's tau) means different things at 160x120 and at 1241x376,
with 40 or 400 ratio-test matches. The a-contrario rule asks instead how likely the inliers
are by chance (Moisan & Stival 2004, ORSA; Rabin et al. 2010 for F):

    NFA = 3 (n - 7) C(n, k) C(k, 7) alpha^(k - 7),   alpha = 2 t D / A

n ratio-test matches, k of them inside the RANSAC threshold t (px) of their epipolar line,
D and A the query image's diagonal and area (alpha: the chance that a random point lies in a
band of width 2t across the image), 3 (n - 7) C(n, k) C(k, 7) the number of models and inlier
sets RANSAC could have picked. A candidate is accepted when log10 NFA <= `max_log10_nfa`
(0: at most one such coincidence expected among all tests, the a-contrario convention).
"""

from __future__ import annotations

from math import lgamma, log, sqrt

MIN_SAMPLE = 7  # points of the F sample


def _log_binom(n: int, k: int) -> float:
    return lgamma(n + 1) - lgamma(k + 1) - lgamma(n - k + 1)


def epipolar_alpha(width: int, height: int, threshold_px: float) -> float:
    """Chance that a uniformly random point lies within threshold_px of a line across the
    image (capped at 1)."""
    if width <= 0 or height <= 0 or threshold_px <= 0:
        raise ValueError(f"epipolar_alpha: need a positive image size and threshold, got "
                         f"{width}x{height}, {threshold_px} px")
    return min(1.0, 2.0 * threshold_px * sqrt(width**2 + height**2) / (width * height))


def log10_nfa(n_matches: int, n_inliers: int, width: int, height: int,
              threshold_px: float) -> float:
    """log10 of the number of false alarms of k inliers among n matches (ORSA, F model);
    +inf when there are too few inliers to fit F at all."""
    n, k = int(n_matches), int(n_inliers)
    if k > n:
        raise ValueError(f"log10_nfa: {k} inliers > {n} matches")
    if k <= MIN_SAMPLE:
        return float("inf")
    alpha = epipolar_alpha(width, height, threshold_px)
    ln = (log(3.0 * (n - MIN_SAMPLE)) + _log_binom(n, k) + _log_binom(k, MIN_SAMPLE)
          + (k - MIN_SAMPLE) * log(alpha))
    return ln / log(10.0) if alpha < 1.0 else float("inf")


def significance(n_matches: int, n_inliers: int, width: int, height: int,
                 threshold_px: float) -> float:
    """-log10 NFA: larger is more significant (a score for PR sweeps)."""
    return -log10_nfa(n_matches, n_inliers, width, height, threshold_px)

