"""`po4ao-plant`'s options (the "run" group of its --help). The loop's mode (lockstep or realtime),
pacing and timeouts are config (`plant.mode`, `plant.paced`, `plant.cmd_timeout_s`), not options."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass
class PlantOptions:
    """The simulated telescope + SCAO system, as a service on the bus or a standalone closed loop."""

    standalone: bool = False
    """Closed loop on the internal integrator, no bus at all."""
    frames: int | None = None
    """Stop after this many frames (default: standalone 10000, service: run until stopped) [frames]."""
    rt_priority: int | None = None
    """Run the loop thread at SCHED_FIFO N and Zenoh's threads at N+1, so that they preempt it (where permitted; default: normal scheduling). Pin the plant with taskset."""
    lockstep_prefetch: bool = True
    """Lockstep: measure the next frame while the actor computes (loop delay >= 2 frames: the same frames, ~1.3x the frames/s on 2 cores; the Cmd's arrival stamp may lag by the Python parts of the simulation; --no-lockstep-prefetch: one after the other)."""
    wait_actor: float = 60.0
    """Lockstep: longest wait for a live actor before frame 0 [s]."""
    stats_from: int | None = None
    """First frame of the summary statistics and the long-exposure PSF (default: half of --frames) [frames]."""
    out: Path | None = None
    """Write config.toml, summary.json and telemetry.h5 into this folder."""
    summary_json: Path | None = None
    """Write the run's summary (residual, Strehl, counters, timing) as JSON to this file."""
    telemetry: Path | None = None
    """Write per-frame telemetry (HDF5) to this file."""
    progress: bool = True
    """Show a progress bar (standalone runs; --no-progress: none)."""
    backend: str | None = None
    """Shorthand for --set plant.backend=...: 'native' or 'oopao' (default: the config's)."""

    def check(self) -> None:
        """Raise ValueError for values the plant cannot run with."""
        if self.frames is not None and self.frames < 1:
            raise ValueError("--frames must be >= 1")
        if self.stats_from is not None and self.stats_from < 0:
            raise ValueError("--stats-from must be >= 0")
        if self.wait_actor < 0:
            raise ValueError("--wait-actor must be >= 0")
        if self.backend not in (None, "native", "oopao"):
            raise ValueError("--backend must be 'native' or 'oopao'")
