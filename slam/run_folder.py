"""Output folders that never mix two runs, and files that are never half written.

Every output file goes to a temporary name in its own folder and is renamed over the target
only once complete (`atomic_path`), so a kill during writing leaves either the old file or
the new one, never a truncated one. `prepare_run_folder` runs before the first frame: it
checks that `--out` can be a folder, and refuses one that holds another run's outputs unless
`overwrite`, in which case those outputs are deleted first (no stale plot survives).
`summary.json` is written last by every command, so its absence marks an incomplete run.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

# every file name a run / loops command writes (and nothing else is ever deleted)
RUN_OUTPUTS = (
    "summary.json", "loops.csv", "graph.g2o",
    "poses_odometry.txt", "poses_corrected.txt",
    "poses_odometry_tum.txt", "poses_corrected_tum.txt",
    "trajectory.png", "ate_along_path.png", "timing.png", "pr_curve.png", "pr.png",
    "similarity.png",
    "poses_map_session.txt", "poses_merged.txt", "loops_cross_session.csv",  # run --map
)
_TMP_TAG = ".fildslam-tmp"


class RunFolderError(RuntimeError):
    """--out cannot be used as asked (a file, not creatable, or another run inside)."""


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside `path`; rename it onto `path` when the block succeeds,
    delete it when the block raises."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}{_TMP_TAG}")
    try:
        yield tmp
        if not tmp.exists():
            raise FileNotFoundError(f"nothing was written to {tmp} for {path}")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write `text` to `path` through a temporary file and a rename; returns the path."""
    path = Path(path)
    with atomic_path(path) as tmp, open(tmp, "w", encoding="utf-8", newline="") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    return path


def previous_run_files(out: Path) -> list[Path]:
    """Outputs of an earlier run (and temporary files of a killed one) inside `out`."""
    if not out.is_dir():
        return []
    found = [out / name for name in RUN_OUTPUTS if (out / name).exists()]
    return found + sorted(out.glob(f".*{_TMP_TAG}"))


def check_run_folder(out: str | Path, overwrite: bool = False) -> None:
    """What `prepare_run_folder` refuses, checked without touching anything: the first
    check of a run, so a reused --out is named before the dataset is opened."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise RunFolderError(f"--out {out} is a file, not a folder")
    if out.is_dir():
        if not os.access(out, os.W_OK | os.X_OK):
            raise RunFolderError(f"--out {out} is not writable")
        old = previous_run_files(out)
        if old and not overwrite:
            names = ", ".join(p.name for p in old[:4]) + (" ..." if len(old) > 4 else "")
            raise RunFolderError(
                f"--out {out} holds another run ({names}); pass --overwrite to replace it, "
                "or choose another folder")


def prepare_run_folder(out: str | Path, overwrite: bool = False) -> Path:
    """Make `out` ready for a new run before any work is done; returns it.

    Raises RunFolderError when `out` is a file, cannot be created or written, or holds
    another run's outputs and `overwrite` is False (check_run_folder). With `overwrite` those
    outputs (only the names in RUN_OUTPUTS) are deleted; any other content (e.g. a rendered
    world) stays.
    """
    out = Path(out)
    check_run_folder(out, overwrite)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RunFolderError(f"--out {out} cannot be created: {exc}") from exc
    if not os.access(out, os.W_OK | os.X_OK):
        raise RunFolderError(f"--out {out} is not writable")
    for p in previous_run_files(out):
        p.unlink()
    return out
