"""Figures of merit computed the same way by the plant's summaries and the analysis of telemetry."""

from __future__ import annotations

import numpy as np

MODE_GROUPS = {"tip/tilt": (0, 2), "low": (2, 10), "middle": (10, 60), "high": (60, None)}
"""KL mode groups of the reports, as 0-based [first, last) ranges (None: to the last controlled)."""


def rms_over_time(rms_per_frame: np.ndarray) -> float:
    """Time-averaged rms: sqrt(mean over frames of the per-frame variance) [same unit]."""
    x = np.asarray(rms_per_frame, dtype=float)
    return float(np.sqrt(np.mean(x * x))) if x.size else float("nan")


def gap_closed(controller_nm: float, reference_nm: float, oracle_nm: float) -> float:
    """Share of the reference-to-oracle residual variance that the controller removes [-]."""
    gap = reference_nm**2 - oracle_nm**2
    return float((reference_nm**2 - controller_nm**2) / gap) if gap > 0 else float("nan")


def modal_variance(modes_nm: np.ndarray) -> np.ndarray:
    """Residual power of each modal coefficient, mean square over frames (frames, modes) -> (modes,)
    [nm^2]. The mean square, not the variance about the mean: a static residual is an error too."""
    m = np.asarray(modes_nm, dtype=float)
    return np.mean(m * m, axis=0)


def group_medians(gains: np.ndarray) -> dict[str, float]:
    """Median optical gain of each MODE_GROUPS group present in `gains` (every controlled mode, in order)."""
    out = {}
    for name, (a, b) in MODE_GROUPS.items():
        part = np.asarray(gains)[a:b]
        if part.size:
            out[name] = float(np.median(part))
    return out
