"""`fildslam sweep`: a grid of configurations x sequences on a local Ray instance (2 CPUs),
checked against single runs of the same cells; resume after a SIGKILL of the driver; one
failing cell among good ones; grid-file errors."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from slam.cli import app
from slam.sweeps.driver import run_sweep
from slam.sweeps.grid import GridError, load_grid

REPO = Path(__file__).resolve().parents[1]
runner = CliRunner()
# synthetic_small: frames 0..72 are revisited at 287..359; keep both stretches only
KEEP = np.r_[0:80, 287:360]


@pytest.fixture(scope="module")
def ray_local():
    """One local Ray instance (2 CPUs) for the module; the sweeps in-process reuse it."""
    import ray

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def short_world(synthetic_small, tmp_path_factory) -> Path:
    """synthetic_small cut to its first 80 frames and its 73 revisit frames (KITTI layout,
    images linked, times renumbered at 10 Hz, GT poses and loop truth cut alike)."""
    root = tmp_path_factory.mktemp("short_world")
    src, dst = synthetic_small / "sequences" / "00", root / "sequences" / "00"
    for cam in ("image_0", "image_1"):
        (dst / cam).mkdir(parents=True)
        for new, old in enumerate(KEEP):
            (dst / cam / f"{new:06d}.png").symlink_to(src / cam / f"{old:06d}.png")
    (dst / "calib.txt").write_text((src / "calib.txt").read_text())
    np.savetxt(dst / "times.txt", np.arange(KEEP.size) * 0.1, fmt="%.6e")
    (root / "poses").mkdir()
    poses = np.loadtxt(synthetic_small / "poses" / "00.txt")
    np.savetxt(root / "poses" / "00.txt", poses[KEEP], fmt="%.9e")
    (root / "loops").mkdir()
    gt = np.load(synthetic_small / "loops" / "00.npy")
    np.save(root / "loops" / "00.npy", gt[np.ix_(KEEP, KEEP)])
    return root


def _write_grid(path: Path, grid: dict) -> Path:
    path.write_text(yaml.safe_dump(grid, sort_keys=False))
    return path


def _table(out: Path) -> dict[str, dict]:
    doc = json.loads((out / "results.json").read_text())
    return {r["cell"]: r for r in doc["rows"]}


LOOPS_GRID = {
    "mode": "loops",
    "set": {"detector.psi_s": 5.0, "detector.temporal.tolerance_frames": 10},
    "grid": {"detector.min_inliers": [30, 80]},
    "sequences": [{"name": "s3", "kind": "kitti", "path": "WORLD", "stride": 3},
                  {"name": "s4", "kind": "kitti", "path": "WORLD", "stride": 4}],
}
COMPARED = ("n_queries", "n_detections", "n_gt_queries", "true_positives", "false_positives",
            "precision", "recall", "recall_at_100_precision", "tau_at_100_precision")


@pytest.mark.slow
def test_two_by_two_sweep_equals_single_runs(ray_local, short_world, tmp_path):
    grid = json.loads(json.dumps(LOOPS_GRID).replace("WORLD", str(short_world)))
    grid_file = _write_grid(tmp_path / "grid.yaml", grid)
    out = tmp_path / "sweep"
    report = run_sweep(grid_file, out, echo=lambda _: None)
    assert report["n_ok"] == 4 and report["n_failed"] == 0 and report["complete"]
    assert (out / "results.csv").is_file() and (out / "sweep.png").stat().st_size > 0
    rows = _table(out)
    assert len(rows) == 4
    for tau in (30, 80):
        for name, stride in (("s3", 3), ("s4", 4)):
            cell = f"min_inliers={tau}__{name}"
            row = rows[cell]
            assert row["status"] == "ok" and row["detector.min_inliers"] == tau
            stored = json.loads((out / "cells" / cell / "result.json").read_text())
            assert stored["thread_budget"]["threads"] == 1  # its Ray CPU share
            cfg = tmp_path / f"{cell}.yaml"
            cfg.write_text(yaml.safe_dump({"psi_s": 5.0, "min_inliers": tau,
                                           "temporal": {"tolerance_frames": 10}}))
            single = tmp_path / f"single_{cell}"
            res = runner.invoke(app, ["loops", "kitti", str(short_world), "--out", str(single),
                                      "--config", str(cfg), "--stride", str(stride),
                                      "--threads", "1"])
            assert res.exit_code == 0, res.output
            summary = json.loads((single / "summary.json").read_text())
            assert {k: row[k] for k in COMPARED} == {k: summary.get(k) for k in COMPARED}, cell
            drop_timing = [ln.split(",")[:6] for ln in
                           (single / "loops.csv").read_text().splitlines()]
            assert drop_timing == [ln.split(",")[:6] for ln in
                                   (out / "cells" / cell / "loops.csv").read_text().splitlines()]
    # the swept value matters on this world: the strict tau loses detections
    assert rows["min_inliers=80__s3"]["n_detections"] < rows["min_inliers=30__s3"]["n_detections"]


def _run_grid(world: Path, sigmas: list[float], extra_configs: list | None = None,
              extra_sequences: list | None = None) -> dict:
    return {
        "mode": "run",
        "set": {"run.detect_loops": False},
        "grid": {"gt_noise.trans_sigma": sigmas},
        "configs": extra_configs or [],
        "sequences": [{"name": "world", "kind": "kitti", "path": str(world),
                       "odometry": "gt-noisy", "max_frames": 60}, *(extra_sequences or [])],
    }


def _finished(out: Path) -> dict[str, float]:
    """Cells with a result.json (their mtimes). Not the driver's hidden temporaries
    (`.NAME.saving-PID`, being written or left by the kill): pathlib's glob matches dot names,
    and counting them read a half-written result.json once (a flaky JSONDecodeError)."""
    return {p.parent.name: p.stat().st_mtime_ns for p in (out / "cells").glob("*/result.json")
            if not p.parent.name.startswith(".")}


@pytest.mark.slow
def test_killed_sweep_resumes_without_recomputing(ray_local, short_world, tmp_path):
    sigmas = [0.005, 0.01, 0.02, 0.04, 0.08, 0.16]
    grid_file = _write_grid(tmp_path / "grid.yaml", _run_grid(short_world, sigmas))
    out = tmp_path / "sweep"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])])}
    driver = subprocess.Popen(
        [sys.executable, "-m", "slam.cli", "sweep", str(grid_file), "--out", str(out),
         "--num-cpus", "1"], env=env, start_new_session=True,
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 240
        while len(_finished(out)) < 2 and driver.poll() is None:
            assert time.monotonic() < deadline, "the sweep finished no cell in 240 s"
            time.sleep(0.05)
        os.kill(driver.pid, signal.SIGKILL)
        driver.wait()
        before = _finished(out)
        assert 2 <= len(before) < len(sigmas), before
        old = {c: json.loads((out / "cells" / c / "result.json").read_text()) for c in before}
        report = run_sweep(grid_file, out, echo=lambda _: None)
    finally:  # Ray helpers the killed driver left behind (its own session)
        try:
            os.killpg(driver.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    assert sorted(report["skipped"]) == sorted(before)
    assert len(report["computed"]) == len(sigmas) - len(before) and not report["failed"]
    after = _finished(out)
    assert {c: after[c] for c in before} == before  # not rewritten
    rows = _table(out)
    assert len(rows) == len(sigmas) and all(r["status"] == "ok" for r in rows.values())
    for cell, result in old.items():
        assert rows[cell]["run_id"] == result["run_id"] != report["run_id"]
        assert rows[cell]["ate_odometry_m"] == result["metrics"]["ate_odometry_m"]
    # more simulated drift, more ATE (the swept value reaches the cells)
    ate = [rows[f"trans_sigma={s}__world"]["ate_odometry_m"] for s in sigmas]
    assert ate[-1] > ate[0]


def test_a_failing_cell_is_reported_and_the_others_finish(ray_local, short_world, tmp_path):
    grid = _run_grid(short_world, [0.01], extra_configs=[
        {"name": "bad", "set": {"gt_noise.trans_sigma": -1.0}}],
        extra_sequences=[{"name": "missing", "kind": "kitti", "path": str(tmp_path / "none")}])
    grid_file = _write_grid(tmp_path / "grid.yaml", grid)
    out = tmp_path / "sweep"
    res = runner.invoke(app, ["sweep", str(grid_file), "--out", str(out)])
    assert res.exit_code == 1, res.output
    rows = _table(out)
    assert rows["trans_sigma=0.01__world"]["status"] == "ok"
    assert rows["trans_sigma=0.01__world"]["ate_odometry_m"] > 0
    assert rows["bad__world"]["status"] == "failed"
    assert "trans_sigma" in rows["bad__world"]["error"]  # pydantic names the field
    assert rows["bad__world"]["error"].startswith(f"{grid_file}: config 'bad'")
    assert rows["trans_sigma=0.01__missing"]["status"] == "failed"  # failed inside its task
    assert str(tmp_path / "none") in rows["trans_sigma=0.01__missing"]["error"]
    assert "2 failed" in res.output or "failed cells" in res.output
    with (out / "results.csv").open(newline="") as fh:
        table = {r["cell"]: r for r in csv.DictReader(fh)}
    assert set(table) == set(rows) and table["bad__world"]["status"] == "failed"
    assert "greater than 0" in table["bad__world"]["error"]
    assert len((out / "results.csv").read_text().splitlines()) == 1 + 4  # one line a cell
    # another grid into the same --out used to replace its table beside the old cells
    other = _write_grid(tmp_path / "other.yaml", _run_grid(short_world, [0.02]))
    res = runner.invoke(app, ["sweep", str(other), "--out", str(out)])
    assert res.exit_code == 2 and "holds the sweep of another grid" in res.output
    assert set(_table(out)) == set(rows)  # untouched


def test_grid_errors_name_the_file_and_the_field(tmp_path):
    seq = [{"kind": "kitti", "path": "x"}]
    cases = [
        ({"sequences": seq, "gird": {}}, "gird"),
        ({"sequences": seq, "grid": {"detector.min_inlier": [1]}}, "grid.detector.min_inlier"),
        ({"sequences": seq, "grid": {"graph.huber_k": [1]}}, "detector.* keys only"),
        ({"sequences": seq, "grid": {"detector.min_inliers": []}}, "at least one value"),
        ({"sequences": [{"kind": "kitti", "path": "x", "strid": 2}]}, "sequences.0.strid"),
        ({"sequences": seq, "configs": [{"name": "a"}, {"name": "a"}]}, "repeated: a"),
        ({"sequences": []}, "sequences"),
        ({"sequences": [{"kind": "kitti", "path": "x", "odometry": "lidar"}]},
         "sequences.0.odometry': not used in loops mode"),
        ({"mode": "run", "sequences": [{"kind": "kitti", "path": "x", "stride": 2}]},
         "sequences.0.stride': not used in run mode"),
        ({"sequences": seq, "grid": {"detector.min_inliers": [20]},
          "plot": {"x": "detector.min_inlier"}}, "plot.x': 'detector.min_inlier' is not a col"),
        ({"sequences": seq, "plot": {"y": "recall@100"}}, "plot.y': 'recall@100' is not"),
    ]
    for i, (grid, expected) in enumerate(cases):
        path = _write_grid(tmp_path / f"g{i}.yaml", grid)
        with pytest.raises(GridError) as err:
            load_grid(path)
        assert str(path) in str(err.value) and expected in str(err.value), str(err.value)
    res = runner.invoke(app, ["sweep", str(tmp_path / "g0.yaml"), "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and "gird" in res.output


def test_a_stopped_sweep_leaves_no_earlier_plot_beside_its_table(ray_local, tmp_path):
    """The plot is drawn at the end of a sweep: one that stops early (here Ray has too few
    CPUs for a cell) must not leave the previous run's sweep.png beside the new table."""
    grid = _run_grid(tmp_path / "world", [0.01])
    grid["cpus_per_cell"] = 64
    grid_file = _write_grid(tmp_path / "grid.yaml", grid)
    out = tmp_path / "sweep"
    out.mkdir()
    (out / "grid.yaml").write_text(grid_file.read_text())  # the same grid: a resume
    (out / "sweep.png").write_bytes(b"the earlier run's plot")
    with pytest.raises(GridError, match="64 CPUs per cell"):
        run_sweep(grid_file, out, echo=lambda _: None)
    assert not (out / "sweep.png").exists()


def test_sweep_plot_categories_keep_numeric_order():
    """A named config without the swept key makes the x axis categorical: its numbers stay
    in numeric order (as text, 100 came before 5)."""
    from slam.sweeps.table import category_order

    assert category_order([100, 5, None, 10, 5]) == ["5", "10", "100", ""]
    assert category_order(["b", 2.5, "a"]) == ["2.5", "a", "b"]


def test_cells_are_the_product_of_configs_and_sequences(tmp_path):
    path = _write_grid(tmp_path / "grid.yaml", {
        "mode": "run", "grid": {"run.max_frames": [10, 20], "run.odometry": ["gt-noisy", "stereo"]},
        "configs": [{"name": "other", "set": {"run.detect_loops": False}}],
        "sequences": [{"kind": "kitti", "path": "data", "sequence": 7}]})
    grid = load_grid(path)
    assert [c.name for c in grid.cells] == [
        "max_frames=10_odometry=gt-noisy__kitti-data-7", "max_frames=10_odometry=stereo__kitti-data-7",
        "max_frames=20_odometry=gt-noisy__kitti-data-7", "max_frames=20_odometry=stereo__kitti-data-7",
        "other__kitti-data-7"]
    assert grid.cells[0].sequence.path == tmp_path / "data"
    assert grid.cells[3].config["run"]["max_frames"] == 20
    assert grid.cells[3].config["run"]["odometry"] == "stereo"
    assert grid.cells[4].config["run"]["detect_loops"] is False
    assert grid.swept_keys == ["run.max_frames", "run.odometry", "run.detect_loops"]
    assert len({c.spec_hash for c in grid.cells}) == 5
