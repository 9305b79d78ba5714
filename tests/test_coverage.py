"""The coverage acceptance rule: the inliers' occupied grid cells, against hand counts."""

from __future__ import annotations

import numpy as np
import pytest

from loopclosure.acceptance import inlier_cells, occupied_cells, pair_inlier_cells
from loopclosure.config import DetectorConfig
from loopclosure.decision import acceptance_test, rule_score, rule_threshold
from loopclosure.types import Candidate


def test_occupied_cells_counts_by_hand():
    pts = np.array([[0.0, 0.0], [79.9, 23.9], [80.0, 0.0], [639.0, 191.0], [320.0, 96.0]])
    # 8 x 8 cells of 80 x 24 px: (0,0) twice, (1,0), (7,7), (4,4)
    assert occupied_cells(pts, (640, 192), 8) == 4
    assert occupied_cells(pts, (640, 192), 1) == 1
    assert occupied_cells(np.zeros((0, 2)), (640, 192), 8) == 0
    # points on or past the far edge fall in the last cell, never outside the grid
    assert occupied_cells(np.array([[640.0, 192.0], [700.0, 500.0]]), (640, 192), 8) == 1
    with pytest.raises(ValueError, match="positive extent"):
        occupied_cells(pts, (0, 192), 8)


def test_the_count_does_not_depend_on_the_image_size():
    """A grid over the image, not over pixels: the same view at twice the size gives the
    same count (the point of the rule, unlike an inlier count)."""
    rng = np.random.default_rng(3)
    pts = rng.uniform([0, 0], [640, 192], (60, 2))
    assert occupied_cells(pts, (640, 192), 8) == occupied_cells(2 * pts, (1280, 384), 8)


def test_inlier_cells_takes_the_smaller_image_and_pairs_index_the_keypoints():
    spread = np.array([[x, y] for x in (10, 170, 330, 490) for y in (10, 100)], float)
    clump = np.array([[300 + i, 80 + i] for i in range(8)], float)  # one 80 x 24 cell
    assert inlier_cells(spread, clump, (640, 192), (640, 192), 8) == 1
    assert inlier_cells(spread, spread, (640, 192), (640, 192), 8) == 8
    kq = np.vstack([spread, [[639.0, 191.0]]])  # extents from the keypoints
    km = np.vstack([spread[::-1], [[639.0, 191.0]]])
    pairs = np.stack([np.arange(8), np.arange(8)[::-1]], 1)
    assert pair_inlier_cells(pairs, kq, km, 8) == 8
    assert pair_inlier_cells(pairs[:3], kq, km, 8) == 3
    assert pair_inlier_cells(np.zeros((0, 2), np.int64), kq, km, 8) == 0


def test_coverage_rule_decision_floor_and_message():
    cfg = DetectorConfig.model_validate({"acceptance": {"rule": "coverage"}})
    acc = cfg.acceptance
    need = acc.min_cells
    assert cfg.inlier_floor() == acc.min_inliers
    many_clumped = Candidate(0, 0.9, n_matches=60, n_inliers=50)
    ok, why = acceptance_test(cfg, many_clumped, (640, 192), cells=need - 1)
    assert not ok and f"{need - 1} of 8x8 < {need}" in why
    few_spread = Candidate(0, 0.9, n_matches=20, n_inliers=acc.min_inliers)
    assert acceptance_test(cfg, few_spread, (640, 192), cells=need)[0]
    under_floor = Candidate(0, 0.9, n_matches=20, n_inliers=acc.min_inliers - 1)
    ok, why = acceptance_test(cfg, under_floor, (640, 192), cells=need)
    assert not ok and "too few inliers" in why
    # the sweep score reproduces the decision at the rule's threshold
    n = [many_clumped.n_inliers, few_spread.n_inliers, under_floor.n_inliers]
    c = [need - 1, need, need]
    assert (rule_score(cfg, n, c) >= rule_threshold(cfg)).tolist() == [False, True, False]
    paper = DetectorConfig.model_validate({"acceptance": {"rule": "inliers"}})
    assert rule_score(paper, n, c).tolist() == n and rule_threshold(paper) == 30


def test_homography_score_ratio_tells_a_plane_from_a_scene_in_depth():
    """ORB-SLAM2's R_H: a plane seen from two poses scores near 0.5 (H explains the matches
    as well as F), points spread over 4-20 m in depth well below its 0.40."""
    import cv2

    from loopclosure.acceptance import PLANAR_RH, homography_score_ratio

    rng = np.random.default_rng(0)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    R, _ = cv2.Rodrigues(np.array([0.0, 0.2, 0.0]))
    t = np.array([-1.0, 0.0, 0.1])

    def project(X, R, t):
        x = (K @ (R @ X.T + t[:, None])).T
        return x[:, :2] / x[:, 2:]

    x, y = rng.uniform(-4, 4, 200), rng.uniform(-3, 3, 200)
    scenes = {"plane": np.c_[x, y, 8 + 0.3 * x], "depth": np.c_[x, y, rng.uniform(4, 20, 200)]}
    ratio = {}
    for name, X in scenes.items():
        xm = project(X, np.eye(3), np.zeros(3)) + rng.normal(0, 0.7, (200, 2))
        xq = project(X, R, t) + rng.normal(0, 0.7, (200, 2))
        F, mask = cv2.findFundamentalMat(xm, xq, cv2.FM_RANSAC, 3.0)
        keep = mask.ravel().astype(bool)
        ratio[name] = homography_score_ratio(xq[keep], xm[keep], F, 3.0)
    assert ratio["plane"] > PLANAR_RH and 0.45 < ratio["plane"] < 0.55
    assert ratio["depth"] < 0.25
    with pytest.raises(ValueError, match="3 vs 2 points"):
        homography_score_ratio(np.zeros((3, 2)), np.zeros((2, 2)), np.eye(3), 3.0)
