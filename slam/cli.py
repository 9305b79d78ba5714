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
ConfigOpt = Annotated[Path | None, typer.Option("--config", "-c", help="YAML config")]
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


def _setup_logging(verbose: bool) -> None:
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")


def _observer(viz: bool, viz_save: Path | None):
    """The rerun live-view factory for run_sequence, or None when neither option is set."""
    if not (viz or viz_save):
        return None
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
         verbose: bool = False) -> None:
    """The embedded default: render the synthetic town, run everything, report the drift fix."""
    _setup_logging(verbose)
    from slam.demo import run_demo
    from slam.run_folder import RunFolderError

    try:
        run_demo(out, frames=frames, seed=seed, overwrite=overwrite,
                 observer=_observer(viz, viz_save))
    except RunFolderError as exc:
        _fail(exc)


@app.command()
def run(kind: KindArg, path: PathArg, out: OutOpt,
        sequence: Annotated[str, typer.Option(help="KITTI sequence id")] = "00",
        odometry: Annotated[str | None, typer.Option(
            help="stereo | mono | lidar | gt-noisy (default: from the config)")] = None,
        config: ConfigOpt = None,
        gt_loops: Annotated[Path | None, typer.Option(
            "--gt-loops", help="loop ground truth (.mat/.npy/.txt) for recall figures")] = None,
        max_frames: Annotated[int | None, typer.Option(help="stop after N frames")] = None,
        threads: ThreadsOpt = None,
        overwrite: OverwriteOpt = False,
        save_map: Annotated[Path | None, typer.Option(
            "--save-map", help="also write a session map there (for `fildslam relocalise`)")]
        = None,
        topic: TopicOpt = None, viz: VizOpt = False, viz_save: VizSaveOpt = None,
        verbose: bool = False) -> None:
    """Run the online pipeline over a sequence and write poses, loops, graph, summary, plots."""
    _setup_logging(verbose)
    from slam.datasets.base import DatasetError
    from slam.run import run_sequence
    from slam.run_folder import RunFolderError

    try:
        summary = run_sequence(kind, path, out, config_path=config, sequence=sequence,
                               odometry=odometry, gt_loops_path=gt_loops, max_frames=max_frames,
                               threads=threads, overwrite=overwrite, save_map=save_map,
                               observer=_observer(viz, viz_save), **_topics(kind, topic))
    except (DatasetError, RunFolderError, ValueError, FileNotFoundError) as exc:
        _fail(exc)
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
                  threads: ThreadsOpt = None,
                  overwrite: OverwriteOpt = False,
                  verbose: bool = False) -> None:
    """Run the FILD++ detector alone; write loops.csv, summary.json and a PR curve."""
    _setup_logging(verbose)
    from slam.datasets.base import DatasetError
    from slam.loops import run_loops
    from slam.run_folder import RunFolderError

    try:
        summary = run_loops(kind, path, sequence=sequence, gt=gt,
                            config=None if config is None else str(config), out=out,
                            max_frames=max_frames, stride=stride, threads=threads,
                            overwrite=overwrite)
    except (DatasetError, RunFolderError, ValueError, FileNotFoundError) as exc:
        _fail(exc)
    keys = ("n_queries", "n_detections", "precision", "recall", "recall_at_100_precision")
    typer.echo(json.dumps({k: summary.get(k) for k in keys}, indent=2))
    typer.echo(f"outputs written to {out}")


@app.command()
def relocalise(map_dir: Annotated[Path, typer.Argument(help="a session map (run --save-map)")],
               images: Annotated[list[Path], typer.Argument(help="query image(s)")],
               json_out: Annotated[Path | None, typer.Option("--json")] = None,
               verbose: bool = False) -> None:
    """Where in a saved map each image was taken: best verified place and metric pose."""
    _setup_logging(verbose)
    import numpy as np

    from loopclosure.map_io import MapError
    from slam.loops import open_sequence
    from slam.maps.relocalise import read_query_image
    from slam.maps.relocalise import relocalise as relocalise_image
    from slam.maps.session import load_session_map

    try:
        session = load_session_map(map_dir)
        seq = open_sequence(session.kind, session.path, session.sequence)
        answers = [relocalise_image(session, read_query_image(p), name=str(p), sequence=seq)
                   for p in images]
    except (MapError, ValueError, FileNotFoundError) as exc:
        _fail(exc)
    for a in answers:
        where = ("" if a.T_map_query is None else " at " + " ".join(
            f"{v:.3f}" for v in np.asarray(a.T_map_query)[:3, 3]) + " m")
        typer.echo(f"{a.image}: {a.reason}" + (f" (frame {a.match_index}, {a.n_inliers} "
                                                 f"inliers){where}" if a.found else ""))
    if json_out is not None:
        from slam.run_folder import atomic_write_text

        atomic_write_text(json_out, json.dumps([a.to_dict() for a in answers], indent=2))


@app.command()
def synth(out: Annotated[Path, typer.Argument(help="output root (KITTI layout)")],
          frames: Annotated[int, typer.Option(help="number of frames (10 Hz)")] = 600,
          seed: Annotated[int, typer.Option(help="world seed")] = 0,
          width: int = 640, height: int = 192,
          lidar: Annotated[bool, typer.Option(help="render 64-beam LiDAR scans")] = True,
          photo_dir: Annotated[Path | None, typer.Option(
              help="folder of real photos pasted on facades")] = None) -> None:
    """Render the synthetic revisit town in the KITTI odometry layout (+ loops/00.npy)."""
    from slam.datasets.synthetic import synth_command

    synth_command(out, frames=frames, seed=seed, width=width, height=height, lidar=lidar,
                  photo_dir=photo_dir)


@app.command("eval")
def eval_command(est: Annotated[Path, typer.Argument(help="estimated poses (KITTI or TUM)")],
                 gt: Annotated[Path, typer.Argument(help="ground-truth poses (KITTI or TUM)")],
                 align: Annotated[str, typer.Option(help="se3 | sim3 | none")] = "se3",
                 json_out: Annotated[Path | None, typer.Option("--json")] = None) -> None:
    """ATE (SE3/Sim3), RPE and KITTI segment errors of a trajectory against ground truth."""
    from slam.datasets.base import DatasetError
    from slam.evaluate import evaluate_trajectory, format_table

    try:
        result = evaluate_trajectory(est, gt, align=align)
    except (DatasetError, ValueError) as exc:
        _fail(exc)
    typer.echo(format_table(result))
    if json_out is not None:
        from slam.run_folder import atomic_write_text

        atomic_write_text(json_out, json.dumps(result, indent=2))


@app.command("dump-config")
def dump_config(preset: Annotated[str | None, typer.Option(
        help="detector preset name (see loopclosure.presets)")] = None) -> None:
    """Print the full default configuration as YAML (edit it and pass it with --config)."""
    from slam.config import SlamConfig

    cfg = SlamConfig()
    if preset is not None:
        from loopclosure.presets import get_preset

        try:
            cfg = cfg.model_copy(update={"detector": get_preset(preset)})
        except KeyError as exc:
            _fail(exc)
    typer.echo(cfg.to_yaml(), nl=False)


from slam.sweeps.commands import register as _register_sweeps

_register_sweeps(app)  # `sweep`, `eval-batch` (slam/sweeps/commands.py)

if __name__ == "__main__":
    app()
