"""CPU feature reading and the OpenBLAS kernel warning (slam/cpu.py), on constructed inputs."""

from __future__ import annotations

from slam.cpu import cpu_info, openblas_kernel_warning

AVX512 = ["avx2", "fma", "avx512f", "avx512bw"]
HASWELL_POOL = [{"internal_api": "openblas", "user_api": "blas", "architecture": "Haswell"}]
SKYLAKEX_POOL = [{"internal_api": "openblas", "user_api": "blas", "architecture": "SkylakeX"}]


def test_cpu_info_reads_the_model_and_the_listed_flags(tmp_path):
    f = tmp_path / "cpuinfo"
    f.write_text("processor\t: 0\nmodel name\t: Test CPU\nflags\t\t: fpu sse2 avx2 fma avx512f "
                 "avx512_vnni\n\nprocessor\t: 1\nmodel name\t: Other\nflags\t\t: fpu\n")
    assert cpu_info(f) == ("Test CPU", ["avx2", "fma", "avx512f", "avx512_vnni"])
    model, flags = cpu_info(tmp_path / "missing")
    assert flags == [] and isinstance(model, str)


def test_warns_only_when_the_variable_holds_openblas_below_the_cpu():
    msg = openblas_kernel_warning(AVX512, HASWELL_POOL, "Haswell")
    assert msg is not None and "OPENBLAS_CORETYPE=Haswell" in msg and "Haswell kernels" in msg
    assert openblas_kernel_warning(AVX512, HASWELL_POOL, None) is None  # OpenBLAS chose
    assert openblas_kernel_warning(["avx2", "fma"], HASWELL_POOL, "Haswell") is None  # no AVX-512
    assert openblas_kernel_warning(AVX512, SKYLAKEX_POOL, "SkylakeX") is None
    mkl = [{"internal_api": "mkl", "user_api": "blas", "architecture": None}]
    assert openblas_kernel_warning(AVX512, mkl, "Haswell") is None  # not OpenBLAS
