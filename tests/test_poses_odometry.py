"""Your own odometry's trajectory as the odometry source (`--odometry-poses`): the steps are
the file's, gaps are bridged without losing the file's trajectory, and the back end corrects
its drift against the ground truth."""

from __future__ import annotations

import json

import numpy as np
import pytest

from slam.backend.simulation import OdometrySimConfig, compose_steps, simulate_odometry
from slam.config import SlamConfig
from slam.datasets.base import DatasetError
from slam.datasets.factory import load_sequence
from slam.odometry_sources import PosesOdometryConfig, PosesSource
from slam.run import run_sequence
from slam.trajectory import read_kitti_poses, write_kitti_poses, write_tum_poses


@pytest.fixture(scope="module")
def world(synthetic_tiny):
    return synthetic_tiny


@pytest.fixture(scope="module")
def drifted(world, tmp_path_factory):
    """A VO-like trajectory of the world: its ground truth with 3 % scale error and a 0.05
    deg/frame heading bias (slam.backend.simulation), in KITTI format."""
    seq = load_sequence("kitti", world, sequence="00")
    cfg = OdometrySimConfig(seed=5, scale_error=0.03, heading_bias_deg=0.05)
    steps, _ = simulate_odometry(seq.gt_poses, cfg, np.random.default_rng(5))
    path = tmp_path_factory.mktemp("vo") / "vo.txt"
    write_kitti_poses(path, compose_steps(steps))
    return seq, read_kitti_poses(path), path


def _chain(source: PosesSource, seq) -> np.ndarray:
    poses, T = [], np.eye(4)
    for i in range(len(seq)):
        step = source.step(seq[i])
        T = T @ step.T_prev_curr
        poses.append(T)
    return np.stack(poses)


def _relative(poses: np.ndarray, a: int, b: int) -> np.ndarray:
    return np.linalg.inv(poses[a]) @ poses[b]


def test_steps_reproduce_the_file_and_bridge_gaps(drifted, tmp_path):
    seq, vo, _ = drifted
    chain = _chain(PosesSource(seq, PosesOdometryConfig(path=drifted[2])), seq)
    assert np.allclose(chain, vo, atol=1e-9)
    # a file starting at frame 3 and ending 10 frames early: frames 0-3 and the last 10 are
    # guessed, the rest keep the file's relative motion
    path = tmp_path / "short.txt"
    write_kitti_poses(path, vo[3:-10])
    src = PosesSource(seq, PosesOdometryConfig(path=path, first_frame=3))
    steps = [src.step(seq[i]) for i in range(len(seq))]
    n = len(seq)
    assert [s.ok for s in steps[:5]] == [False, False, False, False, True]
    assert "first pose at frame 3" in steps[3].reason
    assert not any(s.ok for s in steps[n - 10:]) and all(s.ok for s in steps[4:n - 10])
    assert f"no pose for frame {n - 10}" in steps[n - 10].reason and str(path) in steps[-1].reason
    assert steps[-1].covariance[3, 3] == pytest.approx(1.0)  # missing_trans_sigma_m
    chain = compose_steps(np.stack([s.T_prev_curr for s in steps[1:]]))
    assert np.allclose(_relative(chain, 3, n - 11), _relative(vo, 3, n - 11), atol=1e-6)
    # the guessed tail goes on at the last step's motion
    assert np.allclose(_relative(chain, n - 2, n - 1), _relative(vo, n - 12, n - 11), atol=1e-6)


def test_tum_rows_are_taken_by_timestamp(drifted, tmp_path, caplog):
    seq, vo, _ = drifted
    stamps = np.asarray(seq.timestamps) + 0.004  # another clock, within max_time_offset_s
    keep = np.r_[0:60, 64:len(seq)]  # frames 60-63 have no row: a gap inside the file
    path = tmp_path / "vo_tum.txt"
    write_tum_poses(path, stamps[keep], vo[keep])
    with caplog.at_level("WARNING", logger="slam.odometry_sources"):
        src = PosesSource(seq, PosesOdometryConfig(path=path))
        steps = [src.step(seq[i]) for i in range(len(seq))]
    assert [i for i, s in enumerate(steps) if not s.ok] == [60, 61, 62, 63]
    warned = [r.getMessage() for r in caplog.records]
    assert len(warned) == 1 and f"4 of {len(seq)} frames have no pose" in warned[0]
    chain = compose_steps(np.stack([s.T_prev_curr for s in steps[1:]]))
    # across the gap the chain rejoins the file's trajectory
    for a, b in ((10, 59), (59, 64), (64, 100)):
        assert np.allclose(_relative(chain, a, b), _relative(vo, a, b), atol=1e-6), (a, b)


def test_bad_pose_files_are_refused_by_name(world, drifted, tmp_path):
    seq = drifted[0]
    with pytest.raises(ValueError, match="needs a pose file"):
        PosesSource(seq, PosesOdometryConfig())
    with pytest.raises(DatasetError, match="not found") as err:
        PosesSource(seq, PosesOdometryConfig(path=tmp_path / "none.txt"))
    assert "none.txt" in str(err.value)
    bad = tmp_path / "bad.txt"
    bad.write_text("1 2 3\n")
    with pytest.raises(DatasetError, match="bad.txt"):
        PosesSource(seq, PosesOdometryConfig(path=bad))
    far = tmp_path / "far.txt"
    write_tum_poses(far, np.array([1e6, 1e6 + 1]), np.stack([np.eye(4)] * 2))
    with pytest.raises(DatasetError, match=r"no pose for any.*1000000.000-1000001.000 s.*one clock"):
        PosesSource(seq, PosesOdometryConfig(path=far))
    with pytest.raises(ValueError, match="asks for another"):
        run_sequence("kitti", world, tmp_path / "out", odometry="stereo", odometry_poses=far)
    assert not (tmp_path / "out").exists()  # refused before any output


@pytest.mark.slow
def test_the_pipeline_corrects_a_given_trajectory(world, drifted, tmp_path):
    """`fildslam run ... --odometry-poses FILE`: the odometry written is the file's, and the
    loops the detector finds on the images pull the drifted file back toward the truth."""
    _, vo, path = drifted
    cfg = SlamConfig.model_validate({"run": {"progress": False}, "detector": {"psi_s": 15.0}})
    summary = run_sequence("kitti", world, tmp_path / "run", config=cfg, odometry_poses=path)
    written = read_kitti_poses(tmp_path / "run" / "poses_odometry.txt")
    assert np.allclose(written, vo, atol=1e-6)
    saved = json.loads((tmp_path / "run" / "summary.json").read_text())
    print(f"given trajectory: ATE {summary['ate_odometry_m']:.3f} -> "
          f"{summary['ate_corrected_m']:.3f} m, {summary['n_loops_accepted']} loops")
    assert saved["config"]["run"]["odometry"] == "poses"
    assert saved["inputs"]["odometry_poses"] == str(path.resolve())
    assert summary["n_loops_accepted"] >= 5
    assert summary["ate_corrected_m"] < 0.5 * summary["ate_odometry_m"]


def test_cli_odometry_poses_option(world, tmp_path):
    """`--odometry-poses` reaches the source: a missing file is named; it cannot be combined
    with another odometry; `dump-config` shows its section."""
    from typer.testing import CliRunner

    from slam.cli import app

    runner = CliRunner()
    res = runner.invoke(app, ["run", "kitti", str(world), "--out", str(tmp_path / "a"),
                              "--odometry-poses", str(tmp_path / "mine.txt"), "-q"])
    assert res.exit_code != 0 and "mine.txt" in res.output and "not found" in res.output
    res = runner.invoke(app, ["run", "kitti", str(world), "--out", str(tmp_path / "b"),
                              "--odometry", "lidar", "--odometry-poses",
                              str(tmp_path / "mine.txt"), "-q"])
    assert res.exit_code != 0 and "asks for another" in res.output
    res = runner.invoke(app, ["dump-config"])
    assert res.exit_code == 0 and "poses_odometry:" in res.output and "first_frame: 0" in res.output
