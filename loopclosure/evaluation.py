"""Precision-recall of loop detections and recall at 100 % precision (arrays only).

Definitions (FILD++ "Evaluation Metrics", with the paper's PR curves obtained by sweeping the
RANSAC inlier threshold):
- A detection is a (query i, match j, score) triple; at threshold t it counts when score >= t.
  Each query frame contributes at most one detection (the detector's best candidate).
- True positive: gt[i, j'] == 1 for some |j' - j| <= tolerance_frames; false positive
  otherwise (including a detection for a query with no loop at all).
- Positives (TP + FN): the processed query frames i whose ground-truth row has any loop with
  an earlier frame, gt[i, :i].any(). recall = TP / positives, precision = TP / (TP + FP)
  (precision is 1 when nothing is detected).
- recall at 100 % precision: the largest recall over thresholds with no false positive.
- `also_correct` (optional, per detection): detections outside the ground truth that are
  nevertheless right (e.g. frames that provably see the same surfaces, where the GT uses a
  distance rule): they are not false positives, and they add nothing to recall.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np


@dataclass
class PRCurve:
    """Precision and recall per inlier threshold (thresholds ascending)."""

    thresholds: list[float]
    precision: list[float]
    recall: list[float]
    tp: list[int]
    fp: list[int]
    n_positives: int
    tolerance_frames: int
    also_correct: list[int] | None = None  # per threshold, when `also_correct` was given

    def recall_at_100_precision(self) -> float:
        best = [r for p, r, t in zip(self.precision, self.recall, self.tp, strict=True)
                if p >= 1.0 and t > 0]
        return max(best, default=0.0)

    def threshold_at_100_precision(self) -> float | None:
        """Lowest threshold reaching the best recall at 100 % precision (None if none)."""
        r100 = self.recall_at_100_precision()
        for t, p, r, tp in zip(self.thresholds, self.precision, self.recall, self.tp,
                               strict=True):
            if tp > 0 and p >= 1.0 and r == r100:
                return t
        return None

    def to_dict(self) -> dict:
        out = asdict(self)
        out["recall_at_100_precision"] = self.recall_at_100_precision()
        out["threshold_at_100_precision"] = self.threshold_at_100_precision()
        return out


def _as_arrays(query_idx, match_idx, scores):
    q = np.asarray(query_idx, np.int64).reshape(-1)
    m = np.asarray(match_idx, np.int64).reshape(-1)
    s = np.asarray(scores, np.float64).reshape(-1)
    if not (q.shape == m.shape == s.shape):
        raise ValueError(f"query/match/score lengths differ: {q.size}, {m.size}, {s.size}")
    if q.size != np.unique(q).size:
        raise ValueError("each query frame may have at most one detection")
    return q, m, s


def is_true_positive(gt: np.ndarray, query_idx, match_idx, tolerance_frames: int = 0):
    """(K,) bool: gt[i, j'] == 1 for some |j' - j| <= tolerance (out-of-range j is false)."""
    gt = np.asarray(gt)
    q = np.asarray(query_idx, np.int64).reshape(-1)
    m = np.asarray(match_idx, np.int64).reshape(-1)
    n_rows, n_cols = gt.shape
    out = np.zeros(q.size, bool)
    for k, (i, j) in enumerate(zip(q, m, strict=True)):
        if 0 <= i < n_rows and j >= 0:
            lo, hi = max(j - tolerance_frames, 0), min(j + tolerance_frames + 1, n_cols)
            out[k] = lo < hi and bool(np.any(gt[i, lo:hi]))
    return out


def positive_queries(gt: np.ndarray, processed=None) -> np.ndarray:
    """Frame indices i (among `processed`, default all) with a loop to an earlier frame."""
    gt = np.asarray(gt)
    if gt.ndim != 2 or gt.shape[0] != gt.shape[1]:
        raise ValueError(f"ground-truth matrix must be square N x N, got {gt.shape}")
    lower = np.tril(gt != 0, k=-1)
    rows = np.nonzero(lower.any(axis=1))[0]
    if processed is not None:
        rows = np.intersect1d(rows, np.asarray(processed, np.int64))
    return rows


def precision_recall_curve(
    query_idx,
    match_idx,
    scores,
    gt_matrix: np.ndarray,
    tolerance_frames: int = 0,
    processed=None,
    also_correct=None,
) -> PRCurve:
    """Sweep the score (inlier) threshold over every distinct detection score."""
    q, m, s = _as_arrays(query_idx, match_idx, scores)
    n_pos = int(positive_queries(gt_matrix, processed).size)
    tp_mask = is_true_positive(gt_matrix, q, m, tolerance_frames)
    extra = np.zeros(q.size, bool)
    if also_correct is not None:
        extra = np.asarray(also_correct, bool).reshape(-1)
        if extra.shape != q.shape:
            raise ValueError(f"also_correct has {extra.size} entries for {q.size} detections")
        extra = extra & ~tp_mask
    thresholds = np.unique(s[np.isfinite(s)])
    prec, rec, tps, fps, extras = [], [], [], [], []
    for t in thresholds:
        sel = s >= t
        tp = int(np.sum(tp_mask & sel))
        ok = int(np.sum(extra & sel))
        fp = int(np.sum(~tp_mask & ~extra & sel))
        tps.append(tp)
        fps.append(fp)
        extras.append(ok)
        prec.append((tp + ok) / (tp + ok + fp) if tp + ok + fp else 1.0)
        rec.append(tp / n_pos if n_pos else 0.0)
    return PRCurve(
        thresholds=[float(t) for t in thresholds],
        precision=prec,
        recall=rec,
        tp=tps,
        fp=fps,
        n_positives=n_pos,
        tolerance_frames=int(tolerance_frames),
        also_correct=extras if also_correct is not None else None,
    )


def recall_at_100_precision(
    query_idx, match_idx, scores, gt_matrix, tolerance_frames: int = 0, processed=None
) -> float:
    """Highest recall over inlier thresholds at which no detection is a false positive."""
    curve = precision_recall_curve(
        query_idx, match_idx, scores, gt_matrix, tolerance_frames, processed
    )
    return curve.recall_at_100_precision()


def temporal_scores(
    query_idx, match_idx, inliers, beta: int = 2, tolerance_frames: int = 5
) -> np.ndarray:
    """Score of each query under the temporal check, for threshold sweeps.

    Query k (in processing order) passes at inlier threshold t iff it and the beta - 1
    queries before it all have a candidate with >= t inliers and consecutive matches lie
    within tolerance_frames of each other; its score is therefore the smallest inlier count
    along that chain, or -inf when the chain is not adjacent (or shorter than beta).
    Queries without a candidate have match_idx < 0.
    """
    q = np.asarray(query_idx, np.int64).reshape(-1)
    m = np.asarray(match_idx, np.int64).reshape(-1)
    n = np.asarray(inliers, np.float64).reshape(-1)
    out = np.full(q.size, -np.inf)
    for k in range(q.size):
        lo = k - beta + 1
        if lo < 0 or np.any(m[lo : k + 1] < 0):
            continue
        if np.all(np.abs(np.diff(m[lo : k + 1])) <= tolerance_frames):
            out[k] = n[lo : k + 1].min()
    return out


def place_recall_at_1(queries: list, references: list, truth: dict[int, set[int]],
                      query_ids, config, k: int = 5) -> tuple[float, float]:
    """Place recognition recall@1 of the global descriptor, and after re-ranking its top k
    references by verified inliers (the detector's verification, `config`: a DetectorConfig).

    queries / references: (global descriptor, LocalFeatures) per image; truth: query index ->
    the reference indices that show its place; query_ids: the queries scored.
    """
    from loopclosure.verification import verify

    G_r = np.stack([g for g, _ in references])
    hit_global = hit_rerank = 0
    for i in query_ids:
        g, local = queries[i]
        top = np.argsort(-(G_r @ g))[:k]
        n_in = [verify(local, references[j][1], config.matching, config.ransac,
                       config.seed).n_inliers for j in top]
        rerank = top[int(np.argmax(n_in))] if max(n_in) > 0 else top[0]
        hit_global += int(top[0]) in truth[i]
        hit_rerank += int(rerank) in truth[i]
    n = max(len(query_ids), 1)
    return hit_global / n, hit_rerank / n
