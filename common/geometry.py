"""DM grid geometry: which cells of the square actuator grid are valid, and grid <-> vector maps.

Shared vocabulary: the plant builds its DM from it, the networks lay observations and actions out
as images on it, and the message decoders check vector lengths against it.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np


@dataclass(frozen=True)
class DMGeometry:
    """A square grid of `n_across` x `n_across` cells, of which the `n_valid` nearest the centre are actuators."""

    n_across: int
    n_valid: int

    @cached_property
    def radius(self) -> float:
        """Radius of the valid disc [pitches]: the smallest that holds exactly n_valid cells."""
        r2 = np.sort(self._r2.ravel())
        if self.n_valid > r2.size:
            raise ValueError(f"{self.n_valid} valid actuators do not fit a {self.n_across}^2 grid")
        cut = r2[self.n_valid - 1]
        if self.n_valid < r2.size and r2[self.n_valid] == cut:
            raise ValueError(f"no disc holds exactly {self.n_valid} cells of a {self.n_across}^2 grid")
        return float(np.sqrt(cut))

    @cached_property
    def mask(self) -> np.ndarray:
        """Valid cells, (n_across, n_across) bool."""
        m = self._r2 <= self.radius**2 + 1e-9
        m.setflags(write=False)
        return m

    @cached_property
    def index(self) -> np.ndarray:
        """Flat grid index of each valid actuator, in row-major order."""
        return np.flatnonzero(self.mask)

    @cached_property
    def positions(self) -> np.ndarray:
        """(n_valid, 2) actuator positions (x, y) from the grid centre [pitches]."""
        c = np.arange(self.n_across) - (self.n_across - 1) / 2
        yy, xx = np.meshgrid(c, c, indexing="ij")
        return np.stack([xx.ravel()[self.index], yy.ravel()[self.index]], axis=1)

    def to_grid(self, vec: np.ndarray) -> np.ndarray:
        """Vector(s) (..., n_valid) -> image(s) (..., n_across, n_across), zero outside."""
        vec = np.asarray(vec)
        out = np.zeros(vec.shape[:-1] + (self.n_across * self.n_across,), dtype=vec.dtype)
        out[..., self.index] = vec
        return out.reshape(vec.shape[:-1] + (self.n_across, self.n_across))

    def from_grid(self, img: np.ndarray) -> np.ndarray:
        """Image(s) (..., n_across, n_across) -> vector(s) (..., n_valid)."""
        img = np.asarray(img)
        return img.reshape(img.shape[:-2] + (-1,))[..., self.index]

    @property
    def _r2(self) -> np.ndarray:
        c = np.arange(self.n_across) - (self.n_across - 1) / 2
        return c[:, None] ** 2 + c[None, :] ** 2
