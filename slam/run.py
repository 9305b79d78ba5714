"""Build the pipeline from one `SlamConfig` and run it over a dataset (the `run` command).

`examples/kitti_correction.py` and the demo go through `run_sequence` too, so every entry
point composes the stages the same way.
"""

from __future__ import annotations

import logging
from pathlib import Path

from slam.backend.graph import PoseGraph
from slam.config import SlamConfig
from slam.datasets.base import Sequence
from slam.odometry_sources import make_odometry_source
from slam.outputs import write_run_outputs
from slam.pipeline import Pipeline

log = logging.getLogger(__name__)


def build_pipeline(sequence: Sequence, config: SlamConfig) -> Pipeline:
    """Odometry source, detector and graph as the config says."""
    odometry = make_odometry_source(config.run.odometry, sequence, config.odometry_config())
    detector = None
    if config.run.detect_loops:
        from loopclosure.detector import LoopDetector

        detector = LoopDetector(config.detector, fps=sequence.fps,
                                image_provider=lambda i: sequence[i].left)
    return Pipeline(sequence, odometry, detector, PoseGraph(config.graph),
                    loop_pose_config=config.loop_pose, max_frames=config.run.max_frames,
                    progress=config.run.progress, overlap=config.run.overlap)


def run_sequence(kind: str, path: str | Path, out: str | Path, *,
                 config: SlamConfig | None = None, config_path: str | Path | None = None,
                 sequence: str = "00", odometry: str | None = None,
                 gt_loops_path: str | Path | None = None, max_frames: int | None = None,
                 threads: int | None = None, overwrite: bool = False,
                 save_map: str | Path | None = None, checkpoint_every: int | None = None,
                 resume: bool = False, **loader_options) -> dict:
    """Load a sequence, run the pipeline, write every output into `out`; returns the summary.
    `threads` overrides config.run.threads (the process thread budget, slam/threads.py).
    `out` is checked before any work: a folder holding another run is refused unless
    `overwrite` (slam/run_folder.py). `save_map`: write a session map there for
    relocalisation (slam/maps/session.py). `checkpoint_every`: write OUT/checkpoint every N
    frames; `resume`: continue from it (slam/maps/checkpoint.py)."""
    from slam.loops import evaluate_results, find_loop_truth, open_sequence
    from slam.maps.checkpoint import (
        Checkpointer,
        check_identity,
        read_checkpoint,
        refuse_stale_checkpoint,
        restore,
        run_identity,
    )
    from slam.odometry_sources import LIDAR_NO_CHECKPOINT
    from slam.run_folder import prepare_run_folder
    from slam.threads import apply_thread_budget, pipeline_threads

    if checkpoint_every is not None and checkpoint_every < 1:
        raise ValueError(f"--checkpoint-every must be >= 1, got {checkpoint_every}")
    if not resume:
        refuse_stale_checkpoint(out, overwrite)
        prepare_run_folder(out, overwrite)
    if save_map is not None and Path(save_map).exists() and not Path(save_map).is_dir():
        raise ValueError(f"--save-map {save_map} is a file, not a folder")

    if config is None:
        config = SlamConfig.from_yaml(config_path) if config_path else SlamConfig()
    updates = {}
    if odometry is not None:
        updates["odometry"] = odometry
    if max_frames is not None:
        updates["max_frames"] = max_frames
    if threads is not None:
        updates["threads"] = threads
    if updates:
        config = config.model_copy(update={"run": config.run.model_copy(update=updates)})
        SlamConfig.model_validate(config.model_dump())  # re-check the changed fields
    if (resume or checkpoint_every is not None) and config.run.odometry == "lidar":
        raise ValueError(LIDAR_NO_CHECKPOINT)
    seq = open_sequence(kind, Path(path), sequence, **loader_options)
    identity = run_identity(config.model_dump(mode="json"), kind, path, seq) \
        if resume or checkpoint_every is not None else {}
    if resume:  # checked before anything in --out is touched
        ckpt_folder, manifest = read_checkpoint(out)
        check_identity(manifest, identity, ckpt_folder)
        prepare_run_folder(out, overwrite=True)  # outputs of the killed run go; checkpoint stays
    gt_loops, _ = find_loop_truth(Path(path), sequence, gt_loops_path, len(seq))
    # before the detector compiles its CNN; half the cores each when the halves overlap
    budget = apply_thread_budget(pipeline_threads(config.run.threads, config.run.overlap))
    pipeline = build_pipeline(seq, config)
    state = restore(pipeline, ckpt_folder, manifest) if resume else None
    checkpointer = None
    if checkpoint_every is not None:
        checkpointer = Checkpointer(out, pipeline, identity, checkpoint_every)
    result = pipeline.run(state, checkpoint_every, checkpointer)
    extra = {}
    if gt_loops is not None and pipeline.detector is not None:
        n = len(result.odometry_poses)
        extra = evaluate_results(result.detector_results, gt_loops[:n, :n], config.detector)
        extra = {k: v for k, v in extra.items() if k not in ("n_queries",)}
    extra["thread_budget"] = budget
    if checkpointer is not None:
        extra["checkpoints"] = checkpointer.summary()
    if resume:
        extra["resumed_from_frame"] = int(manifest["frame"])
    if save_map is not None:
        if pipeline.detector is None or pipeline.detector.database is None:
            raise ValueError("--save-map needs loop detection on (run.detect_loops)")
        from slam.maps.session import save_session_map

        save_session_map(save_map, pipeline.detector, result.corrected_poses, kind, path,
                         sequence, seq.calibration)
        extra["session_map"] = str(save_map)
    return write_run_outputs(result, out, pipeline.graph, config.model_dump(mode="json"),
                             gt_loops=gt_loops, extra=extra)


def format_summary(summary: dict) -> str:
    """A few human-readable lines of a run summary."""
    lines = [f"frames: {summary['n_frames']}"]
    if "ate_odometry_m" in summary:
        lines.append(f"ATE odometry:  {summary['ate_odometry_m']:.3f} m")
        lines.append(f"ATE corrected: {summary['ate_corrected_m']:.3f} m "
                     f"({100 * summary['ate_corrected_m'] / max(summary['ate_odometry_m'], 1e-12):.1f} %"
                     " of odometry)")
    lines.append(f"loops: {summary['n_loops_accepted']} accepted, "
                 f"{summary['n_loops_rejected']} rejected")
    if "n_loops_accepted_unlabelled" in summary:
        lines.append("accepted loops outside the GT labels: "
                     f"{summary['n_loops_accepted_unlabelled']}")
    if "accepted_loop_max_pose_err_m" in summary:
        lines.append("worst accepted loop vs GT: places "
                     f"{summary['accepted_loop_max_gt_distance_m']:.1f} m / "
                     f"{summary['accepted_loop_max_gt_angle_deg']:.0f} deg apart, pose error "
                     f"{summary['accepted_loop_max_pose_err_m']:.3f} m / "
                     f"{summary['accepted_loop_max_pose_err_deg']:.2f} deg")
    if "recall_at_100_precision" in summary:
        lines.append(f"detector recall at 100 % precision: "
                     f"{summary['recall_at_100_precision']:.3f}")
    t = summary["timing_ms"].get("total")
    if t:
        lines.append(f"per frame: {t['mean']:.1f} ms mean, {t['p95']:.1f} ms p95")
    return "\n".join(lines)
