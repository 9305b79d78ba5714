"""Write a synthetic sequence in the KITTI odometry layout (+ its loop ground truth).

OUT/sequences/<id>/{image_0,image_1}/NNNNNN.png, velodyne/NNNNNN.bin (float32 x y z
intensity), calib.txt (P0..P3, Tr), times.txt, synthetic.json (config, per-frame phase);
OUT/poses/<id>.txt (KITTI poses); OUT/loops/<id>.npy (N x N uint8 loop matrix).
Frames are rendered by a fork-based process pool; each file depends only on its frame index,
so the output is identical for any worker count.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from slam.trajectory import write_kitti_poses

_SEQ = None  # the sequence being written, inherited by forked workers
_DIRS: tuple[Path, Path, Path] | None = None


def _row(M: np.ndarray) -> str:
    return " ".join(f"{v:.12e}" for v in np.asarray(M, np.float64)[:3, :4].ravel())


def calib_text(K: np.ndarray, baseline_m: float, T_cam_lidar: np.ndarray | None) -> str:
    """KITTI calib.txt: P0 = [K|0], P1 = [K | -fx*b 0 0], P2/P3 likewise, Tr (LiDAR->cam0)."""
    P0 = np.hstack([K, np.zeros((3, 1))])
    P1 = P0.copy()
    P1[0, 3] = -K[0, 0] * baseline_m
    lines = [f"P0: {_row(P0)}", f"P1: {_row(P1)}", f"P2: {_row(P0)}", f"P3: {_row(P1)}"]
    if T_cam_lidar is not None:
        lines.append(f"Tr: {_row(T_cam_lidar)}")
    return "\n".join(lines) + "\n"


def _write_frame(index: int) -> int:
    frame = _SEQ[index]
    left_dir, right_dir, velo_dir = _DIRS
    name = f"{index:06d}"
    params = [cv2.IMWRITE_PNG_COMPRESSION, 1]
    if not cv2.imwrite(str(left_dir / f"{name}.png"), frame.left, params) or \
            not cv2.imwrite(str(right_dir / f"{name}.png"), frame.right, params):
        raise OSError(f"could not write images of frame {index} under {left_dir.parent}")
    if frame.lidar is not None:
        np.ascontiguousarray(frame.lidar, np.float32).tofile(velo_dir / f"{name}.bin")
    return index


def write_kitti_layout(sequence, out_dir: str | Path, sequence_id: str = "00",
                       workers: int = 2, progress: bool = False) -> Path:
    """Render every frame of a `SyntheticSequence` into the KITTI layout; returns out_dir.
    `progress`: a tqdm bar over the rendered frames (stderr)."""
    global _SEQ, _DIRS
    out = Path(out_dir)
    seq_dir = out / "sequences" / sequence_id
    dirs = (seq_dir / "image_0", seq_dir / "image_1", seq_dir / "velodyne")
    for d in dirs[:2] + ((dirs[2],) if sequence.config.lidar else ()):
        d.mkdir(parents=True, exist_ok=True)
    cal = sequence.calibration
    (seq_dir / "calib.txt").write_text(calib_text(cal.K, cal.baseline_m, cal.T_cam_lidar))
    stamps = sequence.timestamps
    (seq_dir / "times.txt").write_text("".join(f"{t:.6e}\n" for t in stamps))
    write_kitti_poses(out / "poses" / f"{sequence_id}.txt", sequence.gt_poses)
    (out / "loops").mkdir(parents=True, exist_ok=True)
    np.save(out / "loops" / f"{sequence_id}.npy", sequence.loop_matrix)
    meta = {"config": json.loads(sequence.config.model_dump_json()),
            "phase": sequence.phases.tolist(),
            "phase_names": ["circuit", "same_direction", "u_turn", "opposite"],
            "circuit_frames": int(sequence.drive.circuit_frames)}
    (seq_dir / "synthetic.json").write_text(json.dumps(meta))
    _ = sequence.world  # build the town before forking: the workers share it
    _SEQ, _DIRS = sequence, dirs
    n = len(sequence)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n, desc="render", unit="frame", dynamic_ncols=True)
    try:
        if workers <= 1:
            for i in range(n):
                _write_frame(i)
                if bar is not None:
                    bar.update(1)
        else:
            # no cv2.setNumThreads in the children: it deadlocks after a fork
            with mp.get_context("fork").Pool(workers) as pool:
                for _ in pool.imap_unordered(_write_frame, range(n), chunksize=4):
                    if bar is not None:
                        bar.update(1)
    finally:
        _SEQ, _DIRS = None, None
        if bar is not None:
            bar.close()
    return out


def synth_command(out: Path, frames: int = 600, seed: int = 0, width: int = 640,
                  height: int = 192, lidar: bool = True, photo_dir: Path | None = None,
                  progress: bool = True, revisit_yaw_deg: float = 0.0,
                  revisit_shift_m: float = 0.0) -> Path:
    """`fildslam synth OUT`: write a synthetic world, print a short summary (and, with
    `progress`, a bar over the rendered frames on stderr)."""
    from slam.datasets.synthetic import make_sequence

    start = time.perf_counter()
    seq = make_sequence(n_frames=frames, seed=seed, width=width, height=height, lidar=lidar,
                        photo_dir=photo_dir, revisit_yaw_deg=revisit_yaw_deg,
                        revisit_shift_m=revisit_shift_m)
    if progress:
        print(f"building the synthetic town (seed {seed}) ...", file=sys.stderr, flush=True)
    write_kitti_layout(seq, out, progress=progress)
    xyz = seq.gt_poses[:, :3, 3]
    length = float(np.linalg.norm(np.diff(xyz, axis=0), axis=1).sum())
    queries = int(seq.loop_matrix.any(axis=1).sum())
    print(f"synthetic world -> {out}: {frames} frames ({width}x{height}, "
          f"{'stereo + LiDAR' if lidar else 'stereo'}), path {length:.0f} m, "
          f"{queries} loop query frames, {time.perf_counter() - start:.1f} s")
    return Path(out)
