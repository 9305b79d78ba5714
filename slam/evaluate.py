"""`fildslam eval REF EST`: all trajectory metrics of one estimate as a JSON-ready dict.

Reads KITTI or TUM files (auto-detected), pairs the poses (by nearest timestamp when both
have timestamps, else by index when both have the same length), and computes ATE (SE(3) and
Sim(3) Umeyama alignment, and none), RPE (1 frame and 100 m, translation and rotation) and the KITTI
devkit segment errors. `format_table` renders the dict for the terminal.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from slam.datasets.base import DatasetError
from slam.metrics import ate, kitti_segment_errors, path_distances, rpe
from slam.trajectory import associate_by_time, read_poses, read_timestamps

RPE_SETTINGS = (
    ("trans_1frame_m", 1, "frames", "trans"),
    ("rot_1frame_deg", 1, "frames", "rot"),
    ("trans_100m_m", 100.0, "meters", "trans"),
    ("rot_100m_deg", 100.0, "meters", "rot"),
)


def _load(path: Path, times_path: str | Path | None) -> tuple[np.ndarray | None, np.ndarray]:
    stamps, poses = read_poses(path)
    if times_path is not None:
        times_path = Path(times_path)
        stamps = read_timestamps(times_path, strict=True)  # a repeat pairs two poses with one
        if stamps.shape[0] != poses.shape[0]:
            raise DatasetError(
                times_path, f"{stamps.shape[0]} timestamps for {poses.shape[0]} poses in {path}"
            )
    return stamps, poses


def associate(
    est_path: Path,
    est: tuple[np.ndarray | None, np.ndarray],
    gt_path: Path,
    gt: tuple[np.ndarray | None, np.ndarray],
    max_diff: float,
) -> tuple[np.ndarray, np.ndarray, str]:
    """(est poses, gt poses, how) paired one to one, or DatasetError when they cannot be."""
    (t_est, p_est), (t_gt, p_gt) = est, gt
    if t_est is not None and t_gt is not None:
        i_est, i_gt = associate_by_time(t_est, t_gt, max_diff)
        if i_est.size < 3:
            raise DatasetError(
                est_path,
                f"only {i_est.size} timestamps match {gt_path} within {max_diff} s "
                "(need at least 3)",
            )
        how = f"timestamps within {max_diff} s: {i_est.size} of {min(len(t_est), len(t_gt))}"
        return p_est[i_est], p_gt[i_gt], how
    if p_est.shape[0] != p_gt.shape[0]:
        raise DatasetError(
            est_path,
            f"{p_est.shape[0]} poses but the ground truth {gt_path} has {p_gt.shape[0]}, and "
            "without timestamps for both they cannot be associated (use TUM files, or give "
            "a KITTI file its times: `fildslam eval --ref-times` / `--est-times`)",
        )
    return p_est, p_gt, "index"


def evaluate_poses(est: np.ndarray, gt: np.ndarray, align: str = "se3") -> dict:
    """All metrics of paired (N, 4, 4) pose arrays as a JSON-serialisable dict."""
    if align not in ("se3", "sim3", "none"):
        raise ValueError(f"unknown alignment {align!r}; expected 'se3', 'sim3' or 'none'")
    out: dict = {"num_poses": int(est.shape[0]), "align": align}
    out["path_length_m"] = float(path_distances(gt)[-1])
    out["ate"] = {}
    for mode in dict.fromkeys(("se3", "sim3", align)):
        try:
            res = ate(est, gt, align=mode)
        except ValueError as exc:  # e.g. a straight path: no alignment is determined
            if mode == align:
                hint = "" if align == "none" else " (--align none evaluates it unaligned)"
                raise ValueError(f"ATE with {align} alignment: {exc}{hint}") from exc
            out["ate"][mode] = {"skipped": str(exc)}
            continue
        out["ate"][mode] = {**res.summary(), "scale": res.s}
    out["ate_rmse_m"] = out["ate"][align]["rmse"]
    # sim3: the relative metrics too are of the estimate at the aligned scale (as evo's
    # --correct_scale), or a monocular estimate's RPE and t_rel would measure its scale
    scale = out["ate"]["sim3"]["scale"] if align == "sim3" else 1.0
    out["relative_metrics_scale"] = scale
    if scale != 1.0:
        est = est.copy()
        est[:, :3, 3] *= scale
    out["rpe"] = {}
    for key, delta, unit, kind in RPE_SETTINGS:
        try:
            res = rpe(est, gt, delta=delta, delta_unit=unit, kind=kind)
            out["rpe"][key] = {**res.summary(), "pairs": int(res.pairs.shape[0])}
        except ValueError as exc:  # trajectory too short for this delta
            out["rpe"][key] = {"skipped": str(exc)}
    try:
        k = kitti_segment_errors(est, gt)
        out["kitti"] = {
            "t_rel_percent": k.t_rel_percent,
            "r_rel_deg_per_100m": k.r_rel_deg_per_100m,
            "num_segments": k.num_segments,
            "per_length": [vars(p) for p in k.per_length],
        }
    except ValueError as exc:
        out["kitti"] = {"skipped": str(exc)}
    return out


def evaluate_trajectory(
    est_path: str | Path,
    gt_path: str | Path,
    align: str = "se3",
    max_diff: float = 0.01,
    est_times: str | Path | None = None,
    gt_times: str | Path | None = None,
) -> dict:
    """Evaluate the estimate file against the ground-truth file; see `evaluate_poses`.

    align picks the headline `ate_rmse_m` ("se3", "sim3" or "none"); est_times / gt_times are
    optional one-per-line timestamp files for KITTI-format pose files.
    """
    est_path, gt_path = Path(est_path), Path(gt_path)
    est = _load(est_path, est_times)
    gt = _load(gt_path, gt_times)
    p_est, p_gt, how = associate(est_path, est, gt_path, gt, max_diff)
    out = {"estimate": str(est_path), "ground_truth": str(gt_path), "association": how}
    out.update(evaluate_poses(p_est, p_gt, align=align))
    return out


def format_table(result: dict) -> str:
    """Human-readable table of an `evaluate_trajectory` result."""
    lines = [
        f"estimate:     {result.get('estimate', '-')}",
        f"ground truth: {result.get('ground_truth', '-')}",
        (
            f"poses: {result['num_poses']} ({result.get('association', 'index')}), "
            f"path {result['path_length_m']:.1f} m"
        ),
        "",
        f"{'metric':<24}{'rmse':>10}{'mean':>10}{'median':>10}{'std':>10}{'max':>10}",
    ]

    def row(name: str, stats: dict) -> str:
        if "skipped" in stats:
            return f"{name:<24}  skipped: {stats['skipped']}"
        vals = "".join(f"{stats[k]:>10.4f}" for k in ("rmse", "mean", "median", "std", "max"))
        return f"{name:<24}{vals}"

    for mode, stats in result["ate"].items():
        scale = f" (s={stats['scale']:.4f})" if mode == "sim3" and "scale" in stats else ""
        lines.append(row(f"ATE {mode} [m]{scale}", stats))
    names = {
        "trans_1frame_m": "RPE 1 frame [m]",
        "rot_1frame_deg": "RPE 1 frame [deg]",
        "trans_100m_m": "RPE 100 m [m]",
        "rot_100m_deg": "RPE 100 m [deg]",
    }
    for key, stats in result["rpe"].items():
        lines.append(row(names.get(key, key), stats))
    if result.get("relative_metrics_scale", 1.0) != 1.0:
        lines.append(f"(RPE and KITTI of the estimate scaled by s = "
                     f"{result['relative_metrics_scale']:.4f}, the sim3 alignment's)")
    lines.append("")
    kitti = result["kitti"]
    if "skipped" in kitti:
        lines.append(f"KITTI segment errors skipped: {kitti['skipped']}")
    else:
        lines.append(
            f"KITTI: t_rel {kitti['t_rel_percent']:.3f} %, "
            f"r_rel {kitti['r_rel_deg_per_100m']:.4f} deg/100 m "
            f"over {kitti['num_segments']} segments"
        )
        for p in kitti["per_length"]:
            lines.append(
                f"  {p['length_m']:>5.0f} m: t_rel {p['t_rel_percent']:.3f} %, "
                f"r_rel {p['r_rel_deg_per_100m']:.4f} deg/100 m ({p['count']} segments)"
            )
    return "\n".join(lines)
