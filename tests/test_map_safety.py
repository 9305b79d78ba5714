"""Session maps refuse what would lose data or give a wrong answer (slam/maps, slam/run.py):
a --save-map folder the map would replace as a whole, damaged session.json files, maps whose
detector or sources do not match their frames, a mono map asked for a metric pose, a new
session with another camera; and a refused run leaves the earlier run's outputs alone."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from conftest import shared_path

from loopclosure.map_io import MapError
from slam.loops import open_sequence
from slam.maps.relocalise import relocalise
from slam.maps.session import load_session_map, save_session_map
from slam.run import check_save_map_target, run_sequence

KITTI_K = {"fx": 718.856, "fy": 718.856, "cx": 607.1928, "cy": 185.2157}
MAP_FRAMES = (0, 4, 8, 12)  # KITTI 06 frames about 4 m apart


def _mono_folder(tmp_path: Path) -> Path:
    src = shared_path("kitti_stereo_snippets", "seq1", "image_l")
    left = tmp_path / "data" / "image_l"
    left.mkdir(parents=True)
    for k in MAP_FRAMES:
        (left / f"{k:06d}.png").symlink_to(src / f"{k:06d}.png")
    return left


@pytest.fixture(scope="module")
def mono_map(tmp_path_factory):
    """A map of four KITTI 06 left images opened as a folder with KITTI's K and no right
    camera: the detector finds places in it, but no pose has a metric scale."""
    from loopclosure.detector import LoopDetector
    from slam.config import SlamConfig

    tmp = tmp_path_factory.mktemp("mono_map")
    left = _mono_folder(tmp)
    seq = open_sequence("folder", left, "00", **KITTI_K)
    assert seq.calibration.baseline_m is None
    detector = LoopDetector(SlamConfig().detector, fps=seq.fps)
    for i in range(len(seq)):
        detector.add(seq[i].left, i)
    save_session_map(tmp / "map", detector, np.stack([np.eye(4)] * len(seq)), [], "folder",
                     left, "00", seq.calibration, options=KITTI_K)
    return tmp / "map", detector, (left, seq)


def test_mono_map_finds_the_place_but_gives_no_metric_pose(mono_map):
    folder, _detector, _seq = mono_map
    session = load_session_map(folder)
    query = cv2.imread(str(shared_path("kitti_stereo_snippets", "seq1", "image_l",
                                       "000010.png")), cv2.IMREAD_GRAYSCALE)
    res = relocalise(session, query, "000010.png")
    assert res.match_index == 2  # the place is found (frame 8) ...
    assert not res.found and "no metric scale" in res.reason  # ... a unit-length pose is not
    assert res.T_map_query is None


def test_save_map_target_is_refused_where_the_map_would_replace_other_files(tmp_path):
    out, data = tmp_path / "out", tmp_path / "data"
    data.mkdir()
    other = tmp_path / "thesis"
    other.mkdir()
    (other / "thesis.tex").write_text("years of work")
    with pytest.raises(ValueError, match="holds files that are not a session map"):
        check_save_map_target(other, out, data, overwrite=True)
    for target, what in ((out, "--out"), (tmp_path, "--out"), (data, "the dataset")):
        with pytest.raises(ValueError, match=f"is {what}"):
            check_save_map_target(target, out, data, overwrite=True)
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match="is a file"):
        check_save_map_target(tmp_path / "file", out, data, overwrite=True)
    old_map = tmp_path / "map"
    old_map.mkdir()
    (old_map / "session.json").write_text(json.dumps({"format": "fildslam-session-map",
                                                      "version": 3}))
    with pytest.raises(ValueError, match="holds a session map; pass --overwrite"):
        check_save_map_target(old_map, out, data, overwrite=False)
    check_save_map_target(old_map, out, data, overwrite=True)  # replacing a map is asked for
    check_save_map_target(out / "map", out, data, overwrite=False)  # inside --out: its own
    check_save_map_target(tmp_path / "new", out, data, overwrite=False)
    assert (other / "thesis.tex").read_text() == "years of work"


def test_refused_runs_leave_the_earlier_outputs(synthetic_tiny, tmp_path):
    out = tmp_path / "run"
    run_sequence("kitti", synthetic_tiny, out, odometry="gt-noisy", max_frames=5,
                 detect_loops=False, progress=False)
    before = sorted(p.name for p in out.iterdir())
    assert "summary.json" in before
    cases = [({"save_map": tmp_path / "m", "detect_loops": False}, "--save-map needs loop"),
             ({"save_map": out}, "is --out")]
    for kwargs, message in cases:
        with pytest.raises(ValueError, match=message):
            run_sequence("kitti", synthetic_tiny, out, odometry="gt-noisy", max_frames=5,
                         overwrite=True, progress=False, **kwargs)
        assert sorted(p.name for p in out.iterdir()) == before, kwargs


def test_damaged_session_json_is_named(tmp_path):
    path = tmp_path / "session.json"
    for text, message in (('{"format": ', "not valid JSON"),
                          ('{"format": "fildslam-session-map", "version": true}',
                           "session map version True"),
                          ('{"format": "other"}', "not a fildslam-session-map file")):
        path.write_text(text)
        with pytest.raises(MapError, match=message) as err:
            load_session_map(tmp_path)
        assert str(path) in str(err.value)


def test_maps_whose_detector_or_sources_do_not_match_their_frames(mono_map, tmp_path):
    folder, detector, (left, seq) = mono_map
    two_poses = np.stack([np.eye(4)] * 2)  # the detector holds frames 0 .. 3
    with pytest.raises(ValueError, match="the detector holds frame 3, past the map's 2 frames"):
        save_session_map(tmp_path / "m", detector, two_poses, [], "folder", left, "00",
                         seq.calibration, options=KITTI_K)
    assert not (tmp_path / "m").exists()
    copy = tmp_path / "shifted"
    import shutil

    shutil.copytree(folder, copy)
    meta = json.loads((copy / "session.json").read_text())
    meta["sources"][0]["first"] = 1  # frames 1..3 for poses 0..2
    (copy / "session.json").write_text(json.dumps(meta))
    with pytest.raises(MapError, match="source 0 covers map frames 1..4, expected to start"):
        load_session_map(copy)


def test_a_cross_session_loop_from_another_camera_is_solved_in_the_map_camera():
    """EuRoC img_0 -> img_1 (0.41 m, 37.5 deg, Vicon truth) with the query taken by another
    camera at the same pose (focal x 1.05, principal point moved, 780 x 500): the session
    pipeline maps the query into the map camera's pixels, and the loop pose is as good as
    with one camera (2.1 deg, 5.5 cm; the test_loop_pose bound: 3 deg, 15 cm). Solved in the
    map camera's K without the mapping (the earlier behaviour) the same pairs give an
    accepted pose 5.4 deg off."""
    from loopclosure.types import LoopResult
    from odometry.camera_change import camera_change, warp_image
    from odometry.geometry import se3_inverse
    from odometry.loop_matching import orb_fundamental_matches
    from odometry.loop_pose import estimate_loop_pose
    from slam.datasets.factory import load_sequence
    from slam.maps.multisession import SessionPipeline

    seq = load_sequence("euroc", shared_path("euroc_loop_pairs"))
    cal = seq.calibration
    fq, fm = seq[0], seq[1]
    truth = se3_inverse(fm.gt_pose) @ fq.gt_pose
    K_other = cal.K * [[1.05], [1.05], [1]] + [[0, 0, 10.0], [0, 0, -8.0], [0, 0, 0]]
    size_other = (780, 500)
    other_left = warp_image(fq.left, camera_change(cal.K, K_other), size_other)
    orb = orb_fundamental_matches(other_left, fm.left)  # the other camera's pixels
    loop = LoopResult(query_index=0, accepted=True, match_index=1, query_keypoints=orb.query,
                      match_keypoints=orb.match, F=orb.F)
    own = SimpleNamespace(K=K_other, image_size=size_other, T_cam_lidar=None)
    pipeline = SimpleNamespace(sequence=SimpleNamespace(calibration=own))
    query = dataclasses.replace(fq, left=other_left, right=None)
    mapped_query, mapped_loop = SessionPipeline.in_match_camera(pipeline, query, loop, cal)
    assert mapped_query.left.shape == fm.left.shape

    def pose(q_frame, lp_in, K):
        return estimate_loop_pose(0, 1, lp_in.query_keypoints, lp_in.match_keypoints, K,
                                  baseline_m=cal.baseline_m, match_left=fm.left,
                                  match_right=fm.right, query_left=q_frame.left, F=lp_in.F)

    def error(lp):
        dR = lp.T_match_query[:3, :3].T @ truth[:3, :3]
        angle = np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
        return angle, np.linalg.norm(lp.T_match_query[:3, 3] - truth[:3, 3])

    mapped = pose(mapped_query, mapped_loop, cal.K)
    assert mapped.ok, mapped.reason
    angle, dist = error(mapped)
    print(f"another camera, mapped: {angle:.2f} deg, {dist:.3f} m")
    assert angle < 3.0 and dist < 0.15
    unmapped = pose(query, loop, cal.K)
    assert unmapped.ok and error(unmapped)[0] > 4.0, (unmapped.reason, error(unmapped))
    # the same camera is left alone
    same = SimpleNamespace(sequence=SimpleNamespace(calibration=cal))
    assert SessionPipeline.in_match_camera(same, fq, loop, cal) == (fq, loop)
