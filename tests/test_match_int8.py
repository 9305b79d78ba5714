"""The int8 similarity kernel gives the float32 matcher's pairs exactly (loopclosure/match_int8.py):
on real KITTI / EuRoC local features, on the local store's decoded codes, on constructed ties
and ratio-boundary rows, after in-place changes, and through the detector's walk."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import shared_path

from loopclosure import match_int8
from loopclosure.config import DetectorConfig, MatchingConfig, StoreConfig
from loopclosure.detector import LoopDetector
from loopclosure.local_store import LocalStore
from loopclosure.types import LocalFeatures
from loopclosure.verification import (
    complete_ratio_match,
    ratio_match,
    sample_ratio_match,
    screened_ratio_match,
)

pytestmark = pytest.mark.skipif(not match_int8.int8_available(),
                                reason="onnxruntime / onnx not installed: no int8 kernel")


def _unit(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def _store_roundtrip(local: LocalFeatures) -> LocalFeatures:
    store = LocalStore(StoreConfig(dtype="int8"), dim=local.descriptors.shape[1])
    store.put(0, local)
    return store.get(0)


def _same(a: np.ndarray, b: np.ndarray, ratio: float = 0.7) -> np.ndarray:
    ref = ratio_match(a, b, ratio, kernel="float32")
    got = ratio_match(a, b, ratio, kernel="int8")
    assert np.array_equal(got, ref), (len(got), len(ref))
    return ref


@pytest.fixture(scope="module")
def real_features():
    """Default-extractor local features of KITTI 06 frames 0 and 3, KITTI 01 frame 0 and the
    EuRoC loop pair img_0 / img_1."""
    from loopclosure.features import FeatureConfig, build_extractor
    from slam.datasets.images import read_grey

    kitti = shared_path("kitti_stereo_snippets")
    euroc = shared_path("euroc_loop_pairs")
    ext = build_extractor(FeatureConfig())
    seq1 = sorted((kitti / "seq1" / "image_l").glob("*.png"))
    seq2 = sorted((kitti / "seq2" / "image_l").glob("*.png"))
    files = {"06_0": seq1[0], "06_3": seq1[3], "01_0": seq2[0],
             "euroc_0": euroc / "left_img_0.png", "euroc_1": euroc / "left_img_1.png"}
    return {k: ext.extract_local(read_grey(f)) for k, f in files.items()}


@pytest.mark.parametrize("ratio", [0.6, 0.7, 0.8])
def test_real_pairs_give_the_float32_pairs(real_features, ratio):
    f = real_features
    pairs = [("06_0", "06_3"), ("06_3", "06_0"), ("06_0", "01_0"), ("euroc_1", "euroc_0")]
    counts = []
    for a, b in pairs:
        q = f[a].descriptors
        counts.append(len(_same(q, f[b].descriptors, ratio)))
        # and against the local store's decoded codes, the detector's own path
        counts.append(len(_same(q, _store_roundtrip(f[b]).descriptors, ratio)))
    assert max(counts) >= 50 and min(counts) <= 10  # overlapping and non-loop pairs both seen


def test_screened_and_sampled_matches_agree_across_kernels(real_features):
    q = real_features["06_0"].descriptors
    m = _store_roundtrip(real_features["06_3"]).descriptors
    for need in (8, 30, 200):
        ref = screened_ratio_match(q, m, 0.7, False, need, 0.3, 1e-3, kernel="float32")
        got = screened_ratio_match(q, m, 0.7, False, need, 0.3, 1e-3, kernel="int8")
        assert np.array_equal(got[0], ref[0]) and got[1] == ref[1]
    s_ref = sample_ratio_match(q, m, 0.7, 0.3, 0, "float32")
    s_got = sample_ratio_match(q, m, 0.7, 0.3, 0, "int8")
    assert np.array_equal(s_got.query_rows, s_ref.query_rows)
    assert np.array_equal(s_got.match_cols, s_ref.match_cols)
    full = complete_ratio_match(q, m, 0.7, False, 30, 1e-3, s_got, "int8")[0]
    assert np.array_equal(full, ratio_match(q, m, 0.7))


def test_ties_and_ratio_boundary_rows_are_decided_as_float32():
    """Rows built to sit on the decision: duplicate nearest columns (argmax ties), and
    second neighbours placed so that d1 / d2 is within 1e-4 of the ratio, both sides."""
    rng = np.random.default_rng(3)
    d, k = 40, 300
    m = _unit(rng.normal(size=(k, d)))
    m[1] = m[0]  # an exact tie between columns 0 and 1
    rows = []
    for i in range(200):
        j1, j2 = rng.choice(np.arange(2, k), 2, replace=False)
        target = 0.7 * (1.0 + rng.choice([-1e-4, 1e-4, -1e-3, 1e-3, 0.0]))
        # q on the great circle through m[j1] and m[j2]: d1 / d2 = target at angle t
        u, w = m[j1], m[j2] - (m[j2] @ m[j1]) * m[j1]
        w /= np.linalg.norm(w)
        ts = np.linspace(0.0, 1.0, 2001)
        cand = np.cos(ts)[:, None] * u + np.sin(ts)[:, None] * w
        dist = np.linalg.norm(cand[:, None, :] - m[None, [j1, j2], :], axis=2)
        t = np.argmin(np.abs(dist[:, 0] / dist[:, 1] - target))
        rows.append(cand[t])
    rows += [m[0] * 0.9 + 0.1 * _unit(rng.normal(size=(1, d)))[0] for _ in range(20)]
    q = _unit(np.array(rows))
    ref = _same(q, m)
    assert len(ref) > 20
    ratios = np.sort(np.linalg.norm(q[:, None] - m[None], axis=2), axis=1)
    assert np.sum(np.abs(ratios[:, 0] / ratios[:, 1] - 0.7) < 2e-3) >= 50  # on the boundary


@pytest.mark.parametrize("n,k,d,scale", [(0, 50, 40, 1.0), (50, 1, 40, 1.0), (1, 2, 40, 1.0),
                                         (500, 700, 40, 1.0), (300, 400, 128, 1.0),
                                         (200, 300, 40, 3.0), (200, 300, 64, 0.2)])
def test_shapes_and_scales_give_the_float32_pairs(n, k, d, scale):
    rng = np.random.default_rng(n + k + d)
    centres = _unit(rng.normal(size=(k, d)))
    q = centres[rng.integers(0, k, n)] + 0.15 * rng.normal(size=(n, d)) if n else \
        np.zeros((0, d))
    q = _unit(q) * scale if n else q.astype(np.float32)
    _same(q, centres * np.float32(scale))


def test_non_finite_descriptors_are_decided_as_float32():
    rng = np.random.default_rng(8)
    m = _unit(rng.normal(size=(300, 40)))
    q = _unit(m[:100] + 0.05 * rng.normal(size=(100, 40)))
    q[3, 5] = np.nan
    m_bad = m.copy()
    m_bad[7, 0] = np.inf
    with np.errstate(invalid="ignore"):
        for a, b in ((q, m), (_unit(m[:100]), m_bad)):
            assert np.array_equal(ratio_match(a, b, kernel="int8"), ratio_match(a, b))


def test_an_array_changed_in_place_is_quantised_again():
    rng = np.random.default_rng(5)
    m = _unit(rng.normal(size=(400, 40)))
    q = _unit(rng.normal(size=(200, 40)))  # unrelated: every row fails, surely
    assert len(_same(q, m)) < 5
    m[:] = _unit(rng.normal(size=(400, 40)))  # same objects, new contents
    q[:] = _unit(m[200:] + 0.05 * rng.normal(size=(200, 40)))  # now every row matches
    assert len(_same(q, m)) > 150


def test_kernel_names_and_a_missing_onnxruntime(monkeypatch):
    assert MatchingConfig().kernel == "float32"
    assert match_int8.resolve_kernel("int8") == "int8"
    with pytest.raises(ValueError, match="unknown match kernel"):
        match_int8.resolve_kernel("auto")
    with pytest.raises(ValueError):
        MatchingConfig(kernel="fp16")
    monkeypatch.setattr(match_int8, "int8_product", lambda: None)  # as if onnxruntime were absent
    with pytest.raises(RuntimeError, match="onnxruntime"):
        ratio_match(np.eye(4, dtype=np.float32), np.eye(4, dtype=np.float32), kernel="int8")
    assert match_int8.resolve_kernel("float32") == "float32"


def test_detector_walk_keeps_the_same_candidates_with_either_kernel(real_features):
    """Verification through LoopDetector.verify_candidates (screening, walk, RANSAC) on the
    local store: identical candidates, inliers and statuses."""
    from loopclosure.database import PlaceDatabase

    names = list(real_features)
    feats = [real_features[n] for n in names]
    out = {}
    for kernel in ("float32", "int8"):
        cfg = DetectorConfig.model_validate({"matching": {"kernel": kernel}})
        db = PlaceDatabase(1, cfg, 10.0, local_dim=feats[0].descriptors.shape[1])
        for i, lf in enumerate(feats):
            db.push(i, np.ones(1, np.float32), lf)
        det = LoopDetector(cfg, fps=10.0, extractor=object())
        runs = []
        for qi in range(len(feats)):
            hits = [(j, 1.0 - 0.01 * j) for j in range(len(feats)) if j != qi]
            cands, best, _ = det.verify_candidates(feats[qi], hits, database=db)
            runs.append(([(c.index, c.n_matches, c.n_inliers, c.status) for c in cands],
                         None if best is None else best.index))
        out[kernel] = runs
    assert out["int8"] == out["float32"]
    assert any(best is not None for _, best in out["int8"])  # 06_0 <-> 06_3 verify
