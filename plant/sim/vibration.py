"""Tip/tilt vibration lines whose strength fluctuates (PAPYRUS night 1: a failing tracking motor)."""

from __future__ import annotations

import math

import numpy as np

from .pupil import Pupil


class Vibrations:
    """Sum of sinusoidal tip/tilt lines; each line's strength is log-normal, drawn anew every
    `fluctuation_period_s` and interpolated linearly in between, with unit mean square."""

    def __init__(
        self,
        pupil: Pupil,
        frequencies_hz: list[float],
        amplitudes_nm: list[float],
        angles_deg: list[float],
        fluctuation_period_s: float,
        fluctuation_depth: float,
        dt_s: float,
    ):
        self.frequencies_hz = np.asarray(frequencies_hz, dtype=float)
        self.amplitudes_m = np.asarray(amplitudes_nm, dtype=float) * 1e-9
        """Mean rms optical path of each line over pupil and time [m]."""
        tip, tilt = pupil.tip_tilt()
        ang = np.radians(np.asarray(angles_deg, dtype=float))
        # Unit-rms tilt map of each line; sqrt(2) so that a sine of that amplitude has the stated rms.
        self.shapes = math.sqrt(2) * (np.cos(ang)[:, None, None] * tip + np.sin(ang)[:, None, None] * tilt)
        self.period_frames = max(1, round(fluctuation_period_s / dt_s))
        self.depth = fluctuation_depth
        self.dt_s = dt_s
        self.frame = 0
        self._rng = np.random.default_rng(0)
        self._phases = np.zeros(len(self.frequencies_hz))
        self._knots = np.zeros((2, len(self.frequencies_hz)))

    @property
    def n_lines(self) -> int:
        return len(self.frequencies_hz)

    def reset(self, seed: int | np.random.SeedSequence) -> None:
        """New random phases and strength history."""
        self._rng = np.random.default_rng(seed)
        self._phases = self._rng.uniform(0, 2 * np.pi, self.n_lines)
        self._knots = self._rng.standard_normal((2, self.n_lines))
        self.frame = 0

    def step(self) -> None:
        """Advance one frame."""
        self.frame += 1
        if self.frame % self.period_frames == 0:
            self._knots = np.stack([self._knots[1], self._rng.standard_normal(self.n_lines)])

    def strengths(self) -> np.ndarray:
        """Current strength multiplier of each line (mean square 1) [-]."""
        u = (self.frame % self.period_frames) / self.period_frames
        z = (1 - u) * self._knots[0] + u * self._knots[1]
        z = z / math.sqrt((1 - u) ** 2 + u**2)  # keep unit variance between the knots
        return np.exp(self.depth * z - self.depth**2)

    def amplitudes_now(self) -> np.ndarray:
        """Instantaneous tilt amplitude of each line [m rms over the pupil]."""
        t = self.frame * self.dt_s
        return self.amplitudes_m * self.strengths() * np.sin(2 * np.pi * self.frequencies_hz * t + self._phases)

    def opd(self) -> np.ndarray | None:
        """Optical path of all lines on the pupil grid [m], or None when there are none."""
        if self.n_lines == 0:
            return None
        return np.tensordot(self.amplitudes_now(), self.shapes, axes=1)
