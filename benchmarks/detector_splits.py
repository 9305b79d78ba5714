"""The detector on every declared data set (loopclosure/splits.py): acceptance rules compared.

    .venv/bin/python benchmarks/detector_splits.py [--split select|test|all] [--heads FILE]
                                                   [--label NAME] [--cache FILE]
                                                   [--precision f32|bf16|int8]
                                                   [--set matching.distinct_px=17.1 ...]
    .venv/bin/python benchmarks/detector_splits.py --table [--label NAME] [--precision P]

For each item the detector runs once with every top-5 candidate verified (inlier counts down
to 8, no early stop) and the candidates are kept, with each query's inliers against the frame
0.5 s before it; the acceptance rules are then applied offline with the paper's temporal
check (beta 2): the fixed inlier count tau (the paper; preset `paper`), the a-contrario rule
log10 NFA <= x (loopclosure/acceptance.py), the relative rule at alpha
(loopclosure/decision.py `relative_tau`; a set without that reference, the EuRoC pairs, has
no relative sweep: the rule holds it to tau) and the coverage rule at a cell count (the
kept candidate's inlier cells, over the inlier floor). For each rule and threshold:
precision, recall, and the recall at 100 % precision of the sweep.
- synthetic/seedN, synthetic/seedN@WxH: `fildslam synth --seed N --no-lidar` (600 frames;
  rendered at W x H, default 640x192), its GT loop labels, psi 40 s; also scored with the
  co-visible truth (`inliers_covisible`, `nfa_covisible`, `coverage_covisible`, ...): a
  detection outside the GT's 6 m / 40 deg rule is correct when its frames see the same
  walls (slam/datasets/synthetic/covisibility.py), recall still counts the GT's queries;
- vpr_corridor/{select,test}: the reference traverse of that half's places (1 s apart), then
  its queries 1000 s later, labels from
  ground_truth_new.npy;
- kitti_snippets/seq2: its 51 frames may only retrieve the 51 of seq1 (other places):
  negatives only;
- kitti_snippets/seq2@stereo-revisit: KITTI 01 as a stereo revisit (the right camera's odd
  frames 1000 s after the left camera's even ones, KITTI 06's frames before them as
  distractors; slam/datasets/stereo_revisit.py), the towns' GT rule on the poses;
- euroc_pairs: the 2 loop pairs and the 4 non-loop pairs between them, matched directly,
  on the left images as the pipeline gets them (undistorted and rectified); the raw
  images' counts are kept beside them (`pairs_raw`).

Updates benchmarks/results/detector_splits.json: one entry per heads file (`runs.shipped`,
`runs.heads_e20`, ...: the file's sha256, fit items and local layer, each item's split and
curves); a heads file runs at its own local layer and input normalisation. `--table` prints
a run's markdown table.
Runs with `--precision bf16 | int8` (the shipped heads with the CNN in reduced precision, a
runtime comparison) go to benchmarks/results/detector_splits_precision.json instead, same
schema, so that neither file grows past a few MB; `--table --precision P` reads it.
`--set KEY=VALUE` (detector config keys, YAML values; needs `--label`) runs the shipped heads
with a changed matcher or verification: the run records its `config_overrides` and a note,
so it is a configuration candidate, never a heads candidate; such a run goes to a file of
its own, benchmarks/results/detector_splits_variants/LABEL.json (same schema, so that no file
grows past 2 MB; `--table --label` finds them, `variant_runs()` reads them all).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import platform
import re
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from realtime import set_field  # benchmarks/realtime.py

from loopclosure.acceptance import homography_score_ratio, log10_nfa, pair_inlier_cells
from loopclosure.config import NFA_MIN_INLIERS, DetectorConfig, TemporalConfig
from loopclosure.decision import relative_tau
from loopclosure.detector import LoopDetector
from loopclosure.features import build_extractor
from loopclosure.splits import ITEMS, split_of, vpr_places
from loopclosure.verification import verify
from slam.datasets import load_sequence
from slam.datasets.stereo_revisit import stereo_revisit_stream
from slam.run_folder import atomic_write_text

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
RESULTS = Path(__file__).resolve().parent / "results" / "detector_splits.json"
PRECISION_RESULTS = RESULTS.with_name("detector_splits_precision.json")
VARIANT_DIR = RESULTS.with_name("detector_splits_variants")
DEFAULT_HEADS = (Path(__file__).resolve().parents[1] / "loopclosure" / "weights"
                 / "efficientnet_lite0_heads.pt")
SYNTHETIC_SIZE = (640, 192)
TAUS = list(range(8, 121, 2))
CELLS = list(range(1, 41))
NFAS = [float(x) for x in np.arange(-40, 10.5, 1.0)]
ALPHAS = [round(float(a), 2) for a in np.arange(0.05, 1.51, 0.05)]


def _grey(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise FileNotFoundError(f"{path}: not a readable image")
    return img


def _gather_config(base: DetectorConfig) -> DetectorConfig:
    """Every candidate verified, inlier counts kept down to 8, the relative rule's
    reference inliers recorded."""
    return base.model_copy(update={
        "min_inliers": 8,  # relative: every query's reference inliers recorded too
        "acceptance": base.acceptance.model_copy(update={"rule": "relative"}),
        "verification": base.verification.model_copy(
            update={"ransac_min_matches": 8, "early_stop_tau_factor": None,
                    "screen_fraction": None}),
        "temporal": base.temporal.model_copy(update={"beta": 1})})


def _run_sequence(images, times, cfg: DetectorConfig, fps: float) -> list[dict]:
    det = LoopDetector(_gather_config(cfg), fps=fps)
    rows = []
    for i, (img, t) in enumerate(zip(images, times, strict=True)):
        r = det.process(img, i, timestamp=float(t))
        planar = (None if r.F is None else round(homography_score_ratio(
            r.query_keypoints, r.match_keypoints, r.F, cfg.ransac.threshold_px, cfg.seed), 4))
        rows.append({"query": i, "size": [int(img.shape[1]), int(img.shape[0])],
                     "reference_inliers": r.reference_inliers, "planarity": planar,
                     "kept": [-1 if r.match_index is None else int(r.match_index),
                              int(r.n_inlier_cells)],
                     "candidates": [[int(c.index), float(c.similarity), int(c.n_matches),
                                     int(c.n_inliers)] for c in r.candidates]})
    return rows


def gather_synthetic(seed: int, cfg: DetectorConfig, work: Path,
                     size: tuple[int, int] = SYNTHETIC_SIZE, yaw_deg: float = 0.0) -> dict:
    from slam.datasets.factory import load_sequence
    from slam.datasets.synthetic.write import synth_command

    root = work / (f"seed{seed}" + ("" if size == SYNTHETIC_SIZE else f"_{size[0]}x{size[1]}")
                   + (f"_yaw{yaw_deg:g}" if yaw_deg else ""))
    if not (root / "poses" / "00.txt").is_file():
        synth_command(root, frames=600, seed=seed, width=size[0], height=size[1], lidar=False,
                      progress=False, revisit_yaw_deg=yaw_deg)
    seq = load_sequence("kitti", root, sequence="00")
    gt = np.load(root / "loops" / "00.npy", allow_pickle=False)
    rows = _run_sequence([seq[i].left for i in range(len(seq))], seq.timestamps, cfg, seq.fps)
    data = {"rows": rows, "gt_pairs": np.argwhere(gt > 0).tolist(), "n": len(seq)}
    data["covisible"] = covisible_candidates(seed, data, size, yaw_deg)
    return data


def covisible_candidates(seed: int, data: dict, size: tuple[int, int] = SYNTHETIC_SIZE,
                         yaw_deg: float = 0.0) -> list[list]:
    """[query, match, fraction] of every verified candidate outside the GT rule that sees
    at least COVISIBLE_FRACTION of the query's view (slam/datasets/synthetic/covisibility.py).
    The world is rebuilt from its seed at its image size; its GT must be the gathered one."""
    from slam.datasets.synthetic import make_sequence
    from slam.datasets.synthetic.covisibility import COVISIBLE_FRACTION, Covisibility

    seq = make_sequence(n_frames=data["n"], seed=seed, width=size[0], height=size[1],
                        lidar=False, revisit_yaw_deg=yaw_deg)
    if np.argwhere(seq.loop_matrix > 0).tolist() != data["gt_pairs"]:
        raise ValueError(f"synthetic seed {seed}: the rebuilt world's GT loops differ from "
                         "the gathered ones (another world version?)")
    cov, gt = Covisibility(seq), {tuple(p) for p in data["gt_pairs"]}
    out = []
    for row in data["rows"]:
        for idx, _sim, _n, k in row["candidates"]:
            if k > 0 and (row["query"], idx) not in gt:
                frac = cov.fraction(row["query"], idx)
                if frac >= COVISIBLE_FRACTION:
                    out.append([row["query"], idx, round(frac, 3)])
    return out


def gather_vpr(half: str, cfg: DetectorConfig) -> dict:
    root = DATA / "vpr_corridor"
    gt = np.load(root / "ground_truth_new.npy", allow_pickle=True)  # known shared file
    places = vpr_places(half)
    pos = {p: k for k, p in enumerate(places)}
    refs = [_grey(root / "ref" / f"{p:07d}.jpg") for p in places]
    queries = [int(q) for q, r in gt if set(r) & set(places) and int(q) in pos]
    imgs = refs + [_grey(root / "query" / f"{q:07d}.jpg") for q in queries]
    times = [float(k) for k in range(len(refs))] + [1000.0 + k for k in range(len(queries))]
    truth = {int(q): [pos[int(r)] for r in refs_ if int(r) in pos] for q, refs_ in gt}
    pairs = [[len(refs) + k, m] for k, q in enumerate(queries) for m in truth[q]]
    rows = _run_sequence(imgs, times, cfg, fps=1.0)
    return {"rows": rows, "gt_pairs": pairs, "n": len(imgs)}


def gather_kitti_negatives(cfg: DetectorConfig) -> dict:
    f1 = sorted((DATA / "kitti_stereo_snippets" / "seq1" / "image_l").glob("*.png"))
    f2 = sorted((DATA / "kitti_stereo_snippets" / "seq2" / "image_l").glob("*.png"))
    imgs = [_grey(f) for f in f1 + f2]
    kcfg = cfg.model_copy(update={"psi_s": len(f1) / 10.0})
    rows = _run_sequence(imgs, [i / 10.0 for i in range(len(imgs))], kcfg, fps=10.0)
    return {"rows": rows[len(f1):], "gt_pairs": [], "n": len(imgs)}


def gather_stereo_revisit(cfg: DetectorConfig) -> dict:
    """KITTI 01 as a stereo revisit after KITTI 06's frames (slam/datasets/stereo_revisit.py);
    the rows of the queries only, as for the negatives."""
    root = DATA / "kitti_stereo_snippets"
    stream = stereo_revisit_stream(load_sequence("kitti", root / "seq2"),
                                   load_sequence("kitti", root / "seq1"))
    rows = _run_sequence(stream.images, stream.timestamps, cfg, fps=10.0)
    return {"rows": rows[stream.n_database:],
            "gt_pairs": np.argwhere(stream.loop_matrix > 0).tolist(), "n": len(stream.images)}


def euroc_left_images(rectified: bool = True) -> list[np.ndarray]:
    """The EuRoC pairs' left images 0-3: as the pipeline gets them (slam/datasets/euroc.py,
    undistorted and rectified), or raw (k1 = -0.28, which a fundamental matrix cannot model)."""
    root = DATA / "euroc_loop_pairs"
    if not rectified:
        return [_grey(root / f"left_img_{k}.png") for k in range(4)]
    seq = load_sequence("euroc", root)
    return [seq[k].left for k in range(4)]


def _euroc_pairs(imgs: list[np.ndarray], cfg: DetectorConfig) -> list[dict]:
    ext = build_extractor(cfg.features)
    feats = [ext.extract_local(img) for img in imgs]
    pairs = []
    for a, b, true in [(0, 1, 1), (2, 3, 1), (0, 2, 0), (0, 3, 0), (1, 2, 0), (1, 3, 0)]:
        v = verify(feats[b], feats[a], cfg.matching, cfg.ransac, cfg.seed)
        cells = pair_inlier_cells(v.matches[v.inliers], feats[b].keypoints,
                                  feats[a].keypoints, cfg.acceptance.coverage_grid)
        pairs.append({"query": b, "match": a, "true": true, "matches": v.n_matches,
                      "inliers": v.n_inliers, "cells": cells,
                      "size": [int(imgs[b].shape[1]), int(imgs[b].shape[0])]})
    return pairs


def gather_euroc(cfg: DetectorConfig) -> dict:
    """The pairs scored on the pipeline's (rectified) images; the raw images' counts kept
    beside them (`pairs_raw`, scored on nothing: docs/RESULTS.md, "EuRoC through the
    product's loader")."""
    return {"pairs": _euroc_pairs(euroc_left_images(), cfg),
            "pairs_raw": _euroc_pairs(euroc_left_images(rectified=False), cfg)}


def _round_points(node, digits: int = 6):
    """A copy with the floats of every curve point rounded (precision and recall: 6
    decimals are far below one query's share of any set)."""
    if isinstance(node, dict):
        if "threshold" in node:
            return {k: round(v, digits) if isinstance(v, float) else v for k, v in node.items()}
        return {k: _round_points(v, digits) for k, v in node.items()}
    if isinstance(node, list):
        return [_round_points(v, digits) for v in node]
    return node


def compact_json(data: dict) -> str:
    """Indented JSON with each curve point on one line, its floats rounded (the file stays
    under 2 MB)."""
    text = json.dumps(_round_points(data), indent=1)
    return re.sub(r"\{\n\s+(\"threshold\"[^{}]*?)\n\s+\}",
                  lambda m: "{" + re.sub(r",\n\s+", ", ", m.group(1)) + "}", text) + "\n"


def file_sha256(path: Path) -> str:
    """Content hash of a heads file, so a run names the exact file it measured."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def score(rule: str, n: int, k: int, size, threshold_px: float, cells: int = 0) -> float:
    """Larger is more confident: inliers (rules inliers, relative), -log10 NFA or the
    inliers' grid cells (coverage), the last two with the rules' inlier floor."""
    if rule in ("inliers", "relative"):
        return float(k)
    if k < NFA_MIN_INLIERS:
        return -np.inf
    if rule == "coverage":
        return float(cells)
    return -log10_nfa(n, k, size[0], size[1], threshold_px)


def _best(row: dict, rule: str, threshold_px: float) -> tuple[int, float]:
    """The detector's best candidate (most inliers) and its score under `rule`."""
    verified = [c for c in row["candidates"] if c[3] > 0]
    if not verified:
        return -1, -np.inf
    idx, _sim, n, k = max(verified, key=lambda c: c[3])
    cells = 0
    if rule == "coverage":  # the detector's kept candidate is this one, with its cells
        kept, cells = row.get("kept", (None, 0))
        if kept != idx:
            raise ValueError(f"coverage rule: query {row['query']}: the gathered kept "
                             f"candidate {kept} is not the most-inlier one {idx}")
    return idx, score(rule, n, k, row["size"], threshold_px, cells)


def evaluate_sequence(data: dict, rule: str, thresholds: list[float], threshold_px: float,
                      temporal: TemporalConfig | None = None, covisible: bool = False) -> dict:
    """Precision / recall per threshold with the temporal check (`temporal`: the run's beta
    and tolerance; None: the default's), and recall at 100 % P.

    covisible: a detection outside the GT rule whose frames are co-visible (synthetic worlds,
    `data["covisible"]`) is correct (`tp_covisible`), not a false positive; recall still
    counts the GT rule's queries only."""
    temporal = TemporalConfig() if temporal is None else temporal
    beta, tolerance = temporal.beta, temporal.tolerance_frames
    gt = {(q, m) for q, m in data["gt_pairs"]}
    gt_queries = {q for q, _ in gt}
    seen = {(q, m) for q, m, _f in data.get("covisible", [])} if covisible else set()
    best = [_best(r, rule, threshold_px) for r in data["rows"]]
    out = []
    for thr in thresholds:
        if rule == "relative":  # thr is alpha; the query's tau from its reference inliers
            cfg = DetectorConfig(acceptance={"rule": "relative", "relative_alpha": thr})
            ok = [m >= 0 and s >= relative_tau(cfg, r.get("reference_inliers"))
                  for (m, s), r in zip(best, data["rows"], strict=True)]
        else:
            ok = [m >= 0 and s >= thr for m, s in best]
        tp = fp = tp_cov = 0
        for k, row in enumerate(data["rows"]):
            chain = range(k - beta + 1, k + 1)
            if k - beta + 1 < 0 or not all(ok[j] for j in chain):
                continue
            ms = [best[j][0] for j in chain]
            if np.any(np.abs(np.diff(ms)) > tolerance):
                continue
            if (row["query"], best[k][0]) in gt:
                tp += 1
            elif (row["query"], best[k][0]) in seen:
                tp_cov += 1
            else:
                fp += 1
        out.append({"threshold": thr, "tp": tp, "fp": fp,
                    **({"tp_covisible": tp_cov} if covisible else {}),
                    "precision": (tp + tp_cov) / (tp + tp_cov + fp) if tp + tp_cov + fp
                    else 1.0,
                    "recall": tp / len(gt_queries) if gt_queries else 0.0})
    perfect = [o for o in out if o["fp"] == 0]
    return {"curve": out, "n_gt_queries": len(gt_queries),
            "recall_at_100_precision": max((o["recall"] for o in perfect), default=0.0),
            "max_fp": max(o["fp"] for o in out)}


def evaluate_pairs(data: dict, rule: str, thresholds: list[float], threshold_px: float) -> dict:
    out = []
    for thr in thresholds:
        acc = [score(rule, p["matches"], p["inliers"], p["size"], threshold_px,
                     p.get("cells", 0)) >= thr for p in data["pairs"]]
        tp = sum(a and p["true"] for a, p in zip(acc, data["pairs"], strict=True))
        fp = sum(a and not p["true"] for a, p in zip(acc, data["pairs"], strict=True))
        out.append({"threshold": thr, "tp": tp, "fp": fp,
                    "precision": tp / (tp + fp) if tp + fp else 1.0, "recall": tp / 2})
    perfect = [o for o in out if o["fp"] == 0]
    return {"curve": out, "n_gt_queries": 2,
            "recall_at_100_precision": max((o["recall"] for o in perfect), default=0.0),
            "max_fp": max(o["fp"] for o in out)}


def synthetic_item(name: str) -> tuple[int, tuple[int, int], float]:
    """'synthetic/seed3' -> (3, (640, 192), 0); 'synthetic/seed3@320x96' -> (3, (320, 96),
    0); 'synthetic/seed3@yaw30' -> (3, (640, 192), 30): the cameras turned 30 deg after the
    first lap (SyntheticConfig.revisit_yaw_deg)."""
    seed, _, variant = name.removeprefix("synthetic/seed").partition("@")
    if variant.startswith("yaw"):
        return int(seed), SYNTHETIC_SIZE, float(variant.removeprefix("yaw"))
    if not variant:
        return int(seed), SYNTHETIC_SIZE, 0.0
    w, h = variant.split("x")
    return int(seed), (int(w), int(h)), 0.0


def gather(name: str, cfg: DetectorConfig, work: Path) -> dict:
    if name.startswith("synthetic/seed"):
        seed, size, yaw = synthetic_item(name)
        return gather_synthetic(seed, cfg, work, size, yaw)
    if name.startswith("vpr_corridor/"):
        return gather_vpr(name.split("/")[1], cfg)
    if name == "kitti_snippets/seq2":
        return gather_kitti_negatives(cfg)
    if name == "kitti_snippets/seq2@stereo-revisit":
        return gather_stereo_revisit(cfg)
    if name == "euroc_pairs":
        return gather_euroc(cfg)
    raise KeyError(f"no gatherer for {name}")


def evaluate(name: str, data: dict, cfg: DetectorConfig) -> dict:
    """Every rule against the item's labels, with the run's RANSAC threshold and temporal
    check; synthetic worlds also with the co-visible truth (`inliers_covisible`, ...)."""
    px = cfg.ransac.threshold_px

    def seq(rule: str, grid: list[float], covisible: bool = False) -> dict:
        return evaluate_sequence(data, rule, grid, px, cfg.temporal, covisible)

    fn = (lambda rule, grid: evaluate_pairs(data, rule, grid, px)) if "pairs" in data else seq
    out = {"inliers": fn("inliers", TAUS), "nfa": fn("nfa", [-x for x in NFAS]),
           "coverage": fn("coverage", CELLS)}
    if "pairs" not in data and all("reference_inliers" in r for r in data["rows"]):
        out["relative"] = seq("relative", ALPHAS)
    if "pairs_raw" in data:  # reported beside the pairs, scored on nothing
        out["raw_images"] = {"pairs": [{k: q[k] for k in ("query", "match", "true", "matches",
                                                         "inliers", "cells")}
                                       for q in data["pairs_raw"]]}
    if "covisible" in data:
        out["inliers_covisible"] = seq("inliers", TAUS, True)
        out["nfa_covisible"] = seq("nfa", [-x for x in NFAS], True)
        out["coverage_covisible"] = seq("coverage", CELLS, True)
        if "relative" in out:
            out["relative_covisible"] = seq("relative", ALPHAS, True)
    return out


def _at_and_best(block: dict, tau: float) -> tuple[dict, dict | None]:
    """The curve point at tau and the highest-recall point with no false positive."""
    at = next(o for o in block["curve"] if o["threshold"] == tau)
    perfect = [o for o in block["curve"] if o["fp"] == 0]
    return at, max(perfect, key=lambda o: (o["recall"], -o["threshold"]), default=None)


def markdown_table(run: dict, cfg: DetectorConfig) -> str:
    """One row per set: recall and precision at the default operating point (the coverage
    rule at min_cells) and the recall at 100 % precision of its sweep, then the same for the
    paper's fixed tau (towns: precision with the co-visible truth, the GT rule's in
    brackets; recall at 100 % P with the co-visible truth)."""
    cells, tau = cfg.acceptance.min_cells, cfg.min_inliers
    header = (f"| set | split | coverage >= {cells} cells: recall | precision | recall at "
              f"100 % P (loosest cells) | tau = {tau}: recall | precision | recall at 100 % P "
              "(loosest tau) |")
    lines = [header, "|---|---|---|---|---|---|---|---|"]

    def cells_of(r: dict, rule: str, threshold: float) -> list[str]:
        block = r[rule]
        at, best = _at_and_best(r.get(f"{rule}_covisible", block), threshold)
        prec = f"{at['precision']:.3f}"
        if f"{rule}_covisible" in r:
            gt_at, _ = _at_and_best(block, threshold)
            prec += f" ({gt_at['precision']:.3f})"
        if block["n_gt_queries"] == 0:
            return ["negatives only", f"{prec}, {at['fp']} false loops", "-"]
        r100 = (f"{best['recall']:.3f} ({best['threshold']:g})" if best and best["recall"]
                else "0.000")
        return [f"{at['recall']:.3f}", prec, r100]

    order = {item.name: k for k, item in enumerate(ITEMS)}
    for name, r in sorted(run["results"].items(), key=lambda kv: order.get(kv[0], len(order))):
        row = [name, r["split"], *cells_of(r, "coverage", cells), *cells_of(r, "inliers", tau)]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def variant_runs() -> dict[str, dict]:
    """Every `--set` run, by label (one file each in VARIANT_DIR)."""
    runs = {}
    for path in sorted(VARIANT_DIR.glob("*.json")):
        runs.update(json.loads(path.read_text())["runs"])
    return runs


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--split", choices=["select", "test", "all"], default="all")
    parser.add_argument("--heads", type=Path, default=None, help="heads file (default: shipped)")
    parser.add_argument("--label", default=None,
                        help="name of this run in the results file (default: shipped / the "
                             "heads file's stem)")
    parser.add_argument("--work", type=Path, default=Path("/tmp/fildslam_splits"))
    parser.add_argument("--cache", type=Path, default=None,
                        help="JSON of gathered candidates to reuse / write")
    parser.add_argument("--precision", choices=["f32", "bf16", "int8"], default="f32",
                        help="CNN precision (features.precision; bf16 / int8: label "
                             "<label>_<precision> in detector_splits_precision.json, a "
                             "runtime comparison, never a heads candidate)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="detector config override (e.g. matching.distinct_px=17.1); "
                             "needs --label")
    parser.add_argument("--items", nargs="+", default=None, metavar="NAME",
                        help="only these declared items (of --split); the run's other "
                             "items stay as they are in the results file")
    parser.add_argument("--table", action="store_true",
                        help="print the markdown table of the run LABEL (default shipped) "
                             "from the results file and stop")
    args = parser.parse_args(argv)
    cfg = DetectorConfig()
    if args.set and (args.label is None or args.heads is not None
                     or not re.fullmatch(r"[\w.@-]+", args.label)):
        parser.error("--set needs --label, a file name (letters, digits, _ . @ -), and the "
                     "shipped heads")
    if args.precision != "f32":
        results_file = PRECISION_RESULTS
    elif args.set:
        results_file = VARIANT_DIR / f"{args.label}.json"
    else:
        results_file = RESULTS
    if args.table:
        label = args.label or "shipped"
        if args.precision != "f32" and not label.endswith(f"_{args.precision}"):
            label = f"{label}_{args.precision}"
        runs = json.loads(results_file.read_text())["runs"] if results_file.is_file() else {}
        if label not in runs and args.precision == "f32":
            runs = variant_runs()  # a --set run
        if label not in runs:
            raise SystemExit(f"no run {label!r} in {results_file} or {VARIANT_DIR}")
        run = runs[label]
        print(markdown_table(run, cfg))
        return run
    if args.set:
        data = cfg.model_dump(mode="json")
        for item in args.set:
            key, sep, value = item.partition("=")
            if not sep:
                parser.error(f"--set {item!r}: expected KEY=VALUE")
            set_field(data, key, value)
        cfg = DetectorConfig.model_validate(data)
    if args.heads is not None:  # the heads' own layer and input (a candidate carries its own)
        meta = torch.load(args.heads, weights_only=True)["meta"]
        cfg = cfg.model_copy(update={"features": cfg.features.model_copy(
            update={"heads_path": args.heads, "local_layer": meta.get("layer"),
                    "input_normalisation": meta.get("input_normalisation", "imagenet")})})
    if args.precision != "f32":
        cfg = cfg.model_copy(update={"features": cfg.features.model_copy(
            update={"precision": args.precision})})
    names = [i.name for i in ITEMS if i.split != "fit" and i.stage == "detector"
             and args.split in ("all", i.split)]
    if args.items is not None:
        unknown = sorted(set(args.items) - set(names))
        if unknown:
            parser.error(f"--items {unknown}: not declared {args.split} items "
                         "(loopclosure/splits.py)")
        names = [n for n in names if n in args.items]
    cache = {}
    if args.cache is not None and args.cache.is_file():
        cache = json.loads(args.cache.read_text())
    for name in names:
        if name in cache and name.startswith("synthetic/seed") and "covisible" not in cache[name]:
            seed, size, yaw = synthetic_item(name)  # a cache gathered before it
            cache[name]["covisible"] = covisible_candidates(seed, cache[name], size, yaw)
        if name not in cache:
            t0 = time.perf_counter()
            cache[name] = gather(name, cfg, args.work)
            print(f"{name}: gathered in {time.perf_counter() - t0:.0f} s", flush=True)
            if args.cache is not None:
                atomic_write_text(args.cache, json.dumps(cache))
    results = {name: evaluate(name, cache[name], cfg) for name in names}
    for rule in ("inliers", "nfa", "relative", "coverage", "inliers_covisible",
                 "nfa_covisible", "relative_covisible", "coverage_covisible"):
        print(f"\nrule {rule}: recall at 100 % precision per set")
        for name in names:
            if rule not in results[name]:
                continue
            r = results[name][rule]
            print(f"  {name:24s} R@100P {r['recall_at_100_precision']:.3f}  "
                  f"(queries {r['n_gt_queries']}, max fp {r['max_fp']})")
    heads_file = args.heads or Path(cfg.features.heads_path or DEFAULT_HEADS)
    meta = torch.load(heads_file, weights_only=True)["meta"]
    label = args.label or ("shipped" if args.heads is None else args.heads.stem)
    if args.precision != "f32":
        label = f"{label}_{args.precision}"
    saved = json.loads(results_file.read_text()) if results_file.is_file() else {"runs": {}}
    run = saved["runs"].get(label, {"results": {}})
    run.update({"heads": str(heads_file), "heads_sha256": file_sha256(heads_file),
                "heads_fit_items": meta.get("fit_items"), "heads_layer": meta.get("layer"),
                "heads_input_normalisation": meta.get("input_normalisation", "imagenet"),
                "heads_sources": meta.get("attention_training", {}).get("sources"),
                "precision": args.precision})
    if args.precision != "f32":  # tests/test_splits.py: a note keeps it out of the candidates
        run["note"] = f"the same heads with the CNN in {args.precision} (benchmarks/precision.py)"
    if args.set:
        run["config_overrides"] = list(args.set)
        run["note"] = "the shipped heads with detector overrides: " + ", ".join(args.set)
    run["results"].update({name: {"split": split_of(name), **results[name]} for name in names})
    saved["runs"][label] = run
    saved["machine"] = platform.platform()
    atomic_write_text(results_file, compact_json(saved))
    print(f"wrote {results_file} ({label})")
    result = run
    return result


if __name__ == "__main__":
    main()
