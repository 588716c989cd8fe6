"""The CLI names OpenBLAS's SkylakeX kernels only on CPUs that can run them: on an AVX2-only
CPU (this project's AMD EPYC VMs) they die with SIGILL inside numpy's and FAISS's BLAS."""

import os
import subprocess
import sys

from index_builder.cli import SKYLAKEX_FLAGS, openblas_core

AVX2_ONLY = {"sse4_2", "avx", "avx2", "fma", "bmi2", "f16c"}


def test_an_avx2_only_cpu_keeps_openblas_detection():
    assert openblas_core(AVX2_ONLY) is None
    # AVX-512F alone (no BW/DQ/VL) is not enough for the SkylakeX kernels either
    assert openblas_core(AVX2_ONLY | {"avx512f"}) is None


def test_an_avx512_cpu_gets_the_skylakex_kernels():
    assert openblas_core(AVX2_ONLY | SKYLAKEX_FLAGS) == "SkylakeX"


def test_the_users_own_setting_wins():
    env = {**os.environ, "OPENBLAS_CORETYPE": "Haswell"}
    code = "import os, index_builder.cli; print(os.environ['OPENBLAS_CORETYPE'])"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "Haswell"
