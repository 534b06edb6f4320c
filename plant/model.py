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


class MirrorCounts(Protocol):
    """What the plant's summary reads from a model's DM."""

    @property
    def n_saturated(self) -> int:
        """Actuator-frames clamped at the stroke limit since reset [-]."""
        ...

    @property
    def n_applied(self) -> int:
        """Actuator-frames applied since reset [-]."""
        ...


class PlantModel(Protocol):
    """A telescope + single-conjugate AO system stepped frame by frame."""

    @property
    def cfg(self) -> Config:
        """The config it was built from."""
        ...

    @property
    def geometry(self) -> DMGeometry:
        """The DM's grid of valid actuators."""
        ...

    @property
    def pupil(self) -> Pupil:
        """The pupil's sampling."""
        ...

    @property
    def science(self) -> ScienceCamera:
        """The science camera (PSFs, long exposure)."""
        ...

    @property
    def calibration(self) -> Calibration:
        """Interaction matrix, reconstructor and modal basis, measured at build."""
        ...

    @property
    def dm(self) -> MirrorCounts:
        """The deformable mirror."""
        ...

    @property
    def delay(self) -> int:
        """Loop delay: a command computed from frame t shapes frame t + delay [frames]."""
        ...

    @property
    def photons(self) -> float:
        """Photons from the guide star over the pupil per frame [photons]."""
        ...

    @property
    def last_residual(self) -> np.ndarray:
        """The residual optical path of the last frame on the pupil grid [m]."""
        ...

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

    def wfs_images(self) -> np.ndarray:
        """The last WFS read as the detector's pupil images (the live view)."""
        ...


__all__ = ["MirrorCounts", "PlantModel"]
