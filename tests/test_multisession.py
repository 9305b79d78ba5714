"""Multi-session (`run --map`): the synthetic world's first lap as a saved map and the rest
of the sequence as a second session against it; the two KITTI snippets (different places) as
two sessions; a map whose dataset is gone."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import shared_path
from typer.testing import CliRunner

from loopclosure.map_io import MapError
from slam.backend.sessions import max_clique
from slam.cli import app
from slam.config import SlamConfig
from slam.datasets.factory import load_sequence
from slam.datasets.kitti import link_kitti_slice
from slam.maps.relocalise import relocalise
from slam.maps.session import load_session_map, save_session_map
from slam.metrics import ate
from slam.run import run_sequence
from slam.trajectory import read_kitti_poses

runner = CliRunner()


def first_lap(world: Path) -> int:
    """Frames of the world's first lap (its circuit phase, from synthetic.json): the map of
    the two-session test; the rest of the sequence is its revisit."""
    meta = json.loads((Path(world) / "sequences" / "00" / "synthetic.json").read_text())
    return int(meta["circuit_frames"])


def _config() -> SlamConfig:
    cfg = SlamConfig()
    cfg.detector.psi_s = 15.0  # the world's loop truth uses a 15 s gap
    cfg.run.progress = False
    return cfg


@pytest.fixture(scope="module")
def cnn_memo():
    """The three runs below see the same frames: each frame's CNN features are computed once
    (keyed by the image bytes; the extractor is deterministic, so results are unchanged)."""
    import hashlib

    from loopclosure.features.extractor import FeatureExtractor

    memo: dict = {}
    originals = {name: getattr(FeatureExtractor, name)
                 for name in ("extract_global", "extract_local")}

    def cached(name):
        def method(self, image):
            img = np.ascontiguousarray(image)
            key = (name, self.cfg.model_dump_json(), img.shape,
                   hashlib.blake2b(img.tobytes(), digest_size=16).digest())
            if key not in memo:
                memo[key] = originals[name](self, image)
            return memo[key]
        return method

    with pytest.MonkeyPatch.context() as mp:
        for name in originals:
            mp.setattr(FeatureExtractor, name, cached(name))
        yield memo


@pytest.fixture(scope="module")
def two_sessions(synthetic_small, tmp_path_factory, cnn_memo):
    """The whole sequence as one session, the first lap as a map, the rest run against it
    with --save-map."""
    out = tmp_path_factory.mktemp("multisession")
    split = first_lap(synthetic_small)
    single = run_sequence("kitti", synthetic_small, out / "single", config=_config(),
                          odometry="gt-noisy")
    run_sequence("kitti", synthetic_small, out / "first", config=_config(),
                 odometry="gt-noisy", max_frames=split, save_map=out / "map")
    part = link_kitti_slice(Path(synthetic_small), out / "part2", split, 360)
    (part / "loops").mkdir()  # the session's own loop truth: scored beside the session block
    gt = np.load(Path(synthetic_small) / "loops" / "00.npy")
    np.save(part / "loops" / "00.npy", gt[split:360, split:360])
    other = _config()
    other.detector.min_inliers += 7  # not used: a session on a map runs the map's detector
    second = run_sequence("kitti", part, out / "second", config=other, odometry="gt-noisy",
                          map_dir=out / "map", save_map=out / "merged")
    return out, single, second, split


@pytest.mark.slow
def test_second_session_is_placed_on_the_map(two_sessions, synthetic_small):
    out, single, second, split = two_sessions
    ms = second["multisession"]  # kept beside the loop scores (once overwritten by them)
    # the summary records the detector that ran: the map's, not the config's ignored one
    assert second["config"]["detector"] == _config().detector.model_dump(mode="json")
    assert second["n_gt_queries"] >= 0 and "recall_at_100_precision" in second
    print(json.dumps({k: v for k, v in ms.items() if k != "T_map_session"}))
    assert ms["linked"] and ms["poses_frame"] == "map"
    assert ms["cross_loops_accepted"] >= 3 and ms["cross_loops_rejected"] == 0
    gt = load_sequence("kitti", synthetic_small, sequence="00").gt_poses
    gt = np.linalg.inv(gt[0]) @ gt
    # every accepted cross-session loop joins the same place, its pose close to the truth
    rows = [r for r in _csv(out / "second" / "loops_cross_session.csv")
            if r["graph_status"] == "accepted"]
    assert len(rows) == ms["cross_loops_accepted"]
    for r in rows:
        q, m = split + int(r["query"]), int(r["match"])
        assert m < split
        T_true = np.linalg.inv(gt[m]) @ gt[q]
        assert np.linalg.norm(T_true[:3, 3] - [float(r[f"T_mq_{k}3"]) for k in range(3)]) < 0.3, r
    # both sessions together, in the map frame, against the truth in one frame
    merged = read_kitti_poses(out / "second" / "poses_merged.txt")
    assert len(merged) == 360
    corrected = read_kitti_poses(out / "second" / "poses_corrected.txt")
    np.testing.assert_allclose(merged[split:], corrected, atol=1e-9)
    merged_ate = ate(merged, gt, align="se3").rmse
    single_ate = single["ate_corrected_m"]
    print(f"ATE merged {merged_ate:.3f} m, single session {single_ate:.3f} m")
    assert merged_ate <= 1.10 * single_ate
    # the second session in the map frame without any alignment: the map's frame is frame 0
    second_err = np.linalg.norm(corrected[:, :3, 3] - gt[split:, :3, 3], axis=1)
    assert second_err.max() < 1.0


@pytest.mark.slow
def test_merged_map_holds_both_sessions(two_sessions, synthetic_small):
    out, _, second, split = two_sessions
    merged = load_session_map(out / "merged")
    assert [s.first for s in merged.sources] == [0, split]
    assert [s.n_frames for s in merged.sources] == [split, 360 - split]
    assert len(merged.poses) == 360
    # its graph: both sessions' odometry chains, their own loops and the accepted
    # cross-session loops (map frame -> new frame), in merged-map indices
    first_map = load_session_map(out / "map")
    kinds = [e.kind for e in merged.edges]
    assert kinds.count("odometry") == 358
    assert kinds.count("cross") == second["multisession"]["cross_loops_accepted"]
    assert all(e.i < split <= e.j for e in merged.edges if e.kind == "cross")
    assert kinds.count("loop") >= sum(e.kind == "loop" for e in first_map.edges) >= 1
    assert all(e.j < split for e in first_map.edges)
    frame, source = merged.frame(split + 5)
    assert source.path == (out / "part2").resolve() and frame.index == 5
    # a revisit frame relocalises in the merged map, in the map frame
    seq = load_sequence("kitti", synthetic_small, sequence="00")
    answer = relocalise(merged, seq[330].left)
    assert answer.found, answer.reason
    gt = np.linalg.inv(seq.gt_poses[0]) @ seq.gt_poses
    assert np.linalg.norm(np.asarray(answer.T_map_query)[:3, 3] - gt[330][:3, 3]) < 1.0


@pytest.mark.slow
def test_damaged_map_graph_is_named(two_sessions, tmp_path):
    out = two_sessions[0]
    shutil.copytree(out / "map", tmp_path / "map")
    graph = tmp_path / "map" / "graph.npz"
    graph.write_bytes(graph.read_bytes()[:-100])
    with pytest.raises(MapError, match="graph.npz.*truncated"):
        load_session_map(tmp_path / "map")
    # a broken zip that session.json vouches for (both replaced): named, no traceback
    from loopclosure.files import file_sha256

    meta_file = tmp_path / "map" / "session.json"
    graph.write_bytes(b"PK\x03\x04" + bytes(40))
    meta = json.loads(meta_file.read_text())
    meta["graph"].update(bytes=44, sha256=file_sha256(graph))
    meta_file.write_text(json.dumps(meta))
    with pytest.raises(MapError, match="graph.npz: not a readable graph file"):
        load_session_map(tmp_path / "map")
    graph.unlink()
    with pytest.raises(MapError, match="graph.npz: missing"):
        load_session_map(tmp_path / "map")
    # a version-2 map (saved without its graph) still loads; a session on it ties the map's
    # poses by per-metre sigmas (slam.backend.sessions.chain_edges)
    meta = json.loads(meta_file.read_text())
    meta["version"] = 2
    del meta["graph"]
    meta_file.write_text(json.dumps(meta))
    assert load_session_map(tmp_path / "map").edges is None


def _csv(path: Path) -> list[dict[str, str]]:
    import csv

    with path.open() as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
def test_kitti_snippets_as_two_sessions_have_no_cross_loops(tmp_path):
    seq1 = shared_path("kitti_stereo_snippets", "seq1")
    seq2 = shared_path("kitti_stereo_snippets", "seq2")
    res = runner.invoke(app, ["run", "kitti", str(seq1), "--out", str(tmp_path / "a"),
                              "--save-map", str(tmp_path / "map"), "-q"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["run", "kitti", str(seq2), "--out", str(tmp_path / "b"),
                              "--map", str(tmp_path / "map"), "--save-map",
                              str(tmp_path / "merged")])
    assert res.exit_code == 0, res.output
    ms = json.loads((tmp_path / "b" / "summary.json").read_text())["multisession"]
    print(json.dumps(ms))
    assert ms["cross_loops_accepted"] == 0 and not ms["linked"]
    assert ms["poses_frame"] == "session (not linked)"
    assert not ms["merged_map_has_new_session"]
    assert not (tmp_path / "b" / "poses_merged.txt").exists()
    # the unlinked session's places are not in the saved map
    merged = load_session_map(tmp_path / "merged")
    assert len(merged.poses) == 51 and len(merged.sources) == 1
    assert 0 in merged.detector.database
    assert not any(i in merged.detector.database for i in range(51, 102))


def test_map_whose_dataset_is_gone_is_named(tmp_path):
    from loopclosure.detector import LoopDetector
    from slam.config import SlamConfig as Cfg

    data = tmp_path / "data"
    shutil.copytree(shared_path("kitti_stereo_snippets", "seq1"), data,
                    ignore=lambda d, names: [n for n in names if n.endswith(".png")
                                             and int(n[:6]) >= 4])
    rows = (data / "poses.txt").read_text().splitlines()[:4]
    (data / "poses.txt").write_text("\n".join(rows) + "\n")
    seq = load_sequence("kitti", data)
    detector = LoopDetector(Cfg().detector, fps=seq.fps)
    for i in range(len(seq)):
        detector.add(seq[i].left, i)
    save_session_map(tmp_path / "map", detector, np.stack([np.eye(4)] * len(seq)), [],
                     "kitti", data, "00", seq.calibration)
    shutil.rmtree(data)
    res = runner.invoke(app, ["run", "kitti", str(shared_path("kitti_stereo_snippets", "seq2")),
                              "--out", str(tmp_path / "o"), "--map", str(tmp_path / "map")])
    assert res.exit_code == 2
    text = " ".join(res.output.split())
    assert str(data.resolve()) in text and "missing" in text, res.output
    assert not (tmp_path / "o").exists()  # refused before any work
    session = load_session_map(tmp_path / "map")
    with pytest.raises(MapError, match="which is missing"):
        session.frame(0)


def test_max_clique_prefers_the_current_group():
    adjacent = {1: {2, 3}, 2: {1, 3}, 3: {1, 2}, 4: {5, 6}, 5: {4, 6}, 6: {4, 5}, 7: set()}
    assert max_clique(sorted(adjacent), adjacent, set()) == {1, 2, 3}
    assert max_clique(sorted(adjacent), adjacent, {5}) == {4, 5, 6}
    adjacent[3].add(4), adjacent[4].add(3)
    adjacent[2].add(4), adjacent[4].add(2)
    adjacent[1].add(4), adjacent[4].add(1)
    assert max_clique(sorted(adjacent), adjacent, {5}) == {1, 2, 3, 4}
