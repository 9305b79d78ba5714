"""The ratio test's second neighbour outside a radius of the first (matching.distinct_px),
against a full sort of every row's distances."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from loopclosure.config import DetectorConfig, MatchingConfig, RansacConfig
from loopclosure.types import LocalFeatures
from loopclosure.verification import (
    Distinct,
    complete_ratio_match,
    ratio_match,
    sample_ratio_match,
    sample_ratio_matches,
    screened_ratio_match,
    verify,
)
from loopclosure.walk import verification_walk

STEP = 16 / 1.4  # px between grid features at the default local scale
RADIUS = 1.5 * STEP


def _grid_features(seed: int, g: int = 24, n_query: int = 400):
    """Stored features on a g x g grid whose descriptors blend with their 4 neighbours' (as a
    CNN's overlapping receptive fields do), one exact repeat of cell 0 far away, and queries
    that are noisy copies of stored cells."""
    rng = np.random.default_rng(seed)
    xs, ys = np.meshgrid(np.arange(g), np.arange(g))
    kp = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64) * STEP
    base = rng.normal(size=(g + 2, g + 2, 40))
    d = base[1:-1, 1:-1] + 0.8 * (base[:-2, 1:-1] + base[2:, 1:-1] + base[1:-1, :-2]
                                   + base[1:-1, 2:])
    stored = d.reshape(-1, 40)
    stored[-1] = stored[0]  # a repeat across the image: queries of cell 0 stay ambiguous
    stored /= np.linalg.norm(stored, axis=1, keepdims=True)
    cells = np.concatenate([[0], rng.permutation(np.arange(1, g * g - 1))[:n_query - 1]])
    query = stored[cells] + 0.15 * rng.normal(size=(n_query, 40))
    query /= np.linalg.norm(query, axis=1, keepdims=True)
    return query.astype(np.float32), stored.astype(np.float32), kp


def _brute_distinct_pairs(a, b, kp, ratio, radius):
    """Reference: every row's distances sorted; the second is the first one farther than
    radius from the nearest."""
    d = np.sqrt(np.maximum(2.0 - 2.0 * (a.astype(np.float64) @ b.T.astype(np.float64)), 0.0))
    out = []
    for r in range(len(a)):
        order = np.argsort(d[r], kind="stable")
        far = np.linalg.norm(kp[order] - kp[order[0]], axis=1) > radius
        d2 = d[r, order[far][0]] if far.any() else np.inf
        if d[r, order[0]] < ratio * d2:
            out.append((r, order[0]))
    return np.array(out, np.int64).reshape(-1, 2)


@pytest.mark.parametrize("radius", [13.7, 17.1, 22.9])
@pytest.mark.parametrize("seed", [0, 1])
def test_distinct_ratio_match_gives_the_full_sort_pairs(seed, radius):
    """At the radii of the select study (4, 8 and 12 grid neighbours inside)."""
    a, b, kp = _grid_features(seed)
    distinct = Distinct(kp, radius)
    ours = ratio_match(a, b, 0.7, distinct=distinct)
    assert np.array_equal(ours, _brute_distinct_pairs(a, b, kp, 0.7, radius))
    plain = ratio_match(a, b, 0.7)
    assert {tuple(p) for p in plain} < {tuple(p) for p in ours}  # a superset, strictly here
    assert len(ours) > 1.2 * len(plain)
    assert 0 not in ours[:, 0]  # the far repeat keeps the query of cell 0 ambiguous


def test_distinct_radius_below_the_grid_step_is_the_plain_test():
    a, b, kp = _grid_features(3)
    assert np.array_equal(ratio_match(a, b, 0.7, distinct=Distinct(kp, 0.5 * STEP)),
                          ratio_match(a, b, 0.7))


@pytest.mark.parametrize("kernel", ["float32", "int8"])
def test_screened_and_sampled_distinct_matches_equal_the_full_ones(kernel):
    a, b, kp = _grid_features(4)
    distinct = Distinct(kp, RADIUS)
    full = ratio_match(a, b, 0.7, distinct=distinct)
    assert np.array_equal(ratio_match(a, b, 0.7, kernel=kernel, distinct=distinct), full)
    pairs, why = screened_ratio_match(a, b, 0.7, False, 30, 0.3, 1e-3, kernel=kernel,
                                      distinct=distinct)
    assert why == "" and np.array_equal(pairs, full)
    sample = sample_ratio_match(a, b, 0.7, 0.3, 0, kernel, distinct)
    many = sample_ratio_matches(a, [b, b], 0.7, 0.3, 0, kernel, [distinct, distinct])
    for s in many:
        assert np.array_equal(s.query_rows, sample.query_rows)
        assert np.array_equal(s.match_cols, sample.match_cols)
    completed, why = complete_ratio_match(a, b, 0.7, False, 30, 1e-3, sample, kernel, distinct)
    assert why == "" and np.array_equal(completed, full)
    # a sample that cannot reach `need` stops there, as the plain test does
    _, why = screened_ratio_match(a, b, 0.7, False, len(a), 0.3, 1e-3, kernel=kernel,
                                  distinct=distinct)
    assert why.startswith("screened")


def test_verify_uses_the_stored_frames_keypoints():
    a, b, kp = _grid_features(5)
    rng = np.random.default_rng(0)
    query = LocalFeatures(rng.uniform(0, 300, (len(a), 2)), a, np.ones(len(a), np.float32))
    stored = LocalFeatures(kp, b, np.ones(len(b), np.float32))
    ver = verify(query, stored, MatchingConfig(distinct_px=RADIUS), RansacConfig())
    assert np.array_equal(ver.matches, ratio_match(a, b, 0.7, distinct=Distinct(kp, RADIUS)))
    plain = verify(query, stored, MatchingConfig(), RansacConfig())
    assert np.array_equal(plain.matches, ratio_match(a, b, 0.7))


def test_distinct_radius_must_be_positive_and_match_the_keypoints():
    with pytest.raises(ValidationError):
        MatchingConfig(distinct_px=0.0)
    a, b, kp = _grid_features(6)
    with pytest.raises(ValueError, match="keypoints for"):
        ratio_match(a, b, 0.7, distinct=Distinct(kp[:-1], RADIUS))


def test_the_walk_screens_exactly_under_the_distinct_test():
    """A query against three candidates whose features have neighbour-similar descriptors
    (where the distinct test matters): with row screening the walk keeps the candidate and
    inliers of matching every row, and the distinct test finds more matches than the plain
    one on the true candidate."""
    a, b, kp = _grid_features(7)
    rng = np.random.default_rng(1)
    cells = np.array([int(np.argmax(row @ b.T)) for row in a])  # each query's source cell
    query = LocalFeatures(kp[cells] + [3.0, 1.0] + rng.normal(0, 0.3, (len(a), 2)), a,
                          np.ones(len(a), np.float32))
    others = [_grid_features(seed)[1] for seed in (8, 9)]
    stored = [(10 + k, 0.9 - 0.1 * k, LocalFeatures(kp, desc, np.ones(len(desc), np.float32)))
              for k, desc in enumerate([others[0], b, others[1]])]

    def walk(distinct_px, screen):
        cfg = DetectorConfig.model_validate({
            "matching": {"distinct_px": distinct_px},
            "verification": {"early_stop_tau_factor": None, "screen_fraction": screen}})
        timings = {"match": 0.0, "ransac": 0.0}
        candidates, best, _, _ = verification_walk(cfg, query, stored, timings)
        return candidates, best

    every_row, best_all = walk(RADIUS, None)
    screened, best_screened = walk(RADIUS, 0.3)
    assert best_all is not None and best_all.index == 11
    assert (best_screened.index, best_screened.n_inliers) == (best_all.index, best_all.n_inliers)
    assert any("screened" in c.status for c in screened)
    plain, _ = walk(None, None)
    assert every_row[1].n_matches > plain[1].n_matches
