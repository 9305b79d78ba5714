"""The one loops.csv schema: every command that writes loops (`run`, `loops`,
`PoseGraph.write_loops`) writes `LoopRow`s through `write_loops_csv`, and `read_loops_csv`
reads any of them back.

A row is one loop candidate: the two frames and their times, the detector's similarity and
inliers, the verdicts (detector, graph, ground truth; empty where that stage did not run or
no labels exist), the metric loop pose T_match_query as 12 numbers (row-major 3x4) and the
6 sigmas of its covariance in GTSAM Pose3 order (rx, ry, rz in rad; tx, ty, tz in m).
Columns are documented in docs/outputs.md.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Iterable
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from slam.run_folder import atomic_write_text

T_COLUMNS = tuple(f"T_mq_{r}{c}" for r in range(3) for c in range(4))
SIGMA_COLUMNS = ("sigma_rx", "sigma_ry", "sigma_rz", "sigma_tx", "sigma_ty", "sigma_tz")
_SCALARS = ("query", "match", "query_time_s", "match_time_s", "similarity", "inliers",
            "detector_accepted", "graph_accepted", "graph_status", "gt_loop", "reason",
            "method")
_TAIL = ("chi2", "gt_distance_m", "gt_angle_deg", "pose_err_m", "pose_err_deg")
LOOP_CSV_COLUMNS = _SCALARS + T_COLUMNS + SIGMA_COLUMNS + _TAIL
"""The header of every loops.csv, in order."""


@dataclass
class LoopRow:
    """One loop candidate; None means "not known here" (an empty CSV cell)."""

    query: int
    match: int | None = None
    query_time_s: float | None = None
    match_time_s: float | None = None
    similarity: float | None = None
    inliers: int | None = None
    detector_accepted: bool | None = None
    graph_accepted: bool | None = None
    graph_status: str = ""
    gt_loop: bool | None = None
    reason: str = ""
    method: str = ""
    T_match_query: np.ndarray | None = None
    sigmas: np.ndarray | None = None
    chi2: float | None = None
    gt_distance_m: float | None = None
    gt_angle_deg: float | None = None
    pose_err_m: float | None = None
    pose_err_deg: float | None = None

    def to_cells(self) -> dict[str, object]:
        """Column name -> JSON-able value (None where unknown), in LOOP_CSV_COLUMNS order."""
        out: dict[str, object] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "T_match_query":
                T = None if v is None else np.asarray(v, np.float64)[:3, :4].ravel()
                out.update({c: None if T is None else float(T[k]) for k, c in enumerate(T_COLUMNS)})
            elif f.name == "sigmas":
                s = None if v is None else np.asarray(v, np.float64).ravel()
                out.update({c: None if s is None else float(s[k])
                            for k, c in enumerate(SIGMA_COLUMNS)})
            elif isinstance(v, bool | np.bool_):
                out[f.name] = bool(v)
            elif isinstance(v, float | np.floating):
                out[f.name] = None if not math.isfinite(v) else float(v)
            elif isinstance(v, np.integer):
                out[f.name] = int(v)
            else:
                out[f.name] = v
        return {c: out[c] for c in LOOP_CSV_COLUMNS}


def sigmas_of(covariance: np.ndarray | None) -> np.ndarray | None:
    """The 6 standard deviations of a 6x6 Pose3 covariance (None passes through)."""
    if covariance is None:
        return None
    return np.sqrt(np.clip(np.diag(np.asarray(covariance, np.float64)), 0.0, None))


def _cell(v: object) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "1" if v else "0"
    if isinstance(v, float):
        return f"{v:.9g}"
    return str(v)


def write_loops_csv(path: str | Path, rows: Iterable[LoopRow]) -> Path:
    """Write rows as loops.csv (header LOOP_CSV_COLUMNS), atomically; returns the path."""
    buf = io.StringIO(newline="")
    w = csv.writer(buf)
    w.writerow(LOOP_CSV_COLUMNS)
    for row in rows:
        w.writerow([_cell(v) for v in row.to_cells().values()])
    return atomic_write_text(path, buf.getvalue())


def write_loops_json(path: str | Path, rows: Iterable[LoopRow]) -> Path:
    """The same rows as a JSON list of objects (keys LOOP_CSV_COLUMNS), atomically."""
    return atomic_write_text(path, json.dumps([r.to_cells() for r in rows], indent=1))


_INTS = {"query", "match", "inliers"}
_BOOLS = {"detector_accepted", "graph_accepted", "gt_loop"}
_STRS = {"graph_status", "reason", "method"}


def _parse(name: str, text: str, where: str) -> object:
    if name in _STRS:
        return text
    if text == "":
        return None
    try:
        if name in _INTS:
            return int(text)
        if name in _BOOLS:
            if text not in ("0", "1"):
                raise ValueError(text)
            return text == "1"
        value = float(text)
        if not math.isfinite(value):  # the writer leaves unknown values blank
            raise ValueError(text)
        return value
    except ValueError:
        raise ValueError(f"{where}: column {name!r} has {text!r}") from None


def read_loops_csv(path: str | Path) -> list[LoopRow]:
    """Rows of a loops.csv written by `write_loops_csv`; ValueError naming the file, line and
    column on a different header or an unreadable cell."""
    path = Path(path)
    with path.open(newline="", encoding="utf-8") as fh:
        reader = csv.reader(fh)
        header = tuple(next(reader, ()))
        if header != LOOP_CSV_COLUMNS:
            missing = [c for c in LOOP_CSV_COLUMNS if c not in header]
            raise ValueError(f"{path}: not a fildslam loops.csv (header differs; missing "
                             f"{missing[:4]}, see docs/outputs.md)")
        rows = []
        for lineno, cells in enumerate(reader, start=2):
            if len(cells) != len(header):
                raise ValueError(f"{path}:{lineno}: {len(cells)} cells, expected {len(header)}")
            values = {n: _parse(n, t, f"{path}:{lineno}") for n, t in zip(header, cells,
                                                                           strict=True)}
            if values["query"] is None:
                raise ValueError(f"{path}:{lineno}: column 'query' is empty")
            T = [values.pop(c) for c in T_COLUMNS]
            s = [values.pop(c) for c in SIGMA_COLUMNS]
            for name, cells_of in (("T_mq", T), ("sigma", s)):
                given = sum(v is not None for v in cells_of)
                if 0 < given < len(cells_of):
                    raise ValueError(f"{path}:{lineno}: {given} of the {len(cells_of)} "
                                     f"{name}_* cells are filled: all or none")
            if T[0] is not None:
                values["T_match_query"] = np.vstack([np.reshape(T, (3, 4)), [0, 0, 0, 1.0]])
            if s[0] is not None:
                values["sigmas"] = np.asarray(s, np.float64)
            rows.append(LoopRow(**values))
    return rows


def candidate_pairs(results: Iterable) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(query, candidate, similarity) arrays of every candidate the detector retrieved, from
    `LoopResult`s (anything with query_index and candidates[].index / .similarity)."""
    triples = [(r.query_index, c.index, c.similarity) for r in results for c in r.candidates]
    if not triples:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
    q, m, s = zip(*triples, strict=True)
    return np.asarray(q, np.int64), np.asarray(m, np.int64), np.asarray(s, np.float64)
