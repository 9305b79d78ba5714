"""`fildslam loops`: run the FILD++ detector alone over a sequence and evaluate it.

Writes DIR/loops.csv (one row per query, the common schema of slam/loop_table.py),
DIR/summary.json (recall at 100 % precision, the detector's precision / recall at its own
tau, timing per stage, the config), DIR/pr.png and DIR/similarity.png (docs/outputs.md).
Ground truth: `gt` (.mat/.npy/.txt), else PATH/loops/SEQUENCE.npy when the layout has one
(the synthetic world writes it); without ground truth only counts and timings are reported.
"""

from __future__ import annotations

import inspect
import logging
import time
from pathlib import Path

import numpy as np

from loopclosure.config import DetectorConfig
from loopclosure.decision import rule_score
from loopclosure.detector import STAGES, LoopDetector
from loopclosure.evaluation import (
    is_true_positive,
    positive_queries,
    precision_recall_curve,
    temporal_scores,
)
from slam.datasets.base import DatasetError, Sequence
from slam.datasets.factory import get_loader, load_sequence
from slam.datasets.loop_truth import load_loop_matrix
from slam.loop_table import LoopRow, candidate_pairs, write_loops_csv
from slam.run_folder import prepare_run_folder
from slam.summary import input_paths, run_info, write_summary

log = logging.getLogger(__name__)


def _resolve_config(config: str | Path | DetectorConfig | None
                    ) -> tuple[DetectorConfig, dict, dict]:
    """The detector config; from a whole-run file (`fildslam dump-config`: any SlamConfig
    section at the top level, every section then checked as `run` checks it) also its
    loader options and run.max_frames / threads, so `loops -c run.yaml` reads the frames as
    `run -c run.yaml` does."""
    if config is None:
        return DetectorConfig(), {}, {}
    if isinstance(config, DetectorConfig):
        return config, {}, {}
    from loopclosure.presets import PRESETS, get_preset

    if isinstance(config, str) and config in PRESETS and not Path(config).is_file():
        return get_preset(config), {}, {}
    from slam.config import SlamConfig

    data = DetectorConfig.read_yaml_mapping(config)
    if set(data) & set(SlamConfig.model_fields):  # a whole-run file: every section checked
        whole = SlamConfig.from_yaml(config)
        run = {"max_frames": whole.run.max_frames, "threads": whole.run.threads}
        return whole.detector, whole.dataset.loader_options(), run
    return DetectorConfig.from_yaml(config), {}, {}


def open_sequence(kind: str, path: Path, sequence: str, **options):
    """The dataset, passing `sequence` to loaders that take one (KITTI)."""
    accepts = inspect.signature(get_loader(kind)).parameters
    if "sequence" in accepts:
        options.setdefault("sequence", sequence)
    return load_sequence(kind, path, **options)


def searchable_queries(n_queries: int, window_frames: int) -> int:
    """Queries that find a searchable frame when the FIFO holds `window_frames` frames: query
    k searches once k >= max(window, 1) frames came before it (loopclosure.database.due)."""
    return max(0, int(n_queries) - max(int(window_frames), 1))


def check_search_window(seq: Sequence, config: DetectorConfig, n_queries: int,
                        stride: int = 1, rate_given: bool = False) -> int:
    """Searchable queries of a run, with a warning when the non-search window (psi seconds at
    the sequence's frame rate) leaves none, or, with frame times invented at a rate nobody
    gave (`rate_given`: --fps), fewer than half: keyframes or a slow camera taken for 10 Hz
    would silently find no loop."""
    fps = seq.fps / stride
    window = config.window_frames(fps)
    n = searchable_queries(n_queries, window)
    invented = getattr(seq, "timestamps_invented", False) and not rate_given
    if n == 0 or (invented and n < n_queries / 2):
        advice = (f"the frame times are invented at {seq.fps:g} Hz (no timestamps): for "
                  "keyframes or another rate give --times FILE (or times.txt) or --fps"
                  if invented else "the run is shorter than psi")
        log.warning("only %d of %d queries can be searched: the non-search window (psi %g s "
                    "x %g Hz = %d frames) covers the rest; %s, or set detector.psi_s",
                    n, n_queries, config.psi_s, fps, window, advice)
    return n


def find_loop_truth(path: Path, sequence: str, gt: str | Path | None, n_frames: int):
    """Loop GT matrix and its file: `gt` if given, else PATH/loops/SEQUENCE.npy if present."""
    if gt is not None:
        return load_loop_matrix(gt, n_frames=n_frames), Path(gt)
    candidate = Path(path) / "loops" / f"{sequence}.npy"
    if candidate.is_file():
        return load_loop_matrix(candidate, n_frames=n_frames), candidate
    return None, None


def _stats(values: list[float]) -> dict[str, float]:
    a = np.asarray(values, np.float64)
    if a.size == 0:
        return {"mean": 0.0, "p95": 0.0, "max": 0.0}
    return {"mean": float(a.mean()), "p95": float(np.percentile(a, 95)), "max": float(a.max())}


def run_detector(seq, detector: LoopDetector, max_frames: int | None, progress: bool,
                 stride: int = 1):
    """Feed every stride-th left image to the detector; unreadable frames are logged, skipped."""
    n = len(seq) if max_frames is None else min(len(seq), int(max_frames))
    frames = range(0, n, stride)
    if progress:
        from tqdm import tqdm

        frames = tqdm(frames, desc="loops", unit="frame")
    results = []
    for i in frames:
        try:
            frame = seq[i]
        except DatasetError as exc:
            log.warning("skipping frame %d: %s", i, exc)
            continue
        results.append(detector.process(frame.left, frame.index))
    return results


def detector_rows(results, timestamps: np.ndarray, gt: np.ndarray | None,
                  gt_tolerance_frames: int = 0) -> list[LoopRow]:
    """One loops.csv row per query: its best candidate (match empty when none), the
    detector's verdict and reason, and the GT label when there is ground truth."""
    rows = []
    for r in results:
        m = r.match_index
        truth = None
        if gt is not None and m is not None:
            truth = bool(is_true_positive(gt, [r.query_index], [m], gt_tolerance_frames)[0])
        rows.append(LoopRow(
            query=r.query_index, match=m, query_time_s=float(timestamps[r.query_index]),
            match_time_s=None if m is None else float(timestamps[m]),
            similarity=float(r.similarity), inliers=int(r.n_inliers),
            detector_accepted=bool(r.accepted), gt_loop=truth, reason=r.reason))
    return rows


def covisibility_check(kind: str, path: Path, sequence: str, gt_path: Path | None):
    """`(query, match) -> bool` for a world of `fildslam synth` evaluated against its own
    loop truth; None otherwise (no geometry to check against)."""
    own = path / "loops" / f"{sequence}.npy"
    if kind != "kitti" or gt_path is None or not own.is_file() \
            or Path(gt_path).resolve() != own.resolve():
        return None
    from slam.datasets.synthetic.covisibility import from_layout

    cov = from_layout(path, sequence)
    return None if cov is None else cov.covisible


def dataset_title(kind: str, path: Path, sequence: Sequence) -> str:
    """Plot titles' name of a dataset: the sequence's name, or "synthetic world ..." for a
    world rendered by `fildslam synth` (which the kitti loader would call kitti_00)."""
    marker = Path(path) / "sequences" / sequence.name.removeprefix("kitti_") / "synthetic.json"
    if kind == "kitti" and marker.is_file():
        return f"synthetic world {Path(path).name} ({sequence.name})"
    return sequence.name


def evaluate_results(
    results, gt: np.ndarray | None, config: DetectorConfig, gt_tolerance_frames: int = 0,
    covisible=None,
) -> dict:
    """Counts, detector precision / recall at its operating point, and the PR sweep over the
    acceptance rule's score (`sweep`: inliers, or inlier_cells under the coverage rule).

    The sweep scores each query by `temporal_scores` (the detector's own temporal rule) of
    `rule_score`, so under the inliers and coverage rules the point at the configured
    threshold (tau, min_cells) is exactly the detector's output. covisible: for a
    synthetic world, `(query, match) -> bool` (slam/datasets/synthetic/covisibility.py); the
    same figures are then also given with detections of co-visible frames counted correct
    (`covisible_truth`).
    """
    q = np.array([r.query_index for r in results], np.int64)
    m = np.array([-1 if r.match_index is None else r.match_index for r in results], np.int64)
    # the temporal rule on the matches' ranks among the map's frames, as the detector ran it
    m_rank = np.array([-1 if r.match_index is None else
                       r.match_index if r.match_rank is None else r.match_rank
                       for r in results], np.int64)
    inl = np.array([r.n_inliers for r in results], np.float64)
    acc = np.array([r.accepted for r in results], bool)
    out = {"n_queries": int(q.size), "n_detections": int(acc.sum())}
    if gt is None:
        return out
    tol = gt_tolerance_frames
    cells = np.array([r.n_inlier_cells for r in results], np.float64)
    scores = temporal_scores(q, m_rank, rule_score(config, inl, cells), config.temporal.beta,
                             config.temporal.tolerance_frames)
    keep = np.isfinite(scores)
    curve = precision_recall_curve(q[keep], m[keep], scores[keep], gt, tol, processed=q)
    tp = is_true_positive(gt, q[acc], m[acc], tol)
    n_pos = int(positive_queries(gt, processed=q).size)
    out.update(
        sweep="inlier_cells" if config.acceptance.rule == "coverage" else "inliers",
        n_gt_queries=n_pos,
        true_positives=int(tp.sum()),
        false_positives=int((~tp).sum()),
        precision=float(tp.mean()) if tp.size else 1.0,
        recall=float(tp.sum() / n_pos) if n_pos else 0.0,
        recall_at_100_precision=curve.recall_at_100_precision(),
        tau_at_100_precision=curve.threshold_at_100_precision(),
        pr_curve=curve.to_dict(),
    )
    if covisible is not None:
        def seen(qs, ms):
            return np.array([b >= 0 and bool(covisible(int(a), int(b)))
                             for a, b in zip(qs, ms, strict=True)], bool)

        cov_curve = precision_recall_curve(q[keep], m[keep], scores[keep], gt, tol,
                                           processed=q, also_correct=seen(q[keep], m[keep]))
        ok = tp | seen(q[acc], m[acc])
        out["covisible_truth"] = {
            "precision": float(ok.mean()) if ok.size else 1.0,
            "false_positives": int((~ok).sum()),
            "correct_outside_gt": int((ok & ~tp).sum()),
            "recall_at_100_precision": cov_curve.recall_at_100_precision(),
            "tau_at_100_precision": cov_curve.threshold_at_100_precision(),
        }
    return out


def run_loops(
    kind: str,
    path: str | Path,
    sequence: str = "00",
    gt: str | Path | None = None,
    config: str | Path | DetectorConfig | None = None,
    out: str | Path = Path("runs/loops"),
    max_frames: int | None = None,
    progress: bool = True,
    stride: int = 1,
    gt_tolerance_frames: int = 0,
    threads: int | None = None,
    overwrite: bool = False,
    dataset: dict | None = None,
) -> dict:
    """Run the detector over a sequence; write loops.csv, pr.png and, last, summary.json
    (atomically); return summary. `out` holding another run is refused unless `overwrite`.
    dataset: loader options (folder: fps, times, ...; as `fildslam run`'s).

    stride > 1 processes every stride-th frame (the detector then runs at fps / stride, so
    psi stays in seconds, and the temporal tolerance counts processed frames); a detection
    (i, j) is true when gt[i, j +- gt_tolerance_frames].
    threads: the process thread budget (slam/threads.py; None = all available cores).
    """
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    from slam.run import check_loader_options
    from slam.threads import apply_thread_budget

    cfg, file_dataset, file_run = _resolve_config(config)
    dataset = {**file_dataset, **(dataset or {})}  # the command line wins
    max_frames = file_run.get("max_frames") if max_frames is None else max_frames
    threads = file_run.get("threads") if threads is None else threads
    check_loader_options(kind, dataset)

    t_start = time.perf_counter()
    out = prepare_run_folder(out, overwrite)
    budget = apply_thread_budget(threads)  # before the detector compiles its CNN
    seq = open_sequence(kind, Path(path), sequence, **dataset)
    gt_matrix, gt_path = find_loop_truth(Path(path), sequence, gt, len(seq))
    n_frames = len(seq) if max_frames is None else min(len(seq), int(max_frames))
    searchable = check_search_window(seq, cfg, len(range(0, n_frames, stride)), stride,
                                     rate_given="fps" in dataset)
    detector = LoopDetector(cfg, fps=seq.fps / stride, image_provider=lambda i: seq[i].left)
    results = run_detector(seq, detector, max_frames, progress, stride)
    rows = detector_rows(results, seq.timestamps, gt_matrix, gt_tolerance_frames)
    write_loops_csv(out / "loops.csv", rows)
    name = dataset_title(kind, Path(path), seq)
    inputs = input_paths(path=path, config=config if isinstance(config, str | Path)
                         and Path(config).is_file() else None, gt_loops=gt_path)
    summary = {
        **run_info("loops", kind, name, {**inputs, "sequence": sequence}, seq.fps, n_frames,
                   t_start),
        "kind": kind,
        "path": str(path),
        "sequence": sequence,
        "fps": float(seq.fps),
        "stride": stride,
        "searchable_queries": searchable,
        "ground_truth": None if gt_path is None else str(gt_path),
        "gt_tolerance_frames": gt_tolerance_frames,
        **evaluate_results(results, gt_matrix, cfg, gt_tolerance_frames,
                           covisibility_check(kind, Path(path), sequence, gt_path)),
        "timing_ms": {s: _stats([r.timings_ms.get(s, 0.0) for r in results]) for s in STAGES},
        "features": detector.extractor.describe(),
        "thread_budget": budget,
        "config": cfg.model_dump(mode="json"),
    }
    summary["plots"] = _write_plots(out, results, rows, summary, gt_matrix, n_frames,
                                    f"FILD++ ({cfg.features.backbone})", name)
    summary["wall_time_s"] = round(time.perf_counter() - t_start, 3)
    write_summary(out, summary)
    return summary


def _write_plots(out: Path, results, rows: list[LoopRow], summary: dict, gt, n_frames: int,
                 label: str, name: str) -> list[str]:
    """pr.png (with loop GT and detections) and similarity.png (with candidates); names
    written. Plots are optional output: without matplotlib they are skipped, logged."""
    try:
        from slam import plots
    except ImportError as exc:
        log.warning("no plots: %s", exc)
        return []
    written = []
    if plots.plot_pr_summary(out / "pr.png", summary, label,
                             f"{name}: loop detection") is not None:
        summary["pr_plot"] = str(out / "pr.png")
        written.append("pr.png")
    q, m, s = candidate_pairs(results)
    if q.size:
        found = [r for r in rows if r.detector_accepted]
        plots.plot_similarity_matrix(
            out / "similarity.png", n_frames, q, m, s, loops=[(r.query, r.match) for r in found],
            verdicts=plots.loop_verdicts([True] * len(found), [r.gt_loop for r in found]),
            gt=gt, title=f"{name}: loop similarity")
        written.append("similarity.png")
    else:
        log.info("similarity.png skipped: the detector retrieved no candidates")
    return written
