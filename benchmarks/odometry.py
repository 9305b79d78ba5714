"""Odometry and loop-pose speed on the real data in ../shared/data (and the synthetic world).

Measures (frames preloaded, so disk I/O is excluded):
- stereo VO ms per frame at KITTI resolution (kitti_stereo_snippets seq1 + seq2), with the
  window bundle adjustment on (the default, rig offset `auto`; also OFFSET_VO, the 2-term
  offset without the roll and the offset never estimated) and off, per-stage means, keyframes, raw drift,
  KITTI segment errors (10-40 m: the snippets are ~55 m long) and the per-step error / reported
  sigma spread; with `--vo-synthetic` also the 600-frame seed-0 synthetic town;
- kiss-icp frames per second on MulRan KAIST03 keyframes and the two KITTI HDL-64 scans
  (the adapter's covariance included: `total` vs `register` columns);
- loop-pose ms per loop on the EuRoC pairs and, with `--synthetic`, on 20 ground-truth loops
  of the synthetic town (visual only, and with ICP on the two LiDAR scans).

Usage: .venv/bin/python benchmarks/odometry.py [--threads 2] [--synthetic] [--vo-synthetic]
Prints a table and writes benchmarks/results/odometry.json. `--vo-only` runs the stereo VO part
alone and replaces only its entries (and `_meta.stereo_vo`, with the load average) in the JSON.

`--loop-checks` instead runs the loop-pose rejection study of issue 9 (`loop_checks`) and
writes benchmarks/results/loop_pose_checks.json (about 15 min on 2 cores).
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
from slam.run_folder import atomic_write_text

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


def vo_accuracy(est: np.ndarray, gt: np.ndarray, steps: list, lengths: tuple) -> dict:
    """Raw end-point drift, KITTI segment errors and the normalised per-step error spread."""
    from odometry.geometry import se3_inverse, se3_log, so3_log
    from slam.metrics import kitti_segment_errors

    g = se3_inverse(gt[0])[None] @ gt
    length = float(np.linalg.norm(np.diff(g[:, :3, 3], axis=0), axis=1).sum())
    end = se3_inverse(g[-1]) @ est[-1]
    seg = kitti_segment_errors(est, g, lengths=lengths, step=1)
    z = [se3_log(se3_inverse(s.T_prev_curr) @ se3_inverse(g[i - 1]) @ g[i])
         / np.sqrt(np.diag(s.covariance)) for i, s in enumerate(steps) if i]
    spread10 = chained_spread(steps, g, 10)
    return {"path_m": length,
            "end_drift_percent": 100 * float(np.linalg.norm(est[-1][:3, 3] - g[-1][:3, 3])) / length,
            "end_rot_deg": float(np.degrees(np.linalg.norm(so3_log(end[:3, :3])))),
            "t_rel_percent": seg.t_rel_percent, "r_rel_deg_per_100m": seg.r_rel_deg_per_100m,
            "segment_lengths_m": list(lengths),
            "normalised_error_spread": np.std(np.array(z), axis=0).round(3).tolist(),
            "normalised_error_spread_10_steps": spread10,
            "failed_steps": int(sum(not s.ok for s in steps))}


def chained_spread(steps: list, g: np.ndarray, n: int) -> list:
    """Per-axis std of the error of n-step chains over the sigma of their chained covariance
    (steps taken as independent, as a pose graph does): above 1 = errors correlate."""
    from odometry.geometry import adjoint, se3_inverse, se3_log

    z = []
    for a in range(len(steps) - n):
        T, cov = np.eye(4), np.zeros((6, 6))
        for s in steps[a + 1:a + n + 1]:
            Ad = adjoint(se3_inverse(s.T_prev_curr))
            cov = Ad @ cov @ Ad.T + s.covariance
            T = T @ s.T_prev_curr
        err = se3_log(se3_inverse(T) @ se3_inverse(g[a]) @ g[a + n])
        z.append(err / np.sqrt(np.diag(cov)))
    return np.std(np.array(z), axis=0).round(3).tolist() if z else []


def run_vo(frames: list, K: np.ndarray, b: float, config=None) -> tuple:
    """Time each step (frames preloaded); (clocks, chained poses, steps, the VO)."""
    from odometry.stereo import StereoOdometry

    vo = StereoOdometry(K, b, config)
    clocks, poses, steps = [], [np.eye(4)], []
    for i, (left, right) in enumerate(frames):
        with Clock() as c:
            st = vo.step(left, right, i)
        clocks.append(c)
        steps.append(st)
        if i:
            poses.append(poses[-1] @ st.T_prev_curr)
    return clocks, np.array(poses), steps, vo


def stage_means(steps: list) -> dict:
    keys = sorted({k for s in steps[1:] for k in s.timings_ms})
    return {k: float(np.mean([s.timings_ms.get(k, 0.0) for s in steps[1:]])) for k in keys}


def bench_stereo_vo(synthetic: bool = False) -> dict:
    """Stereo VO at KITTI resolution (seq1 = KITTI 06, seq2 = KITTI 01), window BA on and off:
    ms per frame (the window solve runs on keyframes, its cost is in the mean), per-stage
    means, keyframe count, raw drift and segment errors against the official poses."""
    from odometry.config import OFFSET_VO, StereoVOConfig

    out = {}
    for seq in ("seq1", "seq2"):
        s = load_sequence("kitti", DATA / "kitti_stereo_snippets" / seq)
        frames = [(f.left, f.right) for f in s]
        for label, cfg in (("", None),
                           ("_offset_vo", StereoVOConfig.model_validate(OFFSET_VO)),
                           ("_no_rig_roll", StereoVOConfig(local_ba={"estimate_rig_roll":
                                                                       False})),
                           ("_no_rig_offset", StereoVOConfig(local_ba={"estimate_rig_offset":
                                                                          False})),
                           ("_no_local_ba", StereoVOConfig(local_ba={"enabled": False}))):
            clocks, est, steps, vo = run_vo(frames, s.calibration.K, s.calibration.baseline_m,
                                            cfg)
            row = {**stats(clocks[1:]), "resolution": list(frames[0][0].shape),
                   "stages_mean_ms": stage_means(steps),
                   "keyframes": int(sum("local_ba" in st.timings_ms for st in steps)),
                   "rig_offset_px": vo.rig_offset.round(3).tolist(),
                   **vo_accuracy(est, s.gt_poses, steps, (10.0, 20.0, 30.0, 40.0))}
            out[f"stereo_vo_kitti_{seq}{label}"] = row
    if synthetic:  # the seed-0 town: 600 frames at 640x192 (rendered before timing)
        from slam.datasets.synthetic import make_sequence

        syn = make_sequence(n_frames=600, seed=0, lidar=False)
        fr = [syn[i] for i in range(len(syn))]
        gt = np.array([f.gt_pose for f in fr])
        clocks, est, steps, vo = run_vo([(f.left, f.right) for f in fr], syn.calibration.K,
                                        syn.calibration.baseline_m)
        out["stereo_vo_synthetic_600"] = {
            **stats(clocks[1:]), "resolution": list(fr[0].left.shape),
            "stages_mean_ms": stage_means(steps),
            "keyframes": int(sum("local_ba" in st.timings_ms for st in steps)),
            "rig_offset_px": vo.rig_offset.round(3).tolist(),
            **vo_accuracy(est, gt, steps, (50.0, 100.0, 200.0))}
    return out


def print_vo(results: dict) -> None:
    print(f"{'stereo VO':34s} {'mean ms':>8s} {'p95':>6s} {'BA ms':>6s} {'KF':>4s} "
          f"{'end %':>6s} {'deg':>5s} {'t_rel %':>8s} {'r_rel':>6s}  spread (rx..tz), 10 steps")
    for k, v in results.items():
        if not k.startswith("stereo_vo"):
            continue
        print(f"{k:34s} {v['mean_ms']:8.1f} {v['p95_ms']:6.1f} "
              f"{v['stages_mean_ms'].get('local_ba', 0.0):6.1f} {v['keyframes']:4d} "
              f"{v['end_drift_percent']:6.2f} {v['end_rot_deg']:5.2f} {v['t_rel_percent']:8.2f} "
              f"{v['r_rel_deg_per_100m']:6.2f}  {v['normalised_error_spread']}, "
              f"{v['normalised_error_spread_10_steps']}")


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
        self.fps = seq.fps

    def __len__(self) -> int:
        return len(self.seq)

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


# -- loop-pose rejection study (issue 9) -----------------------------------------------------
BEFORE_CHECKS = LoopPoseConfig(pnp_detector_keypoints=True, min_inlier_cells=1,
                               min_icp_structure_fitness=0.0, max_icp_rmse_m=1e9,
                               max_icp_correction_chi2=1e18)
"""The stage before issue 9: detector pairs are PnP measurements, no coverage, structure,
RMSE or ICP-correction checks (everything else as now)."""


def is_wrong(rot_deg: float, trans_m: float, dist_m: float) -> bool:
    """A loop pose is wrong when > 3 deg or > max(15 % of the loop's length, 0.3 m) off
    (the KITTI seq2 snippet's poses are ~13 % short, so a tighter bound would flag it)."""
    return rot_deg > 3.0 or trans_m > max(0.15 * dist_m, 0.3)


def detector_loops(seq, psi_s: float, frames: int | None = None) -> list:
    from loopclosure.config import DetectorConfig
    from loopclosure.detector import LoopDetector

    det = LoopDetector(DetectorConfig(psi_s=psi_s), fps=seq.fps)
    n = len(seq) if frames is None else frames
    return [(r.query_index, r.match_index, r.query_keypoints, r.match_keypoints, r.F)
            for i in range(n) if (r := det.process(seq[i].left, i)).accepted]


def orb_loops(seq, pairs) -> list:
    out = []
    for q, m in pairs:
        orb = orb_fundamental_matches(seq[q].left, seq[m].left)
        out.append((q, m, orb.query, orb.match, orb.F))
    return out


def study(seq, loops, scans: bool) -> dict:
    """Before / now on each loop: ok, errors, reason, ms; and the counts."""
    cal, rows = seq.calibration, []
    for q, m, kq, km, F in loops:
        fq, fm = seq[q], seq[m]
        gt = np.linalg.inv(fm.gt_pose) @ fq.gt_pose
        kw = {"baseline_m": cal.baseline_m, "match_left": fm.left, "match_right": fm.right,
              "query_left": fq.left, "F": F}
        if scans:
            kw.update(query_scan=fq.lidar, match_scan=fm.lidar, T_cam_lidar=cal.T_cam_lidar)
        row = {"query": int(q), "match": int(m), "dist_m": float(np.linalg.norm(gt[:3, 3]))}
        for name, cfg in (("before", BEFORE_CHECKS), ("now", LoopPoseConfig())):
            with Clock() as c:
                lp = estimate_loop_pose(q, m, kq, km, cal.K, config=cfg, **kw)
            r = {"ok": lp.ok, "method": lp.method, "reason": lp.reason, "ms": c.wall,
                 "n_inliers": lp.n_inliers}
            if lp.ok:
                r["rot_err_deg"], r["trans_err_m"] = loop_errors(lp, gt)
                r["wrong"] = is_wrong(r["rot_err_deg"], r["trans_err_m"], row["dist_m"])
            row[name] = r
        rows.append(row)
    out = {"n": len(rows), "loops": rows}
    for name in ("before", "now"):
        res = [r[name] for r in rows]
        out[name] = {"ok": sum(r["ok"] for r in res),
                     "ok_wrong": sum(r["ok"] and r["wrong"] for r in res),
                     "ok_right": sum(r["ok"] and not r["wrong"] for r in res),
                     "mean_ms": float(np.mean([r["ms"] for r in res])) if res else 0.0}
    # true loops: right before; how many of them still pass now
    right_before = [r for r in rows if r["before"]["ok"] and not r["before"]["wrong"]]
    out["true_kept"] = sum(r["now"]["ok"] and not r["now"]["wrong"] for r in right_before)
    out["true_before"] = len(right_before)
    return out


def loop_checks() -> dict:
    """Wrong loop poses from a small detector window, and true-loop pass rates, before and
    after the issue-9 checks. Seed 1 chose the thresholds; seed 0, KITTI seq1 (06) and
    EuRoC are the held-out data the tests assert on; KITTI seq2 (01) chose min_inlier_cells."""
    from slam.datasets.synthetic import make_sequence

    res: dict = {}
    for seed in (1, 0):
        world = CachedFrames(make_sequence(n_frames=520, seed=seed, lidar_azimuth_steps=900))
        loops = detector_loops(world.seq, psi_s=3.0)  # frames not kept: only the loops'
        res[f"synthetic_s{seed}_psi3_stereo"] = study(world, loops, scans=False)
        res[f"synthetic_s{seed}_psi3_stereo_icp"] = study(world, loops, scans=True)
        gt = synthetic_pairs(world.seq.loop_matrix, 40, seed=seed + 10)
        res[f"synthetic_s{seed}_gt_loops_orb"] = study(world, orb_loops(world, gt), scans=False)
    for snip in ("seq1", "seq2"):
        kitti = CachedFrames(load_sequence("kitti", DATA / "kitti_stereo_snippets" / snip))
        res[f"kitti_{snip}_psi1"] = study(kitti, detector_loops(kitti, 1.0, 51), scans=False)
    kitti = CachedFrames(load_sequence("kitti", DATA / "kitti_stereo_snippets" / "seq1"))
    for gap in (3, 6, 10):
        pairs = [(q, q - gap) for q in range(max(5, gap), 51, 3)]
        res[f"kitti_seq1_orb_{gap}_frames"] = study(kitti, orb_loops(kitti, pairs), False)
    euroc = load_sequence("euroc", DATA / "euroc_loop_pairs")
    res["euroc_orb"] = study(euroc, orb_loops(euroc, [(0, 1), (1, 0), (2, 3), (3, 2)]), False)
    return res


def print_loop_checks(res: dict) -> None:
    print(f"{'set':34s} {'n':>4s} | {'before ok':>9s} {'wrong':>5s} {'ms':>6s} | {'now ok':>6s} "
          f"{'wrong':>5s} {'ms':>6s} | true kept")
    for k, v in res.items():
        if k.startswith("_"):
            continue
        b, n = v["before"], v["now"]
        print(f"{k:34s} {v['n']:4d} | {b['ok']:9d} {b['ok_wrong']:5d} {b['mean_ms']:6.0f} | "
              f"{n['ok']:6d} {n['ok_wrong']:5d} {n['mean_ms']:6.0f} | "
              f"{v['true_kept']}/{v['true_before']}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--loop-checks", action="store_true",
                    help="run only the loop-pose rejection study (loop_pose_checks.json)")
    ap.add_argument("--synthetic", action="store_true",
                    help="also time loop poses on 20 loops of the synthetic town (rendered "
                         "lazily: 600 frames, seed 0, the synthetic_kitti test world)")
    ap.add_argument("--vo-only", action="store_true",
                    help="run only the stereo VO part and update its entries in the JSON")
    ap.add_argument("--vo-synthetic", action="store_true",
                    help="also run the stereo VO on the 600-frame seed-0 synthetic town")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "odometry.json")
    args = ap.parse_args()
    cv2.setNumThreads(args.threads)
    if args.vo_only:
        load0 = os.getloadavg()[0]
        res = bench_stereo_vo(args.vo_synthetic)
        old = json.loads(args.out.read_text()) if args.out.exists() else {}
        old = {k: v for k, v in old.items() if not k.startswith("stereo_vo")}
        meta = old.get("_meta", {})
        meta["stereo_vo"] = {"threads": args.threads, "load_avg_1min_start": load0,
                             "load_avg_1min_end": os.getloadavg()[0],
                             "cpu_count": os.cpu_count(),
                             "note": "2-core machine shared with other agents: ms inflated"}
        print_vo(res)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(args.out, json.dumps({**res, **old, "_meta": meta}, indent=2))
        print(f"wrote {args.out}")
        return
    if args.loop_checks:
        load0 = os.getloadavg()[0]
        res = loop_checks()
        res["_meta"] = {"load_avg_1min_start": load0, "load_avg_1min_end": os.getloadavg()[0],
                        "cpu_count": os.cpu_count(), "threads": args.threads,
                        "wrong": "rot > 3 deg or trans > max(15 % of the loop length, 0.3 m)",
                        "note": "2-core machine shared with other agents: ms are inflated"}
        print_loop_checks(res)
        out = args.out.parent / "loop_pose_checks.json"
        out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out, json.dumps(res, indent=2))
        print(f"wrote {out}")
        return
    results: dict = {}
    load0 = os.getloadavg()[0]
    results.update(bench_stereo_vo(args.vo_synthetic))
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
                        "load_avg_1min_start": load0,
                        "cpu_count": os.cpu_count(), "machine": platform.processor() or
                        platform.machine(), "peak_rss_mb":
                        resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}
    print_vo(results)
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
    atomic_write_text(args.out, json.dumps(results, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
