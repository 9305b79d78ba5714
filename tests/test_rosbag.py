"""The rosbag loader against the kitti loader, on bags written here from the KITTI seq1 snippet
(ROS2 sqlite3 and mcap with raw mono8 images, ROS1 with PNG CompressedImage), plus message
decoding (PointCloud2, colour/16-bit/padded images) and the errors that name bag and topic."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import REPO, shared_path
from rosbag_builders import (
    TIME_BASE_NS,
    camera_info_msg,
    image_msg,
    kitti_messages,
    pointcloud2_msg,
    typestore,
    write_bag,
)

from slam.config import SlamConfig
from slam.datasets import DatasetError, load_sequence
from slam.datasets.ros_messages import MessageError, decode_image, decode_pointcloud2

pytest.importorskip("rosbags")

N_FRAMES = 12
BAGS = {"ros2-sqlite3": (2, "sqlite3", False), "ros2-mcap": (2, "mcap", False),
        "ros1-png": (1, "", True)}


@pytest.fixture(scope="module")
def seq1() -> Path:
    return shared_path("kitti_stereo_snippets", "seq1")


@pytest.fixture(scope="module")
def bags(seq1, tmp_path_factory) -> dict[str, Path]:
    from slam.datasets.kitti import read_kitti_calib

    kitti = load_sequence("kitti", seq1)
    calib = read_kitti_calib(seq1 / "calib.txt")
    root = tmp_path_factory.mktemp("bags")
    out = {}
    for name, (ros, storage, compressed) in BAGS.items():
        msgs = kitti_messages(kitti, calib.P["P0"], calib.P["P1"], ros, N_FRAMES, compressed)
        path = root / (f"{name}.bag" if ros == 1 else name)
        out[name] = write_bag(path, ros, msgs, storage)
    return out


@pytest.mark.parametrize("name", list(BAGS))
def test_rosbag_yields_the_kitti_frames(bags, seq1, name):
    kitti = load_sequence("kitti", seq1)
    bag = load_sequence("rosbag", bags[name])
    assert len(bag) == N_FRAMES
    assert bag.topics.left.startswith("/kitti/left/image_rect")
    assert bag.topics.info_right == "/kitti/right/camera_info"
    np.testing.assert_array_equal(bag.calibration.K, kitti.calibration.K)
    assert bag.calibration.baseline_m == kitti.calibration.baseline_m
    assert bag.calibration.image_size == kitti.calibration.image_size
    np.testing.assert_allclose(bag.timestamps, kitti.timestamps[:N_FRAMES], rtol=0, atol=1e-9)
    assert bag.fps == pytest.approx(kitti.fps)
    for i in range(N_FRAMES):
        a, b = bag[i], kitti[i]
        np.testing.assert_array_equal(a.left, b.left)
        np.testing.assert_array_equal(a.right, b.right)
        assert a.timestamp == pytest.approx(b.timestamp, abs=1e-9)


def _trajectory(kind: str, path: Path, frames: int) -> np.ndarray:
    from slam.run import build_pipeline

    config = SlamConfig().model_copy(deep=True)
    config.run.detect_loops, config.run.progress, config.run.max_frames = False, False, frames
    seq = load_sequence(kind, path)
    return build_pipeline(seq, config).run().odometry_poses


def test_stereo_vo_on_the_bag_matches_kitti(bags, seq1):
    ref = _trajectory("kitti", seq1, 8)
    assert np.linalg.norm(ref[-1, :3, 3]) > 1.0  # the car moved: a real comparison
    for name in ("ros2-sqlite3", "ros1-png"):
        np.testing.assert_allclose(_trajectory("rosbag", bags[name], 8), ref, rtol=0, atol=1e-9)


def test_cli_run_rosbag_with_topics_and_viz_file(bags, seq1, tmp_path):
    from typer.testing import CliRunner

    from slam.cli import app

    pytest.importorskip("rerun")
    cfg = tmp_path / "run.yaml"
    cfg.write_text("run:\n  detect_loops: false\n  progress: false\n")
    out, rrd = tmp_path / "out", tmp_path / "view.rrd"
    res = CliRunner().invoke(app, [
        "run", "rosbag", str(bags["ros1-png"]), "--out", str(out), "--config", str(cfg),
        "--max-frames", "6", "--topic", "left=/kitti/left/image_rect/compressed",
        "--topic", "info_left=/kitti/left/camera_info", "--viz-save", str(rrd)])
    assert res.exit_code == 0, res.output
    poses = np.loadtxt(out / "poses_odometry.txt").reshape(-1, 3, 4)
    np.testing.assert_allclose(poses, _trajectory("kitti", seq1, 6)[:, :3], atol=1e-6)
    assert rrd.stat().st_size > 1000
    bad = CliRunner().invoke(app, ["run", "rosbag", str(bags["ros1-png"]), "--out",
                                   str(tmp_path / "o2"), "--topic", "left=/nope"])
    assert bad.exit_code == 2 and "/nope" in bad.output and "ros1-png.bag" in bad.output


@pytest.mark.parametrize("ros", [1, 2])
def test_pointcloud2_round_trip(tmp_path, ros):
    rng = np.random.default_rng(ros)
    ts = typestore(ros)
    clouds = [rng.normal(0, 10, (120, 4)).astype(np.float32) for _ in range(3)]
    clouds[1][[5, 17]] = np.nan  # invalid returns are dropped
    msgs = [("/velodyne_points", "sensor_msgs/msg/PointCloud2", TIME_BASE_NS + k * 10**8,
             pointcloud2_msg(ts, c, k * 10**8, height=2, row_pad=6)) for k, c in enumerate(clouds)]
    path = write_bag(tmp_path / ("c.bag" if ros == 1 else "c"), ros, msgs)
    seq = load_sequence("rosbag", path)
    assert len(seq) == 3 and seq.topics.lidar == "/velodyne_points" and seq.topics.left is None
    np.testing.assert_array_equal(seq.calibration.T_cam_lidar, np.eye(4))
    np.testing.assert_allclose(seq.timestamps, [0.0, 0.1, 0.2], atol=1e-12)
    for k, cloud in enumerate(clouds):
        frame = seq[k]
        assert frame.left.shape == (0, 0)
        np.testing.assert_array_equal(frame.lidar, cloud[np.isfinite(cloud).all(axis=1)])


def test_raw_image_encodings():
    ts = typestore(2)
    rng = np.random.default_rng(0)
    bgr = rng.integers(0, 256, (7, 9, 3), dtype=np.uint8)
    assert np.array_equal(decode_image(image_msg(ts, bgr, 0, "bgr8", pad=5)),
                          cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY))
    assert np.array_equal(decode_image(image_msg(ts, bgr, 0, "rgb8")),
                          cv2.cvtColor(bgr, cv2.COLOR_RGB2GRAY))
    deep = rng.integers(0, 65536, (4, 6), dtype=np.uint16)
    assert np.array_equal(decode_image(image_msg(ts, deep, 0, "mono16", pad=2)), deep >> 8)
    with pytest.raises(MessageError, match="bayer_rggb8"):
        decode_image(image_msg(ts, bgr[..., 0], 0, "bayer_rggb8"))


def test_pointcloud_without_xyz_is_refused():
    ts = typestore(2)
    msg = pointcloud2_msg(ts, np.zeros((4, 4), np.float32), 0)
    msg.fields = [f for f in msg.fields if f.name != "z"]
    with pytest.raises(MessageError, match="no x/y/z"):
        decode_pointcloud2(msg)


def _mono_bag(tmp_path: Path, image_msgs, with_info: bool = True, name: str = "m") -> Path:
    ts = typestore(2)
    P = np.array([[500.0, 0, 20, 0], [0, 500.0, 10, 0], [0, 0, 1, 0]])
    msgs = [("/cam/image_raw", "sensor_msgs/msg/Image", TIME_BASE_NS + k, m)
            for k, m in enumerate(image_msgs)]
    if with_info:
        msgs.append(("/cam/camera_info", "sensor_msgs/msg/CameraInfo", TIME_BASE_NS,
                     camera_info_msg(ts, P, (40, 20), 0)))
    return write_bag(tmp_path / name, 2, msgs)


def test_errors_name_the_bag_and_topic(tmp_path):
    ts = typestore(2)
    good = [image_msg(ts, np.full((20, 40), k, np.uint8), k * 10**8) for k in range(3)]
    path = _mono_bag(tmp_path, good)
    seq = load_sequence("rosbag", path)
    assert seq.topics.info_left == "/cam/camera_info" and seq.calibration.fx == 500.0
    with pytest.raises(DatasetError, match=r"/cam/lft.*not in the bag.*/cam/image_raw"):
        load_sequence("rosbag", path, left="/cam/lft")
    with pytest.raises(DatasetError, match=r"carries sensor_msgs/msg/Image"):
        load_sequence("rosbag", path, lidar="/cam/image_raw")
    broken = good[:2] + [image_msg(ts, np.zeros((20, 40), np.uint8), 2 * 10**8)]
    broken[2].height = 30  # more rows than the data holds
    seq = load_sequence("rosbag", _mono_bag(tmp_path, broken, name="broken"))
    with pytest.raises(DatasetError) as err:
        seq[2]
    assert "broken" in str(err.value) and "/cam/image_raw" in str(err.value)
    assert "frame 2" in str(err.value)
    with pytest.raises(DatasetError, match=r"no camera_info topic found for /cam/image_raw"):
        load_sequence("rosbag", _mono_bag(tmp_path, good, with_info=False, name="noinfo"))
    with pytest.raises(DatasetError, match="bag not found"):
        load_sequence("rosbag", tmp_path / "missing.bag")


def test_several_cameras_without_a_pair_is_an_error(tmp_path):
    ts = typestore(2)
    img = image_msg(ts, np.zeros((20, 40), np.uint8), 0)
    msgs = [(t, "sensor_msgs/msg/Image", TIME_BASE_NS, img) for t in ("/front/image",
                                                                       "/rear/image")]
    path = write_bag(tmp_path / "two", 2, msgs)
    with pytest.raises(DatasetError, match=r"several image topics.*/front/image, /rear/image"):
        load_sequence("rosbag", path)


def test_stereo_pairs_by_header_stamp_not_bag_time(tmp_path):
    """Right images logged late and one left without a partner: pairing follows the stamps."""
    ts = typestore(2)
    P0 = np.array([[400.0, 0, 20, 0], [0, 400.0, 10, 0], [0, 0, 1, 0]])
    P1 = P0.copy()
    P1[0, 3] = -400.0 * 0.25
    msgs = []
    for k in range(4):
        stamp = k * 10**8
        for cam, P, delay in (("cam0", P0, 0), ("cam1", P1, 7 * 10**7)):
            if cam == "cam1" and k == 2:
                continue
            img = image_msg(ts, np.full((20, 40), 10 * k + (cam == "cam1"), np.uint8), stamp)
            msgs.append((f"/{cam}/image_raw", "sensor_msgs/msg/Image",
                         TIME_BASE_NS + stamp + delay, img))
            msgs.append((f"/{cam}/camera_info", "sensor_msgs/msg/CameraInfo",
                         TIME_BASE_NS + stamp, camera_info_msg(ts, P, (40, 20), stamp)))
    seq = load_sequence("rosbag", write_bag(tmp_path / "s", 2, msgs))
    assert (seq.topics.left, seq.topics.right) == ("/cam0/image_raw", "/cam1/image_raw")
    assert seq.calibration.baseline_m == pytest.approx(0.25)
    assert len(seq) == 3
    for i, k in enumerate((0, 1, 3)):
        assert seq[i].left[0, 0] == 10 * k and seq[i].right[0, 0] == 10 * k + 1
    mono = load_sequence("rosbag", tmp_path / "s", mono=True)
    assert len(mono) == 4 and mono.calibration.baseline_m is None and mono[0].right is None


def test_raw_images_with_distortion_are_flagged(tmp_path, caplog):
    """A camera_info with distortion beside an image topic that is not `..._rect`: the images
    are used as they are (P's intrinsics), with a warning naming both topics; a rect topic
    gets none."""
    ts = typestore(2)
    P = np.array([[400.0, 0, 20, 0], [0, 400.0, 10, 0], [0, 0, 1, 0]])
    for topic in ("/cam0/image_raw", "/cam0/image_rect"):
        msgs = []
        for k in range(3):
            stamp = k * 10**8
            msgs.append((topic, "sensor_msgs/msg/Image", TIME_BASE_NS + stamp,
                         image_msg(ts, np.full((20, 40), k, np.uint8), stamp)))
            msgs.append(("/cam0/camera_info", "sensor_msgs/msg/CameraInfo", TIME_BASE_NS + stamp,
                         camera_info_msg(ts, P, (40, 20), stamp, d=[-0.28, 0.07, 0, 0, 0])))
        caplog.clear()
        with caplog.at_level("WARNING", logger="slam.datasets.rosbag"):
            seq = load_sequence("rosbag", write_bag(tmp_path / topic.replace("/", "_"), 2, msgs))
        assert np.allclose(seq.calibration.K, P[:, :3]) and len(seq) == 3
        flagged = [r.getMessage() for r in caplog.records if "does not look rectified" in
                   r.getMessage()]
        assert (len(flagged) == 1) == topic.endswith("raw"), flagged
        if flagged:
            assert "/cam0/camera_info" in flagged[0] and topic in flagged[0]


def test_importing_the_cli_loads_neither_rosbags_nor_rerun():
    code = ("import sys, slam.cli, slam.run, slam.datasets.rosbag, slam.datasets.factory as f;"
            "f.available_kinds();"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('rosbags', 'rerun')))")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True,
                         text=True, check=True, env={"PYTHONPATH": str(REPO)})
    assert out.stdout.strip() == "[]"
