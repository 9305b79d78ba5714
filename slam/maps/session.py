"""A session map: what a run leaves for relocalisation and later sessions, on disk.

Layout of a session-map folder (format "fildslam-session-map", version SESSION_VERSION = 3):

    session.json    format, version, n_frames and `sources`: per session whose frames the
                    map holds, its dataset (kind, path, sequence and the loader `options`
                    it was opened with: --fx, --baseline, --right ..., paths absolute), its
                    first map index and frame count, and its camera (K, baseline, image
                    size); `graph`: the
                    edge count, byte size and SHA-256 of graph.npz
    poses_map.txt   KITTI-format poses of all frames in the map frame (the first session's
                    corrected trajectory: its frame 0 at the origin; a merged map adds the
                    later sessions' poses, placed by their cross-session loops)
    graph.npz       the map's pose graph (no pickle): per edge `i`, `j` (map indices),
                    `T_ij` (4x4), `covariance` (6x6, rotation first) and `kind` (0 odometry,
                    1 loop, 2 cross-session loop): what a later session optimises the map's
                    poses with (`slam.backend.sessions`)
    detector/       the FILD++ detector map (`loopclosure.map_io`: versioned, checksummed)

A map written by `run --save-map` has one source; `run --map MAP --save-map OUT` writes the
merged map (slam/maps/multisession.py), map index = source first + frame index. Version-1
maps (one dataset at the top level of session.json) and version-2 maps (no graph.npz: a
later session ties their poses by `slam.backend.sessions.chain_edges`) are still read.

Relocalisation and cross-session loops need the match frames' stereo pairs for a metric
pose, so the map refers to its datasets by path rather than copying the images: a moved or
deleted dataset is named when a frame is needed (`SessionMap.check_sources` checks them up
front). A dataset is reopened with its recorded loader options (a map without them, saved
before they were recorded, reopens with none) and must give the camera the map recorded
(K, baseline, image size): one that differs is refused, naming the map, rather than used
with a wrong camera. The folder is written beside its target and renamed into place.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from loopclosure.files import atomic_folder, file_sha256, read_json_header
from loopclosure.map_io import MapError
from slam.backend.graph_types import (
    EDGE_KINDS,
    GraphEdge,
    check_covariance,
    check_pose,
)
from slam.summary import json_plain
from slam.trajectory import read_kitti_poses, write_kitti_poses

SESSION_FORMAT = "fildslam-session-map"
SESSION_VERSION = 3
READS = (1, 2, 3)
GRAPH_FILE = "graph.npz"


@dataclass
class MapSource:
    """One session's dataset inside a map: map indices first .. first + n_frames - 1."""

    kind: str
    path: Path
    sequence: str
    first: int
    n_frames: int
    K: np.ndarray
    baseline_m: float | None
    image_size: tuple[int, int] | None = None
    options: dict = field(default_factory=dict)  # loader keywords (JSON values)

    def to_json(self) -> dict:
        return {"kind": self.kind, "path": str(self.path), "sequence": self.sequence,
                "first": self.first, "n_frames": self.n_frames,
                "K": np.asarray(self.K).tolist(), "baseline_m": self.baseline_m,
                "image_size": None if self.image_size is None else list(self.image_size),
                "options": dict(self.options)}

    @classmethod
    def from_json(cls, d: dict) -> MapSource:
        size = d.get("image_size")
        options = d.get("options") or {}  # none recorded before the field existed
        if not isinstance(options, dict):
            raise TypeError(f"`options` must be an object, got {options!r}")
        return cls(kind=d["kind"], path=Path(d["path"]), sequence=d["sequence"],
                   first=int(d.get("first", 0)), n_frames=int(d["n_frames"]),
                   K=np.asarray(d["K"], np.float64), baseline_m=d["baseline_m"],
                   image_size=None if size is None else (int(size[0]), int(size[1])),
                   options=dict(options))


# `folder` loader keywords that name files (relative: as given if that exists, else next to
# the image folder, as slam/datasets/folder.py resolves them)
_FOLDER_PATHS = ("right", "poses", "times", "camera_file")


def json_options(kind: str, path: str | Path, options: dict | None) -> dict:
    """The loader options of a dataset as JSON values: unset (None) ones left out, files
    as absolute paths (so the map reopens the same files from any working directory),
    arrays as lists; a value JSON cannot hold is a ValueError naming it."""
    out = {}
    for key, value in (options or {}).items():
        if value is None:
            continue
        if isinstance(value, Path) or (kind == "folder" and key in _FOLDER_PATHS
                                       and isinstance(value, str)):
            out[key] = _absolute(kind, Path(path), Path(value))
        else:
            out[key] = _json_value(key, value)
    return out


def _absolute(kind: str, dataset: Path, value: Path) -> str:
    if value.is_absolute():
        return str(value)
    if value.exists():
        return str(value.resolve())
    if kind == "folder":
        return str((dataset.parent / value).resolve())
    return str(value)  # the loader resolves it against its (absolute) dataset path


def _json_value(key: str, value: object) -> object:
    try:
        return json_plain(value)
    except TypeError:
        raise ValueError(f"dataset option {key}={value!r}: a session map records loader "
                         "options as JSON (numbers, text, paths, lists)") from None


def source_of(kind: str, path: str | Path, sequence: str, first: int, n_frames: int,
              calibration, options: dict | None = None) -> MapSource:
    """The MapSource of a dataset opened with loader `options` (as `open_sequence` takes
    them) and run with `calibration` (slam.datasets.base.Calibration)."""
    return MapSource(kind=kind, path=Path(path).resolve(), sequence=sequence, first=first,
                     n_frames=n_frames, K=np.asarray(calibration.K, np.float64),
                     baseline_m=calibration.baseline_m, image_size=calibration.image_size,
                     options=json_options(kind, path, options))


@dataclass
class SessionMap:
    """A loaded session map: its detector, frame poses (map frame) and source datasets."""

    folder: Path
    detector: object
    poses: np.ndarray
    sources: list[MapSource]
    edges: list[GraphEdge] | None = None  # None: a map saved before version 3
    _open: dict = field(default_factory=dict, repr=False)

    # the first source's dataset and camera (a one-session map's)
    @property
    def kind(self) -> str:
        return self.sources[0].kind

    @property
    def path(self) -> Path:
        return self.sources[0].path

    @property
    def sequence(self) -> str:
        return self.sources[0].sequence

    @property
    def K(self) -> np.ndarray:
        return self.sources[0].K

    @property
    def baseline_m(self) -> float | None:
        return self.sources[0].baseline_m

    def source(self, index: int) -> MapSource:
        """The source holding map index `index`."""
        for s in self.sources:
            if s.first <= index < s.first + s.n_frames:
                return s
        raise IndexError(f"{self.folder}: map index {index} is outside 0..{len(self.poses) - 1}")

    def dataset(self, source: MapSource):
        """The source's dataset, opened once; a missing or changed dataset is a MapError."""
        key = source.first
        if key not in self._open:
            from slam.datasets.base import DatasetError
            from slam.loops import open_sequence

            where = (f"{self.folder}: the map's frames {source.first}.."
                     f"{source.first + source.n_frames - 1} come from the {source.kind} "
                     f"dataset {source.path}")
            if not source.path.exists():
                raise MapError(f"{where}, which is missing; a map needs its datasets' images "
                               "for metric loop poses (move the data back or rebuild the map)")
            try:
                seq = open_sequence(source.kind, source.path, source.sequence,
                                    **source.options)
            except (DatasetError, FileNotFoundError, ValueError) as exc:
                raise MapError(f"{where}, which cannot be read: {exc}") from exc
            if len(seq) < source.n_frames:
                raise MapError(f"{where}, which now has {len(seq)} frames, not "
                               f"{source.n_frames}")
            _check_camera(where, source, seq.calibration)
            self._open[key] = seq
        return self._open[key]

    def frame(self, index: int):
        """Map frame `index` (slam.datasets.base.Frame of its own dataset) and its source."""
        s = self.source(int(index))
        return self.dataset(s)[int(index) - s.first], s

    def check_sources(self) -> None:
        """Open every source dataset now: a missing one is a MapError naming it."""
        for s in self.sources:
            self.dataset(s)


def _check_camera(where: str, source: MapSource, calibration) -> None:
    """MapError when the reopened dataset's camera is not the one the map recorded: its
    loop poses would use a wrong K or lose the stereo baseline."""
    K = np.asarray(calibration.K, np.float64)
    b_map, b_now = source.baseline_m, calibration.baseline_m
    size_now = calibration.image_size
    same = (K.shape == source.K.shape and np.allclose(K, source.K, rtol=1e-4, atol=1e-6)
            and (b_map is None) == (b_now is None)
            and (b_map is None or abs(b_now - b_map) <= 1e-4 * abs(b_map) + 1e-9)
            and (source.image_size is None or size_now is None
                 or tuple(size_now) == tuple(source.image_size)))
    if same:
        return
    hint = ("the map records no loader options (saved before they were recorded), so a "
            "dataset opened with --fx/--baseline/--right/--camera ... cannot be reopened as it "
            "was: rebuild the map" if not source.options else
            f"it was reopened with the recorded loader options {source.options}: the dataset "
            "or its calibration files changed since (move them back or rebuild the map)")
    raise MapError(f"{where}, which now opens with camera K {np.round(K, 4).tolist()}, "
                   f"baseline {b_now}, size {size_now}, but the map was saved with K "
                   f"{np.round(source.K, 4).tolist()}, baseline {b_map}, size "
                   f"{source.image_size}; {hint}")


def save_session_map(folder: str | Path, detector, poses: np.ndarray, edges: list[GraphEdge],
                     kind: str | None = None, path: str | Path | None = None,
                     sequence: str | None = None, calibration=None,
                     sources: list[MapSource] | None = None,
                     options: dict | None = None) -> Path:
    """Write a session map; returns the folder. `edges`: the map's pose graph in map
    indices (`PoseGraph.edges()`). One session: its dataset (kind, path, sequence,
    calibration, and the loader `options` it was opened with, as `open_sequence` takes
    them: the map reopens it with them); a merged map: `sources` instead."""
    folder = Path(folder)
    if sources is None:
        sources = [source_of(kind, path, sequence, 0, len(poses), calibration, options)]
    problem = _frames_problem(sources, len(poses), detector.database)
    if problem:
        raise ValueError(f"cannot save the session map {folder}: {problem}")
    bad = [(e.i, e.j) for e in edges if not (0 <= e.i < len(poses) and 0 <= e.j < len(poses))]
    if bad:
        raise ValueError(f"graph edges {bad[:3]} join frames outside 0..{len(poses) - 1}")
    with atomic_folder(folder) as tmp:
        detector.save(tmp / "detector")
        write_kitti_poses(tmp / "poses_map.txt", poses)
        _write_edges(tmp / GRAPH_FILE, edges)
        meta = {"format": SESSION_FORMAT, "version": SESSION_VERSION,
                "n_frames": len(poses), "sources": [s.to_json() for s in sources],
                "graph": {"file": GRAPH_FILE, "edges": len(edges),
                          "bytes": (tmp / GRAPH_FILE).stat().st_size,
                          "sha256": file_sha256(tmp / GRAPH_FILE)}}
        (tmp / "session.json").write_text(json.dumps(meta, indent=1))
    return folder


def _write_edges(path: Path, edges: list[GraphEdge]) -> None:
    with path.open("wb") as fh:
        np.savez(fh, i=np.array([e.i for e in edges], np.int64).reshape(-1),
                 j=np.array([e.j for e in edges], np.int64).reshape(-1),
                 T_ij=np.array([e.T_ij for e in edges], np.float64).reshape(-1, 4, 4),
                 covariance=np.array([e.covariance for e in edges],
                                     np.float64).reshape(-1, 6, 6),
                 kind=np.array([EDGE_KINDS.index(e.kind) for e in edges],
                               np.int8).reshape(-1))


def _read_edges(folder: Path, meta: dict, n_frames: int) -> list[GraphEdge]:
    """graph.npz as session.json describes it, every edge checked; else a MapError naming
    the file and the fault."""
    path = folder / GRAPH_FILE
    info = meta.get("graph")
    if not isinstance(info, dict) or not {"edges", "bytes", "sha256"} <= info.keys():
        raise MapError(f"{folder / 'session.json'}: no valid `graph` entry (version 3 maps "
                       "describe their graph.npz)")
    if not path.is_file():
        raise MapError(f"{path}: missing (the map's pose graph)")
    if path.stat().st_size != info["bytes"] or file_sha256(path) != info["sha256"]:
        raise MapError(f"{path}: size or SHA-256 differs from session.json (truncated or "
                       "replaced)")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in ("i", "j", "T_ij", "covariance", "kind")}
    except (OSError, ValueError, KeyError, zipfile.BadZipFile) as exc:
        raise MapError(f"{path}: not a readable graph file ({exc})") from exc
    n = len(arrays["i"])
    shapes = {"i": (n,), "j": (n,), "T_ij": (n, 4, 4), "covariance": (n, 6, 6), "kind": (n,)}
    for key, shape in shapes.items():
        if arrays[key].shape != shape:
            raise MapError(f"{path}: `{key}` has shape {arrays[key].shape}, expected {shape}")
    if n != info["edges"]:
        raise MapError(f"{path}: {n} edges, session.json says {info['edges']}")
    i, j, kind = arrays["i"], arrays["j"], arrays["kind"]
    if n and (min(i.min(), j.min()) < 0 or max(i.max(), j.max()) >= n_frames):
        raise MapError(f"{path}: an edge joins a frame outside 0..{n_frames - 1}")
    if n and not (0 <= kind.min() and kind.max() < len(EDGE_KINDS)):
        raise MapError(f"{path}: unknown edge kind (expected 0..{len(EDGE_KINDS) - 1})")
    edges = []
    for k in range(n):
        name = f"{path} edge {k} ({i[k]}->{j[k]})"
        try:
            T = check_pose(arrays["T_ij"][k], name)
            cov = check_covariance(arrays["covariance"][k], name)
        except ValueError as exc:
            raise MapError(str(exc)) from exc
        edges.append(GraphEdge(int(i[k]), int(j[k]), T, cov, EDGE_KINDS[kind[k]]))
    return edges


def _read_meta(path: Path) -> dict:
    """session.json of a version this fildslam reads (READS), else a MapError naming it."""
    return read_json_header(path, SESSION_FORMAT, READS, "session map", MapError)


def is_session_map(folder: str | Path) -> bool:
    """Whether `folder` holds a session map's session.json (any version, damaged or not)."""
    try:
        meta = json.loads((Path(folder) / "session.json").read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        return False
    return isinstance(meta, dict) and meta.get("format") == SESSION_FORMAT


def load_session_map(folder: str | Path, extractor=None) -> SessionMap:
    """Read a session map; a missing, foreign or damaged file is named (MapError). The
    datasets are opened when a frame is first needed (`SessionMap.check_sources`)."""
    from loopclosure.detector import LoopDetector

    folder = Path(folder)
    meta = _read_meta(folder / "session.json")
    try:
        sources = ([MapSource.from_json(s) for s in meta["sources"]] if meta["version"] >= 2
                   else [MapSource.from_json({**meta, "first": 0})])
    except (KeyError, TypeError, ValueError) as exc:
        raise MapError(f"{folder / 'session.json'}: bad source entry ({exc!r})") from exc
    if not isinstance(meta.get("n_frames"), int):
        raise MapError(f"{folder / 'session.json'}: no frame count (n_frames)")
    poses = read_kitti_poses(folder / "poses_map.txt")
    if len(poses) != meta["n_frames"]:
        raise MapError(f"{folder / 'poses_map.txt'}: {len(poses)} poses, session.json says "
                       f"{meta['n_frames']}")
    problem = _frames_problem(sources, len(poses))
    if problem:
        raise MapError(f"{folder / 'session.json'}: {problem}")
    edges = _read_edges(folder, meta, len(poses)) if meta["version"] >= 3 else None
    session = SessionMap(folder=folder, detector=None, poses=poses, sources=sources,
                         edges=edges)
    session.detector = LoopDetector.load(folder / "detector", extractor=extractor,
                                         image_provider=lambda i: session.frame(i)[0].left)
    problem = _frames_problem(sources, len(poses), session.detector.database)
    if problem:
        raise MapError(f"{folder / 'detector'}: {problem}")
    return session


def _frames_problem(sources: list[MapSource], n_poses: int, database=None) -> str:
    """Why the sources, poses and detector places of a map do not describe the same frames
    ('' when they do): the sources must cover 0..n_poses - 1 in order, and the detector may
    answer only with those ids (an id past them failed later as an IndexError)."""
    first = 0
    for k, s in enumerate(sources):
        if s.first != first or s.n_frames < 1:
            return (f"source {k} covers map frames {s.first}..{s.first + s.n_frames - 1}, "
                    f"expected to start at {first} with at least one frame")
        first += s.n_frames
    if first != n_poses:
        return f"{n_poses} poses for sources of {first} frames"
    top = None if database is None else database.max_id
    if top is not None and top >= n_poses:
        return f"the detector holds frame {top}, past the map's {n_poses} frames"
    return ""
