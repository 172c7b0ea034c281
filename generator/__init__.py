"""ShapeNet6D factory: scene sampling, physics, shard writing/reading (never imports bpy)."""

import os as _os
import platform as _platform
import sys as _sys

__version__ = "0.1.0"


def _pin_blas_kernels() -> str | None:
    """Pin OpenBLAS to its AVX2 ("Haswell") kernels on x86-64 CPUs that have AVX2, unless the caller chose.

    OpenBLAS (numpy's and scipy's BLAS) picks its kernels by CPU at load time, and its AVX-512 kernels round matrix
    products differently from the AVX2 ones (measured: on an AVX-512 AMD EPYC the fake and the physics renders of
    ``tests/test_outputs_unchanged.py`` hashed differently from every earlier machine; with this pin, identically).
    The factory places objects and cameras with numpy products, so without the pin the same config and seed would
    write other bytes on such a CPU. Set here, before numpy is imported (``OPENBLAS_CORETYPE`` is read once, when
    the library loads; render workers inherit it); a value in the environment wins, and nothing happens once numpy
    is loaded or off x86-64. The generator's products are of 3x3 / 4x4 matrices, so the speed is the same. Returns
    the value in effect (None: not pinned)."""
    if "OPENBLAS_CORETYPE" in _os.environ:
        return _os.environ["OPENBLAS_CORETYPE"]
    if "numpy" in _sys.modules or _platform.machine().lower() not in ("x86_64", "amd64"):
        return None
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            flags = next((line for line in f if line.startswith("flags")), "")
    except OSError:
        return None
    if " avx2" not in flags:
        return None
    _os.environ["OPENBLAS_CORETYPE"] = "Haswell"
    return "Haswell"


BLAS_CORETYPE = _pin_blas_kernels()
