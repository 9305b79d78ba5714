"""Pipeline checkpoints (slam/maps/checkpoint.py): a run SIGKILLed at random points, also
while a checkpoint is being written, and resumed each time ends with the poses and loops of
the uninterrupted run; damaged or foreign checkpoints and other configs are refused."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from slam.config import SlamConfig
from slam.datasets.factory import load_sequence
from slam.maps.checkpoint import (
    DELAY_ENV,
    FOLDER,
    CheckpointError,
    find_checkpoint,
    read_checkpoint,
)
from slam.run import run_sequence
from slam.run_folder import RunFolderError

REPO = Path(__file__).resolve().parents[1]
EVERY = 20


@pytest.fixture(scope="module")
def world(synthetic_tiny) -> Path:
    """conftest's synthetic_tiny: a 29 s lap (144 frames at 5 fps), then ~30 revisit frames."""
    return synthetic_tiny


@pytest.fixture(scope="module")
def config_yaml(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("ckpt_cfg") / "run.yaml"
    path.write_text("run:\n  progress: false\ndetector:\n  psi_s: 15.0\n")
    return path


def _cli(world: Path, out: Path, config: Path, *extra: str, delay: float = 0.0):
    env = {**os.environ, "PYTHONPATH": str(REPO), DELAY_ENV: str(delay)}
    cmd = [sys.executable, "-m", "slam.cli", "run", "kitti", str(world), "--out", str(out),
           "-c", str(config), *extra]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env,
                            cwd=REPO)


def _checkpoint_frame(out: Path) -> int | None:
    folder = find_checkpoint(out)
    try:
        return None if folder is None else json.loads((folder / "manifest.json").read_text())[
            "frame"]
    except (OSError, json.JSONDecodeError, KeyError):  # being renamed right now
        return None


def _wait(proc: subprocess.Popen, ready, what: str, timeout: float = 150.0) -> None:
    t0 = time.monotonic()
    while not ready():
        if proc.poll() is not None:
            raise AssertionError(f"the run ended before {what}:\n{proc.stdout.read().decode()}")
        if time.monotonic() - t0 > timeout:
            proc.kill()
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.005)


def _poses(out: Path, name: str) -> np.ndarray:
    return np.loadtxt(out / name)


@pytest.mark.slow
def test_sigkill_at_random_points_then_resume_gives_the_uninterrupted_run(
        world, config_yaml, tmp_path):
    ref = _cli(world, tmp_path / "ref", config_yaml)  # uninterrupted, beside the killed one
    out, rng = tmp_path / "killed", np.random.default_rng(13)
    # (checkpoint frame, how): kill at a random moment after that checkpoint, or while the
    # next one is being written (the write is held open DELAY_ENV seconds)
    plan = [(EVERY, "after"), (2 * EVERY, "writing"), (4 * EVERY, "after"),
            (6 * EVERY, "writing"), (8 * EVERY, "after")]
    resumed_from: list[int] = []
    proc = _cli(world, out, config_yaml, "--checkpoint-every", str(EVERY), delay=0.25)
    for frame, how in plan:
        _wait(proc, lambda f=frame: (_checkpoint_frame(out) or 0) >= f, f"checkpoint {frame}")
        if how == "writing":
            _wait(proc, lambda: any(out.glob(f".{FOLDER}.saving-*")), "a checkpoint write")
        else:
            time.sleep(rng.uniform(0.0, 0.3))  # somewhere in the frames after it
        writing = any(out.glob(f".{FOLDER}.saving-*"))
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        if how == "writing":
            assert writing  # killed inside the write: the previous checkpoint must do
        _, manifest = read_checkpoint(out)  # intact after every kill
        resumed_from.append(manifest["frame"])
        proc = _cli(world, out, config_yaml, "--checkpoint-every", str(EVERY), "--resume",
                    delay=0.25)
    assert proc.wait(timeout=300) == 0, proc.stdout.read().decode()
    assert ref.wait(timeout=300) == 0, ref.stdout.read().decode()
    print("resumed from frames", resumed_from)
    assert resumed_from == sorted(set(resumed_from))  # five different frames
    assert resumed_from[-1] == 8 * EVERY  # the last resume replays loops into the graph
    summary = json.loads((out / "summary.json").read_text())
    assert summary["resumed_from_frame"] == resumed_from[-1]
    for name in ("poses_corrected.txt", "poses_odometry.txt"):
        np.testing.assert_allclose(_poses(out, name), _poses(tmp_path / "ref", name),
                                   rtol=0, atol=1e-9)
    loops = (out / "loops.csv").read_text()
    assert loops == (tmp_path / "ref" / "loops.csv").read_text()
    from slam.loop_table import read_loops_csv

    rows = read_loops_csv(out / "loops.csv")  # accepted metric loops among them
    assert len(rows) > 5 and any(r.graph_accepted and r.method.startswith("stereo")
                                 for r in rows)
    hnsw = out / FOLDER / "detector" / "hnsw.bin"  # the detector map is checked too
    hnsw.write_bytes(hnsw.read_bytes()[:-100])
    with pytest.raises(CheckpointError, match="detector/hnsw.bin: size or checksum"):
        read_checkpoint(out)


def _quick(world: Path, out: Path, **kw) -> dict:
    """A fast in-process run: gt-noisy odometry, no detector, 30 frames."""
    cfg = SlamConfig()
    cfg.run.progress = False
    cfg.run.detect_loops = False
    cfg = kw.pop("config", cfg)
    return run_sequence("kitti", world, out, config=cfg, odometry="gt-noisy", max_frames=30,
                        **kw)


def test_resume_without_a_kill_and_bad_checkpoints_are_named(world, tmp_path):
    out = tmp_path / "run"
    first = _quick(world, out, checkpoint_every=7)
    assert first["checkpoints"]["n_written"] == 4  # frames 7, 14, 21, 28
    ref = _poses(out, "poses_corrected.txt")
    again = _quick(world, out, checkpoint_every=7, resume=True)
    assert again["resumed_from_frame"] == 28
    # the whole run's time and checkpoints: the first process's up to frame 28, then this one
    assert again["checkpoints"]["n_written_before_resume"] == 4
    assert again["checkpoints"]["n_written"] == 0  # frame 35 is past the 30 frames
    assert 0 < again["wall_time_before_resume_s"] <= first["wall_time_s"]
    assert first["checkpoints"]["n_written_before_resume"] == 0
    assert "wall_time_before_resume_s" not in first
    np.testing.assert_array_equal(_poses(out, "poses_corrected.txt"), ref)
    # fewer frames than the checkpoint holds: refused before the outputs are cleared
    cfg = SlamConfig()
    cfg.run.progress, cfg.run.detect_loops = False, False
    with pytest.raises(CheckpointError, match="past this run's 20 frames"):
        run_sequence("kitti", world, out, config=cfg, odometry="gt-noisy", max_frames=20,
                     resume=True)
    np.testing.assert_array_equal(_poses(out, "poses_corrected.txt"), ref)  # still there

    # another config: refused, naming the difference
    other = SlamConfig()
    other.run.progress, other.run.detect_loops = False, False
    other.graph.loop_batch_frames = 7
    with pytest.raises(CheckpointError, match="config.graph.loop_batch_frames"):
        _quick(world, out, config=other, resume=True)
    # a new run into a folder with a checkpoint: refused without --overwrite
    with pytest.raises(RunFolderError, match="--resume"):
        _quick(world, out, checkpoint_every=7)

    run_npz = out / FOLDER / "run.npz"
    data = run_npz.read_bytes()
    run_npz.write_bytes(data[: len(data) // 2])  # truncated
    with pytest.raises(CheckpointError, match="run.npz: size or checksum"):
        _quick(world, out, resume=True)
    run_npz.write_bytes(data)
    manifest = out / FOLDER / "manifest.json"
    manifest.write_text('{"format": "fildslam-detector-map", "version": 1}')  # foreign
    with pytest.raises(CheckpointError, match="manifest.json: not a fildslam-checkpoint"):
        _quick(world, out, resume=True)
    assert (out / "summary.json").is_file()  # nothing in --out was touched by a refusal

    with pytest.raises(CheckpointError, match="holds no checkpoint"):
        _quick(world, tmp_path / "empty", resume=True)


def test_lidar_odometry_resumes_by_replaying_its_scans(tmp_path):
    """kiss-icp's state cannot be read back: a resume replays the scans, and the run then
    matches the uninterrupted one (to 1e-9: kiss-icp itself jitters by ~1e-14 run to run)."""
    from slam.datasets.synthetic import make_sequence, write_kitti_layout

    world = write_kitti_layout(make_sequence(n_frames=30, seed=0, width=320, height=96,
                                             fps=5.0, lidar_azimuth_steps=450),
                               tmp_path / "lidar_world", workers=2)
    cfg = SlamConfig()
    cfg.run.progress, cfg.run.detect_loops = False, False

    def lidar(out, **kw):
        return run_sequence("kitti", world, out, config=cfg, odometry="lidar", **kw)

    lidar(tmp_path / "ref")
    lidar(tmp_path / "run", checkpoint_every=10, max_frames=24)  # "killed" after frame 20
    summary = lidar(tmp_path / "run", checkpoint_every=10, resume=True)
    assert summary["resumed_from_frame"] == 20
    for name in ("poses_odometry.txt", "poses_corrected.txt"):
        np.testing.assert_allclose(_poses(tmp_path / "run", name),
                                   _poses(tmp_path / "ref", name), rtol=0, atol=1e-9)
    state = np.load(tmp_path / "run" / FOLDER / "odometry.npz", allow_pickle=False)
    assert int(state["replay_frames"]) == 20  # no checkpoint at the last frame


def _steps(vo, frames, stereo: bool):
    free = not stereo and vo.config.scale_source == "free"
    return [vo.step(f.left, f.right, f.index) if stereo
            else vo.step(f.left, f.index, scale=None if free else 0.9) for f in frames]


@pytest.mark.parametrize("kind", ["stereo", "mono", "mono-free"])
def test_vo_state_dict_round_trip_continues_bit_for_bit(world, tmp_path, kind):
    from odometry.mono import MonoOdometry
    from odometry.stereo import StereoOdometry

    seq = load_sequence("kitti", world, sequence="00")
    frames = [seq[i] for i in range(24)]
    calib = seq.calibration

    def make():
        from odometry.config import MonoVOConfig

        if kind == "stereo":
            return StereoOdometry(calib.K, calib.baseline_m)
        return MonoOdometry(calib.K, MonoVOConfig(scale_source="free") if kind == "mono-free"
                            else None)

    a = make()
    _steps(a, frames[:14], kind == "stereo")
    np.savez(tmp_path / "vo.npz", **a.state_dict())
    with np.load(tmp_path / "vo.npz", allow_pickle=False) as data:
        state = {k: data[k] for k in data.files}
    b = make()
    b.load_state_dict(state)
    rest_a = _steps(a, frames[14:], kind == "stereo")
    rest_b = _steps(b, frames[14:], kind == "stereo")
    assert any(s.ok and s.n_inliers for s in rest_a)
    for sa, sb in zip(rest_a, rest_b, strict=True):
        np.testing.assert_array_equal(sa.T_prev_curr, sb.T_prev_curr)
        np.testing.assert_array_equal(sa.covariance, sb.covariance)
        assert (sa.ok, sa.reason, sa.n_inliers) == (sb.ok, sb.reason, sb.n_inliers)
    c = make()  # a fresh VO continuing from frame 14 without the state diverges
    fresh = _steps(c, frames[14:], kind == "stereo")
    assert not np.array_equal(fresh[1].T_prev_curr, rest_a[1].T_prev_curr)
    with pytest.raises(ValueError, match="missing"):
        make().load_state_dict({})


def test_vo_state_rig_offset_terms_must_fit_the_config():
    """A 3-term offset (with the roll, estimated) resumes; into a VO configured without the
    roll term it is an error naming the setting, not a silently dropped term."""
    from odometry.config import StereoVOConfig
    from odometry.stereo import StereoOdometry

    K = np.array([[400.0, 0, 320], [0, 400.0, 96], [0, 0, 1]])
    a = StereoOdometry(K, 0.5)
    a.window.c, a.window.offset_decision = np.array([1.0, 0.5, 0.8]), 1
    b = StereoOdometry(K, 0.5)
    b.load_state_dict(a.state_dict())
    np.testing.assert_array_equal(b.rig_offset, [1.0, 0.5, 0.8])
    no_roll = StereoOdometry(K, 0.5, StereoVOConfig(local_ba={"estimate_rig_roll": False}))
    with pytest.raises(ValueError, match="estimate_rig_roll"):
        no_roll.load_state_dict(a.state_dict())


def test_vo_state_keeps_the_rig_offset_probe():
    """A checkpoint taken while `auto` is still measuring the offset resumes the same probe."""
    from odometry.stereo import StereoOdometry

    K = np.array([[400.0, 0, 320], [0, 400.0, 96], [0, 0, 1]])
    a = StereoOdometry(K, 0.5)
    a.window.probe_sum, a.window.probe_windows = np.array([0.25, -0.5]), 2
    a.window.probe_sum_roll = np.array([0.3, -0.4, 0.7])
    b = StereoOdometry(K, 0.5)
    b.load_state_dict(a.state_dict())
    assert b.window.offset_status == "probing" and b.window.probe_windows == 2
    np.testing.assert_array_equal(b.window.probe_sum, [0.25, -0.5])
    np.testing.assert_array_equal(b.window.probe_sum_roll, [0.3, -0.4, 0.7])
    a.window.offset_decision = 1
    b.load_state_dict(a.state_dict())
    assert b.window.offset_status == "estimating"


def _answers():
    """Real detector answers, one with every stored field off its default (numpy scalars
    too), the temporal check's earlier query and one without any candidate."""
    from loopclosure.types import Candidate, LoopResult

    cands = [Candidate(np.int64(3), np.float32(0.8125), 41, 33),
             Candidate(7, 0.5 + 1e-12, 12, 0, "ransac skipped: below tau")]
    hit = LoopResult(
        query_index=np.int64(150), accepted=True, match_index=np.int64(3),
        similarity=np.float32(0.8125), n_inliers=33, candidates=cands, reason="",
        timings_ms={"global": 1.25, "ransac": np.float64(0.1 + 0.2)}, local_computed=False,
        deferred=[np.int64(3), 7], z_max=2.75, reference_inliers=61, tau=np.int64(24),
        n_inlier_cells=np.int64(9))
    before = LoopResult(query_index=149, accepted=False, match_index=2, similarity=0.75,
                        n_inliers=30, candidates=[Candidate(2, 0.75, 35, 30)],
                        reason="temporal check pending", n_inlier_cells=6)
    miss = LoopResult(query_index=151, accepted=False, match_index=None,
                      reason="no candidates", tau=30)
    return [before, hit, miss]


def test_detector_answers_round_trip_through_the_checkpoint_records():
    """records.json keeps what evaluate_results, candidate_pairs and the session split read
    of each answer (version 1 lost candidates, n_inlier_cells, tau, ...)."""
    from dataclasses import fields

    from loopclosure.config import DetectorConfig
    from slam.loop_table import candidate_pairs
    from slam.loops import evaluate_results
    from slam.maps.checkpoint import _LIVE_ONLY, _detection_from_json, _detection_json

    answers = _answers()
    text = json.dumps([_detection_json(r) for r in answers])  # plain JSON, as saved
    back = [_detection_from_json(d) for d in json.loads(text)]
    for a, b in zip(answers, back, strict=True):
        for f in fields(a):
            if f.name not in _LIVE_ONLY:
                assert getattr(b, f.name) == getattr(a, f.name), f.name
        assert b.n_inlier_cells == a.n_inlier_cells and b.tau == a.tau
        assert [vars(c) for c in b.candidates] == [vars(c) for c in a.candidates]
    for x, y in zip(candidate_pairs(answers), candidate_pairs(back), strict=True):
        np.testing.assert_array_equal(x, y)
    gt = np.zeros((152, 152), bool)
    gt[149, 2] = gt[2, 149] = gt[150, 3] = gt[3, 150] = True
    cfg = DetectorConfig(acceptance={"rule": "coverage", "min_inliers": 20, "min_cells": 4})
    scores = evaluate_results(back, gt, cfg)  # coverage: scored by n_inlier_cells
    assert scores == evaluate_results(answers, gt, cfg)
    assert scores["recall_at_100_precision"] == 0.5 and scores["tau_at_100_precision"] == 6


def test_older_checkpoint_version_is_refused_naming_it(tmp_path):
    folder = tmp_path / FOLDER
    folder.mkdir()
    (folder / "manifest.json").write_text(json.dumps(
        {"format": "fildslam-checkpoint", "version": 1, "frame": 7, "files": {}}))
    with pytest.raises(CheckpointError, match="checkpoint version 1, this fildslam reads "
                                              "version 2.*start the run again"):
        read_checkpoint(tmp_path)
