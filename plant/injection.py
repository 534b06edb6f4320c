"""Fault injection: which frames' actor commands the plant discards "as if late" (`plant.inject_drop_*`).

A renewal process of bursts: a burst covers L consecutive frames, L uniform in 1 .. `max_burst`
(mean mu = (max_burst + 1) / 2); between two bursts lie G kept frames, G geometric (failures
before the first success) with success probability p = f / (f + mu (1 - f)), so that the mean
share of dropped frames, mu / (mu + (1 - p) / p), is the configured fraction f. G may be 0: two
bursts can abut.

The draws come from a stream of their own (`SeedSequence(plant.seed, spawn_key=(DROP_STREAM,))`),
never the turbulence's or the detector's, so a run with injection sees the same turbulence as one
without. One call of `drop()` per frame, in frame order, whatever the actor does: the schedule
depends on the seed alone (lockstep stays deterministic).
"""

from __future__ import annotations

import numpy as np

DROP_STREAM = 0x64726F70
"""Spawn key of the injector's random stream ("drop" in ASCII): apart from the system's streams,
which are the children 0, 1, 2 of `SeedSequence(plant.seed)`."""


class DropInjector:
    """The injected-drop schedule: `drop()` says, frame after frame, whether the actor's command for
    that frame is to be discarded. `fraction` 0 drops nothing and draws nothing."""

    def __init__(self, fraction: float, max_burst: int, seed: int):
        if not 0.0 <= fraction < 1.0 or max_burst < 1:
            raise ValueError(f"drop fraction {fraction} must be in [0, 1) and the longest burst {max_burst} >= 1")
        self.fraction = float(fraction)
        """Expected share of frames dropped [-]."""
        self.max_burst = int(max_burst)
        """The longest burst [frames]."""
        mu = (self.max_burst + 1) / 2
        self._p = self.fraction / (self.fraction + mu * (1 - self.fraction)) if self.fraction > 0 else 0.0
        self.bursts = np.zeros(self.max_burst + 1, np.int64)
        """Bursts started so far, by length: `bursts[L]` for L in 1 .. max_burst [bursts]."""
        self.reset(seed)

    @property
    def enabled(self) -> bool:
        return self.fraction > 0

    def reset(self, seed: int) -> None:
        """The schedule of `seed` from its first frame."""
        self.bursts[:] = 0
        self._burst_left = 0
        self._gap_left = 0
        self._rng: np.random.Generator | None = None
        if self.enabled:
            self._rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(DROP_STREAM,)))
            self._gap_left = self._gap()

    def _gap(self) -> int:
        assert self._rng is not None  # only when enabled
        return int(self._rng.geometric(self._p)) - 1

    def drop(self) -> bool:
        """Whether the next frame's command is discarded (call once per frame, in order)."""
        if self._rng is None:
            return False
        if self._burst_left == 0:
            if self._gap_left > 0:
                self._gap_left -= 1
                return False
            length = int(self._rng.integers(1, self.max_burst + 1))
            self.bursts[length] += 1
            self._burst_left = length
            self._gap_left = self._gap()  # kept frames after this burst
        self._burst_left -= 1
        return True


__all__ = ["DropInjector", "DROP_STREAM"]
