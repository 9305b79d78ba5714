"""`fildslam eval-batch`: many estimate / ground-truth pairs into one table (like evo_res).

Each pair goes through `slam.evaluate.evaluate_trajectory` (so the numbers are exactly what
`fildslam eval` prints: ATE SE(3) / Sim(3), RPE at 1 frame and 100 m, KITTI segment errors,
all from slam/metrics.py). A pair that cannot be evaluated becomes a row with its error.
"""

from __future__ import annotations

import csv
import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from slam.run_folder import atomic_write_text

COLUMNS = (
    "name", "estimate", "ground_truth", "status", "num_poses", "association", "path_length_m",
    "align", "ate_rmse_m", "ate_se3_rmse_m", "ate_se3_mean_m", "ate_se3_median_m",
    "ate_se3_max_m", "ate_sim3_rmse_m", "sim3_scale",
    "rpe_trans_1frame_m_rmse", "rpe_rot_1frame_deg_rmse",
    "rpe_trans_100m_m_rmse", "rpe_rot_100m_deg_rmse",
    "kitti_t_rel_percent", "kitti_r_rel_deg_per_100m", "kitti_segments", "error",
)


@dataclass(frozen=True)
class Pair:
    """One estimate to evaluate against one ground truth."""

    name: str
    estimate: Path
    ground_truth: Path


def pairs_from_args(estimates: list[Path], gts: list[Path]) -> list[Pair]:
    """Estimates with one ground truth for all, or one per estimate (in order)."""
    if not gts:
        raise ValueError("give the ground truth: --gt GT (one for all, or one per estimate)")
    if len(gts) not in (1, len(estimates)):
        raise ValueError(f"{len(estimates)} estimates but {len(gts)} --gt files: give one "
                         "ground truth for all, or one per estimate")
    given = {Path(g).resolve() for g in gts}
    both = [str(e) for e in estimates if Path(e).resolve() in given]
    if both:  # `--gt A B` reads B as an estimate: each ground truth needs its own --gt
        raise ValueError(f"{', '.join(both)} is given as an estimate and as --gt: repeat "
                         "--gt for each ground truth (--gt A --gt B)")
    gts = gts * len(estimates) if len(gts) == 1 else gts
    return [Pair(str(e), Path(e), Path(g)) for e, g in zip(estimates, gts, strict=True)]


def pairs_from_file(path: Path) -> list[Pair]:
    """A CSV with columns estimate, ground_truth and optionally name; relative paths are from
    the file's folder."""
    if not path.is_file():
        raise ValueError(f"{path}: pairs file not found")
    with path.open(newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        missing = {"estimate", "ground_truth"} - set(reader.fieldnames or [])
        if missing:
            raise ValueError(f"{path}: needs columns estimate, ground_truth (and optionally "
                             f"name); missing {', '.join(sorted(missing))}")
        rows = list(reader)

    def resolve(p: str) -> Path:
        return Path(p) if Path(p).is_absolute() else path.parent / p

    for lineno, r in enumerate(rows, start=2):
        if not r.get("estimate") or not r.get("ground_truth"):
            raise ValueError(f"{path}:{lineno}: a row needs both an estimate and a "
                             "ground_truth")
    return [Pair(r.get("name") or r["estimate"], resolve(r["estimate"]),
                 resolve(r["ground_truth"])) for r in rows]


def _stat(d: dict, key: str) -> float | None:
    return None if "skipped" in d else d.get(key)


def flatten(result: dict) -> dict[str, Any]:
    """The table columns of one `evaluate_trajectory` result."""
    ate, rpe, kitti = result["ate"], result["rpe"], result["kitti"]
    return {
        "num_poses": result["num_poses"], "association": result["association"],
        "path_length_m": result["path_length_m"], "align": result["align"],
        "ate_rmse_m": result["ate_rmse_m"], "ate_se3_rmse_m": _stat(ate["se3"], "rmse"),
        "ate_se3_mean_m": _stat(ate["se3"], "mean"),
        "ate_se3_median_m": _stat(ate["se3"], "median"),
        "ate_se3_max_m": _stat(ate["se3"], "max"), "ate_sim3_rmse_m": _stat(ate["sim3"], "rmse"),
        "sim3_scale": _stat(ate["sim3"], "scale"),
        **{f"rpe_{k}_rmse": _stat(rpe[k], "rmse") for k in
           ("trans_1frame_m", "rot_1frame_deg", "trans_100m_m", "rot_100m_deg")},
        "kitti_t_rel_percent": kitti.get("t_rel_percent"),
        "kitti_r_rel_deg_per_100m": kitti.get("r_rel_deg_per_100m"),
        "kitti_segments": kitti.get("num_segments"),
    }


def evaluate_pairs(pairs: list[Pair], align: str = "se3", max_diff: float = 0.01) -> list[dict]:
    """One row per pair (COLUMNS); failures carry status "failed" and the error."""
    from slam.datasets.base import DatasetError
    from slam.evaluate import evaluate_trajectory

    if align not in ("se3", "sim3", "none"):
        raise ValueError(f"unknown alignment {align!r}; expected 'se3', 'sim3' or 'none'")
    rows = []
    for p in pairs:
        row: dict[str, Any] = dict.fromkeys(COLUMNS)
        row.update(name=p.name, estimate=str(p.estimate), ground_truth=str(p.ground_truth))
        try:
            row.update(flatten(evaluate_trajectory(p.estimate, p.ground_truth, align=align,
                                                   max_diff=max_diff)), status="ok")
        except (DatasetError, ValueError, OSError) as exc:
            row.update(status="failed", error=f"{type(exc).__name__}: {exc}")
        rows.append(row)
    return rows


def write_rows(rows: list[dict], csv_path: Path | None, json_path: Path | None) -> None:
    """The table as CSV and / or JSON, each atomically."""
    if csv_path is not None:
        buf = io.StringIO(newline="")
        w = csv.DictWriter(buf, fieldnames=list(COLUMNS), restval="")
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if v is None else repr(v) if isinstance(v, float) else v)
                        for k, v in r.items()})
        atomic_write_text(csv_path, buf.getvalue())
    if json_path is not None:
        atomic_write_text(json_path, json.dumps({"columns": list(COLUMNS), "rows": rows},
                                                indent=2))


def format_rows(rows: list[dict]) -> str:
    """A terminal table: the headline figures of every pair."""
    head = (f"{'name':<32}{'poses':>7}{'ATE m':>10}{'RPE1 m':>10}{'RPE100 m':>10}"
            f"{'t_rel %':>9}{'r_rel':>9}")
    lines = [head, "-" * len(head)]

    def num(v: Any, width: int, fmt: str) -> str:
        return f"{'-':>{width}}" if v is None else f"{v:>{width}{fmt}}"

    for r in rows:
        name = r["name"] if len(r["name"]) <= 31 else "..." + r["name"][-28:]
        if r["status"] != "ok":
            lines.append(f"{name:<32}  failed: {r['error']}")
            continue
        lines.append(f"{name:<32}{r['num_poses']:>7}{num(r['ate_rmse_m'], 10, '.4f')}"
                     f"{num(r['rpe_trans_1frame_m_rmse'], 10, '.4f')}"
                     f"{num(r['rpe_trans_100m_m_rmse'], 10, '.4f')}"
                     f"{num(r['kitti_t_rel_percent'], 9, '.3f')}"
                     f"{num(r['kitti_r_rel_deg_per_100m'], 9, '.4f')}")
    return "\n".join(lines)
