"""Odometry and loop-pose speed on the real data in ../shared/data (and the synthetic world).

Measures (frames preloaded, so disk I/O is excluded):
- stereo VO ms per frame at KITTI resolution (kitti_stereo_snippets seq1 + seq2);
- kiss-icp frames per second on MulRan KAIST03 keyframes and the two KITTI HDL-64 scans
  (the adapter's covariance included: `total` vs `register` columns);
- loop-pose ms per loop on the EuRoC pairs and, with `--synthetic`, on 20 ground-truth loops
  of the synthetic town (visual only, and with ICP on the two LiDAR scans).

Usage: .venv/bin/python benchmarks/odometry.py [--threads 2] [--synthetic]
Prints a table and writes benchmarks/results/odometry.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from odometry.lidar import LidarOdometry, LidarOdometryConfig
from odometry.loop_config import LoopPoseConfig
from odometry.loop_matching import orb_fundamental_matches
from odometry.loop_pose import estimate_loop_pose
from slam.datasets.factory import load_sequence

DATA = REPO.parent / "shared" / "data"


class Clock:
    """Wall and process-CPU milliseconds of a block (CPU sums all threads of the process)."""

    def __enter__(self):
        self.w, self.c = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc):
        self.wall = 1e3 * (time.perf_counter() - self.w)
        self.cpu = 1e3 * (time.process_time() - self.c)


def stats(clocks: list[Clock]) -> dict:
    a = np.asarray([c.wall for c in clocks], dtype=np.float64)
    cpu = np.asarray([c.cpu for c in clocks], dtype=np.float64)
    return {"n": int(a.size), "mean_ms": float(a.mean()), "median_ms": float(np.median(a)),
            "p95_ms": float(np.percentile(a, 95)), "hz": float(1e3 / a.mean()),
            "cpu_mean_ms": float(cpu.mean())}


def bench_stereo_vo() -> dict:
    from odometry.stereo import StereoOdometry

    out = {}
    for seq in ("seq1", "seq2"):
        s = load_sequence("kitti", DATA / "kitti_stereo_snippets" / seq)
        frames = [(f.left, f.right) for f in s]
        vo = StereoOdometry(s.calibration.K, s.calibration.baseline_m)
        ms = []
        for i, (left, right) in enumerate(frames):
            with Clock() as c:
                vo.step(left, right, i)
            ms.append(c)
        out[f"stereo_vo_kitti_{seq}"] = {**stats(ms[1:]), "resolution": list(frames[0][0].shape)}
    return out


def bench_lidar(threads: int) -> dict:
    out = {}
    cfg = LidarOdometryConfig(max_num_threads=threads)
    kaist = load_sequence("scans", DATA / "lidar_kaist03")
    scans = [f.lidar for f in kaist]
    for name, seq_scans, reps in (("kaist03", scans, 1),
                                  ("kitti_hdl64", [f.lidar for f in load_sequence(
                                      "scans", DATA / "lidar_kitti_scans")], 5)):
        total, reg = [], []
        for _ in range(reps):
            odo = LidarOdometry(cfg)
            for i, pts in enumerate(seq_scans):
                with Clock() as c:
                    st = odo.step(pts, i)
                total.append(c)
                reg.append(st.timings_ms.get("register", np.nan))
        out[f"kiss_icp_{name}"] = {**stats(total), "register_mean_ms": float(np.nanmean(reg)),
                                   "points_per_scan": int(np.mean([len(s) for s in seq_scans]))}
    return out


class CachedFrames:
    """Frames rendered once and kept (rendering stays outside the timed calls)."""

    def __init__(self, seq):
        self.seq, self.calibration, self._frames = seq, seq.calibration, {}

    def __getitem__(self, i: int):
        if i not in self._frames:
            self._frames[i] = self.seq[i]
        return self._frames[i]


def loop_errors(lp, gt: np.ndarray) -> tuple[float, float]:
    dR = lp.T_match_query[:3, :3].T @ gt[:3, :3]
    rot = float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))))
    return rot, float(np.linalg.norm(lp.T_match_query[:3, 3] - gt[:3, 3]))


def bench_loops(seq, pairs: list[tuple[int, int]], name: str, extra: bool,
                use_scans: bool = False) -> dict:
    cal = seq.calibration
    cfg = LoopPoseConfig()
    ms, rows = [], []
    for q, m in pairs:
        fq, fm = seq[q], seq[m]
        orb = orb_fundamental_matches(fq.left, fm.left)
        kq, km, F = orb.query, orb.match, orb.F
        kw = {"query_left": fq.left} if extra else {}
        if use_scans and fq.lidar is not None and fm.lidar is not None:
            kw.update(query_scan=fq.lidar, match_scan=fm.lidar, T_cam_lidar=cal.T_cam_lidar)
        with Clock() as c:
            lp = estimate_loop_pose(q, m, kq, km, cal.K, baseline_m=cal.baseline_m,
                                    match_left=fm.left, match_right=fm.right, F=F, config=cfg,
                                    **kw)
        ms.append(c)
        row = {"query": q, "match": m, "ok": lp.ok, "method": lp.method, "reason": lp.reason,
               "n_inliers": lp.n_inliers, "ms": c.wall, "timings_ms": lp.timings_ms}
        if fq.gt_pose is not None and fm.gt_pose is not None:
            gt = np.linalg.inv(fm.gt_pose) @ fq.gt_pose
            row["rot_err_deg"], row["trans_err_m"] = loop_errors(lp, gt)
            row["dist_m"] = float(np.linalg.norm(gt[:3, 3]))
        rows.append(row)
    return {f"loop_pose_{name}": {**stats(ms), "loops": rows}}


def synthetic_pairs(loop_matrix: np.ndarray, n: int, seed: int = 0) -> list[tuple[int, int]]:
    """Up to n (query, match) pairs of an N x N [later, earlier] loop matrix (seeded)."""
    loops = np.argwhere(np.tril(loop_matrix, -1) > 0)
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(loops), size=min(n, len(loops)), replace=False)
    return [(int(a), int(b)) for a, b in loops[np.sort(pick)]]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--synthetic", action="store_true",
                    help="also time loop poses on 20 loops of the synthetic town (rendered "
                         "lazily: 600 frames, seed 0, the synthetic_kitti test world)")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "odometry.json")
    args = ap.parse_args()
    cv2.setNumThreads(args.threads)
    results: dict = {}
    results.update(bench_stereo_vo())
    results.update(bench_lidar(args.threads))
    euroc = load_sequence("euroc", DATA / "euroc_loop_pairs")
    results.update(bench_loops(euroc, [(0, 1), (2, 3), (0, 2)], "euroc", extra=False))
    results.update(bench_loops(euroc, [(0, 1), (2, 3), (0, 2)], "euroc_extra_orb", extra=True))
    if args.synthetic:
        from slam.datasets.synthetic import make_sequence

        syn = CachedFrames(make_sequence(n_frames=600, seed=0))
        pairs = synthetic_pairs(syn.seq.loop_matrix, 20)
        results.update(bench_loops(syn, pairs, "synthetic", extra=False))
        results.update(bench_loops(syn, pairs, "synthetic_icp", extra=False, use_scans=True))
    results["_meta"] = {"threads": args.threads, "load_avg_1min": os.getloadavg()[0],
                        "cpu_count": os.cpu_count(), "machine": platform.processor() or
                        platform.machine(), "peak_rss_mb":
                        resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}
    print(f"{'benchmark':32s} {'n':>4s} {'mean ms':>9s} {'median':>9s} {'p95':>9s} {'Hz':>7s}"
          f" {'cpu ms':>8s}")
    for k, v in results.items():
        if k.startswith("_"):
            continue
        print(f"{k:32s} {v['n']:4d} {v['mean_ms']:9.1f} {v['median_ms']:9.1f} "
              f"{v['p95_ms']:9.1f} {v['hz']:7.1f} {v['cpu_mean_ms']:8.1f}")
        for row in v.get("loops", []):
            err = (f" rot {row['rot_err_deg']:.2f} deg, t {row['trans_err_m']:.3f} m of "
                   f"{row['dist_m']:.2f} m" if "rot_err_deg" in row and row["ok"] else "")
            print(f"    {row['query']}->{row['match']}: ok={row['ok']} {row['method']}{err} "
                  f"{row['reason']}")
    print(f"peak RSS {results['_meta']['peak_rss_mb']:.0f} MB")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
