"""A place database of 10 k / 100 k / 1 M places: global index in RAM (hnswlib), local
features on disk (loopclosure/disk_store.py, read for the top-n candidates only).

Places: global descriptors drawn from a model fitted to real ones (benchmarks/loop_detection.py's
DescriptorModel: the real mean and covariance, an AR(1) walk matched to the real consecutive
similarity), fitted to real KITTI frames (the shared snippets, as loop_detection.py does), each
with the real local features of one of those frames (about 1000, 46 KB in int8). The 111
reference images of the real vpr_corridor set are planted at random positions among them, with
their own real local features; the 111 real corridor queries then measure recall@1 of the
planted places (top-1 in the query's ground truth), against the exact nearest neighbour over
the same places (what an exact index would give) and against the references alone.
`--fit corridor` draws the distractors from a model of the corridor references themselves
instead (distractors from the same environment as the queries: a much harder setting). `--ef-sweep EF...` searches
the built index again with each ef (HNSW's search-time beam; insertion is unaffected).

Reported per size: add ms (store put + HNSW insert, mean / p95), search ms (top 5; mean / p95
over the real queries and model-drawn ones), candidate-load ms (the top 5's local features
from disk), RAM per place (RSS growth) and beyond the index, disk per place, recall@1.

Run: .venv/bin/python benchmarks/scale.py [--sizes 10000 100000 1000000] [--store DIR]
Writes benchmarks/results/scale.json (one row per size, merged with earlier rows).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import json
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from loop_detection import DescriptorModel, stats

from loopclosure.config import DetectorConfig, StoreConfig
from loopclosure.database import PlaceDatabase
from loopclosure.splits import vpr_places
from loopclosure.types import LocalFeatures
from slam.run_folder import atomic_write_text

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("FILDSLAM_SHARED_DATA", REPO.parent / "shared" / "data"))
RESULTS = REPO / "benchmarks" / "results" / "scale.json"
TOP_N = 5


def rss_bytes() -> int:
    """Resident set size of this process."""
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def corridor_descriptors(root: Path) -> dict:
    """Real global + local descriptors of vpr_corridor (queries, references, ground truth)."""
    import cv2

    from loopclosure.features import FeatureConfig, build_extractor

    ext = build_extractor(FeatureConfig(global_scale=2.0))  # 160x120 images (tests' setting)
    gt = np.load(root / "ground_truth_new.npy", allow_pickle=True)  # the dataset's own file
    truth = {int(q): {int(r) for r in refs} for q, refs in gt}

    def run(folder: str):
        out = [ext.extract(cv2.imread(str(f), cv2.IMREAD_GRAYSCALE))
               for f in sorted((root / folder).glob("*.jpg"))]
        return np.stack([g for g, _ in out]).astype(np.float32), [lf for _, lf in out]

    q_glob, q_loc = run("query")
    r_glob, r_loc = run("ref")
    return {"truth": truth, "q_glob": q_glob, "q_loc": q_loc, "r_glob": r_glob, "r_loc": r_loc}


def distractor_chunks(model: DescriptorModel, n: int, chunk: int = 4096):
    """n unit descriptors of the fitted AR(1) walk, `chunk` rows at a time."""
    rng, a = model.rng, model.a
    r = model._innovation()
    done = 0
    while done < n:
        m = min(chunk, n - done)
        w = rng.normal(size=(m, len(model.resid))) / np.sqrt(len(model.resid))
        e = w @ model.resid + model.iso * rng.normal(size=(m, model.dim))
        out = np.empty((m, model.dim), np.float32)
        for k in range(m):
            r = a * r + np.sqrt(1 - a * a) * e[k]
            out[k] = model.mu + r
        out /= np.linalg.norm(out, axis=1, keepdims=True)
        done += m
        yield out


def kitti_descriptors(n_per_seq: int = 20) -> dict:
    """Real global + local descriptors of the KITTI snippet frames (the distractor model)."""
    import cv2

    from loopclosure.features import build_extractor

    ext = build_extractor()
    out = []
    for seq in ("seq1", "seq2"):
        files = sorted((SHARED / "kitti_stereo_snippets" / seq / "image_l").glob("*.png"))
        out += [ext.extract(cv2.imread(str(f), cv2.IMREAD_GRAYSCALE))
                for f in files[:n_per_seq]]
    return {"glob": np.stack([g for g, _ in out]).astype(np.float32),
            "loc": [lf for _, lf in out]}


def cut_locals(pool: list[LocalFeatures], n_features: int | None) -> list[LocalFeatures]:
    """The pool's records cut to their n_features best-scored features (None: as they are)."""
    if n_features is None:
        return pool
    out = []
    for lf in pool:
        keep = np.sort(np.argsort(-lf.scores, kind="stable")[:n_features])
        out.append(LocalFeatures(lf.keypoints[keep], lf.descriptors[keep], lf.scores[keep]))
    return out


def build_and_measure(n_places: int, real: dict, distractors: dict, store_dir: Path, *,
                      seed: int = 0, distractor_features: int | None = None,
                      timing_queries: int = 1000, chunk: int = 256, ef_search: int = 40,
                      ef_sweep: tuple[int, ...] = (), progress: bool = True) -> dict:
    """Build an n_places database (the real corridor references planted among distractors
    from a model fitted to `distractors`' real descriptors, which lend their real local
    features, cut to `distractor_features` when given) with the local store in
    `store_dir`, then search it; returns the measured row."""
    rng = np.random.default_rng(seed)
    r_glob, q_glob, truth = real["r_glob"], real["q_glob"], real["truth"]
    fit = distractors["glob"]
    sims = np.sum(fit[1:] * fit[:-1], axis=1)
    model = DescriptorModel(fit, float(np.median(sims)), rng)
    n_ref = len(r_glob)
    slots = np.sort(rng.choice(n_places, n_ref, replace=False))
    ref_at = {int(s): k for k, s in enumerate(slots)}
    pool = cut_locals(distractors["loc"], distractor_features)
    cfg = DetectorConfig(psi_s=0.0, seed=seed,
                         hnsw={"initial_capacity": n_places, "ef_search": ef_search},
                         store=StoreConfig(folder=store_dir))
    dim = r_glob.shape[1]
    best_exact = np.full(len(q_glob), -np.inf)
    exact_top = np.full(len(q_glob), -1)
    db = PlaceDatabase(dim, cfg, fps=1.0, local_dim=40)
    put_ms, index_ms = np.zeros(n_places), np.zeros(n_places)
    t_start, i, rss0, first = time.perf_counter(), 0, 0, 0
    for block in distractor_chunks(model, n_places, chunk):
        for k in range(len(block)):
            if i + k in ref_at:
                block[k] = r_glob[ref_at[i + k]]
        s = block @ q_glob.T  # exact nearest place per query, for the HNSW comparison
        arg = s.argmax(axis=0)
        best = s[arg, np.arange(len(q_glob))]
        better = best > best_exact
        best_exact[better] = best[better]
        exact_top[better] = i + arg[better]
        for k in range(len(block)):
            local = real["r_loc"][ref_at[i]] if i in ref_at else pool[i % len(pool)]
            t0 = time.perf_counter()
            db.push(i, block[k], local)
            t1 = time.perf_counter()
            db.release()  # window 0: the pushed place enters the graph now
            put_ms[i], index_ms[i] = (t1 - t0) * 1e3, (time.perf_counter() - t1) * 1e3
            i += 1
        if not rss0:  # RAM growth counted from here: the allocators' working sets exist
            rss0, first = rss_bytes(), i
        if progress and (i % 50000 < len(block) or i == n_places):
            print(f"  {i:8d} places  add {np.mean((put_ms + index_ms)[max(0, i - 2000):i]):.3f}"
                  f" ms  ({time.perf_counter() - t_start:.0f} s)", flush=True)
    build_s = time.perf_counter() - t_start
    add_ms = put_ms + index_ms
    rss_place = (rss_bytes() - rss0) / max(n_places - first, 1)
    index_place = db._index.index_file_size() / n_places

    def hit(q: int, place: int) -> bool:
        return place in ref_at and ref_at[place] in truth[q]

    timing = next(distractor_chunks(model, timing_queries, chunk=timing_queries))

    def searches(load: bool) -> tuple[list, list, list, list]:
        search_ms, load_ms, top1, top5 = [], [], [], []
        for q in range(len(q_glob)):
            t0 = time.perf_counter()
            hits = db.search(q_glob[q], TOP_N)
            t1 = time.perf_counter()
            for place, _ in hits if load else ():  # only these frames' features are read
                db.local(place)
            t2 = time.perf_counter()
            search_ms.append((t1 - t0) * 1e3)
            load_ms.append((t2 - t1) * 1e3)
            top1.append(hit(q, hits[0][0]))
            top5.append(any(hit(q, p) for p, _ in hits))
        for vec in timing:
            t0 = time.perf_counter()
            db.search(vec, TOP_N)
            search_ms.append((time.perf_counter() - t0) * 1e3)
        return search_ms, load_ms, top1, top5

    search_ms, load_ms, top1, top5 = searches(load=True)
    sweep = []
    # the corridor's declared halves (loopclosure/splits.py): choose ef on select, read test
    query_splits = {split: sorted(set(vpr_places(split)) & set(range(len(q_glob))))
                    for split in ("select", "test")}
    for ef in ef_sweep:  # the same index searched with another ef (set_ef: search only)
        db._index.set_ef(ef)
        s_ms, _, t1, t5 = searches(load=False)
        sweep.append({"ef_search": ef, "search_ms": stats(s_ms),
                      "recall_at_1": float(np.mean(t1)), "recall_at_5": float(np.mean(t5)),
                      **{f"recall_at_1_{split}": float(np.mean([t1[q] for q in queries]))
                         for split, queries in query_splits.items()}})
    db._index.set_ef(ef_search)
    exact1 = float(np.mean([hit(q, int(exact_top[q])) for q in range(len(q_glob))]))
    refs_only = r_glob @ q_glob.T
    alone = float(np.mean([int(refs_only[:, q].argmax()) in truth[q]
                           for q in range(len(q_glob))]))
    disk = db.store._disk.nbytes_on_disk()
    planted_ok = all(np.array_equal(db.local(int(s)).keypoints,
                                    db.store.decode(*db.store.encode(real["r_loc"][k])).keypoints)
                     for k, s in enumerate(slots[:10]))
    db.store.close()
    return {
        "n_places": n_places, "global_dim": dim, "hnsw": cfg.hnsw.model_dump(),
        "build_s": build_s,
        "add_ms": stats(add_ms), "store_put_ms": stats(put_ms), "index_add_ms": stats(index_ms),
        "search_ms": stats(search_ms), "candidate_load_ms_top5": stats(load_ms),
        "ram_bytes_per_place": rss_place, "index_bytes_per_place": index_place,
        "ram_beyond_index_bytes_per_place": rss_place - index_place,
        "disk_bytes_per_place": disk / n_places,
        "distractor_local_features_mean": float(np.mean([len(lf) for lf in pool])),
        "recall_at_1": float(np.mean(top1)), "recall_at_5": float(np.mean(top5)),
        "recall_at_1_exact_search": exact1, "recall_at_1_references_alone": alone,
        "n_queries_real": len(q_glob), "n_planted": n_ref,
        "planted_local_features_read_back": planted_ok,
        "ef_sweep": sweep,
        "model": {"fitted_to": distractors["name"], "n_real": len(fit), "ar_a": model.a,
                  "consecutive_similarity_real": float(np.median(sims))},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[10_000, 100_000, 1_000_000])
    ap.add_argument("--store", type=Path, default=None,
                    help="folder for the on-disk stores (default: a temporary folder)")
    ap.add_argument("--distractor-features", type=int, default=None,
                    help="cut the distractors' real local features to this many")
    ap.add_argument("--ef-search", type=int, default=40, help="HNSW ef at search (paper 40)")
    ap.add_argument("--ef-sweep", type=int, nargs="*", default=[],
                    help="after the build, also search the same index with these ef values "
                         "(search ms, recall@1/@5 per ef)")
    ap.add_argument("--fit", choices=("kitti", "corridor"), default="kitti",
                    help="real descriptors the distractor model is fitted to")
    args = ap.parse_args()
    root = SHARED / "vpr_corridor"
    if not root.is_dir():
        sys.exit(f"{root} is absent: the benchmark plants the real vpr_corridor places")
    real = corridor_descriptors(root)
    if args.fit == "kitti":
        distractors = {"name": "KITTI snippet frames (real)", **kitti_descriptors()}
    else:
        distractors = {"name": "vpr_corridor references (real)", "glob": real["r_glob"],
                       "loc": real["r_loc"]}
    out = json.loads(RESULTS.read_text()) if RESULTS.is_file() else {}
    rows = {_key(r): r for r in out.get("rows", [])}
    base = args.store or Path(tempfile.mkdtemp(prefix="fildslam-scale-"))
    for n in args.sizes:
        print(f"[scale] {n} places ...", flush=True)
        folder = base / f"store_{n}"
        row = build_and_measure(n, real, distractors, folder, ef_search=args.ef_search,
                                ef_sweep=tuple(args.ef_sweep),
                                distractor_features=args.distractor_features)
        row.update(fit=args.fit, distractor_features=args.distractor_features,
                   load_avg=os.getloadavg())
        rows[(n, args.fit, args.ef_search, args.distractor_features)] = row
        shutil.rmtree(folder, ignore_errors=True)
        print(json.dumps({k: row[k] for k in ("add_ms", "search_ms", "candidate_load_ms_top5",
                                               "ram_beyond_index_bytes_per_place",
                                               "disk_bytes_per_place", "recall_at_1",
                                               "recall_at_1_exact_search", "ef_sweep")}),
              flush=True)
        sizes = sorted((k for k in rows if k[1:] == ("kitti", 40, None)), key=lambda k: k[0])
        out = {"machine": {"platform": platform.platform(), "python": sys.version.split()[0],
                           "cpu_count": os.cpu_count(),
                           "ram_gb": os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
                           / 2**30},
               "rows": [rows[k] for k in sorted(rows, key=str)],
               "targets_at_largest": (_targets(rows[sizes[-1]], rows[sizes[0]])
                                      if sizes else None),
               "targets_at_largest_per_ef": (_sweep_targets(rows[sizes[-1]], rows[sizes[0]])
                                             if sizes else None)}
        atomic_write_text(RESULTS, json.dumps(out, indent=2))
    print(f"wrote {RESULTS}")


def _key(row: dict) -> tuple:
    """A row's identity: size, distractor model, ef, distractor record cut."""
    return (row["n_places"], row["fit"], row["hnsw"]["ef_search"],
            row.get("distractor_features"))


def _targets(row: dict, small: dict) -> dict:
    """The issue's targets (stated for 1 M places) checked on the largest size built."""
    return {"n_places": row["n_places"],
            "search <= 2 ms mean": row["search_ms"]["mean"] <= 2.0,
            "add <= 3 ms mean": row["add_ms"]["mean"] <= 3.0,
            "RAM beyond the index <= 2 KB per place":
                row["ram_beyond_index_bytes_per_place"] <= 2048,
            "recall@1 within 1 % of the smallest size":
                abs(row["recall_at_1"] - small["recall_at_1"]) <= 0.01}


def _sweep_targets(row: dict, small: dict) -> list[dict]:
    """The same targets for each ef of the largest row's sweep (add and RAM do not depend on
    the search ef); recall against the smallest size at its own ef (the row's)."""
    out = []
    for r in row.get("ef_sweep", []):
        merged = {**row, "search_ms": r["search_ms"], "recall_at_1": r["recall_at_1"]}
        out.append({"ef_search": r["ef_search"], "search_ms_mean": r["search_ms"]["mean"],
                    "recall_at_1": r["recall_at_1"],
                    "recall_at_1_test": r.get("recall_at_1_test"),
                    **_targets(merged, small)})
    return out


if __name__ == "__main__":
    main()
