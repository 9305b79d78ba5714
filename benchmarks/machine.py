"""What machine a timing came from: CPU model, cores and the vector instructions that decide
the CNN's and the matcher's speed (AVX2 against AVX-512 / VNNI / bf16 changed the same
pipeline's KITTI rate by 2x between two VMs of the same size), recorded in each timing
benchmark's JSON so that figures from different days can be compared only where they may be.
"""

from __future__ import annotations

import os
import platform
import sys
from pathlib import Path

ISA_FLAGS = ("avx2", "fma", "f16c", "avx512f", "avx512bw", "avx512_vnni", "avx_vnni",
             "avx512_bf16", "amx_tile", "amx_int8", "amx_bf16")


def cpu_info(cpuinfo: Path = Path("/proc/cpuinfo")) -> tuple[str, list[str]]:
    """(model name, the ISA_FLAGS this CPU has); ("unknown", []) where /proc/cpuinfo is not
    readable (not Linux)."""
    try:
        text = cpuinfo.read_text()
    except OSError:
        return platform.processor() or "unknown", []
    model, flags = "unknown", set()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key == "model name" and model == "unknown":
            model = value.strip()
        elif key == "flags" and not flags:
            flags = set(value.split())
    return model, [f for f in ISA_FLAGS if f in flags]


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
            "python": sys.version.split()[0], "load_avg_start": os.getloadavg(),
            **provenance()}


def provenance() -> dict:
    """When and from which code a result came: UTC time, the checkout's commit and whether it
    had uncommitted changes (None outside a git checkout), so rows of one file measured on
    different code can be told apart."""
    import subprocess
    import time

    repo = Path(__file__).resolve().parents[1]

    def git(*args: str) -> str | None:
        try:
            out = subprocess.run(["git", "-C", str(repo), *args], capture_output=True,
                                 text=True, timeout=10, check=True)
        except (OSError, subprocess.SubprocessError):
            return None
        return out.stdout.strip()

    status = git("status", "--porcelain", "--untracked-files=no")
    return {"measured_at_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "git_commit": git("rev-parse", "HEAD"),
            "git_dirty": None if status is None else bool(status)}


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
    limited = ", ".join(f"{k}={v}" for k, v in limits.items())
    limited = f" (limited: {limited})" if limited else ""
    return (f"{machine.get('cpu_model', 'unknown')}, {machine.get('cpu_count')} cores, "
            f"{vec}{limited}")


if __name__ == "__main__":
    m = describe()
    print(label(m))
