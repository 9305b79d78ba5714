"""Plots write real PNGs of the expected size whose content reflects the inputs."""

from __future__ import annotations

import matplotlib.image
import numpy as np
import pytest
from conftest import shared_path

from slam.metrics import ate, path_distances
from slam.plots import (
    DPI,
    FIG_SIZE,
    plot_ate_along_path,
    plot_pr_curve,
    plot_timing,
    plot_trajectories,
    top_view_axes,
)
from slam.trajectory import read_kitti_poses

EXPECTED_HW = (int(FIG_SIZE[1] * DPI), int(FIG_SIZE[0] * DPI))
LOOP_RED = np.array([0xD6, 0x27, 0x28]) / 255.0  # matplotlib "tab:red"


def read_png(path) -> np.ndarray:
    assert path.exists() and path.stat().st_size > 5000
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = matplotlib.image.imread(path)
    assert img.shape[:2] == EXPECTED_HW
    assert img[..., :3].std() > 0.05  # not a blank canvas
    return img[..., :3]


def red_pixels(img: np.ndarray) -> int:
    return int(np.sum(np.abs(img - LOOP_RED).max(axis=2) < 0.08))


def kitti_like_loop(n: int = 400) -> np.ndarray:
    """A closed square loop in the x-z ground plane (camera y is down, nearly constant)."""
    s = np.linspace(0, 2 * np.pi, n)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = 100 * np.cos(s)
    poses[:, 1, 3] = 0.5 * np.sin(5 * s)
    poses[:, 2, 3] = 60 * np.sin(s)
    return poses


def test_top_view_axes_picks_ground_plane():
    assert top_view_axes(kitti_like_loop()[:, :3, 3]) == (0, 2)
    xy = np.stack([np.arange(10.0), np.arange(10.0) * 2, np.zeros(10)], 1)
    assert top_view_axes(xy) == (0, 1)
    with pytest.raises(ValueError, match="no positions"):
        top_view_axes(None)


def test_plot_trajectories_draws_loop_edges(tmp_path):
    gt = kitti_like_loop()
    odo = gt.copy()
    odo[:, :3, 3] *= 1.05
    loops = [(390, 5), (300, 120), (250, 60)]
    with_loops = plot_trajectories(
        tmp_path / "a" / "with.png", gt=gt, odometry=odo, corrected=gt, loops=loops, title="t"
    )
    without = plot_trajectories(tmp_path / "without.png", gt=gt, odometry=odo, corrected=gt)
    assert with_loops == tmp_path / "a" / "with.png"
    img_with, img_without = read_png(with_loops), read_png(without)
    # Loop edges (long chords across the square) add many red pixels.
    assert red_pixels(img_with) > 150 and red_pixels(img_without) < 20


def test_plot_trajectories_input_errors(tmp_path):
    with pytest.raises(ValueError, match="at least one"):
        plot_trajectories(tmp_path / "x.png")
    with pytest.raises(ValueError, match="out of range"):
        plot_trajectories(tmp_path / "x.png", corrected=kitti_like_loop(10), loops=[(10, 0)])
    with pytest.raises(ValueError, match=r"\(N, 4, 4\)"):
        plot_trajectories(tmp_path / "x.png", gt=np.zeros((5, 2)))


def test_plot_real_kitti00(tmp_path):
    folder = shared_path("kitti00_trajectories")
    gt = read_kitti_poses(folder / "KITTI_00_gt.txt")
    orb = read_kitti_poses(folder / "KITTI_00_ORB.txt")
    sptam = read_kitti_poses(folder / "KITTI_00_SPTAM.txt")
    assert top_view_axes(gt[:, :3, 3]) == (0, 2)
    errors = {"ORB-SLAM2": ate(orb, gt).errors, "S-PTAM": ate(sptam, gt).errors}
    read_png(plot_ate_along_path(tmp_path / "ate.png", errors, path_distances(gt)))
    read_png(plot_trajectories(tmp_path / "traj.png", gt=gt, odometry=sptam, corrected=orb))


def test_plot_ate_along_path_checks_lengths(tmp_path):
    with pytest.raises(ValueError, match="3 errors for 4 distances"):
        plot_ate_along_path(tmp_path / "x.png", {"a": np.ones(3)}, np.arange(4.0))


def test_plot_pr_curve(tmp_path):
    recall = np.linspace(0, 0.9, 30)
    out = plot_pr_curve(
        tmp_path / "pr.png",
        1 - recall**4,
        recall,
        label="FILD++",
        extra={"baseline": (1 - recall**2, recall)},
    )
    read_png(out)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        plot_pr_curve(tmp_path / "x.png", np.array([1.2]), np.array([0.5]))
    with pytest.raises(ValueError, match="equal-length"):
        plot_pr_curve(tmp_path / "x.png", np.ones(3), np.ones(2))


def test_plot_timing(tmp_path):
    rng = np.random.default_rng(0)
    t = {"odometry": rng.gamma(5, 4, 200), "detector": rng.gamma(5, 2, 200)}
    read_png(plot_timing(tmp_path / "timing.png", t))
    with pytest.raises(ValueError, match="different lengths"):
        plot_timing(tmp_path / "x.png", {"a": np.ones(3), "b": np.ones(4)})
    with pytest.raises(ValueError, match="empty"):
        plot_timing(tmp_path / "x.png", {"a": np.zeros(0)})
    with pytest.raises(ValueError, match="negative"):
        plot_timing(tmp_path / "x.png", {"a": -np.ones(3)})
