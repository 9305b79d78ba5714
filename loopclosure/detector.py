"""LoopDetector: FILD++ Algorithm 1, one frame at a time.

Per query i: extract global + local features; release frames that left the non-search window
from the FIFO into HNSW; retrieve the top-n neighbours; ratio-test matching + RANSAC F per
candidate; the candidate with most inliers is "verified" when it has >= tau inliers; then the
temporal consistency check; finally push query i into the FIFO.

Verification (the walk: `loopclosure.walk`). RANSAC runs only where it can matter: a
candidate needs >= `ransac_min_matches` (default tau) ratio-test matches, and more matches
than the best candidate so far has inliers (inliers <= matches; a tie is kept by the more
similar candidate, as in global-similarity order), so the kept candidate and every
decision equal those of verifying all. Row screening (`screen_fraction`, on by default)
first matches a seeded sample of the query's features against every candidate, then
completes them in order of sampled matches (ties by similarity): the strongest first raises
what the others need, and a candidate whose sample shows it is unlikely to reach that is
dropped; one that would have reached it is dropped with probability <= `screen_alpha`
(verification.py). Without screening the order is the similarity order.
`early_stop_tau_factor` (off by default, as the paper) stops once a candidate has that many
times tau inliers, in the order of the walk.

Temporal check: `loopclosure.decision` (the same rule as `evaluation.temporal_scores`, so a
PR sweep over tau reproduces the detector's decisions).

Lazy local features (`local_features: lazy`): the local pass (the costly CNN pass) runs for a
query only when it has candidates and, if `lazy.z_floor` is set, when its best candidate's
normalised global similarity z = (s - mean) / std reaches the floor (mean and std of the
query's similarities to a reservoir sample of the database); otherwise the frame is stored
global-only and its verdict is "not verified", as eager's is when no candidate reaches tau.
A stored frame's local features are computed when it first becomes a candidate, from
`image_provider(index)` (checked against a CRC of the pixels seen) or, without one, from a
bounded lossless PNG cache (a frame leaving the cache gets its local pass then). Local
features depend only on the image, so the accepted loops equal eager's whenever the floor
(off by default) passes every query eager verifies.

Embedding: `timestamp` (seconds, non-decreasing; all frames or none) makes the non-search
window psi seconds of the frames' own times (keyframe streams, variable rates) instead of
psi x fps frames; `exclude` (frame indices or a predicate) keeps frames the caller considers
too close in its own graph out of a query. `query` verifies without inserting
(relocalisation; no temporal check), `add` inserts without querying, `remove` forgets a
frame. Every call validates first and changes the detector's state only after everything
that can fail has run: a failed call leaves it as it was. `save` / `load`:
`loopclosure.map_io`.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Callable, Collection

import cv2
import numpy as np

from loopclosure.config import DetectorConfig
from loopclosure.database import PlaceDatabase, _check_global
from loopclosure.decision import decide, relative_tau
from loopclosure.image_cache import ImageCache, image_checksum
from loopclosure.match_product import prepare as prepare_product
from loopclosure.types import Candidate, LocalFeatures, LocalPassCounts, LoopResult
from loopclosure.verification import verify
from loopclosure.walk import verification_walk

log = logging.getLogger(__name__)

STAGES = ("global", "local", "deferred", "add", "search", "match", "ransac", "total")
ImageProvider = Callable[[int], np.ndarray]


def _check_image(image: np.ndarray, index: int | str) -> np.ndarray:
    """A grey uint8 H x W image; BGR / BGRA colour (H x W x 3|4) is converted to grey."""
    image = np.asarray(image)
    if image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] in (3, 4):
        code = cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        image = cv2.cvtColor(np.ascontiguousarray(image), code)
    if image.dtype != np.uint8 or image.ndim != 2 or min(image.shape) < 8:
        raise ValueError(
            f"frame {index}: expected a grey uint8 H x W (or BGR H x W x 3) image, got "
            f"{image.dtype} {image.shape}"
        )
    return image


Exclude = Collection[int] | Callable[[int], bool] | None


class LoopDetector:
    """Incremental loop-closure detector over a stream of frames.

    Frames must be undistorted (pinhole): verification fits a fundamental matrix, which lens
    distortion breaks (fildslam's loaders undistort raw EuRoC, Kalibr and OpenCV cameras; on
    a strong lens's raw frames the inliers bunch up, docs/RESULTS.md "EuRoC through the
    product's loader").
    image_provider: optional random access to past frames (index -> the grey image given to
    `process`) for lazy local features; without it the detector caches PNG copies.
    """

    def __init__(self, config: DetectorConfig, fps: float, extractor=None,
                 image_provider: ImageProvider | None = None):
        self.config = config
        self.fps = float(fps)
        if extractor is None:
            from loopclosure.features import build_extractor

            extractor = build_extractor(config.features)
        self.extractor = extractor
        prepare_product()  # not in the first query's match time
        self.image_provider = image_provider
        self.lazy = config.local_features == "lazy"
        self._db: PlaceDatabase | None = None
        self._history: deque[tuple[int, int]] = deque(maxlen=max(config.temporal.beta - 1, 1))
        self._pending: dict[int, int] = {}  # frame -> pixel CRC, local pass deferred
        self._deferred_now: set[int] = set()  # frames given local features this query
        self._cache: ImageCache | None = None
        if self.lazy and image_provider is None:
            self._cache = ImageCache(int(config.lazy.cache_max_mb * 2**20))
        self.counts = LocalPassCounts()
        self._timed: bool | None = None  # frames come with timestamps (decided by the first)
        self._last_time: float | None = None

    def save(self, folder) -> None:
        """Write the map (graph, FIFO, local store, history, config): `loopclosure.map_io`."""
        from loopclosure.map_io import save_detector

        save_detector(self, folder)

    @classmethod
    def load(cls, folder, extractor=None, image_provider=None) -> LoopDetector:
        """A detector in the state a `save` wrote (config and fps from the map)."""
        from loopclosure.map_io import load_detector

        return load_detector(folder, extractor=extractor, image_provider=image_provider)

    def new_session(self) -> None:
        """Start another session on this map (multi-session): the frames still waiting in
        the non-search window become searchable now (the window is about one session's own
        recent frames), the temporal history is cleared and the timestamps start afresh."""
        if self._db is not None:
            self._db.release(len(self._db.fifo_entries()))
        self._history.clear()
        self._last_time = None

    @property
    def database(self) -> PlaceDatabase | None:
        return self._db

    @property
    def image_cache(self) -> ImageCache | None:
        return self._cache

    def _database(self, dim: int, local_dim: int) -> PlaceDatabase:
        """The database, or a new one (kept only when the call commits)."""
        if self._db is None:
            return PlaceDatabase(dim, self.config, self.fps, local_dim=local_dim)
        if self._db.dim != dim:
            raise ValueError(f"global descriptor dim {dim} != database dim {self._db.dim}")
        return self._db

    def _check_new_frame(self, index: int, timestamp: float | None) -> float | None:
        """Validate a frame to insert: an unused id in 0..2^63-1 (hnswlib labels are
        unsigned), timestamps all-or-none, non-decreasing."""
        if not 0 <= index < 2**63:
            raise ValueError(f"frame id {index} is outside 0..2^63-1")
        if (self._db is not None and index in self._db) or index in self._pending:
            raise ValueError(f"frame {index} is already in the detector's map")
        if self._timed is not None and self._timed != (timestamp is not None):
            raise ValueError(f"frame {index}: timestamps must be given for every frame or for "
                             "none (the first frame decided)")
        if timestamp is None:
            return None
        t = float(timestamp)
        if not np.isfinite(t):
            raise ValueError(f"frame {index}: timestamp {timestamp} is not finite")
        if self._last_time is not None and t < self._last_time:
            raise ValueError(f"frame {index}: timestamp {t} is before the previous frame's "
                             f"{self._last_time}")
        return t

    def _commit_frame(self, db: PlaceDatabase, n_due: int, index: int, global_desc,
                      local: LocalFeatures | None, t: float | None) -> None:
        """Apply one frame's insertion: release the due frames, push it."""
        self._db = db
        db.release(n_due)
        db.push(index, global_desc, local, t)
        self._timed = t is not None
        self._last_time = t if t is not None else self._last_time

    # ------------------------------------------------------------------ entry points
    def process(self, image: np.ndarray, index: int, timestamp: float | None = None,
                exclude: Exclude = None) -> LoopResult:
        """Run Algorithm 1 on one grey (or BGR) image with frame number `index`."""
        image = _check_image(image, index)
        self._check_new_frame(int(index), timestamp)
        t0 = time.perf_counter()
        global_desc = self.extractor.extract_global(image)
        t1 = time.perf_counter()
        result = self._run(global_desc, index, image=image, timestamp=timestamp,
                           exclude=exclude)
        result.timings_ms["global"] = (t1 - t0) * 1e3
        result.timings_ms["total"] += (t1 - t0) * 1e3
        return result

    def process_global(self, global_desc: np.ndarray, image: np.ndarray, index: int,
                       global_ms: float = 0.0, timestamp: float | None = None,
                       exclude: Exclude = None) -> LoopResult:
        """Algorithm 1 from a global descriptor computed elsewhere (a pipeline computes it in
        an earlier stage, on another core): the local pass runs here, or is deferred (lazy).
        Same result as `process(image, index)`; `global_ms` is recorded as its timing."""
        image = _check_image(image, index)
        result = self._run(global_desc, index, image=image, timestamp=timestamp,
                           exclude=exclude)
        result.timings_ms["global"] = float(global_ms)
        result.timings_ms["total"] += float(global_ms)
        return result

    def process_features(
        self, global_desc: np.ndarray, local: LocalFeatures, index: int,
        timestamp: float | None = None, exclude: Exclude = None,
    ) -> LoopResult:
        """Algorithm 1 from precomputed features (global (D,), local 40-d); eager semantics."""
        return self._run(global_desc, index, local=local, timestamp=timestamp, exclude=exclude)

    def query(self, image: np.ndarray, exclude: Exclude = None) -> LoopResult:
        """Best verified place for an image, without inserting it or changing any state:
        the whole map is searched (the FIFO window too) and the temporal check does not
        apply (`accepted` = at least tau inliers). For relocalisation."""
        image = _check_image(image, "query")
        return self.query_features(self.extractor.extract_global(image),
                                   self.extractor.extract_local(image), exclude,
                                   image_size=(int(image.shape[1]), int(image.shape[0])))

    def query_features(self, global_desc: np.ndarray, local: LocalFeatures,
                       exclude: Exclude = None,
                       image_size: tuple[int, int] | None = None) -> LoopResult:
        """`query` from precomputed features; image_size (W, H) for the nfa rule (default:
        the keypoints' extent)."""
        t_start = time.perf_counter()
        if self._db is None:
            return LoopResult(query_index=-1, accepted=False, reason="the map is empty")
        db = self._db
        global_desc = np.asarray(global_desc, np.float32).reshape(-1)
        db.store.check(local)  # validates shapes and values
        timings = dict.fromkeys(STAGES, 0.0)
        hits = db.search(global_desc, self.config.n_neighbours, extra=db.fifo_entries(),
                         exclude=exclude)
        self._deferred_now = set()
        candidates, best, ver, match_kp = self._verify(db, local, hits, timings)
        result, _ = self._decide(db, -1, hits, candidates, best, ver, match_kp, local,
                                 temporal=False, image_size=image_size)
        timings["total"] = (time.perf_counter() - t_start) * 1e3
        result.timings_ms = timings
        return result

    def add(self, image: np.ndarray, index: int, timestamp: float | None = None) -> None:
        """Insert a frame without querying (its local pass runs now, or later when lazy)."""
        image = _check_image(image, index)
        self._check_new_frame(int(index), timestamp)
        global_desc = self.extractor.extract_global(image)
        local = None if self.lazy else self.extractor.extract_local(image)
        self._insert(global_desc, local, int(index), timestamp, image)

    def add_features(self, global_desc: np.ndarray, local: LocalFeatures, index: int,
                     timestamp: float | None = None) -> None:
        """`add` from precomputed features."""
        self._insert(global_desc, local, int(index), timestamp, None)

    def remove(self, index: int) -> None:
        """Forget frame `index`: it is never a candidate again (KeyError if unknown)."""
        index = int(index)
        if self._db is None or index not in self._db:
            raise KeyError(f"frame {index} is not in the detector's map")
        self._db.remove(index)
        self._pending.pop(index, None)
        if self._cache is not None and index in self._cache:
            self._cache.pop(index)

    def _insert(self, global_desc, local, index: int, timestamp, image) -> None:
        t = self._check_new_frame(index, timestamp)
        global_desc = np.asarray(global_desc, np.float32).reshape(-1)
        local_dim = (np.shape(local.descriptors)[1] if local is not None
                     else getattr(self.extractor, "local_dim", 40))
        db = self._database(global_desc.shape[0], int(local_dim))
        _check_global(global_desc, db.dim, f"frame {index}")
        if local is not None:
            db.store.check(local)
        crc = None if local is not None else image_checksum(image)
        self._commit_frame(db, db.due(t), index, global_desc, local, t)
        if crc is not None:
            self._pending[index] = crc
            if self._cache is not None:
                for old, pixels in self._cache.put(index, image):
                    db.put_local(old, self._local_from(old, pixels))
                    self.counts.evicted += 1

    def z_score(self, global_desc: np.ndarray, hits: list[tuple[int, float]],
                database: PlaceDatabase | None = None) -> float:
        """The lazy floor's normalised similarity of a query's best candidate (module doc)."""
        db = database if database is not None else self._db
        if db is None:
            raise ValueError("no database yet: process a frame or pass `database`")
        return self._z_max(db, np.asarray(global_desc, np.float32).reshape(-1), hits)

    def verify_candidates(self, local: LocalFeatures, hits: list[tuple[int, float]],
                          database: PlaceDatabase | None = None):
        """Verify (index, similarity) candidates, most similar first, as a query would:
        returns (candidates, kept candidate or None, timings). For benchmarks and studies."""
        db = database if database is not None else self._db
        if db is None:
            raise ValueError("no database yet: process a frame or pass `database`")
        timings = dict.fromkeys(STAGES, 0.0)
        self._deferred_now = set()
        candidates, best, _, _ = self._verify(db, local, hits, timings)
        return candidates, best, timings

    # ------------------------------------------------------------------ Algorithm 1
    def _run(self, global_desc, index: int, image=None, local=None, timestamp=None,
             exclude: Exclude = None) -> LoopResult:
        """Validate, compute (search, verification, decision), then commit the state."""
        t_start = time.perf_counter()
        index = int(index)
        t = self._check_new_frame(index, timestamp)
        global_desc = np.asarray(global_desc, np.float32).reshape(-1)
        timings = dict.fromkeys(STAGES, 0.0)
        local_dim = getattr(self.extractor, "local_dim", None)
        if local is None and (not self.lazy or (self._db is None and local_dim is None)):
            local = self._query_local(image, timings)  # eager, or lazy's first frame
        if local is not None:
            local_dim = np.shape(local.descriptors)[1]
        elif self._db is not None:
            local_dim = self._db.store.dim
        db = self._database(global_desc.shape[0], int(local_dim))
        _check_global(global_desc, db.dim, f"frame {index}")
        if local is not None:
            db.store.check(local)  # validates before anything changes

        t0 = time.perf_counter()
        n_due = db.due(t)  # searched now, released into the graph at commit
        hits = db.search(global_desc, self.config.n_neighbours,
                         extra=db.fifo_entries(n_due), exclude=exclude)
        timings["search"] = (time.perf_counter() - t0) * 1e3

        z_max = self._z_max(db, global_desc, hits, n_due) if self.lazy else None
        floor = self.config.lazy.z_floor
        if local is None and (not hits or (floor is not None and z_max < floor)):
            result = self._defer(db, n_due, index, global_desc, image, hits, z_max, timings, t)
        else:
            if local is None:
                local = self._query_local(image, timings)
                db.store.check(local)
            self._deferred_now = set()  # stored frames given local features by this query
            k_ref = self._reference_inliers(db, local, timings) if hits else None
            tau = (relative_tau(self.config, k_ref)
                   if self.config.acceptance.rule == "relative" else None)
            candidates, best, ver, match_kp = self._verify(db, local, hits, timings, tau)
            size = None if image is None else (int(image.shape[1]), int(image.shape[0]))
            result, entry = self._decide(db, index, hits, candidates, best, ver, match_kp,
                                         local, image_size=size, tau=tau)
            result.reference_inliers, result.tau = k_ref, tau
            result.deferred = sorted(self._deferred_now)
            t3 = time.perf_counter()
            self._commit_frame(db, n_due, index, global_desc, local, t)
            timings["add"] = (time.perf_counter() - t3) * 1e3
            self._history.append(entry)
            self.counts.at_query += 1
        self.counts.frames += 1
        result.z_max = z_max
        self.counts.pending = len(self._pending)
        timings["total"] = (time.perf_counter() - t_start) * 1e3
        result.timings_ms = timings
        return result

    def _query_local(self, image: np.ndarray, timings) -> LocalFeatures:
        t = time.perf_counter()
        local = self.extractor.extract_local(image)
        timings["local"] = (time.perf_counter() - t) * 1e3
        return local

    def _z_max(self, db: PlaceDatabase, global_desc, hits, due: int = 0) -> float:
        """Best candidate's (s - mean) / std against the reservoir (with the `due` frames
        about to be released); +inf while the sample is too small, -inf without candidates."""
        if not hits:
            return -np.inf
        stats = db.similarity_stats(global_desc, due)
        if stats is None or stats[1] <= 0.0:
            return np.inf
        return float((max(s for _, s in hits) - stats[0]) / stats[1])

    def _defer(self, db, n_due, index, global_desc, image, hits, z_max, timings,
               timestamp) -> LoopResult:
        """Store the frame global-only; keep its image (or its CRC when a provider exists)."""
        crc = image_checksum(image)
        self._commit_frame(db, n_due, index, global_desc, None, timestamp)
        self._pending[index] = crc
        if self._cache is not None:
            for old, pixels in self._cache.put(index, image):
                t = time.perf_counter()
                db.put_local(old, self._local_from(old, pixels))
                timings["deferred"] += (time.perf_counter() - t) * 1e3
                self.counts.evicted += 1
        self._history.append((index, -1))
        reason = ("no candidates (non-search window: database empty)" if not hits else
                  f"no candidate above the similarity floor (z {z_max:.2f} < "
                  f"{self.config.lazy.z_floor}): local pass deferred")  # floor set
        return LoopResult(query_index=index, accepted=False, reason=reason, local_computed=False,
                          candidates=[Candidate(j, s, status="not matched: below the floor")
                                      for j, s in hits])

    def _local_from(self, index: int, pixels: np.ndarray) -> LocalFeatures:
        """Local features of a deferred frame from its pixels (checked against the CRC)."""
        if image_checksum(pixels) != self._pending[index]:
            raise ValueError(f"image provider returned a different image for frame {index} "
                             "than the detector was given")
        local = self.extractor.extract_local(pixels)
        del self._pending[index]
        return local

    def _stored(self, db: PlaceDatabase, index: int, timings) -> LocalFeatures | None:
        """Make sure a candidate's local features exist (deferred pass); None if already."""
        if db.has_local(index):
            return None
        if index not in self._pending:
            raise KeyError(f"frame {index} has neither local features nor a deferred image")
        t = time.perf_counter()
        if self._cache is not None:
            pixels = self._cache.pop(index)
        else:
            pixels = _check_image(self.image_provider(index), index)
        try:
            local = self._local_from(index, pixels)
        except Exception:
            if self._cache is not None:
                self._cache.put(index, pixels)  # keep the frame's only copy
            raise
        db.put_local(index, local)
        timings["deferred"] += (time.perf_counter() - t) * 1e3
        self.counts.deferred += 1
        self._deferred_now.add(index)
        return None

    def _reference_inliers(self, db: PlaceDatabase, local: LocalFeatures,
                           timings) -> int | None:
        """Relative rule: the query's inliers against the frame relative_gap_s before it in
        the non-search window (lazy: its local pass if deferred; None without that frame)."""
        if self.config.acceptance.rule != "relative":
            return None
        gap = max(1, round(self.config.acceptance.relative_gap_s * self.fps))
        recent = db.fifo_ids
        if len(recent) < gap:
            return None
        ref = recent[-gap]
        if not db.has_local(ref) and ref not in self._pending:
            return None
        self._stored(db, ref, timings)  # lazy: its deferred pass, as eager would have it
        cfg = self.config
        ver = verify(local, db.local(ref), cfg.matching, cfg.ransac, cfg.seed)
        timings["match"] += ver.match_ms
        timings["ransac"] += ver.ransac_ms
        return int(ver.n_inliers) if ver.F is not None else 0

    def _verify(self, db: PlaceDatabase, local: LocalFeatures, hits, timings,
                tau: int | None = None):
        """The candidates' local features (a deferred pass where lazy), then the walk
        (`loopclosure.walk`); tau: the query's own threshold (relative rule)."""
        stored = []
        for cand_index, similarity in hits:
            self._stored(db, cand_index, timings)
            t = time.perf_counter()
            stored.append((cand_index, similarity, db.local(cand_index)))
            timings["match"] += (time.perf_counter() - t) * 1e3  # reading the store counts
        return verification_walk(self.config, local, stored, timings, tau)

    def _decide(self, db: PlaceDatabase, index, hits, candidates, best, ver, match_kp, local,
                temporal: bool = True, image_size=None,
                tau: int | None = None) -> tuple[LoopResult, tuple[int, int]]:
        """Acceptance rule and temporal check (`loopclosure.decision`; its tolerance counts
        the map's frames, `db.rank`, not id differences)."""
        return decide(self.config, list(self._history), index, hits, candidates, best, ver,
                      match_kp, local, temporal, image_size, tau, rank=db.rank)
