"""Why the match + RANSAC stage costs what it does: the kernels behind it, on one core.

    .venv/bin/python benchmarks/match_kernels.py

- 2-NN + ratio test of 1000 x 1000 L2-normalised 40-d descriptors (real KITTI pairs when
  available: an overlapping one and a non-loop one): the project's `ratio_match`, its
  float32 product alone (`similarities`, ONNX Runtime's Gemm) beside numpy's (OpenBLAS, as
  OPENBLAS_CORETYPE leaves it), OpenCV's BFMatcher.knnMatch and torch mm + topk; GFLOP/s of
  both products. Then the alternatives measured and not adopted: the int8 x int8 -> int32
  (torch._int_mm, exact; ONNX Runtime's MatMulInteger, exact) and bf16 (torch, AMX where
  present) products alone, the two row
  passes (argmax, max) any exact 2-NN needs after the product, and `bf16_screened`, an exact
  matcher built on the bf16 product (per-row error bound, `ratio_match` re-check of the rows
  it leaves undecided; asserted to give `ratio_match`'s pairs) timed against `ratio_match`;
  and the project's int8 kernel (`ratio_match(kernel="int8")`, loopclosure/match_int8.py, on
  ONNX Runtime's int8 product; asserted to give the float32 pairs) on float stored rows and
  on the local store's decoded codes.
- `findFundamentalMat` (the detector's RANSAC config) on n point pairs, half of them on a
  true epipolar geometry and half random, and on all-random pairs (non-loops).
- The top-N feature cap on the held-out EuRoC loop pairs: inliers at N = 1000 and 400, and
  through the int8 local store (the detector's path).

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
from machine import describe as describe_machine  # benchmarks/machine.py

from loopclosure.config import DetectorConfig
from loopclosure.features import FeatureConfig, build_extractor
from loopclosure.local_store import LocalStore
from loopclosure.match_int8 import int8_product
from loopclosure.match_product import similarities
from loopclosure.types import LocalFeatures
from loopclosure.verification import estimate_fundamental, ratio_match, verify
from slam.run_folder import atomic_write_text

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("FILDSLAM_SHARED_DATA", REPO.parent / "shared" / "data"))


def ms(f, repeats: int = 10, trials: int = 7) -> float:
    """Best of `trials` means over `repeats` calls (the least disturbed by other load)."""
    f()
    best = np.inf
    for _ in range(trials):
        t = time.perf_counter()
        for _ in range(repeats):
            f()
        best = min(best, (time.perf_counter() - t) / repeats * 1e3)
    return best


def unit(rng, n: int) -> np.ndarray:
    x = rng.normal(size=(n, 40)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


_EPS_BF16 = 2.0**-8 + 2.0**-9 * (1.0 + 2.0**-8) + 1e-5  # |bf16 dot - dot| / (|q||m|)


def bf16_screened(q: np.ndarray, m: np.ndarray, ratio: float = 0.7) -> np.ndarray:
    """Ratio-test pairs from a bf16 product (float32 sums): a row is decided when no
    similarity within the bound eps could change its test, else re-checked by ratio_match."""
    prod = torch.from_numpy(q).to(torch.bfloat16) @ torch.from_numpy(m).to(torch.bfloat16).T
    sim = prod.view(torch.int16).numpy()  # non-negative bf16 values sort like int16
    rows = np.arange(len(q))
    best = sim.argmax(1)
    v1 = sim[rows, best]
    sim[rows, best] = np.int16(-32768)
    v2 = sim.max(1)
    s1, s2 = torch.from_numpy(np.stack([v1, v2])).view(torch.bfloat16).double().numpy()
    eps = np.linalg.norm(q, axis=1) * np.linalg.norm(m, axis=1).max() * _EPS_BF16
    r2 = ratio * ratio

    def fails(a, b):
        return np.maximum(1 - a, 0) >= r2 * np.maximum(1 - b, 0)

    ok = (v1 >= 0) & (v2 >= 0)
    sure = ok & (s1 - s2 > 2 * eps) & ~fails(s1 - eps, s2 + eps)
    undecided = np.nonzero(~sure & ~(ok & fails(s1 + eps, s2 - eps)))[0]
    exact = ratio_match(q[undecided], m, ratio)
    out = np.r_[np.c_[rows[sure], best[sure]], np.c_[undecided[exact[:, 0]], exact[:, 1]]]
    return out[np.argsort(out[:, 0], kind="stable")]


def real_pairs(rng) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Descriptors of a KITTI loop-like pair (seq1 frames 0, 2) and a non-loop pair (seq1 0
    vs seq2 0), 1000 features each; random unit vectors without the data."""
    root = DATA / "kitti_stereo_snippets"
    if not root.is_dir():
        return {"random": (unit(rng, 1000), unit(rng, 1000))}
    ext = build_extractor(FeatureConfig())

    def desc(seq, k):
        files = sorted((root / seq / "image_l").glob("*.png"))
        return ext.extract_local(cv2.imread(str(files[k]), cv2.IMREAD_GRAYSCALE)).descriptors

    q = desc("seq1", 0)
    return {"kitti seq1 0 vs 2 (overlapping)": (q, desc("seq1", 2)),
            "kitti seq1 0 vs seq2 0 (non-loop)": (q, desc("seq2", 0))}


def product_kernels(q: np.ndarray, m: np.ndarray) -> dict:
    """The pieces of an exact 2-NN: products (float32 / int8 / bf16) and the row passes."""
    sim = q @ m.T
    ort_mm = int8_product()  # ONNX Runtime MatMulInteger, one thread
    qa = (np.rint(q * 127).astype(np.int16) + 128).astype(np.uint8)
    mt = np.ascontiguousarray(np.rint(m * 127).astype(np.int8).T)
    exact = (qa.astype(np.int32) - 128) @ mt.astype(np.int32)
    assert np.array_equal(ort_mm(qa, mt), exact)  # an exact integer product
    bf = cv2.BFMatcher(cv2.NORM_L2)
    tq, tm = torch.from_numpy(q), torch.from_numpy(m)
    q8, m8 = (torch.from_numpy(np.rint(x * 127).astype(np.int8)) for x in (q, m))
    qb, mb = tq.to(torch.bfloat16), tm.to(torch.bfloat16)
    return {
        "argmax_pass_ms": ms(lambda: sim.argmax(axis=1)),
        "max_pass_ms": ms(lambda: sim.max(axis=1)),
        "int8_int_mm_product_ms": ms(lambda: torch._int_mm(q8, m8.T)),
        "int8_onnxruntime_product_ms": ms(lambda: ort_mm(qa, mt)),
        "bf16_product_ms": ms(lambda: qb @ mb.T),
        "cv2_bfmatcher_knn_ms": ms(lambda: bf.knnMatch(q, m, k=2)),
        "torch_mm_topk_ms": ms(lambda: torch.topk(tq @ tm.T, 2, dim=1)),
    }


def nn_kernels(rng) -> dict:
    """Per candidate: the matchers and, for the first pair, the product / pass kernels."""
    out = {}
    for k, (name, (q, m)) in enumerate(real_pairs(rng).items()):
        assert np.array_equal(bf16_screened(q, m), ratio_match(q, m, 0.7))
        store = LocalStore(DetectorConfig().store, dim=m.shape[1])
        store.put(0, LocalFeatures(np.zeros((len(m), 2), np.float32), m,
                                   np.ones(len(m), np.float32)))
        decoded = store.get(0).descriptors  # the detector's path: int8 codes, decoded
        for stored in (m, decoded):
            assert np.array_equal(ratio_match(q, stored, 0.7, kernel="int8"),
                                  ratio_match(q, stored, 0.7, kernel="float32"))
        row = {"n_query_features": len(q), "n_stored_features": len(m),
               "ratio_matches": len(ratio_match(q, m, 0.7)),
               "ratio_match_ms": ms(lambda q=q, m=m: ratio_match(q, m, 0.7, kernel="float32")),
               "bf16_screened_ms": ms(lambda q=q, m=m: bf16_screened(q, m)),
               "ratio_match_int8_store_ms": ms(
                   lambda q=q, d=decoded: ratio_match(q, d, 0.7, kernel="float32")),
               # the project's int8 kernel (loopclosure/match_int8.py): float stored rows,
               # the store's decoded codes, and the same with a query not seen before (its
               # quantisation included; a query is matched against 5 candidates)
               "int8_kernel_ms": ms(lambda q=q, m=m: ratio_match(q, m, 0.7, kernel="int8")),
               "int8_kernel_store_ms": ms(
                   lambda q=q, d=decoded: ratio_match(q, d, 0.7, kernel="int8")),
               "int8_kernel_store_new_query_ms": ms(
                   lambda q=q, d=decoded: ratio_match(q.copy(), d, 0.7, kernel="int8")),
               "matmul_only_ms": ms(lambda q=q, m=m: q @ m.T),  # numpy (OpenBLAS)
               # the matcher's own float32 product (loopclosure/match_product.py: ONNX
               # Runtime's Gemm, whatever OPENBLAS_CORETYPE says)
               "similarities_only_ms": ms(lambda q=q, m=m: similarities(q, m))}
        if k == 0:
            row.update(product_kernels(q, m))
        row["matmul_gflops"] = 2 * len(q) * len(m) * 40 / (row["matmul_only_ms"] * 1e6)
        row["similarities_gflops"] = 2 * len(q) * len(m) * 40 / (row["similarities_only_ms"]
                                                                 * 1e6)
        out[name] = row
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
    store = LocalStore(cfg.store, dim=40)
    for i, f in feats.items():
        store.put(i, f)
    out["through_int8_store"] = {  # the detector's path: query float, stored frame int8
        f"{a}_{b}": verify(feats[a], store.get(b), cfg.matching, cfg.ransac, cfg.seed).n_inliers
        for a, b in ((0, 1), (2, 3), (0, 2))}
    out["tau"] = cfg.min_inliers
    return out


def main() -> None:
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    rng = np.random.default_rng(0)
    load_start = list(os.getloadavg())
    res = {"nn_1000x1000x40": nn_kernels(rng), "fundamental_ransac": ransac_kernels(rng),
           "euroc_feature_cap_inliers": feature_cap(), "load_avg_start": load_start,
           "machine": describe_machine(),
           "load_avg": list(os.getloadavg()),
           "note": "2-core machine shared with other agents: timings can be inflated; "
                   "compare rows of one run"}
    for section, rows in res.items():
        print(f"[{section}]")
        if isinstance(rows, dict):
            for k, v in rows.items():
                if isinstance(v, dict) and section == "nn_1000x1000x40":
                    print(f"  {k}")
                    for kk, vv in v.items():
                        print(f"    {kk:34s} {vv:.3f}" if isinstance(vv, float)
                              else f"    {kk:34s} {vv}")
                else:
                    print(f"  {k:36s} {v:.3f}" if isinstance(v, float) else f"  {k:36s} {v}")
        else:
            print(f"  {rows}")
    out = REPO / "benchmarks" / "results" / "match_kernels.json"
    atomic_write_text(out, json.dumps(res, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
