"""The sweep's one table (results.csv + results.json, each written atomically) and its plot."""

from __future__ import annotations

import csv
import io
import json
import logging
import math
from pathlib import Path
from typing import Any

from slam.run_folder import atomic_path, atomic_write_text
from slam.sweeps.cells import LOOPS_METRICS, RUN_METRICS
from slam.sweeps.grid import Grid

log = logging.getLogger(__name__)

HEAD = ("cell", "config", "sequence", "status")
TAIL = ("total_ms_mean", "seconds", "host", "run_id", "finished_at", "error")
DEFAULT_Y = {"loops": "recall_at_100_precision", "run": "ate_corrected_m"}


def columns(grid: Grid) -> list[str]:
    """Table columns: identity, swept parameters, the mode's metrics, bookkeeping."""
    metrics = LOOPS_METRICS if grid.spec.mode == "loops" else RUN_METRICS
    return [*HEAD, *grid.swept_keys, *metrics, *TAIL]


def make_row(grid: Grid, cell_index: int, result: dict) -> dict[str, Any]:
    """The table row of a cell from its run result (ok or failed)."""
    cell = grid.cells[cell_index]
    row: dict[str, Any] = dict.fromkeys(columns(grid))
    row.update(cell=cell.name, config=cell.config_name, sequence=cell.sequence_name,
               status=result["status"])
    row.update({k: cell.overrides.get(k) for k in grid.swept_keys})
    row.update(result.get("metrics") or {})
    for k in ("seconds", "host", "run_id", "finished_at", "error"):
        row[k] = result.get(k)
    return row


def _text(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, dict | list | bool):
        return json.dumps(v)
    return " / ".join(ln.strip() for ln in str(v).splitlines() if ln.strip())  # one CSV line


def write_table(out: Path, grid: Grid, rows: list[dict], report: dict) -> tuple[Path, Path]:
    """results.csv (one row per cell, grid order) and results.json (rows plus the report)."""
    cols = columns(grid)
    buf = io.StringIO(newline="")
    w = csv.writer(buf)
    w.writerow(cols)
    for r in rows:
        w.writerow([_text(r.get(c)) for c in cols])
    csv_path = atomic_write_text(out / "results.csv", buf.getvalue())
    doc = {"grid": str(grid.path), "mode": grid.spec.mode, "swept": grid.swept_keys,
           "columns": cols, **report, "rows": rows}
    json_path = atomic_write_text(out / "results.json", json.dumps(doc, indent=2, default=str))
    return csv_path, json_path


def _number(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    return None if math.isnan(v) else float(v)


def category_order(values: list[Any]) -> list[str]:
    """The distinct values as axis labels, numbers first in numeric order (5, 10, 100: as
    text 100 sorted before 5), then the rest as text."""
    def key(v: Any) -> tuple:
        number = _number(v)
        return (0, number, "") if number is not None else (1, 0.0, _text(v))

    return [_text(v) for v in sorted({_text(v): v for v in values}.values(), key=key)]


def plot_sweep(path: Path, grid: Grid, rows: list[dict]) -> Path | None:
    """The metric (plot.y, default by mode) against one swept value (plot.x, default the first
    swept key), one line per sequence and setting of the other keys; None when nothing to plot."""
    keys = grid.swept_keys
    x_key = grid.spec.plot.x or (keys[0] if keys else "config")
    y_key = grid.spec.plot.y or DEFAULT_Y[grid.spec.mode]
    ok = [r for r in rows if r["status"] == "ok" and _number(r.get(y_key)) is not None]
    if not ok:
        log.warning("no finished cell has %s: no sweep plot", y_key)
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    xs = [r.get(x_key) for r in ok]
    numeric = all(_number(x) is not None for x in xs)
    labels = category_order(xs)
    groups: dict[str, list[tuple[float, float]]] = {}
    for r in ok:
        others = [f"{k.split('.')[-1]}={_text(r.get(k))}" for k in keys if k != x_key]
        name = " ".join([r["sequence"], *others])
        x = float(r[x_key]) if numeric else float(labels.index(_text(r.get(x_key))))
        groups.setdefault(name, []).append((x, float(r[y_key])))
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for name, pts in sorted(groups.items()):
        pts.sort()
        ax.plot([p[0] for p in pts], [p[1] for p in pts], "o-", label=name)
    if not numeric:
        ax.set_xticks(range(len(labels)), labels, rotation=30, ha="right")
    ax.set_xlabel(x_key)
    ax.set_ylabel(y_key)
    ax.set_title(f"sweep: {y_key} vs {x_key} ({len(ok)} of {len(rows)} cells)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return path
