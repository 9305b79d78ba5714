"""A detector's map on disk: save it, load it, check it.

Layout of a map folder (format "fildslam-detector-map", version MAP_VERSION):

    manifest.json   format, version, the DetectorConfig, fps, and per file its size and
                    SHA-256 (a truncated, modified or foreign file is named on load)
    hnsw.bin        the hnswlib graph of searchable global descriptors (removed frames
                    marked deleted)
    state.npz       FIFO (ids, descriptors, timestamps), local-feature store, reservoir
                    sample (`PlaceDatabase.save`)
    detector.npz    temporal history, deferred frames (pixel CRCs) and cached PNGs (lazy),
                    timestamp state and local-pass counts

No pickle anywhere (`np.load(allow_pickle=False)`). The folder is written beside its target
and renamed into place, so a kill during `save` leaves the previous map intact.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from loopclosure.config import DetectorConfig
from loopclosure.database import PlaceDatabase
from loopclosure.files import atomic_folder, file_sha256, read_json_header
from loopclosure.types import LocalPassCounts

MAP_FORMAT = "fildslam-detector-map"
MAP_VERSION = 1
FILES = ("hnsw.bin", "state.npz", "detector.npz")


class MapError(ValueError):
    """A map folder that cannot be read: missing, truncated, modified or foreign files."""


def save_detector(detector, folder: str | Path) -> Path:
    """Write the detector's whole state to `folder` (replaced atomically); returns it."""
    folder = Path(folder)
    if detector.database is None:
        raise ValueError("the detector has no map yet: process or add a frame first")
    with atomic_folder(folder) as tmp:
        detector.database.save(tmp)
        entries = detector.image_cache.encoded() if detector.image_cache is not None else []
        cached, blobs = [i for i, _ in entries], [b for _, b in entries]
        pending = sorted(detector._pending.items())
        np.savez(
            tmp / "detector.npz",
            history=np.asarray(list(detector._history), np.int64).reshape(-1, 2),
            pending_ids=np.asarray([i for i, _ in pending], np.int64),
            pending_crcs=np.asarray([c for _, c in pending], np.uint64),
            cache_ids=np.asarray(cached, np.int64),
            cache_sizes=np.asarray([len(b) for b in blobs], np.int64),
            cache_bytes=np.frombuffer(b"".join(blobs), np.uint8),
            timed=np.asarray(-1 if detector._timed is None else int(detector._timed)),
            last_time=np.asarray(np.nan if detector._last_time is None
                                 else detector._last_time),
            counts=np.asarray(json.dumps(dataclasses.asdict(detector.counts))),
        )
        manifest = {
            "format": MAP_FORMAT, "version": MAP_VERSION, "fps": detector.fps,
            "config": detector.config.model_dump(mode="json"),
            "files": {name: {"bytes": (tmp / name).stat().st_size,
                             "sha256": file_sha256(tmp / name)} for name in FILES},
        }
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=1))
    return folder


def read_manifest(folder: str | Path) -> dict:
    """The manifest of a map folder, with every file checked against its size and hash."""
    folder = Path(folder)
    manifest = read_json_header(folder / "manifest.json", MAP_FORMAT, MAP_VERSION,
                                "detector map", MapError)
    for name in FILES:
        f, entry = folder / name, manifest["files"].get(name, {})
        if not f.is_file():
            raise MapError(f"{f}: missing from the map")
        if f.stat().st_size != entry.get("bytes") or file_sha256(f) != entry.get("sha256"):
            raise MapError(f"{f}: size or checksum differs from the manifest (truncated, "
                           "modified or from another map)")
    return manifest


def load_detector(folder: str | Path, extractor=None, image_provider=None):
    """A LoopDetector in the saved state (config and fps from the map)."""
    from loopclosure.detector import LoopDetector

    folder = Path(folder)
    manifest = read_manifest(folder)
    config = DetectorConfig.model_validate(manifest["config"])
    detector = LoopDetector(config, fps=manifest["fps"], extractor=extractor,
                            image_provider=image_provider)
    detector._db = PlaceDatabase.load(folder, config)
    with np.load(folder / "detector.npz", allow_pickle=False) as data:
        state = {k: data[k] for k in data.files}
    for i, j in state["history"]:
        detector._history.append((int(i), int(j)))
    detector._pending = {int(i): int(c) for i, c in
                         zip(state["pending_ids"], state["pending_crcs"], strict=True)}
    if detector.image_cache is not None:
        ends = np.cumsum(state["cache_sizes"])
        raw = state["cache_bytes"].tobytes()
        for i, e, n in zip(state["cache_ids"], ends, state["cache_sizes"], strict=True):
            detector.image_cache.restore(int(i), raw[e - n:e])
    # with an image_provider the deferred frames come from it (checked by their CRCs)
    missing = sorted(i for i in detector._pending
                     if detector.image_cache is not None and i not in detector.image_cache)
    if missing:
        raise MapError(f"{folder}: {len(missing)} deferred frames (e.g. {missing[0]}) have "
                       "no cached image: the map was saved with an image_provider, so load it "
                       "with one (LoopDetector.load(..., image_provider=...))")
    timed = int(state["timed"])
    detector._timed = None if timed < 0 else bool(timed)
    last = float(state["last_time"])
    detector._last_time = None if np.isnan(last) else last
    detector.counts = LocalPassCounts(**json.loads(str(state["counts"])))
    return detector
