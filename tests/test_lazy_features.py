"""Lazy local features: the same accepted loops as the eager detector with fewer local passes.

Fast tests run the detector's real code on the synthetic corridor of test_detector through an
extractor that looks precomputed features up from tiny stand-in images (so the CNN is not
needed); the slow tests run the CNN on the synthetic town and on the KITTI snippets.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import shared_path
from test_detector import Corridor, _route

from loopclosure.config import DetectorConfig
from loopclosure.detector import LoopDetector


def _image(i: int) -> np.ndarray:
    """A distinct 8 x 8 stand-in image carrying its frame number in the first pixels."""
    img = np.random.default_rng(i).integers(0, 256, (8, 8)).astype(np.uint8)
    img[0, :2] = [i % 256, i // 256]
    return img


class Lookup:
    """Extractor returning precomputed features for stand-in images; counts local passes."""

    local_dim = 40

    def __init__(self, frames):
        self.frames = frames
        self.local_calls: list[int] = []

    @staticmethod
    def _index(img) -> int:
        return int(img[0, 0]) + 256 * int(img[0, 1])

    def extract_global(self, img):
        return self.frames[self._index(img)][0]

    def extract_local(self, img):
        self.local_calls.append(self._index(img))
        return self.frames[self._index(img)][1]


@pytest.fixture(scope="module")
def corridor_frames():
    world = Corridor(0)
    return [world.frame(s, y) for s, y in _route()]


def _run(frames, mode, provider=False, **config):
    ext = Lookup(frames)
    cfg = DetectorConfig.model_validate({"psi_s": 6.0, "local_features": mode, **config})
    det = LoopDetector(cfg, fps=10.0, extractor=ext,
                       image_provider=_image if provider else None)
    results = [det.process(_image(i), i) for i in range(len(frames))]
    return det, ext, results


def _summary(results):
    accepted = [(r.query_index, r.match_index, r.n_inliers) for r in results if r.accepted]
    verified = [(r.query_index, r.match_index, r.n_inliers) for r in results
                if r.n_inliers >= 30]
    return accepted, verified


@pytest.fixture(scope="module")
def eager(corridor_frames):
    return _run(corridor_frames, "eager")


@pytest.mark.parametrize("provider", [False, True], ids=["png-cache", "provider"])
def test_lazy_gives_the_eager_loops_with_fewer_local_passes(corridor_frames, eager, provider):
    _, ext_e, res_e = eager
    det, ext, res = _run(corridor_frames, "lazy", provider=provider)
    assert _summary(res) == _summary(res_e)
    assert len(_summary(res)[0]) >= 40  # not vacuous: the revisit is found
    c = det.counts
    assert len(ext_e.local_calls) == c.frames == 160
    assert len(ext.local_calls) == c.passes == c.at_query + c.deferred + c.evicted
    assert len(set(ext.local_calls)) == len(ext.local_calls)  # each frame at most once
    # the first 60 frames (window 6 s) have no candidate; never-needed frames stay pending
    assert not any(r.local_computed for r in res[:60])
    assert c.pending == 160 - c.passes > 0 and c.saved_fraction == pytest.approx(c.pending / 160)
    deferred = [j for r in res for j in r.deferred]
    assert sorted(deferred) == sorted(set(deferred)) and len(deferred) == c.deferred > 0
    for r in res:  # a stored frame is computed before its first comparison
        assert all(j < r.query_index for j in r.deferred)
    if provider:
        assert det.image_cache is None
    else:
        assert det.image_cache.peak_bytes > 0 and len(det.image_cache) == c.pending


def test_bounded_cache_evicts_by_running_the_local_pass(corridor_frames, eager):
    _, _, res_e = eager
    one_png_mb = 200 / 2**20  # a stand-in PNG is ~130-150 bytes: the cache holds one
    det, ext, res = _run(corridor_frames, "lazy", lazy={"cache_max_mb": one_png_mb})
    assert _summary(res) == _summary(res_e)
    assert det.counts.evicted > 50 and det.image_cache.n_evicted == det.counts.evicted
    assert len(det.image_cache) <= 1
    assert len(set(ext.local_calls)) == len(ext.local_calls)


class _NoDim:
    """An extractor with the two passes only (no `local_dim` attribute)."""

    def __init__(self, frames):
        self.inner = Lookup(frames)
        self.local_calls = self.inner.local_calls

    def extract_global(self, img):
        return self.inner.extract_global(img)

    def extract_local(self, img):
        return self.inner.extract_local(img)


def test_extractor_without_local_dim_runs_the_first_pass(corridor_frames, eager):
    """An extractor that does not expose local_dim: lazy learns it from frame 0's pass."""
    ext = _NoDim(corridor_frames)
    det = LoopDetector(DetectorConfig(psi_s=6.0, local_features="lazy"), fps=10.0, extractor=ext)
    res = [det.process(_image(i), i) for i in range(len(corridor_frames))]
    assert ext.local_calls[0] == 0 and res[0].local_computed
    assert _summary(res) == _summary(eager[2])


def test_lazy_gives_the_eager_loops_under_the_relative_rule(corridor_frames):
    """The relative rule's reference frame (0.5 s back) gets its deferred local pass when a
    query needs it, so lazy keeps eager's decisions and thresholds."""
    rel = {"acceptance": {"rule": "relative"}}
    _, _, res_e = _run(corridor_frames, "eager", **rel)
    det, _, res_l = _run(corridor_frames, "lazy", **rel)
    assert _summary(res_l) == _summary(res_e)
    assert [(r.reference_inliers, r.tau) for r in res_l if r.local_computed] == \
        [(r.reference_inliers, r.tau) for r in res_e if r.query_index in
         {q.query_index for q in res_l if q.local_computed}]
    assert sum(r.reference_inliers is not None for r in res_l) > 50
    assert det.counts.passes < len(corridor_frames)


def test_lazy_is_deterministic(corridor_frames):
    a = _run(corridor_frames, "lazy")
    b = _run(corridor_frames, "lazy")
    assert a[1].local_calls == b[1].local_calls
    assert [(r.query_index, r.match_index, r.n_inliers, r.reason) for r in a[2]] == \
        [(r.query_index, r.match_index, r.n_inliers, r.reason) for r in b[2]]


def test_floor_defers_queries_below_it(corridor_frames):
    det, ext, res = _run(corridor_frames, "lazy", lazy={"z_floor": 50.0})
    # query 60 sees one searchable frame: no z yet, so it runs (and computes frame 0)
    assert ext.local_calls == [60, 0] and det.counts.passes == 2
    assert res[60].z_max == np.inf and res[60].deferred == [0]
    assert not any(r.accepted for r in res)
    searched = [r for r in res[61:] if r.candidates]
    assert searched and all("similarity floor" in r.reason and not r.local_computed
                            for r in searched)
    for r in searched:
        assert r.z_max < 50.0 and all(c.status.startswith("not matched") for c in r.candidates)


def test_z_score_is_relative_to_the_query_and_the_database(corridor_frames):
    """z = (s_best - mean) / std over the reservoir (all searchable frames here)."""
    _, _, res = _run(corridor_frames[:100], "lazy", lazy={"reservoir": 512})
    g = np.stack([f[0] for f in corridor_frames[:100]])
    for r in res[62:100:7]:
        n = r.query_index - 60 + 1  # searchable frames at this query (window 60)
        sims = g[:n] @ g[r.query_index]
        best = max(c.similarity for c in r.candidates)
        z = (best - sims.mean()) / sims.std()
        assert r.z_max == pytest.approx(z, abs=1e-4)


def test_provider_returning_another_image_is_an_error(corridor_frames):
    ext = Lookup(corridor_frames)
    cfg = DetectorConfig(psi_s=6.0, local_features="lazy")
    wrong = lambda i: _image(i + 1)
    det = LoopDetector(cfg, fps=10.0, extractor=ext, image_provider=wrong)
    with pytest.raises(ValueError, match="different image for frame"):
        for i in range(len(corridor_frames)):
            det.process(_image(i), i)


# ------------------------------------------------------------------ the CNN, real images


class _GlobalMemo:
    """The real extractor, global descriptors memoised by pixels (local passes are not)."""

    def __init__(self, inner):
        self.inner, self.local_dim, self._g, self.local_calls = inner, inner.local_dim, {}, 0

    def extract_global(self, img):
        key = img.tobytes()
        if key not in self._g:
            self._g[key] = self.inner.extract_global(img)
        return self._g[key]

    def extract_local(self, img):
        self.local_calls += 1
        return self.inner.extract_local(img)


@pytest.fixture(scope="module")
def cnn():
    import torch

    from loopclosure.features import build_extractor

    torch.set_num_threads(1)
    return build_extractor(DetectorConfig().features)


def _cnn_runs(cnn, images, fps, provider, **config):
    memo = _GlobalMemo(cnn)
    out = {}
    for mode in ("eager", "lazy"):
        memo.local_calls = 0
        cfg = DetectorConfig.model_validate({"local_features": mode, **config})
        det = LoopDetector(cfg, fps=fps, extractor=memo,
                           image_provider=provider if mode == "lazy" else None)
        res = [det.process(img, i) for i, img in images]
        out[mode] = (_summary(res), det.counts, memo.local_calls)
    return out


@pytest.mark.slow
def test_lazy_equals_eager_on_the_synthetic_town(synthetic_kitti, cnn):
    """CNN features on the 520-frame test town (every 3rd frame, psi 40 s as in
    test_detector): deferred frames are re-read through the sequence as image provider."""
    from slam.datasets.factory import load_sequence

    seq = load_sequence("kitti", synthetic_kitti, sequence="00")
    images = [(i, seq[i].left) for i in range(0, len(seq), 3)]
    runs = _cnn_runs(cnn, images, seq.fps / 3, lambda i: seq[i].left)
    (acc_e, ver_e), _, calls_e = runs["eager"]
    (acc_l, ver_l), counts_l, calls_l = runs["lazy"]
    print(f"synthetic town: {len(acc_e)} accepted loops; local passes eager {calls_e}, "
          f"lazy {calls_l} ({counts_l}); saved {counts_l.saved_fraction:.3f}")
    assert acc_l == acc_e and ver_l == ver_e
    assert len(acc_e) >= 10
    assert calls_e == len(images) and calls_l == counts_l.passes < 0.7 * len(images)


@pytest.mark.slow
def test_lazy_equals_eager_on_kitti_snippets(cnn):
    """KITTI seq1, every 5th frame, window of 2 processed frames (test_detector's
    short-window run: every verified pair there is true geometry)."""
    import cv2

    root = shared_path("kitti_stereo_snippets", "seq1")
    files = sorted((root / "image_l").glob("*.png"))
    images = [(i, cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)) for i, f in enumerate(files)][::5]
    runs = _cnn_runs(cnn, images, 2.0, None, psi_s=1.0)
    (acc_e, ver_e), _, calls_e = runs["eager"]
    (acc_l, ver_l), counts_l, calls_l = runs["lazy"]
    print(f"KITTI seq1 short window: verified {len(ver_e)}; local passes eager {calls_e}, "
          f"lazy {calls_l} ({counts_l})")
    assert acc_l == acc_e and ver_l == ver_e and len(ver_e) >= 2
    assert calls_l == counts_l.passes <= calls_e


def test_lazy_map_saved_with_a_provider_needs_one_to_load(corridor_frames, tmp_path):
    """Its deferred frames' pixels come from the provider, not the map: loaded without one,
    the first query needing them used to fail with a bare KeyError."""
    from loopclosure.map_io import MapError

    det = LoopDetector(DetectorConfig.model_validate({"psi_s": 6.0, "local_features": "lazy"}),
                       fps=10.0, extractor=Lookup(corridor_frames), image_provider=_image)
    for i in range(40):
        det.process(_image(i), i)
    assert det.counts.pending > 0  # not vacuous: frames wait for their local pass
    det.save(tmp_path / "map")
    with pytest.raises(MapError, match="load it with one"):
        LoopDetector.load(tmp_path / "map", extractor=Lookup(corridor_frames))
    again = LoopDetector.load(tmp_path / "map", extractor=Lookup(corridor_frames),
                              image_provider=_image)
    assert again.counts.pending == det.counts.pending
