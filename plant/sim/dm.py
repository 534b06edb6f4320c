"""Deformable mirror: Gaussian influence functions on a square actuator grid, finite stroke.

The Gaussian influence function exp(ln(coupling) r^2 / pitch^2) is separable, so the mirror's optical
path on the pupil grid is G C G^T with G the (n_px x n_across) 1-D influence matrix and C the command
image: exact, and two small matrix products instead of an (n_px^2 x n_act) one.
"""

from __future__ import annotations

import numpy as np

from po4ao.common.geometry import DMGeometry

from .pupil import Pupil


class DeformableMirror:
    """Commands are dimensionless in [-1, 1]; a unit command gives `stroke_m` of optical path at its actuator."""

    def __init__(self, geometry: DMGeometry, pupil: Pupil, pupil_pitches: float, coupling: float, stroke_m: float):
        self.geometry = geometry
        self.pupil = pupil
        self.coupling = coupling
        """Influence at the neighbouring actuator [-]."""
        self.stroke_m = stroke_m
        """Optical path for a unit command [m]."""
        self.pitch_px = pupil.n_px / pupil_pitches
        """Actuator pitch on the pupil grid [px]."""
        px = np.arange(pupil.n_px) - (pupil.n_px - 1) / 2
        act = (np.arange(geometry.n_across) - (geometry.n_across - 1) / 2) * self.pitch_px
        d = (px[:, None] - act[None, :]) / self.pitch_px
        self.G = np.exp(np.log(coupling) * d**2)
        """1-D influence matrix (n_px, n_across) [-]."""
        self._G_stroke = stroke_m * self.G
        self._grid = np.zeros((geometry.n_across, geometry.n_across))
        self._grid_flat = self._grid.reshape(-1)
        self.n_saturated_now = 0
        """Actuators clamped by the last `apply`."""
        self.n_saturated = 0
        """Actuator-frames clamped at the stroke limit since reset."""
        self.n_applied = 0
        """Actuator-frames applied since reset."""
        self.command = np.zeros(geometry.n_valid)

    @property
    def n_act(self) -> int:
        return self.geometry.n_valid

    def reset(self) -> None:
        """Flat mirror, counters cleared."""
        self.command = np.zeros(self.n_act)
        self.n_saturated = 0
        self.n_applied = 0

    def apply(self, command: np.ndarray) -> np.ndarray:
        """Set the mirror to `command` clamped to +-1, counting clamped actuators; returns what was applied."""
        clamped = np.clip(command, -1.0, 1.0)
        self.n_saturated_now = int(np.count_nonzero(clamped != command))
        self.n_saturated += self.n_saturated_now
        self.n_applied += self.n_act
        self.command = clamped
        return clamped

    def opd(self, command: np.ndarray | None = None) -> np.ndarray:
        """Optical path on the pupil grid for `command` (default: the applied one) [m], (n_px, n_px)."""
        self._grid_flat[self.geometry.index] = self.command if command is None else command
        return self._G_stroke @ self._grid @ self.G.T

    def project(self, opd: np.ndarray) -> np.ndarray:
        """Influence functions' inner products with an optical path map: IF^T opd, (n_act,) [m px]."""
        return (self._G_stroke.T @ opd @ self.G).reshape(-1)[self.geometry.index]

    def influence_matrix(self) -> np.ndarray:
        """Influence functions sampled on the pupil, (n_pupil_valid, n_act) [m per unit command]."""
        n = self.geometry.n_across
        full = np.einsum("ia,jb->ijab", self.G, self.G).reshape(self.pupil.n_px**2, n * n)
        return self.stroke_m * full[self.pupil.mask.ravel()][:, self.geometry.index]
