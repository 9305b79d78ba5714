"""`fildslam sweep GRID.yaml --out DIR`: every (config, sequence) cell of a grid as one Ray task.

DIR after a sweep::

    grid.yaml                  the grid file as run
    cells/NAME/                one folder per cell, written atomically (loopclosure.files):
        cell.json              the cell: overrides, full config, sequence, spec hash
        <run outputs>          what `fildslam loops` / `fildslam run` writes
        result.json            its table row, status ok or failed (written last)
    results.csv, results.json  the table (rewritten atomically after every finished cell)
    sweep.png                  the metric against the swept value

Resuming: a cell whose folder holds a result.json with status ok and the same spec hash is
not run again; failed, missing or changed cells are. Only the driver writes DIR (workers
return their files), so a cluster's workers need the datasets at the same paths, not DIR.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import os
import shutil
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from loopclosure.files import atomic_folder
from slam.run_folder import atomic_write_text
from slam.sweeps.cells import describe, run_cell
from slam.sweeps.grid import Cell, Grid, GridError, load_grid
from slam.sweeps.table import make_row, plot_sweep, write_table

log = logging.getLogger(__name__)


class SweepError(RuntimeError):
    """The sweep as a whole cannot run (DIR locked or unusable, Ray unavailable)."""


@contextlib.contextmanager
def _locked(out: Path) -> Iterator[None]:
    """Hold DIR/.sweep.lock (released by the kernel even when the driver is killed)."""
    fh = open(out / ".sweep.lock", "w")  # noqa: SIM115 - held for the whole block
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError as exc:
        fh.close()
        raise SweepError(f"{out}: another sweep is running in this folder") from exc
    try:
        yield
    finally:
        fcntl.flock(fh, fcntl.LOCK_UN)
        fh.close()


def _clean_partial(cells_dir: Path) -> None:
    """Remove half-written cell folders a killed driver left (atomic_folder's temporaries)."""
    for p in cells_dir.glob(".*"):
        if p.is_dir() and (".saving-" in p.name or ".old-" in p.name):
            shutil.rmtree(p, ignore_errors=True)


def finished_result(folder: Path, cell: Cell) -> dict | None:
    """The stored result of a complete, successful cell with this spec, else None."""
    try:
        result = json.loads((folder / "result.json").read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if result.get("status") != "ok" or result.get("spec_hash") != cell.spec_hash:
        return None
    return result


def _write_cell(folder: Path, cell: Cell, result: dict) -> None:
    """The cell folder, atomically: its files, cell.json, then result.json."""
    files = result.pop("files", {}) or {}
    with atomic_folder(folder) as tmp:
        for name, data in files.items():
            target = tmp / name
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(data)
        (tmp / "cell.json").write_text(cell.model_dump_json(indent=2))
        (tmp / "result.json").write_text(json.dumps(result, indent=2, default=str))


def _start_ray(address: str | None, num_cpus: int | None, verbose: bool):
    try:
        import ray
    except ImportError as exc:
        raise SweepError("the sweep runs on Ray: pip install 'fildslam[sweep]'") from exc
    if ray.is_initialized():
        return ray, False
    if address is None:
        ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=verbose,
                 logging_level=logging.INFO if verbose else logging.WARNING)
    else:
        if num_cpus is not None:
            raise SweepError("--num-cpus is for a local Ray instance; a cluster has its own")
        ray.init(address=address, log_to_driver=verbose)
    return ray, True


def run_sweep(grid_path: str | Path, out: str | Path, *, address: str | None = None,
              num_cpus: int | None = None, verbose: bool = False,
              echo: Callable[[str], None] = print) -> dict:
    """Run (or resume) the sweep of `grid_path` into `out`; returns the report written with
    the table: counts, computed / skipped / failed cell names, the table and plot paths.

    `address`: an existing Ray cluster ("auto", "ray://host:10001", ...); else a local Ray
    instance with `num_cpus` CPUs (default: all). One failing cell never stops the sweep.
    """
    grid = load_grid(grid_path)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise SweepError(f"--out {out} is a file, not a folder")
    previous = out / "grid.yaml"
    if previous.is_file() and previous.read_text() != grid.path.read_text():
        raise SweepError(f"--out {out} holds the sweep of another grid ({previous} differs "
                         f"from {grid.path}): give another --out, or the same grid to resume")
    cells_dir = out / "cells"
    cells_dir.mkdir(parents=True, exist_ok=True)
    with _locked(out):
        _clean_partial(cells_dir)
        (out / "sweep.png").unlink(missing_ok=True)  # drawn again from this run's table
        atomic_write_text(out / "grid.yaml", grid.path.read_text())
        return _sweep(grid, out, address, num_cpus, verbose, echo)


def _sweep(grid: Grid, out: Path, address: str | None, num_cpus: int | None, verbose: bool,
           echo: Callable[[str], None]) -> dict:
    run_id = f"{time.strftime('%Y%m%dT%H%M%S')}-{os.getpid()}"
    rows: list[dict | None] = [None] * len(grid.cells)
    report: dict = {"run_id": run_id, "computed": [], "skipped": [], "failed": []}
    pending: list[int] = []
    for i, cell in enumerate(grid.cells):
        done = finished_result(out / "cells" / cell.name, cell)
        if done is not None:
            rows[i] = make_row(grid, i, done)
            report["skipped"].append(cell.name)
        else:
            pending.append(i)
    echo(f"sweep {grid.path.name}: {len(grid.cells)} cells, {len(report['skipped'])} "
         f"finished before, {len(pending)} to run")

    def finish(i: int, result: dict) -> None:
        cell = grid.cells[i]
        result.update(run_id=run_id, spec_hash=cell.spec_hash, cell=cell.name,
                      finished_at=time.strftime("%Y-%m-%dT%H:%M:%S"))
        _write_cell(out / "cells" / cell.name, cell, result)
        rows[i] = make_row(grid, i, result)
        report["computed" if result["status"] == "ok" else "failed"].append(cell.name)
        echo(f"[{sum(r is not None for r in rows)}/{len(rows)}] {cell.name}: "
             f"{result['status']} {describe(result)}")
        _write(out, grid, rows, report)

    invalid = [i for i in pending if grid.cells[i].config_error]
    for i in invalid:  # fails its own cells only, without a task
        finish(i, {"status": "failed", "error": grid.cells[i].config_error, "seconds": 0.0})
    tasks = [i for i in pending if i not in invalid]
    if tasks:
        _run_tasks(grid, tasks, finish, address, num_cpus, verbose)
    return _write(out, grid, rows, report, final=True)


def _run_tasks(grid: Grid, tasks: list[int], finish: Callable[[int, dict], None],
               address: str | None, num_cpus: int | None, verbose: bool) -> None:
    """One Ray task per cell; results are stored as they arrive, in any order."""
    ray, started = _start_ray(address, num_cpus, verbose)
    try:
        total = ray.cluster_resources().get("CPU", 0)
        need = grid.spec.cpus_per_cell
        if need > total:
            raise GridError(f"{grid.path}: field 'cpus_per_cell': {need} CPUs per cell, but "
                            f"the Ray cluster has {total:g}")
        remote = ray.remote(run_cell).options(num_cpus=need, max_retries=grid.spec.retries)
        refs = {remote.remote(grid.cells[i].model_dump(mode="json")): i for i in tasks}
        waiting = list(refs)
        while waiting:
            ready, waiting = ray.wait(waiting, num_returns=1)
            i = refs[ready[0]]
            try:
                result = ray.get(ready[0])
            except Exception as exc:  # noqa: BLE001 - a dead worker fails its cell only
                result = {"status": "failed", "error": f"{type(exc).__name__}: {exc}"}
            finish(i, result)
    finally:
        if started:
            ray.shutdown()


def _write(out: Path, grid: Grid, rows: list[dict | None], report: dict,
           final: bool = False) -> dict:
    done = [r for r in rows if r is not None]
    report = {**report, "n_cells": len(rows), "n_ok": sum(r["status"] == "ok" for r in done),
              "n_failed": sum(r["status"] != "ok" for r in done), "complete": final}
    csv_path, json_path = write_table(out, grid, done, report)
    report.update(table_csv=str(csv_path), table_json=str(json_path))
    if final:
        try:
            plot = plot_sweep(out / "sweep.png", grid, done)
        except ImportError as exc:
            log.warning("no sweep plot: %s", exc)
            plot = None
        report["plot"] = None if plot is None else str(plot)  # run_sweep removed the old one
        write_table(out, grid, done, report)
    return report
