"""False-loop layers: the drift model's leg covariance against iSAM2 marginals and a Monte
Carlo of biased odometry, pairwise consistency and the GNC re-check on graphs with known wrong
loops (the SE(3) helpers: tests/test_geometry.py)."""

from __future__ import annotations

import numpy as np
import pytest

from odometry.geometry import adjoint, se3_exp, se3_inverse, se3_log
from slam.backend.drift import DriftModel, OdometryChain
from slam.backend.graph import PoseGraph
from slam.backend.graph_types import GraphConfig
from slam.backend.outliers import ConsistencySet, OutlierConfig, chi2_bound, cycle_error
from slam.backend.simulation import compose_steps

NO_DRIFT = DriftModel(rot_per_m_deg=0, trans_per_m=0, rot_per_frame_deg=0, trans_per_frame_m=0)

ODO_COV = np.diag([1e-3**2] * 3 + [0.02**2] * 3)
LOOP_COV = np.diag([0.005**2] * 3 + [0.05**2] * 3)
ODO_SIG = np.array([1e-3] * 3 + [0.02] * 3)
LOOP_SIG = np.array([0.005] * 3 + [0.05] * 3)


def circle_steps(n, radius=40.0):
    """Steps of a planar circle in the camera's x-z plane (yaw about y), 1 m apart."""
    dth = 1.0 / radius
    step = se3_exp([0, dth, 0, 0, 0, 1.0])
    return np.repeat(step[None], n, axis=0)


def test_chain_covariance_equals_isam2_relative_marginal():
    """Chain-only graph, drift model off: prefix-sum relative covariance == iSAM2 joint
    marginal, propagated."""
    steps = circle_steps(120)
    chain = OdometryChain(NO_DRIFT, capacity=4)  # also exercises growth
    graph = PoseGraph(GraphConfig(odometry_floor_rot_deg_per_m=0, odometry_floor_trans_per_m=0,
                                  outliers=OutlierConfig(pcm=False)))
    graph.add_odometry(0, np.eye(4), ODO_COV)
    chain.append(None, None)
    for k, s in enumerate(steps, start=1):
        graph.add_odometry(k, s, ODO_COV)
        chain.append(s, ODO_COV)
    graph.update(force=True)
    est = graph.estimate()
    for i, j in [(3, 40), (10, 110), (90, 20)]:
        T_rel, cov = chain.relative(np.array([i]), np.array([j]))
        jm = graph._isam.jointMarginalCovariance([i, j])
        T_ij = est.atPose3(i).between(est.atPose3(j)).matrix()
        J = -adjoint(se3_inverse(T_ij))
        rel = (J @ jm.at(i, i) @ J.T + J @ jm.at(i, j) + jm.at(i, j).T @ J.T + jm.at(j, j))
        np.testing.assert_allclose(T_rel[0], T_ij, atol=1e-6)
        np.testing.assert_allclose(cov[0], rel, rtol=2e-3, atol=1e-9)


def test_drift_model_covariance_matches_a_monte_carlo_of_biased_legs():
    """Odometry whose only error is a bias drawn from the model: the empirical covariance of
    the leg error equals the chain's prediction (d^2 growth of the lateral error included)."""
    model = DriftModel(rot_per_m_deg=0.03, trans_per_m=0.04, rot_per_frame_deg=0.005,
                       trans_per_frame_m=0.005)
    steps = circle_steps(150, radius=60.0)
    chain = OdometryChain(model)
    chain.append(None, None)
    for s in steps:
        chain.append(s, np.zeros((6, 6)))
    i, j = 20, 140
    T_ij, cov = chain.relative(np.array([i]), np.array([j]))
    rng = np.random.default_rng(0)
    sig_m = np.sqrt(np.diag(model.per_metre()))
    sig_f = np.sqrt(np.diag(model.per_frame()))
    b = rng.normal(size=(4000, 6)) * sig_m + rng.normal(size=(4000, 6)) * sig_f  # 1 m steps
    kick = se3_exp(b)
    leg = np.repeat(np.eye(4)[None], len(b), axis=0)
    for s in steps[i:j]:
        leg = leg @ s @ kick
    emp = np.cov(se3_log(se3_inverse(T_ij[0]) @ leg).T)
    np.testing.assert_allclose(np.sqrt(np.diag(emp)), np.sqrt(np.diag(cov[0])), rtol=0.06)
    # the white-noise-only chain would predict nothing here: all of this is the bias
    assert np.sqrt(cov[0][3:, 3:].diagonal()).max() > 0.04 * 120


def make_loop(gt, q, m, rng, wrong_offset=None):
    Z = np.linalg.inv(gt[m]) @ gt[q] @ se3_exp(rng.normal(size=6) * LOOP_SIG)
    if wrong_offset is not None:
        Z = Z @ se3_exp([0, 0, 0, wrong_offset, 0, 0])
    return Z


def test_cycle_error_separates_true_and_wrong_pairs():
    rng = np.random.default_rng(1)
    steps = circle_steps(300, radius=50.0)  # circumference 314 m: frames ~0 and ~314 meet
    gt = compose_steps(steps)
    chain = OdometryChain()
    chain.append(None, None)
    for s in steps:
        chain.append(s @ se3_exp(rng.normal(size=6) * ODO_SIG), ODO_COV)
    bound = chi2_bound(0.999)
    Za = make_loop(gt, 250, 10, rng)
    good = make_loop(gt, 260, 20, rng)
    bad = make_loop(gt, 260, 20, rng, wrong_offset=8.0)
    for Zb, expect_ok in [(good, True), (bad, False)]:
        O1, S1 = chain.relative(np.array([10]), np.array([20]))
        O2, S2 = chain.relative(np.array([260]), np.array([250]))
        d2 = cycle_error(Za, LOOP_COV, O1, S1, Zb[None], LOOP_COV[None], O2, S2)[0][0]
        assert (d2 <= bound) == expect_ok, d2


def test_consistency_set_keeps_supported_group_and_drops_wrong():
    """Six true loops of one revisit + one wrong loop among them + one isolated wrong."""
    rng = np.random.default_rng(2)
    steps = circle_steps(700, radius=50.0)
    gt = compose_steps(steps)
    chain = OdometryChain()
    chain.append(None, None)
    for s in steps:
        chain.append(s @ se3_exp(rng.normal(size=6) * ODO_SIG), ODO_COV)
    cs = ConsistencySet(OutlierConfig(pcm_min_support=2))
    true_ids = []
    for k, (q, m) in enumerate([(320, 6), (325, 11), (330, 16), (335, 21), (340, 26), (345, 31)]):
        cs.add(k, q, m, make_loop(gt, q, m, rng), LOOP_COV, chain)
        true_ids.append(k)
        if k == 2:  # a wrong loop inside the group: right place, translation off by 6 m
            cs.add(100, 331, 17, make_loop(gt, 331, 17, rng, wrong_offset=6.0), LOOP_COV, chain)
    cs.add(101, 650, 400, make_loop(gt, 330, 16, rng), LOOP_COV, chain)  # isolated, far
    keep = {k for k in cs.ids if cs.supported(k)}
    assert keep == set(true_ids)
    assert 100 in cs.excluded() and 101 not in keep
    cs.remove(100)
    assert 100 not in cs.ids and all(100 not in v for v in cs.inconsistent.values())


def gnc_scene(with_wrong: bool) -> tuple[PoseGraph, np.ndarray]:
    """A 330 m circle closed by four true loops (+ one wrong loop), no online defence."""
    rng = np.random.default_rng(3)
    steps = circle_steps(330, radius=50.0)
    gt = compose_steps(steps)
    cfg = GraphConfig(loop_kernel="none", outliers=OutlierConfig(gate=False, pcm=False))
    graph = PoseGraph(cfg)
    graph.add_odometry(0, np.eye(4), ODO_COV)
    for k, s in enumerate(steps, start=1):
        graph.add_odometry(k, s @ se3_exp(rng.normal(size=6) * ODO_SIG), ODO_COV)
        if k in (315, 320, 325, 330):
            graph.add_loop(k, k - 314, make_loop(gt, k, k - 314, rng), LOOP_COV)
        if k == 200 and with_wrong:
            wrong = make_loop(gt, 330, 16, np.random.default_rng(4))
            graph.add_loop(200, 50, wrong, LOOP_COV)
        graph.update()
    return graph, gt


def test_gnc_recheck_removes_a_wrong_loop_admitted_without_defence():
    graph, _ = gnc_scene(with_wrong=True)
    clean, _ = gnc_scene(with_wrong=False)
    wrong_id = next(r.loop_id for r in graph.loops() if r.query_index == 200)
    assert graph.loops()[wrong_id].status == "accepted"
    err_before = np.abs(graph.poses()[:, :3, 3] - clean.poses()[:, :3, 3]).max()
    removed = graph.recheck_gnc()
    assert removed == [wrong_id]
    rec = graph.loops()[wrong_id]
    assert rec.status == "rejected" and rec.reason.startswith("GNC")
    assert all(r.status == "accepted" for r in graph.loops() if r.loop_id != wrong_id)
    assert clean.recheck_gnc() == []
    best, _ = clean.optimize()
    best = np.stack([best.atPose3(i).matrix() for i in clean.indices])
    err_after = np.abs(graph.poses()[:, :3, 3] - best[:, :3, 3]).max()
    assert err_before > 5.0 and err_after < 0.02, (err_before, err_after)


def test_gnc_recheck_sees_a_loop_still_queued():
    """A wrong loop added after the last update waits in the loop batch; the re-check
    flushes it first (it used to check the graph without it, and the loop went in after)."""
    graph, _ = gnc_scene(with_wrong=False)
    wrong = make_loop(compose_steps(circle_steps(330, radius=50.0)), 330, 16,
                      np.random.default_rng(4))
    graph.add_loop(200, 50, wrong, LOOP_COV)  # no update(): queued
    wrong_id = next(r.loop_id for r in graph.loops() if r.query_index == 200)
    assert graph.recheck_gnc() == [wrong_id]
    assert graph.loops()[wrong_id].status == "rejected"


@pytest.mark.parametrize("bad", [np.full((6, 6), np.nan), -np.eye(6), np.eye(5)])
def test_bad_loop_covariance_is_rejected_with_a_clear_error(bad):
    graph = PoseGraph()
    graph.add_odometry(0, np.eye(4), ODO_COV)
    graph.add_odometry(1, se3_exp([0, 0, 0, 0, 0, 1.0]), ODO_COV)
    with pytest.raises(ValueError, match="loop 1->0"):
        graph.add_loop(1, 0, np.eye(4), bad)


def test_replay_odometry_keeps_the_loops_and_checks_its_input():
    """A real VO's poses replace the simulated steps exactly; a wrong length or a NaN pose
    is refused with the reason."""
    from slam.backend.simulation import SimConfig, replay_odometry, simulate

    rng = np.random.default_rng(3)
    gt = compose_steps(se3_exp(rng.normal(scale=[0.01] * 3 + [0.5] * 3, size=(30, 6))))
    sim = simulate(gt, np.zeros((31, 31), np.uint8), SimConfig())
    vo = compose_steps(se3_exp(rng.normal(scale=[0.01] * 3 + [0.5] * 3, size=(30, 6))))
    cov = np.eye(6) * 1e-4
    again = replay_odometry(sim, vo, cov)
    assert np.allclose(again.dead_reckoning, vo) and again.loops is sim.loops
    assert np.array_equal(again.odo_covariance, cov) and again.gt is sim.gt
    with pytest.raises(ValueError, match="do not match"):
        replay_odometry(sim, vo[:-1], cov)
    vo[4, 0, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        replay_odometry(sim, vo, cov)
