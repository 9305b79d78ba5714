"""FILD++ detector timing: the paper's per-stage table and a 52,480-frame database scaling run.

1. Pipeline table (paper Table "Average execution time"): LoopDetector.process over real
   KITTI snippet frames (seq1 then seq2) and the synthetic world when available, for each
   backbone (efficientnet-lite0 with its shipped weights; resnet50 with RANDOM weights, for
   timing only). The snippets have no revisits and only 51 frames each, so the non-search
   window is shortened to --window frames to exercise add / search / match / RANSAC.
2. Scaling (paper Table "New College with 52480 images"): 52,480 global descriptors drawn
   from a model fitted to real ones (mean + covariance of real descriptors, AR(1) temporal
   correlation matched to real consecutive-frame similarity, with revisits), inserted through
   the FIFO into hnswlib (M = 48, ef = 40), searched every frame (top 5). Match + RANSAC are
   timed on every --verify-every-th query against 5 candidates drawn from a pool of real
   stored local features (their cost does not depend on the database size).

Run: .venv/bin/python benchmarks/loop_detection.py [--frames 52480] [--pipeline-frames 20]
Writes benchmarks/results/loop_detection.json (--out FILE). Uses at most 2 threads. The
machine record names the OpenBLAS kernels that ran and any ISA-limiting variables
(`openblas_kernels`, `isa_limits`); results/loop_detection_openblas_auto.json is a run of the
earlier numpy product (commit 54fb90b) with OPENBLAS_CORETYPE unset (docs/RESULTS.md).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "2")

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from machine import describe as describe_machine  # benchmarks/machine.py

from loopclosure.config import DetectorConfig
from loopclosure.database import PlaceDatabase
from loopclosure.detector import STAGES, LoopDetector
from loopclosure.presets import DISTINCT_PX, DISTINCT_TAU
from loopclosure.types import LocalFeatures
from slam.run_folder import atomic_write_text

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("FILDSLAM_SHARED_DATA", REPO.parent / "shared" / "data"))
RESULTS = REPO / "benchmarks" / "results" / "loop_detection.json"


def stats(values) -> dict[str, float]:
    a = np.asarray(values, np.float64)
    if a.size == 0:
        return {"mean": float("nan"), "p95": float("nan"), "n": 0}
    return {"mean": float(a.mean()), "p95": float(np.percentile(a, 95)), "n": int(a.size)}


def kitti_frames(n_per_seq: int) -> list[np.ndarray]:
    import cv2

    frames = []
    for seq in ("seq1", "seq2"):
        files = sorted((SHARED / "kitti_stereo_snippets" / seq / "image_l").glob("*.png"))
        frames += [cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in files[:n_per_seq]]
    return frames


def synthetic_frames(n: int) -> list[np.ndarray] | None:
    """The first n left images of the synthetic revisit world (None if it is unavailable)."""
    try:
        from slam.datasets.synthetic import make_sequence
    except ImportError as exc:
        print(f"synthetic world unavailable: {exc}")
        return None
    seq = make_sequence(n_frames=max(n, 2), lidar=False)
    return [seq[i].left for i in range(n)]


def pipeline_table(backbone: str, frames: list[np.ndarray], window: int) -> dict:
    """Per-stage timings of LoopDetector.process over `frames` (fps 10, window frames)."""
    feats = {"backbone": backbone, "num_threads": torch.get_num_threads()}
    if backbone == "resnet50":
        feats["allow_random_weights"] = True
    cfg = DetectorConfig.model_validate({"features": feats, "psi_s": window / 10.0})
    det = LoopDetector(cfg, fps=10.0)
    det.process(frames[0], 0)  # warm-up (not counted): first-call allocations
    det = LoopDetector(cfg, fps=10.0, extractor=Recording(det.extractor))
    results = [det.process(f, i) for i, f in enumerate(frames)]
    searched = [r for r in results if r.candidates]
    table = {s: stats([r.timings_ms[s] for r in results]) for s in ("global", "local", "total")}
    for s in ("add", "search", "match", "ransac"):
        table[s] = stats([r.timings_ms[s] for r in searched])
    return {
        "backbone": backbone,
        "weights": "RANDOM (timing only)" if backbone == "resnet50" else "shipped",
        "features": det.extractor.describe(),
        "n_frames": len(frames),
        "image_size": list(frames[0].shape[::-1]),
        "window_frames": window,
        "n_local_mean": float(np.mean([len(det.database.local(r.query_index))
                                       for r in results[: len(results) - window]]))
        if len(results) > window else float("nan"),
        "n_accepted": int(sum(r.accepted for r in results)),
        "stages_ms": table,
    }, det


class Recording:
    """Extractor wrapper keeping the global descriptors it produced (for the scaling model)."""

    def __init__(self, extractor):
        self.inner, self.globals = extractor, []

    def extract_global(self, image):
        g = self.inner.extract_global(image)
        self.globals.append(g)
        return g

    def extract_local(self, image):
        return self.inner.extract_local(image)

    def describe(self):
        return self.inner.describe()


class DescriptorModel:
    """Global descriptors with the real mean / covariance and a real-like temporal walk."""

    def __init__(self, real: np.ndarray, consecutive_sim: float, rng: np.random.Generator):
        self.rng = rng
        self.mu = real.mean(axis=0)
        self.resid = real - self.mu
        self.dim = real.shape[1]
        self.iso = 0.05 * np.linalg.norm(self.resid, axis=1).mean() / np.sqrt(self.dim)
        self.a = self._fit_a(consecutive_sim)

    def _innovation(self) -> np.ndarray:
        w = self.rng.normal(size=len(self.resid)) / np.sqrt(len(self.resid))
        return w @ self.resid + self.iso * self.rng.normal(size=self.dim)

    def _fit_a(self, target: float) -> float:
        best, best_err = 0.9, np.inf
        for a in (0.5, 0.7, 0.8, 0.9, 0.95, 0.97, 0.98, 0.99, 0.995):
            x = self.walk(300, a=a, revisit_every=0)
            sim = float(np.mean(np.sum(x[1:] * x[:-1], axis=1)))
            if abs(sim - target) < best_err:
                best, best_err = a, abs(sim - target)
        return best

    def walk(self, n: int, a: float | None = None, revisit_every: int = 5000) -> np.ndarray:
        """n unit descriptors; self.revisit[k] marks frames that re-observe an earlier one."""
        a = self.a if a is None else a
        out = np.empty((n, self.dim), np.float32)
        self.revisit = np.zeros(n, bool)
        r = self._innovation()
        k = 0
        while k < n:
            if revisit_every and k > revisit_every and self.rng.random() < 1.0 / 200:
                j = int(self.rng.integers(0, k - revisit_every))  # revisit a stretch
                for t in range(min(int(self.rng.integers(50, 300)), n - k, k - j)):
                    out[k] = out[j + t] + 0.3 * self.iso * self.rng.normal(size=self.dim)
                    self.revisit[k] = True
                    k += 1
                r = out[k - 1] - self.mu
                continue
            r = a * r + np.sqrt(1 - a * a) * self._innovation()
            out[k] = self.mu + r
            k += 1
        out /= np.linalg.norm(out, axis=1, keepdims=True)
        return out


POLICIES = {
    "paper": {"verification": {"ransac_min_matches": 8, "early_stop_tau_factor": None,
                               "screen_fraction": None}},
    "no_screen": {"verification": {"screen_fraction": None}},
    "early_stop_3": {"verification": {"early_stop_tau_factor": 3.0}},
    "default_int8": {"matching": {"kernel": "int8"}},
    # issue 12's candidates: what the coverage rule's floor (12, not tau, for screening and
    # the RANSAC pre-check) and the distinct second neighbour would cost as the default
    "coverage": {"acceptance": {"rule": "coverage"}},
    "distinct": {"matching": {"distinct_px": DISTINCT_PX}, "min_inliers": DISTINCT_TAU},
    "distinct_coverage": {"matching": {"distinct_px": DISTINCT_PX},  # its loosest cells
                          "acceptance": {"rule": "coverage", "min_cells": 15}},
    # the RANSAC method re-chosen on select, at its loosest tau there (docs/RESULTS.md)
    "ransac_magsac": {"ransac": {"method": "USAC_MAGSAC"}, "min_inliers": 28},
    "default": {},
}
"""Verification policies timed on the same queries: the paper's (every candidate matched,
RANSAC from 8 matches), the default without row screening (similarity order), the default
with an early stop at 3 x tau (on by default until the screened walk), the default with the
int8 similarity kernel instead of float32 (the same pairs), issue 12's candidate rules (the
coverage rule, the distinct second neighbour with tau and with coverage), USAC_MAGSAC for the
fundamental matrix at its tau, and the default
(RANSAC only where it can matter; row screening: every candidate's sample, then by sampled
matches)."""


def scaling_run(globals_real, locals_real, n_frames: int, verify_every: int, seed=0) -> dict:
    """Add + search for every frame; match + RANSAC for sampled queries; bytes per frame.

    Match + RANSAC: each sampled query (a real local-feature set) verifies its 5 hits, in
    global-similarity order, with the local features of 5 frames drawn from the real pool
    (the pairing is random, so 'revisit' content does not follow the similarity order),
    through LoopDetector.verify_candidates with each policy. The lazy floor's score is
    recorded for every searched query, split by the model's revisit / new-place frames.
    """
    rng = np.random.default_rng(seed)
    cfg = DetectorConfig(psi_s=40.0, seed=seed)
    fps = 20.0  # New College frame rate -> window 800 frames
    sims = np.sum(globals_real[1:] * globals_real[:-1], axis=1)
    model = DescriptorModel(globals_real, float(np.median(sims)), rng)
    vecs = model.walk(n_frames)
    db = PlaceDatabase(vecs.shape[1], cfg, fps)
    pool_db = PlaceDatabase(globals_real.shape[1], cfg, fps,
                            local_dim=locals_real[0].descriptors.shape[1])
    for i, lf in enumerate(locals_real):
        pool_db.push(i, globals_real[i], lf)
    store_bytes = [pool_db.store.nbytes(i) for i in range(len(locals_real))]
    dets = {name: LoopDetector(DetectorConfig.model_validate({"psi_s": 40.0, "seed": seed, **kw}),
                               fps=fps, extractor=object()) for name, kw in POLICIES.items()}
    per = {name: {"match": [], "ransac": [], "matched": [], "ransac_runs": []} for name in dets}
    add_ms, search_ms, checkpoints, z_rev, z_new = [], [], {}, [], []
    t_start = time.perf_counter()
    for i in range(n_frames):
        t0 = time.perf_counter()
        added = db.release()
        t1 = time.perf_counter()
        hits = db.search(vecs[i], cfg.n_neighbours)
        t2 = time.perf_counter()
        if added:
            add_ms.append((t1 - t0) * 1e3)
        if hits:
            search_ms.append((t2 - t1) * 1e3)
            (z_rev if model.revisit[i] else z_new).append(dets["default"].z_score(vecs[i], hits, db))
        if hits and i % verify_every == 0:
            q = locals_real[i % len(locals_real)]
            cands = rng.choice(len(locals_real), len(hits), replace=False)
            pool_hits = [(int(c), s) for c, (_, s) in zip(cands, hits, strict=True)]
            names = list(dets) if (i // verify_every) % 2 == 0 else list(dets)[::-1]
            for name in names:  # alternate the order: load drifts hit both policies alike
                fresh = LocalFeatures(q.keypoints, q.descriptors.copy(), q.scores)  # no
                # policy reuses another's cached query quantisation (int8 kernel)
                cands_out, _, t = dets[name].verify_candidates(fresh, pool_hits,
                                                               database=pool_db)
                per[name]["match"].append(t["match"])
                per[name]["ransac"].append(t["ransac"])
                per[name]["matched"].append(sum(not c.status.startswith("not matched")
                                                for c in cands_out))
                per[name]["ransac_runs"].append(sum(c.status == "verified" and c.n_matches >= 8
                                                    for c in cands_out))
        db.push(i, vecs[i], None)
        if (i + 1) in (1000, 5000, 10000, 20000, 40000, n_frames):
            checkpoints[i + 1] = {"add": stats(add_ms[-500:]), "search": stats(search_ms[-500:])}
            print(f"  {i + 1:6d} frames  add {np.mean(add_ms[-500:] or [0]):.3f} ms  "
                  f"search {np.mean(search_ms[-500:] or [0]):.3f} ms  "
                  f"({time.perf_counter() - t_start:.0f} s)", flush=True)
    hnsw_bytes = db._index.index_file_size() / max(len(db), 1)
    policies = {}
    for name, p in per.items():
        policies[name] = {
            "config": POLICIES[name],
            "match_ms_n5": stats(p["match"]),
            "ransac_ms_n5": stats(p["ransac"]),
            "match_plus_ransac_ms_mean": float(np.mean(p["match"]) + np.mean(p["ransac"])),
            "candidates_matched_mean": float(np.mean(p["matched"])),
            "ransac_runs_mean": float(np.mean(p["ransac_runs"])),
        }
    return {
        "n_frames": n_frames,
        "fps": fps,
        "window_frames": db.window,
        "global_dim": int(vecs.shape[1]),
        "model": {"consecutive_similarity_real": float(np.median(sims)), "ar_a": model.a,
                  "n_real_descriptors": len(globals_real),
                  "revisit_fraction": float(model.revisit.mean())},
        "hnsw": cfg.hnsw.model_dump(),
        "add_ms": stats(add_ms),
        "search_ms": stats(search_ms),
        "policies": policies,
        "match_ms_n5": policies["default"]["match_ms_n5"],
        "ransac_ms_n5": policies["default"]["ransac_ms_n5"],
        "add_plus_search_ms_mean": float(np.mean(add_ms) + np.mean(search_ms)),
        "match_plus_ransac_ms_mean": policies["default"]["match_plus_ransac_ms_mean"],
        "lazy_floor_at_scale": {  # lazy.z_floor (off by default): what a floor would skip
            "revisit_queries": len(z_rev), "new_place_queries": len(z_new),
            "below_floor": {str(f): {"revisit": float(np.mean(np.asarray(z_rev) < f)),
                                     "new_place": float(np.mean(np.asarray(z_new) < f))}
                            for f in (0.5, 1.0, 1.5, 2.0)} if z_rev and z_new else None,
            "z_revisit_p05_p50": np.percentile(z_rev, [5, 50]).tolist() if z_rev else None,
            "z_new_place_p50_p95": np.percentile(z_new, [50, 95]).tolist() if z_new else None,
        },
        "local_features_real": {"n_mean": float(np.mean([len(lf) for lf in locals_real])),
                                "stored_n_mean": float(np.mean([len(pool_db.local(i))
                                                                for i in range(len(locals_real))])),
                                "dim": int(locals_real[0].descriptors.shape[1]),
                                "store_dtype": cfg.store.dtype},
        "bytes_per_frame": {"local_store": float(np.mean(store_bytes)),
                            "hnsw": float(hnsw_bytes),
                            "total": float(np.mean(store_bytes) + hnsw_bytes),
                            "lazy_reservoir_total_bytes": int(db._reservoir.nbytes)},
        "checkpoints": checkpoints,
    }


TABLE_STAGES = tuple(s for s in STAGES if s != "deferred")  # eager runs: no deferred passes


def print_stage_table(rows: list[dict]) -> None:
    print(f"\n{'backbone':34s} " + " ".join(f"{s:>15s}" for s in TABLE_STAGES))
    for row in rows:
        cells = [f"{row['stages_ms'][s]['mean']:7.2f}/{row['stages_ms'][s]['p95']:7.2f}"
                 for s in TABLE_STAGES]
        print(f"{row['label']:34s} " + " ".join(cells))
    print("(ms, mean/p95 per query; add/search/match/ransac over queries with a non-empty DB)")


def _load_previous(path: Path) -> dict:
    """Results of earlier runs (rows of other backbones / datasets are kept)."""
    if path.is_file():
        try:
            return json.loads(path.read_text())
        except json.JSONDecodeError:
            print(f"{path} unreadable, starting afresh")
    return {}


def _save(out: dict, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(out, indent=2, default=str))


def print_scaling(sc: dict) -> None:
    print(f"\n{'stage':14s} {'mean ms':>9s} {'p95 ms':>9s}   ({sc['n_frames']} frames)")
    for k in ("add_ms", "search_ms"):
        print(f"{k:14s} {sc[k]['mean']:9.3f} {sc[k]['p95']:9.3f}")
    for name, p in sc["policies"].items():
        for k in ("match_ms_n5", "ransac_ms_n5"):
            print(f"{name + ' ' + k[:-6]:14s} {p[k]['mean']:9.3f} {p[k]['p95']:9.3f}")
        print(f"{'':14s} candidates matched {p['candidates_matched_mean']:.2f}, RANSAC runs "
              f"{p['ransac_runs_mean']:.2f} per query")
    print(f"lazy floor at scale: {sc['lazy_floor_at_scale']}")
    print(f"bytes/frame: {sc['bytes_per_frame']}")
    for k, v in sc["targets_met"].items():
        print(f"  target {k}: {'met' if v else 'MISSED'}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=52480)
    ap.add_argument("--pipeline-frames", type=int, default=20, help="per KITTI snippet")
    ap.add_argument("--synthetic-frames", type=int, default=40)
    ap.add_argument("--window", type=int, default=10, help="shortened window for snippets")
    ap.add_argument("--verify-every", type=int, default=25)
    ap.add_argument("--backbones", nargs="+", default=["efficientnet-lite0", "resnet50"])
    ap.add_argument("--no-scaling", action="store_true")
    ap.add_argument("--threads", type=int, default=1, choices=(1, 2),
                    help="torch threads (1 measured faster on the shared 2-core machine)")
    ap.add_argument("--out", type=Path, default=RESULTS,
                    help="results file (rows of other backbones in it are kept)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    out = _load_previous(args.out)
    out.setdefault("pipeline", [])
    out["machine"] = dict(describe_machine(), torch_threads=torch.get_num_threads())
    frames = kitti_frames(args.pipeline_frames)
    synth = synthetic_frames(args.synthetic_frames)
    globals_real, locals_real = None, None
    for backbone in args.backbones:
        for name, fr in (("kitti_snippets", frames), ("synthetic", synth)):
            if fr is None:
                print(f"[{name}] not available, skipped")
                continue
            print(f"[{name}] {backbone}: {len(fr)} frames ...", flush=True)
            row, det = pipeline_table(backbone, fr, args.window)
            row["dataset"] = name
            row["label"] = f"{name}/{backbone}" + (" (random)" if backbone == "resnet50" else "")
            row["load_avg"] = os.getloadavg()
            out["pipeline"] = [r for r in out["pipeline"] if r["label"] != row["label"]] + [row]
            _save(out, args.out)
            if backbone == "efficientnet-lite0" and name == "kitti_snippets":
                globals_real = np.stack(det.extractor.globals)
                locals_real = [det.database.local(i) for i in range(len(fr))]
    print_stage_table(out["pipeline"])
    if globals_real is not None and not args.no_scaling:
        print(f"\n[scaling] {args.frames} frames, dim {globals_real.shape[1]} ...", flush=True)
        out["scaling"] = sc = scaling_run(globals_real, locals_real, args.frames,
                                          args.verify_every)
        sc["targets_met"] = {
            "add+search <= 2.3 ms": sc["add_plus_search_ms_mean"] <= 2.3,
            "match+ransac <= 2.8 ms (n=5)": sc["match_plus_ransac_ms_mean"] <= 2.8,
            "<= 64 KiB per frame (local store)": sc["bytes_per_frame"]["local_store"] <= 65536,
            "<= 64 KiB per frame (store + HNSW)": sc["bytes_per_frame"]["total"] <= 65536,
        }
        sc["load_avg_end"] = os.getloadavg()
        print_scaling(sc)
    out["machine"]["load_avg_end"] = os.getloadavg()
    _save(out, args.out)
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
