"""Ratio-test matching and RANSAC F against known geometry and real images."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from conftest import shared_path

from loopclosure.config import MatchingConfig, RansacConfig
from loopclosure.types import LocalFeatures
from loopclosure.verification import (
    estimate_fundamental,
    min_sample_passes,
    ratio_match,
    sample_ratio_match,
    sampson_errors,
    screen_rows,
    screened_ratio_match,
    verify,
)

K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])


def _skew(t):
    return np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])


def _two_views(n=200, seed=1):
    """Points seen by a match camera and a query camera with X_q = R X_m + t."""
    rng = np.random.default_rng(seed)
    X_m = np.c_[rng.uniform(-4, 4, n), rng.uniform(-3, 3, n), rng.uniform(5, 15, n)]
    R, _ = cv2.Rodrigues(np.array([0.05, -0.2, 0.03]))
    t = np.array([0.8, 0.1, 0.3])
    X_q = X_m @ R.T + t

    def project(X):
        x = X @ K.T
        return x[:, :2] / x[:, 2:]

    F_true = np.linalg.inv(K).T @ _skew(t) @ R @ np.linalg.inv(K)
    return project(X_q), project(X_m), F_true


def _normalise(F):
    F = F / np.linalg.norm(F)
    return F * np.sign(F.flat[np.argmax(np.abs(F))])


@pytest.mark.parametrize("method", ["FM_RANSAC", "USAC_MAGSAC"])
def test_fundamental_matches_known_geometry_and_convention(method):
    x_q, x_m, F_true = _two_views()
    rng = np.random.default_rng(2)
    x_q_noisy = x_q + rng.normal(0, 0.3, x_q.shape)
    outliers = rng.choice(len(x_q), 40, replace=False)
    x_q_noisy[outliers] = rng.uniform([0, 0], [640, 480], (40, 2))
    F, mask = estimate_fundamental(x_q_noisy, x_m, RansacConfig(method=method), seed=0)
    assert F is not None
    # Convention: x_query^T F x_match = 0 for the true correspondences.
    inl = np.setdiff1d(np.arange(len(x_q)), outliers)
    assert np.median(sampson_errors(F, x_q[inl], x_m[inl])) < 0.5
    assert np.allclose(_normalise(F), _normalise(F_true), atol=0.02)
    # The transposed convention does not hold.
    assert np.median(sampson_errors(F.T, x_q[inl], x_m[inl])) > 5.0
    assert mask[outliers].sum() <= 4
    assert mask[inl].mean() > 0.95


def test_fundamental_is_deterministic_for_a_seed():
    x_q, x_m, _ = _two_views(seed=3)
    x_q = x_q + np.random.default_rng(0).normal(0, 1.0, x_q.shape)
    a = estimate_fundamental(x_q, x_m, RansacConfig(method="FM_RANSAC"), seed=7)
    b = estimate_fundamental(x_q, x_m, RansacConfig(method="FM_RANSAC"), seed=7)
    assert np.array_equal(a[1], b[1]) and np.allclose(a[0], b[0])


def test_too_few_points_gives_no_model():
    x_q, x_m, _ = _two_views(n=7)
    F, mask = estimate_fundamental(x_q, x_m, RansacConfig())
    assert F is None and mask.shape == (7,) and not mask.any()


def test_ratio_match_agrees_with_opencv_bfmatcher():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(300, 40)).astype(np.float32)
    b = np.vstack([a[:150] + rng.normal(0, 0.3, (150, 40)), rng.normal(size=(250, 40))])
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b = (b / np.linalg.norm(b, axis=1, keepdims=True)).astype(np.float32)
    ours = ratio_match(a, b, 0.7)
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(a, b, k=2)
    ref = np.array([[m.queryIdx, m.trainIdx] for m, n in knn if m.distance < 0.7 * n.distance])
    assert np.array_equal(ours, ref)
    assert len(ours) > 100 and np.all(ours[:, 0] == ours[:, 1])
    mutual = ratio_match(a, b, 0.7, mutual=True)
    assert set(map(tuple, mutual)) <= set(map(tuple, ours))


def _brute_ratio_pairs(a, b, ratio, mutual):
    """Reference: full sort of every row's distances (no bound, no shortcut)."""
    d = np.sqrt(np.maximum(2.0 - 2.0 * (a.astype(np.float64) @ b.T.astype(np.float64)), 0.0))
    order = np.argsort(d, axis=1, kind="stable")
    rows = np.arange(len(a))
    keep = d[rows, order[:, 0]] < ratio * d[rows, order[:, 1]]
    if mutual:
        keep &= np.argmin(d, axis=0)[order[:, 0]] == rows
    return np.stack([rows[keep], order[keep, 0]], axis=1)


@pytest.mark.parametrize("mutual", [False, True])
@pytest.mark.parametrize("ratio", [0.6, 0.8, 0.95])
def test_ratio_match_gives_the_full_sort_pairs(ratio, mutual):
    """Same pairs as sorting every row's distances, duplicated stored features included."""
    rng = np.random.default_rng(3)
    b = rng.normal(size=(700, 40))
    a = np.vstack([b[:200] + rng.normal(0, 0.2, (200, 40)), b[300:310] + 1e-3,
                   rng.normal(size=(290, 40))])
    b[301] = b[300]  # two identical stored features: their queries must fail the ratio test
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    a, b = a.astype(np.float32), b.astype(np.float32)
    ours = ratio_match(a, b, ratio, mutual)
    assert np.array_equal(ours, _brute_ratio_pairs(a, b, ratio, mutual))
    assert len(ours) > 50
    assert 200 not in ours[:, 0]  # the query next to the duplicated pair is ambiguous


def test_verify_skips_ransac_below_min_matches():
    x_q, x_m, _ = _two_views(n=60, seed=4)
    rng = np.random.default_rng(5)
    d = rng.normal(size=(60, 40))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    q = LocalFeatures(x_q.astype(np.float32), d.astype(np.float32), np.ones(60, np.float32))
    m = LocalFeatures(x_m.astype(np.float32), d.astype(np.float32), np.ones(60, np.float32))
    full = verify(q, m, MatchingConfig(), RansacConfig())
    assert full.n_matches == 60 and full.F is not None and full.n_inliers >= 55
    assert full.ransac_skipped == ""
    skipped = verify(q, m, MatchingConfig(), RansacConfig(), min_matches=61)
    assert skipped.n_matches == 60 and skipped.F is None and skipped.n_inliers == 0
    assert "60 matches < 61" in skipped.ransac_skipped and skipped.ransac_ms == 0.0


def _planted(n_rows, n_match, seed, n_stored=800):
    """Unit descriptors where exactly the rows in a random set of n_match have a clear match."""
    rng = np.random.default_rng(seed)
    b = rng.normal(size=(n_stored, 40))
    a = rng.normal(size=(n_rows, 40))
    rows = rng.choice(n_rows, n_match, replace=False)
    a[rows] = b[rng.choice(n_stored, n_match, replace=False)] + rng.normal(0, 0.05, (n_match, 40))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    return a.astype(np.float32), b.astype(np.float32), np.sort(rows)


@pytest.mark.parametrize("mutual", [False, True])
def test_screened_match_equals_the_full_match_when_it_goes_on(mutual):
    a, b, rows = _planted(1000, 120, seed=7)
    full = ratio_match(a, b, 0.7, mutual)
    assert np.array_equal(np.unique(full[:, 0]), rows)  # the planted rows, and only them
    pairs, why = screened_ratio_match(a, b, 0.7, mutual, need=30, fraction=0.3, alpha=1e-3)
    assert why == "" and np.array_equal(pairs, full)


def test_screened_match_stops_on_a_pair_without_matches():
    a, b, _ = _planted(1000, 2, seed=8)
    pairs, why = screened_ratio_match(a, b, 0.7, False, need=30, fraction=0.3, alpha=1e-3)
    assert why.startswith("screened")
    sampled, _ = screen_rows(1000, 0.3, 0)
    assert len(sampled) == 300 and set(pairs[:, 0]) <= set(sampled.tolist())
    q = LocalFeatures(np.zeros((1000, 2), np.float32), a, np.ones(1000, np.float32))
    m = LocalFeatures(np.zeros((800, 2), np.float32), b, np.ones(800, np.float32))
    ver = verify(q, m, MatchingConfig(), RansacConfig(), min_matches=30, screen=(0.3, 1e-3))
    assert ver.F is None and ver.n_inliers == 0 and ver.ransac_skipped.startswith("screened")


def test_a_precomputed_sample_is_completed_and_never_screens_below_eight_matches():
    """verify(sample=...) reuses the detector's row sample: at need 30 it screens as
    screened_ratio_match does; at min_matches 8 (nothing screened) its pairs are the full
    match's, even where the sample alone would have been screened out."""
    a, b, _ = _planted(1000, 2, seed=8)
    q = LocalFeatures(np.zeros((1000, 2), np.float32), a, np.ones(1000, np.float32))
    m = LocalFeatures(np.zeros((800, 2), np.float32), b, np.ones(800, np.float32))
    sample = sample_ratio_match(a, b, 0.7, 0.3)
    ver = verify(q, m, MatchingConfig(), RansacConfig(), min_matches=30, screen=(0.3, 1e-3),
                 sample=sample)
    assert ver.ransac_skipped.startswith("screened")
    for alpha in (1e-3, 0.49):
        ver = verify(q, m, MatchingConfig(), RansacConfig(), min_matches=8,
                     screen=(0.3, alpha), sample=sample)
        assert not ver.ransac_skipped.startswith("screened")
        assert np.array_equal(ver.matches, ratio_match(a, b, 0.7))


def test_screen_floor_is_the_hypergeometric_quantile():
    """Against scipy's hypergeometric CDF: P(X < c) <= alpha < P(X <= c)."""
    from scipy.stats import hypergeom

    for need, n_sample, alpha in ((30, 300, 1e-3), (61, 250, 1e-3), (45, 400, 0.05), (8, 300, 1e-3)):
        c = min_sample_passes(1000, n_sample, need, alpha)
        dist = hypergeom(1000, need, n_sample)
        assert (c == 0 or dist.cdf(c - 1) <= alpha) and dist.cdf(c) > alpha


def test_screen_drops_a_pair_with_the_needed_matches_at_most_alpha_often():
    """The data-independent bound: pairs with exactly `need` matches, rows placed at random."""
    alpha, need, trials = 0.05, 30, 600
    dropped = sum(
        screened_ratio_match(*_planted(1000, need, seed=100 + k, n_stored=200)[:2], 0.7, False,
                             need, 0.3, alpha)[1] != "" for k in range(trials))
    rate = dropped / trials
    assert rate <= alpha + 3 * np.sqrt(alpha * (1 - alpha) / trials)
    assert rate >= 0.005  # the floor sits at the quantile, not far below it


def test_ratio_match_rejects_bad_shapes():
    with pytest.raises(ValueError, match="shapes"):
        ratio_match(np.zeros((5, 40)), np.zeros((5, 32)))


def _sift(path, n=1000):
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    kps, desc = cv2.SIFT_create(nfeatures=n).detectAndCompute(img, None)
    desc = desc / np.linalg.norm(desc, axis=1, keepdims=True)
    return LocalFeatures(
        np.array([k.pt for k in kps], np.float32),
        desc.astype(np.float32),
        np.array([k.response for k in kps], np.float32),
    )


def test_real_euroc_loop_pair_verifies_and_non_loop_does_not():
    root = shared_path("euroc_loop_pairs")
    f = {k: _sift(root / f"left_img_{k}.png") for k in range(4)}
    m, r = MatchingConfig(), RansacConfig()
    loop01, loop23, non02 = verify(f[0], f[1], m, r), verify(f[2], f[3], m, r), verify(f[0], f[2], m, r)
    assert loop01.n_inliers >= 30 and loop23.n_inliers >= 30
    assert non02.n_inliers < 20
    assert non02.n_inliers < min(loop01.n_inliers, loop23.n_inliers) / 3
    for (a, b), ref in (((0, 1), loop01), ((2, 3), loop23)):  # the detector's screened path
        screened = verify(f[a], f[b], m, r, min_matches=30, screen=(0.3, 1e-3))
        assert screened.n_inliers == ref.n_inliers and screened.ransac_skipped == ""


def test_collinear_inliers_give_no_model():
    """MAGSAC returns an F for matches along one line; F is undetermined there: rejected."""
    a = np.c_[np.linspace(0, 100, 20), np.linspace(0, 50, 20)]
    F, mask = estimate_fundamental(a, a + 1.0, RansacConfig(method="USAC_MAGSAC"))
    assert F is None and not mask.any()


def test_opencv_failure_is_no_model_not_a_crash(monkeypatch):
    def boom(*args, **kwargs):
        raise cv2.error("degenerate sample")

    monkeypatch.setattr(cv2, "findFundamentalMat", boom)
    x_q, x_m, _ = _two_views(n=30)
    F, mask = estimate_fundamental(x_q, x_m, RansacConfig())
    assert F is None and mask.shape == (30,) and not mask.any()
