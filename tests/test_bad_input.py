"""Broken files give a DatasetError that names the file and says what is wrong."""

from __future__ import annotations

import re
import shutil
from contextlib import contextmanager

import cv2
import numpy as np
import pytest
from conftest import shared_path
from dataset_builders import fmt_row, write_kitti_tree, write_pcd

from slam.datasets import DatasetError, load_sequence
from slam.datasets.euroc import read_body_poses, read_sensor_yaml
from slam.datasets.images import read_grey
from slam.datasets.kitti import read_kitti_calib
from slam.datasets.loop_truth import load_loop_matrix
from slam.datasets.scans import read_kitti_bin, read_pcd, read_scan
from slam.trajectory import read_poses


@contextmanager
def raises_for(path, *words):
    """Expect a DatasetError whose message names `path` and contains all `words`."""
    with pytest.raises(DatasetError) as info:
        yield info
    msg = str(info.value)
    assert str(path) in msg, msg
    for word in words:
        assert word in msg, msg


def _seq(tmp_path):
    write_kitti_tree(tmp_path, n=3)
    return tmp_path / "sequences" / "00"


def test_calib_without_p0(tmp_path):
    seq = _seq(tmp_path)
    calib = seq / "calib.txt"
    calib.write_text(
        "\n".join(ln for ln in calib.read_text().splitlines() if not ln.startswith("P0:"))
    )
    with raises_for(calib, "no P0"):
        load_sequence("kitti", tmp_path)


def test_calib_row_with_wrong_count(tmp_path):
    calib = tmp_path / "calib.txt"
    calib.write_text("P0: 1 0 0 0 0 1 0 0 0 0 1\n")
    with raises_for(calib, "line 1", "P0", "expected 12", "got 11"):
        read_kitti_calib(calib)


def test_pose_row_with_11_numbers(tmp_path):
    _seq(tmp_path)
    poses = tmp_path / "poses" / "00.txt"
    rows = poses.read_text().splitlines()
    rows[1] = " ".join(rows[1].split()[:11])
    poses.write_text("\n".join(rows) + "\n")
    with raises_for(poses, "line 2", "12", "11"):
        load_sequence("kitti", tmp_path)


def test_nan_in_pose_file(tmp_path):
    _seq(tmp_path)
    poses = tmp_path / "poses" / "00.txt"
    rows = poses.read_text().splitlines()
    rows[2] = rows[2].replace(rows[2].split()[3], "nan", 1)
    poses.write_text("\n".join(rows) + "\n")
    with raises_for(poses, "line 3", "NaN"):
        load_sequence("kitti", tmp_path)
    tum = tmp_path / "p.tum"
    tum.write_text("0 0 0 0 0 0 0 1\n0.1 nan 0 0 0 0 0 1\n0.2 0 0 0 0 0 0 1\n")
    with raises_for(tum, "line 2", "NaN"):
        load_sequence("folder", tmp_path / "sequences" / "00" / "image_0", poses=tum)


def test_pose_count_mismatch(tmp_path):
    _seq(tmp_path)
    poses = tmp_path / "poses" / "00.txt"
    poses.write_text("\n".join(poses.read_text().splitlines()[:2]) + "\n")
    with raises_for(poses, "2 poses but 3 images"):
        load_sequence("kitti", tmp_path)


def test_times_count_mismatch(tmp_path):
    seq = _seq(tmp_path)
    (seq / "times.txt").write_text("0.0\n0.1\n")
    with raises_for(seq / "times.txt", "2 timestamps but 3 images"):
        load_sequence("kitti", tmp_path)


def test_unreadable_png(tmp_path):
    seq = _seq(tmp_path)
    bad = seq / "image_0" / "000001.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n" + b"garbage" * 10)
    s = load_sequence("kitti", tmp_path)  # construction reads only frame 0
    assert s[0].left.shape == (24, 40)
    with raises_for(bad, "unreadable or corrupt image"):
        s[1]
    with raises_for(tmp_path / "none.png", "not found"):
        read_grey(tmp_path / "none.png")


def test_missing_image_folder(tmp_path):
    seq = _seq(tmp_path)
    shutil.rmtree(seq / "image_0")
    with raises_for(seq / "image_0", "image folder not found"):
        load_sequence("kitti", tmp_path)
    with raises_for(tmp_path / "nowhere", "image folder not found"):
        load_sequence("folder", tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with raises_for(tmp_path / "empty", "no image files"):
        load_sequence("folder", tmp_path / "empty")


def test_right_images_do_not_match(tmp_path):
    seq = _seq(tmp_path)
    (seq / "image_1" / "000002.png").unlink()
    with raises_for(seq / "image_1", "do not match"):
        load_sequence("kitti", tmp_path)


def test_truncated_bin(tmp_path):
    seq = _seq(tmp_path)
    scan = seq / "velodyne" / "000002.bin"
    scan.write_bytes(scan.read_bytes()[:-6])
    with raises_for(scan, "not a multiple of 16"):
        read_kitti_bin(scan)
    s = load_sequence("kitti", tmp_path)
    with raises_for(scan, "truncated"):
        s[2]


def test_pcd_unknown_field_layout(tmp_path):
    data = np.zeros(4, dtype=[("a", "<f4"), ("b", "<f4"), ("c", "<f4")])
    no_xyz = tmp_path / "abc.pcd"
    write_pcd(no_xyz, [("a", "F", 4), ("b", "F", 4), ("c", "F", 4)], data)
    with raises_for(no_xyz, "unknown PCD field layout", "no x/y/z"):
        read_scan(no_xyz)
    odd = tmp_path / "odd.pcd"
    odd.write_text(
        "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F X\nCOUNT 1 1 1\n"
        "WIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA ascii\n1 2 3\n"
    )
    with raises_for(odd, "unknown PCD field layout", "'z'"):
        read_pcd(odd)
    short = tmp_path / "short.pcd"
    short.write_text(
        "VERSION 0.7\nFIELDS x y z\nSIZE 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
        "WIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA ascii\n1 2 3\n"
    )
    with raises_for(short, "unknown PCD field layout", "2 SIZE"):
        read_pcd(short)


def test_pcd_truncated_compressed_and_bad_ascii(tmp_path):
    xyz = np.ones(10, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    fields = [("x", "F", 4), ("y", "F", 4), ("z", "F", 4)]
    cut = tmp_path / "cut.pcd"
    write_pcd(cut, fields, xyz)
    cut.write_bytes(cut.read_bytes()[:-5])
    with raises_for(cut, "truncated binary PCD"):
        read_pcd(cut)
    comp = tmp_path / "comp.pcd"
    write_pcd(comp, fields, xyz, mode="binary_compressed")
    with raises_for(comp, "binary_compressed"):
        read_pcd(comp)
    rows = tmp_path / "rows.pcd"
    write_pcd(rows, fields, xyz, mode="ascii")
    rows.write_text(rows.read_text().replace("POINTS 10", "POINTS 11"))
    with raises_for(rows, "header says 11 points"):
        read_pcd(rows)
    with raises_for(tmp_path / "x.ply", "unknown scan format"):
        read_scan(tmp_path / "x.ply")


def test_euroc_bad_yaml_and_poses(tmp_path):
    src = shared_path("euroc_loop_pairs")
    bad = tmp_path / "sensorLeft.yaml"
    bad.write_text(src.joinpath("sensorLeft.yaml").read_text().replace("intrinsics:", "intr:"))
    with raises_for(bad, "missing key 'intrinsics'"):
        read_sensor_yaml(bad)
    fish = tmp_path / "fish.yaml"
    fish.write_text(
        src.joinpath("sensorLeft.yaml").read_text().replace("radial-tangential", "equidistant")
    )
    with raises_for(fish, "unsupported distortion_model"):
        read_sensor_yaml(fish)
    poses = tmp_path / "body_poses_tum.txt"
    poses.write_text("img_0 1403715386762142976 1 2 3 0.5 0.5 0.5 0.9\n")
    with raises_for(poses, "line 1", "quaternion"):
        read_body_poses(poses)
    for name in ("left_img_0.png", "right_img_0.png", "sensorLeft.yaml", "sensorRight.yaml"):
        shutil.copy(src / name, tmp_path / name)
    poses.write_text("img_7 1403715386762142976 1 2 3 0 0 0 1\n")
    with raises_for(poses, "no pose for image stem", "img_0"):
        load_sequence("euroc", tmp_path)
    poses.unlink()
    cv2.imwrite(str(tmp_path / "left_img_0.png"), np.zeros((10, 10), np.uint8))
    s = load_sequence("euroc", tmp_path)
    with raises_for(tmp_path / "left_img_0.png", "752x480"):
        s[0]


def test_bad_loop_ground_truth(tmp_path):
    np.save(tmp_path / "rect.npy", np.zeros((3, 4), np.uint8))
    with raises_for(tmp_path / "rect.npy", "square"):
        load_loop_matrix(tmp_path / "rect.npy")
    np.save(tmp_path / "two.npy", np.full((3, 3), 2, np.uint8))
    with raises_for(tmp_path / "two.npy", "0 or 1"):
        load_loop_matrix(tmp_path / "two.npy")
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("3 1\n")
    with raises_for(pairs, "needs n_frames"):
        load_loop_matrix(pairs)
    pairs.write_text("3 1\n9 2\n")
    with raises_for(pairs, "line 2", "(9, 2)"):
        load_loop_matrix(pairs, n_frames=5)
    v73 = tmp_path / "v73.mat"
    v73.write_bytes(b"MATLAB 7.3 MAT-file".ljust(512, b" ") + b"\x89HDF\r\n\x1a\n" + bytes(64))
    with raises_for(v73, "v7.3"):
        load_loop_matrix(v73)


def test_scans_pose_file_too_short(tmp_path):
    scans = tmp_path / "Scans"
    scans.mkdir()
    np.zeros((5, 4), np.float32).tofile(scans / "000004.bin")
    eye = fmt_row(np.eye(4)[:3].ravel())
    (tmp_path / "poses.txt").write_text("\n".join([eye] * 3) + "\n")
    with raises_for(tmp_path / "poses.txt", "3 pose rows", "needs row 4"):
        load_sequence("scans", tmp_path)


# --------------------------------------------------------------- issue 14: unclear cases


@pytest.mark.parametrize("p1_03", [0.0, 386.1448])
def test_zero_or_negative_baseline_names_calib_and_p1(tmp_path, p1_03):
    seq = _seq(tmp_path)
    calib = seq / "calib.txt"
    rows = calib.read_text().splitlines()
    p1 = rows[1].split()
    assert p1[0] == "P1:"
    p1[4] = f"{p1_03:.6e}"  # P1[0, 3] = -fx * baseline
    rows[1] = " ".join(p1)
    calib.write_text("\n".join(rows) + "\n")
    with raises_for(calib, "P1", "baseline", "must be positive"):
        load_sequence("kitti", tmp_path)


def test_dangling_image_symlink_names_the_file(tmp_path):
    seq = _seq(tmp_path)
    left = seq / "image_0" / "000001.png"
    left.unlink()
    left.symlink_to(tmp_path / "gone" / "000001.png")
    with raises_for(left, "dangling symlink", "gone"):  # not the right folder
        load_sequence("kitti", tmp_path)
    with raises_for(left, "dangling symlink"):
        load_sequence("folder", seq / "image_0", right=seq / "image_1")


def test_decreasing_times_names_file_and_line(tmp_path):
    seq = _seq(tmp_path)
    times = seq / "times.txt"
    times.write_text("# seconds\n0.0\n0.2\n0.1\n")
    with raises_for(times, "line 4", "0.1", "earlier", "0.2"):
        load_sequence("kitti", tmp_path)
    with raises_for(times, "line 4", "earlier"):
        load_sequence("folder", seq / "image_0", times=times)
    tum = tmp_path / "p.tum"
    tum.write_text("0.0 0 0 0 0 0 0 1\n0.2 0 0 0 0 0 0 1\n0.1 0 0 0 0 0 0 1\n")
    with raises_for(tum, "line 3", "earlier"):
        load_sequence("folder", seq / "image_0", poses=tum)
    times.write_text("0.0\n0.1\n0.1\n")  # a repeated frame time is allowed
    assert load_sequence("kitti", tmp_path).timestamps.tolist() == [0.0, 0.1, 0.1]
    # a pose file's is not: nearest-stamp association would give both poses one partner
    tum.write_text("0.0 0 0 0 0 0 0 1\n0.1 0 0 0 0 0 0 1\n0.1 1 0 0 0 0 0 1\n")
    with raises_for(tum, "line 3", "repeats"):
        read_poses(tum)


def test_poses_txt_that_is_a_folder(tmp_path):
    seq = _seq(tmp_path)
    (seq / "poses.txt").mkdir()  # snippet layout: SEQ/poses.txt
    with raises_for(seq / "poses.txt", "is a folder"):
        load_sequence("kitti", seq)
    with raises_for(seq / "poses.txt", "not a file"):
        load_sequence("folder", seq / "image_0", poses=seq / "poses.txt")
    shutil.rmtree(tmp_path / "poses")
    (tmp_path / "poses" / "00.txt").mkdir(parents=True)  # odometry layout: poses/XX.txt
    with raises_for(tmp_path / "poses" / "00.txt", "is a folder"):
        load_sequence("kitti", tmp_path)


def test_folder_options_name_the_field(tmp_path):
    seq = _seq(tmp_path)
    for kwargs, name in (({"fx": 0.0}, "fx (--fx)"), ({"fy": -3.0}, "fy (--fy)"),
                         ({"baseline_m": -0.5}, "baseline (--baseline"),
                         ({"fps": 0.0}, "fps (--fps)"), ({"cx": float("nan")}, "cx (--cx)")):
        with pytest.raises(ValueError, match=re.escape(name)):
            load_sequence("folder", seq / "image_0", **kwargs)
    times = seq / "times.txt"
    times.write_text("0.0\n0.1\n")
    with raises_for(times, "2 timestamps but 3 images"):
        load_sequence("folder", seq / "image_0", times=times)


def test_bad_camera_yaml_names_file_and_key(tmp_path):
    seq = _seq(tmp_path)
    cam = tmp_path / "camchain.yaml"
    cam.write_text("cam0:\n  camera_model: pinhole\n  intrinsics: [700, 700, 20, 12]\n"
                   "  distortion_model: equidistant\n  distortion_coeffs: [-0.28, 0.07, 0, 0]\n"
                   "  resolution: [40, 24]\n")
    with raises_for(cam, "cam0.distortion_model 'equidistant'", "undistort the images first"):
        load_sequence("folder", seq / "image_0", camera_file=cam)
    cam.write_text("cam0:\n  intrinsics: [700, 700, 20, 12]\n  distortion_coeffs: [-0.28, "
                   "0.07, 0, 0]\n")
    with raises_for(cam, "resolution is needed to undistort"):
        load_sequence("folder", seq / "image_0", camera_file=cam)
    cam.write_text("cam0:\n  intrinsics: [700, 700, 20, 12]\n  distortion_coeffs: [-0.28, "
                   "0.07, 0]\n  resolution: [40, 24]\n")
    with raises_for(cam, "cam0.distortion_coeffs must be 4, 5 or 8"):
        load_sequence("folder", seq / "image_0", camera_file=cam)
    cam.write_text("cam0:\n  intrinsics: [700, 700, 20, 12]\n  distortion_coeffs: [-0.28, "
                   "0.07, 0, 0]\n  resolution: [40, 24]\n")
    with raises_for(cam, "--fx cannot override", "undistorts"):
        load_sequence("folder", seq / "image_0", camera_file=cam, fx=650.0)
    cam.write_text("Camera.fx: 700\nCamera.fy: 700\nCamera.cx: 20\nCamera.cy: 12\n"
                   "Camera.k1: -0.28\nCamera.k2: 0.07\nCamera.p1: 0\nCamera.p2: 0\n")
    with raises_for(cam, "Camera.k1/k2/p1/p2", "undistort / rectify the images first"):
        load_sequence("folder", seq / "image_0", camera_file=cam)
    cam.write_text("cam0:\n  intrinsics: [700, 700, 20, 12]\n  resolution: [640, 480]\n")
    with raises_for(cam, "640x480", "40x24"):
        load_sequence("folder", seq / "image_0", camera_file=cam)
    cam.write_text("cam0:\n  intrinsics: [700, 700, 20, 12]\ncam1:\n  intrinsics: [700, 700, "
                   "20, 12]\n  T_cn_cnm1: [[1, 0, 0, 0.5], [0, 1, 0, 0], [0, 0, 1, 0], "
                   "[0, 0, 0, 1]]\n")
    with raises_for(cam, "baseline -0.5", "not positive"):
        load_sequence("folder", seq / "image_0", camera_file=cam)
    cam.write_text("fx: 700\n")
    with raises_for(cam, "no camera found", "Kalibr"):
        load_sequence("folder", seq / "image_0", camera_file=cam)
    cam.write_text("Camera.fx: 700\nCamera.fy: 700\nCamera.cx: 20\n")
    with raises_for(cam, "missing key 'Camera.cy'"):
        load_sequence("folder", seq / "image_0", camera_file=cam)
    with raises_for(tmp_path / "none.yaml", "camera yaml not found"):
        load_sequence("folder", seq / "image_0", camera_file=tmp_path / "none.yaml")


# ------------------------------------------------- silent wrong answers found in review


def test_truncated_jpeg_is_refused_not_greyed(tmp_path):
    """OpenCV decodes a JPEG cut short and greys the missing rows; the loaders refuse it."""
    from slam.datasets.ros_messages import MessageError, decode_compressed

    image = (np.arange(120 * 160) % 251).astype(np.uint8).reshape(120, 160)
    _ok, data = cv2.imencode(".jpg", image)
    whole = tmp_path / "whole.jpg"
    whole.write_bytes(data.tobytes())
    assert read_grey(whole).shape == (120, 160)
    cut = tmp_path / "cut.jpg"
    cut.write_bytes(data.tobytes()[: data.size // 3])
    assert cv2.imread(str(cut), cv2.IMREAD_GRAYSCALE) is not None  # what OpenCV alone does
    with raises_for(cut, "truncated JPEG"):
        read_grey(cut)

    class Msg:
        format = "mono8; jpeg compressed"
        data = np.frombuffer(cut.read_bytes(), np.uint8)  # as rosbags gives it

    with pytest.raises(MessageError, match="truncated JPEG"):
        decode_compressed(Msg())


def test_scans_with_a_missing_unnumbered_scan_are_refused(tmp_path):
    """Rows follow the sorted scans when their names are not frame numbers: one scan missing
    would shift every later pose, so the row count must match."""
    scans = tmp_path / "Scans"
    scans.mkdir()
    for k in (0, 1, 2, 4):
        np.zeros((5, 4), np.float32).tofile(scans / f"kf_{k:06d}.bin")
    eye = fmt_row(np.eye(4)[:3].ravel())
    (tmp_path / "poses.txt").write_text("\n".join([eye] * 5) + "\n")
    with raises_for(tmp_path / "poses.txt", "5 pose rows for 4 scans", "not frame numbers"):
        load_sequence("scans", tmp_path)
    (tmp_path / "poses.txt").write_text("\n".join([eye] * 4) + "\n")
    assert len(load_sequence("scans", tmp_path)) == 4


def test_camera_files_with_mirroring_or_malformed_values(tmp_path):
    src = shared_path("euroc_loop_pairs")
    left = src.joinpath("sensorLeft.yaml").read_text()
    for name, text, words in (
        ("neg.yaml", left.replace("intrinsics: [", "intrinsics: [-"), ("positive focal",)),
        ("res.yaml", re.sub(r"resolution: \[[^\]]*\]", "resolution: [752]", left),
         ("resolution", "[width, height]")),
        ("dist.yaml", re.sub(r"distortion_coefficients: \[[^,]*,",
                             "distortion_coefficients: [abc,", left),
         ("distortion_coefficients",)),
    ):
        bad = tmp_path / name
        bad.write_text(text)
        with raises_for(bad, *words):
            read_sensor_yaml(bad)
    for name in ("left_img_0.png", "right_img_0.png"):
        shutil.copy(src / name, tmp_path / name)
    (tmp_path / "sensorLeft.yaml").write_text(src.joinpath("sensorRight.yaml").read_text())
    (tmp_path / "sensorRight.yaml").write_text(left)  # swapped: the baseline turns negative
    with raises_for(tmp_path, "baseline", "not positive", "swapped"):
        load_sequence("euroc", tmp_path)
    seq = _seq(tmp_path / "k")
    cam = tmp_path / "orb.yaml"
    cam.write_text("Camera.fx: .nan\nCamera.fy: 700\nCamera.cx: 20\nCamera.cy: 12\n")
    with raises_for(cam, "finite with positive focal lengths"):
        load_sequence("folder", seq / "image_0", camera_file=cam)
    cam.write_text("cam0:\n  intrinsics: [700, 700, 20, 12]\n  resolution: [40]\n")
    with raises_for(cam, "cam0.resolution"):
        load_sequence("folder", seq / "image_0", camera_file=cam)


def test_euroc_ground_truth_out_of_order_names_the_row(tmp_path):
    from slam.datasets.euroc import interpolate_ground_truth

    gt = tmp_path / "data.csv"
    gt.write_text("#timestamp,px,py,pz,qw,qx,qy,qz\n"
                  "100,0,0,0,1,0,0,0\n300,1,0,0,1,0,0,0\n200,2,0,0,1,0,0,0\n")
    with raises_for(gt, "row 3", "earlier than the one before it"):
        interpolate_ground_truth(gt, np.array([150], np.int64))


def test_damaged_loops_csv_rows_are_refused(tmp_path):
    from slam.loop_table import LoopRow, read_loops_csv, write_loops_csv

    T = np.eye(4)
    T[:3, 3] = (1.0, 2.0, 3.0)
    path = tmp_path / "loops.csv"
    write_loops_csv(path, [LoopRow(query=5, match=1, similarity=0.8, inliers=40,
                                   T_match_query=T, sigmas=np.full(6, 0.01))])
    back = read_loops_csv(path)[0]
    np.testing.assert_array_equal(back.T_match_query, T)
    header, row = path.read_text().splitlines()
    cols = header.split(",")
    for column, value, words in (("T_mq_03", "", "11 of the 12 T_mq_*"),
                                 ("sigma_tx", "nan", "'sigma_tx' has 'nan'"),
                                 ("similarity", "inf", "'similarity'"),
                                 ("query", "", "'query' is empty")):
        cells = row.split(",")
        cells[cols.index(column)] = value
        path.write_text(header + "\n" + ",".join(cells) + "\n")
        with pytest.raises(ValueError, match=re.escape(words)):
            read_loops_csv(path)


def test_config_files_that_would_be_read_wrongly_are_named(tmp_path, caplog):
    """One reader for every config file (loopclosure/files.py): a key given twice (the last
    one won: a pasted `detector:` section dropped the first), a file that is not UTF-8, and
    an empty one (all defaults: said, not silent); `loops` checks every section of a
    whole-run file as `run` does."""
    import logging

    from loopclosure.config import DetectorConfig
    from slam.config import SlamConfig
    from slam.loops import _resolve_config

    twice = tmp_path / "twice.yaml"
    twice.write_text("detector:\n  min_inliers: 40\n  min_inliers: 50\n")
    raises_for_call = [(SlamConfig.from_yaml, "'min_inliers' appears twice"),
                       (DetectorConfig.from_yaml, "'min_inliers' appears twice")]
    for read, words in raises_for_call:
        with pytest.raises(ValueError, match=words) as err:
            read(twice)
        assert str(twice) in str(err.value) and "line 3" in str(err.value)
    binary = tmp_path / "bin.yaml"
    binary.write_bytes(b"\xff\xfe\x00bad")
    for read in (SlamConfig.from_yaml, DetectorConfig.from_yaml):
        with pytest.raises(ValueError, match="not a UTF-8 text file") as err:
            read(binary)
        assert str(binary) in str(err.value)
    empty = tmp_path / "empty.yaml"
    empty.write_text("# nothing set yet\n")
    with caplog.at_level(logging.WARNING):
        assert SlamConfig.from_yaml(empty) == SlamConfig()
    assert "is empty: every setting stays at its default" in caplog.text
    merged = tmp_path / "merge.yaml"  # merge keys still work, and may be overridden
    merged.write_text("base: &b {min_inliers: 40, psi_s: 20.0}\ndetector:\n  <<: *b\n"
                      "  min_inliers: 45\n")
    with pytest.raises(ValueError, match="base"):  # not a section: refused by the model
        SlamConfig.from_yaml(merged)
    assert DetectorConfig.model_validate(
        DetectorConfig.read_yaml_mapping(merged)["detector"]).min_inliers == 45
    merged.write_text("detector: &b {min_inliers: 40, psi_s: 20.0}\nrun: {max_frames: 9}\n")
    assert SlamConfig.from_yaml(merged).detector.min_inliers == 40
    typo = tmp_path / "typo.yaml"  # a detector section beside a misspelt one
    typo.write_text("detector:\n  min_inliers: 40\ngrahp: {}\n")
    with pytest.raises(ValueError, match="grahp"):
        _resolve_config(str(typo))
    graph_only = tmp_path / "graph.yaml"  # a whole-run file without detector/dataset/run
    graph_only.write_text("graph:\n  optimize_every: 2\n")
    assert _resolve_config(str(graph_only))[0] == DetectorConfig()
