"""The loop-pose stage's rejection checks (issue 9): each on constructed input that passes
without it, and the wrong loops a small detector window produces (synthetic town, KITTI)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import shared_path

from odometry.geometry import se3_exp, se3_inverse, so3_log
from odometry.loop_config import LoopPoseConfig
from odometry.loop_matching import (
    even_subset,
    occupied_cells,
    orb_fundamental_matches,
    pose_fundamental,
)
from odometry.loop_pose import estimate_loop_pose, refine_with_icp, structure_fitness
from odometry.types import LoopPose

# The checks off: the stage as it was before issue 9 (detector pairs measure, no coverage,
# structure, RMSE or ICP-correction checks).
BEFORE = LoopPoseConfig(pnp_detector_keypoints=True, min_inlier_cells=1,
                        min_icp_structure_fitness=0.0, max_icp_rmse_m=1e9,
                        max_icp_correction_chi2=1e18)


def errors(T: np.ndarray, gt: np.ndarray) -> tuple[float, float]:
    """(rotation deg, translation m) of T against gt."""
    return (float(np.degrees(np.linalg.norm(so3_log(T[:3, :3].T @ gt[:3, :3])))),
            float(np.linalg.norm(T[:3, 3] - gt[:3, 3])))


# -- constructed input: one rendered stereo pair of the synthetic town ----------------------
@pytest.fixture(scope="module")
def town_pair():
    """Frames 14 -> 10 of a 20-frame synthetic drive (3.6 m apart), their ORB pairs + F."""
    from slam.datasets.synthetic import make_sequence

    seq = make_sequence(n_frames=20, seed=0, lidar=False)
    fq, fm = seq[14], seq[10]
    orb = orb_fundamental_matches(fq.left, fm.left)
    gt = se3_inverse(seq.gt_poses[10]) @ seq.gt_poses[14]
    cal = seq.calibration
    stereo = {"baseline_m": cal.baseline_m, "match_left": fm.left, "match_right": fm.right}
    return fq, fm, orb, gt, cal.K, stereo


def test_detector_grid_pairs_are_not_pnp_measurements(town_pair):
    """The root cause: pairs at the same cell of the detector's grid (11.4 px apart) fit
    T = I at any depth. Given with the ORB pairs as measurements they win PnP's consensus
    and the match's own pose comes back, ok, 3.6 m wrong; left out (default) they only give
    F and the pose is right."""
    fq, _, orb, gt, K, stereo = town_pair
    h, w = fq.left.shape
    step = 16 / 1.4
    xs, ys = np.meshgrid(np.arange(step / 2, w, step), np.arange(step / 2, h, step))
    grid = np.c_[xs.ravel(), ys.ravel()]  # "stationary": query pixel == match pixel
    kw = {"F": orb.F, "query_left": fq.left, **stereo}
    lp = estimate_loop_pose(14, 10, grid, grid, K, **kw)
    assert lp.ok, lp.reason
    rot, trans = errors(lp.T_match_query, gt)
    assert rot < 0.5 and trans < 0.1, (rot, trans)
    old = estimate_loop_pose(14, 10, grid, grid, K, config=BEFORE, **kw)
    assert old.ok and errors(old.T_match_query, gt)[1] > 3.0  # why the default exists
    # without a query image the given pairs are all there is and are measured
    alone = estimate_loop_pose(14, 10, orb.query, orb.match, K, F=orb.F, **stereo)
    assert alone.ok and errors(alone.T_match_query, gt)[1] < 0.1, alone.reason


def test_pnp_disagreeing_with_f_is_rejected(town_pair):
    _, _, orb, _, K, stereo = town_pair
    wrong_F = pose_fundamental(se3_exp([0.0, 0.0, 0.3, 1.0, 0.0, 0.0]), K)
    lp = estimate_loop_pose(14, 10, orb.query, orb.match, K, F=wrong_F, **stereo)
    assert not lp.ok and "PnP disagrees with F" in lp.reason, lp.reason
    off = estimate_loop_pose(14, 10, orb.query, orb.match, K, F=wrong_F,
                             config=LoopPoseConfig(min_epipolar_agreement=0.0), **stereo)
    assert off.ok, off.reason


def test_inliers_in_one_grid_cell_are_rejected(town_pair):
    """The ORB pairs of one query cell (of 4 x 4): spread enough for the older std check,
    PnP converges, and the pose is 10 % off; the coverage check rejects it."""
    fq, _, orb, gt, K, stereo = town_pair
    h, w = fq.left.shape
    x, y = orb.query[:, 0], orb.query[:, 1]
    cell = (x >= w / 4) & (x < w / 2) & (y >= h / 4) & (y < h / 2)
    assert cell.sum() >= 50
    kq, km = orb.query[cell], orb.match[cell]
    lp = estimate_loop_pose(14, 10, kq, km, K, F=orb.F, **stereo)
    assert not lp.ok and "inliers cluster in a small image area" in lp.reason, lp.reason
    off = estimate_loop_pose(14, 10, kq, km, K, F=orb.F,
                             config=LoopPoseConfig(min_inlier_cells=1), **stereo)
    assert off.ok, off.reason
    print(f"one-cell inliers: pose off by {errors(off.T_match_query, gt)}")


def test_occupied_cells_counts_grid_cells_in_both_directions():
    pts = np.array([[1.0, 1.0], [2.0, 2.0], [99.0, 1.0], [50.0, 49.0], [150.0, -3.0]])
    # cells (column, row): (0, 0) twice, (3, 0) twice (the last one clipped in), (2, 3)
    assert occupied_cells(pts, (100, 50), (4, 4)) == 3
    assert occupied_cells(pts, (100, 50), (1, 1)) == 1
    assert occupied_cells(pts, (100, 50), (100, 50)) == 5
    assert occupied_cells(np.zeros((0, 2)), (100, 50), (4, 4)) == 0


# -- constructed LiDAR scans ------------------------------------------------------------------
def _town_points(rng: np.random.Generator) -> np.ndarray:
    """Ground (z = -1.73 in the LiDAR frame, 40k points) and 12 random vertical walls."""
    ground = np.c_[rng.uniform(-30, 30, (40000, 2)), np.full(40000, -1.73)]
    walls = []
    for _ in range(12):
        c, a, length = rng.uniform(-25, 25, 2), rng.uniform(0, np.pi), rng.uniform(3, 10)
        s, z = rng.uniform(-length / 2, length / 2, 1500), rng.uniform(-1.73, 3, 1500)
        walls.append(np.c_[c[0] + s * np.cos(a), c[1] + s * np.sin(a), z])
    return np.vstack([ground, *walls])


def _scan(world: np.ndarray, T_world_sensor: np.ndarray, rng=None, noise: float = 0.0):
    P = (world - T_world_sensor[:3, 3]) @ T_world_sensor[:3, :3]
    P = P[np.linalg.norm(P[:, :2], axis=1) < 28.0]
    return P + rng.normal(0, noise, P.shape) if noise else P


@pytest.fixture(scope="module")
def scans():
    rng = np.random.default_rng(0)
    world = _town_points(rng)
    T_q = se3_exp([0, 0, 0.05, 2.0, 0.5, 0])  # query sensor in the match sensor's frame
    return world, _scan(world, T_q), _scan(world, np.eye(4)), T_q


def test_icp_checks_accept_a_right_estimate(scans):
    _, sq, sm, gt = scans
    vis = LoopPose(1, 0, gt @ se3_exp([0, 0, 0.01, 0.1, -0.1, 0]), np.eye(6) * 1e-2, True,
                   "stereo")
    out = refine_with_icp(vis, sq, sm)
    assert out.ok and "structure fitness 0.9" in out.reason, out.reason
    assert errors(out.T_match_query, gt)[1] < 0.01


def test_ground_only_overlap_is_rejected_by_structure_fitness(scans):
    """A visual pose 6 m off: the ground still matches (fitness 0.73 > 0.3), the walls do
    not. Without the structure check (and a loose visual covariance) it is accepted."""
    _, sq, sm, gt = scans
    vis = LoopPose(1, 0, gt @ se3_exp([0, 0, 0, 6.0, 0, 0]), np.eye(6), True, "stereo")
    out = refine_with_icp(vis, sq, sm)
    assert not out.ok and "structure fitness" in out.reason and out.icp_fitness > 0.5
    old = refine_with_icp(vis, sq, sm, config=LoopPoseConfig(min_icp_structure_fitness=0.0))
    assert old.ok and errors(old.T_match_query, gt)[1] > 1.0, old.reason
    assert structure_fitness(sq, sm, gt) > 0.9  # at the true pose


def test_icp_inlier_rmse_no_better_than_chance_is_rejected(scans):
    world, _, sm, gt = scans
    noisy = _scan(world, gt, np.random.default_rng(1), noise=0.6)[::8]
    vis = LoopPose(1, 0, gt, np.eye(6), True, "stereo")
    cfg = LoopPoseConfig(min_icp_structure_fitness=0.0)
    out = refine_with_icp(vis, noisy, sm, config=cfg)
    assert not out.ok and "inlier RMSE >" in out.reason, out.reason
    assert refine_with_icp(vis, noisy, sm, config=cfg.model_copy(
        update={"max_icp_rmse_m": 1.0})).ok


def test_icp_correction_beyond_the_visual_covariance_is_rejected(scans):
    _, sq, sm, gt = scans
    vis = LoopPose(1, 0, gt @ se3_exp([0, 0, 0, 0.6, 0, 0]), np.eye(6) * 1e-6, True, "stereo")
    out = refine_with_icp(vis, sq, sm)
    assert not out.ok and "disagrees with the visual pose" in out.reason, out.reason
    off = refine_with_icp(vis, sq, sm, config=LoopPoseConfig(max_icp_correction_chi2=1e18))
    assert off.ok and errors(off.T_match_query, gt)[1] < 0.01
    # within the floor (0.1 m per axis) a 0.2 m correction is accepted
    near = LoopPose(1, 0, gt @ se3_exp([0, 0, 0, 0.2, 0, 0]), np.eye(6) * 1e-6, True, "stereo")
    assert refine_with_icp(near, sq, sm).ok


# -- reproduced: small detector window on the synthetic town (seed 0) ------------------------
def _detector_loop(seq, q: int, m: int):
    """The detector's loop q -> m from a short run (frames m-3..m+3, q-1, q; psi 0.2 s),
    which gives the same pairs as the full psi 3 s run (seed-0 world: 40, 81, 44 inliers)."""
    from loopclosure.config import DetectorConfig
    from loopclosure.detector import LoopDetector

    det = LoopDetector(DetectorConfig(psi_s=0.2), fps=seq.fps)
    for i in [*range(max(m - 3, 0), m + 4), q - 1, q]:
        res = det.process(seq[i].left, i)
    assert res.accepted and abs(res.match_index - m) <= 3, (q, res.reason)
    return res


@pytest.mark.slow
def test_small_window_wrong_loops_of_the_synthetic_town_are_rejected(synthetic_kitti):
    """With psi 3 s the detector closes loops across zebra crossings 19-59 m apart. Before
    issue 9 their poses came back ok (the match's own pose: PnP, F and RMSE all agreed on
    the stationary grid pairs) and ICP passed them too (fitness >= 0.3 from the ground).
    Now the visual stage rejects them, and ICP's structure fitness would on its own."""
    from slam.datasets.factory import load_sequence

    seq = load_sequence("kitti", synthetic_kitti, sequence="00")
    cal, gt = seq.calibration, seq.gt_poses
    for q, m in [(398, 25), (402, 3), (211, 2)]:
        res = _detector_loop(seq, q, m)
        fq, fm = seq[q], seq[res.match_index]
        truth = se3_inverse(gt[res.match_index]) @ gt[q]
        kw = {"baseline_m": cal.baseline_m, "match_left": fm.left, "match_right": fm.right,
              "query_left": fq.left, "F": res.F}
        args = (q, res.match_index, res.query_keypoints, res.match_keypoints, cal.K)
        now = estimate_loop_pose(*args, **kw)
        assert not now.ok and now.reason, (q, m)
        old = estimate_loop_pose(*args, config=BEFORE, **kw)
        assert old.ok and errors(old.T_match_query, truth)[1] > 15.0, (q, m, old.reason)
        icp = refine_with_icp(old, fq.lidar, fm.lidar, cal.T_cam_lidar)
        assert not icp.ok and "structure fitness" in icp.reason, (q, m, icp.reason)
        assert icp.icp_fitness >= LoopPoseConfig().min_icp_fitness  # the old check passed
        print(f"{q}->{res.match_index}: now '{now.reason[:60]}'; ICP {icp.reason[:80]}")


# -- reproduced on real data: KITTI 06 (snippet seq1), psi 1 s -------------------------------
@pytest.fixture(scope="module")
def kitti_seq1():
    from slam.datasets.factory import load_sequence

    return load_sequence("kitti", shared_path("kitti_stereo_snippets", "seq1"))


@pytest.mark.slow
def test_kitti_loops_12m_apart_from_a_small_window_are_rejected(kitti_seq1):
    """The issue's report: with psi 1 s the detector matches frames 11..14 to 1..4 (12 m
    apart, one facade's repeated windows) and the poses came back ok and 12 m wrong."""
    from loopclosure.config import DetectorConfig
    from loopclosure.detector import LoopDetector

    seq = kitti_seq1
    cal, gt = seq.calibration, seq.gt_poses
    det = LoopDetector(DetectorConfig(psi_s=1.0), fps=seq.fps)
    loops = [r for i in range(15) if (r := det.process(seq[i].left, i)).accepted]
    assert len(loops) >= 2, [(r.query_index, r.match_index) for r in loops]
    wrong_before = 0
    for r in loops:
        fq, fm = seq[r.query_index], seq[r.match_index]
        truth = se3_inverse(gt[r.match_index]) @ gt[r.query_index]
        assert np.linalg.norm(truth[:3, 3]) > 10.0
        kw = {"baseline_m": cal.baseline_m, "match_left": fm.left, "match_right": fm.right,
              "query_left": fq.left, "F": r.F}
        args = (r.query_index, r.match_index, r.query_keypoints, r.match_keypoints, cal.K)
        now = estimate_loop_pose(*args, **kw)
        assert not now.ok, (r.query_index, r.match_index)
        if r.query_index == 11:
            assert "inliers cluster in a small image area" in now.reason, now.reason
        old = estimate_loop_pose(*args, config=BEFORE, **kw)
        wrong_before += old.ok and errors(old.T_match_query, truth)[1] > 10.0
    assert wrong_before >= 2, wrong_before


def test_kitti_pairs_36m_apart_still_pass(kitti_seq1):
    """True "loops" on real data: frames 3 apart (3.6 m) along KITTI 06, ORB pairs, query
    image given as in the pipeline: all 16 accepted, within 0.5 deg and 0.15 m."""
    seq, cal = kitti_seq1, kitti_seq1.calibration
    for q in range(5, 51, 3):
        fq, fm = seq[q], seq[q - 3]
        orb = orb_fundamental_matches(fq.left, fm.left)
        lp = estimate_loop_pose(q, q - 3, orb.query, orb.match, cal.K, baseline_m=cal.baseline_m,
                                match_left=fm.left, match_right=fm.right, query_left=fq.left,
                                F=orb.F)
        assert lp.ok, (q, lp.reason)
        rot, trans = errors(lp.T_match_query, se3_inverse(fm.gt_pose) @ fq.gt_pose)
        assert rot < 0.5 and trans < 0.15, (q, rot, trans)


def test_even_subset_caps_and_spreads_the_pairs():
    """At most `cap` points, every occupied cell kept while the cap allows one each, the
    densest cells trimmed first; all points (in order) below the cap."""
    rng = np.random.default_rng(4)
    dense = rng.uniform([0, 0], [160, 120], (900, 2))  # one corner of a 640 x 480 image
    sparse = rng.uniform([0, 0], [640, 480], (100, 2))
    pts = np.vstack([dense, sparse])
    keep = even_subset(pts, (640, 480), 200)
    assert len(keep) == 200 and np.all(np.diff(keep) > 0)
    assert occupied_cells(pts[keep], (640, 480), (8, 8)) == occupied_cells(pts, (640, 480), (8, 8))
    assert np.mean(keep >= 900) > 0.3  # the sparse points are not crowded out (10 % of input)
    assert np.array_equal(even_subset(pts, (640, 480), 200), keep)  # deterministic
    assert np.array_equal(even_subset(pts[:150], (640, 480), 200), np.arange(150))


def test_capping_the_stereo_pairs_keeps_the_pose_right(town_pair):
    """max_stereo_points caps the pairs PnP triangulates: with the pairs of the rendered
    pair capped at 60 (of several hundred) the pose is still right against the ground truth,
    PnP runs on those 60 at most, and without a cap every pair is measured."""
    _, _, orb, gt, K, stereo = town_pair
    kw = {"F": orb.F, **stereo}
    assert len(orb.query) > 200
    full = estimate_loop_pose(14, 10, orb.query, orb.match, K,
                              config=LoopPoseConfig(max_stereo_points=None), **kw)
    capped = estimate_loop_pose(14, 10, orb.query, orb.match, K,
                                config=LoopPoseConfig(max_stereo_points=60), **kw)
    assert full.ok and capped.ok, (full.reason, capped.reason)
    assert capped.n_points <= 60 < full.n_points
    for lp in (full, capped):
        rot, trans = errors(lp.T_match_query, gt)
        assert rot < 0.5 and trans < 0.1, (rot, trans)
