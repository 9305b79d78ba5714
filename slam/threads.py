"""One thread budget for the whole process: torch (intra- and inter-op), the CNN runtimes
(OpenVINO INFERENCE_NUM_THREADS, ONNX Runtime intra-op), OpenCV and BLAS (through
threadpoolctl: numpy's OpenBLAS and the one OpenCV bundles) are all set to the same count.

Why: the pipeline's stages run one after another (odometry, CNN, matching, RANSAC, graph), so
each may use the whole budget, but every library keeps its own pool, and pools sized
independently (each to all cores) oversubscribe the cores as soon as two overlap (a pool still
spinning after its work, a competing process), which makes the timings swing. The measured
effect is in benchmarks/features.py (the "thread_budget" rows of
benchmarks/results/features.json).

The fast CNN runtimes (OpenVINO, ONNX Runtime) may get their own count (`cnn_threads`): in
the overlapped pipeline the detector's CNN pass is the slowest stage, and giving it both cores
while every other library keeps one measured faster on 2 cores, whereas sizing every library
to both cores oversubscribes them (benchmarks/realtime.py with `--set run.cnn_threads=1` or
`--threads 2` for the other sides; figures in docs/RESULTS.md, "Real time").

Call `apply_thread_budget(n)` once at the entry point (slam/run.py, slam/loops.py and the CLI
do), before building the detector: OpenVINO fixes its thread count when a model is compiled.
"""

from __future__ import annotations

import logging
import os

log = logging.getLogger(__name__)

_applied: dict | None = None
_blas_limiter = None  # the last threadpoolctl limiter (its limits hold until restored)


def available_cores() -> int:
    """Cores this process may run on (its CPU affinity), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def resolve_threads(threads: int | None) -> int:
    """`threads`, or all available cores when None; a clear error for anything else."""
    if threads is None:
        return available_cores()
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise ValueError(f"threads must be a positive integer or None, got {threads!r}")
    return threads


def pipeline_threads(threads: int | None, overlap: bool) -> int:
    """Threads per library for the pipeline: `threads` if given, else all available cores,
    halved when the pipeline's two halves run at once (`run.overlap`), so that the front's
    CNN and the back's OpenCV / GTSAM never ask for more cores than there are."""
    if threads is not None:
        return resolve_threads(threads)
    cores = available_cores()
    return max(1, cores // 2) if overlap else cores


def pipeline_cnn_threads(cnn_threads: int | None, threads: int | None) -> int:
    """Threads of the fast CNN runtime in the pipeline: `cnn_threads` if given, else
    `threads` if given, else all available cores (module doc: the CNN is the slowest stage)."""
    if cnn_threads is not None:
        return resolve_threads(cnn_threads)
    return resolve_threads(threads)


def apply_thread_budget(threads: int | None = None, cnn_threads: int | None = None) -> dict:
    """Set every library's thread count to `threads` (None: all available cores) and the fast
    CNN runtime's to `cnn_threads` (None: the same); return what was set, per library
    (recorded in run summaries)."""
    global _applied, _blas_limiter
    n = resolve_threads(threads)
    n_cnn = n if cnn_threads is None else resolve_threads(cnn_threads)
    import cv2
    import torch
    from threadpoolctl import threadpool_limits

    from loopclosure.features.runtime import set_cnn_threads

    # BLAS first: threadpoolctl's limiter can touch the OpenMP pool torch shares.
    _blas_limiter = threadpool_limits(limits=n, user_api="blas")
    torch.set_num_threads(n)
    interop = torch.get_num_interop_threads()
    try:
        # The pipeline runs no parallel torch graphs: one inter-op thread is enough.
        torch.set_num_interop_threads(1)
        interop = 1
    except RuntimeError:  # settable only before the first parallel work; keep what it is
        log.debug("torch inter-op threads already fixed at %d", interop)
    cv2.setNumThreads(n)
    set_cnn_threads(n_cnn)
    _applied = {"threads": n, "available_cores": available_cores(),
                "torch_intra_op": torch.get_num_threads(), "torch_inter_op": interop,
                "opencv": cv2.getNumThreads(), "cnn_runtime": n_cnn,
                "blas": sorted({p["num_threads"] for p in _blas_pools()})}
    log.info("thread budget: %s", _applied)
    return dict(_applied)


def current_budget() -> dict | None:
    """What the last apply_thread_budget set (None before the first call)."""
    return None if _applied is None else dict(_applied)


def _blas_pools() -> list[dict]:
    from threadpoolctl import threadpool_info

    return [p for p in threadpool_info() if p.get("user_api") == "blas"]
