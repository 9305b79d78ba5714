"""The `sweep` and `eval-batch` commands; slam/cli.py registers them with `register(app)`.
Heavy imports (Ray, the pipeline) happen inside the command bodies."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Annotated

import typer


def _fail(exc: Exception) -> None:
    typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
    raise typer.Exit(code=2)


def sweep(grid: Annotated[Path, typer.Argument(help="grid YAML (see slam/sweeps/grid.py)")],
          out: Annotated[Path, typer.Option("--out", "-o", help="sweep folder (resumable)")],
          address: Annotated[str | None, typer.Option(
              help="an existing Ray cluster (auto, ray://HOST:10001); default: a local one")]
          = None,
          num_cpus: Annotated[int | None, typer.Option(
              min=1, help="CPUs of the local Ray instance (default: all)")] = None,
          verbose: bool = False) -> None:
    """Run a grid of configurations x sequences on Ray, one task per cell, into one table."""
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    from slam.sweeps.driver import SweepError, run_sweep
    from slam.sweeps.grid import GridError

    try:
        report = run_sweep(grid, out, address=address, num_cpus=num_cpus, verbose=verbose,
                           echo=typer.echo)
    except (GridError, SweepError) as exc:
        _fail(exc)
    typer.echo(f"{report['n_ok']} ok, {report['n_failed']} failed "
               f"({len(report['skipped'])} reused); table: {report['table_csv']}")
    if report["n_failed"]:
        typer.echo("failed cells: " + ", ".join(report["failed"]), err=True)
        raise typer.Exit(code=1)


def eval_batch(estimates: Annotated[list[Path] | None, typer.Argument(
                   help="estimated pose files (KITTI or TUM)")] = None,
               gt: Annotated[list[Path] | None, typer.Option(
                   "--gt", help="ground truth: one for all estimates, or one per estimate")]
               = None,
               pairs: Annotated[Path | None, typer.Option(
                   help="CSV of pairs: columns estimate, ground_truth[, name]")] = None,
               align: Annotated[str, typer.Option(help="se3 | sim3 | none")] = "se3",
               csv_out: Annotated[Path | None, typer.Option("--csv")] = None,
               json_out: Annotated[Path | None, typer.Option("--json")] = None) -> None:
    """ATE, RPE and KITTI segment errors of many estimate / GT pairs as one table."""
    from slam.sweeps.eval_batch import (
        evaluate_pairs,
        format_rows,
        pairs_from_args,
        pairs_from_file,
        write_rows,
    )

    try:
        todo = pairs_from_file(pairs) if pairs is not None else []
        if estimates:
            todo += pairs_from_args(list(estimates), list(gt or []))
        if not todo:
            raise ValueError("nothing to evaluate: give estimate files (with --gt) or --pairs")
        rows = evaluate_pairs(todo, align=align)
    except ValueError as exc:
        _fail(exc)
    typer.echo(format_rows(rows))
    try:
        write_rows(rows, csv_out, json_out)
    except OSError as exc:  # e.g. --csv names a folder
        _fail(exc)
    if any(r["status"] != "ok" for r in rows):  # the table says which; the exit code too
        raise typer.Exit(code=1)


def register(app: typer.Typer) -> None:
    """Add the commands to the `fildslam` app."""
    app.command("sweep")(sweep)
    app.command("eval-batch")(eval_batch)
