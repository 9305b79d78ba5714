"""Feature-extraction benchmark: ms per image of the global and local passes per backbone /
local method at KITTI (1241x376) and synthetic (640x192) resolution, and (--accuracy) the
measurements behind the chosen layers: vpr_corridor global recall@1 and local matching on
EuRoC loop pairs / KITTI snippet frames.

    .venv/bin/python benchmarks/features.py [--threads 2] [--repeats 5] [--accuracy]

Writes benchmarks/results/features.json. ResNet50 runs with random weights (timing only: no
ResNet50 weights ship offline).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from loopclosure.features import FeatureConfig, build_extractor
from loopclosure.types import LocalFeatures

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("FILDSLAM_SHARED_DATA", REPO.parent / "shared" / "data"))
RESOLUTIONS = {"kitti_1241x376": (376, 1241), "synthetic_640x192": (192, 640)}
SETUPS = {
    "efficientnet-lite0+attention": {},
    "resnet50+l2norm (random weights)": {"backbone": "resnet50", "allow_random_weights": True},
    "sift (local only)": {"local_method": "sift"},
    "xfeat (local only)": {"local_method": "xfeat"},
}


def test_image(hw: tuple[int, int]) -> np.ndarray:
    """A real KITTI frame resized to hw (textured like the real input)."""
    path = DATA / "kitti_stereo_snippets" / "seq1" / "image_l" / "000000.png"
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        rng = np.random.default_rng(0)
        img = cv2.GaussianBlur(rng.integers(0, 255, (376, 1241), dtype=np.uint8), (5, 5), 2)
    return cv2.resize(img, (hw[1], hw[0]), interpolation=cv2.INTER_AREA)


def time_ms(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(times))


def timings(repeats: int) -> list[dict]:
    rows = []
    for name, kw in SETUPS.items():
        try:
            ext = build_extractor(FeatureConfig(**kw))
        except ImportError as exc:
            print(f"skip {name}: {exc}")
            continue
        for res, hw in RESOLUTIONS.items():
            img = test_image(hw)
            row = {"setup": name, "resolution": res,
                   "local_ms": time_ms(lambda e=ext, i=img: e.extract_local(i), repeats),
                   "n_local": len(ext.extract_local(img))}
            if kw.get("local_method") is None:
                row["global_ms"] = time_ms(lambda e=ext, i=img: e.extract_global(i), repeats)
            rows.append(row)
            print(row, flush=True)
    return rows


def mutual_ratio(a: LocalFeatures, b: LocalFeatures, ratio: float = 0.7) -> tuple[int, int]:
    """(mutual ratio-test matches, RANSAC fundamental-matrix inliers at 3 px)."""
    if len(a) < 2 or len(b) < 2:
        return 0, 0
    d = np.sqrt(np.maximum(2 - 2 * a.descriptors @ b.descriptors.T, 0))
    nn2 = np.argsort(d, axis=1)[:, :2]
    rows = np.arange(len(d))
    ok = (d[rows, nn2[:, 0]] < ratio * d[rows, nn2[:, 1]]) & (d.argmin(0)[nn2[:, 0]] == rows)
    if ok.sum() < 8:
        return int(ok.sum()), 0
    cv2.setRNGSeed(0)
    _, mask = cv2.findFundamentalMat(a.keypoints[ok], b.keypoints[nn2[ok, 0]], cv2.FM_RANSAC,
                                     3.0, 0.99)
    return int(ok.sum()), 0 if mask is None else int(mask.sum())


def vpr_recall(cfg: FeatureConfig) -> float:
    root = DATA / "vpr_corridor"
    gt = np.load(root / "ground_truth_new.npy", allow_pickle=True)
    ext = build_extractor(cfg)
    q, r = ([ext.extract_global(cv2.imread(str(f))) for f in sorted((root / d).glob("*.jpg"))]
            for d in ("query", "ref"))
    top = (np.stack(q) @ np.stack(r).T).argmax(axis=1)
    return float(np.mean([top[int(i)] in list(refs) for i, refs in gt]))


def local_matching(cfg: FeatureConfig) -> dict:
    ext = build_extractor(cfg)
    eu = {i: ext.extract_local(cv2.imread(str(DATA / "euroc_loop_pairs" / f"left_img_{i}.png"),
                                          0)) for i in range(4)}
    files = sorted((DATA / "kitti_stereo_snippets" / "seq1" / "image_l").glob("*.png"))[:30:5]
    kit = [ext.extract_local(cv2.imread(str(f), 0)) for f in files]
    return {"euroc_0_1": mutual_ratio(eu[0], eu[1]), "euroc_2_3": mutual_ratio(eu[2], eu[3]),
            "euroc_0_2_nonpair": mutual_ratio(eu[0], eu[2]),
            "kitti_5_frames_apart_inliers": float(np.mean(
                [mutual_ratio(kit[i], kit[i + 1])[1] for i in range(len(kit) - 1)]))}


def accuracy() -> dict:
    glob_rows = []
    for layer in ("stage5", "stage6", "head"):
        for pooling in ("gap", "gem"):
            cfg = FeatureConfig(global_layer=layer, pooling=pooling, global_scale=2.0)
            glob_rows.append({"layer": layer, "pooling": pooling, "global_scale": 2.0,
                              "recall_at_1": vpr_recall(cfg)})
            print(glob_rows[-1], flush=True)
    loc_rows = []
    for kw in ({"local_layer": "stage4", "heads_path": None}, {}, {"local_method": "sift"},
               {"local_method": "xfeat"}):
        try:
            loc_rows.append({"config": str(kw), **local_matching(FeatureConfig(**kw))})
        except ImportError as exc:
            print(f"skip {kw}: {exc}")
        print(loc_rows[-1], flush=True)
    return {"vpr_corridor_global": glob_rows, "local_matching": loc_rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--accuracy", action="store_true")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" /
                    "features.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    result = {"threads": args.threads, "repeats": args.repeats, "machine": platform.processor()
              or platform.machine(), "cpu_count": os.cpu_count(),
              "load_average_at_start": os.getloadavg(), "timings": timings(args.repeats)}
    if args.accuracy:
        result["accuracy"] = accuracy()
    print(f"\n{'setup':36s} {'resolution':18s} {'global ms':>10s} {'local ms':>9s} {'N':>5s}")
    for r in result["timings"]:
        g = f"{r['global_ms']:.1f}" if "global_ms" in r else "-"
        print(f"{r['setup']:36s} {r['resolution']:18s} {g:>10s} {r['local_ms']:9.1f} "
              f"{r['n_local']:5d}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
