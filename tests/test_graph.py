"""PoseGraph: online iSAM2 bookkeeping, loop removal, export, and the g2o benchmark graphs
solved through the graph API to the cost of GTSAM's batch Levenberg-Marquardt."""

from __future__ import annotations

import json

import gtsam
import numpy as np
import pytest
from conftest import shared_path

from odometry.geometry import se3_exp
from slam.backend.graph import PoseGraph
from slam.backend.graph_io import load_g2o
from slam.backend.graph_types import GraphConfig, robust_model
from slam.backend.outliers import OutlierConfig
from slam.backend.simulation import compose_steps
from slam.loop_table import LOOP_CSV_COLUMNS, read_loops_csv
from slam.trajectory import read_kitti_poses, read_tum_poses

ODO_COV = np.diag([1e-3**2] * 3 + [0.02**2] * 3)
LOOP_COV = np.diag([0.005**2] * 3 + [0.05**2] * 3)
ODO_SIG = np.sqrt(np.diag(ODO_COV))


def circle(n=330, radius=50.0, seed=0):
    """Ground truth on a circle (yaw about camera y) and noisy, slightly yaw-biased steps."""
    steps = np.repeat(se3_exp([0, 1.0 / radius, 0, 0, 0, 1.0])[None], n, axis=0)
    gt = compose_steps(steps)
    rng = np.random.default_rng(seed)
    bias = np.array([0, 5e-5, 0, 0, 0, 0])
    noisy = np.stack([s @ se3_exp(rng.normal(size=6) * ODO_SIG + bias) for s in steps])
    return gt, noisy


def true_loop(gt, q, m):
    return np.linalg.inv(gt[m]) @ gt[q]


def build(gt, steps, loops=(), config=None):
    graph = PoseGraph(config)
    graph.add_odometry(0, np.eye(4), ODO_COV)
    decisions = {}
    for k, s in enumerate(steps, start=1):
        graph.add_odometry(k, s, ODO_COV)
        for q, m in loops:
            if q == k:
                decisions[(q, m)] = graph.add_loop(q, m, true_loop(gt, q, m), LOOP_COV)
        graph.update()
    return graph, decisions


def pos_err(poses, gt):
    return np.linalg.norm(poses[:, :3, 3] - gt[:, :3, 3], axis=1).max()


def rmse(poses, gt):
    return float(np.sqrt(np.mean(np.sum((poses[:, :3, 3] - gt[:, :3, 3]) ** 2, axis=1))))


def batch_poses(graph):
    values, _ = graph.optimize()
    return np.stack([values.atPose3(i).matrix() for i in graph.indices])


def test_odometry_only_graph_reproduces_dead_reckoning_and_adds_factors_once():
    gt, steps = circle(120)
    graph, _ = build(gt, steps)
    np.testing.assert_allclose(graph.poses(), compose_steps(steps), atol=1e-6)
    isam_factors = graph._isam.getFactorsUnsafe()
    assert isam_factors.size() == 1 + len(steps)  # prior + one between factor per step
    assert graph.indices == list(range(121))


def test_true_loops_are_accepted_and_remove_the_drift():
    gt, steps = circle()
    loops = [(k, k - 314) for k in range(315, 331, 3)]
    graph, decisions = build(gt, steps, loops)
    drift = pos_err(compose_steps(steps), gt)
    assert drift > 3.0
    poses = graph.poses()  # flushes the loop batch still queued at the last frame
    assert all(r.status == "accepted" and r.factor_index is not None for r in graph.loops())
    assert rmse(poses, gt) < rmse(compose_steps(steps), gt) / 2.5
    assert np.linalg.norm(poses[-1, :3, 3] - gt[-1, :3, 3]) < 0.3  # the loop closed
    assert pos_err(poses, batch_poses(graph)) < 0.1  # online iSAM2 ~ batch optimum
    assert decisions[loops[0]].status == "pending"  # waits for PCM support, then joins
    assert decisions[loops[-1]].accepted


def test_edges_are_the_inserted_odometry_and_accepted_loops():
    """What a saved map keeps of the graph: every odometry step with the covariance its
    factor carries (reported + per-metre floor) and every accepted loop as given."""
    from slam.backend.graph_types import odometry_covariance

    gt, steps = circle(n=40)
    loops = [(k, k - 30) for k in range(31, 40, 3)]
    graph, _ = build(gt, steps, loops)
    edges = graph.edges()
    odo = [e for e in edges if e.kind == "odometry"]
    assert [(e.i, e.j) for e in odo] == [(k, k + 1) for k in range(40)]
    for e, step in zip(odo, steps, strict=True):
        np.testing.assert_allclose(e.T_ij, step, atol=1e-12)
        np.testing.assert_allclose(e.covariance, odometry_covariance(ODO_COV, step,
                                                                     graph.config), rtol=1e-9)
    accepted = {(r.match_index, r.query_index): r for r in graph.loops()
                if r.status == "accepted"}
    loop_edges = {(e.i, e.j): e for e in edges if e.kind == "loop"}
    assert loop_edges.keys() == accepted.keys() and accepted
    for key, e in loop_edges.items():
        np.testing.assert_allclose(e.T_ij, accepted[key].T_match_query, atol=1e-12)
        np.testing.assert_allclose(e.covariance, LOOP_COV, rtol=1e-9)


def test_a_loop_carries_the_floor_per_metre_of_its_separation():
    """loop_floor_*: the loop factor (and the defence) gets the reported covariance plus
    white sigmas of slope x the frames' separation; the saved edges carry the same; a
    cross-session loop too; the default (0) leaves the reported covariance bit for bit."""
    from slam.backend.sessions import SessionGraph

    gt, steps = circle()
    loops = [(k, k - 310) for k in range(315, 331, 3)]  # 4-5 m apart on the circle
    cfg = GraphConfig(loop_floor_rot_deg_per_m=0.004, loop_floor_trans_per_m=0.002)
    graph, _ = build(gt, steps, loops, cfg)
    plain, _ = build(gt, steps, loops)
    edges = {(e.i, e.j): e for e in graph.edges() if e.kind == "loop"}
    assert len(edges) == len(loops)
    for rec, ref in zip(graph.loops(), plain.loops(), strict=True):
        d = np.linalg.norm(true_loop(gt, rec.query_index, rec.match_index)[:3, 3])
        assert 4.0 < d < 6.0
        floor = np.diag([np.radians(0.004 * d) ** 2] * 3 + [(0.002 * d) ** 2] * 3)
        np.testing.assert_allclose(rec.covariance, LOOP_COV + floor, rtol=1e-12)
        np.testing.assert_allclose(edges[(rec.match_index, rec.query_index)].covariance,
                                   LOOP_COV + floor, rtol=1e-9)
        assert np.array_equal(ref.covariance, LOOP_COV)
    session = SessionGraph(gt[:20], cfg)
    session.add_odometry(20, gt[0], ODO_COV)
    session.add_loop(20, 3, np.linalg.inv(gt[3]) @ gt[0], LOOP_COV)
    d = np.linalg.norm(gt[3, :3, 3] - gt[0, :3, 3])
    floor = np.diag([np.radians(0.004 * d) ** 2] * 3 + [(0.002 * d) ** 2] * 3)
    np.testing.assert_allclose(session.cross_loops()[0].covariance, LOOP_COV + floor,
                               rtol=1e-12)


def test_gate_against_the_corrected_map_catches_what_pairwise_tests_cannot_see():
    """Three laps: lap 2 closes on lap 1, lap 3 on lap 2. A pair of mutually consistent loops
    from lap 3 straight to lap 1, 6 m off, has only 300 m odometry legs to every other loop,
    beyond the legs PCM tests here (200 m), so PCM cannot judge it; through the two inserted
    loop groups the corrected map puts the two frames metres apart, so the gate holds it. The
    true version of the pair goes in."""
    gt, steps = circle(n=660)
    loops = [(k, k - 314) for k in range(315, 331)] + [(k, k - 314) for k in range(629, 645)]
    graph, _ = build(gt, steps, loops, GraphConfig(outliers=OutlierConfig(pcm_max_leg_m=200)))
    graph.update(force=True)
    off = se3_exp([0, 0, 0, 6.0, 0, 0])
    wrong = [graph.add_loop(q, q - 628, true_loop(gt, q, q - 628) @ off, LOOP_COV)
             for q in (650, 652)]
    assert [d.status for d in wrong] == ["pending", "pending"], [d.reason for d in wrong]
    assert wrong[1].reason.startswith("gate:") and "through 2 inserted loops" in wrong[1].reason
    right = [graph.add_loop(q, q - 628, true_loop(gt, q, q - 628), LOOP_COV) for q in (655, 657)]
    assert right[1].accepted
    graph.update(force=True)
    assert all(graph.loops()[d.loop_id].status != "accepted" for d in wrong)


def test_single_loop_waits_and_is_accepted_once_corroborated():
    gt, steps = circle()
    graph = PoseGraph()
    graph.add_odometry(0, np.eye(4), ODO_COV)
    for k, s in enumerate(steps, start=1):
        graph.add_odometry(k, s, ODO_COV)
    first = graph.add_loop(320, 6, true_loop(gt, 320, 6), LOOP_COV)
    assert first.status == "pending" and not first.accepted
    second = graph.add_loop(324, 10, true_loop(gt, 324, 10), LOOP_COV)
    assert second.accepted and graph.loops()[first.loop_id].status == "accepted"


def test_update_that_inserts_loops_leaves_a_converged_estimate():
    """Right after the update that inserts a loop batch (48 m of drift over the circle's
    330 frames), the online estimate is the batch Levenberg-Marquardt optimum."""
    rng = np.random.default_rng(7)
    steps = np.repeat(se3_exp([0, 1.0 / 50, 0, 0, 0, 1.0])[None], 330, axis=0)
    gt = compose_steps(steps)
    noisy = np.stack([s @ se3_exp(rng.normal(size=6) * ODO_SIG + [0, 3.5e-3, 0, 0, 0, 0])
                      for s in steps])
    graph = PoseGraph()
    graph.add_odometry(0, np.eye(4), ODO_COV)
    for k, s in enumerate(noisy, start=1):
        graph.add_odometry(k, s, ODO_COV)
        if k >= 315:
            graph.add_loop(k, k - 314, true_loop(gt, k, k - 314), LOOP_COV)
        before = len(graph.converge_iterations)
        graph.update()
        if len(graph.converge_iterations) > before:
            break
    assert pos_err(compose_steps(noisy)[: k + 1], gt[: k + 1]) > 40.0
    online = np.stack([graph._isam.calculateEstimate().atPose3(i).matrix() for i in graph.indices])
    assert pos_err(online, batch_poses(graph)) < 0.02
    assert np.linalg.norm(online[-1, :3, 3] - gt[k, :3, 3]) < 0.5


def test_remove_loop_takes_the_factor_out_of_isam2():
    gt, steps = circle()
    loops = [(k, k - 314) for k in range(315, 331, 3)]
    graph, _ = build(gt, steps, loops, GraphConfig(outliers=OutlierConfig(pcm=False)))
    assert all(r.status == "accepted" for r in graph.loops())
    with_loops = graph.poses()
    for rec in graph.loops():
        slot = rec.factor_index
        graph.remove_loop(rec.loop_id)
        assert rec.status == "rejected" and rec.factor_index is None
    graph.iterate(10)
    assert graph._isam.getFactorsUnsafe().exists(slot) is False
    assert pos_err(graph.poses(), compose_steps(steps)) < 0.05  # back to dead reckoning
    assert np.linalg.norm(with_loops[-1, :3, 3] - gt[-1, :3, 3]) < 0.3


@pytest.mark.parametrize("kind", ["cauchy", "huber", "geman-mcclure", "dcs"])
def test_every_robust_kernel_corrects_the_loop(kind):
    gt, steps = circle()
    loops = [(k, k - 314) for k in range(315, 331, 3)]
    cfg = GraphConfig(loop_kernel=kind)
    graph, _ = build(gt, steps, loops, cfg)
    model = robust_model(kind, 3.0, gtsam.noiseModel.Gaussian.Covariance(LOOP_COV))
    assert isinstance(model, gtsam.noiseModel.Robust)
    poses = graph.poses()
    assert np.linalg.norm(poses[-1, :3, 3] - gt[-1, :3, 3]) < 0.3
    assert rmse(poses, gt) < rmse(compose_steps(steps), gt) / 2.5


def test_exports_g2o_poses_and_loop_list(tmp_path):
    gt, steps = circle()
    loops = [(k, k - 314) for k in range(315, 331, 3)]
    graph, _ = build(gt, steps, loops)
    g2o = graph.write_g2o(tmp_path / "graph.g2o")
    read, values = gtsam.readG2o(str(g2o), True)
    n_loops = sum(r.status == "accepted" for r in graph.loops())
    assert values.size() == len(gt)
    assert sum(1 for k in range(read.size()) if read.at(k).keys()[1] != read.at(k).keys()[0] + 1) \
        == n_loops
    np.testing.assert_allclose(values.atPose3(200).matrix(), graph.poses()[200], atol=1e-3)
    kitti = read_kitti_poses(graph.write_poses(tmp_path / "p.txt"))
    _, tum = read_tum_poses(graph.write_poses(tmp_path / "p_tum.txt", fmt="tum"))
    np.testing.assert_allclose(kitti, graph.poses(), atol=1e-9)
    np.testing.assert_allclose(tum, graph.poses(), atol=1e-9)
    rows = json.loads(graph.write_loops(tmp_path / "loops.json").read_text())
    assert [r["graph_status"] for r in rows] == [r.status for r in graph.loops()]
    assert [r["graph_accepted"] for r in rows] == [r.status == "accepted" for r in graph.loops()]
    csv_text = graph.write_loops(tmp_path / "loops.csv").read_text().splitlines()
    assert tuple(csv_text[0].split(",")) == LOOP_CSV_COLUMNS
    read = read_loops_csv(tmp_path / "loops.csv")
    assert len(read) == len(rows) == len(graph.loops())
    for row, rec in zip(read, graph.loops(), strict=True):
        assert (row.query, row.match, row.graph_status) == (rec.query_index, rec.match_index,
                                                            rec.status)
        np.testing.assert_allclose(row.T_match_query, rec.T_match_query, atol=1e-8)
        np.testing.assert_allclose(row.sigmas, np.sqrt(np.diag(rec.covariance)), rtol=1e-8)


def test_bad_input_names_the_problem():
    graph = PoseGraph()
    graph.add_odometry(0, np.eye(4), ODO_COV)
    bad_pose = np.eye(4)
    bad_pose[0, 3] = np.nan
    with pytest.raises(ValueError, match="frame 1"):
        graph.add_odometry(1, bad_pose, ODO_COV)
    with pytest.raises(ValueError, match="not a rotation"):
        graph.add_odometry(1, np.diag([2.0, 1, 1, 1]), ODO_COV)
    with pytest.raises(ValueError, match="already in the graph"):
        graph.add_odometry(0, np.eye(4), ODO_COV)
    with pytest.raises(ValueError, match="frame 7 is not in the graph"):
        graph.add_loop(7, 0, np.eye(4), LOOP_COV)
    with pytest.raises(FileNotFoundError, match="nope.g2o"):
        load_g2o("nope.g2o", True)


def reference_lm_cost(path, is3D):
    """GTSAM batch LM from gtsam.readG2o (+ the same prior as PoseGraph on pose 0)."""
    graph, values = gtsam.readG2o(str(path), is3D)
    cfg = GraphConfig()
    if is3D:
        sig = [cfg.prior_rot_sigma] * 3 + [cfg.prior_trans_sigma] * 3
        graph.add(gtsam.PriorFactorPose3(0, values.atPose3(0),
                                         gtsam.noiseModel.Diagonal.Sigmas(np.array(sig))))
    else:
        sig = [cfg.prior_trans_sigma] * 2 + [cfg.prior_rot_sigma]
        graph.add(gtsam.PriorFactorPose2(0, values.atPose2(0),
                                         gtsam.noiseModel.Diagonal.Sigmas(np.array(sig))))
    result = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
    return graph.error(result)


@pytest.mark.parametrize(
    ("name", "is3D", "online"),
    [("parking-garage.g2o", True, False), ("sphere2500.g2o", True, False),
     ("kitti_00.g2o", False, False)],
)
def test_g2o_benchmark_graphs_reach_the_batch_lm_cost(name, is3D, online):
    path = shared_path("pose_graphs", name)
    graph = load_g2o(path, is3D, online=online)
    _, cost = graph.optimize()
    ref = reference_lm_cost(path, is3D)
    assert cost == pytest.approx(ref, rel=1e-3)
    if online:  # the incremental iSAM2 estimate itself is already at that cost
        assert graph.error() == pytest.approx(ref, rel=1e-3)


@pytest.mark.parametrize("override_min_sigma_m, accepted", [(None, False), (0.0, True)])
def test_a_group_does_not_carry_a_loop_that_short_odometry_contradicts(override_min_sigma_m,
                                                                       accepted):
    """Loops between frames 3 apart, as a slow revisit or a detector with a short window
    gives. One of them is 1.2 deg off: consistent with its partners under the two loops'
    covariances (PCM), but its gate over 3 m of odometry fails. Over so short a path the
    failure is no drift beyond the model, so the group's support does not override it (the
    default); with the override allowed at any length (0 m), the group carries it in."""
    gt, steps = circle(n=60)
    cfg = GraphConfig()
    if override_min_sigma_m is not None:
        cfg.outliers.gate_override_min_sigma_m = override_min_sigma_m
    graph = PoseGraph(cfg)
    graph.add_odometry(0, np.eye(4), ODO_COV)
    bad_cov = np.diag([np.radians(0.15) ** 2] * 3 + [0.05**2] * 3)
    bad = None
    for k, s in enumerate(steps, start=1):
        graph.add_odometry(k, s, ODO_COV)
        if k in (20, 24, 28, 32, 36):
            graph.add_loop(k, k - 3, true_loop(gt, k, k - 3), LOOP_COV)
        if k == 38:
            bad = graph.add_loop(38, 35, true_loop(gt, 38, 35)
                                 @ se3_exp([0, np.radians(1.2), 0, 0, 0, 0]), bad_cov)
        graph.update()
    final = graph.loops()[bad.loop_id]
    assert (final.status == "accepted") == accepted, (final.status, final.reason)
    if accepted:  # PCM found it consistent, and the override carried it past the gate
        assert final.reason.startswith("group of"), final.reason
    else:
        assert final.reason.startswith("gate:") and "by odometry alone" in final.reason
    assert sum(r.status == "accepted" for r in graph.loops()) >= 5


def test_the_defence_floor_keeps_over_confident_true_loops_and_not_a_wrong_one():
    """outliers.loop_floor_*: true loops whose reported sigmas are 5x too small (noise
    5 cm / 0.3 deg, reported 1 cm / 0.06 deg) fail PCM against each other without the floor
    and pass with it; a loop 1 m off still does not get in; the factors keep the reported
    covariance."""
    gt, steps = circle()
    rng = np.random.default_rng(3)
    true_sig = np.sqrt(np.diag(LOOP_COV))
    pairs = [(k, k - 314) for k in range(315, 331, 2)]
    measured = {(q, m): true_loop(gt, q, m) @ se3_exp(rng.normal(size=6) * true_sig)
                for q, m in pairs}
    wrong = (322, 8)  # the right frames (between two true loops), its pose 1 m off
    measured[wrong] = true_loop(gt, *wrong) @ se3_exp([0, 0, 0, 1.0, 0, 0])
    reported = LOOP_COV / 25.0

    def run(floor):
        cfg = GraphConfig(outliers=OutlierConfig(loop_floor_rot_deg=floor[0],
                                                 loop_floor_trans_m=floor[1]))
        graph = PoseGraph(cfg)
        graph.add_odometry(0, np.eye(4), ODO_COV)
        for k, s in enumerate(steps, start=1):
            graph.add_odometry(k, s, ODO_COV)
            for (q, m), Z in measured.items():
                if q == k:
                    graph.add_loop(q, m, Z, reported)
            graph.update()
        graph.poses()
        return {(r.query_index, r.match_index): r for r in graph.loops()}

    plain, floored = run((0.0, 0.0)), run((0.3, 0.05))
    kept = {name: sum(recs[p].status == "accepted" for p in pairs)
            for name, recs in (("plain", plain), ("floored", floored))}
    assert kept["plain"] < 0.8 * len(pairs) and kept["floored"] == len(pairs), kept
    assert floored[wrong].status != "accepted"
    assert all(np.array_equal(r.covariance, reported) for r in floored.values())
