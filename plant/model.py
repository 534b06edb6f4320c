"""The plant's optical model: what `SystemStepper`, the plant service and the optical-gain probes drive
(`po4ao.plant.backends.build_system` builds the one a config names).

Two models implement it: the native `po4ao.plant.sim.system.AOSystem` and the OOPAO backend
`po4ao.plant.oopao.OOPAOSystem` (`plant.backend`). Time moves only through `reset`, `step`,
`step_ahead` + `queue`; both delay the commands through the same `DelayLine`.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from po4ao.common.config import Config
from po4ao.common.geometry import DMGeometry

from .calibration import Calibration
from .sim.pupil import Pupil
from .sim.science import ScienceCamera
from .sim.system import Frame


class PlantModel(Protocol):
    """A telescope + single-conjugate AO system stepped frame by frame."""

    cfg: Config
    """The config it was built from."""
    geometry: DMGeometry
    """The DM's grid of valid actuators."""
    pupil: Pupil
    """The pupil's sampling."""
    science: ScienceCamera
    """The science camera (PSFs, long exposure)."""
    calibration: Calibration
    """Interaction matrix, reconstructor and modal basis, measured at build."""
    delay: int
    """Loop delay: a command computed from frame t shapes frame t + delay [frames]."""
    last_residual: np.ndarray
    """The residual optical path of the last frame on the pupil grid [m]."""

    def reset(self, seed: int) -> Frame:
        """Fresh turbulence, vibrations and noise for `seed`, a flat DM; frame 0."""
        ...

    def step(self, command: np.ndarray) -> Frame:
        """Queue v_t (full DM command, from frame t) and measure frame t + 1."""
        ...

    def step_ahead(self) -> Frame:
        """Measure frame t + 1 before v_t is known (delay >= 2); `queue(v_t)` follows."""
        ...

    def queue(self, command: np.ndarray) -> None:
        """v_t after a `step_ahead()`."""
        ...

    def measure(self, opd: np.ndarray, noise: bool | None = None) -> np.ndarray:
        """WFS slopes of an optical path map [m] (detector noise unless `noise` is False)."""
        ...

    def probe(self, opd: np.ndarray) -> np.ndarray:
        """Noise-free slopes of an optical path map [m] alone, the loop's state untouched."""
        ...

    def command_opd(self, command: np.ndarray) -> np.ndarray:
        """The DM's optical path of a command on the pupil grid, zero outside the pupil [m]."""
        ...

    def reconstruct(self, s: np.ndarray) -> np.ndarray:
        """o = C (s - s_ref) [command units]."""
        ...

    def modal_coefficients(self, opd: np.ndarray, n: int | None = None) -> np.ndarray:
        """Coefficients of an optical path map on the first n KL modes [nm]."""
        ...

    def turbulence_opd(self) -> np.ndarray:
        """Turbulence + vibrations at the current frame, zero outside the pupil [m]."""
        ...


__all__ = ["PlantModel"]
