"""The keys every summary.json shares (`run`, `demo`, `loops`) and its writer.

`run_info` is what identifies a run: the package version, the command, the dataset kind and
name, the input paths, the frame rate, the frame count and the wall time. Every key written
is documented in docs/outputs.md (a test checks it).
"""

from __future__ import annotations

import json
import time
from importlib import metadata
from pathlib import Path

import numpy as np

from slam.run_folder import atomic_write_text


def package_version() -> str:
    """The installed fildslam version, or "unknown" when run from a bare checkout."""
    try:
        return metadata.version("fildslam")
    except metadata.PackageNotFoundError:
        return "unknown"


def input_paths(**paths: str | Path | None) -> dict[str, str | None]:
    """{name: absolute path or None} of a run's inputs."""
    return {k: None if v is None else str(Path(v).resolve()) for k, v in paths.items()}


def run_info(command: str, kind: str, dataset_name: str, inputs: dict[str, str | None],
             fps: float, n_frames: int, t_start: float) -> dict:
    """The identifying keys of a summary; wall time from `t_start` (time.perf_counter())."""
    return {
        "fildslam_version": package_version(),
        "command": command,
        "dataset_kind": kind,
        "dataset_name": dataset_name,
        "inputs": inputs,
        "fps": float(fps),
        "n_frames": int(n_frames),
        "wall_time_s": round(time.perf_counter() - t_start, 3),
    }


def json_default(obj: object) -> object:
    """JSON for numpy scalars / arrays and paths."""
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj)}")


def json_plain(value: object) -> object:
    """`value` as plain JSON values (numpy scalars and arrays, paths, nested containers;
    floats exactly, as json writes repr); TypeError for what JSON cannot hold."""
    return json.loads(json.dumps(value, default=json_default))


def write_summary(out: str | Path, summary: dict) -> Path:
    """out/summary.json, atomically (written last: its presence marks a complete run)."""
    return atomic_write_text(Path(out) / "summary.json",
                             json.dumps(summary, indent=2, default=json_default))
