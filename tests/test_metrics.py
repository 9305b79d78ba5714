"""ATE / RPE / KITTI segment errors against known truth, evo and the KITTI devkit definition."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import shared_path
from scipy.spatial.transform import Rotation

from odometry.geometry import se3_inverse
from slam.datasets.base import DatasetError
from slam.evaluate import evaluate_trajectory, format_table
from slam.metrics import (
    ate,
    kitti_segment_errors,
    path_distances,
    rpe,
    umeyama_alignment,
)
from slam.trajectory import read_kitti_poses, write_kitti_poses, write_tum_poses

EVO_RTOL = 1e-6


def se3(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def wavy_path(n: int = 200, seed: int = 0) -> np.ndarray:
    """A smooth 3-D camera path with changing orientation (not planar, not degenerate)."""
    s = np.linspace(0, 4 * np.pi, n)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, 3] = np.stack([20 * np.sin(s), 2 * np.cos(3 * s), 10 * s], axis=1)
    poses[:, :3, :3] = Rotation.from_euler("y", s[:, None]).as_matrix()
    return poses


def straight_line(n: int, step: float = 1.0) -> np.ndarray:
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 2, 3] = np.arange(n) * step
    return poses


# --- Umeyama and ATE on known transforms ---------------------------------------------------


def test_umeyama_recovers_known_sim3():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(3, 100))
    R = Rotation.from_rotvec([0.3, -1.2, 0.5]).as_matrix()
    t = np.array([4.0, -2.0, 7.0])
    dst = 2.5 * R @ src + t[:, None]
    R_est, t_est, s_est = umeyama_alignment(src, dst, with_scale=True)
    np.testing.assert_allclose(R_est, R, atol=1e-12)
    np.testing.assert_allclose(t_est, t, atol=1e-12)
    assert s_est == pytest.approx(2.5, abs=1e-12)
    R_se3, _, s_se3 = umeyama_alignment(src, dst, with_scale=False)
    assert s_se3 == 1.0 and np.linalg.det(R_se3) == pytest.approx(1.0)


def test_umeyama_returns_a_rotation_for_mirrored_points():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(3, 50))
    dst = np.diag([1.0, 1.0, -1.0]) @ src  # a reflection: best proper rotation differs
    R, _, _ = umeyama_alignment(src, dst)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)


def test_umeyama_rejects_bad_input():
    with pytest.raises(ValueError, match="degenerate"):
        umeyama_alignment(np.zeros((3, 10)), np.zeros((3, 10)))
    with pytest.raises(ValueError, match=r"\(3, N\)"):
        umeyama_alignment(np.zeros((2, 10)), np.zeros((2, 10)))


def test_ate_on_transformed_copy():
    gt = wavy_path()
    S = se3(Rotation.from_euler("zyx", [0.4, 0.1, -0.2]).as_matrix(), [5.0, -3.0, 1.0])
    est = gt.copy()
    est[:, :3, 3] = 0.8 * gt[:, :3, 3]
    est = S @ est  # a Sim(3) image of the ground truth
    sim3 = ate(est, gt, align="sim3")
    assert sim3.rmse < 1e-9 and sim3.s == pytest.approx(1 / 0.8, rel=1e-9)
    assert ate(est, gt, align="se3").rmse > 1.0  # the scale error remains
    rigid = S @ gt
    assert ate(rigid, gt, align="se3").rmse < 1e-9
    none = ate(rigid, gt, align="none")
    expected = np.linalg.norm(rigid[:, :3, 3] - gt[:, :3, 3], axis=1)
    np.testing.assert_allclose(none.errors, expected, rtol=1e-12)
    assert none.max == pytest.approx(expected.max())


def test_ate_statistics_of_constant_offset():
    gt = wavy_path()
    est = gt.copy()
    est[:, 0, 3] += 0.5
    res = ate(est, gt, align="none")
    expected = {"rmse": 0.5, "mean": 0.5, "median": 0.5, "std": 0.0, "min": 0.5, "max": 0.5}
    assert res.summary() == pytest.approx(expected, abs=1e-12)


# --- RPE on known drift ----------------------------------------------------------------------


def test_rpe_rotation_drift_per_frame():
    gt = straight_line(50)
    est = gt.copy()
    theta = np.deg2rad(0.5)
    est[:, :3, :3] = Rotation.from_euler("y", np.arange(50)[:, None] * theta).as_matrix()
    rot = rpe(est, gt, delta=1, kind="rot")
    np.testing.assert_allclose(rot.errors, 0.5, rtol=1e-9)
    assert rot.pairs.shape == (49, 2)
    rot5 = rpe(est, gt, delta=5, kind="rot")
    np.testing.assert_allclose(rot5.errors, 2.5, rtol=1e-9)
    np.testing.assert_array_equal(rot5.pairs[:3], [[0, 5], [5, 10], [10, 15]])


def test_rpe_translation_and_metre_pairs():
    gt = straight_line(101)
    est = gt.copy()
    est[:, :3, 3] *= 1.1  # 10 % scale error: each 1 m step is 1.1 m
    trans = rpe(est, gt, delta=1, kind="trans")
    np.testing.assert_allclose(trans.errors, 0.1, rtol=1e-9)
    by_m = rpe(est, gt, delta=10, delta_unit="meters", kind="trans")
    np.testing.assert_array_equal(by_m.pairs[:, 0], np.arange(0, 100, 10))
    np.testing.assert_allclose(by_m.errors, 1.0, rtol=1e-9)
    by_est = rpe(est, gt, delta=11, delta_unit="meters", pairs_from="est")
    np.testing.assert_array_equal(by_est.pairs[:2], [[0, 10], [10, 20]])
    assert rpe(gt, gt, kind="rot").max == 0.0


def test_metric_input_checks():
    gt = wavy_path(20)
    with pytest.raises(ValueError, match="estimate has 10 poses but ground truth has 20"):
        ate(gt[:10], gt)
    with pytest.raises(ValueError, match=r"\(N, 4, 4\)"):
        rpe(gt[:, :3, :], gt[:, :3, :])
    bad = gt.copy()
    bad[7, 1, 3] = np.nan
    with pytest.raises(ValueError, match="pose 7 contains NaN"):
        kitti_segment_errors(bad, gt)
    with pytest.raises(ValueError, match="unknown alignment"):
        ate(gt, gt, align="sim2")
    with pytest.raises(ValueError, match="no pose pair"):
        rpe(gt, gt, delta=1e6, delta_unit="meters")
    with pytest.raises(ValueError, match="integer"):
        rpe(gt, gt, delta=1.5)
    with pytest.raises(ValueError, match="shorter than the shortest"):
        kitti_segment_errors(straight_line(20), straight_line(20))


# --- KITTI segment errors --------------------------------------------------------------------


def test_kitti_errors_of_scale_drift_on_a_line():
    gt = straight_line(600)
    est = gt.copy()
    est[:, :3, 3] *= 1.01
    res = kitti_segment_errors(est, gt, lengths=(100.0, 200.0), step=10)
    # A segment ends at the first frame more than L metres on: L + 1 m; the error is 1 % of it.
    for p, length in zip(res.per_length, (100.0, 200.0), strict=True):
        assert p.t_rel_percent == pytest.approx(0.01 * (length + 1) / length * 100, rel=1e-9)
        assert p.r_rel_deg_per_100m == 0.0
        assert p.count == len(range(0, 600 - int(length) - 1, 10))
    assert res.num_segments == sum(p.count for p in res.per_length)


def devkit_reference(est: np.ndarray, gt: np.ndarray, lengths, step: int = 10):
    """Line-by-line transliteration of calcSequenceErrors() of KITTI's evaluate_odometry.cpp."""
    dist = [0.0]
    for i in range(1, len(gt)):
        dist.append(dist[i - 1] + float(np.linalg.norm(gt[i - 1, :3, 3] - gt[i, :3, 3])))
    t_errs, r_errs = [], []
    for first_frame in range(0, len(gt), step):
        for length in lengths:
            last_frame = -1
            for i in range(first_frame, len(dist)):
                if dist[i] > dist[first_frame] + length:
                    last_frame = i
                    break
            if last_frame == -1:
                continue
            delta_gt = np.linalg.inv(gt[first_frame]) @ gt[last_frame]
            delta_result = np.linalg.inv(est[first_frame]) @ est[last_frame]
            err = np.linalg.inv(delta_result) @ delta_gt
            d = 0.5 * (err[0, 0] + err[1, 1] + err[2, 2] - 1.0)
            r_errs.append(np.arccos(max(min(d, 1.0), -1.0)) / length)
            t_errs.append(np.linalg.norm(err[:3, 3]) / length)
    return np.mean(t_errs) * 100, np.rad2deg(np.mean(r_errs)) * 100, len(t_errs)


@pytest.fixture(scope="module")
def kitti00():
    folder = shared_path("kitti00_trajectories")
    return {
        name: read_kitti_poses(folder / f"KITTI_00_{name}.txt") for name in ("gt", "ORB", "SPTAM")
    }


def test_kitti_errors_match_devkit_transliteration(kitti00):
    gt, est = kitti00["gt"][:1500], kitti00["ORB"][:1500]
    lengths = (100.0, 200.0, 400.0)
    res = kitti_segment_errors(est, gt, lengths=lengths)
    t_ref, r_ref, n_ref = devkit_reference(est, gt, lengths)
    assert res.num_segments == n_ref
    assert res.t_rel_percent == pytest.approx(t_ref, rel=1e-9)
    assert res.r_rel_deg_per_100m == pytest.approx(r_ref, rel=1e-9)


# --- Real KITTI 00 figures and agreement with evo ---------------------------------------------


def test_orb_slam2_reference_figures(kitti00):
    """The figures published with this data: ATE 1.30 m (SE(3)), t_rel 0.70 %."""
    gt, orb = kitti00["gt"], kitti00["ORB"]
    assert len(orb) == len(gt) == 4541
    assert ate(orb, gt, align="se3").rmse == pytest.approx(1.30, abs=0.01)
    k = kitti_segment_errors(orb, gt)
    assert k.t_rel_percent == pytest.approx(0.70, abs=0.02)
    assert k.r_rel_deg_per_100m == pytest.approx(0.25, abs=0.01)  # ORB-SLAM2 paper: 0.25
    assert path_distances(gt)[-1] == pytest.approx(3724.2, abs=0.1)


def evo_paths(est: np.ndarray, gt: np.ndarray):
    trajectory = pytest.importorskip("evo.core.trajectory")
    return trajectory.PosePath3D(poses_se3=list(est)), trajectory.PosePath3D(poses_se3=list(gt))


def evo_stats(metric, ref, est) -> dict[str, float]:
    metric.process_data((ref, est))
    stats = metric.get_all_statistics()
    return {k: stats[k] for k in ("rmse", "mean", "median", "std", "min", "max")}


def assert_close_to_evo(ours: dict[str, float], ref: dict[str, float]):
    for key, value in ref.items():
        assert ours[key] == pytest.approx(value, rel=EVO_RTOL, abs=1e-12), key


@pytest.mark.parametrize("name", ["ORB", "SPTAM"])
@pytest.mark.parametrize("align", ["se3", "sim3"])
def test_ate_matches_evo(kitti00, name, align):
    em = pytest.importorskip("evo.core.metrics")
    est_path, gt_path = evo_paths(kitti00[name], kitti00["gt"])
    r, t, s = est_path.align(gt_path, correct_scale=align == "sim3")
    ref = evo_stats(em.APE(em.PoseRelation.translation_part), gt_path, est_path)
    ours = ate(kitti00[name], kitti00["gt"], align=align)
    assert_close_to_evo(ours.summary(), ref)
    np.testing.assert_allclose(ours.R, r, atol=1e-9)
    np.testing.assert_allclose(ours.t, t, atol=1e-7)
    assert ours.s == pytest.approx(s, rel=1e-9)


@pytest.mark.parametrize("name", ["ORB", "SPTAM"])
@pytest.mark.parametrize(
    ("delta", "unit", "pairs_from"),
    [(1, "frames", "gt"), (100.0, "meters", "gt"), (100.0, "meters", "est")],
)
def test_rpe_matches_evo(kitti00, name, delta, unit, pairs_from):
    em = pytest.importorskip("evo.core.metrics")
    units = pytest.importorskip("evo.core.units")
    evo_unit = units.Unit.frames if unit == "frames" else units.Unit.meters
    for kind, relation in (
        ("trans", em.PoseRelation.translation_part),
        ("rot", em.PoseRelation.rotation_angle_deg),
    ):
        est_path, gt_path = evo_paths(kitti00[name], kitti00["gt"])
        metric = em.RPE(relation, delta, evo_unit, pairs_from_reference=pairs_from == "gt")
        ref = evo_stats(metric, gt_path, est_path)
        ours = rpe(kitti00[name], kitti00["gt"], delta, unit, kind, pairs_from=pairs_from)
        assert ours.pairs[:, 1].tolist() == metric.delta_ids
        assert_close_to_evo(ours.summary(), ref)


# --- evaluate_trajectory / format_table ------------------------------------------------------


def test_evaluate_trajectory_on_kitti00():
    folder = shared_path("kitti00_trajectories")
    res = evaluate_trajectory(folder / "KITTI_00_ORB.txt", folder / "KITTI_00_gt.txt")
    json.dumps(res)  # JSON-serialisable
    assert res["association"] == "index" and res["num_poses"] == 4541
    assert res["ate_rmse_m"] == pytest.approx(1.30, abs=0.01)
    assert res["ate"]["sim3"]["rmse"] < res["ate"]["se3"]["rmse"]
    assert res["kitti"]["t_rel_percent"] == pytest.approx(0.70, abs=0.02)
    assert [p["length_m"] for p in res["kitti"]["per_length"]] == [100.0 * k for k in range(1, 9)]
    table = format_table(res)
    assert "ATE se3 [m]" in table and "1.3034" in table and "t_rel 0.700 %" in table


def test_evaluate_associates_tum_by_timestamp(tmp_path):
    gt = wavy_path(300)
    rng = np.random.default_rng(2)
    est = gt @ se3(Rotation.from_rotvec(rng.normal(scale=0.01, size=3)).as_matrix(), [0.1, 0, 0])
    stamps = np.arange(300) * 0.1
    keep = np.arange(20, 280, 3)  # the estimate covers part of the run, at a lower rate
    write_tum_poses(tmp_path / "gt.tum", stamps, gt)
    write_tum_poses(tmp_path / "est.tum", stamps[keep] + 0.004, est[keep])
    res = evaluate_trajectory(tmp_path / "est.tum", tmp_path / "gt.tum", align="sim3")
    assert res["num_poses"] == keep.size
    assert res["association"].endswith(f"{keep.size} of {keep.size}")
    direct = ate(est[keep], gt[keep], align="sim3")
    assert res["ate_rmse_m"] == pytest.approx(direct.rmse, rel=1e-9)
    # The 182 m ground-truth path holds 100 m segments only.
    assert [p["length_m"] for p in res["kitti"]["per_length"]] == [100.0]
    scaled = est[keep].copy()
    scaled[:, :3, 3] *= direct.s  # sim3: the relative metrics at the aligned scale (evo -s)
    assert res["relative_metrics_scale"] == pytest.approx(direct.s, rel=1e-12)
    direct_k = kitti_segment_errors(scaled, gt[keep])
    assert res["kitti"]["t_rel_percent"] == pytest.approx(direct_k.t_rel_percent, rel=1e-12)
    assert res["rpe"]["trans_100m_m"]["pairs"] == 1


def test_sim3_evaluation_scales_the_relative_metrics_too(tmp_path):
    """A monocular estimate at half scale: under --align sim3 its RPE and KITTI t_rel are
    those of the full-scale estimate (they were of the half-scale one: 31 % t_rel for
    ORB-SLAM2's KITTI 00 halved), under se3 they show the scale error."""
    rng = np.random.default_rng(5)
    gt = wavy_path(300)
    est = gt @ se3(Rotation.from_rotvec(rng.normal(scale=0.01, size=3)).as_matrix(), [0.1, 0, 0])
    half = est.copy()
    half[:, :3, 3] *= 0.5
    write_kitti_poses(tmp_path / "gt.txt", gt)
    write_kitti_poses(tmp_path / "est.txt", est)
    write_kitti_poses(tmp_path / "half.txt", half)
    full = evaluate_trajectory(tmp_path / "est.txt", tmp_path / "gt.txt", align="sim3")
    res = evaluate_trajectory(tmp_path / "half.txt", tmp_path / "gt.txt", align="sim3")
    assert res["relative_metrics_scale"] == pytest.approx(
        2.0 * full["relative_metrics_scale"], rel=1e-9)
    assert res["kitti"]["t_rel_percent"] == pytest.approx(full["kitti"]["t_rel_percent"],
                                                          rel=1e-9)
    assert res["rpe"]["trans_100m_m"]["rmse"] == pytest.approx(
        full["rpe"]["trans_100m_m"]["rmse"], rel=1e-9)
    se3_half = evaluate_trajectory(tmp_path / "half.txt", tmp_path / "gt.txt", align="se3")
    assert se3_half["relative_metrics_scale"] == 1.0
    assert se3_half["kitti"]["t_rel_percent"] > 10 * full["kitti"]["t_rel_percent"]


def test_evaluate_rejects_unassociable_files(tmp_path):
    gt = wavy_path(30)
    write_kitti_poses(tmp_path / "gt.txt", gt)
    write_kitti_poses(tmp_path / "est.txt", gt[:25])
    with pytest.raises(DatasetError, match="25 poses but the ground truth"):
        evaluate_trajectory(tmp_path / "est.txt", tmp_path / "gt.txt")
    write_tum_poses(tmp_path / "a.tum", np.arange(30) * 0.1, gt)
    write_tum_poses(tmp_path / "b.tum", np.arange(30) * 0.1 + 50.0, gt)
    with pytest.raises(DatasetError, match="only 0 timestamps match"):
        evaluate_trajectory(tmp_path / "a.tum", tmp_path / "b.tum")


def test_se3_inverse():
    T = wavy_path(5)[3] @ se3(Rotation.from_rotvec([0.1, 0.2, 0.3]).as_matrix(), [1, 2, 3])
    np.testing.assert_allclose(se3_inverse(T) @ T, np.eye(4), atol=1e-12)


def test_evaluate_a_straight_path_unaligned_and_refuse_a_repeated_time(tmp_path):
    """A straight ground truth determines no rotation alignment: --align none still gives
    every metric (the alignments it cannot do are marked skipped), se3 says why it fails.
    A repeated stamp in --est-times would pair two estimate poses with one GT pose."""
    from slam.sweeps.eval_batch import flatten

    gt = np.repeat(np.eye(4)[None], 120, axis=0)
    gt[:, 2, 3] = np.arange(120) * 1.0  # 119 m along z
    est = gt.copy()
    est[:, 0, 3] += 0.2  # 0.2 m to the side
    write_kitti_poses(tmp_path / "gt.txt", gt)
    write_kitti_poses(tmp_path / "est.txt", est)
    res = evaluate_trajectory(tmp_path / "est.txt", tmp_path / "gt.txt", align="none")
    assert res["ate_rmse_m"] == pytest.approx(0.2, abs=1e-12)
    assert "skipped" in res["ate"]["se3"] and "skipped" in res["ate"]["sim3"]
    assert res["rpe"]["trans_1frame_m"]["rmse"] == pytest.approx(0.0, abs=1e-12)
    assert res["kitti"]["t_rel_percent"] == pytest.approx(0.0, abs=1e-9)
    assert "ATE se3 [m]" in format_table(res)
    row = flatten(res)
    assert row["ate_rmse_m"] == pytest.approx(0.2) and row["ate_se3_rmse_m"] is None
    with pytest.raises(ValueError, match="ATE with se3 alignment: .*--align none"):
        evaluate_trajectory(tmp_path / "est.txt", tmp_path / "gt.txt", align="se3")

    write_tum_poses(tmp_path / "gt.tum", np.arange(120) * 0.1, gt)
    times = np.arange(120) * 0.1
    times[2] = times[1]
    (tmp_path / "times.txt").write_text("".join(f"{t:.6f}\n" for t in times))
    with pytest.raises(DatasetError, match=r"times.txt.*line 3: timestamp .* repeats"):
        evaluate_trajectory(tmp_path / "est.txt", tmp_path / "gt.tum", est_times=tmp_path /
                            "times.txt")
