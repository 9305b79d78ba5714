"""Why the match + RANSAC stage costs what it does: the kernels behind it, on one core.

    .venv/bin/python benchmarks/match_kernels.py

- 2-NN + ratio test of 1000 x 1000 L2-normalised 40-d descriptors: the project's
  `ratio_match` (numpy BLAS), its matrix product alone, OpenCV's BFMatcher.knnMatch and torch
  mm + topk; GFLOP/s of the product.
- `findFundamentalMat` (the detector's RANSAC config) on n point pairs, half of them on a
  true epipolar geometry and half random, and on all-random pairs (non-loops).
- The top-N feature cap on the held-out EuRoC loop pairs: inliers at N = 1000 and 400.

Writes benchmarks/results/match_kernels.json.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import cv2
import numpy as np
import torch

from loopclosure.config import DetectorConfig
from loopclosure.features import FeatureConfig, build_extractor
from loopclosure.verification import estimate_fundamental, ratio_match, verify

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("FILDSLAM_SHARED_DATA", REPO.parent / "shared" / "data"))


def ms(f, repeats: int = 30) -> float:
    f()
    t = time.perf_counter()
    for _ in range(repeats):
        f()
    return (time.perf_counter() - t) / repeats * 1e3


def unit(rng, n: int) -> np.ndarray:
    x = rng.normal(size=(n, 40)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def nn_kernels(rng) -> dict:
    q, m = unit(rng, 1000), unit(rng, 1000)
    bf = cv2.BFMatcher(cv2.NORM_L2)
    tq, tm = torch.from_numpy(q), torch.from_numpy(m)
    out = {
        "ratio_match_ms": ms(lambda: ratio_match(q, m, 0.7)),
        "matmul_only_ms": ms(lambda: q @ m.T),
        "cv2_bfmatcher_knn_ms": ms(lambda: bf.knnMatch(q, m, k=2)),
        "torch_mm_topk_ms": ms(lambda: torch.topk(tq @ tm.T, 2, dim=1)),
    }
    out["matmul_gflops"] = 2 * 1000 * 1000 * 40 / (out["matmul_only_ms"] * 1e6)
    return out


def ransac_kernels(rng) -> dict:
    cfg = DetectorConfig().ransac
    K = np.array([[700.0, 0, 320], [0, 700.0, 96], [0, 0, 1]])
    out = {}
    for n in (20, 60, 200, 600):
        X = np.c_[rng.uniform(-10, 10, (n, 2)), rng.uniform(5, 40, n)]
        xm = X @ K.T
        Xq = X + [0.5, 0.0, 1.0]
        xq = Xq @ K.T
        pm, pq = xm[:, :2] / xm[:, 2:], xq[:, :2] / xq[:, 2:]
        pq[n // 2:] = rng.uniform(0, 640, (n - n // 2, 2))
        noise = rng.uniform(0, 640, (n, 2))
        out[f"n{n}_half_inliers_ms"] = ms(lambda a=pq, b=pm: estimate_fundamental(a, b, cfg), 10)
        out[f"n{n}_all_random_ms"] = ms(lambda a=noise, b=pm: estimate_fundamental(a, b, cfg), 10)
    return out


def feature_cap() -> dict:
    root = DATA / "euroc_loop_pairs"
    if not root.is_dir():
        return {"skipped": f"{root} not found"}
    cfg = DetectorConfig()
    ext = build_extractor(FeatureConfig())
    grey = {i: cv2.imread(str(root / f"left_img_{i}.png"), cv2.IMREAD_GRAYSCALE) for i in range(4)}
    feats = {i: ext.extract_local(g) for i, g in grey.items()}
    out = {}
    for cap in (1000, 400):
        def top(i, cap=cap):
            f = feats[i]
            return type(f)(f.keypoints[:cap], f.descriptors[:cap], f.scores[:cap])
        out[f"cap{cap}"] = {
            f"{a}_{b}": verify(top(a), top(b), cfg.matching, cfg.ransac, cfg.seed).n_inliers
            for a, b in ((0, 1), (2, 3), (0, 2))}
    out["tau"] = cfg.min_inliers
    return out


def main() -> None:
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    rng = np.random.default_rng(0)
    res = {"nn_1000x1000x40": nn_kernels(rng), "fundamental_ransac": ransac_kernels(rng),
           "euroc_feature_cap_inliers": feature_cap(), "load_avg": list(os.getloadavg())}
    for section, rows in res.items():
        print(f"[{section}]")
        if isinstance(rows, dict):
            for k, v in rows.items():
                print(f"  {k:28s} {v:.2f}" if isinstance(v, float) else f"  {k:28s} {v}")
    out = REPO / "benchmarks" / "results" / "match_kernels.json"
    out.write_text(json.dumps(res, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
