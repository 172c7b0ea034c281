"""The generator pins OpenBLAS's kernels (``generator._pin_blas_kernels``): on an x86-64 CPU with AVX2 a fresh
process that imports the package gets the AVX2 ("Haswell") kernels in numpy's and scipy's OpenBLAS, whatever
wider kernels the CPU would pick (AVX-512 ones round products differently: ``tests/test_outputs_unchanged.py``'s
digests), and a value the caller set wins."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys

import pytest

pytest.importorskip("threadpoolctl")

_PROBE = ("import generator, numpy, scipy.linalg, threadpoolctl, json; print(json.dumps([generator.BLAS_CORETYPE, "
          "sorted({i.get('architecture') for i in threadpoolctl.threadpool_info() "
          "if i.get('internal_api') == 'openblas'})]))")


def _has_avx2() -> bool:
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            return any(line.startswith("flags") and " avx2" in line for line in f)
    except OSError:
        return False


def _probe(**env: str) -> list:
    e = {k: v for k, v in os.environ.items() if k != "OPENBLAS_CORETYPE"} | env
    out = subprocess.run([sys.executable, "-c", _PROBE], env=e, capture_output=True, text=True, check=True, timeout=120)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(platform.machine().lower() not in ("x86_64", "amd64") or not _has_avx2(),
                    reason="the pin applies to x86-64 CPUs with AVX2")
def test_numpy_and_scipy_get_the_avx2_kernels_and_the_callers_choice_wins():
    pinned, archs = _probe()
    assert pinned == "Haswell" and archs == ["Haswell"]
    pinned, archs = _probe(OPENBLAS_CORETYPE="Sandybridge")
    assert pinned == "Sandybridge" and archs == ["Sandybridge"]
