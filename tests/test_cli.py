"""The `fildslam` CLI: config round trip, eval figures on real trajectories, clear errors."""

from __future__ import annotations

import json

import yaml
from conftest import shared_path
from typer.testing import CliRunner

from loopclosure.config import DetectorConfig
from slam.cli import app
from slam.config import SlamConfig

runner = CliRunner()


def test_dump_config_round_trips(tmp_path):
    res = runner.invoke(app, ["dump-config"])
    assert res.exit_code == 0, res.output
    path = tmp_path / "cfg.yaml"
    path.write_text(res.output)
    assert SlamConfig.from_yaml(path) == SlamConfig()
    data = yaml.safe_load(res.output)
    assert data["detector"]["psi_s"] == 40.0
    assert data["detector"]["n_neighbours"] == 5
    # the detector alone (`fildslam loops --config`) reads the same file's detector section
    assert DetectorConfig.from_yaml(path) == SlamConfig().detector


def test_bad_config_names_file_and_field(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("run:\n  odometry: sonar\n")
    res = runner.invoke(app, ["run", "kitti", str(tmp_path), "--out", str(tmp_path / "o"),
                              "--config", str(path)])
    assert res.exit_code == 2
    assert "bad.yaml" in res.output and "odometry" in res.output


def test_missing_dataset_is_a_clear_error(tmp_path):
    res = runner.invoke(app, ["run", "kitti", str(tmp_path / "nowhere"), "--out",
                              str(tmp_path / "o")])
    assert res.exit_code == 2
    assert "nowhere" in res.output


def test_eval_orbslam2_kitti00(tmp_path):
    root = shared_path("kitti00_trajectories")
    out = tmp_path / "eval.json"
    res = runner.invoke(app, ["eval", str(root / "KITTI_00_ORB.txt"),
                              str(root / "KITTI_00_gt.txt"), "--json", str(out)])
    assert res.exit_code == 0, res.output
    result = json.loads(out.read_text())
    assert abs(result["ate"]["se3"]["rmse"] - 1.30) <= 0.01
    assert abs(result["kitti"]["t_rel_percent"] - 0.70) <= 0.02
    assert "ate" in res.output.lower()
