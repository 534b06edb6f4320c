"""The leaky integrator law, defined once for the plant's internal (RTC) integrator and the actor's."""

from __future__ import annotations

import numpy as np


def integrator_step(previous: np.ndarray, obs: np.ndarray, gain: float, leak: float) -> np.ndarray:
    """v_t = leak * v_(t-1) - gain * o_t, clamped to the DM's stroke (+-1) so the state cannot wind up."""
    v = leak * previous - gain * obs
    np.clip(v, -1.0, 1.0, out=v)
    return v


class Integrator:
    """Stateful leaky integrator on DM commands."""

    def __init__(self, n_act: int, gain: float, leak: float):
        self.gain = gain
        """Integrator gain g [-]."""
        self.leak = leak
        """Leak alpha [-]."""
        self.command = np.zeros(n_act)

    def reset(self, command: np.ndarray | None = None) -> None:
        """Restart from `command` (default: flat)."""
        self.command = np.zeros_like(self.command) if command is None else np.array(command, dtype=float)

    def step(self, obs: np.ndarray) -> np.ndarray:
        """Take o_t, return the new full command v_t."""
        self.command = integrator_step(self.command, obs, self.gain, self.leak)
        return self.command
