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

import numpy as np

from .model import PlantModel


def optical_gains(system: PlantModel, residual: np.ndarray, modes: list[int] | None = None) -> np.ndarray:
    """Each mode's push-pull response around `residual` (a residual optical path map on the pupil
    grid [m]) over its calibration: the optical gains of `modes` (default: every controlled mode) [-]."""
    cal = system.calibration
    amp = system.cfg.wfs.calibration_amplitude_nm
    modes = list(range(cal.n_controlled)) if modes is None else list(modes)
    out = np.empty(len(modes))
    for n, k in enumerate(modes):
        probe = system.command_opd(amp * cal.modal_basis[:, k])
        ds = system.probe(residual + probe) - system.probe(residual - probe)
        out[n] = float(cal.modal_reconstructor[k] @ ds) / (2 * amp)
    return out
