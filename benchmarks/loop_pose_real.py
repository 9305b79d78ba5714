"""Loop-pose accuracy and calibration on real same-place pairs with ground truth.

A loop's metric pose is what the back end corrects the map with, so its error and the
honesty of its covariance matter as much as the detection. Pairs: KITTI snippet frames
(q, q - d) for d in 3 / 6 / 10 and every 3rd q (kitti_stereo_snippets, official ground
truth; 2-12 m apart, the same direction), and the EuRoC pairs (Vicon). Each pair goes the
pipeline's way: the detector's local features, ratio test + RANSAC F (tau 30), then
`estimate_loop_pose` with the ORB extras, the match frame's stereo and, as `fildslam run`
does, the stereo VO's running right-image offset at the query frame (`vo_offset`), against
no offset (`no_offset`).

Reported per set and offset mode: poses returned ok, the median and largest translation
error, the median ratio |t_est| / |t_true| (a depth stretch shows here), gross errors (ok but
off by more than 0.5 m + 10 % of the distance or 2 deg) and the per-axis RMS of error /
reported sigma (1 is calibrated). Splits (loopclosure/splits.py): kitti_snippets/seq1 is fit,
seq2 and the EuRoC pairs are test. Nothing is chosen here.

Usage: .venv/bin/python benchmarks/loop_pose_real.py
Prints a table and writes benchmarks/results/loop_pose_real.json.
"""

from __future__ import annotations

import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from loopclosure.config import DetectorConfig
from loopclosure.features.extractor import build_extractor
from loopclosure.splits import split_of
from loopclosure.verification import verify
from odometry.geometry import se3_inverse, se3_log
from odometry.loop_pose import estimate_loop_pose
from odometry.stereo import StereoOdometry
from slam.datasets.factory import load_sequence
from slam.run_folder import atomic_write_text

DATA = REPO.parent / "shared" / "data"
RESULTS = REPO / "benchmarks" / "results" / "loop_pose_real.json"
GAPS = (3, 6, 10)
MODES = ("no_offset", "vo_offset")


def vo_offsets(seq) -> list[np.ndarray]:
    """The stereo VO's rig-offset estimate after each frame (what the pipeline passes)."""
    vo = StereoOdometry(seq.calibration.K, seq.calibration.baseline_m)
    out = []
    for i in range(len(seq)):
        vo.step(seq[i].left, seq[i].right, i)
        out.append(vo.rig_offset)
    return out


def gross(err: np.ndarray, dist: float) -> bool:
    return bool(np.linalg.norm(err[3:]) > 0.5 + 0.1 * dist
                or np.degrees(np.linalg.norm(err[:3])) > 2.0)


def pair_rows(seq, pairs, offsets, extractor, cfg: DetectorConfig) -> dict[str, list[dict]]:
    feats, rows = {}, {mode: [] for mode in MODES}
    cal = seq.calibration
    for q, m in pairs:
        for i in (q, m):
            if i not in feats:
                feats[i] = extractor.extract_local(seq[i].left)
        ver = verify(feats[q], feats[m], cfg.matching, cfg.ransac)
        fq, fm = seq[q], seq[m]
        G = se3_inverse(fm.gt_pose) @ fq.gt_pose
        base = {"query": q, "match": m, "inliers": ver.n_inliers,
                "dist_m": float(np.linalg.norm(G[:3, 3]))}
        for mode in MODES:
            if ver.n_inliers < cfg.min_inliers:
                rows[mode].append({**base, "ok": False, "reason": "detector: under tau"})
                continue
            inl = ver.matches[ver.inliers]
            offset = offsets[q] if mode == "vo_offset" and offsets is not None else None
            lp = estimate_loop_pose(q, m, feats[q].keypoints[inl[:, 0]],
                                    feats[m].keypoints[inl[:, 1]], cal.K,
                                    baseline_m=cal.baseline_m, match_left=fm.left,
                                    match_right=fm.right, query_left=fq.left, F=ver.F,
                                    right_offset_px=offset)
            row = {**base, "ok": lp.ok, "reason": lp.reason,
                   "offset_px": None if offset is None else [float(c) for c in offset]}
            if lp.ok:
                err = se3_log(se3_inverse(G) @ lp.T_match_query)
                row.update(err=err.tolist(), sigma=np.sqrt(np.diag(lp.covariance)).tolist(),
                           scale=float(np.linalg.norm(lp.T_match_query[:3, 3])
                                       / max(base["dist_m"], 1e-9)),
                           gross=gross(err, base["dist_m"]))
            rows[mode].append(row)
    return rows


def summarise(rows: list[dict]) -> dict:
    ok = [r for r in rows if r["ok"]]
    out = {"pairs": len(rows), "ok": len(ok),
           "gross": sum(r["gross"] for r in ok)}
    if ok:
        E, S = np.array([r["err"] for r in ok]), np.array([r["sigma"] for r in ok])
        terr = np.linalg.norm(E[:, 3:], axis=1)
        out.update(
            median_trans_err_m=float(np.median(terr)), max_trans_err_m=float(terr.max()),
            median_rot_err_deg=float(np.degrees(np.median(np.linalg.norm(E[:, :3], axis=1)))),
            median_scale=float(np.median([r["scale"] for r in ok])),
            rms_normalised_error=np.sqrt(((E / S) ** 2).mean(0)).round(2).tolist())
    return out


def main() -> dict:
    cfg = DetectorConfig()
    extractor = build_extractor(cfg.features)
    sets = {}
    t0 = time.perf_counter()
    for snip in ("seq1", "seq2"):
        seq = load_sequence("kitti", DATA / "kitti_stereo_snippets" / snip)
        pairs = [(q, q - d) for d in GAPS for q in range(d, len(seq), 3)]
        sets[f"kitti_snippets/{snip}"] = pair_rows(seq, pairs, vo_offsets(seq), extractor, cfg)
    euroc = load_sequence("euroc", DATA / "euroc_loop_pairs")
    sets["euroc_pairs"] = pair_rows(euroc, [(1, 0), (0, 1), (3, 2), (2, 3)],
                                    vo_offsets(euroc), extractor, cfg)
    summary = {name: {"split": split_of(name), **{mode: summarise(rows[mode]) for mode in MODES}}
               for name, rows in sets.items()}
    print(f"{'set':22s} {'split':6s} {'offset':10s} {'ok':>7s} {'gross':>5s} {'med t err':>9s} "
          f"{'max':>6s} {'med scale':>9s}  rms error / sigma (rx ry rz tx ty tz)")
    for name, s in summary.items():
        for mode in MODES:
            r = s[mode]
            if not r["ok"]:
                print(f"{name:22s} {s['split']:6s} {mode:10s} {r['ok']:3d}/{r['pairs']:<3d}")
                continue
            print(f"{name:22s} {s['split']:6s} {mode:10s} {r['ok']:3d}/{r['pairs']:<3d} "
                  f"{r['gross']:5d} {r['median_trans_err_m']:9.3f} {r['max_trans_err_m']:6.2f} "
                  f"{r['median_scale']:9.3f}  {r['rms_normalised_error']}")
    result = {"summary": summary, "pairs": sets, "seconds": time.perf_counter() - t0,
              "machine": platform.platform()}
    atomic_write_text(RESULTS, json.dumps(result, indent=1) + "\n")
    print(f"wrote {RESULTS}")
    return result


if __name__ == "__main__":
    main()
