"""Row screening of the match stage: time saved and decisions kept, on real local features.

Pool: the detector's local features (default extractor) of every KITTI snippet frame (seq1 =
KITTI 06, seq2 = KITTI 01) and of the four EuRoC loop-pair images. Query sets, 5 candidates
each, verified through LoopDetector.verify_candidates as a query is (with screening: every
candidate's sample first, then by sampled matches):
- revisit: frame k against 5 consecutive frames k + 6 .. k + 10 of its own snippet (a place
  seen again; most candidates verify);
- new place: frame k against 5 frames of the other snippet (nothing verifies);
- random: 5 frames drawn from the pool (the 52,480-frame benchmark's pairing).
For each similarity kernel (--kernels: float32, int8; matching.kernel) and screen_fraction
(None = every row, in similarity order), and for 0.3 with the early stop at 3 x tau (the
default until the screened walk), it reports match + RANSAC ms per query (mean / p95), and
against the first kernel's None row: the share of queries with the same kept candidate and
inlier count, the same verified decision (>= tau), and candidates screened out that had
the matches they were screened for (the loss alpha bounds). EuRoC img_0/img_1 and img_2/img_3 inliers
through the detector's path (need = tau) for each fraction. Prints a table and writes
benchmarks/results/match_screen.json.

    .venv/bin/python benchmarks/match_screen.py [--fractions 0.2 0.3 0.4 0.5] [--repeats 3]
        [--kernels float32 int8]
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
DATA = Path(os.environ.get("FILDSLAM_SHARED_DATA", ROOT.parent / "shared" / "data"))

from machine import describe as describe_machine  # benchmarks/machine.py

from loopclosure.config import DetectorConfig
from loopclosure.database import PlaceDatabase
from loopclosure.detector import LoopDetector
from loopclosure.features.extractor import build_extractor
from loopclosure.types import LocalFeatures
from loopclosure.verification import ratio_match, verify
from slam.datasets.images import read_grey
from slam.run_folder import atomic_write_text
from slam.threads import apply_thread_budget

RESULTS = ROOT / "benchmarks" / "results" / "match_screen.json"


def pool_features() -> tuple[list, dict[str, list[int]]]:
    """Local features of the snippets' frames and the EuRoC images, and their index groups."""
    ext = build_extractor(DetectorConfig().features)
    feats, groups = [], {}
    for seq in ("seq1", "seq2"):
        files = sorted((DATA / "kitti_stereo_snippets" / seq / "image_l").glob("*.png"))
        groups[seq] = list(range(len(feats), len(feats) + len(files)))
        feats += [ext.extract_local(read_grey(f)) for f in files]
    groups["euroc"] = list(range(len(feats), len(feats) + 4))
    feats += [ext.extract_local(read_grey(DATA / "euroc_loop_pairs" / f"left_img_{k}.png"))
              for k in range(4)]
    return feats, groups


def query_sets(groups: dict[str, list[int]], rng: np.random.Generator) -> dict[str, list]:
    sets: dict[str, list] = {"revisit": [], "new place": [], "random": []}
    everyone = groups["seq1"] + groups["seq2"] + groups["euroc"]
    for seq, other in (("seq1", "seq2"), ("seq2", "seq1")):
        ids = groups[seq]
        for k in range(len(ids) - 10):
            sets["revisit"].append((ids[k], ids[k + 6:k + 11]))
            sets["new place"].append((ids[k], list(rng.choice(groups[other], 5, replace=False))))
        for k in ids:
            rest = [i for i in everyone if i != k]
            sets["random"].append((k, list(rng.choice(rest, 5, replace=False))))
    return sets


def run_policy(fraction, feats, db, sets, repeats: int, early_stop: float | None = None,
               kernel: str = "float32") -> dict:
    cfg = DetectorConfig.model_validate({"verification": {"screen_fraction": fraction,
                                                          "early_stop_tau_factor": early_stop},
                                         "matching": {"kernel": kernel}})
    det = LoopDetector(cfg, fps=10.0, extractor=object())
    out = {}
    for name, queries in sets.items():
        times, kept = [], []
        for q, cands in queries:
            hits = [(int(c), 1.0 - 0.01 * j) for j, c in enumerate(cands)]
            best_t = np.inf
            for _ in range(repeats):  # the fastest of `repeats`: load spikes hit all alike
                f = feats[q]  # a fresh query array: no cached int8 quantisation carries over
                fresh = LocalFeatures(f.keypoints, f.descriptors.copy(), f.scores)
                res, best, t = det.verify_candidates(fresh, hits, database=db)
                best_t = min(best_t, t["match"] + t["ransac"])
            times.append(best_t)
            kept.append({"best": None if best is None else best.index,
                         "inliers": 0 if best is None else best.n_inliers,
                         "screened": [(c.index, int(c.status.rsplit("for ", 1)[1].split()[0]))
                                      for c in res if "screened" in c.status]})
        out[name] = {"ms": times, "kept": kept}
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fractions", type=float, nargs="+", default=[0.2, 0.3, 0.4, 0.5])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--kernels", nargs="+", default=["float32", "int8"],
                    choices=["float32", "int8"], help="similarity products (matching.kernel)")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)
    apply_thread_budget(1)
    t0 = time.perf_counter()
    feats, groups = pool_features()
    print(f"pool: {len(feats)} frames ({time.perf_counter() - t0:.0f} s)", flush=True)
    cfg = DetectorConfig()
    tau = cfg.inlier_floor()
    db = PlaceDatabase(1, cfg, 10.0, local_dim=feats[0].descriptors.shape[1])
    for i, lf in enumerate(feats):
        db.push(i, np.ones(1, np.float32), lf)
    stored = [db.local(i) for i in range(len(feats))]
    sets = query_sets(groups, np.random.default_rng(0))
    policies = [(k, f, e) for k in args.kernels
                for f, e in [(None, None), *((f, None) for f in args.fractions), (0.3, 3.0)]]
    results = {f"{k}/{f}/{e}": run_policy(f, feats, db, sets, args.repeats, e, k)
               for k, f, e in policies}
    ref = results[f"{args.kernels[0]}/None/None"]  # every row is compared with this one
    rows = []
    for kernel, f, stop in policies:
        row = {"kernel": kernel, "screen_fraction": f, "early_stop_tau_factor": stop}
        for name in sets:
            r = results[f"{kernel}/{f}/{stop}"][name]
            ms = np.asarray(r["ms"])
            same_best = np.mean([a["best"] == b["best"] and a["inliers"] == b["inliers"]
                                 for a, b in zip(r["kept"], ref[name]["kept"], strict=True)])
            same_dec = np.mean([(a["inliers"] >= tau) == (b["inliers"] >= tau)
                                for a, b in zip(r["kept"], ref[name]["kept"], strict=True)])
            lost = 0  # screened out, yet the full match has the matches it was screened for
            for (q, _), k in zip(sets[name], r["kept"], strict=True):
                lost += sum(len(ratio_match(feats[q].descriptors, stored[c].descriptors))
                            >= need for c, need in k["screened"])
            row[name] = {"ms_mean": float(ms.mean()), "ms_p95": float(np.percentile(ms, 95)),
                         "same_kept": float(same_best), "same_decision": float(same_dec),
                         "screened": int(sum(len(k["screened"]) for k in r["kept"])),
                         "screened_yet_reaching_need": int(lost), "queries": len(ms)}
        screen = None if f is None else (f, cfg.verification.screen_alpha)
        e = groups["euroc"]
        matching = cfg.matching.model_copy(update={"kernel": kernel})
        row["euroc_inliers"] = {
            f"{a}-{b}": verify(feats[e[a]], stored[e[b]], matching, cfg.ransac, cfg.seed,
                               min_matches=tau, screen=screen).n_inliers
            for a, b in ((1, 0), (0, 1), (3, 2), (2, 3), (0, 2))}
        rows.append(row)
        print(f"{kernel:7s} fraction {f!s:5s} stop {stop!s:4s} " + "  ".join(
            f"{n}: {row[n]['ms_mean']:5.2f}/{row[n]['ms_p95']:5.2f} ms same {row[n]['same_kept']:.3f}"
            f" lost {row[n]['screened_yet_reaching_need']}" for n in sets)
            + f"  EuRoC {row['euroc_inliers']}", flush=True)
    report = {"rows": rows, "tau": tau, "alpha": cfg.verification.screen_alpha,
              "pool_frames": len(feats), "repeats": args.repeats,
              "reference": f"{args.kernels[0]}, every row (screen_fraction None)",
              "machine": dict(describe_machine(), load_avg_end=os.getloadavg())}
    atomic_write_text(args.out, json.dumps(report, indent=1))
    print(f"wrote {args.out}")
    return report


if __name__ == "__main__":
    main()
