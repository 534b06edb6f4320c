"""`po4ao-actor`'s options (the "run" group of its --help; the config holds the control law)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

CONTROLLERS = ("po4ao", "integrator")
"""Values of --controller."""


@dataclass
class ActorOptions:
    """The controller in the loop, on one pinned core."""

    controller: str = field(default="po4ao", metadata={"choices": CONTROLLERS})
    """po4ao: warm-up, then the learned policy; integrator: the plain leaky integrator forever (control.gain, control.leak), no learning."""
    cpu: int | None = None
    """Pin the actor to this core (sched_setaffinity)."""
    realtime: bool = True
    """Ask for SCHED_FIFO for the loop thread (where permitted; --no-realtime: normal scheduling)."""
    frames: int | None = None
    """Stop after answering this many observations (default: run until stopped) [frames]."""
    wait_plant: float = 60.0
    """Longest wait for the plant's calibration [s]."""
    wait_learner: float = 0.0
    """po4ao: longest wait for a live learner before answering the plant, so that it gets the warm-up episodes (0: a late learner is not an error) [s]."""
    summary_json: Path | None = None
    """Write the run's counters and latencies as JSON to this file."""

    def check(self) -> None:
        """Raise ValueError for values the actor cannot run with."""
        if self.frames is not None and self.frames < 1:
            raise ValueError("--frames must be >= 1")
        if self.wait_plant < 0 or self.wait_learner < 0:
            raise ValueError("--wait-plant and --wait-learner must be >= 0")
