"""Optical-gain compensation of a modal reconstruction (the linear controllers' remedy for a pyramid).

A pyramid's response to mode i around a turbulent residual is g_i times its calibration's (its optical
gain, plant/optical_gains.py). A controller that reads c_t = M^+ o_t as the residual then sees g_i
times it: an integrator runs at an effective gain k g_i, and a pseudo-open-loop reconstruction
y_t = c_t - u_(t-d) is biased by -(1 - g_i) u_(t-d). The standard remedy (e.g. Deo et al. 2019,
Chambouleyron et al. 2020) divides each mode's measurement by its measured optical gain:
c_t = diag(1 / g) M^+ o_t. Here the gains are the plant's own measurements (its OpticalGains messages,
as a gain-scheduling camera would give them), applied at episode boundaries only, and only once
`APPLY_LAG_FRAMES` frames have passed since the probe, so a lockstep run applies each one at the same
frame whatever the bus's delivery time.
"""

from __future__ import annotations

import numpy as np

APPLY_LAG_FRAMES = 100
"""Frames between a probe and the first episode boundary that may apply it [frames]."""


class OpticalGainCompensation:
    """The per-mode factors 1 / g a controller multiplies its modal measurements by (ones until a
    measurement is applied; always ones when disabled)."""

    def __init__(self, n_modes: int, enabled: bool = True, lag: int = APPLY_LAG_FRAMES):
        self.enabled = enabled
        self.lag = lag
        self.scale = np.ones(n_modes)
        """1 / g per controlled mode, as applied [-]."""
        self.applied_frame = -1
        """Probe frame of the gains in force (-1: none) [frames]."""
        self.updates = 0
        """Measurements applied so far [-]."""
        self._offered: list[tuple[int, np.ndarray]] = []

    def offer(self, frame: int, gains: np.ndarray) -> None:
        """A measurement of the optical gains around frame `frame`'s residual (one per controlled mode)."""
        gains = np.asarray(gains, dtype=np.float64)
        if not self.enabled or gains.shape != self.scale.shape or frame <= self.applied_frame:
            return
        self._offered.append((int(frame), gains))
        del self._offered[:-8]  # a few pending at most: only the newest applicable one is used

    def at_boundary(self, frame: int) -> bool:
        """An episode boundary at frame `frame`: apply the newest measurement probed at least `lag`
        frames before it; True when the factors changed."""
        ready = [(f, g) for f, g in self._offered if f <= frame - self.lag]
        if not ready:
            return False
        f, g = ready[-1]
        self._offered = [(f2, g2) for f2, g2 in self._offered if f2 > f]
        self.scale = 1.0 / g
        self.applied_frame = f
        self.updates += 1
        return True
