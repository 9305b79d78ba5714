"""The embedding API of LoopDetector: save / load, query-only, add-only, remove, timestamps,
exclusion, transactional calls and colour input, on the synthetic corridor of test_detector
(real detector code; features looked up from stand-in images, no CNN)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from test_detector import Corridor, _route
from test_lazy_features import Lookup, _image

from loopclosure.config import DetectorConfig
from loopclosure.detector import LoopDetector
from loopclosure.map_io import MapError


@pytest.fixture(scope="module")
def frames():
    world = Corridor(0)
    return [world.frame(s, y) for s, y in _route()]


def _detector(frames, mode="eager", **config):
    cfg = DetectorConfig.model_validate({"psi_s": 6.0, "local_features": mode, **config})
    return LoopDetector(cfg, fps=10.0, extractor=Lookup(frames))


def _key(r):
    return (r.query_index, r.match_index, r.n_inliers, r.accepted, r.reason,
            [(c.index, c.n_inliers) for c in r.candidates])


@pytest.fixture(scope="module")
def straight(frames):
    det = _detector(frames)
    return [_key(det.process(_image(i), i)) for i in range(len(frames))]


@pytest.mark.parametrize("mode", ["eager", "lazy"])
def test_save_load_round_trip_continues_identically(frames, straight, tmp_path, mode):
    """Save after 110 frames (mid-revisit), load, run the rest: the results equal an
    uninterrupted run's (lazy: deferred frames and their cached PNGs travel too)."""
    det = _detector(frames, mode)
    head = [_key(det.process(_image(i), i)) for i in range(110)]
    det.save(tmp_path / "map")
    again = LoopDetector.load(tmp_path / "map", extractor=Lookup(frames))
    assert again.config == det.config and again.fps == det.fps
    tail = [_key(again.process(_image(i), i)) for i in range(110, len(frames))]
    if mode == "eager":
        reference = straight
    else:
        lazy = _detector(frames, mode)
        reference = [_key(lazy.process(_image(i), i)) for i in range(len(frames))]
    assert head + tail == reference
    assert sum(k[3] for k in tail) >= 30  # not vacuous: the revisit goes on after load
    manifest = json.loads((tmp_path / "map" / "manifest.json").read_text())
    assert manifest["format"] == "fildslam-detector-map" and manifest["version"] == 1


def test_damaged_or_foreign_map_is_named(frames, tmp_path):
    det = _detector(frames)
    for i in range(70):
        det.process(_image(i), i)
    det.save(tmp_path / "map")
    state = tmp_path / "map" / "state.npz"
    state.write_bytes(state.read_bytes()[:-100])  # truncated
    with pytest.raises(MapError, match="state.npz.*truncated"):
        LoopDetector.load(tmp_path / "map", extractor=Lookup(frames))
    with pytest.raises(MapError, match="manifest.json: missing"):
        LoopDetector.load(tmp_path, extractor=Lookup(frames))
    (tmp_path / "manifest.json").write_text('{"format": "something-else"}')
    with pytest.raises(MapError, match="not a fildslam-detector-map"):
        LoopDetector.load(tmp_path, extractor=Lookup(frames))
    with pytest.raises(ValueError, match="no map yet"):
        _detector(frames).save(tmp_path / "empty")


def test_failed_calls_leave_the_state_unchanged(frames, straight):
    det = _detector(frames)
    got = []
    for i in range(len(frames)):
        if i in (80, 120):  # a repeated index, then malformed local features
            with pytest.raises(ValueError, match="already in the detector's map"):
                det.process(_image(i - 1), i - 1)
            g, local = frames[i]
            bad = type(local)(local.keypoints, local.descriptors[:, :20], local.scores)
            with pytest.raises(ValueError, match="descriptors"):
                det.process_features(g, bad, 10_000)
            with pytest.raises(ValueError, match="global descriptor"):
                det.process_features(np.full_like(g, np.nan), local, 10_001)
        got.append(_key(det.process(_image(i), i)))
    assert got == straight


def test_query_changes_nothing_and_finds_the_place(frames, straight):
    det = _detector(frames)
    got = []
    for i in range(len(frames)):
        if i == 130:
            g, local = frames[125]  # a revisit frame, 0.4 m beside its first visit
            assert det.query_features(g, local).match_index == 125  # itself: in the window
            r = det.query_features(g, local, exclude=range(100, 200))
            assert r.accepted and r.reason.startswith("verified (query only")
            assert abs(r.match_index - 45) <= 3  # route: frame 100 + k revisits 20 + k
            r = det.query_features(g, local, exclude=lambda j: j >= 100 or 30 <= j < 60)
            assert r.match_index not in range(30, 60)
        got.append(_key(det.process(_image(i), i)))
    assert got == straight
    assert _detector(frames).query_features(*frames[0]).reason == "the map is empty"


def test_add_only_and_remove(frames):
    det = _detector(frames)
    for i in range(100):  # the first traversal added without queries
        det.add_features(*frames[i], i)
    r = det.query_features(*frames[130])
    assert r.accepted and abs(r.match_index - 50) <= 3
    for j in range(40, 61):
        det.remove(j)
    r = det.query_features(*frames[130])
    assert r.match_index is None or r.match_index not in range(40, 61)
    assert all(c.index not in range(40, 61) for c in r.candidates)
    with pytest.raises(KeyError, match="not in the detector's map"):
        det.remove(50)


def test_keyframe_ids_need_not_be_consecutive(frames, straight):
    """A SLAM system's keyframe ids 1000, 1010, ...: the temporal check counts map frames,
    not id differences, so every decision equals the run with ids 0, 1, 2 (the tolerance of
    5 used to read as half a keyframe, and no loop was ever accepted); ids outside 0..2^63-1
    (hnswlib's labels are unsigned) are refused before anything changes."""
    det = _detector(frames)
    spaced = [det.process(_image(i), 1000 + 10 * i) for i in range(len(frames))]
    mapped = [(r.query_index, None if r.match_index is None else 1000 + 10 * r.match_index,
               r.n_inliers, r.accepted) for r in straight_results(frames)]
    assert [(r.query_index, r.match_index, r.n_inliers, r.accepted) for r in spaced] == [
        (1000 + 10 * q, m, n, a) for q, m, n, a in mapped]
    assert sum(r.accepted for r in spaced) >= 30
    assert all(r.match_rank == (r.match_index - 1000) // 10 for r in spaced if r.accepted)
    for bad in (-4, 2**63):
        with pytest.raises(ValueError, match="outside 0..2"):
            det.add_features(*frames[0], bad)
    assert len(det.database) + len(det.database.fifo_ids) == len(frames)


def straight_results(frames):
    det = _detector(frames)
    return [det.process(_image(i), i) for i in range(len(frames))]


def test_unnormalised_local_descriptors_are_refused(frames):
    """Raw descriptor values (e.g. SIFT's 0..255) would saturate the int8 store and match
    nothing without an error."""
    from loopclosure.types import LocalFeatures

    det = _detector(frames)
    g, local = frames[0]
    raw = LocalFeatures(keypoints=local.keypoints, descriptors=local.descriptors * 200,
                        scores=local.scores)
    with pytest.raises(ValueError, match="L2-normalised"):
        det.add_features(g, raw, 0)
    det.add_features(g, local, 0)
    with pytest.raises(ValueError, match="L2-normalised"):
        det.query_features(g, raw)


def test_window_in_seconds_from_timestamps(frames):
    """Irregular times (10 Hz, then 2 Hz, then 10 Hz): a candidate is always >= psi = 6 s
    older than its query by the frames' own times, and older frames do become candidates."""
    times = np.concatenate([np.arange(60) * 0.1, 6.0 + np.arange(1, 41) * 0.5,
                            26.0 + np.arange(1, 61) * 0.1])
    det = _detector(frames)
    results = [det.process(_image(i), i, timestamp=t) for i, t in enumerate(times)]
    pairs = [(r.query_index, c.index) for r in results for c in r.candidates]
    assert pairs and all(times[q] - times[m] >= 6.0 - 1e-9 for q, m in pairs)
    assert any(times[q] - times[m] < 6.5 for q, m in pairs)  # the window edge is used
    assert sum(r.accepted for r in results) >= 30
    with pytest.raises(ValueError, match="before the previous frame"):
        det.process(_image(0), 500, timestamp=1.0)
    with pytest.raises(ValueError, match="every frame or for none"):
        det.process(_image(0), 501)


def test_exclusion_keeps_frames_out_of_a_query(frames):
    det = _detector(frames)
    results = []
    for i in range(len(frames)):
        excluded = set(range(i - 100, i - 60)) if i >= 100 else set()
        results.append(det.process(_image(i), i, exclude=excluded))
    for r in results[100:]:
        assert all(not (r.query_index - 100 <= c.index < r.query_index - 60)
                   for c in r.candidates)
    det2 = _detector(frames)
    for i in range(len(frames)):
        r = det2.process(_image(i), i, exclude=lambda j: j % 2 == 0)
        assert all(c.index % 2 for c in r.candidates)


def test_colour_images_give_the_grey_result(frames):
    grey, colour = _detector(frames), _detector(frames)
    for i in range(90):
        a = grey.process(_image(i), i)
        b = colour.process(cv2.cvtColor(_image(i), cv2.COLOR_GRAY2BGR), i)
        assert _key(a) == _key(b)
    with pytest.raises(ValueError, match="grey uint8"):
        grey.process(np.zeros((8, 8, 2), np.uint8), 1000)


def test_relative_rule_holds_each_query_to_its_reference_and_survives_save_load(frames,
                                                                                 tmp_path):
    """acceptance.rule relative: a query with candidates is verified against the frame
    0.5 s (5 frames) before it, and held to tau_q = relative_tau(k_ref); the reference lives
    in the non-search window, so a saved and loaded detector continues identically."""
    from loopclosure.decision import relative_tau

    rel = {"acceptance": {"rule": "relative"}}
    det = _detector(frames, **rel)
    results = [det.process(_image(i), i) for i in range(len(frames))]
    queried = [r for r in results if r.candidates]
    assert queried and all(r.reference_inliers is not None for r in queried)
    assert all(r.tau == relative_tau(det.config, r.reference_inliers) for r in queried)
    assert all(r.reference_inliers is None for r in results if not r.candidates)
    assert sum(r.accepted for r in results) >= 30
    for r in queried:
        if r.match_index is not None and r.n_inliers < r.tau:
            assert not r.accepted and f"tau={r.tau}" in r.reason
    head = _detector(frames, **rel)
    first = [_key(head.process(_image(i), i)) for i in range(110)]
    head.save(tmp_path / "map")
    again = LoopDetector.load(tmp_path / "map", extractor=Lookup(frames))
    rest = [_key(again.process(_image(i), i)) for i in range(110, len(frames))]
    assert first + rest == [_key(r) for r in results]
