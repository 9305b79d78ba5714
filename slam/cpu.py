"""What the CPU offers and whether the numeric libraries use it: the vector extensions that
decide the CNN's and the matcher's speed, and a warning when an environment setting makes
OpenBLAS run narrower kernels than the CPU has (OPENBLAS_CORETYPE=Haswell on an AVX-512 CPU
makes the float32 similarity product of the match stage about half as fast: docs/RESULTS.md,
"Loop detection")."""

from __future__ import annotations

import platform
from pathlib import Path

ISA_FLAGS = ("avx2", "fma", "f16c", "avx512f", "avx512bw", "avx512_vnni", "avx_vnni",
             "avx512_bf16", "amx_tile", "amx_int8", "amx_bf16")

OPENBLAS_AVX512_KERNELS = ("SkylakeX", "Cooperlake", "SapphireRapids")
"""OpenBLAS core types whose kernels use AVX-512 (threadpoolctl's "architecture")."""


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


def openblas_kernel_warning(isa: list[str], blas_pools: list[dict],
                            coretype: str | None) -> str | None:
    """A warning when OPENBLAS_CORETYPE (`coretype`) holds OpenBLAS to kernels without
    AVX-512 on a CPU that has it (`isa`: cpu_info's flags; `blas_pools`: threadpoolctl's
    BLAS entries); None otherwise, and always when the variable is unset (OpenBLAS then
    picks the kernels for the CPU itself)."""
    if not coretype or "avx512f" not in isa:
        return None
    narrow = sorted({p.get("architecture") for p in blas_pools
                     if p.get("internal_api") == "openblas"
                     and p.get("architecture") not in OPENBLAS_AVX512_KERNELS})
    if not narrow:
        return None
    return (f"OPENBLAS_CORETYPE={coretype} makes OpenBLAS use {', '.join(map(str, narrow))} "
            "kernels on this AVX-512 CPU: the float32 match product runs about half as fast. "
            "Unset it to let OpenBLAS choose (it must be set before numpy is imported)")
