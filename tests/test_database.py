"""PlaceDatabase: window semantics, exact retrieval, growth, compact store, save/load."""

from __future__ import annotations

import numpy as np
import pytest

from loopclosure.config import DetectorConfig, HnswConfig, StoreConfig
from loopclosure.database import PlaceDatabase
from loopclosure.local_store import LocalStore
from loopclosure.types import LocalFeatures


def _unit(rng, n, d):
    x = rng.normal(size=(n, d)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def _local(rng, n=50, d=40, w=640, h=480, half=True):
    kp = rng.uniform(0, [w, h], (n, 2))
    kp = np.round(kp * 2) / 2 if half else kp
    return LocalFeatures(kp.astype(np.float32), _unit(rng, n, d), rng.uniform(0, 100, n).astype(np.float32))


def _config(**kw):
    return DetectorConfig(hnsw=HnswConfig(initial_capacity=4), **kw)


def test_fifo_window_hides_recent_frames():
    """With N_non = psi * fps frames, query i only ever sees frames j <= i - N_non."""
    rng = np.random.default_rng(0)
    cfg = _config(psi_s=1.0)  # fps 5 -> window 5 frames
    db = PlaceDatabase(16, cfg, fps=5.0)
    assert db.window == 5
    vecs = _unit(rng, 40, 16)
    for i, v in enumerate(vecs):
        db.release()
        searchable = set(db._index.get_ids_list()) if len(db) else set()
        assert searchable == set(range(i - 5 + 1))
        hits = db.search(v, 100)
        assert all(i - j >= 5 for j, _ in hits)
        db.push(i, v, None)
    assert db.fifo_ids == list(range(35, 40))


def test_search_returns_exact_neighbour_and_cosine_similarity():
    """Grows past the initial capacity (resize_index) and still finds the true neighbour."""
    rng = np.random.default_rng(1)
    db = PlaceDatabase(32, _config(psi_s=0.0), fps=10.0)
    vecs = _unit(rng, 300, 32)
    for i, v in enumerate(vecs):
        db.push(i, v, None)
        db.release()
    assert len(db) == 300 and db._index.get_max_elements() >= 300
    q = vecs[123] + 0.05 * _unit(rng, 1, 32)[0]
    hits = db.search(q, 5)
    assert hits[0][0] == 123
    brute = vecs @ (q / np.linalg.norm(q))
    assert [h[0] for h in hits] == list(np.argsort(-brute)[:5])
    assert np.allclose([h[1] for h in hits], np.sort(brute)[::-1][:5], atol=1e-5)


def test_bad_global_descriptor_is_rejected():
    db = PlaceDatabase(8, _config(), fps=10.0)
    with pytest.raises(ValueError, match="shape"):
        db.push(0, np.ones(9, np.float32), None)
    with pytest.raises(ValueError, match="NaN"):
        db.push(0, np.full(8, np.nan, np.float32), None)


@pytest.mark.parametrize("dtype", ["float16", "int8"])
def test_local_store_round_trip_and_budget(dtype):
    rng = np.random.default_rng(2)
    store = LocalStore(StoreConfig(dtype=dtype), dim=40)
    feats = _local(rng, n=2000)
    nbytes = store.put(7, feats)
    assert nbytes <= 65536
    back = store.get(7)
    expected_n = 762 if dtype == "float16" else 1424
    assert len(back) == store.max_features == expected_n
    keep = np.sort(np.argsort(-feats.scores)[:expected_n])
    # Half-integer keypoints are stored exactly; descriptors within quantisation error.
    assert np.array_equal(back.keypoints, feats.keypoints[keep])
    tol = 1e-3 if dtype == "float16" else 2e-2
    assert np.abs(back.descriptors - feats.descriptors[keep]).max() < tol
    assert np.allclose(back.scores, feats.scores[keep], rtol=1e-3)
    assert back.descriptors.dtype == np.float32


def test_subpixel_keypoints_round_to_quarter_pixel():
    rng = np.random.default_rng(3)
    store = LocalStore(StoreConfig(), dim=40)
    feats = _local(rng, n=100, half=False)
    store.put(0, feats)
    assert np.abs(store.get(0).keypoints - feats.keypoints).max() <= 0.25 + 1e-4


def test_store_rejects_malformed_features():
    store = LocalStore(StoreConfig(), dim=40)
    rng = np.random.default_rng(4)
    bad = _local(rng, n=10)
    bad.descriptors[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        store.put(0, bad)
    with pytest.raises(ValueError, match="descriptors"):
        store.put(1, LocalFeatures(np.zeros((3, 2)), np.zeros((3, 32)), np.zeros(3)))


def test_save_load_round_trip_restores_ef_and_state(tmp_path):
    rng = np.random.default_rng(5)
    cfg = _config(psi_s=1.0, store=StoreConfig(folder=tmp_path / "store"))
    db = PlaceDatabase(16, cfg, fps=4.0)
    vecs = _unit(rng, 30, 16)
    locals_ = [_local(rng, n=20) for _ in range(30)]
    for i in range(30):
        db.release()
        db.push(i, vecs[i], locals_[i])
    db.save(tmp_path / "db")
    cfg2 = _config(psi_s=1.0)
    loaded = PlaceDatabase.load(tmp_path / "db", cfg2)
    assert loaded.ef == cfg2.hnsw.ef_search == 40  # hnswlib's load_index resets ef to 10
    assert len(loaded) == len(db) and loaded.fifo_ids == db.fifo_ids
    assert loaded.search(vecs[3], 3) == db.search(vecs[3], 3)
    for i in (0, 29):
        assert np.array_equal(loaded.local(i).keypoints, locals_[i].keypoints)
        assert np.allclose(loaded.local(i).descriptors, db.local(i).descriptors)
    # the loaded database keeps working: next release adds the oldest FIFO frame
    assert loaded.release() == [db.fifo_ids[0]]


def test_load_missing_files_names_them(tmp_path):
    with pytest.raises(ValueError, match="hnsw.bin"):
        PlaceDatabase.load(tmp_path, _config())


# --------------------------------------------------------------------- lazy-mode storage


def test_similarity_stats_match_brute_force_and_sample_when_full(tmp_path):
    rng = np.random.default_rng(6)
    cfg = DetectorConfig(psi_s=0.0, lazy={"reservoir": 16})
    db = PlaceDatabase(8, cfg, fps=10.0)
    vecs = _unit(rng, 40, 8)
    q = _unit(rng, 1, 8)[0]
    assert db.similarity_stats(q) is None  # nothing searchable yet
    for i in range(10):
        db.push(i, vecs[i], None)
        db.release()
    sims = vecs[:10] @ q  # fewer frames than the reservoir: every frame is in it
    assert np.allclose(db.similarity_stats(q), (sims.mean(), sims.std()), atol=1e-6)
    for i in range(10, 40):
        db.push(i, vecs[i], None)
        db.release()
    # full reservoir: 16 distinct searchable frames, the same sample for the same seed
    mean, std = db.similarity_stats(q)
    members = [i for i in range(40) if np.any(np.all(np.isclose(db._reservoir, vecs[i]), axis=1))]
    assert len(members) == 16
    assert np.isclose(mean, (vecs[members] @ q).mean(), atol=1e-6)
    db2 = PlaceDatabase(8, cfg, fps=10.0)
    for i in range(40):
        db2.push(i, vecs[i], None)
        db2.release()
    assert db2.similarity_stats(q) == (mean, std)
    # a removed frame leaves the sample: the statistics are those of the other members
    gone = members[3]
    db.remove(gone)
    rest = [i for i in members if i != gone]
    assert np.allclose(db.similarity_stats(q), ((vecs[rest] @ q).mean(), (vecs[rest] @ q).std()),
                       atol=1e-6)
    db.save(tmp_path / "db")  # and stays out after a save and load
    assert np.allclose(PlaceDatabase.load(tmp_path / "db", cfg).similarity_stats(q),
                       db.similarity_stats(q), atol=0)


def test_global_only_frames_get_local_features_later(tmp_path):
    rng = np.random.default_rng(7)
    cfg = _config(psi_s=0.0)
    db = PlaceDatabase(8, cfg, fps=10.0)
    db.push(0, _unit(rng, 1, 8)[0], None)
    assert not db.has_local(0)
    with pytest.raises(KeyError, match="frame 0"):
        db.local(0)
    feats = _local(rng, n=30)
    assert db.put_local(0, feats) == 30 * 46
    assert db.has_local(0) and np.array_equal(db.local(0).keypoints, feats.keypoints)
    with pytest.raises(ValueError, match="already stored"):
        db.put_local(0, feats)



def test_reservoir_survives_save_and_load(tmp_path):
    rng = np.random.default_rng(9)
    cfg = DetectorConfig(psi_s=0.0, lazy={"reservoir": 8}, hnsw=HnswConfig(initial_capacity=4))
    db = PlaceDatabase(8, cfg, fps=10.0)
    vecs = _unit(rng, 30, 8)
    for i in range(20):
        db.push(i, vecs[i], None)
        db.release()
    db.save(tmp_path / "db")
    loaded = PlaceDatabase.load(tmp_path / "db", cfg)
    q = _unit(rng, 1, 8)[0]
    assert loaded.similarity_stats(q) == db.similarity_stats(q) is not None
    for i in range(20, 30):  # the sampling continues identically (rng state restored)
        for d in (db, loaded):
            d.push(i, vecs[i], None)
            d.release()
    assert np.array_equal(loaded._reservoir, db._reservoir)


def test_image_cache_is_lossless_and_bounded():
    from loopclosure.image_cache import ImageCache, image_checksum

    rng = np.random.default_rng(8)
    images = [rng.integers(0, 256, (48, 64)).astype(np.uint8) for _ in range(6)]
    one = len(__import__("cv2").imencode(".png", images[0])[1])
    cache = ImageCache(max_bytes=int(2.5 * one))
    evicted = []
    for i, img in enumerate(images):
        evicted += cache.put(i, img)
    assert [i for i, _ in evicted] == [0, 1, 2, 3]  # oldest first, two frames fit
    for i, pixels in evicted:
        assert np.array_equal(pixels, images[i])
    assert len(cache) == 2 and 4 in cache and cache.n_evicted == 4
    assert cache.nbytes <= cache.max_bytes and cache.peak_bytes > cache.nbytes
    assert np.array_equal(cache.pop(5), images[5]) and image_checksum(images[5]) == \
        image_checksum(images[5].copy())
    assert image_checksum(images[4]) != image_checksum(images[5])
    with pytest.raises(ValueError, match="positive"):
        ImageCache(0)
