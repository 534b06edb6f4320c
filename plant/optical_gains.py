"""The sensor's modal optical gains around a loop's residual, measured by push-pull, for any plant model.

The optical gain of KL mode i is the sensor's response to that mode around the current residual over
its response at calibration (flat wavefront): g_i = R_i (s(phi + a m_i) - s(phi - a m_i)) / (2 a),
with R the calibration's modal reconstructor, a the calibration's push-pull amplitude and m_i the
mode's optical path. The probe is noise-free and virtual: the loop's state (turbulence, DM, noise
stream, the convolutional model's transfer functions) is untouched, so a run probed at any schedule
has the same frames as one never probed. It works on the native models (`AOSystem`) and the OOPAO
backend (`OOPAOSystem`) alike.
"""

from __future__ import annotations

from typing import Any

import numpy as np

MODE_GROUPS = {"tip/tilt": (0, 2), "low": (2, 10), "middle": (10, 60), "high": (60, None)}
"""KL mode groups of the reports, as 0-based [first, last) ranges (None: to the last controlled)."""


def mode_opd(system: Any, command: np.ndarray) -> np.ndarray:
    """The DM's optical path of a command on the pupil grid, zero outside the pupil, either backend [m]."""
    if hasattr(system, "mode_opd"):  # OOPAO
        out = np.zeros((system.pupil.n_px, system.pupil.n_px))
        out[system.pupil.mask] = system.mode_opd(command[:, None])[:, 0]
        return out
    return system.dm.opd(command) * system.pupil.mask


def optical_gains(system: Any, residual: np.ndarray, modes: list[int] | None = None) -> np.ndarray:
    """Each mode's push-pull response around `residual` (a residual optical path map on the pupil
    grid [m]) over its calibration: the optical gains of `modes` (default: every controlled mode) [-]."""
    cal = system.calibration
    amp = system.cfg.wfs.calibration_amplitude_nm
    modes = list(range(cal.n_controlled)) if modes is None else list(modes)
    saved = getattr(system, "last_wfs", None)
    restore = None
    if hasattr(system, "mode_opd"):  # OOPAO's `measure` adds the DM's shape: flat while probing
        restore = system.dm.oopao.coefs.copy()
        system.dm.oopao.coefs = np.zeros(len(system.dm.order))
    try:
        out = np.empty(len(modes))
        for n, k in enumerate(modes):
            probe = mode_opd(system, amp * cal.modal_basis[:, k])
            ds = system.measure(residual + probe, noise=False) - system.measure(residual - probe, noise=False)
            out[n] = float(cal.modal_reconstructor[k] @ ds) / (2 * amp)
    finally:
        if restore is not None:
            system.dm.oopao.coefs = restore
        if saved is not None:
            system.last_wfs = saved
    return out


def group_medians(gains: np.ndarray) -> dict[str, float]:
    """Median optical gain of each MODE_GROUPS group present in `gains` (every controlled mode, in order)."""
    out = {}
    for name, (a, b) in MODE_GROUPS.items():
        part = np.asarray(gains)[a:b]
        if part.size:
            out[name] = float(np.median(part))
    return out
