"""The leaky integrator law, defined once for the plant's internal (RTC) integrator and the actor's.

The law has two parts, which the actor's PO4AO runner also uses apart (it adds exploration noise
to the integrator's action, or puts the policy's action in its place):
- the integrator's action a_t = -g o_t (`integrator_action`);
- the leaky command v_t = clip(leak v_(t-1) + a_t, -1, 1) (`leaky_command`), which every
  controller's action goes through.
"""

from __future__ import annotations

import numpy as np


def integrator_action(obs: np.ndarray, gain: float) -> np.ndarray:
    """a_t = -gain * o_t [DM command units]."""
    return -gain * obs


def leaky_command(previous: np.ndarray, action: np.ndarray, leak: float) -> np.ndarray:
    """v_t = leak * v_(t-1) + a_t, clamped to the DM's stroke (+-1) so the state cannot wind up
    (a new array) [DM command units]."""
    v = leak * previous + action
    np.clip(v, -1.0, 1.0, out=v)
    return v


def integrator_step(previous: np.ndarray, obs: np.ndarray, gain: float, leak: float) -> np.ndarray:
    """v_t = clip(leak * v_(t-1) - gain * o_t, -1, 1): the whole law in one step."""
    return leaky_command(previous, integrator_action(obs, gain), leak)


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
