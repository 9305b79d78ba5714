"""End to end on the synthetic world in KITTI layout: the whole pipeline corrects drift.

Ground truth: the world's exact poses and loop labels (loops/00.npy).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from slam.backend.graph import PoseGraph
from slam.config import SlamConfig
from slam.datasets.factory import load_sequence
from slam.odometry_sources import make_odometry_source
from slam.pipeline import Pipeline
from slam.run import run_sequence

OUTPUT_FILES = ["poses_odometry.txt", "poses_corrected.txt", "poses_odometry_tum.txt",
                "poses_corrected_tum.txt", "loops.csv", "graph.g2o", "summary.json",
                "trajectory.png", "ate_along_path.png", "timing.png", "pr_curve.png",
                "similarity.png"]


@pytest.fixture(scope="module")
def full_run(synthetic_kitti, tmp_path_factory):
    """kitti_correction.py (stereo VO + FILD++ + loop pose + iSAM2) over the synthetic world."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
    import kitti_correction

    out = tmp_path_factory.mktemp("kitti_correction")
    summary = kitti_correction.main([str(synthetic_kitti), "--sequence", "00", "--out", str(out)])
    return out, summary


def test_full_pipeline_corrects_drift(full_run):
    """Loops cut the ATE to <= 0.08 m and to <= 35 % of the odometry's. The ratio bound was 25 %
    with the VO before its window BA (0.40 m -> 0.069 m on this world); the window BA
    improves the odometry (0.21 m) while the corrected ATE stays where it was (0.068 m),
    so the absolute bound now carries the requirement and the ratio bound moved with the
    odometry, not with the correction."""
    _out, summary = full_run
    print(f"ATE odometry {summary['ate_odometry_m']:.3f} m -> corrected "
          f"{summary['ate_corrected_m']:.3f} m")
    assert summary["n_loops_accepted"] >= 5
    assert summary["ate_corrected_m"] <= 0.08
    assert summary["ate_corrected_m"] <= 0.35 * summary["ate_odometry_m"]
    assert summary["recall_at_100_precision"] >= 0.9


def test_back_end_reaches_the_loop_pose_oracle(full_run, synthetic_kitti):
    """The corrected ATE is within 10 % of the floor of this run's loops: batch LM over the
    written graph with every loop measurement replaced by the ground-truth relative pose. What
    is left above that floor is odometry error no loop observes, not the back end's."""
    from slam.backend.graph_io import exact_loop_oracle
    from slam.metrics import ate
    from slam.trajectory import read_kitti_poses

    out, summary = full_run
    gt = read_kitti_poses(synthetic_kitti / "poses" / "00.txt")
    corrected = read_kitti_poses(out / "poses_corrected.txt")
    oracle = ate(exact_loop_oracle(out / "graph.g2o", gt), gt).rmse
    print(f"corrected {ate(corrected, gt).rmse:.4f} m, exact-loop oracle {oracle:.4f} m")
    assert ate(corrected, gt).rmse == pytest.approx(summary["ate_corrected_m"], rel=1e-6)
    assert ate(corrected, gt).rmse <= 1.10 * oracle


@pytest.mark.slow
def test_back_end_keeps_issue_9s_demo_ratio_on_the_odometry_it_was_set_with(synthetic_kitti,
                                                                             tmp_path):
    """Issue 9's demo bound (corrected ATE <= 20.7 % of the odometry's) was set with the VO
    before its window BA. On that odometry (window BA off) the back end still meets it; the
    default VO drifts less, so its ratio is held by the exact-loop floor test above."""
    config = SlamConfig.model_validate({"stereo_vo": {"local_ba": {"enabled": False}}})
    summary = run_sequence("kitti", synthetic_kitti, tmp_path / "run", config=config,
                           sequence="00", progress=False)
    ratio = summary["ate_corrected_m"] / summary["ate_odometry_m"]
    print(f"window BA off: ATE {summary['ate_odometry_m']:.3f} -> "
          f"{summary['ate_corrected_m']:.3f} m ({100 * ratio:.1f} %)")
    assert summary["ate_odometry_m"] >= 0.3  # the drift class the bound was set with
    assert ratio <= 0.207


@pytest.mark.slow
def test_revisits_from_another_lane_on_a_test_town(synthetic_shifted, tmp_path):
    """Test town seed 2 with its revisit driven 3.5 m to the left (declared before its first
    run; the back end's select towns of that kind chose nothing here but the floor's
    absence): at the default the detector keeps precision 1.0 with the co-visible truth, the
    graph keeps no loop off by more than 5 cm or 0.5 deg and uses loops from the other lane,
    and the corrected ATE is at most 35 % of the odometry's (the plain test town's bound)."""
    from slam.loop_table import read_loops_csv

    summary = run_sequence("kitti", synthetic_shifted, tmp_path / "run", sequence="00",
                           progress=False)
    print(f"lane-apart revisits: ATE {summary['ate_odometry_m']:.4f} -> "
          f"{summary['ate_corrected_m']:.4f} m, {summary['n_loops_accepted']} loops, detector "
          f"precision {summary['covisible_truth']['precision']:.3f}, recall "
          f"{summary['recall']:.3f}")
    assert summary["covisible_truth"]["precision"] == 1.0
    assert summary["accepted_loop_max_pose_err_m"] <= 0.05
    assert summary["accepted_loop_max_pose_err_deg"] <= 0.5
    accepted = [r for r in read_loops_csv(tmp_path / "run" / "loops.csv") if r.graph_accepted]
    assert sum(r.gt_distance_m > 3.0 for r in accepted) >= 5  # a lane apart
    assert summary["ate_corrected_m"] <= 0.35 * summary["ate_odometry_m"]


def test_no_false_loop_survives(full_run):
    """Every loop kept joins the same place (GT poses) with a metric pose close to the truth.

    The GT labels (6 m, 40 deg) are stricter than "same place": a kept loop outside them
    must still be a real revisit (<= 10 m, <= 60 deg apart) whose pose is right, so it
    cannot bend the map.
    """
    _out, summary = full_run
    assert summary["accepted_loop_max_gt_distance_m"] <= 10.0
    assert summary["accepted_loop_max_gt_angle_deg"] <= 60.0
    assert summary["accepted_loop_max_pose_err_m"] <= 0.3
    assert summary["accepted_loop_max_pose_err_deg"] <= 2.0
    # unlabelled real revisits are few among the loops the graph used or found redundant
    # (`wants_loop` skips the pose of a loop next to an accepted one, so the accepted count
    # alone shrinks by design)
    from slam.loop_table import read_loops_csv

    used = [r for r in read_loops_csv(_out / "loops.csv")
            if r.graph_accepted or r.graph_status == "skipped"]
    assert sum(r.gt_loop is False for r in used) <= 0.1 * len(used)


def test_run_writes_every_output(full_run):
    out, _summary = full_run
    for name in OUTPUT_FILES:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    saved = json.loads((out / "summary.json").read_text())
    for key in ("ate_odometry_m", "ate_corrected_m", "n_loops_accepted", "n_loops_rejected",
                "timing_ms", "config"):
        assert key in saved
    for stage in ("odometry", "detector", "loop_pose", "graph", "total"):
        assert saved["timing_ms"][stage]["mean"] >= 0
    corrected = np.loadtxt(out / "poses_corrected.txt")
    assert corrected.shape == (saved["n_frames"], 12)


def test_gt_noisy_odometry_is_deterministic_and_drifts(synthetic_kitti):
    """Back-end study mode: gt-noisy odometry drifts, identically for the same seed."""
    seq = load_sequence("kitti", synthetic_kitti, sequence="00")
    cfg = SlamConfig()
    runs = []
    for _ in range(2):
        src = make_odometry_source("gt-noisy", seq, cfg.gt_noise)
        pipe = Pipeline(seq, src, detector=None, graph=PoseGraph(cfg.graph), max_frames=200)
        runs.append(pipe.run())
    np.testing.assert_array_equal(runs[0].odometry_poses, runs[1].odometry_poses)
    gt = seq.gt_poses[:200]
    end_err = np.linalg.norm(runs[0].odometry_poses[-1, :3, 3] - gt[-1, :3, 3])
    assert end_err > 0.01  # noise was applied
    np.testing.assert_allclose(runs[0].corrected_poses, runs[0].odometry_poses, atol=1e-6)


def test_run_sequence_odometry_only(synthetic_kitti, tmp_path):
    cfg = SlamConfig()
    cfg.run.detect_loops = False
    summary = run_sequence("kitti", synthetic_kitti, tmp_path, config=cfg, odometry="gt-noisy",
                           max_frames=120)
    assert summary["n_frames"] == 120
    assert summary["n_loops_accepted"] == 0
    assert summary["ate_corrected_m"] == pytest.approx(summary["ate_odometry_m"], rel=1e-6)


def test_run_sequence_lidar_odometry(synthetic_kitti, tmp_path):
    """`fildslam run ... --odometry lidar`: kiss-icp through the pipeline, camera-frame poses in
    the standard files, close to the ground truth from frame 0."""
    cfg = SlamConfig()
    cfg.run.detect_loops = False
    summary = run_sequence("kitti", synthetic_kitti, tmp_path, config=cfg, odometry="lidar",
                           max_frames=100)
    assert summary["n_frames"] == 100
    est = np.loadtxt(tmp_path / "poses_odometry.txt").reshape(-1, 3, 4)
    gt = load_sequence("kitti", synthetic_kitti, sequence="00").gt_poses[:100]
    path = np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum()
    err = np.linalg.norm(est[:, :, 3] - (np.linalg.inv(gt[0]) @ gt)[:, :3, 3], axis=1)
    assert path > 50 and err.max() <= 0.01 * path, (path, err.max())
    assert summary["ate_odometry_m"] <= 0.01 * path


def _tiny_world_run(world, overlap: bool):
    """Stereo VO + detector (psi 15 s: the world's loop truth uses a 15 s gap) + loop pose +
    graph over `synthetic_tiny`."""
    from loopclosure.detector import LoopDetector

    cfg = SlamConfig()
    cfg.detector.psi_s = 15.0
    seq = load_sequence("kitti", world, sequence="00")
    pipe = Pipeline(seq, make_odometry_source("stereo", seq, cfg.stereo_vo),
                    LoopDetector(cfg.detector, fps=seq.fps), PoseGraph(cfg.graph),
                    loop_pose_config=cfg.loop_pose, overlap=overlap)
    return cfg, pipe.run()


@pytest.fixture(scope="module")
def tiny_sequential_run(synthetic_tiny):
    return _tiny_world_run(synthetic_tiny, overlap=False)


def test_overlapped_pipeline_gives_the_sequential_result(synthetic_tiny, tiny_sequential_run):
    """Front half in a worker thread or inline: the same loops and, to 1e-9, the same poses
    (each half keeps its order, and every random step is seeded per call)."""
    _cfg, seq_run = tiny_sequential_run
    _cfg, par_run = _tiny_world_run(synthetic_tiny, overlap=True)
    assert len(seq_run.accepted_loops) >= 3
    assert [(lp.query_index, lp.match_index, lp.accepted, lp.reason) for lp in seq_run.loops] \
        == [(lp.query_index, lp.match_index, lp.accepted, lp.reason) for lp in par_run.loops]
    np.testing.assert_allclose(par_run.corrected_poses, seq_run.corrected_poses, atol=1e-9)
    np.testing.assert_allclose(par_run.odometry_poses, seq_run.odometry_poses, atol=1e-12)


def test_embedding_example_gives_the_pipeline_result(synthetic_tiny, tiny_sequential_run):
    """examples/embed.py (the README's detector -> loop pose -> graph loop, by hand) gives the
    Pipeline's trajectory on a stereo-only world: the library pieces compose as documented."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
    import embed

    cfg, result = tiny_sequential_run
    odometry, corrected, n_loops = embed.correct(synthetic_tiny, detector_config=cfg.detector)
    assert n_loops == len(result.accepted_loops) >= 3
    np.testing.assert_allclose(odometry, result.odometry_poses, atol=1e-9)
    np.testing.assert_allclose(corrected, result.corrected_poses, atol=1e-9)


class _BrokenOdometry:
    kind = "broken"

    def __init__(self, fail_at: int):
        self.fail_at = fail_at

    def step(self, frame):
        from odometry.types import OdometryStep

        if frame.index == self.fail_at:
            raise ValueError(f"frame {frame.index}: corrupt image")
        T = np.eye(4)
        T[2, 3] = 1.0 if frame.index else 0.0
        return OdometryStep(index=frame.index, T_prev_curr=T, covariance=np.eye(6) * 1e-4)


def test_an_error_in_the_worker_thread_reaches_the_caller(synthetic_tiny):
    seq = load_sequence("kitti", synthetic_tiny, sequence="00")
    pipe = Pipeline(seq, _BrokenOdometry(fail_at=5), None, PoseGraph(), overlap=True,
                    max_frames=20)
    with pytest.raises(ValueError, match="frame 5: corrupt image"):
        pipe.run()
    ok = Pipeline(seq, _BrokenOdometry(fail_at=-1), None, PoseGraph(), overlap=True,
                  max_frames=20).run()
    np.testing.assert_allclose(ok.odometry_poses[-1][2, 3], 19.0)


def test_an_error_in_the_back_stage_ends_the_overlapped_run():
    """The back stage (graph, callbacks) raising while the front workers run used to leave
    the detect worker waiting on a queue the clean-up had emptied: run() hung for ever."""
    import threading
    import time
    from types import SimpleNamespace as NS

    class Seq:
        name, calibration, gt_poses = "stub", None, None

        def __len__(self):
            return 50

        def __getitem__(self, i):
            return NS(index=i, timestamp=float(i), left=np.zeros((4, 4), np.uint8), right=None,
                      lidar=None)

    class Odo:
        def step(self, frame):
            return NS(ok=True, T_prev_curr=np.eye(4), covariance=np.eye(6) * 1e-4, reason="",
                      rig_offset_px=None)

    class Det:
        extractor = NS(extract_global=lambda img: None)

        def process_global(self, g, img, key, global_ms=0.0):
            time.sleep(0.2)  # a slow local pass: the workers are busy when the back fails

    class Graph:
        def add_odometry(self, i, T, cov):
            if i == 3:
                raise RuntimeError("graph failed at frame 3")

        def update(self):
            pass

    outcome = []

    def go():
        try:
            Pipeline(Seq(), Odo(), Det(), Graph(), overlap=True).run()
        except RuntimeError as exc:
            outcome.append(str(exc))

    t = threading.Thread(target=go, daemon=True)
    t.start()
    t.join(30)
    assert not t.is_alive(), "run() hung after the back stage raised"
    assert outcome == ["graph failed at frame 3"]

    class SlowGraph(Graph):  # the graph's own work is timed as `graph`, not `loop_pose`
        def add_odometry(self, i, T, cov):
            time.sleep(0.02)

        def poses(self):
            return np.repeat(np.eye(4)[None], 5, axis=0)

        def loops(self):
            return []

    res = Pipeline(Seq(), Odo(), None, SlowGraph(), overlap=False, max_frames=5).run()
    assert np.all(res.timings_ms["graph"] >= 19.0), res.timings_ms["graph"]
    assert np.all(res.timings_ms["loop_pose"] == 0.0)


@pytest.mark.parametrize("use_rig_offset", [True, False])
def test_pipeline_loop_poses_use_the_vo_rig_offset_on_kitti_01(use_rig_offset):
    """The KITTI 01 snippet with a 0.3 s non-search window, so frames 3 apart close loops:
    the pipeline hands each loop pose the stereo VO's running rig-offset estimate. Without
    it (`loop_pose.use_rig_offset` False) the accepted loops' translations are 7-21 % long
    (median 14 %); with it the median stretch is what the offset estimate has not yet
    converged to (3.7 %)."""
    from conftest import shared_path

    from loopclosure.detector import LoopDetector
    from odometry.geometry import se3_inverse

    cfg = SlamConfig()
    cfg.detector.psi_s = 0.3
    cfg.loop_pose.use_rig_offset = use_rig_offset
    seq = load_sequence("kitti", shared_path("kitti_stereo_snippets", "seq2"))
    odo = make_odometry_source("stereo", seq, cfg.stereo_vo)
    pipe = Pipeline(seq, odo, LoopDetector(cfg.detector, fps=seq.fps), PoseGraph(cfg.graph),
                    loop_pose_config=cfg.loop_pose, overlap=False)
    result = pipe.run()
    gt = seq.gt_poses
    stretch = [np.linalg.norm(lp.T_match_query[:3, 3])
               / np.linalg.norm((se3_inverse(gt[lp.match_index]) @ gt[lp.query_index])[:3, 3])
               for lp in result.accepted_loops]
    assert len(stretch) >= 5
    if use_rig_offset:
        assert abs(np.median(stretch) - 1) < 0.08, np.round(stretch, 3)
    else:
        assert np.median(stretch) > 1.1, np.round(stretch, 3)
