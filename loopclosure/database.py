"""PlaceDatabase: the FIFO non-search window in front of an hnswlib graph, plus a compact
store of every frame's local features (FILD++ Sections "HNSW database" and Algorithm 1).

Window semantics (Algorithm 1): a frame's global descriptor waits in the FIFO for
N_non = round(psi * fps) frames. Before query i is searched, the FIFO releases its oldest
entries into HNSW while it holds >= max(N_non, 1) frames, so query i can only retrieve frames
j with i - j >= N_non (counting processed frames); query i itself is pushed after its search.

Local features live in a compact `LocalStore` (loopclosure/local_store.py).

Frames may be stored global-only (`push(..., local=None)`) and get their local features later
(`put_local`): the lazy detector does this. `similarity_stats` gives the mean and standard
deviation of a query's cosine similarity to a reservoir sample of the searchable frames (the
lazy detector's per-query normalisation). `ImageCache` keeps lossless PNG copies of frames
whose local pass was deferred.
"""

from __future__ import annotations

import bisect
import copy
import json
import logging
from collections import deque
from collections.abc import Callable, Collection
from pathlib import Path

import hnswlib
import numpy as np

from loopclosure.config import DetectorConfig
from loopclosure.local_store import LocalStore
from loopclosure.types import LocalFeatures

log = logging.getLogger(__name__)

def _check_global(vec: np.ndarray, dim: int, what: str) -> np.ndarray:
    vec = np.asarray(vec, dtype=np.float32)
    if vec.shape != (dim,):
        raise ValueError(f"{what}: global descriptor must have shape ({dim},), got {vec.shape}")
    if not np.all(np.isfinite(vec)) or not np.any(vec):
        raise ValueError(f"{what}: global descriptor is zero or has NaN/inf values")
    return vec


def _offer(reservoir: np.ndarray, ids: np.ndarray, seen: int, rng: np.random.Generator,
           index: int, vec: np.ndarray) -> int:
    """Algorithm R: offer one frame's descriptor to the reservoir (its id beside it); returns
    the new count seen."""
    k = len(reservoir)
    slot = seen if seen < k else int(rng.integers(0, seen + 1))
    if slot < k:
        reservoir[slot] = vec / np.linalg.norm(vec)
        ids[slot] = index
    return seen + 1


_EMPTY, _UNKNOWN = -1, -2  # reservoir slot never filled or emptied by remove; id not saved


class PlaceDatabase:
    """FIFO window -> hnswlib (cosine) graph of global descriptors, with a local store."""

    def __init__(self, dim: int, config: DetectorConfig, fps: float, local_dim: int = 40):
        self.dim = int(dim)
        self.config = config
        self.fps = float(fps)
        self.window = config.window_frames(fps)
        h = config.hnsw
        self._index = hnswlib.Index(space=h.space, dim=self.dim)
        self._index.init_index(
            max_elements=h.initial_capacity,
            ef_construction=h.ef_construction,
            M=h.M,
            random_seed=config.seed,
        )
        self._configure_index()
        self._fifo: deque[tuple[int, np.ndarray, float | None]] = deque()
        self._labels: set[int] = set()  # live frames in the graph
        self._order: list[int] = []  # every frame's id, sorted (`rank`)
        self.store = LocalStore(config.store, local_dim)
        self._reservoir = np.zeros((config.lazy.reservoir, self.dim), np.float32)
        self._reservoir_ids = np.full(config.lazy.reservoir, _EMPTY, np.int64)
        self._seen = 0  # frames offered to the reservoir (algorithm R, seeded)
        self._reservoir_rng = np.random.default_rng([config.seed, 7])

    def _configure_index(self) -> None:
        self._index.set_ef(self.config.hnsw.ef_search)
        self._index.set_num_threads(self.config.hnsw.num_threads)

    def __len__(self) -> int:
        """Frames in the searchable graph (not counting the FIFO or removed frames)."""
        return len(self._labels)

    def __contains__(self, index: int) -> bool:
        """Frame `index` is in the graph, the FIFO or the local store."""
        index = int(index)
        return index in self._labels or index in self.store or index in self.fifo_ids

    @property
    def ef(self) -> int:
        return int(self._index.ef)

    @property
    def max_id(self) -> int | None:
        """The largest frame id the database has held (None when empty): a map's frames must
        cover every id it can answer with."""
        return self._order[-1] if self._order else None

    @property
    def fifo_ids(self) -> list[int]:
        return [i for i, _, _ in self._fifo]

    def fifo_entries(self, n: int | None = None) -> list[tuple[int, np.ndarray]]:
        """(index, descriptor) of the first n FIFO frames (all when n is None)."""
        items = list(self._fifo) if n is None else [self._fifo[k] for k in range(n)]
        return [(i, v) for i, v, _ in items]

    def push(self, index: int, global_desc: np.ndarray, local: LocalFeatures | None,
             timestamp: float | None = None) -> None:
        """Enqueue frame `index` (after its own search) and store its local features."""
        vec = _check_global(global_desc, self.dim, f"frame {index}")
        if int(index) in self:
            raise ValueError(f"frame {index} is already in the database")
        if local is not None:
            self.store.put(int(index), local)
        self._fifo.append((int(index), vec, None if timestamp is None else float(timestamp)))
        bisect.insort(self._order, int(index))

    def rank(self, index: int) -> int:
        """Frames of the database with a smaller id: the frame count the temporal check's
        tolerance is in, so keyframe ids 0, 10, 20 ... are adjacent places as 0, 1, 2 are."""
        return bisect.bisect_left(self._order, int(index))

    def has_local(self, index: int) -> bool:
        return int(index) in self.store

    def put_local(self, index: int, local: LocalFeatures) -> int:
        """Store the (deferred) local features of a frame pushed global-only; bytes taken."""
        return self.store.put(int(index), local)

    def similarity_stats(self, global_desc: np.ndarray, due: int = 0
                         ) -> tuple[float, float] | None:
        """(mean, std) of the query's cosine similarity to the reservoir sample, None if < 2;
        `due`: as if the first `due` FIFO frames had been released (the state unchanged)."""
        k, seen = len(self._reservoir), self._seen
        replaced: dict[int, np.ndarray] = {}  # slot -> descriptor the release would put there
        if due:
            rng = copy.deepcopy(self._reservoir_rng)
            for _, v, _ in list(self._fifo)[:due]:
                slot = seen if seen < k else int(rng.integers(0, seen + 1))
                if slot < k:
                    replaced[slot] = v
                seen += 1
        n = min(seen, k)
        live = self._reservoir_ids[:n] != _EMPTY  # a removed frame's slot stays out
        live[list(replaced)] = True
        if live.sum() < 2:
            return None
        vec = _check_global(global_desc, self.dim, "query")
        unit = vec / np.linalg.norm(vec)
        sims = self._reservoir[:n] @ unit
        for slot, v in replaced.items():
            sims[slot] = (v / np.linalg.norm(v)) @ unit
        sims = sims[live]
        return float(sims.mean()), float(sims.std())

    def _offer_reservoir(self, index: int, vec: np.ndarray) -> None:
        self._seen = _offer(self._reservoir, self._reservoir_ids, self._seen,
                            self._reservoir_rng, index, vec)

    def due(self, query_time: float | None = None) -> int:
        """How many FIFO frames leave the non-search window before the next query: those
        psi seconds older than `query_time`, or (no time) while >= psi x fps frames wait."""
        if query_time is None:
            return max(0, len(self._fifo) - max(self.window, 1) + 1)
        limit = float(query_time) - self.config.psi_s
        n = 0
        for _, _, t in self._fifo:
            if t is None or t > limit + 1e-9:
                break
            n += 1
        return n

    def release(self, n: int | None = None) -> list[int]:
        """Move the first n FIFO frames (default: `due()`) into HNSW."""
        n = self.due() if n is None else int(n)
        added = []
        for _ in range(n):
            index, vec, _ = self._fifo.popleft()
            self._add(index, vec)
            added.append(index)
        return added

    def _add(self, index: int, vec: np.ndarray) -> None:
        count, cap = self._index.get_current_count(), self._index.get_max_elements()
        if count >= cap:
            self._index.resize_index(2 * cap)
        self._index.add_items(vec[None, :], np.asarray([index], dtype=np.int64))
        self._labels.add(int(index))
        self._offer_reservoir(int(index), vec)

    def search(self, global_desc: np.ndarray, k: int,
               extra: list[tuple[int, np.ndarray]] | None = None,
               exclude: Collection[int] | Callable[[int], bool] | None = None,
               ) -> list[tuple[int, float]]:
        """Up to k (frame index, cosine similarity) pairs, most similar first, from the graph
        and the `extra` (index, descriptor) frames (searched exhaustively); frames in
        `exclude` (a collection, or a predicate on the index) are left out."""
        vec = _check_global(global_desc, self.dim, "query")
        k = int(k)
        if exclude is None:
            skip = lambda i: False
        elif callable(exclude):
            skip = exclude
        else:
            banned = {int(i) for i in exclude}
            skip = banned.__contains__
        hits = self._graph_search(vec, k, skip)
        unit = vec / np.linalg.norm(vec)
        for i, v in extra or ():
            if not skip(int(i)):
                hits.append((int(i), float(unit @ (v / np.linalg.norm(v)))))
        hits.sort(key=lambda h: -h[1])
        return hits[:k]

    def _graph_search(self, vec: np.ndarray, k: int, skip) -> list[tuple[int, float]]:
        want = k
        while True:
            n = min(want, len(self))
            if n <= 0:
                return []
            labels, dists = self._index.knn_query(vec[None, :], k=n, num_threads=1)
            hits = [(int(i), float(1.0 - d)) for i, d in zip(labels[0], dists[0], strict=True)
                    if not skip(int(i))]
            if len(hits) >= k or n == len(self):
                return hits
            want = 4 * want

    def remove(self, index: int) -> None:
        """Take frame `index` out of the graph or the FIFO and out of the local store."""
        index = int(index)
        if index not in self:
            raise KeyError(f"frame {index} is not in the database")
        if index in self._labels:
            self._index.mark_deleted(index)
            self._labels.discard(index)
        self._fifo = deque(e for e in self._fifo if e[0] != index)
        self.store.remove(index)
        del self._order[bisect.bisect_left(self._order, index)]
        self._reservoir_ids[self._reservoir_ids == index] = _EMPTY  # out of the z statistics

    def local(self, index: int) -> LocalFeatures:
        return self.store.get(index)

    def save(self, folder: str | Path) -> None:
        """Write hnsw.bin (hnswlib) and state.npz (FIFO, local store; no pickle)."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        self._index.save_index(str(folder / "hnsw.bin"))
        meta = {"dim": self.dim, "fps": self.fps, "window": self.window,
                "store_dtype": self.config.store.dtype, "local_dim": self.store.dim}
        fifo_vecs = [v for _, v, _ in self._fifo]
        np.savez(
            folder / "state.npz",
            meta=np.asarray(json.dumps(meta)),
            capacity=np.asarray(self._index.get_max_elements()),
            fifo_ids=np.asarray(self.fifo_ids, dtype=np.int64),
            fifo_vecs=np.asarray(fifo_vecs, np.float32).reshape(len(fifo_vecs), self.dim),
            fifo_times=np.asarray([np.nan if t is None else t for _, _, t in self._fifo],
                                  np.float64),
            labels=np.asarray(sorted(self._labels), dtype=np.int64),
            reservoir=self._reservoir,
            reservoir_ids=self._reservoir_ids,
            reservoir_seen=np.asarray(self._seen),
            reservoir_rng=np.asarray(json.dumps(self._reservoir_rng.bit_generator.state)),
            **self.store.to_arrays(),
        )

    @classmethod
    def load(cls, folder: str | Path, config: DetectorConfig) -> PlaceDatabase:
        """Read a saved database; ef and threads are set again (hnswlib resets ef to 10)."""
        folder = Path(folder)
        for name in ("hnsw.bin", "state.npz"):
            if not (folder / name).is_file():
                raise ValueError(f"{folder / name}: saved database file missing")
        with np.load(folder / "state.npz", allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
        meta = json.loads(str(arrays["meta"]))
        if meta["store_dtype"] != config.store.dtype:
            raise ValueError(
                f"{folder}: saved with store dtype {meta['store_dtype']}, "
                f"config asks for {config.store.dtype}"
            )
        db = cls(meta["dim"], config, meta["fps"], local_dim=meta["local_dim"])
        db._index = hnswlib.Index(space=config.hnsw.space, dim=db.dim)
        db._index.load_index(str(folder / "hnsw.bin"), max_elements=int(arrays["capacity"]))
        db._configure_index()
        times = arrays.get("fifo_times", np.full(len(arrays["fifo_ids"]), np.nan))
        db._fifo = deque(
            (int(i), v, None if np.isnan(t) else float(t))
            for i, v, t in zip(arrays["fifo_ids"], arrays["fifo_vecs"], times, strict=True)
        )
        db._labels = ({int(i) for i in arrays["labels"]} if "labels" in arrays
                      else {int(i) for i in db._index.get_ids_list()})
        db._order = sorted(db._labels | {i for i, _, _ in db._fifo})
        db.store.from_arrays(arrays)
        if "reservoir" in arrays and arrays["reservoir"].shape == db._reservoir.shape:
            db._reservoir = arrays["reservoir"].astype(np.float32)
            db._seen = int(arrays["reservoir_seen"])
            filled = np.arange(len(db._reservoir)) < db._seen  # maps saved without the ids
            db._reservoir_ids = (arrays["reservoir_ids"].astype(np.int64)
                                 if "reservoir_ids" in arrays
                                 else np.where(filled, _UNKNOWN, _EMPTY).astype(np.int64))
            db._reservoir_rng.bit_generator.state = json.loads(str(arrays["reservoir_rng"]))
        return db
