"""Plots checked by content: the returned Figure's axis labels, plotted plane, line colours and
marked points, plus real PNGs of the expected size when a path is given."""

from __future__ import annotations

import matplotlib.image
import numpy as np
import pytest
from conftest import shared_path
from matplotlib.collections import LineCollection
from matplotlib.colors import to_rgba

from slam.metrics import ate, path_distances
from slam.plots import (
    DPI,
    FIG_SIZE,
    TRAJECTORY_STYLES,
    VERDICT_COLOURS,
    ground_plane,
    loop_verdicts,
    plot_ate_along_path,
    plot_pr_curve,
    plot_pr_summary,
    plot_similarity_matrix,
    plot_timing,
    plot_trajectories,
    similarity_grid,
    world_frame,
)
from slam.trajectory import read_kitti_poses

EXPECTED_HW = (int(FIG_SIZE[1] * DPI), int(FIG_SIZE[0] * DPI))


def read_png(path) -> np.ndarray:
    assert path.exists() and path.stat().st_size > 5000
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = matplotlib.image.imread(path)
    assert img.shape[:2] == EXPECTED_HW
    assert img[..., :3].std() > 0.05  # not a blank canvas
    return img[..., :3]


def by_gid(fig, gid: str):
    """The one artist of the figure's first axes with this gid."""
    ax = fig.axes[0]
    found = [a for a in [*ax.lines, *ax.collections, *ax.images] if a.get_gid() == gid]
    assert len(found) == 1, (gid, [a.get_gid() for a in [*ax.lines, *ax.collections]])
    return found[0]


def kitti_like_loop(n: int = 400) -> np.ndarray:
    """A closed loop in the x-z ground plane (camera y is down, nearly constant)."""
    s = np.linspace(0, 2 * np.pi, n)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = 100 * np.cos(s)
    poses[:, 1, 3] = 0.5 * np.sin(5 * s)
    poses[:, 2, 3] = 60 * np.sin(s)
    return poses


def test_world_frame_follows_the_dataset_convention():
    assert world_frame("kitti") == world_frame("folder") == "camera"
    assert world_frame("euroc") == world_frame("scans") == "z-up"
    assert ground_plane("camera") == (0, 2) and ground_plane("z-up") == (0, 1)

    class Declared:
        world_frame = "z-up"

    assert world_frame("kitti", Declared()) == "z-up"  # a declared frame wins over the kind
    assert world_frame("some_new_kind") == "camera"
    with pytest.raises(ValueError, match="unknown world frame"):
        ground_plane("ned")


def test_top_view_of_a_steep_camera_path_is_still_x_z():
    """KITTI-like drive that climbs more than it turns (y extent > x extent): the two largest
    extents would be y-z, a side view; the camera-frame ground plane is x-z."""
    n = 200
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = np.linspace(0, 3, n)
    poses[:, 1, 3] = np.linspace(0, -20, n)
    poses[:, 2, 3] = np.linspace(0, 300, n)
    fig = plot_trajectories(None, gt=poses, frame=world_frame("kitti"))
    ax = fig.axes[0]
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("x [m]", "z [m]")
    np.testing.assert_allclose(by_gid(fig, "ground truth").get_xydata(), poses[:, :3, 3][:, [0, 2]])
    fig = plot_trajectories(None, gt=poses, frame="z-up")
    assert (fig.axes[0].get_xlabel(), fig.axes[0].get_ylabel()) == ("x [m]", "y [m]")
    np.testing.assert_allclose(by_gid(fig, "ground truth").get_xydata(), poses[:, :3, 3][:, :2])


def test_trajectory_colours_are_fixed_and_loops_coloured_by_verdict(tmp_path):
    gt = kitti_like_loop()
    odo = gt.copy()
    odo[:, :3, 3] *= 1.05
    loops = [(390, 5), (300, 120), (250, 60), (200, 10)]
    verdicts = loop_verdicts([True, True, False, True], [True, False, None, None])
    assert verdicts == ["true", "false", "rejected", "accepted"]
    # only odometry + corrected given, in another order of arguments: same colours
    for kwargs in ({"gt": gt, "odometry": odo, "corrected": gt}, {"corrected": gt, "odometry": odo}):
        fig = plot_trajectories(tmp_path / "a" / "t.png", loops=loops, verdicts=verdicts,
                                title="seq 06: top view", **kwargs)
        for name in kwargs:
            label = {"gt": "ground truth"}.get(name, name)
            line = by_gid(fig, label)
            assert to_rgba(line.get_color()) == to_rgba(TRAJECTORY_STYLES[label][0]), label
    assert fig.axes[0].get_title() == "seq 06: top view"
    read_png(tmp_path / "a" / "t.png")
    for (q, m), verdict in zip(loops, verdicts, strict=True):
        edges = by_gid(fig, f"loops:{verdict}")
        assert isinstance(edges, LineCollection) and edges.get_linewidths()[0] <= 0.6
        assert tuple(edges.get_colors()[0][:3]) == to_rgba(VERDICT_COLOURS[verdict])[:3]
        seg = edges.get_segments()[0]  # each verdict holds one edge here
        np.testing.assert_allclose(seg, gt[[q, m]][:, :3, 3][:, [0, 2]])
    no_loops = plot_trajectories(None, gt=gt, corrected=gt)
    assert not no_loops.axes[0].collections


def test_plot_trajectories_input_errors(tmp_path):
    with pytest.raises(ValueError, match="at least one"):
        plot_trajectories(tmp_path / "x.png")
    with pytest.raises(ValueError, match="out of range"):
        plot_trajectories(tmp_path / "x.png", corrected=kitti_like_loop(10), loops=[(10, 0)])
    with pytest.raises(ValueError, match=r"\(N, 4, 4\)"):
        plot_trajectories(tmp_path / "x.png", gt=np.zeros((5, 2)))
    with pytest.raises(ValueError, match="unknown verdicts"):
        plot_trajectories(None, corrected=kitti_like_loop(10), loops=[(9, 0)], verdicts=["maybe"])
    with pytest.raises(ValueError, match="1 loops but 2 verdicts"):
        plot_trajectories(None, corrected=kitti_like_loop(10), loops=[(9, 0)],
                          verdicts=["true", "true"])
    assert not (tmp_path / "x.png").exists()


def test_plot_real_kitti00(tmp_path):
    folder = shared_path("kitti00_trajectories")
    gt = read_kitti_poses(folder / "KITTI_00_gt.txt")
    orb = read_kitti_poses(folder / "KITTI_00_ORB.txt")
    sptam = read_kitti_poses(folder / "KITTI_00_SPTAM.txt")
    errors = {"odometry": ate(sptam, gt).errors, "corrected": ate(orb, gt).errors}
    fig = plot_ate_along_path(tmp_path / "ate.png", errors, path_distances(gt))
    read_png(tmp_path / "ate.png")
    assert to_rgba(by_gid(fig, "odometry").get_color()) == to_rgba("tab:orange")
    assert fig.axes[0].get_xlabel() == "distance travelled [m]"
    fig = plot_trajectories(tmp_path / "traj.png", gt=gt, odometry=sptam, corrected=orb)
    read_png(tmp_path / "traj.png")
    xz = by_gid(fig, "ground truth").get_xydata()
    np.testing.assert_allclose(xz, gt[:, [0, 2], 3])
    # KITTI 00 spans 564 m in x and 496 m in z, against a few tens of metres in height (y)
    assert np.ptp(xz[:, 0]) > 400 and np.ptp(xz[:, 1]) > 400


def test_plot_ate_along_path_checks_lengths(tmp_path):
    with pytest.raises(ValueError, match="3 errors for 4 distances"):
        plot_ate_along_path(tmp_path / "x.png", {"a": np.ones(3)}, np.arange(4.0))


def test_plot_pr_curve_marks_operating_point_and_recall_at_100(tmp_path):
    recall = np.linspace(0, 0.9, 30)
    fig = plot_pr_curve(tmp_path / "pr.png", 1 - recall**4, recall, label="FILD++",
                        extra={"baseline": (1 - recall**2, recall)},
                        operating_point=(0.95, 0.7), recall_at_100=0.42)
    read_png(tmp_path / "pr.png")
    ax = fig.axes[0]
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("recall", "precision")
    np.testing.assert_allclose(by_gid(fig, "operating_point").get_xydata(), [[0.7, 0.95]])
    np.testing.assert_allclose(by_gid(fig, "recall_at_100").get_xydata(), [[0.42, 1.0]])
    assert "0.42" in by_gid(fig, "recall_at_100").get_label()
    np.testing.assert_allclose(by_gid(fig, "curve:FILD++").get_xdata(), recall)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        plot_pr_curve(None, np.array([1.2]), np.array([0.5]))
    with pytest.raises(ValueError, match="equal-length"):
        plot_pr_curve(None, np.ones(3), np.ones(2))
    with pytest.raises(ValueError, match="operating point"):
        plot_pr_curve(None, np.ones(3), np.ones(3), operating_point=(1.5, 0.2))


def test_plot_pr_summary_skips_an_empty_curve(tmp_path, caplog):
    """`run --gt-loops` when nothing is detected: no crash, no file, a log line."""
    empty = {"pr_curve": {"precision": [], "recall": []}, "precision": 1.0, "recall": 0.0,
             "true_positives": 0, "false_positives": 0, "recall_at_100_precision": 0.0}
    with caplog.at_level("INFO", logger="slam.plots"):
        assert plot_pr_summary(tmp_path / "pr.png", empty, "FILD++", "t") is None
    assert "no loop was detected" in caplog.text and not (tmp_path / "pr.png").exists()
    assert plot_pr_summary(tmp_path / "pr.png", {}, "FILD++", "t") is None  # no labels
    full = {"pr_curve": {"precision": [1.0, 0.8], "recall": [0.5, 0.9]}, "precision": 0.8,
            "recall": 0.9, "true_positives": 8, "false_positives": 2,
            "recall_at_100_precision": 0.5}
    fig = plot_pr_summary(tmp_path / "pr.png", full, "FILD++", "t")
    np.testing.assert_allclose(by_gid(fig, "operating_point").get_xydata(), [[0.9, 0.8]])
    np.testing.assert_allclose(by_gid(fig, "recall_at_100").get_xydata(), [[0.5, 1.0]])
    nothing_found = dict(full, true_positives=0, false_positives=0)
    fig = plot_pr_summary(None, nothing_found, "FILD++", "t")
    assert "operating_point" not in [a.get_gid() for a in fig.axes[0].lines]


def test_similarity_grid_max_pools():
    grid = similarity_grid(10, [9, 9, 4], [0, 1, 2], [0.2, 0.7, 0.5], bins=5)
    assert grid.shape == (5, 5)
    assert grid[4, 0] == pytest.approx(0.7) and grid[2, 1] == pytest.approx(0.5)
    assert np.isnan(grid).sum() == 23
    with pytest.raises(ValueError, match="out of range"):
        similarity_grid(10, [10], [0], [0.1], bins=5)


def test_plot_similarity_matrix(tmp_path):
    rng = np.random.default_rng(0)
    n = 1000
    q = rng.integers(100, n, 3000)
    m = rng.integers(0, 100, 3000)
    s = rng.uniform(0.1, 0.6, 3000)
    gt = np.zeros((n, n), np.uint8)
    gt[900:950, 10:20] = 1
    fig = plot_similarity_matrix(tmp_path / "sim.png", n, q, m, s, loops=[(920, 15), (500, 50)],
                                 verdicts=["true", "false"], gt=gt)
    read_png(tmp_path / "sim.png")
    ax = fig.axes[0]
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("match frame", "query frame")
    image = by_gid(fig, "similarity").get_array()
    assert image.shape == (400, 400)
    assert np.nanmax(image) == pytest.approx(s.max())
    np.testing.assert_allclose(by_gid(fig, "loops:true").get_xydata(), [[15, 920]])
    assert to_rgba(by_gid(fig, "loops:false").get_color()) == to_rgba(VERDICT_COLOURS["false"])
    assert fig.axes[1].get_ylabel() == "cosine similarity"  # the colour bar
    with pytest.raises(ValueError, match="no candidate pairs"):
        plot_similarity_matrix(None, n, [], [], [])


def test_plot_timing_draws_the_real_time_line(tmp_path):
    rng = np.random.default_rng(0)
    t = {"odometry": rng.gamma(5, 4, 200), "detector": rng.gamma(5, 2, 200)}
    fig = plot_timing(tmp_path / "timing.png", t, budget_ms=100.0, title="seq: timing")
    read_png(tmp_path / "timing.png")
    line = by_gid(fig, "realtime")
    assert set(line.get_ydata()) == {100.0} and "10 Hz" in line.get_label()
    assert fig.axes[0].get_ylabel() == "time [ms]" and fig.axes[0].get_title() == "seq: timing"
    assert "realtime" not in [a.get_gid() for a in plot_timing(None, t).axes[0].lines]
    with pytest.raises(ValueError, match="different lengths"):
        plot_timing(None, {"a": np.ones(3), "b": np.ones(4)})
    with pytest.raises(ValueError, match="empty"):
        plot_timing(None, {"a": np.zeros(0)})
    with pytest.raises(ValueError, match="negative"):
        plot_timing(None, {"a": -np.ones(3)})
    with pytest.raises(ValueError, match="budget_ms"):
        plot_timing(None, t, budget_ms=0.0)
