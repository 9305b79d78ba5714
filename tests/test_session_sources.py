"""A session map records its datasets' loader options (slam/maps/session.py): a `folder`
dataset given --fx/--fy/--cx/--cy, --baseline and --right reopens with that camera and its
right images, not a guessed focal length and no stereo; a map that cannot reopen the camera
it recorded (saved before the options were recorded, or a changed dataset) is refused."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import shared_path

from loopclosure.map_io import MapError
from slam.loops import open_sequence
from slam.maps.multisession import SessionPipeline
from slam.maps.session import load_session_map, save_session_map

N_FRAMES = 3
OPTIONS = {"fx": 700.0, "fy": 701.0, "cx": 600.5, "cy": 180.25, "baseline_m": 0.5}


def _folder(tmp_path: Path) -> Path:
    """The first KITTI seq1 frames as a plain left/right folder pair (symlinked images)."""
    src = shared_path("kitti_stereo_snippets", "seq1")
    for side in ("image_l", "image_r"):
        (tmp_path / "data" / side).mkdir(parents=True)
        for f in sorted((src / side).iterdir())[:N_FRAMES]:
            (tmp_path / "data" / side / f.name).symlink_to(f)
    return tmp_path / "data" / "image_l"


@pytest.fixture
def folder_map(tmp_path):
    from loopclosure.detector import LoopDetector
    from slam.config import SlamConfig

    left = _folder(tmp_path)
    # `right` relative: next to the image folder (the folder loader's rule), not the cwd
    options = {**OPTIONS, "right": Path("image_r"), "times": None}
    seq = open_sequence("folder", left, "00", **options)
    assert seq.calibration.baseline_m == 0.5 and seq[0].right is not None
    detector = LoopDetector(SlamConfig().detector, fps=seq.fps)
    for i in range(len(seq)):
        detector.add(seq[i].left, i)
    save_session_map(tmp_path / "map", detector, np.stack([np.eye(4)] * len(seq)), [],
                     "folder", left, "00", seq.calibration, options=options)
    return tmp_path / "map", left


def _expected_K() -> np.ndarray:
    return np.array([[OPTIONS["fx"], 0, OPTIONS["cx"]], [0, OPTIONS["fy"], OPTIONS["cy"]],
                     [0, 0, 1]])


def test_folder_map_reopens_with_its_loader_options(folder_map):
    folder, left = folder_map
    meta = json.loads((folder / "session.json").read_text())
    recorded = meta["sources"][0]["options"]
    assert recorded == {**OPTIONS, "right": str((left.parent / "image_r").resolve())}
    session = load_session_map(folder)
    session.check_sources()
    frame, source = session.frame(1)
    calib = session.dataset(source).calibration
    np.testing.assert_array_equal(calib.K, _expected_K())
    assert calib.baseline_m == 0.5 and frame.right is not None
    # what a cross-session loop's pose is computed with (`run --map`)
    pipeline = SimpleNamespace(index_offset=N_FRAMES, session=session)
    match, camera = SessionPipeline.match_frame(pipeline, 2)
    np.testing.assert_array_equal(camera.K, _expected_K())
    assert camera.baseline_m == 0.5 and match.right is not None


def _edit_source(folder: Path, edit) -> None:
    path = folder / "session.json"
    meta = json.loads(path.read_text())
    edit(meta["sources"][0])
    path.write_text(json.dumps(meta))


def test_map_without_recorded_options_is_refused_not_guessed(folder_map):
    """A map saved before the options were recorded reopens the folder with a guessed K and
    no right images: refused, naming the map, instead of wrong loop poses."""
    folder, _ = folder_map
    _edit_source(folder, lambda s: s.pop("options"))
    session = load_session_map(folder)
    assert session.sources[0].options == {}
    with pytest.raises(MapError, match="no loader options") as err:
        session.check_sources()
    assert str(folder) in str(err.value) and "baseline None" in str(err.value)


def test_map_whose_dataset_camera_changed_is_refused(folder_map):
    folder, _ = folder_map
    _edit_source(folder, lambda s: s["options"].update(fx=650.0))
    with pytest.raises(MapError, match="changed since"):
        load_session_map(folder).frame(0)


def test_json_options():
    from slam.maps.session import json_options

    out = json_options("folder", Path("/data/cam/image_l"),
                       {"fx": np.float64(700), "right": "image_r", "times": None,
                        "camera_file": Path("/abs/cam.yaml")})
    assert out == {"fx": 700.0, "right": str(Path("/data/cam/image_r").resolve()),
                   "camera_file": "/abs/cam.yaml"}
    assert isinstance(out["fx"], float)
    # a rosbag's `right` is a topic, not a file
    assert json_options("rosbag", Path("/b.bag"), {"right": "/cam1/image",
                                                  "T_cam_lidar": np.eye(4)}) == {
        "right": "/cam1/image", "T_cam_lidar": np.eye(4).tolist()}
    with pytest.raises(ValueError, match="dataset option odd"):
        json_options("folder", Path("/d"), {"odd": object()})
