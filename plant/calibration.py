"""Calibration of the plant's reconstructor: KL basis, push-pull interaction matrix, command matrix.

o_t = C (s_t - s_ref) expresses the WFS measurement in DM-command space, filtered to the controlled KL
modes: a DM shape equal to the residual's controlled part has command o_t (so the integrator is
v_t = leak v_(t-1) - g o_t).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .sim.modal_basis import MODE_RMS_M


@dataclass
class Calibration:
    """Everything a controller needs to know about the plant's reconstruction."""

    modal_basis: np.ndarray
    """KL modes as DM commands (n_act, n_modes), each 1 nm rms of optical path [command units / nm]."""
    modal_variance_nm2: np.ndarray
    """Turbulent variance of each KL mode for the calibration's r0 [nm^2] (the modes' order)."""
    n_controlled: int
    """Modes kept in the command matrix."""
    interaction_matrix: np.ndarray
    """Slopes per nm of each controlled mode (n_slopes, n_controlled) [1/nm]."""
    modal_reconstructor: np.ndarray
    """Slopes -> controlled modal coefficients (n_controlled, n_slopes) [nm]."""
    command_matrix: np.ndarray
    """Slopes -> DM commands (n_act, n_slopes) [command units]."""
    reference_slopes: np.ndarray
    """Slopes for a flat wavefront (n_slopes,)."""

    @property
    def controlled_basis(self) -> np.ndarray:
        """The controlled KL modes (n_act, n_controlled)."""
        return self.modal_basis[:, : self.n_controlled]


def calibrate(
    measure: Callable[[np.ndarray], np.ndarray],
    modal_basis: np.ndarray,
    modal_variance_nm2: np.ndarray,
    n_controlled: int,
    amplitude_nm: float,
    rcond: float = 1e-3,
) -> Calibration:
    """Push-pull calibration with noise-free measurements.

    `measure(command)` returns the noise-free slopes with the DM at `command` and no turbulence.
    """
    n_act = modal_basis.shape[0]
    s_ref = measure(np.zeros(n_act))
    columns = []
    for i in range(n_controlled):
        push = measure(amplitude_nm * modal_basis[:, i])
        pull = measure(-amplitude_nm * modal_basis[:, i])
        columns.append((push - pull) / (2 * amplitude_nm))
    D = np.stack(columns, axis=1)
    R = np.linalg.pinv(D, rcond=rcond)
    C = modal_basis[:, :n_controlled] @ R
    return Calibration(modal_basis, modal_variance_nm2, n_controlled, D, R, C, s_ref)


__all__ = ["Calibration", "calibrate", "MODE_RMS_M"]
