"""Integrator phases inside the plant's process: one `po4ao-plant --standalone` child, no actor, no bus.

The standalone plant closes the loop on its internal integrator (po4ao.common.control.integrator, the
law `po4ao-actor --controller integrator` runs) with the same config, seed, gain and frames, and
writes the same telemetry and summary. The lockstep loop over the bus gives the same frames (the
command of frame t reaches the DM before frame t + 1 is simulated either way), bit for bit: the
standalone rounds o_t and v_t to float32 as the wire does (`po4ao.plant.stepper.wire_integrator_command`).
It has no bus to report progress on: it logs a `po4ao.plant.stepper.PROGRESS_LINE` every second,
which `LogProgress` reads back from its log file.
"""

from __future__ import annotations

import re
from pathlib import Path

from po4ao.common import config as config_mod

PROGRESS_RE = re.compile(r"closed loop: (\d+) of (\d+) frames, [0-9.]+ frames/s, residual (\S+) nm")
"""A standalone plant's progress line (po4ao.plant.stepper.PROGRESS_LINE): frames done, frames, residual [nm]."""


def can_run_in_plant(cfg: config_mod.Config, controller: str) -> bool:
    """Whether the standalone plant reproduces `controller`'s run over the bus frame for frame: the
    integrator on a lockstep plant without fault injection (a realtime loop's missed ticks and the
    injected drops exist only over the bus)."""
    return controller == "integrator" and cfg.plant.mode == "lockstep" and not cfg.plant.inject_drop_fraction


class LogProgress:
    """The latest progress line of a standalone plant's log file, read incrementally."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self._offset = 0
        self._partial = ""
        self.frames = 0
        """Frames the plant has run, by its last progress line [frames]."""
        self.residual_nm = float("nan")
        """The residual of its last recorded frame, by that line [nm]."""

    def poll(self) -> int:
        """Read what the log gained since the last call; the frames run so far [frames]."""
        try:
            with open(self.path, "rb") as fh:
                fh.seek(self._offset)
                chunk = fh.read()
        except FileNotFoundError:
            return self.frames
        self._offset += len(chunk)
        lines = (self._partial + chunk.decode(errors="replace")).split("\n")
        self._partial = lines.pop()  # an unfinished line: completed by the next read
        for ln in lines:
            if (m := PROGRESS_RE.search(ln)) is not None:
                self.frames = max(self.frames, int(m.group(1)))
                self.residual_nm = float(m.group(3))
        return self.frames


__all__ = ["LogProgress", "PROGRESS_RE", "can_run_in_plant"]
