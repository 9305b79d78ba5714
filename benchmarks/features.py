"""Feature-extraction benchmark.

1. setups: ms per image of the global and local passes per backbone / local method at KITTI
   (1241x376) and synthetic (640x192) resolution (default runtime).
2. runtimes: the CNN under torch eager, OpenVINO (f32) and ONNX Runtime, global (head tap +
   GeM) and local (stage5 tap + attention) pass, both resolutions, 1 and 2 threads, ms mean /
   p95 of the CNN call alone and of the whole pass; the first-use export and the cached load; each
   configuration in a fresh process so no library's thread pool disturbs another's; plus the
   largest relative difference from torch's outputs.
3. thread_budget: the OpenVINO local pass at KITTI resolution with budgets of 1 and 2 threads
   (slam.threads.apply_thread_budget), alone, in sequence with an OpenCV (KLT) and a BLAS
   (descriptor product) stage as in the pipeline, and against a concurrent OpenCV + BLAS
   workload (another stage or process on the same cores).
4. --accuracy: the measurements behind the chosen layers: vpr_corridor global recall@1 (all
   queries, and the select and test halves; the global layer and pooling are chosen on
   select) and local matching on EuRoC loop pairs / KITTI snippet frames (kept from the last
   run if not asked for; `--only accuracy` runs this section alone).

    .venv/bin/python benchmarks/features.py [--repeats 24] [--rounds 3] [--accuracy]
                                            [--only setups runtimes equality budget]

Writes benchmarks/results/features.json (schema 2: the keys of schema 1 plus "runtimes",
"equality", "thread_budget"). ResNet50 runs with random weights (timing only: no ResNet50
weights ship offline). The 1-minute load average is recorded with every row: this 2-core
machine is shared, and a load above ~2 inflates every timing.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from loopclosure.features import FeatureConfig, build_extractor
from loopclosure.features.extractor import resize
from loopclosure.splits import vpr_places
from loopclosure.types import LocalFeatures
from slam.run_folder import atomic_write_text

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


def stats_ms(fn, repeats: int, warmup: int = 2) -> dict:
    """mean / p95 / median ms of `repeats` calls after `warmup` calls."""
    for _ in range(warmup):
        fn()
    t = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        t.append((time.perf_counter() - t0) * 1e3)
    return summarize(t, keep_samples=True)


def summarize(t: list[float], keep_samples: bool = False) -> dict:
    out = {"mean": float(np.mean(t)), "p95": float(np.percentile(t, 95)),
           "median": float(np.median(t)), "n": len(t)}
    return {**out, "samples": list(t)} if keep_samples else out


def merge_rounds(rounds: list[dict]) -> dict:
    """One row from the same configuration measured in several rounds: timing samples pooled,
    other numbers averaged (their per-round values kept)."""
    out = dict(rounds[0], rounds=len(rounds))
    for k, v in rounds[0].items():
        if isinstance(v, dict) and "samples" in v:
            out[k] = summarize([x for r in rounds for x in r[k]["samples"]])
        elif isinstance(v, float):
            out[k] = float(np.mean([r[k] for r in rounds]))
            out[f"{k}_per_round"] = [r[k] for r in rounds]
    return out


def load1() -> float:
    return round(os.getloadavg()[0], 2)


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
            row = {"setup": name, "resolution": res, "runtime": ext.runner.name,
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


def vpr_recall(cfg: FeatureConfig) -> dict[str, float]:
    """Global recall@1 of the corridor queries against all references: over all queries and
    over the select and test halves' queries (loopclosure/splits.py). Choices read select."""
    root = DATA / "vpr_corridor"
    gt = np.load(root / "ground_truth_new.npy", allow_pickle=True)
    ext = build_extractor(cfg)
    q, r = ([ext.extract_global(cv2.imread(str(f))) for f in sorted((root / d).glob("*.jpg"))]
            for d in ("query", "ref"))
    top = (np.stack(q) @ np.stack(r).T).argmax(axis=1)
    hit = {int(i): top[int(i)] in list(refs) for i, refs in gt}
    out = {"recall_at_1": float(np.mean(list(hit.values())))}
    for split in ("select", "test"):
        out[f"recall_at_1_{split}"] = float(np.mean([hit[i] for i in vpr_places(split)]))
    return out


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
                              **vpr_recall(cfg)})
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


# ---------------------------------------------------------------- runtimes (subprocesses)
def runtime_worker(runtime: str, threads: int, repeats: int) -> list[dict]:
    """One runtime at one thread count, in its own process: CNN call and whole pass."""
    from slam.threads import apply_thread_budget

    apply_thread_budget(threads)
    with tempfile.TemporaryDirectory() as cache:
        cfg = FeatureConfig(runtime=runtime, device="cpu", cache_dir=cache)
        t0 = time.perf_counter()
        ext = build_extractor(cfg)
        first = test_image(RESOLUTIONS["kitti_1241x376"])
        ext.extract(first)  # exports (empty cache) and compiles
        first_use_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        build_extractor(cfg).extract(first)  # the cached export
        cached_s = time.perf_counter() - t0
        rows = []
        for res, hw in RESOLUTIONS.items():
            img = test_image(hw)
            for pas, tap, scale, fn in (("global", ext.global_layer, ext.cfg.global_scale,
                                         ext.extract_global),
                                        ("local", ext.local_layer, ext.cfg.local_scale,
                                         ext.extract_local)):
                small = resize(img, scale)
                cnn = stats_ms(lambda s=small, p=pas: ext.runner.run(p, s), repeats)
                whole = stats_ms(lambda f=fn, i=img: f(i), repeats)
                rows.append({"runtime": runtime, "threads": threads, "resolution": res,
                             "pass": pas, "tap": tap, "cnn_input_hw": list(small.shape),
                             "cnn_ms": cnn, "pass_ms": whole, "load_avg_1min": load1()})
        for r in rows:
            r.update(first_use_s=first_use_s, cached_load_s=cached_s)
        if runtime == "openvino":  # the default leaves threads unpinned; pinned, for contrast
            ext.runner.pinning = True
            ext.runner._compiled.clear()
            img = test_image(RESOLUTIONS["kitti_1241x376"])
            small = resize(img, ext.cfg.local_scale)
            rows.append({**rows[1], "runtime": "openvino-pinned", "load_avg_1min": load1(),
                         "cnn_ms": stats_ms(lambda: ext.runner.run("local", small), repeats),
                         "pass_ms": stats_ms(lambda: ext.extract_local(img), repeats)})
    return rows


def equality(repeats_unused: int = 0) -> list[dict]:
    """Largest relative difference from torch eager of each runtime's CNN outputs (max abs
    difference / max abs value) and of the global descriptors, on the benchmark images."""
    with tempfile.TemporaryDirectory() as cache:
        ref = build_extractor(FeatureConfig(runtime="torch", device="cpu"))
        rows = []
        for rt in ("openvino", "onnxruntime"):
            ext = build_extractor(FeatureConfig(runtime=rt, cache_dir=cache))
            for res, hw in RESOLUTIONS.items():
                img = test_image(hw)
                row = {"runtime": rt, "resolution": res}
                for pas, scale in (("global", 0.5), ("local", 1.4)):
                    small = resize(img, scale)
                    outs = zip(ref.runner.run(pas, small), ext.runner.run(pas, small),
                               ("pooled",) if pas == "global" else ("features", "scores"),
                               strict=True)
                    for a, b, what in outs:
                        row[f"{pas}_{what}_max_rel_diff"] = float(np.abs(a - b).max()
                                                                  / np.abs(a).max())
                row["global_desc_max_abs_diff"] = float(
                    np.abs(ref.extract_global(img) - ext.extract_global(img)).max())
                rows.append(row)
                print(row, flush=True)
    return rows


# ---------------------------------------------------------------- thread budget
def _klt_stage(a: np.ndarray, b: np.ndarray) -> None:
    """The stereo VO's OpenCV work on one frame pair (corners + pyramidal KLT)."""
    pts = cv2.goodFeaturesToTrack(a, 1500, 0.01, 7)
    cv2.calcOpticalFlowPyrLK(a, b, pts, None, winSize=(21, 21), maxLevel=3)


def _blas_stage(d: np.ndarray) -> None:
    """The matching stage's BLAS work: five 1000 x 1000 x 40 descriptor products + 2-NN."""
    for _ in range(5):
        np.argpartition(d @ d.T, 2, axis=1)


def budget_worker(mode: str, threads: int, repeats: int) -> dict:
    """The OpenVINO local pass (KITTI) under one thread budget: alone, between OpenCV/BLAS
    stages (sequential, as the pipeline runs), or against a concurrent OpenCV+BLAS workload."""
    from slam.threads import apply_thread_budget

    budget = apply_thread_budget(threads)
    a, b = test_image((376, 1241)), test_image((376, 1241))
    b = np.roll(b, 3, axis=1)
    d = np.random.default_rng(0).normal(size=(1000, 40)).astype(np.float32)
    with tempfile.TemporaryDirectory() as cache:
        ext = build_extractor(FeatureConfig(runtime="openvino", cache_dir=cache))
        ext.extract_local(a)
        row = {"mode": mode, "threads": threads, "budget": budget}
        if mode == "alone":
            row["local_ms"] = stats_ms(lambda: ext.extract_local(a), repeats)
        elif mode == "sequential":
            t = {"local": [], "opencv_klt": [], "blas_match": []}
            for _ in range(repeats + 2):
                for name, fn in (("local", lambda: ext.extract_local(a)),
                                 ("opencv_klt", lambda: _klt_stage(a, b)),
                                 ("blas_match", lambda: _blas_stage(d))):
                    t0 = time.perf_counter()
                    fn()
                    t[name].append((time.perf_counter() - t0) * 1e3)
            for name, v in t.items():
                row[f"{name}_ms"] = summarize(v[2:], keep_samples=True)
        else:  # concurrent
            stop, done = threading.Event(), [0]

            def compete() -> None:
                while not stop.is_set():
                    _klt_stage(a, b)
                    _blas_stage(d)
                    done[0] += 1

            worker = threading.Thread(target=compete, daemon=True)
            worker.start()
            time.sleep(1.0)
            n0, t0 = done[0], time.perf_counter()
            row["local_ms"] = stats_ms(lambda: ext.extract_local(a), repeats, warmup=1)
            row["competitor_iterations_per_s"] = float((done[0] - n0)
                                                       / (time.perf_counter() - t0))
            stop.set()
            worker.join()
            t0 = time.perf_counter()
            for _ in range(10):
                _klt_stage(a, b)
                _blas_stage(d)
            row["competitor_alone_iterations_per_s"] = float(10 / (time.perf_counter() - t0))
        row["load_avg_1min"] = load1()
    return row


def spawn(kind: str, **kw) -> object:
    """Run one worker in a fresh interpreter; its JSON result is the last stdout line."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", kind,
           "--worker-args", json.dumps(kw)]
    env = dict(os.environ, OPENVINO_TELEMETRY_OPTOUT="1")
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"worker {kind} {kw} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def interleaved(kind: str, configs: list[dict], repeats: int, rounds: int) -> list[dict]:
    """Each configuration in `rounds` short runs, round-robin, so a load change on this
    shared machine falls on every configuration alike; rows merged across rounds."""
    per = max(3, repeats // rounds)
    got: dict[int, list] = {i: [] for i in range(len(configs))}
    for k in range(rounds):
        for i, cfg in enumerate(configs):
            res = spawn(kind, repeats=per, **cfg)
            got[i].append(res if isinstance(res, list) else [res])
            print(f"round {k + 1}/{rounds} {kind} {cfg} done (load {load1()})", flush=True)
    rows = []
    for i in range(len(configs)):
        rows += [merge_rounds([rnd[j] for rnd in got[i]]) for j in range(len(got[i][0]))]
    return rows


def runtimes(repeats: int, rounds: int) -> list[dict]:
    configs = [{"runtime": rt, "threads": t} for rt in ("torch", "openvino", "onnxruntime")
               for t in (1, 2)]
    return interleaved("runtime", configs, repeats, rounds)


def thread_budget(repeats: int, rounds: int) -> list[dict]:
    configs = [{"mode": m, "threads": t} for m in ("alone", "sequential", "concurrent")
               for t in (1, 2)]
    return interleaved("budget", configs, repeats, rounds)


def print_tables(result: dict) -> None:
    for r in result.get("accuracy", {}).get("vpr_corridor_global", []):
        print(f"global {r['layer']:7s} {r['pooling']:4s} vpr recall@1 all "
              f"{r['recall_at_1']:.3f}, select {r.get('recall_at_1_select', float('nan')):.3f}, "
              f"test {r.get('recall_at_1_test', float('nan')):.3f}")
    print(f"\n{'setup':36s} {'resolution':18s} {'global ms':>10s} {'local ms':>9s} {'N':>5s}")
    for r in result.get("timings", []):
        g = f"{r['global_ms']:.1f}" if "global_ms" in r else "-"
        print(f"{r['setup']:36s} {r['resolution']:18s} {g:>10s} {r['local_ms']:9.1f} "
              f"{r['n_local']:5d}")
    if result.get("runtimes"):
        print(f"\n{'runtime':12s} {'thr':>3s} {'resolution':18s} {'pass':6s} "
              f"{'CNN mean/p95 ms':>17s} {'pass mean/p95 ms':>17s} {'load':>5s}")
        for r in result["runtimes"]:
            c, p = r["cnn_ms"], r["pass_ms"]
            print(f"{r['runtime']:12s} {r['threads']:3d} {r['resolution']:18s} {r['pass']:6s} "
                  f"{c['mean']:8.1f}/{c['p95']:8.1f} {p['mean']:8.1f}/{p['p95']:8.1f} "
                  f"{r['load_avg_1min']:5.2f}")
    for r in result.get("thread_budget", []):
        keys = [k for k in r if k.endswith("_ms")]
        txt = "  ".join(f"{k} {r[k]['mean']:.1f}/{r[k]['p95']:.1f}" for k in keys)
        if "competitor_iterations_per_s" in r:
            txt += (f"  competitor {r['competitor_iterations_per_s']:.2f}/s "
                    f"(alone {r['competitor_alone_iterations_per_s']:.2f}/s)")
        print(f"budget {r['threads']} {r['mode']:10s} {txt}  load {r['load_avg_1min']}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, default=2, help="threads of the setups table")
    ap.add_argument("--repeats", type=int, default=24, help="timed calls per configuration")
    ap.add_argument("--rounds", type=int, default=3,
                    help="round-robin rounds the repeats are split into (load drift)")
    ap.add_argument("--accuracy", action="store_true")
    ap.add_argument("--only", nargs="+",
                    choices=["setups", "runtimes", "equality", "budget", "accuracy"],
                    help="run only these sections (the others are kept from the last run)")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--worker-args", help=argparse.SUPPRESS)
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" /
                    "features.json")
    args = ap.parse_args()
    if args.worker:
        kw = json.loads(args.worker_args)
        fn = runtime_worker if args.worker == "runtime" else budget_worker
        print(json.dumps(fn(**kw)))
        return
    os.environ.setdefault("OPENVINO_TELEMETRY_OPTOUT", "1")
    old = json.loads(args.out.read_text()) if args.out.is_file() else {}
    result = dict(old, schema=2, machine=platform.processor() or platform.machine(),
                  cpu_count=os.cpu_count(), load_average_at_start=os.getloadavg())
    sections = set(args.only or ["setups", "runtimes", "equality", "budget"])
    if "setups" in sections:
        torch.set_num_threads(args.threads)
        result.update(threads=args.threads, repeats=args.repeats,
                      timings=timings(max(5, args.repeats // 4)))
    if "runtimes" in sections:
        result["runtimes"] = runtimes(args.repeats, args.rounds)
    if "equality" in sections:
        result["equality"] = equality()
    if "budget" in sections:
        result["thread_budget"] = thread_budget(args.repeats, args.rounds)
    if args.accuracy or "accuracy" in sections:
        result["accuracy"] = accuracy()
    result["load_average_at_end"] = os.getloadavg()
    print_tables(result)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out, json.dumps(result, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
