"""Pipeline checkpoints: `fildslam run ... --checkpoint-every N` and `--resume`.

Every N frames the pipeline drains its overlapped stages (no stage is ahead of the others,
`Pipeline.run`) and the state of the run up to that frame is written to OUT/checkpoint/
(format "fildslam-checkpoint", version CHECKPOINT_VERSION), beside its target and renamed
into place (`loopclosure.files.atomic_folder`), so a kill at any moment leaves the previous
checkpoint intact:

    manifest.json   format, version, frame (frames done), the run identity (config, dataset
                    kind, sequence, frame count and a fingerprint of calibration, timestamps
                    and the first image) and per file its size and SHA-256
    detector/       the detector map (`LoopDetector.save`, its own manifest)
    odometry.npz    the odometry's `state_dict()` (stereo: tracking state, keyframe window,
                    local-BA points and rig offset, motion prior; mono likewise)
    run.npz         per frame: chained odometry poses, timestamps, stage timings, and the
                    pose graph's inputs: odometry steps and covariances, loop measurements
    records.json    detector answers (every field but the RANSAC inlier keypoints and F,
                    which only the live frame uses), loop events (with verdicts), failed
                    frames, loop sources

Version 2 keeps each detector answer's candidates, n_inlier_cells, tau, reference_inliers,
z_max, deferred, local_computed and timings (version 1 kept only its verdict, so resumed
PR curves, coverage scores and similarity.png were wrong); a version-1 checkpoint is refused.

No pickle anywhere (JSON + `np.load(allow_pickle=False)`). The pose graph is not stored as
an iSAM2 state: its estimate depends on its whole update history, so `--resume` replays the
stored inputs (odometry, loops, one update per frame) into a fresh `PoseGraph`, which then
holds the same factors, loop records, verdicts and outlier-defence state as the interrupted
run. Resuming with another config or dataset is refused, naming what differs.

The detector map is the one exception to "resumed = uninterrupted" that needs care:
hnswlib's `load_index` does not restore the random generator that draws each new element's
graph level. So after writing a checkpoint the running pipeline itself continues with the
detector loaded back from it: a run with `--checkpoint-every N` and any resumed run built
from its checkpoints are identical, element for element. Against a run without checkpoints
the HNSW graph levels of later frames differ, which changes nothing while the search is
exact (small maps: M = 48 links per element) and may change an approximate search on
large ones.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from dataclasses import asdict, fields
from pathlib import Path

import numpy as np

from loopclosure.files import atomic_folder, file_sha256, read_json_header
from loopclosure.types import Candidate, LoopResult
from slam.pipeline import STAGES, GraphLoopInput, LoopEvent, Pipeline, RunState
from slam.summary import json_plain

CHECKPOINT_FORMAT = "fildslam-checkpoint"
CHECKPOINT_VERSION = 2  # 2: full detector answers (candidates, n_inlier_cells, ...)
FOLDER = "checkpoint"
DELAY_ENV = "FILDSLAM_CHECKPOINT_TEST_DELAY_S"  # tests only: widen the writing window
_UNCHECKED = ("run.progress", "run.max_frames")  # may change between the runs


class CheckpointError(ValueError):
    """No usable checkpoint: missing, truncated, modified, foreign, or of another run."""


# ----- identity ---------------------------------------------------------------------------
def run_identity(config_dump: dict, kind: str, path: str | Path, sequence) -> dict:
    """What a checkpoint must match to be resumed: the config (less `_UNCHECKED`) and the
    input (kind, name, frame count, fingerprint of calibration, timestamps, first frame)."""
    calib = sequence.calibration
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(calib.K, np.float64).tobytes())
    h.update(repr(calib.baseline_m).encode())
    h.update(np.ascontiguousarray(sequence.timestamps, np.float64).tobytes())
    first = sequence[0] if len(sequence) else None
    for img in (None if first is None else (first.left, first.right, first.lidar)) or ():
        if img is not None:
            h.update(np.ascontiguousarray(img).tobytes())
    config = json.loads(json.dumps(config_dump))
    for key in _UNCHECKED:
        section, name = key.split(".")
        config.get(section, {}).pop(name, None)
    return {"config": config,
            "dataset": {"kind": kind, "sequence": sequence.name, "n_frames": len(sequence),
                        "fingerprint": h.hexdigest()},
            "dataset_path": str(Path(path).resolve())}


def identity_differences(saved: dict, current: dict) -> list[str]:
    """Dotted names (with both values) of what differs between two identities; the dataset
    path is informative only (a moved dataset with the same fingerprint is the same)."""
    a, b = _flatten({k: v for k, v in saved.items() if k != "dataset_path"}), _flatten(
        {k: v for k, v in current.items() if k != "dataset_path"})
    return [f"{k}: checkpoint {_short(a.get(k, '<absent>'))}, now {_short(b.get(k, '<absent>'))}"
            for k in sorted(set(a) | set(b)) if a.get(k, "<absent>") != b.get(k, "<absent>")]


def _flatten(d: dict, prefix: str = "") -> dict:
    out: dict = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _short(v) -> str:
    s = json.dumps(v)
    return s if len(s) <= 60 else s[:57] + "..."


# ----- writing ------------------------------------------------------------------------------
class Checkpointer:
    """`Pipeline.run(on_checkpoint=...)` callback: writes OUT/checkpoint at each call and
    keeps the write time and size of each (for the run summary).

    t_start: this process's time.perf_counter() at the start; resumed_from: the manifest of
    the checkpoint this process resumed from. Each checkpoint records the run's wall time
    up to it (`elapsed_s`, over every process) and the checkpoints written before it, so a
    resumed run's summary can say how long the whole run took."""

    def __init__(self, out: str | Path, pipeline: Pipeline, identity: dict, every: int,
                 t_start: float | None = None, resumed_from: dict | None = None):
        self.out, self.pipeline, self.identity, self.every = Path(out), pipeline, identity, every
        self.t_start = time.perf_counter() if t_start is None else t_start
        self.before = before_resume(resumed_from)
        self.stats: list[dict] = []
        for p in self.out.glob(f".{FOLDER}.saving-*"):  # left by killed writers, never read
            shutil.rmtree(p, ignore_errors=True)

    def __call__(self, state: RunState) -> None:
        t0 = time.perf_counter()
        before_s = self.before["elapsed_s"]
        run = {"elapsed_s": None if before_s is None else before_s + t0 - self.t_start,
               "checkpoints_written": self.before["checkpoints_written"] + len(self.stats) + 1}
        folder = save_checkpoint(self.out, self.pipeline, state, self.identity, run)
        if (folder / "detector").is_dir():  # go on from exactly what a resume would load
            _load_detector(self.pipeline, folder / "detector")
        size = sum(f.stat().st_size for f in folder.rglob("*") if f.is_file())
        for p in self.out.glob(f".{FOLDER}.old-*"):  # superseded by the one just written
            shutil.rmtree(p, ignore_errors=True)
        self.stats.append({"frame": state.done, "write_ms": 1e3 * (time.perf_counter() - t0),
                           "bytes": size})

    def summary(self) -> dict:
        """This process's checkpoints; `n_written_before_resume`: those of the processes
        before it (0 without --resume)."""
        s = self.stats
        return {"every": self.every, "n_written": len(s),
                "n_written_before_resume": self.before["checkpoints_written"],
                "write_ms_mean": float(np.mean([x["write_ms"] for x in s])) if s else None,
                "write_ms_max": max((x["write_ms"] for x in s), default=None),
                "bytes_last": s[-1]["bytes"] if s else None,
                "bytes_per_frame_last": s[-1]["bytes"] / s[-1]["frame"] if s else None}


def before_resume(manifest: dict | None) -> dict:
    """What the processes before a resume did, from the manifest resumed from: the run's
    wall time up to that checkpoint and the checkpoints written (zeros without a resume, and
    for a checkpoint written before these were recorded: `elapsed_s` None there)."""
    if manifest is None:
        return {"elapsed_s": 0.0, "checkpoints_written": 0}
    run = manifest.get("run")
    run = run if isinstance(run, dict) else {}
    elapsed, written = run.get("elapsed_s"), run.get("checkpoints_written")
    return {"elapsed_s": float(elapsed) if isinstance(elapsed, (int, float)) else None,
            "checkpoints_written": written if isinstance(written, int) else 0}


def save_checkpoint(out: str | Path, pipeline: Pipeline, state: RunState,
                    identity: dict, run: dict | None = None) -> Path:
    """Write the run's state after `state.done` frames to OUT/checkpoint (atomically); `run`:
    the run's `elapsed_s` and `checkpoints_written` so far (Checkpointer), kept in the
    manifest outside the identity check."""
    folder = Path(out) / FOLDER
    with atomic_folder(folder) as tmp:
        det = pipeline.detector
        if det is not None and det.database is not None:
            det.save(tmp / "detector")
        np.savez(tmp / "odometry.npz", **pipeline.odometry.state_dict())
        n, loops = state.done, state.graph_loops
        np.savez(tmp / "run.npz", odometry_poses=state.odometry_poses[:n],
                 timestamps=state.timestamps[:n], frame_index=state.frame_index[:n],
                 step_T=state.step_T[:n], step_cov=state.step_cov[:n],
                 **{f"timing.{k}": v[:n] for k, v in state.timings_ms.items()},
                 loop_position=np.array([g.position for g in loops], np.int64),
                 loop_query=np.array([g.query_index for g in loops], np.int64),
                 loop_match=np.array([g.match_index for g in loops], np.int64),
                 loop_T=np.array([g.T_match_query for g in loops], np.float64).reshape(-1, 4, 4),
                 loop_cov=np.array([g.covariance for g in loops], np.float64).reshape(-1, 6, 6))
        records = {"failed": state.failed, "loop_sources": [g.source for g in loops],
                   "loops": [_event_json(e) for e in state.loops],
                   "detections": [_detection_json(r) for r in state.detections]}
        (tmp / "records.json").write_text(json.dumps(records))
        delay = float(os.environ.get(DELAY_ENV, "0") or 0)
        if delay > 0:  # tests only: a wide window to kill the process while it writes
            time.sleep(delay)
        files = sorted(f for f in tmp.rglob("*") if f.is_file())
        manifest = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "frame": n,
                    "identity": identity, "run": run or {},
                    "files": {f.relative_to(tmp).as_posix(): {
                        "bytes": f.stat().st_size, "sha256": file_sha256(f)} for f in files}}
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=1))
    return folder


def _event_json(e: LoopEvent) -> dict:
    d = asdict(e)
    for key in _EVENT_ARRAYS:  # JSON floats round-trip exactly (repr)
        d[key] = None if d[key] is None else np.asarray(d[key], np.float64).tolist()
    return d


_EVENT_ARRAYS = ("T_match_query", "covariance")


#: LoopResult fields not stored: the RANSAC inlier pairs and F, read only while the frame
#: itself is processed (loop pose, viewer), never from `detector_results`; large per query.
_LIVE_ONLY = ("query_keypoints", "match_keypoints", "F")


def _detection_json(r: LoopResult) -> dict:
    """A detector answer as plain JSON: every field but `_LIVE_ONLY`, candidates as dicts,
    so evaluate_results (n_inlier_cells, the rule's score), candidate_pairs (similarity.png)
    and the session split (candidates, deferred) see after --resume what the run saw."""
    d = {f.name: json_plain(getattr(r, f.name)) for f in fields(r)
         if f.name not in (*_LIVE_ONLY, "candidates")}
    d["candidates"] = [{f.name: json_plain(getattr(c, f.name)) for f in fields(c)}
                       for c in r.candidates]
    return d


# ----- reading ------------------------------------------------------------------------------
def find_checkpoint(out: str | Path) -> Path | None:
    """OUT/checkpoint, or the complete previous one a kill left between the two renames of
    `atomic_folder` (.checkpoint.old-PID); None when there is none."""
    out = Path(out)
    if (out / FOLDER).is_dir():
        return out / FOLDER
    old = sorted(out.glob(f".{FOLDER}.old-*"), key=lambda p: p.stat().st_mtime)
    return old[-1] if old else None


def clear_checkpoints(out: str | Path) -> None:
    """Delete OUT/checkpoint and what killed writers left (.checkpoint.saving-/old-PID)."""
    out = Path(out)
    for p in [out / FOLDER, *out.glob(f".{FOLDER}.saving-*"), *out.glob(f".{FOLDER}.old-*")]:
        shutil.rmtree(p, ignore_errors=True)


def refuse_stale_checkpoint(out: str | Path, overwrite: bool) -> None:
    """A new run (no --resume) in an OUT that holds a checkpoint: refused unless
    `overwrite`, which deletes it (so a later --resume cannot pick up the old run)."""
    folder = find_checkpoint(out)
    if folder is not None and not overwrite:
        from slam.run_folder import RunFolderError

        raise RunFolderError(f"--out {out} holds a checkpoint of an earlier run ({folder.name}); "
                             "pass --resume to continue it or --overwrite to start again")
    if overwrite:
        clear_checkpoints(out)


def read_checkpoint(out: str | Path) -> tuple[Path, dict]:
    """(folder, manifest) of the last checkpoint in OUT, every file checked against the
    manifest's size and SHA-256; CheckpointError naming the bad file."""
    folder = find_checkpoint(out)
    if folder is None:
        raise CheckpointError(f"--resume: {out} holds no checkpoint (run with "
                              "--checkpoint-every N first)")
    manifest = _read_manifest(folder / "manifest.json")
    files = manifest.get("files")
    if not isinstance(files, dict) or "run.npz" not in files:
        raise CheckpointError(f"{folder / 'manifest.json'}: no file list")
    for name, entry in files.items():
        f = folder / name
        if not f.is_file():
            raise CheckpointError(f"{f}: missing from the checkpoint")
        if f.stat().st_size != entry.get("bytes") or file_sha256(f) != entry.get("sha256"):
            raise CheckpointError(f"{f}: size or checksum differs from the manifest "
                                  "(truncated, modified or from another checkpoint)")
    return folder, manifest


def _read_manifest(path: Path) -> dict:
    """The manifest, checked for format and version; a checkpoint of another version (an
    older one lacks the full detector answers) is refused saying how to go on."""
    try:
        return read_json_header(path, CHECKPOINT_FORMAT, CHECKPOINT_VERSION, "checkpoint",
                                CheckpointError)
    except CheckpointError as exc:
        if "checkpoint version" not in str(exc):
            raise
        raise CheckpointError(f"{exc}; it cannot be resumed by this fildslam: start the run "
                              "again (--overwrite)") from exc


def check_identity(manifest: dict, identity: dict, folder: Path) -> None:
    """CheckpointError naming every difference between the checkpoint's run and this one."""
    diff = identity_differences(manifest.get("identity", {}), identity)
    if diff:
        raise CheckpointError(
            f"--resume: the checkpoint in {folder} is of another run; differences: "
            + "; ".join(diff[:6]) + (f" (+{len(diff) - 6} more)" if len(diff) > 6 else ""))


def _npz(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except (ValueError, OSError) as exc:
        raise CheckpointError(f"{path}: cannot be read ({exc})") from exc


def restore(pipeline: Pipeline, folder: Path, manifest: dict) -> RunState:
    """Put the pipeline's stages into the checkpoint's state and return the run state to
    continue from: odometry state loaded, detector map loaded, graph inputs replayed."""
    done = int(manifest["frame"])
    if done > pipeline.n_frames:
        raise CheckpointError(f"{folder}: checkpoint at frame {done}, but this run stops at "
                              f"frame {pipeline.n_frames}")
    pipeline.odometry.load_state_dict(_npz(folder / "odometry.npz"))
    if pipeline.detector is not None and (folder / "detector").is_dir():
        _load_detector(pipeline, folder / "detector")
    run = _npz(folder / "run.npz")
    try:
        records = json.loads((folder / "records.json").read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{folder / 'records.json'}: not valid JSON ({exc})") from exc
    state = RunState.empty(pipeline.n_frames)
    state.done = done
    for name, arr in (("odometry_poses", state.odometry_poses), ("timestamps", state.timestamps),
                      ("frame_index", state.frame_index), ("step_T", state.step_T),
                      ("step_cov", state.step_cov)):
        arr[:done] = run[name]
    for stage in STAGES:
        state.timings_ms[stage][:done] = run[f"timing.{stage}"]
    state.failed = [int(i) for i in records["failed"]]
    state.loops = [LoopEvent(**{**e, **{k: None if e.get(k) is None
                                        else np.array(e[k], np.float64)
                                        for k in _EVENT_ARRAYS}})
                   for e in records["loops"]]
    state.detections = [_detection_from_json(d) for d in records["detections"]]
    state.graph_loops = [
        GraphLoopInput(int(p), int(q), int(m), T, S, src) for p, q, m, T, S, src in zip(
            run["loop_position"], run["loop_query"], run["loop_match"], run["loop_T"],
            run["loop_cov"], records["loop_sources"], strict=True)]
    replay_graph(pipeline.graph, state)
    return state


def _detection_from_json(d: dict) -> LoopResult:
    """The detector answer `_detection_json` wrote (the `_LIVE_ONLY` fields at defaults)."""
    return LoopResult(**{**d, "candidates": [Candidate(**c) for c in d["candidates"]]})


def _load_detector(pipeline: Pipeline, folder: Path) -> None:
    """Replace the pipeline's detector by the saved one (same CNN, same image provider)."""
    from loopclosure.detector import LoopDetector

    old = pipeline.detector
    pipeline.detector = LoopDetector.load(folder, extractor=old.extractor,
                                          image_provider=old.image_provider)


def replay_graph(graph, state: RunState) -> None:
    """Give a fresh PoseGraph the inputs of the first `state.done` frames, call for call as
    `Pipeline._back` gave them (odometry, the frame's loop, one update)."""
    by_position: dict[int, list[GraphLoopInput]] = {}
    for g in state.graph_loops:
        by_position.setdefault(g.position, []).append(g)
    for i in range(state.done):
        graph.add_odometry(int(state.frame_index[i]), state.step_T[i], state.step_cov[i])
        for g in by_position.get(i, []):
            graph.add_loop(g.query_index, g.match_index, g.T_match_query, g.covariance,
                           source=g.source)
        graph.update()
