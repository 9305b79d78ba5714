"""What machine a timing came from: CPU model, cores and the vector instructions that decide
the CNN's and the matcher's speed (AVX2 against AVX-512 / VNNI / bf16 changed the same
pipeline's KITTI rate by 2x between two VMs of the same size), recorded in each timing
benchmark's JSON so that figures from different days can be compared only where they may be.
"""

from __future__ import annotations

import os
import platform
import sys

from slam.cpu import cpu_info

ISA_LIMITS = ("ONEDNN_MAX_CPU_ISA", "OPENBLAS_CORETYPE", "OPENCV_CPU_DISABLE")
"""Environment variables that make OpenVINO / oneDNN, OpenBLAS and OpenCV use a smaller
instruction set than the CPU has (to measure AVX2 code paths on an AVX-512 CPU)."""


def describe() -> dict:
    """The machine record every timing benchmark stores under "machine"; "isa_limits" holds
    the ISA_LIMITS set in the environment (empty: each library used what the CPU has)."""
    model, isa = cpu_info()
    limits = {k: os.environ[k] for k in ISA_LIMITS if os.environ.get(k)}
    from threadpoolctl import threadpool_info  # after numpy: OpenBLAS has chosen its kernels

    kernels = sorted({p.get("architecture") or "?" for p in threadpool_info()
                      if p.get("internal_api") == "openblas"})
    return {"cpu_model": model, "cpu_count": os.cpu_count(), "isa": isa, "isa_limits": limits,
            "openblas_kernels": kernels,
            "arch": platform.machine(), "platform": platform.platform(),
            "python": sys.version.split()[0], "load_avg_start": os.getloadavg()}


def label(machine: dict) -> str:
    """A short name for tables: 'AMD EPYC, 2 cores, AVX-512 VNNI bf16' or '..., AVX2'."""
    isa = set(machine.get("isa", []))
    if "avx512f" in isa:
        extra = [n for f, n in (("avx512_vnni", "VNNI"), ("avx512_bf16", "bf16"),
                                ("amx_tile", "AMX")) if f in isa]
        vec = " ".join(["AVX-512", *extra])
    else:
        vec = "AVX2" if "avx2" in isa else "no AVX2"
    limits = machine.get("isa_limits") or {}
    limited = f" (limited: {', '.join(f'{k}={v}' for k, v in limits.items())})" if limits else ""
    return f"{machine.get('cpu_model', 'unknown')}, {machine.get('cpu_count')} cores, {vec}{limited}"


if __name__ == "__main__":
    m = describe()
    print(label(m))
