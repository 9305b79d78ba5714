"""The `fildslam` CLI: config round trip, eval figures on real trajectories, clear errors."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest
import torch
import yaml
from conftest import shared_path
from typer.testing import CliRunner

from loopclosure.config import DetectorConfig
from slam.cli import app
from slam.config import SlamConfig
from slam.datasets.kitti import read_kitti_calib
from slam.trajectory import read_kitti_poses, read_tum_poses, write_kitti_poses

runner = CliRunner()


def test_dump_config_round_trips(tmp_path):
    res = runner.invoke(app, ["dump-config"])
    assert res.exit_code == 0, res.output
    path = tmp_path / "cfg.yaml"
    path.write_text(res.output)
    assert SlamConfig.from_yaml(path) == SlamConfig()
    data = yaml.safe_load(res.output)
    assert data["detector"]["psi_s"] == 40.0
    assert data["detector"]["n_neighbours"] == 5
    # the detector alone (`fildslam loops --config`) reads the same file's detector section
    assert DetectorConfig.from_yaml(path) == SlamConfig().detector


def test_bad_config_names_file_and_field(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("run:\n  odometry: sonar\n")
    res = runner.invoke(app, ["run", "kitti", str(tmp_path), "--out", str(tmp_path / "o"),
                              "--config", str(path)])
    assert res.exit_code == 2
    assert "bad.yaml" in res.output and "odometry" in res.output


def test_missing_dataset_is_a_clear_error(tmp_path):
    res = runner.invoke(app, ["run", "kitti", str(tmp_path / "nowhere"), "--out",
                              str(tmp_path / "o")])
    assert res.exit_code == 2
    assert "nowhere" in res.output


def test_eval_orbslam2_kitti00(tmp_path):
    root = shared_path("kitti00_trajectories")
    out = tmp_path / "eval.json"
    res = runner.invoke(app, ["eval", str(root / "KITTI_00_ORB.txt"),
                              str(root / "KITTI_00_gt.txt"), "--json", str(out)])
    assert res.exit_code == 0, res.output
    result = json.loads(out.read_text())
    assert abs(result["ate"]["se3"]["rmse"] - 1.30) <= 0.01
    assert abs(result["kitti"]["t_rel_percent"] - 0.70) <= 0.02
    assert "ate" in res.output.lower()


# ------------------------------------------------- issue 14: own data, bad input, CLI flags
SNIPPET_FRAMES = "8"


def _fails_cleanly(res, *words):
    """Exit code 2, an `error:` line naming every word, and no traceback."""
    assert res.exit_code == 2, res.output
    assert isinstance(res.exception, SystemExit), res.exception
    assert "error:" in res.output and "Traceback" not in res.output, res.output
    for word in words:
        assert word in res.output, (word, res.output)


def test_version_and_log_levels(tmp_path):
    res = runner.invoke(app, ["--version"])
    assert res.exit_code == 0 and res.output.startswith("fildslam ")
    for flags, level in (([], logging.WARNING), (["-v"], logging.INFO),
                         (["-vv"], logging.DEBUG), (["--quiet"], logging.ERROR)):
        res = runner.invoke(app, ["loops", "kitti", str(tmp_path / "nowhere"),
                                  "--out", str(tmp_path / "o"), *flags])
        assert res.exit_code == 2 and "nowhere" in res.output
        assert logging.getLogger().level == level, flags
    _fails_cleanly(runner.invoke(app, ["loops", "kitti", str(tmp_path), "--out",
                                       str(tmp_path / "o"), "-q", "-v"]), "--quiet")


def test_typo_in_any_config_section_names_file_and_field(tmp_path):
    sections = {"loop_pose": "min_point", "graph": "prior_rot_sigmaa", "lidar": "max_rang",
                "gt_noise": "sead", "dataset": "baseline", "mono_vo": "scale",
                "stereo_vo": "max_featurs", "run": "odometri", "detector": "psi"}
    for section, typo in sections.items():
        path = tmp_path / f"{section}.yaml"
        path.write_text(f"{section}:\n  {typo}: 1\n")
        res = runner.invoke(app, ["run", "kitti", str(tmp_path / "nowhere"), "--out",
                                  str(tmp_path / "o"), "--config", str(path)])
        _fails_cleanly(res, f"{section}.yaml", f"{section}.{typo}", "Extra inputs")
    path = tmp_path / "nested.yaml"
    path.write_text("graph:\n  outliers:\n    drift:\n      trans_per_mm: 1\n")
    _fails_cleanly(runner.invoke(app, ["run", "kitti", str(tmp_path), "--out",
                                       str(tmp_path / "o"), "--config", str(path)]),
                   "graph.outliers.drift.trans_per_mm")


def test_infinite_psi_is_a_config_error_before_the_run(tmp_path):
    path = tmp_path / "inf.yaml"
    path.write_text("detector:\n  psi_s: .inf\n")
    res = runner.invoke(app, ["run", "kitti", str(shared_path("kitti_stereo_snippets", "seq1")),
                              "--out", str(tmp_path / "o"), "--config", str(path)])
    _fails_cleanly(res, "inf.yaml", "detector.psi_s", "finite number")
    assert not (tmp_path / "o" / "summary.json").exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_cuda_device_on_cpu_torch_is_a_clear_error(tmp_path):
    path = tmp_path / "cuda.yaml"
    path.write_text("detector:\n  features:\n    device: cuda\n")
    res = runner.invoke(app, ["run", "kitti", str(shared_path("kitti_stereo_snippets", "seq1")),
                              "--out", str(tmp_path / "o"), "--config", str(path)])
    _fails_cleanly(res, "device 'cuda'", "no CUDA device", "'cpu'")
    assert not (tmp_path / "o" / "summary.json").exists()


def test_run_config_takes_a_preset_name_as_loops_does(tmp_path, monkeypatch):
    """`run --config xfeat` (the README's advice for another camera) is the preset's detector
    with every other section at its default; a YAML file of that name wins over the preset."""
    from loopclosure.presets import PRESETS, get_preset
    from slam.config import SlamConfig
    from slam.run import whole_run_config

    for name in PRESETS:
        cfg = whole_run_config(name)
        assert cfg.detector == get_preset(name)
        assert cfg.model_copy(update={"detector": SlamConfig().detector}) == SlamConfig()
    help_text = " ".join(runner.invoke(app, ["dump-config", "--help"]).output.split())
    assert all(name in help_text for name in PRESETS), help_text
    monkeypatch.chdir(tmp_path)
    (tmp_path / "xfeat").write_text("detector:\n  min_inliers: 77\n")
    assert whole_run_config("xfeat").detector.min_inliers == 77


def test_dump_config_unknown_preset():
    _fails_cleanly(runner.invoke(app, ["dump-config", "--preset", "nosuch"]),
                   "--preset", "'nosuch'", "realtime")


def test_synth_bad_options_fail_before_rendering(tmp_path):
    _fails_cleanly(runner.invoke(app, ["synth", str(tmp_path / "a"), "--frames", "0"]),
                   "--frames 0", "greater than or equal to 2")
    _fails_cleanly(runner.invoke(app, ["synth", str(tmp_path / "b"), "--width", "8"]),
                   "--width 8", "greater than or equal to 64")
    _fails_cleanly(runner.invoke(app, ["synth", str(tmp_path / "c"), "--revisit-shift", "9"]),
                   "--revisit-shift 9", "less than or equal to 5")
    (tmp_path / "file").write_text("x")
    _fails_cleanly(runner.invoke(app, ["synth", str(tmp_path / "file"), "--frames", "3"]),
                   str(tmp_path / "file"), "is a file")
    assert not any((tmp_path / n).exists() for n in "abc")


def test_synth_shows_progress(tmp_path):
    res = runner.invoke(app, ["synth", str(tmp_path / "w"), "--frames", "4", "--width", "64",
                              "--height", "32", "--no-lidar"])
    assert res.exit_code == 0, res.output
    assert "building the synthetic town" in res.output
    assert "render" in res.output and "4/4" in res.output  # the tqdm bar
    assert len(list((tmp_path / "w" / "sequences" / "00" / "image_0").iterdir())) == 4
    res = runner.invoke(app, ["synth", str(tmp_path / "q"), "--frames", "4", "--width", "64",
                              "--height", "32", "--no-lidar", "--quiet"])
    assert res.exit_code == 0 and "render" not in res.output
    # a second world into the same OUT used to mix its frames with the first one's
    small = ["--frames", "3", "--width", "64", "--height", "32", "--no-lidar", "-q"]
    _fails_cleanly(runner.invoke(app, ["synth", str(tmp_path / "w"), *small]),
                   "already holds a sequence", "--overwrite")
    res = runner.invoke(app, ["synth", str(tmp_path / "w"), *small, "--overwrite"])
    assert res.exit_code == 0, res.output
    assert len(list((tmp_path / "w" / "sequences" / "00" / "image_0").iterdir())) == 3
    _fails_cleanly(runner.invoke(app, ["synth", str(tmp_path / "p"), *small, "--photo-dir",
                                       str(tmp_path / "none")]), str(tmp_path / "none"))


@pytest.fixture()
def pose_pair(tmp_path):
    """(reference file, estimate file): a curved path and a copy with a growing offset."""
    n = 40
    ref = np.tile(np.eye(4), (n, 1, 1))
    ref[:, 0, 3] = np.sin(np.arange(n) / 5.0) * 10
    ref[:, 2, 3] = np.arange(n) * 1.0
    est = ref.copy()
    est[:, 1, 3] += np.linspace(0, 0.5, n) ** 2
    return (write_kitti_poses(tmp_path / "ref.txt", ref),
            write_kitti_poses(tmp_path / "est.txt", est))


def test_eval_takes_evo_order_and_named_options(tmp_path, pose_pair):
    ref, est = pose_pair
    outs = {}
    for name, args in {"positional": [str(ref), str(est)],
                       "named": ["--est", str(est), "--ref", str(ref)],
                       "ref_named": ["--ref", str(ref), str(est)],
                       "est_named": [str(ref), "--est", str(est)]}.items():
        out = tmp_path / name / "deep" / "eval.json"  # missing folders are created
        res = runner.invoke(app, ["eval", *args, "--json", str(out)])
        assert res.exit_code == 0, (name, res.output)
        outs[name] = json.loads(out.read_text())
        assert outs[name]["ground_truth"] == str(ref) and outs[name]["estimate"] == str(est)
    assert len({o["ate"]["se3"]["rmse"] for o in outs.values()}) == 1
    assert outs["positional"]["ate"]["se3"]["rmse"] > 0.01
    _fails_cleanly(runner.invoke(app, ["eval", str(ref)]), "need the reference and the estimate")
    _fails_cleanly(runner.invoke(app, ["eval", str(ref), str(est), "--ref", str(ref),
                                       "--est", str(est)]), "not both")
    _fails_cleanly(runner.invoke(app, ["eval", str(ref), str(est), "--json", str(tmp_path)]),
                   "is a folder")
    res = runner.invoke(app, ["eval", str(ref), str(est), "--quiet"])
    assert res.exit_code == 0 and res.output == ""


def test_out_that_is_a_file_fails_before_the_run(tmp_path):
    (tmp_path / "file").write_text("x")
    seq1 = shared_path("kitti_stereo_snippets", "seq1")
    res = runner.invoke(app, ["run", "kitti", str(seq1), "--out", str(tmp_path / "file")])
    _fails_cleanly(res, str(tmp_path / "file"), "is a file")
    assert "frame" not in res.output  # no progress bar: nothing ran


def test_run_scans_with_the_default_config_says_what_to_do(tmp_path):
    scans = shared_path("lidar_kaist03")
    _fails_cleanly(runner.invoke(app, ["run", "scans", str(scans), "--out", str(tmp_path / "a")]),
                   "lidar_kaist03", "loop detection needs images", "--no-loops",
                   "--odometry lidar")
    _fails_cleanly(runner.invoke(app, ["run", "scans", str(scans), "--out", str(tmp_path / "b"),
                                       "--no-loops"]),
                   "stereo odometry needs images", "--odometry lidar")
    res = runner.invoke(app, ["run", "scans", str(scans), "--out", str(tmp_path / "c"),
                              "--odometry", "lidar", "--no-loops", "--max-frames", "3", "-q"])
    assert res.exit_code == 0, res.output
    assert json.loads((tmp_path / "c" / "summary.json").read_text())["n_frames"] == 3


def test_folder_options_on_other_kinds_are_named(tmp_path):
    seq1 = shared_path("kitti_stereo_snippets", "seq1")
    _fails_cleanly(runner.invoke(app, ["run", "kitti", str(seq1), "--out", str(tmp_path / "o"),
                                       "--fx", "700", "--camera", "c.yaml"]),
                   "'kitti' does not take", "dataset.fx (--fx)", "dataset.camera (--camera)",
                   "'folder'")


def test_gt_loops_with_nothing_detected_still_exits_0(tmp_path):
    """A good run whose detector finds nothing: the PR plot is skipped with a log line."""
    seq1 = shared_path("kitti_stereo_snippets", "seq1")
    gt = tmp_path / "loops.npy"
    np.save(gt, np.zeros((51, 51), np.uint8))
    out = tmp_path / "o"
    res = runner.invoke(app, ["run", "kitti", str(seq1), "--out", str(out), "--gt-loops",
                              str(gt), "--max-frames", "4"])
    assert res.exit_code == 0, res.output
    assert "no PR plot" in res.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["pr_curve"]["precision"] == [] and summary["n_frames"] == 4
    assert not (out / "pr_curve.png").exists() and (out / "trajectory.png").is_file()


def _snippet_folder(tmp_path):
    """KITTI seq1 as a plain folder pair (symlinked images) plus its calib values."""
    src = shared_path("kitti_stereo_snippets", "seq1")
    for side in ("image_l", "image_r"):
        (tmp_path / "mine" / side).mkdir(parents=True)
        for f in sorted((src / side).iterdir()):
            (tmp_path / "mine" / side / f.name).symlink_to(f)
    calib = read_kitti_calib(src / "calib.txt")
    K = calib.P["P0"][:, :3]
    baseline = float(calib.camera_offset("P0")[0] - calib.camera_offset("P1")[0])
    return src, tmp_path / "mine", K, baseline


def _intrinsics(K: np.ndarray) -> list[str]:
    """--fx --fy --cx --cy at full precision."""
    values = (K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    return [x for name, v in zip(("--fx", "--fy", "--cx", "--cy"), values, strict=True)
            for x in (name, repr(float(v)))]


def test_folder_with_cli_intrinsics_matches_the_kitti_loader(tmp_path):
    """The same images as a `folder` dataset, intrinsics and baseline on the command line,
    give the `kitti` loader's trajectory; a config `dataset:` section does too, the
    command line winning over it (that run without the detector: no loop can occur in
    8 frames, psi = 40 s)."""
    src, mine, K, b = _snippet_folder(tmp_path)
    res = runner.invoke(app, ["run", "kitti", str(src), "--out", str(tmp_path / "kitti"),
                              "--max-frames", SNIPPET_FRAMES])
    assert res.exit_code == 0, res.output
    assert "invented times index / 10 Hz" in res.output  # the snippet has no times.txt
    cli = [*_intrinsics(K), "--baseline", repr(b)]
    res = runner.invoke(app, ["run", "folder", str(mine / "image_l"), "--right",
                              str(mine / "image_r"), *cli, "--out", str(tmp_path / "folder"),
                              "--max-frames", SNIPPET_FRAMES])
    assert res.exit_code == 0, res.output
    cfg = tmp_path / "mine.yaml"
    fx, fy, cx, cy = (float(v) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    cfg.write_text(f"dataset:\n  fx: {fx!r}\n  fy: {fy!r}\n  cx: {cx!r}\n  cy: {cy!r}\n"
                   f"  baseline_m: 0.2\n  right: {mine / 'image_r'}\n")
    res = runner.invoke(app, ["run", "folder", str(mine / "image_l"), "--config", str(cfg),
                              "--baseline", repr(b), "--out", str(tmp_path / "config"),
                              "--max-frames", SNIPPET_FRAMES, "--no-loops", "-q"])
    assert res.exit_code == 0 and res.output == "", res.output
    ref = {n: read_kitti_poses(tmp_path / "kitti" / n)
           for n in ("poses_odometry.txt", "poses_corrected.txt")}
    assert np.linalg.norm(ref["poses_odometry.txt"][-1, :3, 3]) > 3.0  # it moved
    for run in ("folder", "config"):
        for name, poses in ref.items():
            np.testing.assert_allclose(read_kitti_poses(tmp_path / run / name), poses,
                                       rtol=0, atol=1e-9, err_msg=f"{run}/{name}")
        summary = json.loads((tmp_path / run / "summary.json").read_text())
        assert summary["config"]["dataset"]["baseline_m"] == b


def test_folder_mono_without_poses_and_with_times(tmp_path):
    """Own camera, one folder, no ground truth: mono VO runs with the free scale, says so in
    summary.json, and the TUM files carry the times of --times."""
    _, mine, K, _ = _snippet_folder(tmp_path)
    times = tmp_path / "times.txt"
    stamps = 100.0 + 0.1 * np.arange(51) + 0.001 * np.sin(np.arange(51))
    times.write_text("".join(f"{float(t)!r}\n" for t in stamps))
    out = tmp_path / "o"
    res = runner.invoke(app, ["run", "folder", str(mine / "image_l"), "--odometry", "mono",
                              *_intrinsics(K), "--times", str(times),
                              "--no-loops", "--max-frames", "6", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "invented" not in res.output and "odometry scale: free" in res.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["odometry_scale"].startswith("free: no metric scale")
    assert summary["config"]["mono_vo"]["scale_source"] == "auto"
    stamps_out, poses = read_tum_poses(out / "poses_odometry_tum.txt")
    np.testing.assert_array_equal(stamps_out, stamps[:6])
    assert np.linalg.norm(poses[1, :3, 3]) == pytest.approx(1.0, abs=1e-9)  # the unit step
    # --save-map without loops is refused before the run, not after its last frame
    res = runner.invoke(app, ["run", "folder", str(mine / "image_l"), "--odometry", "mono",
                              *_intrinsics(K), "--no-loops", "--save-map", str(tmp_path / "m"),
                              "--max-frames", "6", "--out", str(tmp_path / "o2")])
    assert res.exit_code != 0 and "--save-map needs loop detection on" in res.output
    assert not (tmp_path / "o2" / "poses_odometry.txt").exists() and not (tmp_path / "m").exists()


def test_loops_warns_when_the_non_search_window_covers_every_query(tmp_path):
    """Keyframes in a folder without times: taken for 10 Hz, psi (40 s) covers all 12 frames
    and no query is searched, which the run says, naming the cure; --fps or --times with
    the keyframes' real rate make 2 of 12 searchable (window 10 frames) without a warning."""
    _src, folder, _K, _b = _snippet_folder(tmp_path)
    left = folder / "image_l"
    base = ["loops", "folder", str(left), "--max-frames", "12"]
    res = runner.invoke(app, [*base, "--out", str(tmp_path / "a")])
    assert res.exit_code == 0, res.output
    assert "only 0 of 12 queries can be searched" in res.output and "--times" in res.output
    assert json.loads((tmp_path / "a" / "summary.json").read_text())["searchable_queries"] == 0
    times = tmp_path / "times.txt"
    times.write_text("".join(f"{4.0 * i:.1f}\n" for i in range(51)))
    for name, extra in (("b", ["--fps", "0.25"]), ("c", ["--times", str(times)])):
        res = runner.invoke(app, [*base, *extra, "--out", str(tmp_path / name)])
        assert res.exit_code == 0, res.output
        assert "can be searched" not in res.output, name
        summary = json.loads((tmp_path / name / "summary.json").read_text())
        assert summary["searchable_queries"] == 2 and summary["fps"] == 0.25, name
        rows = (tmp_path / name / "loops.csv").read_text().splitlines()[1:]
        assert sum("database empty" not in r for r in rows) == 2, name  # what the FIFO did
    res = runner.invoke(app, ["loops", "kitti", str(_src), "--times", str(times), "--out",
                              str(tmp_path / "d")])
    assert res.exit_code != 0 and "does not take dataset.times (--times)" in res.output
    # a whole-run config is read as `run -c` reads it: its dataset section and run.max_frames
    cfg = tmp_path / "run.yaml"
    cfg.write_text("dataset:\n  fps: 0.25\nrun:\n  max_frames: 12\n")
    res = runner.invoke(app, ["loops", "folder", str(left), "-c", str(cfg), "--out",
                              str(tmp_path / "e")])
    assert res.exit_code == 0, res.output
    summary = json.loads((tmp_path / "e" / "summary.json").read_text())
    assert (summary["fps"], summary["n_frames"], summary["searchable_queries"]) == (0.25, 12, 2)


def test_output_paths_that_are_folders_fail_before_the_work(tmp_path):
    """--viz-save naming a folder used to fail in rerun after the models had loaded."""
    src = shared_path("kitti_stereo_snippets", "seq1")
    _fails_cleanly(runner.invoke(app, ["run", "kitti", str(src), "--out", str(tmp_path / "o"),
                                       "--viz-save", str(tmp_path), "--max-frames", "2"]),
                   "--viz-save", "is a folder")
    assert not (tmp_path / "o" / "poses_odometry.txt").exists()
