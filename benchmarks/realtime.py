"""End-to-end real time: frames per second and per-stage cost of the whole pipeline.

Stereo VO + FILD++ detection + loop pose + iSAM2 (`slam.pipeline.Pipeline`, the same
composition as `fildslam run`) over
- the KITTI snippets seq1 (1226x370, KITTI 06) and seq2 (1241x376, KITTI 01), 51 frames each,
  run with a short non-search window (--kitti-psi, default 2 s) so that search, matching and
  RANSAC run on every frame as they do deep into a real sequence;
- the 640x192 synthetic revisit town (--synthetic-frames, rendered once into a temporary
  folder, or --world DIR), with its real loops, loop poses and graph corrections; at KITTI
  resolution with --synthetic-size 1241x376 (the snippets have no revisits, so this is where
  loop poses run at that size);
for each CNN runtime side by side (torch and the fast one; OpenVINO also in bf16 / int8 with
--precisions f32 bf16 int8), each (runtime, precision, data set) in its own
process so thread pools and export caches never mix. Frame loading is part of the front half.

Reports per run: fps (frames / wall time of Pipeline.run), ms per frame mean / p95 (the
pipeline's delivered time per frame), each stage's mean / p95 (odometry, detector and its
sub-stages, loop pose, graph), CPU utilisation (process CPU time / wall time, in cores), the
thread budget and the load average. Prints a table and writes benchmarks/results/realtime.json.

    .venv/bin/python benchmarks/realtime.py [--runtimes torch openvino]
        [--precisions f32 bf16 int8] [--no-overlap] [--threads N] [--synthetic-frames 300]
        [--synthetic-size 1241x376]
        [--world DIR] [--sets kitti synthetic]
        [--set detector.local_features=lazy] [--set run.cnn_threads=1] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from machine import describe as describe_machine  # benchmarks/machine.py

from slam.run_folder import atomic_write_text

DATA = Path(os.environ.get("FILDSLAM_SHARED_DATA", ROOT.parent / "shared" / "data"))
RESULTS = ROOT / "benchmarks" / "results" / "realtime.json"
TARGETS = {"kitti_fps_mean": 10.0, "kitti_p95_ms": 150.0, "synthetic_fps_mean": 20.0}
DETECTOR_STAGES = ("global", "local", "deferred", "search", "match", "ransac")


def stats(values) -> dict[str, float]:
    a = np.asarray(values, np.float64)
    if a.size == 0:
        return {"mean": float("nan"), "p95": float("nan")}
    return {"mean": float(a.mean()), "p95": float(np.percentile(a, 95))}


def set_field(data: dict, dotted: str, value: str) -> None:
    """Set `a.b.c=value` in a nested config dict (value parsed as YAML)."""
    import yaml

    keys = dotted.split(".")
    node = data
    for k in keys[:-1]:
        node = node.setdefault(k, {})
    node[keys[-1]] = yaml.safe_load(value)


def worker(spec: dict) -> dict:
    """One (runtime, data set) run in this process."""
    from slam.config import SlamConfig
    from slam.datasets.factory import load_sequence
    from slam.run import build_pipeline
    from slam.threads import apply_thread_budget, pipeline_cnn_threads, pipeline_threads

    data = SlamConfig().model_dump(mode="json")
    data["run"]["progress"] = False
    data["run"]["overlap"] = spec["overlap"]
    data["run"]["threads"] = spec["threads"]
    data["detector"]["features"]["runtime"] = spec["runtime"]
    data["detector"]["features"]["precision"] = spec.get("precision", "f32")
    if spec.get("psi_s") is not None:
        data["detector"]["psi_s"] = spec["psi_s"]
    for item in spec["set"]:
        key, value = item.split("=", 1)
        set_field(data, key, value)
    config = SlamConfig.model_validate(data)
    seq = load_sequence("kitti", spec["path"], sequence=spec["sequence"])
    budget = apply_thread_budget(pipeline_threads(config.run.threads, config.run.overlap),
                                 pipeline_cnn_threads(config.run.cnn_threads, config.run.threads))
    t_build = time.perf_counter()
    if spec["warm_up"]:  # export / compile the CNN for this image size outside the timing
        build_pipeline(seq, config).detector.process(seq[0].left, 0)
    pipeline = build_pipeline(seq, config)  # fresh: the warm-up frame is not in its database
    build_s = time.perf_counter() - t_build
    if spec.get("max_frames"):
        pipeline.n_frames = min(pipeline.n_frames, spec["max_frames"])
    load0 = os.getloadavg()[0]
    c0, t0 = time.process_time(), time.perf_counter()
    result = pipeline.run()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    n = len(result.odometry_poses)
    det = {s: stats([r.timings_ms.get(s, 0.0) for r in result.detector_results])
           for s in DETECTOR_STAGES}
    frame = result.timings_ms
    image = seq[0].left.shape
    return {
        "name": spec["name"], "runtime": spec["runtime"], "overlap": spec["overlap"],
        "precision": spec.get("precision", "f32"),
        "resolution": f"{image[1]}x{image[0]}", "frames": n, "wall_s": wall,
        "fps": n / wall, "cpu_cores_used": cpu / wall,
        "frame_ms": stats(frame["total"]),
        "stages_ms": {s: stats(frame[s]) for s in ("odometry", "detector", "loop_pose", "graph")},
        "detector_stages_ms": det,
        "loops_detected": len(result.loops), "loops_accepted": len(result.accepted_loops),
        "loops_skipped": len(result.skipped_loops),
        "local_passes_run": int(sum(r.timings_ms.get("local", 0.0) > 0
                                    for r in result.detector_results)),
        "build_s": build_s, "thread_budget": budget, "load_average_1min_start": load0,
        "load_average_1min_end": os.getloadavg()[0],
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "config_overrides": spec["set"], "psi_s": config.detector.psi_s,
    }


def synthetic_world(frames: int, folder: Path, size: tuple[int, int] = (640, 192)) -> Path:
    from slam.datasets.synthetic import make_sequence, write_kitti_layout

    seq = make_sequence(n_frames=frames, seed=0, width=size[0], height=size[1], lidar=False)
    return write_kitti_layout(seq, folder, workers=2)


def image_size(text: str) -> tuple[int, int]:
    """'WxH' -> (W, H), both positive."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, got {text!r}") from None
    if w <= 0 or h <= 0:
        raise argparse.ArgumentTypeError(f"image size must be positive, got {text!r}")
    return w, h


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runtimes", nargs="+", default=["torch", "openvino"])
    parser.add_argument("--precisions", nargs="+", default=["f32"],
                        choices=["f32", "bf16", "int8"],
                        help="CNN precisions (features.precision; bf16, int8: OpenVINO only)")
    parser.add_argument("--no-overlap", action="store_true")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--kitti-psi", type=float, default=2.0)
    parser.add_argument("--synthetic-frames", type=int, default=600)
    parser.add_argument("--synthetic-size", type=image_size, default=(640, 192),
                        metavar="WxH", help="render the synthetic world at this size "
                        "(1241x376: its loops and loop poses at KITTI resolution)")
    parser.add_argument("--world", type=Path, default=None, help="a KITTI-layout world to reuse")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="config override, e.g. detector.local_features=lazy")
    parser.add_argument("--worker", type=str, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--sets", nargs="+", default=["kitti", "synthetic"],
                        choices=["kitti", "synthetic"], help="data sets to run")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(json.loads(args.worker))))
        return {}
    with tempfile.TemporaryDirectory() as tmp:
        world = args.world
        if world is None and "synthetic" in args.sets:
            print(f"rendering a {args.synthetic_frames}-frame synthetic world at "
                  f"{args.synthetic_size[0]}x{args.synthetic_size[1]} ...", flush=True)
            world = synthetic_world(args.synthetic_frames, Path(tmp) / "world",
                                    args.synthetic_size)
        sets = [("kitti seq1", DATA / "kitti_stereo_snippets" / "seq1", "00", args.kitti_psi),
                ("kitti seq2", DATA / "kitti_stereo_snippets" / "seq2", "00", args.kitti_psi),
                ("synthetic", world, "00", None)]
        sets = [s for s in sets if s[0].split()[0] in args.sets]
        runs = []
        for name, path, sequence, psi in sets:
            for runtime, precision in [(r, p) for r in args.runtimes for p in args.precisions
                                       if p == "f32" or r == "openvino"]:
                spec = {"name": name, "path": str(path), "sequence": sequence, "psi_s": psi,
                        "runtime": runtime, "precision": precision,
                        "overlap": not args.no_overlap,
                        "threads": args.threads, "set": args.set, "warm_up": True}
                proc = subprocess.run([sys.executable, __file__, "--worker", json.dumps(spec)],
                                      capture_output=True, text=True, check=False)
                if proc.returncode != 0:
                    raise RuntimeError(f"{name} / {runtime} / {precision} failed:\n"
                                       f"{proc.stderr[-3000:]}")
                r = json.loads(proc.stdout.strip().splitlines()[-1])
                runs.append(r)
                st = r["stages_ms"]
                print(f"{name:11s} {r['resolution']:>9s} {runtime:9s} {precision:4s} "
                      f"{r['fps']:5.1f} Hz  frame "
                      f"{r['frame_ms']['mean']:6.1f}/{r['frame_ms']['p95']:6.1f} ms  odo "
                      f"{st['odometry']['mean']:5.1f}  det {st['detector']['mean']:6.1f} "
                      f"(local {r['detector_stages_ms']['local']['mean']:6.1f})  pose "
                      f"{st['loop_pose']['mean']:5.1f}  graph {st['graph']['mean']:4.1f}  cpu "
                      f"{r['cpu_cores_used']:.2f} cores  {r['peak_rss_mb']:.0f} MB", flush=True)
    report = {"runs": runs, "targets": TARGETS, "overlap": not args.no_overlap,
              "machine": describe_machine(), "argv": argv if argv is not None else sys.argv[1:]}
    atomic_write_text(args.out, json.dumps(report, indent=1))
    return report


if __name__ == "__main__":
    main()
