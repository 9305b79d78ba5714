"""Everything a run leaves in its output folder: poses, loops, graph, summary, plots
(each file documented in docs/outputs.md).

Writing is kept apart from the pipeline so a result can be saved, re-plotted or compared
without re-running it.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from slam import plots
from slam.loop_table import LoopRow, candidate_pairs, sigmas_of, write_loops_csv
from slam.metrics import ate, kitti_segment_errors, path_distances, rotation_angles
from slam.pipeline import STAGES, LoopEvent, PipelineResult
from slam.summary import write_summary
from slam.trajectory import write_kitti_poses, write_tum_poses

log = logging.getLogger(__name__)


def timing_summary(timings_ms: dict[str, np.ndarray]) -> dict[str, dict[str, float]]:
    """Mean and 95th percentile per stage, in milliseconds."""
    return {stage: {"mean": float(np.mean(v)), "p95": float(np.percentile(v, 95))}
            for stage, v in timings_ms.items() if len(v)}


def drift_summary(result: PipelineResult) -> dict:
    """ATE (SE(3) aligned) and KITTI segment errors of both trajectories, when GT exists."""
    gt = result.gt_poses
    if gt is None:
        return {}
    out: dict = {}
    for name, poses in (("odometry", result.odometry_poses), ("corrected", result.corrected_poses)):
        try:
            out[f"ate_{name}_m"] = ate(poses, gt, align="se3").rmse
        except ValueError as exc:  # e.g. a straight path: the alignment is undetermined
            log.warning("no SE(3)-aligned ATE: %s; reporting it unaligned", exc)
            out[f"ate_{name}_m"] = ate(poses, gt, align="none").rmse
            out["ate_alignment"] = "none"
        if path_distances(gt)[-1] >= 100.0:
            try:
                seg = kitti_segment_errors(poses, gt)
            except ValueError as exc:  # a path of 100 m to the centimetre holds no segment
                log.warning("no KITTI segment errors: %s", exc)
                continue
            out[f"t_rel_{name}_percent"] = seg.t_rel_percent
            out[f"r_rel_{name}_deg_per_100m"] = seg.r_rel_deg_per_100m
    return out


def loop_truth(gt_loops: np.ndarray | None, q: int, m: int, tolerance: int) -> bool | None:
    if gt_loops is None:
        return None
    lo, hi = max(0, m - tolerance), min(gt_loops.shape[1], m + tolerance + 1)
    return bool(gt_loops[q, lo:hi].any())


def loop_geometry(gt_poses: np.ndarray | None, lp) -> dict[str, float]:
    """Against GT poses: how far apart the two places are, and the loop pose's error.

    gt_distance_m / gt_angle_deg: separation of the two cameras (a label-free check that a
    loop joins the same place); pose_err_m / pose_err_deg: error of the measured
    T_match_query against the GT relative pose (NaN when no metric pose was computed).
    """
    nan = float("nan")
    if gt_poses is None:
        return {}
    T_true = np.linalg.inv(gt_poses[lp.match_index]) @ gt_poses[lp.query_index]
    out = {"gt_distance_m": float(np.linalg.norm(T_true[:3, 3])),
           "gt_angle_deg": _angle_deg(T_true[:3, :3]), "pose_err_m": nan, "pose_err_deg": nan}
    if lp.T_match_query is not None:
        E = np.linalg.inv(T_true) @ lp.T_match_query
        out["pose_err_m"] = float(np.linalg.norm(E[:3, 3]))
        out["pose_err_deg"] = _angle_deg(E[:3, :3])
    return out


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(rotation_angles(R[None])[0]))


def loop_status(lp: LoopEvent) -> str:
    """The graph's verdict on a detector loop: accepted, rejected, skipped or no pose."""
    if lp.skipped:
        return "skipped"
    if not lp.pose_ok:
        return "no pose"
    return "accepted" if lp.accepted else "rejected"


def loop_rows(result: PipelineResult, gt_loops: np.ndarray | None, tolerance: int
              ) -> list[LoopRow]:
    """One loops.csv row per detector loop: times, verdicts, the loop pose and its sigmas
    and, where GT exists, its truth and geometry."""
    rows = []
    ts = result.timestamps
    for lp in result.loops:
        truth = loop_truth(gt_loops, lp.query_index, lp.match_index, tolerance)
        rows.append(LoopRow(
            query=lp.query_index, match=lp.match_index, query_time_s=float(ts[lp.query_index]),
            match_time_s=float(ts[lp.match_index]), similarity=lp.similarity,
            inliers=lp.n_inliers, detector_accepted=True, graph_accepted=lp.accepted,
            graph_status=loop_status(lp), gt_loop=truth, reason=lp.reason, method=lp.method,
            T_match_query=lp.T_match_query, sigmas=sigmas_of(lp.covariance),
            **loop_geometry(result.gt_poses, lp)))
    return rows


def write_run_outputs(result: PipelineResult, out: str | Path, graph, config_dump: dict,
                      gt_loops: np.ndarray | None = None, tolerance_frames: int = 0,
                      extra: dict | None = None, info: dict | None = None,
                      t_start: float | None = None) -> dict:
    """Write poses (KITTI + TUM), loops.csv, graph.g2o, PNG plots and, last, summary.json
    (its presence marks a complete run), each file atomically.

    info: `slam.summary.run_info` keys, put first in the summary (its dataset_kind picks the
    top view's ground plane, its fps the timing plot's real-time line, its dataset_name the
    titles); t_start: time.perf_counter() at the start, for wall_time_s.
    Returns the summary dict (also written to summary.json).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_kitti_poses(out / "poses_odometry.txt", result.odometry_poses)
    write_kitti_poses(out / "poses_corrected.txt", result.corrected_poses)
    write_tum_poses(out / "poses_odometry_tum.txt", result.timestamps, result.odometry_poses)
    write_tum_poses(out / "poses_corrected_tum.txt", result.timestamps, result.corrected_poses)
    rows = loop_rows(result, gt_loops, tolerance_frames)
    write_loops_csv(out / "loops.csv", rows)
    graph.write_g2o(out / "graph.g2o")

    accepted = result.accepted_loops
    kept = [r for r in rows if r.graph_accepted]
    summary: dict = {
        **(info or {}),
        "sequence": result.sequence_name,
        "n_frames": len(result.odometry_poses),
        "n_loops_detected": len(result.loops),
        "n_loops_accepted": len(accepted),
        "n_loops_rejected": len(result.rejected_loops),
        "n_loops_skipped": len(result.skipped_loops),
        "failed_odometry_frames": result.failed_odometry_frames,
        **drift_summary(result),
        "timing_ms": timing_summary(result.timings_ms),
    }
    if gt_loops is not None:
        summary["n_loops_accepted_unlabelled"] = int(sum(r.gt_loop is False for r in kept))
    if result.gt_poses is not None and kept:
        for key in ("gt_distance_m", "gt_angle_deg", "pose_err_m", "pose_err_deg"):
            summary[f"accepted_loop_max_{key}"] = max(getattr(r, key) for r in kept)
    summary.update(extra or {})
    summary["config"] = config_dump
    summary["plots"] = write_run_plots(out, result, rows, summary, gt_loops)
    if t_start is not None:
        summary["wall_time_s"] = round(time.perf_counter() - t_start, 3)
    write_summary(out, summary)
    return summary


def _verdicts(rows: list[LoopRow]) -> list[str]:
    return plots.loop_verdicts([r.graph_accepted for r in rows], [r.gt_loop for r in rows])


def write_run_plots(out: Path, result: PipelineResult, rows: list[LoopRow], summary: dict,
                    gt_loops: np.ndarray | None = None) -> list[str]:
    """trajectory.png, ate_along_path.png (with GT poses), timing.png, pr_curve.png (with
    loop GT), similarity.png (with detector candidates); returns the names written. A plot
    without data (no loops, no labels) is skipped with a log message."""
    name = summary.get("dataset_name") or result.sequence_name
    frame = plots.world_frame(summary.get("dataset_kind"))
    a, b = (plots.AXIS_NAMES[i] for i in plots.ground_plane(frame))
    shown = [r for r in rows if r.graph_status != "skipped"]
    written = ["trajectory.png"]
    plots.plot_trajectories(out / "trajectory.png", gt=result.gt_poses,
                            odometry=result.odometry_poses, corrected=result.corrected_poses,
                            loops=[(r.query, r.match) for r in shown], verdicts=_verdicts(shown),
                            frame=frame, title=f"{name}: top view ({a}-{b} ground plane)")
    if result.gt_poses is not None:
        align = "none" if len(result.gt_poses) < 3 else "se3"
        errors = {k: _ate_errors(p, result.gt_poses, align)
                  for k, p in (("odometry", result.odometry_poses),
                               ("corrected", result.corrected_poses))}
        plots.plot_ate_along_path(out / "ate_along_path.png", errors,
                                  path_distances(result.gt_poses), title=f"{name}: ATE")
        written.append("ate_along_path.png")
    fps = summary.get("fps")
    plots.plot_timing(out / "timing.png", {k: v for k, v in result.timings_ms.items()
                                           if k in STAGES and k != "total"},
                      title=f"{name}: per-frame time", budget_ms=1000.0 / fps if fps else None)
    written.append("timing.png")
    if plots.plot_pr_summary(out / "pr_curve.png", summary, "FILD++",
                             f"{name}: loop detection") is not None:
        written.append("pr_curve.png")
    q, m, s = candidate_pairs(result.detector_results)
    if q.size:
        plots.plot_similarity_matrix(
            out / "similarity.png", len(result.odometry_poses), q, m, s,
            loops=[(r.query, r.match) for r in shown], verdicts=_verdicts(shown), gt=gt_loops,
            title=f"{name}: loop similarity")
        written.append("similarity.png")
    else:
        log.info("similarity.png skipped: the detector retrieved no candidates")
    return written


def _ate_errors(poses: np.ndarray, gt: np.ndarray, align: str) -> np.ndarray:
    try:
        return ate(poses, gt, align=align).errors
    except ValueError:
        return ate(poses, gt, align="none").errors
