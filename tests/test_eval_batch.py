"""`fildslam eval-batch`: one table of many estimate / GT pairs, equal to direct metric calls."""

from __future__ import annotations

import csv
import json

import numpy as np
from typer.testing import CliRunner

from slam.cli import app
from slam.metrics import ate, kitti_segment_errors, rpe
from slam.trajectory import write_kitti_poses, write_tum_poses

runner = CliRunner()


def _drive(n: int, seed: int) -> np.ndarray:
    """A planar drive of n poses, 1 m apart, gently turning (about n metres long)."""
    rng = np.random.default_rng(seed)
    yaw = np.cumsum(rng.normal(0.0, 0.02, n))
    poses = np.tile(np.eye(4), (n, 1, 1))
    pos = np.zeros(3)
    for i in range(n):
        c, s = np.cos(yaw[i]), np.sin(yaw[i])
        poses[i, :3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]  # KITTI camera: y down
        poses[i, :3, 3] = pos
        pos = pos + poses[i, :3, :3] @ np.array([0.0, 0.0, 1.0])
    return poses


def _drifted(gt: np.ndarray, seed: int, sigma: float) -> np.ndarray:
    """gt with accumulated per-step translation noise (a random walk of the positions)."""
    rng = np.random.default_rng(seed)
    est = gt.copy()
    drift = np.cumsum(rng.normal(0.0, sigma, (len(gt), 3)), axis=0)
    est[:, :3, 3] += drift
    return est


def test_eval_batch_matches_direct_metric_calls(tmp_path):
    gt_a, gt_b = _drive(400, 1), _drive(250, 2)
    est = {"a1": (_drifted(gt_a, 3, 0.02), "a"), "a2": (_drifted(gt_a, 4, 0.05), "a"),
           "b1": (_drifted(gt_b, 5, 0.03), "b")}
    write_kitti_poses(tmp_path / "gt_a.txt", gt_a)
    write_tum_poses(tmp_path / "gt_b.txt", np.arange(len(gt_b)) * 0.1, gt_b)
    for name, (poses, which) in est.items():
        if which == "a":
            write_kitti_poses(tmp_path / f"{name}.txt", poses)
        else:
            write_tum_poses(tmp_path / f"{name}.txt", np.arange(len(poses)) * 0.1, poses)
    pairs = tmp_path / "pairs.csv"
    pairs.write_text("name,estimate,ground_truth\n" + "".join(
        f"{n},{n}.txt,gt_{w}.txt\n" for n, (_, w) in est.items())
        + "broken,a1.txt,gt_b.txt\n")  # 400 poses against 250 without usable times
    res = runner.invoke(app, ["eval-batch", "--pairs", str(pairs), "--csv",
                              str(tmp_path / "t.csv"), "--json", str(tmp_path / "t.json")])
    assert res.exit_code == 1, res.output  # one failed pair: the tables, and a failing exit
    rows = {r["name"]: r for r in json.loads((tmp_path / "t.json").read_text())["rows"]}
    with (tmp_path / "t.csv").open(newline="") as fh:
        table = {r["name"]: r for r in csv.DictReader(fh)}
    assert set(rows) == set(table) == {"a1", "a2", "b1", "broken"}
    for name, (poses, which) in est.items():
        gt = gt_a if which == "a" else gt_b
        row = rows[name]
        assert row["status"] == "ok" and row["num_poses"] == len(gt)
        assert np.isclose(row["ate_rmse_m"], ate(poses, gt, align="se3").rmse, rtol=1e-9)
        assert np.isclose(row["ate_sim3_rmse_m"], ate(poses, gt, align="sim3").rmse, rtol=1e-9)
        assert np.isclose(row["rpe_trans_1frame_m_rmse"],
                          rpe(poses, gt, delta=1, delta_unit="frames", kind="trans").rmse)
        assert np.isclose(row["rpe_rot_100m_deg_rmse"],
                          rpe(poses, gt, delta=100.0, delta_unit="meters", kind="rot").rmse)
        k = kitti_segment_errors(poses, gt)
        assert np.isclose(row["kitti_t_rel_percent"], k.t_rel_percent)
        assert row["kitti_segments"] == k.num_segments
        # KITTI text keeps 9 significant digits; the CSV repeats the JSON values exactly
        assert float(table[name]["ate_rmse_m"]) == row["ate_rmse_m"]
    assert rows["a2"]["ate_rmse_m"] > rows["a1"]["ate_rmse_m"]
    assert rows["broken"]["status"] == "failed" and "400 poses" in rows["broken"]["error"]
    assert "failed" in res.output and "a2" in res.output


def test_eval_batch_one_ground_truth_for_many_estimates(tmp_path):
    gt = _drive(150, 7)
    write_kitti_poses(tmp_path / "gt.txt", gt)
    files = []
    for i, sigma in enumerate((0.01, 0.1)):
        files.append(tmp_path / f"e{i}.txt")
        write_kitti_poses(files[-1], _drifted(gt, i, sigma))
    res = runner.invoke(app, ["eval-batch", *map(str, files), "--gt", str(tmp_path / "gt.txt"),
                              "--align", "sim3", "--json", str(tmp_path / "t.json")])
    assert res.exit_code == 0, res.output
    rows = json.loads((tmp_path / "t.json").read_text())["rows"]
    assert [r["align"] for r in rows] == ["sim3", "sim3"]
    est0 = _drifted(gt, 0, 0.01)
    assert np.isclose(rows[0]["ate_rmse_m"], ate(est0, gt, align="sim3").rmse, rtol=1e-9)
    assert rows[0]["kitti_t_rel_percent"] is not None  # 150 m: the 100 m segments exist
    res = runner.invoke(app, ["eval-batch", *map(str, files), "--gt", str(files[0]),
                              "--gt", str(files[1]), "--gt", str(tmp_path / "gt.txt")])
    assert res.exit_code == 2 and "2 estimates but 3 --gt" in res.output
    res = runner.invoke(app, ["eval-batch"])
    assert res.exit_code == 2 and "nothing to evaluate" in res.output
    # `--gt A B` reads B as an estimate; it used to be scored against A (ATE 0, exit 0)
    gt = str(tmp_path / "gt.txt")
    res = runner.invoke(app, ["eval-batch", str(files[0]), "--gt", gt, gt])
    assert res.exit_code == 2 and "as an estimate and as --gt" in res.output
    res = runner.invoke(app, ["eval-batch", str(files[0]), "--gt", gt, "--csv", str(tmp_path)])
    assert res.exit_code == 2 and str(tmp_path) in res.output and "Traceback" not in res.output
    pairs = tmp_path / "pairs.csv"
    pairs.write_text(f"estimate,ground_truth\n{files[0]},\n")
    res = runner.invoke(app, ["eval-batch", "--pairs", str(pairs)])
    assert res.exit_code == 2 and "pairs.csv:2" in res.output


def test_eval_pairs_a_kitti_reference_with_a_tum_estimate_by_the_reference_times(tmp_path):
    """A TUM estimate of every other frame against a KITTI ground truth: only the times of
    the KITTI file pair them (`--ref-times`, e.g. KITTI's times.txt)."""
    gt = _drive(120, 3)
    stamps = 0.5 + 0.1 * np.arange(len(gt))
    write_kitti_poses(tmp_path / "gt.txt", gt)
    (tmp_path / "times.txt").write_text("".join(f"{t:.6f}\n" for t in stamps))
    keep = np.arange(0, len(gt), 2)
    est = _drifted(gt, 4, 0.02)
    write_tum_poses(tmp_path / "est.tum", stamps[keep], est[keep])
    res = runner.invoke(app, ["eval", str(tmp_path / "gt.txt"), str(tmp_path / "est.tum")])
    assert res.exit_code == 2 and "--ref-times" in res.output
    res = runner.invoke(app, ["eval", str(tmp_path / "gt.txt"), str(tmp_path / "est.tum"),
                              "--ref-times", str(tmp_path / "times.txt"), "--json",
                              str(tmp_path / "r.json")])
    assert res.exit_code == 0, res.output
    out = json.loads((tmp_path / "r.json").read_text())
    assert out["num_poses"] == keep.size
    assert np.isclose(out["ate_rmse_m"], ate(est[keep], gt[keep], align="se3").rmse, rtol=1e-9)
