"""What the benchmark scripts share: one BLAS/numba thread, and the machine's name for the results."""

from __future__ import annotations

import os

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(var, "1")  # before numpy, torch or numba are imported

from po4ao.common.service.cpu import FLAGS_THAT_MATTER, cpu_flags, cpu_model, cpu_record  # noqa: E402

cpu_name = cpu_model
"""The CPU model from /proc/cpuinfo."""

PAPYRUS = (17, 241, 209)
"""(n_across, actuators, controlled modes) of PAPYRUS's DM."""


def dm_size(n_across: int) -> tuple[int, int]:
    """(actuators, controlled modes) of the benchmarks' DM of n_across cells across: PAPYRUS's at 17,
    else the cells of a circular pupil of that diameter, with PAPYRUS's share of controlled modes."""
    if n_across == PAPYRUS[0]:
        return PAPYRUS[1], PAPYRUS[2]
    import numpy as np

    c = np.arange(n_across) - (n_across - 1) / 2
    n_valid = int(np.sum(c[:, None] ** 2 + c[None, :] ** 2 <= (n_across / 2 + 0.1) ** 2))
    return n_valid, int(round(PAPYRUS[2] / PAPYRUS[1] * n_valid))


__all__ = ["FLAGS_THAT_MATTER", "PAPYRUS", "cpu_flags", "cpu_name", "cpu_record", "dm_size"]
