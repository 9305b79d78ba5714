"""One sweep cell, run where Ray puts it: the `loops` or `run` machinery into a scratch folder,
returned to the driver as files plus one table row (the driver alone writes the sweep folder,
so workers need no shared file system, only the datasets at the same paths).
"""

from __future__ import annotations

import json
import os
import socket
import tempfile
import time
import traceback
from pathlib import Path
from typing import Any

# summary keys copied into the table, per mode (missing ones are left empty)
LOOPS_METRICS = ("n_queries", "n_detections", "n_gt_queries", "true_positives",
                 "false_positives", "precision", "recall", "recall_at_100_precision",
                 "tau_at_100_precision")
RUN_METRICS = ("n_frames", "ate_odometry_m", "ate_corrected_m", "t_rel_odometry_percent",
               "t_rel_corrected_percent", "r_rel_corrected_deg_per_100m", "n_loops_detected",
               "n_loops_accepted", "n_loops_rejected", "n_loops_accepted_unlabelled",
               "precision", "recall", "recall_at_100_precision")
MAX_FILE_BYTES = 64 << 20  # a cell's outputs come back through Ray's object store


def cell_threads(cpus: int, overlap: bool) -> tuple[int, bool]:
    """(threads per library, overlap) for a run cell of `cpus` Ray CPUs: the pipeline's two
    overlapped halves get half each; with one CPU the halves run in turn (same results)."""
    if overlap and cpus >= 2:
        return cpus // 2, True
    return cpus, False


def _metrics(mode: str, summary: dict) -> dict[str, Any]:
    keys = LOOPS_METRICS if mode == "loops" else RUN_METRICS
    row = {k: summary.get(k) for k in keys}
    total = summary.get("timing_ms", {}).get("total")
    row["total_ms_mean"] = None if not total else total.get("mean")
    return row


def _run_loops(cell: dict, out: Path) -> dict:
    from loopclosure.config import DetectorConfig
    from slam.loops import run_loops

    seq = cell["sequence"]
    return run_loops(seq["kind"], seq["path"], sequence=seq["sequence"], gt=seq["gt"],
                     config=DetectorConfig.model_validate(cell["config"]["detector"]),
                     out=out, max_frames=seq["max_frames"], progress=False,
                     stride=seq["stride"], threads=cell["cpus"])


def _run_pipeline(cell: dict, out: Path) -> dict:
    from slam.config import SlamConfig
    from slam.run import run_sequence

    seq = cell["sequence"]
    config = SlamConfig.model_validate(cell["config"])
    threads, overlap = cell_threads(cell["cpus"], config.run.overlap)
    config.run.overlap = overlap
    config.run.progress = False
    return run_sequence(seq["kind"], seq["path"], out, config=config, sequence=seq["sequence"],
                        odometry=seq["odometry"], gt_loops_path=seq["gt"],
                        max_frames=seq["max_frames"], threads=threads, **seq["options"])


def _collect(folder: Path) -> dict[str, bytes]:
    files = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            if p.stat().st_size > MAX_FILE_BYTES:
                raise RuntimeError(f"cell output {p.name} is over {MAX_FILE_BYTES >> 20} MiB")
            files[str(p.relative_to(folder))] = p.read_bytes()
    return files


def run_cell(cell: dict) -> dict:
    """Run one cell (a `Cell.model_dump(mode="json")`); never raises.

    Returns {"status": "ok", "metrics", "files", "seconds", "host", "pid"} or
    {"status": "failed", "error", "traceback", ...}: a failing cell is a row, not a crash.
    """
    start = time.perf_counter()
    info = {"host": socket.gethostname(), "pid": os.getpid()}
    try:
        if cell.get("config_error"):
            raise ValueError(cell["config_error"])
        with tempfile.TemporaryDirectory(prefix="fildslam-cell-") as tmp:
            out = Path(tmp) / "out"
            runner = _run_loops if cell["mode"] == "loops" else _run_pipeline
            summary = runner(cell, out)
            files = _collect(out)
    except Exception as exc:  # noqa: BLE001 - recorded in the table, the sweep goes on
        return {"status": "failed", "error": f"{type(exc).__name__}: {exc}",
                "traceback": traceback.format_exc(limit=8),
                "seconds": time.perf_counter() - start, **info}
    return {"status": "ok", "metrics": _metrics(cell["mode"], summary), "files": files,
            "seconds": time.perf_counter() - start,
            "thread_budget": summary.get("thread_budget"), **info}


def describe(result: dict) -> str:
    """One line for the log."""
    if result["status"] == "ok":
        return json.dumps({k: v for k, v in result["metrics"].items() if v is not None})
    return result["error"].splitlines()[0]
