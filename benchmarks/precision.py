"""The CNN in bf16 or int8 (`features.precision`, OpenVINO) against f32: speed and accuracy.

    .venv/bin/python benchmarks/precision.py [--repeats 10]

bf16 and int8 (the local pass quantised by NNCF on generated calibration images) change the
CNN's outputs, so they are options only with their accuracy measured (issue 10). For each
precision, with the default extractor otherwise:
- speed: global and local pass ms (mean of --repeats calls after a warm-up, 2 CNN threads) at
  KITTI resolution (seq1, 1226x370) and at 640x192 (the same frame resized);
- output change: cosine between the f32 and bf16 global descriptors of every 5th KITTI frame;
- vpr_corridor test places 55-110: recall@1 of the global descriptor (global pass at scale
  2.0, as tests/test_detector.py) and after re-ranking its top 5 by inliers;
- EuRoC loop pairs: inliers through the detector's path (stored side through the int8 local
  store), both directions, and the non-loop img_0 / img_2;
- KITTI same-place pairs 5 frames apart (both snippets): median inliers.
Synthetic recall at 100 % precision per split: `benchmarks/detector_splits.py --precision bf16`
(or int8).
Writes benchmarks/results/precision.json (with the machine: bf16 needs AVX512-BF16 or AMX,
and runs in f32 elsewhere, which the record says).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from machine import describe as describe_machine  # benchmarks/machine.py

from loopclosure.config import DetectorConfig
from loopclosure.evaluation import place_recall_at_1
from loopclosure.features import FeatureConfig, build_extractor
from loopclosure.local_store import LocalStore
from loopclosure.splits import vpr_places
from loopclosure.verification import verify
from slam.datasets.images import read_grey
from slam.run_folder import atomic_write_text

DATA = Path(os.environ.get("FILDSLAM_SHARED_DATA", ROOT.parent / "shared" / "data"))
RESULTS = ROOT / "benchmarks" / "results" / "precision.json"
PRECISIONS = ("f32", "bf16", "int8")


def timed(f, repeats: int) -> float:
    f()
    t0 = time.perf_counter()
    for _ in range(repeats):
        f()
    return (time.perf_counter() - t0) / repeats * 1e3


def speed(ext, repeats: int) -> dict:
    kitti = read_grey(DATA / "kitti_stereo_snippets" / "seq1" / "image_l" / "000000.png")
    small = cv2.resize(kitti, (640, 192), interpolation=cv2.INTER_AREA)
    return {f"{name}_{p}_ms": timed(lambda img=img, p=p: getattr(ext, f"extract_{p}")(img),
                                    repeats)
            for name, img in (("kitti_1226x370", kitti), ("640x192", small))
            for p in ("global", "local")}


def vpr_recall(precision: str, cfg: DetectorConfig) -> dict:
    root = DATA / "vpr_corridor"
    ext = build_extractor(FeatureConfig(global_scale=2.0, precision=precision))
    gt = np.load(root / "ground_truth_new.npy", allow_pickle=True)  # known shared file
    truth = {int(q): {int(r) for r in refs} for q, refs in gt}
    q = [ext.extract(read_grey(f)) for f in sorted((root / "query").glob("*.jpg"))]
    r = [ext.extract(read_grey(f)) for f in sorted((root / "ref").glob("*.jpg"))]
    test = vpr_places("test")
    r_global, r_rerank = place_recall_at_1(q, r, truth, test, cfg)
    return {"recall_at_1_global": r_global, "recall_at_1_reranked": r_rerank,
            "queries": len(test)}


def detector_inliers(ext, cfg: DetectorConfig) -> dict:
    """EuRoC pairs and KITTI same-place pairs, the stored side through the int8 store."""
    def stored(local):
        store = LocalStore(cfg.store, dim=local.descriptors.shape[1])
        store.put(0, local)
        return store.get(0)

    def inl(a, b):
        return verify(a, stored(b), cfg.matching, cfg.ransac, cfg.seed).n_inliers

    eu = [ext.extract_local(read_grey(DATA / "euroc_loop_pairs" / f"left_img_{k}.png"))
          for k in range(4)]
    out = {"euroc": {f"{a}-{b}": inl(eu[a], eu[b])
                     for a, b in ((1, 0), (0, 1), (3, 2), (2, 3), (0, 2))}}
    for seq in ("seq1", "seq2"):
        files = sorted((DATA / "kitti_stereo_snippets" / seq / "image_l").glob("*.png"))
        feats = [ext.extract_local(read_grey(f)) for f in files[::5]]
        out[f"kitti_{seq}_median_inliers_5_apart"] = float(np.median(
            [inl(feats[k + 1], feats[k]) for k in range(len(feats) - 1)]))
    return out


def global_agreement(exts: dict) -> dict:
    files = sorted((DATA / "kitti_stereo_snippets" / "seq1" / "image_l").glob("*.png"))[::5]
    imgs = [read_grey(f) for f in files]
    g = {p: np.stack([e.extract_global(i) for i in imgs]) for p, e in exts.items()}
    cos = np.sum(g["f32"] * g["bf16"], axis=1) / (
        np.linalg.norm(g["f32"], axis=1) * np.linalg.norm(g["bf16"], axis=1))
    out = {"global_cosine_min": float(cos.min()), "global_cosine_mean": float(cos.mean()),
           "frames": len(imgs)}
    if "int8" in g:  # int8 quantises the local pass only: the global pass stays f32
        out["int8_global_equal_f32"] = bool(np.array_equal(g["f32"], g["int8"]))
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)
    cfg = DetectorConfig()
    exts = {p: build_extractor(FeatureConfig(precision=p, num_threads=2)) for p in PRECISIONS}
    rows = {}
    for p, ext in exts.items():
        row = speed(ext, args.repeats)
        row["compiled_precision"] = ext.runner.compiled_precision
        row.update(detector_inliers(ext, cfg))
        row["vpr_corridor_test"] = vpr_recall(p, cfg)
        rows[p] = row
        print(p, json.dumps(row), flush=True)
    report = {"rows": rows, "agreement": global_agreement(exts), "tau": cfg.min_inliers,
              "machine": describe_machine()}
    print(json.dumps(report["agreement"]))
    atomic_write_text(args.out, json.dumps(report, indent=1) + "\n")
    print(f"wrote {args.out}")
    return report


if __name__ == "__main__":
    main()
