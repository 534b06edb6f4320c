"""What the benchmark scripts share: one BLAS/numba thread, and the machine's name for the results."""

from __future__ import annotations

import os
import platform

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(var, "1")  # before numpy, torch or numba are imported


def cpu_name() -> str:
    """The CPU model from /proc/cpuinfo."""
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"
