"""The `fildslam` command line (typer). Heavy imports happen inside each command."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="FILD++ loop closure, odometry and a GTSAM back end: "
                       "a camera (and LiDAR) stream in, a drift-corrected trajectory out.")

KindArg = Annotated[str, typer.Argument(help="dataset kind: kitti, folder, euroc, scans, rosbag")]
PathArg = Annotated[Path, typer.Argument(help="dataset root")]
OutOpt = Annotated[Path, typer.Option("--out", "-o", help="output folder")]
ConfigOpt = Annotated[Path | None, typer.Option(
    "--config", "-c", help="YAML config file, or a detector preset's name (xfeat, coverage, "
    "...: `fildslam dump-config --preset NAME` shows it)")]
ThreadsOpt = Annotated[int | None, typer.Option(
    min=1, help="threads of every library (torch, OpenVINO, OpenCV, BLAS); default: all cores")]
OverwriteOpt = Annotated[bool, typer.Option(
    "--overwrite", help="replace the outputs of an earlier run in --out (else refused)")]
VizOpt = Annotated[bool, typer.Option("--viz", help="live view in rerun (extra 'viz')")]
VizSaveOpt = Annotated[Path | None, typer.Option(
    "--viz-save", help="log the live view to this .rrd file instead of a viewer")]
TopicOpt = Annotated[list[str] | None, typer.Option(
    "--topic", help="rosbag: KEY=TOPIC, KEY one of left, right, info_left, info_right, "
    "lidar (repeatable; detected when left out)")]
VerboseOpt = Annotated[int, typer.Option(
    "--verbose", "-v", count=True, help="-v: info messages, -vv: debug messages")]
QuietOpt = Annotated[bool, typer.Option(
    "--quiet", "-q", help="errors only: no progress bars, warnings or summary (outputs are "
    "still written)")]


def _setup_logging(verbose: int = 0, quiet: bool = False) -> None:
    """WARNING by default, INFO with -v, DEBUG with -vv, ERROR with --quiet."""
    if quiet and verbose:
        _fail(ValueError("--quiet and --verbose contradict each other; pass one"))
    level = (logging.ERROR if quiet else logging.WARNING if not verbose
             else logging.INFO if verbose == 1 else logging.DEBUG)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", force=True)


def _version(value: bool) -> None:
    if value:
        from importlib.metadata import PackageNotFoundError, version

        try:
            typer.echo(f"fildslam {version('fildslam')}")
        except PackageNotFoundError:
            typer.echo("fildslam (not installed: version unknown)")
        raise typer.Exit()


@app.callback()
def main(_version_flag: Annotated[bool, typer.Option(
        "--version", callback=_version, is_eager=True,
        help="print the version and exit")] = False) -> None:
    """FILD++ loop closure, odometry and a GTSAM back end."""


def _observer(viz: bool, viz_save: Path | None):
    """The rerun live-view factory for run_sequence, or None when neither option is set."""
    if not (viz or viz_save):
        return None
    if viz_save is not None and viz_save.is_dir():  # before the run, not at its first frame
        _fail(ValueError(f"--viz-save {viz_save} is a folder; give a file name (.rrd)"))
    from slam.viewer import rerun_observer

    try:
        return rerun_observer(save=viz_save, spawn=viz_save is None)
    except ImportError as exc:
        _fail(exc)


def _topics(kind: str, topics: list[str] | None) -> dict[str, str]:
    """--topic KEY=TOPIC options as loader options (rosbag only)."""
    keys = ("left", "right", "info_left", "info_right", "lidar")
    if topics and kind != "rosbag":
        _fail(ValueError("--topic is for the rosbag kind only"))
    pairs = [t.partition("=") for t in topics or []]
    bad = [k for k, eq, _ in pairs if not eq or k not in keys]
    if bad:
        _fail(ValueError(f"--topic expects KEY=TOPIC with KEY in {', '.join(keys)}; got {bad}"))
    return {k: v for k, _, v in pairs}


def _fail(exc: Exception) -> None:
    typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
    raise typer.Exit(code=2)


@app.command()
def demo(out: OutOpt = Path("runs/demo"),
         frames: Annotated[int, typer.Option(help="frames of the synthetic world")] = 600,
         seed: Annotated[int, typer.Option(help="world and noise seed")] = 0,
         overwrite: OverwriteOpt = False,
         viz: VizOpt = False, viz_save: VizSaveOpt = None,
         verbose: VerboseOpt = 0, quiet: QuietOpt = False) -> None:
    """The embedded default: render the synthetic town, run everything, report the drift fix."""
    _setup_logging(verbose, quiet)
    from slam.demo import run_demo
    from slam.run_folder import RunFolderError

    try:
        run_demo(out, frames=frames, seed=seed, overwrite=overwrite,
                 observer=_observer(viz, viz_save), quiet=quiet)
    except RunFolderError as exc:
        _fail(exc)


@app.command()
def run(kind: KindArg, path: PathArg, out: OutOpt,
        sequence: Annotated[str, typer.Option(help="KITTI sequence id")] = "00",
        odometry: Annotated[str | None, typer.Option(
            help="stereo | mono | lidar | gt-noisy | poses (default: from the config)")] = None,
        odometry_poses: Annotated[Path | None, typer.Option(
            "--odometry-poses", help="your own odometry's trajectory (KITTI or TUM) as the "
            "odometry: implies --odometry poses (options: the config's poses_odometry)")]
        = None,
        config: ConfigOpt = None,
        gt_loops: Annotated[Path | None, typer.Option(
            "--gt-loops", help="loop ground truth (.mat/.npy/.txt) for recall figures")] = None,
        max_frames: Annotated[int | None, typer.Option(help="stop after N frames")] = None,
        threads: ThreadsOpt = None,
        overwrite: OverwriteOpt = False,
        save_map: Annotated[Path | None, typer.Option(
            "--save-map", help="also write a session map there (for `fildslam relocalise`; "
            "with --map the merged map)")] = None,
        map_dir: Annotated[Path | None, typer.Option(
            "--map", help="run as a new session against this session map")] = None,
        loops: Annotated[bool | None, typer.Option(
            "--loops/--no-loops", help="loop detection on/off (default: run.detect_loops)")]
        = None,
        fx: Annotated[float | None, typer.Option(help="folder: focal length x, px")] = None,
        fy: Annotated[float | None, typer.Option(help="folder: focal length y, px")] = None,
        cx: Annotated[float | None, typer.Option(help="folder: principal point x, px")] = None,
        cy: Annotated[float | None, typer.Option(help="folder: principal point y, px")] = None,
        baseline: Annotated[float | None, typer.Option(
            help="folder: stereo baseline, metres")] = None,
        right: Annotated[Path | None, typer.Option(help="folder: right-image folder")] = None,
        poses: Annotated[Path | None, typer.Option(
            help="folder: ground-truth poses (KITTI or TUM, one per image)")] = None,
        fps: Annotated[float | None, typer.Option(
            help="frame rate (default: from the timestamps, else 10)")] = None,
        times: Annotated[Path | None, typer.Option(
            help="folder: one timestamp (s) per image, increasing")] = None,
        camera: Annotated[Path | None, typer.Option(
            help="folder: camera YAML (Kalibr camchain, OpenCV/ROS, ORB-SLAM)")] = None,
        topic: TopicOpt = None, viz: VizOpt = False, viz_save: VizSaveOpt = None,
        checkpoint_every: Annotated[int | None, typer.Option(
            "--checkpoint-every", min=1, help="write OUT/checkpoint every N frames")] = None,
        resume: Annotated[bool, typer.Option(
            "--resume", help="continue from the last checkpoint in --out")] = False,
        verbose: VerboseOpt = 0, quiet: QuietOpt = False) -> None:
    """Run the online pipeline over a sequence and write poses, loops, graph, summary, plots.

    Your own images: `fildslam run folder LEFT --right RIGHT --fx F --cx CX --cy CY
    --baseline B` (or `--camera cam.yaml`); these also come from the config's `dataset:`
    section, the options winning. A ROS bag: `fildslam run rosbag BAG [--topic left=/x]`.
    Your own odometry: `--odometry-poses traj.txt` corrects that trajectory instead of
    running a VO (KITTI rows by frame, or TUM rows by time).
    `--checkpoint-every N` then `--resume` continues a killed run exactly."""
    _setup_logging(verbose, quiet)
    from slam.datasets.base import DatasetError
    from slam.run import run_sequence
    from slam.run_folder import RunFolderError

    given = {"fx": fx, "fy": fy, "cx": cx, "cy": cy, "baseline_m": baseline, "right": right,
             "poses": poses, "fps": fps, "times": times, "camera": camera}
    try:
        summary = run_sequence(kind, path, out, config_path=config, sequence=sequence,
                               odometry=odometry, odometry_poses=odometry_poses,
                               gt_loops_path=gt_loops, max_frames=max_frames,
                               threads=threads, overwrite=overwrite, save_map=save_map,
                               observer=_observer(viz, viz_save),
                               dataset={k: v for k, v in given.items() if v is not None},
                               detect_loops=loops, progress=False if quiet else None,
                               checkpoint_every=checkpoint_every, resume=resume,
                               map_dir=map_dir, **_topics(kind, topic))
    except (DatasetError, RunFolderError, ValueError, FileNotFoundError) as exc:
        _fail(exc)
    if quiet:
        return
    from slam.run import format_summary

    typer.echo(format_summary(summary))
    typer.echo(f"outputs written to {out}")


@app.command("loops")
def loops_command(kind: KindArg, path: PathArg, out: OutOpt,
                  sequence: Annotated[str, typer.Option(help="KITTI sequence id")] = "00",
                  gt: Annotated[Path | None, typer.Option(
                      help="loop ground truth (.mat/.npy/.txt)")] = None,
                  config: ConfigOpt = None,
                  max_frames: Annotated[int | None, typer.Option()] = None,
                  stride: Annotated[int, typer.Option(
                      help="process every N-th frame (psi stays in seconds)")] = 1,
                  fps: Annotated[float | None, typer.Option(
                      help="frame rate (default: from the timestamps, else 10)")] = None,
                  times: Annotated[Path | None, typer.Option(
                      help="folder: one timestamp (s) per image, increasing")] = None,
                  threads: ThreadsOpt = None,
                  overwrite: OverwriteOpt = False,
                  verbose: VerboseOpt = 0, quiet: QuietOpt = False) -> None:
    """Run the FILD++ detector alone; write loops.csv, summary.json and a PR curve.

    psi (the non-search window) is in seconds: keyframes or a camera slower than 10 Hz need
    their times (`--times`, a folder's times.txt) or `--fps`, or no query is searched."""
    _setup_logging(verbose, quiet)
    from slam.datasets.base import DatasetError
    from slam.loops import run_loops
    from slam.run_folder import RunFolderError

    try:
        summary = run_loops(kind, path, sequence=sequence, gt=gt,
                            config=None if config is None else str(config), out=out,
                            max_frames=max_frames, stride=stride, threads=threads,
                            overwrite=overwrite, progress=not quiet,
                            dataset={k: v for k, v in {"fps": fps, "times": times}.items()
                                     if v is not None})
    except (DatasetError, RunFolderError, ValueError, FileNotFoundError) as exc:
        _fail(exc)
    if quiet:
        return
    keys = ("n_queries", "n_detections", "precision", "recall", "recall_at_100_precision")
    typer.echo(json.dumps({k: summary.get(k) for k in keys}, indent=2))
    typer.echo(f"outputs written to {out}")


@app.command()
def relocalise(map_dir: Annotated[Path, typer.Argument(help="a session map (run --save-map)")],
               images: Annotated[list[Path], typer.Argument(help="query image(s)")],
               json_out: Annotated[Path | None, typer.Option("--json")] = None,
               verbose: VerboseOpt = 0) -> None:
    """Where in a saved map each image was taken: best verified place and metric pose."""
    _setup_logging(verbose)
    import numpy as np

    from loopclosure.map_io import MapError
    from slam.maps.relocalise import read_query_image
    from slam.maps.relocalise import relocalise as relocalise_image
    from slam.maps.session import load_session_map

    try:
        session = load_session_map(map_dir)
        session.check_sources()
        answers = [relocalise_image(session, read_query_image(p), name=str(p)) for p in images]
    except (MapError, ValueError, FileNotFoundError) as exc:
        _fail(exc)
    for a in answers:
        where = ("" if a.T_map_query is None else " at " + " ".join(
            f"{v:.3f}" for v in np.asarray(a.T_map_query)[:3, 3]) + " m")
        typer.echo(f"{a.image}: {a.reason}" + (f" (frame {a.match_index}, {a.n_inliers} "
                                                 f"inliers){where}" if a.found else ""))
    if json_out is not None:
        from slam.run_folder import atomic_write_text

        try:
            atomic_write_text(json_out, json.dumps([a.to_dict() for a in answers], indent=2))
        except OSError as exc:  # e.g. --json names a folder
            _fail(exc)


@app.command()
def synth(out: Annotated[Path, typer.Argument(help="output root (KITTI layout)")],
          frames: Annotated[int, typer.Option(help="number of frames (10 Hz)")] = 600,
          seed: Annotated[int, typer.Option(help="world seed")] = 0,
          width: int = 640, height: int = 192,
          lidar: Annotated[bool, typer.Option(help="render 64-beam LiDAR scans")] = True,
          photo_dir: Annotated[Path | None, typer.Option(
              help="folder of real photos pasted on facades")] = None,
          revisit_shift: Annotated[float, typer.Option(
              help="drive the same-direction revisit this many metres to the left of the "
              "first lap's lane (another lane)")] = 0.0,
          overwrite: OverwriteOpt = False,
          quiet: QuietOpt = False) -> None:
    """Render the synthetic revisit town in the KITTI odometry layout (+ loops/00.npy)."""
    import shutil

    from pydantic import ValidationError

    from slam.datasets.base import DatasetError
    from slam.datasets.synthetic import SyntheticConfig, synth_command

    if out.exists() and not out.is_dir():
        _fail(ValueError(f"OUT {out} is a file, not a folder"))
    seq_dir = out / "sequences" / "00"
    if seq_dir.is_dir() and any(seq_dir.iterdir()):  # a world's frames would mix with these
        if not overwrite:
            _fail(ValueError(f"{seq_dir} already holds a sequence; give another OUT or "
                             "--overwrite (which deletes it first)"))
        shutil.rmtree(seq_dir)
    options = {"frames": "n_frames", "width": "width", "height": "height", "seed": "seed",
               "revisit-shift": "revisit_shift_m"}
    try:
        SyntheticConfig(n_frames=frames, seed=seed, width=width, height=height, lidar=lidar,
                        revisit_shift_m=revisit_shift)
    except ValidationError as exc:
        names = {v: k for k, v in options.items()}
        _fail(ValueError("; ".join(
            (f"--{names.get(str(e['loc'][0]), e['loc'][0])} {e['input']!r}: " if e["loc"]
             else "") + e["msg"] for e in exc.errors())))
    try:
        synth_command(out, frames=frames, seed=seed, width=width, height=height, lidar=lidar,
                      photo_dir=photo_dir, progress=not quiet, revisit_shift_m=revisit_shift)
    except (DatasetError, OSError) as exc:  # e.g. a missing --photo-dir
        _fail(exc)


@app.command("eval")
def eval_command(
        ref_arg: Annotated[Path | None, typer.Argument(
            metavar="REF", help="reference (ground-truth) poses, KITTI or TUM")] = None,
        est_arg: Annotated[Path | None, typer.Argument(
            metavar="EST", help="estimated poses, KITTI or TUM")] = None,
        ref: Annotated[Path | None, typer.Option(
            "--ref", help="reference poses (instead of the first argument)")] = None,
        est: Annotated[Path | None, typer.Option(
            "--est", help="estimated poses (instead of the second argument)")] = None,
        align: Annotated[str, typer.Option(help="se3 | sim3 | none")] = "se3",
        ref_times: Annotated[Path | None, typer.Option(
            "--ref-times", help="timestamps of a KITTI-format REF, one per line")] = None,
        est_times: Annotated[Path | None, typer.Option(
            "--est-times", help="timestamps of a KITTI-format EST, one per line")] = None,
        json_out: Annotated[Path | None, typer.Option(
            "--json", help="also write the figures as JSON (folders are created)")] = None,
        quiet: QuietOpt = False) -> None:
    """ATE (SE3/Sim3), RPE and KITTI segment errors of EST against REF (evo's order:
    `fildslam eval REF EST`, or `--ref REF --est EST`). A KITTI file and a TUM file, or
    two files of different lengths, are paired by time: give the KITTI file's times."""
    from slam.datasets.base import DatasetError
    from slam.evaluate import evaluate_trajectory, format_table

    if ref is not None and est is not None and (ref_arg or est_arg):
        _fail(ValueError("give REF and EST either as arguments or as --ref/--est, not both"))
    if ref is None and est is None:
        ref, est = ref_arg, est_arg
    elif ref is None:
        ref = ref_arg if est_arg is None else None
    elif est is None:
        est = ref_arg if est_arg is None else None
    if ref is None or est is None:
        _fail(ValueError("need the reference and the estimate: `fildslam eval REF EST` or "
                         "`fildslam eval --ref REF --est EST`"))
    if json_out is not None and json_out.is_dir():
        _fail(ValueError(f"--json {json_out} is a folder; give a file name"))
    try:
        result = evaluate_trajectory(est, ref, align=align, est_times=est_times,
                                     gt_times=ref_times)
    except (DatasetError, ValueError) as exc:
        _fail(exc)
    if not quiet:
        typer.echo(format_table(result))
    if json_out is not None:
        from slam.run_folder import atomic_write_text

        try:
            atomic_write_text(json_out, json.dumps(result, indent=2))
        except OSError as exc:
            _fail(ValueError(f"--json {json_out}: cannot write it ({exc})"))


@app.command("dump-config")
def dump_config(preset: Annotated[str | None, typer.Option(
        help="detector preset name: default, paper, relative, coverage, distinct, "
        "angled-revisits, magsac, fast, realtime, large-map, sift, xfeat "
        "(loopclosure/presets.py)")] = None) -> None:
    """Print the full configuration as YAML: the defaults, or with --preset the preset's
    detector section (edit it and pass it with --config)."""
    from slam.config import SlamConfig

    cfg = SlamConfig()
    if preset is not None:
        from loopclosure.presets import get_preset

        try:
            cfg = cfg.model_copy(update={"detector": get_preset(preset)})
        except (KeyError, ValueError) as exc:
            _fail(ValueError(f"--preset: {exc}"))
    typer.echo(cfg.to_yaml(), nl=False)


from slam.sweeps.commands import register as _register_sweeps

_register_sweeps(app)  # `sweep`, `eval-batch` (slam/sweeps/commands.py)

if __name__ == "__main__":
    app()
