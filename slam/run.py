"""Build the pipeline from one `SlamConfig` and run it over a dataset (the `run` command).

`examples/kitti_correction.py` and the demo go through `run_sequence` too, so every entry
point composes the stages the same way.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path

from slam.backend.graph import PoseGraph
from slam.config import LOADER_NAMES, DatasetConfig, SlamConfig
from slam.datasets.base import Sequence
from slam.odometry_sources import make_odometry_source
from slam.outputs import write_run_outputs
from slam.pipeline import Pipeline, PipelineObserver

log = logging.getLogger(__name__)


def build_pipeline(sequence: Sequence, config: SlamConfig) -> Pipeline:
    """Odometry source, detector and graph as the config says."""
    if config.run.detect_loops and not sequence.has_camera:
        raise ValueError(
            f"{sequence.name}: loop detection needs images and this sequence has none (LiDAR "
            "only); run it LiDAR-only: --odometry lidar --no-loops (or run.odometry: lidar and "
            "run.detect_loops: false in the config)")
    odometry = make_odometry_source(config.run.odometry, sequence, config.odometry_config())
    detector = None
    if config.run.detect_loops:
        from loopclosure.detector import LoopDetector

        detector = LoopDetector(config.detector, fps=sequence.fps,
                                image_provider=lambda i: sequence[i].left)
    return Pipeline(sequence, odometry, detector, PoseGraph(config.graph),
                    loop_pose_config=config.loop_pose, max_frames=config.run.max_frames,
                    progress=config.run.progress, overlap=config.run.overlap)


def whole_run_config(config_path: str | Path | None) -> SlamConfig:
    """The run's config: defaults, a YAML file, or a detector preset's name (`--config
    xfeat`: the preset's detector, every other section at its default), as `loops` takes."""
    if not config_path:
        return SlamConfig()
    from loopclosure.presets import PRESETS, get_preset

    name = str(config_path)
    if name in PRESETS and not Path(name).is_file():
        return SlamConfig(detector=get_preset(name))
    return SlamConfig.from_yaml(config_path)


def check_save_map_target(save_map: Path, out: Path, dataset: Path, overwrite: bool) -> None:
    """Refuse a --save-map folder the map would wrongly replace (it is written as a whole):
    a file; a folder holding anything but a session map; a session map without
    `overwrite`; --out itself or a folder above it (the run's outputs would go), or the
    dataset or a folder above it."""
    from slam.maps.session import is_session_map

    if save_map.exists() and not save_map.is_dir():
        raise ValueError(f"--save-map {save_map} is a file, not a folder")
    target = save_map.resolve()
    for what, other in (("--out", out), ("the dataset", dataset)):
        other = other.resolve()
        if target == other or target in other.parents:
            raise ValueError(f"--save-map {save_map} is {what} ({other}) or a folder above it; "
                             "the map replaces its folder as a whole: give a folder of its own")
    if save_map.is_dir() and any(save_map.iterdir()):
        if not is_session_map(save_map):
            raise ValueError(f"--save-map {save_map} holds files that are not a session map; "
                             "give a new or empty folder")
        if not overwrite:
            raise ValueError(f"--save-map {save_map} holds a session map; pass --overwrite to "
                             "replace it, or give another folder")


def run_sequence(kind: str, path: str | Path, out: str | Path, *,
                 config: SlamConfig | None = None, config_path: str | Path | None = None,
                 sequence: str = "00", odometry: str | None = None,
                 odometry_poses: str | Path | None = None,
                 gt_loops_path: str | Path | None = None, max_frames: int | None = None,
                 threads: int | None = None, overwrite: bool = False,
                 save_map: str | Path | None = None,
                 observer: Callable[[Pipeline], PipelineObserver] | None = None,
                 dataset_name: str | None = None,
                 command: str = "run", summary_extra: dict | None = None,
                 dataset: dict | None = None,
                 detect_loops: bool | None = None, progress: bool | None = None,
                 checkpoint_every: int | None = None, resume: bool = False,
                 map_dir: str | Path | None = None, **loader_options) -> dict:
    """Load a sequence, run the pipeline, write every output into `out`; returns the summary.
    `threads` overrides config.run.threads (the process thread budget, slam/threads.py).
    `out` is checked before any work: a folder holding another run is refused unless
    `overwrite` (slam/run_folder.py). `save_map`: write a session map there for
    relocalisation (slam/maps/session.py). `observer(pipeline)` makes an observer that sees
    every frame and the result (e.g. `slam.viewer.rerun_observer`). dataset_name: the plots'
    titles and the summary's dataset_name (default: `dataset_title`); command and
    summary_extra go into summary.json (docs/outputs.md). `dataset`: loader options (fx,
    baseline_m, right, ...) over the config's `dataset` section; `detect_loops` / `progress`
    override `run`. `checkpoint_every`: write OUT/checkpoint every N frames; `resume`:
    continue from it (slam/maps/checkpoint.py). `map_dir`: run as a new session against
    that session map (slam/maps/multisession.py; `save_map` then writes the merged map).
    `odometry_poses`: a trajectory file as the odometry (`poses`, slam/odometry_sources.py)."""
    from slam.loops import (
        check_search_window,
        covisibility_check,
        dataset_title,
        evaluate_results,
        find_loop_truth,
        open_sequence,
    )
    from slam.maps.checkpoint import (
        Checkpointer,
        CheckpointError,
        before_resume,
        check_identity,
        read_checkpoint,
        refuse_stale_checkpoint,
        restore,
        run_identity,
    )
    from slam.run_folder import check_run_folder, prepare_run_folder
    from slam.summary import input_paths, run_info
    from slam.threads import apply_thread_budget, pipeline_cnn_threads, pipeline_threads

    t_start = time.perf_counter()
    if odometry_poses is not None:  # your own odometry's trajectory: --odometry poses
        if odometry not in (None, "poses"):
            raise ValueError(f"--odometry-poses is the 'poses' odometry; --odometry {odometry} "
                             "asks for another")
        odometry = "poses"
    if checkpoint_every is not None and checkpoint_every < 1:
        raise ValueError(f"--checkpoint-every must be >= 1, got {checkpoint_every}")
    if not resume:  # named before the dataset is opened; cleared after every other check
        if not overwrite:  # a checkpoint first: the message names --resume
            refuse_stale_checkpoint(out, overwrite=False)  # only refuses
        check_run_folder(out, overwrite)
    session = None
    if map_dir is not None:
        if resume or checkpoint_every is not None:
            raise ValueError("--map cannot be combined with --checkpoint-every / --resume")
        from slam.maps.multisession import open_map

        session = open_map(map_dir)  # its datasets checked before any work

    if config is None:
        config = whole_run_config(config_path)
    updates = {}
    if odometry is not None:
        updates["odometry"] = odometry
    if max_frames is not None:
        updates["max_frames"] = max_frames
    if threads is not None:
        updates["threads"] = threads
    if detect_loops is not None:
        updates["detect_loops"] = detect_loops
    if progress is not None:
        updates["progress"] = progress
    sections = {}
    if updates:
        sections["run"] = config.run.model_copy(update=updates)
    if dataset:
        sections["dataset"] = config.dataset.model_copy(update=dataset)
    if odometry_poses is not None:
        sections["poses_odometry"] = config.poses_odometry.model_copy(
            update={"path": Path(odometry_poses)})
    if sections:
        # re-check the changed fields (model_copy does not validate)
        config = SlamConfig.model_validate(config.model_copy(update=sections).model_dump())
    # every refusal before --out is touched: a refused run leaves the earlier outputs
    if save_map is not None and not config.run.detect_loops:  # before the run, not after it
        raise ValueError("--save-map needs loop detection on (run.detect_loops; not --no-loops)")
    if session is not None and not config.run.detect_loops:
        raise ValueError("--map needs loop detection on (run.detect_loops): the sessions are "
                         "linked by the loops between them")
    if save_map is not None:
        check_save_map_target(Path(save_map), Path(out), Path(path), overwrite)
    options = config.dataset.loader_options()
    check_loader_options(kind, options)
    options = {**options, **loader_options}  # what opened the dataset: a map records it
    seq = open_sequence(kind, Path(path), sequence, **options)
    if seq.timestamps_invented:
        log.warning("%s: no timestamps (no times.txt, --times or TUM poses): the TUM pose files "
                    "get invented times index / %g Hz (set --fps or --times)", path, seq.fps)
    if session is not None:
        from slam.maps.multisession import check_session_camera

        check_session_camera(session, seq)
    if not resume:
        refuse_stale_checkpoint(out, overwrite)
        prepare_run_folder(out, overwrite)
    identity = run_identity(config.model_dump(mode="json"), kind, path, seq) \
        if resume or checkpoint_every is not None else {}
    n_run = len(seq) if config.run.max_frames is None else min(len(seq), config.run.max_frames)
    if resume:  # checked before anything in --out is touched
        ckpt_folder, manifest = read_checkpoint(out)
        check_identity(manifest, identity, ckpt_folder)
        if int(manifest["frame"]) > n_run:
            raise CheckpointError(f"{ckpt_folder}: the checkpoint is at frame "
                                  f"{manifest['frame']}, past this run's {n_run} frames "
                                  "(--max-frames); the run's outputs are left as they are")
        prepare_run_folder(out, overwrite=True)  # outputs of the killed run go; checkpoint stays
    gt_loops, gt_file = find_loop_truth(Path(path), sequence, gt_loops_path, len(seq))
    searchable = (None if not config.run.detect_loops
                  else n_run if session is not None  # the map is searchable from frame 0
                  else check_search_window(seq, config.detector, n_run,
                                           rate_given=options.get("fps") is not None))
    # before the detector compiles its CNN; half the cores each when the halves overlap,
    # the fast CNN runtime all of them (slam/threads.py)
    budget = apply_thread_budget(pipeline_threads(config.run.threads, config.run.overlap),
                                 pipeline_cnn_threads(config.run.cnn_threads, config.run.threads))
    if session is None:
        pipeline = build_pipeline(seq, config)
    else:
        from slam.maps.multisession import build_session_pipeline, finish_session

        pipeline = build_session_pipeline(seq, config, session)
    state = restore(pipeline, ckpt_folder, manifest) if resume else None
    checkpointer = None
    if checkpoint_every is not None:
        checkpointer = Checkpointer(out, pipeline, identity, checkpoint_every, t_start,
                                    manifest if resume else None)
    watcher = None if observer is None else observer(pipeline)
    if watcher is not None:
        pipeline.callbacks.append(watcher.on_frame)
    result = pipeline.run(state, checkpoint_every, checkpointer)
    extra = {}
    if session is not None:
        result, extra = finish_session(result, pipeline, out)
    if watcher is not None:
        watcher.on_finish(result)
    if gt_loops is not None and pipeline.detector is not None:
        n = len(result.odometry_poses)
        scores = evaluate_results(result.detector_results, gt_loops[:n, :n],
                                  pipeline.detector.config,  # with --map: the map's
                                  covisible=covisibility_check(kind, Path(path), sequence,
                                                               gt_file))
        extra.update({k: v for k, v in scores.items() if k != "n_queries"})
    extra["searchable_queries"] = searchable
    extra["thread_budget"] = budget
    scale = getattr(pipeline.odometry, "scale", None)
    if scale is not None:
        extra["odometry_scale"] = scale
    if checkpointer is not None:
        extra["checkpoints"] = checkpointer.summary()
    if resume:
        extra["resumed_from_frame"] = int(manifest["frame"])
        # wall_time_s is this process's; the processes before it took this long up to the
        # checkpoint resumed from (their frames after it were redone here)
        extra["wall_time_before_resume_s"] = before_resume(manifest)["elapsed_s"]
    if save_map is not None:
        from slam.maps.session import save_session_map

        if session is None:
            save_session_map(save_map, pipeline.detector, result.corrected_poses,
                             pipeline.graph.edges(), kind, path, sequence, seq.calibration,
                             options=options)
        else:
            from slam.maps.multisession import save_merged_map

            merged = save_merged_map(save_map, pipeline, result, kind, path, sequence,
                                     options)
            extra["multisession"]["merged_map_has_new_session"] = merged
        extra["session_map"] = str(save_map)
    extra.update(summary_extra or {})
    info = run_info(command, kind, dataset_name or dataset_title(kind, Path(path), seq),
                    input_paths(path=path, config=config_path, gt_loops=gt_file,
                                odometry_poses=config.poses_odometry.path
                                if config.run.odometry == "poses" else None),
                    seq.fps, len(result.odometry_poses), t_start)
    info["inputs"]["sequence"] = sequence
    used = config.model_dump(mode="json")
    if session is not None:  # --map: the map's detector ran, whatever the config said
        used["detector"] = pipeline.detector.config.model_dump(mode="json")
    return write_run_outputs(result, out, pipeline.graph, used,
                             gt_loops=gt_loops, extra=extra, info=info, t_start=t_start)


def check_loader_options(kind: str, options: dict) -> None:
    """ValueError naming the dataset options (config `dataset:` / CLI) `kind` cannot take."""
    import inspect

    from slam.datasets.factory import get_loader

    params = inspect.signature(get_loader(kind)).parameters
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        return
    unknown = sorted(set(options) - set(params))
    if unknown:
        field = {v: k for k, v in LOADER_NAMES.items()}
        names = ", ".join(f"dataset.{field.get(k, k)} (--{_CLI_NAMES.get(k, k)})"
                          for k in unknown)
        accepted = sorted(f for f in DatasetConfig.model_fields
                          if LOADER_NAMES.get(f, f) in params)
        raise ValueError(f"dataset kind {kind!r} does not take {names}; those are options of "
                         f"the 'folder' kind" + (f" ({kind!r} takes {', '.join(accepted)})"
                                                 if accepted else ""))


_CLI_NAMES = {"baseline_m": "baseline", "camera_file": "camera"}


def format_summary(summary: dict) -> str:
    """A few human-readable lines of a run summary."""
    lines = [f"frames: {summary['n_frames']}"]
    if "odometry_scale" in summary:
        lines.append(f"odometry scale: {summary['odometry_scale']}")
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
    if "covisible_truth" in summary:
        cov = summary["covisible_truth"]
        lines.append(f"with the co-visible truth: precision {cov['precision']:.3f}, recall at "
                     f"100 % precision {cov['recall_at_100_precision']:.3f}")
    t = summary["timing_ms"].get("total")
    if t:
        lines.append(f"per frame: {t['mean']:.1f} ms mean, {t['p95']:.1f} ms p95")
    return "\n".join(lines)
