"""Back end under a real VO's drift, on real KITTI ground truth and real loop labels.

Odometry: KITTI 00 ground truth with a 1.5 % scale error and a 0.01 deg/frame heading bias
(about 50 m of dead-reckoning ATE), its covariance reporting only the white noise; one loop
per labelled query frame (groundTruthKITTI00.mat), plus 30 % wrong loops of each kind.
Targets (issue 9): no wrong loop kept, >= 95 % of the true loops kept, ATE within 10 % of the
oracle (only the true loops, Gaussian, batch LM), and an estimate converged after update().
Split: KITTI 00 with seed 0 is where the back end was developed (select); the burst case runs
on KITTI 05 with seed 1 and the hardest drift of the sweep (test).
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import shared_path

from slam.backend.graph_types import GraphConfig
from slam.backend.outliers import OutlierConfig
from slam.backend.simulation import (
    LoopSimConfig,
    OdometrySimConfig,
    SimConfig,
    kitti_ground_truth,
    replay_odometry,
    simulate,
)
from slam.backend.study import oracle_poses, run_online
from slam.metrics import ate
from slam.trajectory import read_kitti_poses

ORB_SLAM2_ATE_M = 1.30
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def data_dir():
    return shared_path("kitti00_trajectories", "KITTI_00_gt.txt").parents[1]


@pytest.fixture(scope="module")
def kitti00(data_dir):
    return kitti_ground_truth("00", data_dir)


def run_case(gt, matrix, fraction=0.0, kind="random", seed=0, loop_cov_scale=1.0, **odometry):
    sim = simulate(gt, matrix, SimConfig(
        odometry=OdometrySimConfig(seed=seed, **odometry),
        loops=LoopSimConfig(seed=seed, wrong_fraction=fraction, wrong_kind=kind,
                            reported_cov_scale=loop_cov_scale)))
    result = run_online(sim, GraphConfig())
    return sim, result, ate(result.poses, gt).rmse, ate(oracle_poses(sim), gt).rmse


def assert_targets(result, ate_m, oracle_m):
    s = result.summary()
    assert s["kept_wrong"] == 0, s
    assert s["kept_true"] >= 0.95 * s["loops_true"], s
    assert ate_m <= 1.10 * oracle_m, (ate_m, oracle_m)


@pytest.fixture(scope="module")
def clean(kitti00):
    return run_case(*kitti00)


def test_orb_slam2_reference_figure(kitti00):
    gt, _ = kitti00
    orb = read_kitti_poses(shared_path("kitti00_trajectories", "KITTI_00_ORB.txt"))
    assert ate(orb, gt).rmse == pytest.approx(ORB_SLAM2_ATE_M, abs=0.01)


def test_48m_drift_without_wrong_loops_is_corrected(kitti00, clean):
    gt, matrix = kitti00
    sim, result, ate_m, oracle_m = clean
    assert ate(sim.dead_reckoning, gt).rmse > 40.0
    assert all(matrix[lp.query, lp.match] for lp in sim.loops)
    assert_targets(result, ate_m, oracle_m)
    assert ate_m < ate(sim.dead_reckoning, gt).rmse / 10


def test_estimate_after_the_run_is_the_batch_optimum(clean):
    _, result, _, _ = clean
    values, _ = result.graph.optimize()
    lm = np.stack([values.atPose3(i).matrix() for i in result.graph.indices])
    assert np.abs(result.poses[:, :3, 3] - lm[:, :3, 3]).max() < 0.10


@pytest.mark.parametrize("kind", ["random", "aliasing"])
def test_48m_drift_with_thirty_percent_wrong_loops(kitti00, kind):
    gt, _ = kitti00
    sim, result, ate_m, oracle_m = run_case(*kitti00, fraction=0.3, kind=kind)
    wrong = [lp for lp in sim.loops if not lp.true]
    assert len(wrong) == pytest.approx(0.3 * len(sim.loops), abs=1)
    err = [np.linalg.norm((np.linalg.inv(gt[lp.match]) @ gt[lp.query]
                           @ np.linalg.inv(lp.T_match_query))[:3, 3]) for lp in wrong]
    assert min(err) >= (50.0 if kind == "random" else 9.5)
    assert_targets(result, ate_m, oracle_m)


def test_bursts_of_consistent_wrong_loops_on_kitti05_hardest_drift(data_dir):
    gt, matrix = kitti_ground_truth("05", data_dir)
    sim, result, ate_m, oracle_m = run_case(
        gt, matrix, fraction=0.3, kind="burst", seed=1, scale_error=0.03,
        heading_bias_deg=0.02, reported_cov_scale=0.1)
    bursts = [lp for lp in sim.loops if lp.kind == "burst"]
    # each burst agrees on one wrong hypothesis, the query segment rigidly moved elsewhere:
    # consecutive claimed query poses keep the true relative motion, metres from the truth
    claimed = [gt[lp.match] @ lp.T_match_query for lp in bursts]
    pairs = [k for k in range(len(bursts) - 1) if bursts[k + 1].query == bursts[k].query + 1]
    motion_err = [np.linalg.norm((np.linalg.inv(claimed[k]) @ claimed[k + 1])[:3, 3]
                                 - (np.linalg.inv(gt[bursts[k].query]) @ gt[bursts[k + 1].query])
                                 [:3, 3]) for k in pairs]
    assert len(pairs) >= 0.9 * len(bursts) and np.median(motion_err) < 0.15
    assert min(np.linalg.norm(c[:3, 3] - gt[lp.query, :3, 3])
               for c, lp in zip(claimed, bursts, strict=True)) > 12.0
    assert_targets(result, ate_m, oracle_m)


def test_true_loops_survive_over_confident_loop_covariances(data_dir):
    """KITTI 05 (seed 1, test), 1.5 % / 0.01 deg per frame drift, every loop's covariance
    reported 4x too small (sigmas 2x, as real loop poses' are), no wrong loop: the targets
    hold with the defence's loop floor (without it PCM kept 377 of the 454 true loops)."""
    gt, matrix = kitti_ground_truth("05", data_dir)
    sim, result, ate_m, oracle_m = run_case(gt, matrix, seed=1, loop_cov_scale=0.25,
                                            scale_error=0.015, heading_bias_deg=0.01)
    assert_targets(result, ate_m, oracle_m)
    plain = GraphConfig(outliers=OutlierConfig(loop_floor_rot_deg=0.0, loop_floor_trans_m=0.0))
    without = run_online(sim, plain).summary()
    print(f"loops 2x over-confident: {result.summary()['kept_true']} of "
          f"{without['loops_true']} true loops kept, {without['kept_true']} without the floor")
    assert without["kept_true"] < 0.9 * without["loops_true"]  # the failure the floor fixes


def test_pcm_alone_rejects_almost_every_wrong_loop(kitti00):
    """First layer on its own: with the gate off, pairwise consistency keeps under 1 % of the
    30 % random wrong loops (two of them can agree with each other by chance where no true
    loop is near; the gate, on by default, then stops them: see the tests above)."""
    gt, matrix = kitti00
    sim = simulate(gt, matrix, SimConfig(loops=LoopSimConfig(wrong_fraction=0.3)))
    result = run_online(sim, GraphConfig(outliers=OutlierConfig(gate=False)))
    s = result.summary()
    assert s["kept_wrong"] <= 0.01 * s["loops_wrong"]
    assert s["kept_true"] >= 0.95 * s["loops_true"]
    assert any(r.reason.startswith("PCM: inconsistent") for r in result.loops)


def test_true_loops_with_failed_poses_do_not_bend_the_map(kitti00):
    """20 % of KITTI 00's true loops measured with a failed metric pose, the two failures
    seen on real KITTI pairs (benchmarks/loop_pose_real.py): translation collapsed to zero,
    or 1 deg and 1 m off. The defence keeps none that is off by more than 1 m (a collapsed
    pose of frames under a metre apart is within it), and the map is the oracle's, which
    has only the well-measured loops."""
    gt, matrix = kitti00
    _sim, result, ate_m, oracle_m = run_case(gt, matrix, 0.2, "pose")
    failed = [r for r, t in zip(result.loops, result.truth, strict=True) if not t]
    assert len(failed) >= 150
    kept_error = [np.linalg.norm(r.T_match_query[:3, 3] - (np.linalg.inv(gt[r.match_index])
                                                           @ gt[r.query_index])[:3, 3])
                  for r in failed if r.status == "accepted"]
    assert max(kept_error, default=0.0) < 1.0, sorted(kept_error)[-5:]
    s = result.summary()
    assert s["kept_true"] >= 0.95 * s["loops_true"], s
    assert ate_m <= 1.02 * oracle_m, (ate_m, oracle_m)


SPTAM_FIRST_FRAME = 1  # S-PTAM's pose 0 is ground-truth frame 1 (docs/RESULTS.md)


def sptam_case(gt, matrix, data_dir, seed, kind="none", loop_cov_scale=1.0):
    """KITTI 00 frames 1-4540 with S-PTAM's odometry (a real stereo SLAM's estimate, no loop
    closed, 3.59 m ATE; docs/RESULTS.md "A real VO's drift"), reported with the simulated
    VO's white noise; loops as in the drift sweep."""
    k = SPTAM_FIRST_FRAME
    gt, matrix = gt[k:], matrix[k:, k:]
    sim = simulate(gt, matrix, SimConfig(
        odometry=OdometrySimConfig(seed=seed),
        loops=LoopSimConfig(seed=seed, wrong_fraction=0.0 if kind == "none" else 0.3,
                            wrong_kind="random" if kind == "none" else kind,
                            reported_cov_scale=loop_cov_scale)))
    sptam = read_kitti_poses(data_dir / "kitti00_trajectories" / "KITTI_00_SPTAM.txt")[:len(gt)]
    sim = replay_odometry(sim, sptam, sim.odo_covariance)
    result = run_online(sim, GraphConfig())
    return sim, result, ate(result.poses, gt).rmse, ate(oracle_poses(sim), gt).rmse, \
        ate(sptam, gt).rmse


def test_sptam_odometry_is_one_frame_behind_the_ground_truth(kitti00, data_dir):
    """S-PTAM's steps match the ground truth's one frame later, 4x better in rotation, and
    its last pose repeats the one before: its pose k is ground-truth frame k + 1."""
    from odometry.geometry import se3_log
    from slam.backend.simulation import relative_steps

    gt, _ = kitti00
    sptam = read_kitti_poses(data_dir / "kitti00_trajectories" / "KITTI_00_SPTAM.txt")
    s, g = se3_log(relative_steps(sptam)), se3_log(relative_steps(gt))

    def rot_error(shift):
        e = s[:len(s) - 1, :3] - g[shift:len(s) - 1 + shift, :3]
        return np.degrees(np.median(np.linalg.norm(e, axis=1)))

    print(f"S-PTAM median step rotation error: {rot_error(0):.3f} deg as stored, "
          f"{rot_error(1):.3f} deg one frame later")
    assert rot_error(1) < rot_error(0) / 3
    assert np.array_equal(sptam[-1], sptam[-2])


def test_true_loops_kept_under_sptam_real_drift(kitti00, data_dir):
    """A real VO's drift (S-PTAM) with honest loop covariances (loop seed 0): every target,
    and the ATE well below S-PTAM's own."""
    _, result, ate_m, oracle_m, sptam_m = sptam_case(*kitti00, data_dir, seed=0)
    print("S-PTAM odometry:", result.summary()["kept_true"], "of", result.summary()["loops_true"],
          f"true loops kept; ATE {sptam_m:.3f} -> {ate_m:.3f} m (oracle {oracle_m:.3f})")
    assert ate_m < sptam_m / 2
    assert_targets(result, ate_m, oracle_m)


def test_no_burst_survives_under_sptam_real_drift(kitti00, data_dir):
    """S-PTAM's drift, 30 % wrong loops in consistent bursts, every loop 2x over-confident
    (loop seed 4): every target."""
    _, result, ate_m, oracle_m, sptam_m = sptam_case(*kitti00, data_dir, seed=4, kind="burst",
                                                       loop_cov_scale=0.25)
    s = result.summary()
    print(f"S-PTAM odometry, bursts: {s['kept_wrong']} of {s['loops_wrong']} wrong loops kept, "
          f"{s['kept_true']} of {s['loops_true']} true; ATE {ate_m:.3f} m")
    assert s["loops_wrong"] > 300
    assert ate_m < sptam_m / 2
    assert_targets(result, ate_m, oracle_m)
