"""The loop's latency: the DM commands computed but not yet applied.

A command v_t computed from frame t shapes frame t + d (d = `loop.delay_frames`, 2 on PAPYRUS: one
frame of WFS read-out and one of computation). The line holds the d - 1 commands in flight; each
frame the oldest goes to the DM. Both optical models (`AOSystem`, `OOPAOSystem`) step through it.
"""

from __future__ import annotations

import collections

import numpy as np


class DelayLine:
    """The commands in flight between the controller and the DM, `delay` frames deep [frames]."""

    def __init__(self, delay: int):
        if delay < 1:
            raise ValueError(f"a loop delay of {delay} frames: need at least 1")
        self.delay = int(delay)
        self._pending: collections.deque[np.ndarray] = collections.deque()

    def reset(self, n_act: int) -> None:
        """A flat DM's d - 1 zero commands in flight (frames 1 .. d - 1 apply them)."""
        self._pending = collections.deque([np.zeros(n_act)] * (self.delay - 1))

    def push(self, command: np.ndarray) -> None:
        """v_t, computed from frame t: applied at frame t + d."""
        self._pending.append(np.asarray(command, dtype=float))

    def check_ahead(self) -> None:
        """Before frame t + 1 is measured without v_t (delay >= 2): the line must be full."""
        if len(self._pending) != self.delay - 1 or self.delay < 2:
            raise RuntimeError("step_ahead needs a delay of 2 frames or more, and queue(v_t) after each")

    def queue(self, command: np.ndarray) -> None:
        """v_t after frame t + 1 was measured ahead of it (it still takes effect at frame t + d)."""
        if len(self._pending) != self.delay - 2:
            raise RuntimeError("queue(v_t) follows a step_ahead()")
        self.push(command)

    def pop(self) -> np.ndarray:
        """The command the DM takes this frame (the oldest in flight)."""
        return self._pending.popleft()


__all__ = ["DelayLine"]
