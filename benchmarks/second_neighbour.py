"""What the distinct second neighbour (`matching.distinct_px`) costs and changes per candidate.

    .venv/bin/python benchmarks/second_neighbour.py

On real KITTI frames with the default local features (1000 per frame): an overlapping pair
(seq1 frames 0 and 2) and a non-loop pair (seq1 0 against seq2 0), the ratio test's pairs and
time on one core, plain and with the second neighbour outside DISTINCT_PX of the first, and
the RANSAC inliers of each. The detection effect (recall at 100 % precision on select) is in
benchmarks/results/detector_splits_variants/distinct_r*.json, the loop-corrected ATE in
acceptance_ate.json, the per-query cost in loop_detection_policies.json.

Writes benchmarks/results/second_neighbour.json.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import cv2
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from machine import describe as describe_machine  # benchmarks/machine.py
from match_kernels import ms  # benchmarks/match_kernels.py

from loopclosure.config import DetectorConfig, MatchingConfig
from loopclosure.features import FeatureConfig, build_extractor
from loopclosure.presets import DISTINCT_PX
from loopclosure.verification import Distinct, ratio_match, verify
from slam.run_folder import atomic_write_text

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("FILDSLAM_SHARED_DATA", REPO.parent / "shared" / "data"))
RESULTS = REPO / "benchmarks" / "results" / "second_neighbour.json"


def main() -> dict:
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    root = DATA / "kitti_stereo_snippets"
    if not root.is_dir():
        raise SystemExit(f"{root} not found: the benchmark needs the KITTI snippets")
    ext = build_extractor(FeatureConfig())

    def local(seq: str, k: int):
        files = sorted((root / seq / "image_l").glob("*.png"))
        return ext.extract_local(cv2.imread(str(files[k]), cv2.IMREAD_GRAYSCALE))

    cfg = DetectorConfig()
    distinct_cfg = MatchingConfig(distinct_px=DISTINCT_PX)
    query = local("seq1", 0)
    rows = {}
    for name, stored in (("kitti seq1 0 vs 2 (overlapping)", local("seq1", 2)),
                         ("kitti seq1 0 vs seq2 0 (non-loop)", local("seq2", 0))):
        q, m = query.descriptors, stored.descriptors
        d = Distinct(stored.keypoints.astype("float64"), DISTINCT_PX)
        rows[name] = {
            "n_query_features": len(q), "n_stored_features": len(m),
            "plain_matches": len(ratio_match(q, m, 0.7)),
            "distinct_matches": len(ratio_match(q, m, 0.7, distinct=d)),
            "plain_inliers": verify(query, stored, cfg.matching, cfg.ransac).n_inliers,
            "distinct_inliers": verify(query, stored, distinct_cfg, cfg.ransac).n_inliers,
            "plain_ms": ms(lambda q=q, m=m: ratio_match(q, m, 0.7)),
            "distinct_ms": ms(lambda q=q, m=m, d=d: ratio_match(q, m, 0.7, distinct=d)),
        }
    print(f"distinct second neighbour, radius {DISTINCT_PX} px, one core")
    print("| pair | matches plain / distinct | inliers plain / distinct | ms plain / distinct |")
    print("|---|---|---|---|")
    for name, r in rows.items():
        print(f"| {name} | {r['plain_matches']} / {r['distinct_matches']} | "
              f"{r['plain_inliers']} / {r['distinct_inliers']} | "
              f"{r['plain_ms']:.2f} / {r['distinct_ms']:.2f} |")
    result = {"distinct_px": DISTINCT_PX, "pairs": rows, "machine": describe_machine(),
              "load_avg": list(os.getloadavg())}
    atomic_write_text(RESULTS, json.dumps(result, indent=1) + "\n")
    print(f"wrote {RESULTS}")
    return result


if __name__ == "__main__":
    main()
