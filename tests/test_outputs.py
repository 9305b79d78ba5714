"""What `run`, `loops`, `demo` and `PoseGraph.write_loops` leave behind: one loops.csv schema,
summary.json keys that docs/outputs.md documents, and plots that follow the dataset.

The two CLI runs share one synthetic world (`synthetic_tiny`: a lap, then revisits) with
psi = 15 s (its loop truth uses a 15 s gap) and gt-noisy odometry to keep them short.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from slam import plots
from slam.backend.graph import PoseGraph
from slam.cli import app
from slam.config import SlamConfig
from slam.loop_table import LOOP_CSV_COLUMNS, LoopRow, read_loops_csv, write_loops_csv

DOCS = Path(__file__).resolve().parents[1] / "docs" / "outputs.md"
runner = CliRunner()
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def runs(synthetic_tiny, tmp_path_factory) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("outputs")
    cfg = SlamConfig()
    cfg.detector.psi_s = 15.0
    cfg.run.progress = False
    (tmp / "slam.yaml").write_text(cfg.to_yaml())
    cfg.detector.to_yaml(tmp / "detector.yaml")
    out = {"run": tmp / "run", "loops": tmp / "loops"}
    res = runner.invoke(app, ["run", "kitti", str(synthetic_tiny), "--out", str(out["run"]),
                              "--odometry", "gt-noisy", "--config", str(tmp / "slam.yaml")])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["loops", "kitti", str(synthetic_tiny), "--out",
                              str(out["loops"]), "--config", str(tmp / "detector.yaml"),
                              "--stride", "3"])
    assert res.exit_code == 0, res.output
    return out


def small_graph_loops(path: Path) -> tuple[Path, str]:
    graph = PoseGraph()
    step = np.eye(4)
    step[2, 3] = 1.0
    for k in range(12):
        graph.add_odometry(k, np.eye(4) if k == 0 else step, np.eye(6) * 1e-4)
    T = np.eye(4)
    T[2, 3] = 11.0
    graph.add_loop(11, 0, T, np.diag([1e-4] * 3 + [1e-2] * 3), source="test")
    graph.update(force=True)
    return graph.write_loops(path), graph.loops()[0].status


def header(path: Path) -> tuple[str, ...]:
    return tuple(path.read_text().splitlines()[0].split(","))


def test_every_command_writes_the_same_loops_csv_header(runs, tmp_path):
    graph_csv, status = small_graph_loops(tmp_path / "loops.csv")
    assert header(runs["run"] / "loops.csv") == header(runs["loops"] / "loops.csv") \
        == header(graph_csv) == LOOP_CSV_COLUMNS
    assert len(LOOP_CSV_COLUMNS) == len(set(LOOP_CSV_COLUMNS)) == 12 + 12 + 6 + 5
    (graph_row,) = read_loops_csv(graph_csv)
    assert (graph_row.query, graph_row.match, graph_row.graph_status) == (11, 0, status)
    assert graph_row.graph_accepted == (status == "accepted") and graph_row.method == "test"
    np.testing.assert_allclose(graph_row.sigmas, [1e-2] * 3 + [0.1] * 3)
    assert graph_row.T_match_query[2, 3] == pytest.approx(11.0)


def test_run_loops_csv_carries_pose_sigmas_and_verdicts(runs):
    summary = json.loads((runs["run"] / "summary.json").read_text())
    rows = read_loops_csv(runs["run"] / "loops.csv")
    assert len(rows) == summary["n_loops_detected"] > 0
    assert all(r.detector_accepted for r in rows)
    accepted = [r for r in rows if r.graph_accepted]
    assert len(accepted) == summary["n_loops_accepted"] > 0
    for r in accepted:
        assert r.graph_status == "accepted" and r.gt_loop is not None
        R = r.T_match_query[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
        assert r.sigmas.shape == (6,) and np.all(r.sigmas > 0)
        assert r.query_time_s == pytest.approx(r.query / summary["fps"], abs=1e-3)
        assert r.match_time_s < r.query_time_s
    assert sum(r.gt_loop is False for r in accepted) == summary["n_loops_accepted_unlabelled"]
    _check_covisible_truth(summary)


def _check_covisible_truth(summary: dict) -> None:
    """A synthetic world scored against its own loops: the co-visible figures split the GT
    rule's false positives into co-visible views and the rest, and never lose recall."""
    cov = summary["covisible_truth"]
    assert cov["correct_outside_gt"] + cov["false_positives"] == summary["false_positives"]
    assert cov["precision"] >= summary["precision"]
    assert cov["recall_at_100_precision"] >= summary["recall_at_100_precision"]


def test_loops_command_csv_has_one_row_per_query(runs):
    summary = json.loads((runs["loops"] / "summary.json").read_text())
    rows = read_loops_csv(runs["loops"] / "loops.csv")
    assert len(rows) == summary["n_queries"]
    found = [r for r in rows if r.detector_accepted]
    assert len(found) == summary["n_detections"] > 0
    assert sum(bool(r.gt_loop) for r in found) == summary["true_positives"]
    _check_covisible_truth(summary)
    assert all(r.T_match_query is None and r.graph_accepted is None for r in rows)


def test_read_loops_csv_round_trips_and_rejects_other_files(tmp_path):
    T = np.eye(4)
    T[:3, 3] = [1.0, -2.0, 3.5]
    row = LoopRow(query=9, match=2, query_time_s=0.9, similarity=0.81, inliers=40,
                  detector_accepted=True, graph_accepted=False, gt_loop=None,
                  reason="gate: chi2 12.3 > 9.5", T_match_query=T,
                  sigmas=np.arange(1.0, 7.0) / 100)
    path = write_loops_csv(tmp_path / "loops.csv", [row, LoopRow(query=10)])
    back = read_loops_csv(path)
    assert back[1] == LoopRow(query=10)
    np.testing.assert_allclose(back[0].T_match_query, T)
    np.testing.assert_allclose(back[0].sigmas, row.sigmas)
    assert (back[0].reason, back[0].graph_accepted, back[0].gt_loop) == (row.reason, False, None)
    (tmp_path / "old.csv").write_text("query,match,accepted\n1,0,1\n")
    with pytest.raises(ValueError, match=r"old.csv: not a fildslam loops.csv"):
        read_loops_csv(tmp_path / "old.csv")
    (tmp_path / "bad.csv").write_text(",".join(LOOP_CSV_COLUMNS) + "\n"
                                      + "x" + "," * (len(LOOP_CSV_COLUMNS) - 1) + "\n")
    with pytest.raises(ValueError, match=r"bad.csv:2: column 'query' has 'x'"):
        read_loops_csv(tmp_path / "bad.csv")


def documented(text: str) -> set[str]:
    return set(re.findall(r"`([A-Za-z0-9_.]+)`", text))


def keys_to_check(summary: dict) -> set[str]:
    """Top-level keys plus those of the small fixed-shape sections (not config / timing)."""
    keys = set(summary)
    for section in ("inputs", "demo", "pr_curve"):
        keys |= set(summary.get(section) or {})
    return keys


def test_summary_keys_are_documented_and_identify_the_run(runs, synthetic_tiny):
    docs = documented(DOCS.read_text())
    for command, out in runs.items():
        summary = json.loads((out / "summary.json").read_text())
        missing = sorted(keys_to_check(summary) - docs)
        assert not missing, f"{command} summary keys not in docs/outputs.md: {missing}"
        assert summary["command"] == command and summary["dataset_kind"] == "kitti"
        assert summary["fildslam_version"] and summary["wall_time_s"] > 0
        assert summary["fps"] == pytest.approx(5.0) and summary["n_frames"] == 175
        assert summary["inputs"]["path"] == str(synthetic_tiny.resolve())
        assert summary["inputs"]["gt_loops"].endswith("00.npy")
        assert summary["dataset_name"].startswith("synthetic world")
        for name in summary["plots"]:
            assert (out / name).stat().st_size > 5000 and name in docs
    assert set(json.loads((runs["run"] / "summary.json").read_text())["plots"]) == {
        "trajectory.png", "ate_along_path.png", "timing.png", "pr_curve.png", "similarity.png"}
    assert set(json.loads((runs["loops"] / "summary.json").read_text())["plots"]) == {
        "pr.png", "similarity.png"}
    for name in ("poses_odometry.txt", "poses_corrected_tum.txt", "graph.g2o", "loops.csv"):
        assert name in docs


def test_run_without_detections_skips_the_empty_plots(synthetic_small, tmp_path):
    """`run --gt-loops` when nothing is detected used to exit 2 in plot_pr_curve."""
    out = tmp_path / "run"
    res = runner.invoke(app, ["run", "kitti", str(synthetic_small), "--out", str(out),
                              "--odometry", "gt-noisy", "--max-frames", "40", "--gt-loops",
                              str(synthetic_small / "loops" / "00.npy")])
    assert res.exit_code == 0, res.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_loops_detected"] == 0 and summary["pr_curve"]["precision"] == []
    assert summary["plots"] == ["trajectory.png", "ate_along_path.png", "timing.png"]
    assert not (out / "pr_curve.png").exists() and not (out / "similarity.png").exists()
    assert header(out / "loops.csv") == LOOP_CSV_COLUMNS and read_loops_csv(out / "loops.csv") == []


def test_demo_titles_name_the_world_and_plot_the_camera_ground_plane(
        synthetic_small, tmp_path, monkeypatch):
    """The demo's plots say what was run (not "kitti_00"), show x-z and the 10 Hz line."""
    import slam.demo

    cfg = SlamConfig()
    cfg.run.max_frames, cfg.run.odometry, cfg.run.progress = 40, "gt-noisy", False
    monkeypatch.setattr(slam.demo, "ensure_world",
                        lambda root, frames, seed, quiet=False: synthetic_small)
    monkeypatch.setattr(slam.demo, "SlamConfig", lambda: cfg)
    figures: dict[str, object] = {}
    for name in ("plot_trajectories", "plot_timing"):
        real = getattr(plots, name)
        monkeypatch.setattr(plots, name, lambda *a, _real=real, _name=name, **k:
                            figures.setdefault(_name, _real(*a, **k)))
    summary = slam.demo.run_demo(tmp_path / "demo", frames=40, seed=3)
    assert summary["command"] == "demo"
    assert summary["demo"]["frames"] == 40 and summary["demo"]["seed"] == 3
    missing = sorted(keys_to_check(summary) - documented(DOCS.read_text()))
    assert not missing, missing
    ax = figures["plot_trajectories"].axes[0]
    assert ax.get_title().startswith("synthetic revisit town (40 frames, seed 3)")
    assert "kitti_00" not in ax.get_title()
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("x [m]", "z [m]")
    realtime = [ln for ln in figures["plot_timing"].axes[0].lines if ln.get_gid() == "realtime"]
    assert len(realtime) == 1 and realtime[0].get_ydata()[0] == pytest.approx(100.0)


def test_demo_quiet_prints_nothing_and_still_writes(synthetic_small, tmp_path, monkeypatch):
    import slam.demo

    cfg = SlamConfig()
    cfg.run.max_frames, cfg.run.odometry = 30, "gt-noisy"
    monkeypatch.setattr(slam.demo, "ensure_world",
                        lambda root, frames, seed, quiet=False: synthetic_small)
    monkeypatch.setattr(slam.demo, "SlamConfig", lambda: cfg)
    out = tmp_path / "demo"
    res = CliRunner().invoke(app, ["demo", "--out", str(out), "--quiet"])
    assert res.exit_code == 0, res.output
    assert res.output == ""
    assert json.loads((out / "summary.json").read_text())["n_frames"] == 30
    res = CliRunner().invoke(app, ["demo", "--out", str(out), "--overwrite"])
    assert res.exit_code == 0 and "ATE corrected" in res.output


def test_drift_summary_on_a_path_of_exactly_100_m():
    """KITTI segments need more than 100 m of path: at 100.0 m there is none, and the run's
    outputs used to stop on the ValueError before summary.json was written."""
    from types import SimpleNamespace

    from odometry.geometry import se3_exp
    from slam.outputs import drift_summary

    poses = [np.eye(4)]
    for k in range(100):  # 50 x 1 m along x, then 50 x 1 m along z: 100.0 m
        poses.append(poses[-1] @ se3_exp([0, 0, 0, 1.0, 0, 0] if k < 50 else [0, 0, 0, 0, 0, 1.0]))
    gt = np.stack(poses)
    out = drift_summary(SimpleNamespace(gt_poses=gt, odometry_poses=gt, corrected_poses=gt))
    assert out["ate_odometry_m"] == pytest.approx(0.0, abs=1e-9)
    assert "t_rel_odometry_percent" not in out
