"""What a run's numbers may depend on besides its config: the Python, the libraries that
compute, NumPy's SIMD features and the BLAS kernel (recorded in every run manifest).

Two runs of one config on one machine with the locked environment give the same bytes.
When two manifests' environments differ, this says where: a BLAS kernel picked for another
CPU moves the last bits of some numbers (README, "The reproduction").
"""

from __future__ import annotations

import platform
import sys
from importlib import metadata

# The distributions whose code computes or writes results.
PACKAGES = ("numpy", "scipy", "numba", "pymunk", "rerun-sdk", "pyarrow")


def environment() -> dict:
    """The computing environment of this process, as a JSON-ready dict."""
    return {
        "python": platform.python_version(),
        "implementation": sys.implementation.name,
        "machine": platform.machine(),
        "libc": " ".join(platform.libc_ver()).strip() or None,  # its libm computes too
        "packages": {name: _version(name) for name in PACKAGES},
        "numpy_simd_found": _simd_found(),
        "blas": blas_kernels(),
    }


def blas_kernels() -> list[dict]:
    """The BLAS libraries loaded in this process, each with its kernel ("architecture")
    and thread count: OpenBLAS picks its kernel by CPU (or OPENBLAS_CORETYPE)."""
    try:
        from threadpoolctl import threadpool_info
    except ImportError:  # (not installed: composim used as a library without it)
        return []
    return [
        {
            "library": info.get("internal_api"),
            "version": info.get("version"),
            "architecture": info.get("architecture"),
            "threads": info.get("num_threads"),
        }
        for info in threadpool_info()
        if info.get("user_api") == "blas"
    ]


def _version(name: str) -> str | None:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


def _simd_found() -> list[str]:
    """NumPy's dispatched SIMD targets that this CPU has (`numpy.show_runtime()`'s "found")."""
    try:
        from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__
    except ImportError:  # (another NumPy layout)
        return []
    return [name for name in __cpu_dispatch__ if __cpu_features__.get(name)]
