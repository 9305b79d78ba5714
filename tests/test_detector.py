"""LoopDetector (Algorithm 1) on a synthetic corridor with known geometry, then real data."""

from __future__ import annotations

import numpy as np
import pytest

from loopclosure.config import DetectorConfig, TemporalConfig
from loopclosure.detector import STAGES, LoopDetector
from loopclosure.evaluation import temporal_scores
from loopclosure.types import LocalFeatures
from loopclosure.verification import sampson_errors

K = np.array([[400.0, 0, 320], [0, 400.0, 240], [0, 0, 1]])


class Corridor:
    """Landmarks on a wall z = 8 m, x in [0, 120] m; a camera at (s, y, 0) looks along +z.

    Each landmark has a fixed random 40-d descriptor; the global descriptor of a frame is a
    smooth random-feature embedding of its position s, so nearby places are similar.
    """

    def __init__(self, seed=0, n_landmarks=3000):
        rng = np.random.default_rng(seed)
        self.rng = rng
        self.X = np.c_[rng.uniform(0, 120, n_landmarks), rng.uniform(-3, 3, n_landmarks),
                       np.full(n_landmarks, 8.0) + rng.uniform(-1, 1, n_landmarks)]
        d = rng.normal(size=(n_landmarks, 40))
        self.D = d / np.linalg.norm(d, axis=1, keepdims=True)
        self.freq = rng.normal(0, 0.4, (64, 1))
        self.phase = rng.uniform(0, 2 * np.pi, 64)

    def frame(self, s, y=0.0):
        g = np.cos(self.freq[:, 0] * s + self.phase) + 0.05 * self.rng.normal(size=64)
        g = (g / np.linalg.norm(g)).astype(np.float32)
        P = self.X - [s, y, 0.0]
        x = P @ K.T
        uv = x[:, :2] / x[:, 2:]
        inside = (uv > 2).all(axis=1) & (uv[:, 0] < 638) & (uv[:, 1] < 478)
        vis = np.nonzero(inside)[0]
        vis = self.rng.permutation(vis)[:200]
        kp = uv[vis] + self.rng.normal(0, 0.5, (len(vis), 2))
        desc = self.D[vis] + self.rng.normal(0, 0.05, (len(vis), 40))
        noise_d = self.rng.normal(size=(50, 40))  # 50 clutter features per frame
        desc = np.vstack([desc, noise_d])
        desc /= np.linalg.norm(desc, axis=1, keepdims=True)
        kp = np.vstack([kp, self.rng.uniform([0, 0], [640, 480], (50, 2))])
        local = LocalFeatures(kp.astype(np.float32), desc.astype(np.float32),
                              self.rng.uniform(20, 100, len(kp)).astype(np.float32))
        return g, local


def _route():
    """100 frames forward along 0..99 m, then a revisit of 20..79 m 0.4 m to the side."""
    out = [(float(s), 0.0) for s in range(100)]
    out += [(20.0 + k, 0.4) for k in range(60)]
    return out


def _run(config, seed=0, n_frames=None):
    world = Corridor(seed)
    det = LoopDetector(config, fps=10.0, extractor=object())
    results = []
    for i, (s, y) in enumerate(_route()[:n_frames]):
        g, local = world.frame(s, y)
        results.append(det.process_features(g, local, i))
    return det, results


@pytest.fixture(scope="module")
def corridor_run():
    return _run(DetectorConfig(psi_s=2.0))  # window 20 frames


def test_revisit_detected_and_first_visit_silent(corridor_run):
    det, results = corridor_run
    accepted = [r for r in results if r.accepted]
    assert all(r.query_index >= 100 for r in accepted)  # no false loop on the first pass
    revisit = results[100:]
    truth = np.array([20 + k for k in range(60)])
    found = np.array([r.match_index if r.accepted else -999 for r in revisit])
    assert np.mean(np.abs(found - truth) <= 2) >= 0.9
    # beta = 2: the first revisit query is verified but still waits for its successor
    assert not revisit[0].accepted and "temporal check pending" in revisit[0].reason
    assert revisit[0].n_inliers >= det.config.min_inliers


def test_window_and_reasons(corridor_run):
    det, results = corridor_run
    assert det.database.window == 20
    for r in results[:20]:
        assert not r.candidates and "database empty" in r.reason
    assert [c.index for c in results[20].candidates] == [0]
    for r in results:
        assert all(r.query_index - c.index >= 20 for c in r.candidates)
        assert r.reason
    first_pass = [r.reason for r in results[20:100]]
    assert all(("too few inliers" in x or "verification failed" in x) for x in first_pass)


def test_loop_result_geometry_and_timings(corridor_run):
    _, results = corridor_run
    r = next(r for r in results if r.accepted)
    assert r.F is not None and r.F.shape == (3, 3)
    assert len(r.query_keypoints) == len(r.match_keypoints) == r.n_inliers >= 30
    err = sampson_errors(r.F, r.query_keypoints.astype(float), r.match_keypoints.astype(float))
    assert np.median(err) < 1.5  # x_query^T F x_match = 0 on the reported inliers
    assert set(r.timings_ms) == set(STAGES)
    assert r.timings_ms["total"] >= r.timings_ms["match"] + r.timings_ms["ransac"]
    assert r.candidates[0].similarity >= r.candidates[-1].similarity


def test_temporal_scores_reproduce_detector_decisions(corridor_run):
    det, results = corridor_run
    q = [r.query_index for r in results]
    m = [r.match_index if r.match_index is not None else -1 for r in results]
    n = [r.n_inliers for r in results]
    s = temporal_scores(q, m, n, det.config.temporal.beta, det.config.temporal.tolerance_frames)
    assert [bool(x >= det.config.min_inliers) for x in s] == [r.accepted for r in results]


def test_beta_one_accepts_first_revisit_query():
    cfg = DetectorConfig(psi_s=2.0, temporal=TemporalConfig(beta=1))
    _, results = _run(cfg, n_frames=102)
    assert results[100].accepted and abs(results[100].match_index - 20) <= 2


def test_bad_inputs_are_rejected():
    det = LoopDetector(DetectorConfig(), fps=10.0, extractor=object())
    with pytest.raises(ValueError, match="uint8"):
        det.process(np.zeros((48, 64), np.float32), 0)
    g, local = Corridor().frame(3.0)
    g[0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        det.process_features(g, local, 0)
