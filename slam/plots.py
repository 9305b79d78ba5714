"""Figures for evaluation: top view with loop edges, ATE along the path, PR curve, loop
similarity matrix, timing.

Every `plot_*` function builds and returns a matplotlib `Figure` (so tests and callers can
inspect its content) and, when `path` is given, also writes it as a PNG (parent folders
created, atomically). The Agg backend is used through an explicit `Figure` canvas, so nothing
needs a display and the global pyplot state is never touched.

Colours are fixed per meaning across all plots: `TRAJECTORY_STYLES` for ground truth /
odometry / corrected, `VERDICT_COLOURS` for loop edges (true / false / accepted without
labels / rejected).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure

from slam.run_folder import atomic_path

log = logging.getLogger(__name__)

AXIS_NAMES = ("x", "y", "z")
FIG_SIZE = (8.0, 6.0)
DPI = 100
TRAJECTORY_STYLES = {
    "ground truth": ("black", "--"),
    "odometry": ("tab:orange", "-"),
    "corrected": ("tab:blue", "-"),
}
"""name -> (colour, line style) of every trajectory plot and the ATE plot."""
VERDICT_COLOURS = {"true": "tab:green", "false": "tab:red", "accepted": "tab:purple",
                   "rejected": "0.55"}
"""Loop verdict -> edge colour: accepted and labelled true / false, accepted without labels,
rejected (by the loop pose or the graph)."""
GROUND_PLANES = {"camera": (0, 2), "z-up": (0, 1)}
"""World frame convention -> (horizontal, vertical) axes of its top view: camera frames
(x right, y down, z forward; KITTI, the world = first camera) have the ground plane x-z;
z-up frames (ENU, LiDAR, EuRoC's Vicon world) have x-y."""
DATASET_FRAMES = {"kitti": "camera", "synthetic": "camera", "folder": "camera",
                  "euroc": "z-up", "scans": "z-up"}
"""Dataset kind -> the convention of its ground-truth / estimated world frame."""
REALTIME_COLOUR = "tab:red"


def world_frame(kind: str | None, sequence: object = None) -> str:
    """The world-frame convention of a dataset: the sequence's own `world_frame` attribute
    when it declares one, else `DATASET_FRAMES[kind]`, else "camera" (the project's default
    convention, docs/ARCHITECTURE.md)."""
    declared = getattr(sequence, "world_frame", None)
    if isinstance(declared, str) and declared in GROUND_PLANES:
        return declared
    if kind in DATASET_FRAMES:
        return DATASET_FRAMES[kind]
    log.info("dataset kind %r declares no world frame; plotting the camera-frame ground "
             "plane x-z", kind)
    return "camera"


def ground_plane(frame: str) -> tuple[int, int]:
    """(horizontal, vertical) axis indices of the top view of a world-frame convention."""
    if frame not in GROUND_PLANES:
        raise ValueError(f"unknown world frame {frame!r}; expected one of {sorted(GROUND_PLANES)}")
    return GROUND_PLANES[frame]


def loop_verdicts(accepted: Sequence[bool | None], truth: Sequence[bool | None] | None = None
                  ) -> list[str]:
    """Verdict names (VERDICT_COLOURS keys) from accepted flags and optional GT labels."""
    truth = [None] * len(accepted) if truth is None else list(truth)
    if len(truth) != len(accepted):
        raise ValueError(f"loop_verdicts: {len(accepted)} flags but {len(truth)} labels")
    return ["rejected" if not a else "accepted" if t is None else "true" if t else "false"
            for a, t in zip(accepted, truth, strict=True)]


def _new_figure() -> tuple[Figure, Axes]:
    fig = Figure(figsize=FIG_SIZE, dpi=DPI)
    FigureCanvasAgg(fig)
    return fig, fig.add_subplot(1, 1, 1)


def _finish(fig: Figure, path: str | Path | None) -> Figure:
    fig.tight_layout()
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format="png", dpi=DPI)
    return fig


def _positions(poses: np.ndarray | None, name: str) -> np.ndarray | None:
    if poses is None:
        return None
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim == 3 and poses.shape[1:] == (4, 4):
        return poses[:, :3, 3]
    if poses.ndim == 2 and poses.shape[1] == 3:
        return poses
    raise ValueError(f"{name}: expected (N, 4, 4) poses or (N, 3) positions, got {poses.shape}")


def _check_loops(loops, n: int, what: str) -> np.ndarray:
    loops = np.asarray(list(loops), dtype=int).reshape(-1, 2)
    if loops.size and (loops.min() < 0 or loops.max() >= n):
        raise ValueError(f"{what}: loop index out of range 0..{n - 1}")
    return loops


def _verdicts(verdicts: Sequence[str] | None, n: int, what: str) -> list[str]:
    verdicts = ["accepted"] * n if verdicts is None else list(verdicts)
    if len(verdicts) != n:
        raise ValueError(f"{what}: {n} loops but {len(verdicts)} verdicts")
    unknown = sorted(set(verdicts) - set(VERDICT_COLOURS))
    if unknown:
        raise ValueError(f"{what}: unknown verdicts {unknown}; expected {list(VERDICT_COLOURS)}")
    return verdicts


def plot_trajectories(
    path: str | Path | None,
    gt: np.ndarray | None = None,
    odometry: np.ndarray | None = None,
    corrected: np.ndarray | None = None,
    loops: Sequence[tuple[int, int]] = (),
    verdicts: Sequence[str] | None = None,
    frame: str = "camera",
    title: str = "Trajectory (top view)",
) -> Figure:
    """Top view (the ground plane of `frame`, see GROUND_PLANES) of ground truth, odometry
    and corrected trajectories, with thin loop edges coloured by verdict.

    Inputs are (N, 4, 4) poses or (N, 3) positions; at least one must be given. Loop edges
    (query, match) join the corrected poses (or odometry when no corrected trajectory is
    given); `verdicts` names each edge's VERDICT_COLOURS key (default "accepted").
    """
    sets = {"ground truth": _positions(gt, "gt"), "odometry": _positions(odometry, "odometry"),
            "corrected": _positions(corrected, "corrected")}
    if all(p is None for p in sets.values()):
        raise ValueError("plot_trajectories: give at least one of gt, odometry, corrected")
    a, b = ground_plane(frame)
    fig, ax = _new_figure()
    for label, pos in sets.items():
        if pos is not None:
            color, style = TRAJECTORY_STYLES[label]
            ax.plot(pos[:, a], pos[:, b], style, color=color, lw=1.2, label=label, gid=label)
    edges_on = sets["corrected"] if corrected is not None else sets["odometry"]
    loops_list = list(loops)
    if loops_list and edges_on is None:
        raise ValueError("plot_trajectories: loop edges need corrected or odometry poses")
    if loops_list:
        loops_arr = _check_loops(loops_list, len(edges_on), "plot_trajectories")
        names = np.asarray(_verdicts(verdicts, len(loops_arr), "plot_trajectories"))
        for verdict, color in VERDICT_COLOURS.items():
            sel = loops_arr[names == verdict]
            if not len(sel):
                continue
            segs = np.stack([edges_on[sel[:, 0]][:, [a, b]], edges_on[sel[:, 1]][:, [a, b]]], 1)
            ax.add_collection(LineCollection(segs, colors=color, linewidths=0.5, alpha=0.7,
                                             label=f"{verdict} loops ({len(sel)})",
                                             gid=f"loops:{verdict}"))
    ax.set_xlabel(f"{AXIS_NAMES[a]} [m]")
    ax.set_ylabel(f"{AXIS_NAMES[b]} [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    ax.set_title(title)
    return _finish(fig, path)


def plot_ate_along_path(
    path: str | Path | None,
    errors_by_name: dict[str, np.ndarray],
    distances: np.ndarray,
    title: str = "Absolute trajectory error along the path",
) -> Figure:
    """Per-frame ATE (metres) of each named trajectory against distance travelled (metres);
    names in TRAJECTORY_STYLES keep their colours."""
    distances = np.asarray(distances, dtype=np.float64).ravel()
    if not errors_by_name:
        raise ValueError("plot_ate_along_path: no error series given")
    fig, ax = _new_figure()
    for name, errors in errors_by_name.items():
        errors = np.asarray(errors, dtype=np.float64).ravel()
        if errors.shape != distances.shape:
            raise ValueError(
                f"plot_ate_along_path: {name!r} has {errors.size} errors for "
                f"{distances.size} distances"
            )
        rmse = float(np.sqrt(np.mean(errors**2)))
        color = TRAJECTORY_STYLES.get(name, (None, "-"))[0]
        ax.plot(distances, errors, lw=1.0, color=color, label=f"{name} (RMSE {rmse:.3f} m)",
                gid=name)
    ax.set_xlabel("distance travelled [m]")
    ax.set_ylabel("ATE [m]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best")
    ax.set_title(title)
    return _finish(fig, path)


def _check_pr(name: str, p, r) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(p, dtype=np.float64).ravel()
    r = np.asarray(r, dtype=np.float64).ravel()
    if p.shape != r.shape or p.size == 0:
        raise ValueError(f"plot_pr_curve: {name!r} needs equal-length non-empty precision and "
                         f"recall, got {p.size} and {r.size}")
    if not np.all(np.isfinite(p + r)) or np.any((p < 0) | (p > 1) | (r < 0) | (r > 1)):
        raise ValueError(f"plot_pr_curve: {name!r} precision/recall must lie in [0, 1]")
    return p, r


def plot_pr_curve(
    path: str | Path | None,
    precision: np.ndarray,
    recall: np.ndarray,
    label: str = "detector",
    title: str = "Precision-recall",
    extra: dict[str, tuple[np.ndarray, np.ndarray]] | None = None,
    operating_point: tuple[float, float] | None = None,
    recall_at_100: float | None = None,
) -> Figure:
    """Precision against recall (both in [0, 1]); `extra` adds {label: (precision, recall)}.

    operating_point: the detector's own (precision, recall), marked with a circle (gid
    "operating_point"); recall_at_100: the best recall at 100 % precision, marked with a
    star at (recall, 1) (gid "recall_at_100"). Empty curves raise ValueError.
    """
    curves = {label: (precision, recall), **(extra or {})}
    fig, ax = _new_figure()
    for name, (p, r) in curves.items():
        p, r = _check_pr(name, p, r)
        order = np.argsort(r, kind="stable")
        ax.plot(r[order], p[order], lw=1.5, marker=".", ms=3, label=name, gid=f"curve:{name}")
    if operating_point is not None:
        op_p, op_r = _check_pr("operating point", [operating_point[0]], [operating_point[1]])
        ax.plot(op_r, op_p, "o", ms=9, mfc="none", mew=2, color="tab:red", gid="operating_point",
                label=f"operating point (P {op_p[0]:.2f}, R {op_r[0]:.2f})")
    if recall_at_100 is not None:
        _, r100 = _check_pr("recall at 100 % precision", [1.0], [recall_at_100])
        ax.plot(r100, [1.0], "*", ms=14, color="tab:green", gid="recall_at_100",
                label=f"recall at 100 % precision: {r100[0]:.2f}")
    ax.set_xlim(0.0, 1.03)
    ax.set_ylim(0.0, 1.05)
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="lower left")
    ax.set_title(title)
    return _finish(fig, path)


def plot_pr_summary(path: str | Path | None, summary: dict, label: str, title: str
                    ) -> Figure | None:
    """The PR curve of a summary's "pr_curve" (slam.loops.evaluate_results keys) with the
    operating point (when anything was detected) and recall at 100 % precision marked;
    None, logged, when there are no labels or the curve is empty (nothing detected)."""
    pr = summary.get("pr_curve")
    if pr is None:
        return None
    if not pr["precision"]:
        log.warning("no PR plot (%s): no loop was detected, so the PR curve is "
                    "empty", "PR plot" if path is None else Path(path).name)
        return None
    n_det = summary.get("true_positives", 0) + summary.get("false_positives", 0)
    operating = (summary["precision"], summary["recall"]) if n_det else None
    return plot_pr_curve(path, np.array(pr["precision"]), np.array(pr["recall"]), label=label,
                         title=title, operating_point=operating,
                         recall_at_100=summary.get("recall_at_100_precision"))


def similarity_grid(n_frames: int, query, match, similarity, bins: int) -> np.ndarray:
    """(bins, bins) max-pooled similarity of (query, match) pairs, NaN where no pair fell."""
    q = np.asarray(query, np.int64).ravel()
    m = np.asarray(match, np.int64).ravel()
    s = np.asarray(similarity, np.float64).ravel()
    if not (q.shape == m.shape == s.shape):
        raise ValueError(f"similarity_grid: lengths differ: {q.size}, {m.size}, {s.size}")
    if q.size and (min(q.min(), m.min()) < 0 or max(q.max(), m.max()) >= n_frames):
        raise ValueError(f"similarity_grid: frame index out of range 0..{n_frames - 1}")
    grid = np.full((bins, bins), -np.inf)
    np.maximum.at(grid, (q * bins // n_frames, m * bins // n_frames), s)
    grid[np.isinf(grid)] = np.nan
    return grid


def plot_similarity_matrix(
    path: str | Path | None,
    n_frames: int,
    query: np.ndarray,
    match: np.ndarray,
    similarity: np.ndarray,
    loops: Sequence[tuple[int, int]] = (),
    verdicts: Sequence[str] | None = None,
    gt: np.ndarray | None = None,
    max_bins: int = 400,
    title: str = "Loop similarity (retrieved candidates)",
) -> Figure:
    """Query x match matrix of the detector's candidate similarities (max-pooled into at
    most max_bins x max_bins cells), detected loops as dots coloured by verdict and, when
    given, the GT loop matrix outlined in black. Needs at least one pair."""
    if n_frames < 1 or len(np.ravel(query)) == 0:
        raise ValueError("plot_similarity_matrix: no candidate pairs to plot")
    bins = int(min(n_frames, max_bins))
    grid = similarity_grid(n_frames, query, match, similarity, bins)
    fig, ax = _new_figure()
    image = ax.imshow(grid, origin="upper", cmap="viridis", interpolation="nearest",
                      extent=(0, n_frames, n_frames, 0), gid="similarity")
    fig.colorbar(image, ax=ax, label="cosine similarity")
    if gt is not None:
        gt = np.asarray(gt)[:n_frames, :n_frames].astype(bool)
        rows, cols = np.nonzero(gt)
        gt_grid = np.zeros((bins, bins))
        gt_grid[rows * bins // n_frames, cols * bins // n_frames] = 1.0
        if gt_grid.any():
            centres = (np.arange(bins) + 0.5) * n_frames / bins
            ax.contour(centres, centres, gt_grid, levels=[0.5], colors="black",
                       linewidths=0.6)
    loops_list = list(loops)
    if loops_list:
        loops_arr = _check_loops(loops_list, n_frames, "plot_similarity_matrix")
        names = np.asarray(_verdicts(verdicts, len(loops_arr), "plot_similarity_matrix"))
        for verdict, color in VERDICT_COLOURS.items():
            sel = loops_arr[names == verdict]
            if len(sel):
                ax.plot(sel[:, 1], sel[:, 0], ".", ms=3, color=color, gid=f"loops:{verdict}",
                        label=f"{verdict} loops ({len(sel)})")
        ax.legend(loc="upper right", fontsize="small")
    ax.set_xlim(0, n_frames)
    ax.set_ylim(n_frames, 0)
    ax.set_xlabel("match frame")
    ax.set_ylabel("query frame")
    ax.set_title(title)
    return _finish(fig, path)


def plot_timing(
    path: str | Path | None,
    timings_ms: dict[str, np.ndarray],
    title: str = "Per-frame processing time",
    budget_ms: float | None = None,
) -> Figure:
    """Per-frame time of each stage stacked (ms), so the top edge is the total per frame;
    budget_ms draws the real-time line (e.g. 100 ms at 10 Hz; gid "realtime")."""
    if not timings_ms:
        raise ValueError("plot_timing: no timing series given")
    series = {k: np.asarray(v, dtype=np.float64).ravel() for k, v in timings_ms.items()}
    lengths = {v.size for v in series.values()}
    if len(lengths) != 1:
        raise ValueError(f"plot_timing: series have different lengths {sorted(lengths)}")
    for name, v in series.items():
        if not np.all(np.isfinite(v)) or np.any(v < 0):
            raise ValueError(f"plot_timing: {name!r} has negative or non-finite times")
    n_frames = lengths.pop()
    if n_frames == 0:
        raise ValueError("plot_timing: the timing series are empty")
    if budget_ms is not None and not (np.isfinite(budget_ms) and budget_ms > 0):
        raise ValueError(f"plot_timing: budget_ms must be positive, got {budget_ms}")
    frames = np.arange(n_frames)
    fig, ax = _new_figure()
    labels = [f"{k} (mean {v.mean():.1f} ms)" for k, v in series.items()]
    ax.stackplot(frames, *series.values(), labels=labels, alpha=0.8)
    if budget_ms is not None:
        ax.axhline(budget_ms, color=REALTIME_COLOUR, ls="--", lw=1.5, gid="realtime",
                   label=f"real time at {1000.0 / budget_ms:.3g} Hz ({budget_ms:.0f} ms)")
    ax.set_xlabel("frame")
    ax.set_ylabel("time [ms]")
    ax.set_xlim(frames[0], max(frames[-1], 1))
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper left")
    ax.set_title(title)
    return _finish(fig, path)
