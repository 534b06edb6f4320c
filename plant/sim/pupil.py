"""The telescope pupil sampled on a square grid."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np


@dataclass(frozen=True)
class Pupil:
    """A circular (optionally obstructed) pupil on an `n_px` x `n_px` grid spanning the diameter."""

    n_px: int
    """Samples across the diameter [px]."""
    diameter_m: float
    """Pupil diameter D [m]."""
    central_obstruction: float = 0.0
    """Obstruction diameter as a fraction of D [-]."""

    @property
    def pixel_m(self) -> float:
        """Sample spacing [m]."""
        return self.diameter_m / self.n_px

    @cached_property
    def coords(self) -> tuple[np.ndarray, np.ndarray]:
        """(x, y) of each sample centre from the pupil centre [m], each (n_px, n_px)."""
        c = (np.arange(self.n_px) - (self.n_px - 1) / 2) * self.pixel_m
        yy, xx = np.meshgrid(c, c, indexing="ij")
        return xx, yy

    @cached_property
    def mask(self) -> np.ndarray:
        """Illuminated samples, (n_px, n_px) bool."""
        xx, yy = self.coords
        r = np.hypot(xx, yy) / (self.diameter_m / 2)
        m = (r <= 1.0) & (r >= self.central_obstruction)
        m.setflags(write=False)
        return m

    @cached_property
    def n_valid(self) -> int:
        """Number of illuminated samples."""
        return int(self.mask.sum())

    def tip_tilt(self) -> tuple[np.ndarray, np.ndarray]:
        """Tip (x) and tilt (y) modes with unit rms over the pupil and zero mean, zero outside [-]."""
        out = []
        for c in self.coords:
            z = np.where(self.mask, c, 0.0)
            z = np.where(self.mask, z - z[self.mask].mean(), 0.0)
            out.append(z / np.sqrt(np.mean(z[self.mask] ** 2)))
        return out[0], out[1]
