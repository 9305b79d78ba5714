"""PR curve and recall at 100 % precision against hand-counted cases."""

from __future__ import annotations

import json

import numpy as np
import pytest

from loopclosure.evaluation import (
    is_true_positive,
    positive_queries,
    precision_recall_curve,
    recall_at_100_precision,
    temporal_scores,
)


def _gt():
    gt = np.zeros((10, 10), np.uint8)
    gt[6, 1] = gt[7, 2] = gt[8, 3] = gt[9, 4] = 1  # four loop queries 6..9
    gt[1, 6] = 1  # upper triangle (j later than i) is not a query of frame 1
    return gt


def test_positive_queries_counts_rows_with_earlier_loops():
    assert positive_queries(_gt()).tolist() == [6, 7, 8, 9]
    assert positive_queries(_gt(), processed=[0, 1, 2, 6, 7]).tolist() == [6, 7]
    with pytest.raises(ValueError, match="square"):
        positive_queries(np.zeros((3, 4)))


def test_true_positive_with_tolerance():
    gt = _gt()
    assert is_true_positive(gt, [6, 7, 8], [1, 3, 5]).tolist() == [True, False, False]
    assert is_true_positive(gt, [6, 7, 8], [1, 3, 5], 1).tolist() == [True, True, False]
    assert is_true_positive(gt, [9], [-1], 3).tolist() == [False]


def test_pr_curve_hand_counted():
    # detections: three true (scores 50, 40, 20) and one false (score 30, query 5 no loop)
    q, m, s = [6, 7, 9, 5], [1, 2, 4, 0], [50, 40, 20, 30]
    curve = precision_recall_curve(q, m, s, _gt())
    assert curve.thresholds == [20, 30, 40, 50]
    assert curve.tp == [3, 2, 2, 1] and curve.fp == [1, 1, 0, 0]
    assert curve.precision == [0.75, 2 / 3, 1.0, 1.0]
    assert curve.recall == [0.75, 0.5, 0.5, 0.25]
    assert curve.recall_at_100_precision() == 0.5
    assert curve.threshold_at_100_precision() == 40
    assert recall_at_100_precision(q, m, s, _gt()) == 0.5


def test_pr_curve_with_detections_also_correct_outside_the_gt():
    """The false detection (query 5, score 30) proven right another way: no longer a false
    positive, still no recall; a true one flagged too is counted once."""
    q, m, s = [6, 7, 9, 5], [1, 2, 4, 0], [50, 40, 20, 30]
    curve = precision_recall_curve(q, m, s, _gt(), also_correct=[True, False, False, True])
    assert curve.tp == [3, 2, 2, 1] and curve.fp == [0, 0, 0, 0]
    assert curve.also_correct == [1, 1, 0, 0]
    assert curve.precision == [1.0, 1.0, 1.0, 1.0]
    assert curve.recall == [0.75, 0.5, 0.5, 0.25]
    assert curve.recall_at_100_precision() == 0.75
    assert curve.threshold_at_100_precision() == 20
    assert precision_recall_curve(q, m, s, _gt()).also_correct is None
    with pytest.raises(ValueError, match="also_correct"):
        precision_recall_curve(q, m, s, _gt(), also_correct=[True])
    json.dumps(curve.to_dict())  # JSON-serialisable


def test_no_true_detection_gives_zero_recall_at_full_precision():
    assert recall_at_100_precision([5], [0], [100], _gt()) == 0.0
    assert recall_at_100_precision([], [], [], _gt()) == 0.0


def test_one_detection_per_query():
    with pytest.raises(ValueError, match="at most one"):
        precision_recall_curve([6, 6], [1, 1], [1, 2], _gt())


def test_temporal_scores_chain_minimum():
    q = [0, 1, 2, 3, 4, 5]
    m = [-1, 10, 11, 30, 31, 32]
    n = [0, 40, 25, 50, 60, 35]
    s = temporal_scores(q, m, n, beta=2, tolerance_frames=2)
    assert s[0] == -np.inf and s[1] == -np.inf  # no previous verified query
    assert s[2] == 25  # chain (10, 11): min(40, 25)
    assert s[3] == -np.inf  # 11 -> 30 jumps
    assert s[4] == 50 and s[5] == 35
    assert temporal_scores(q, m, n, beta=1).tolist()[1:] == n[1:]
