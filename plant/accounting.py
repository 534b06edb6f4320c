"""The plant service's accounting: what it counts per frame, and the loop's timing as it sees it."""

from __future__ import annotations

import logging
from dataclasses import dataclass

from po4ao.common.service.counting import Counters, Rejections, rejections
from po4ao.common.service.latency import LatencyRing

log = logging.getLogger("po4ao.plant")


@dataclass
class PlantCounters(Counters):
    """What the plant service counts (besides `frames` and `safe_mode_frames`, which the stepper
    counts as it applies them). Every frame is taken by exactly one of:
    an actor's command (`cmd_frames`), the last one held (`held_frames`), the internal
    integrator (safe mode); so cmd_frames + held_frames + safe_mode_frames = frames."""

    cmd_frames: int = 0
    """Frames on the actor's command for that frame [frames]."""
    held_frames: int = 0
    """Frames on the actor's last command held: realtime ticks it missed, and frames whose command
    fault injection discarded [frames]."""
    dropped_frames: int = 0
    """Realtime ticks a live actor missed, and frames whose command fault injection discarded (both
    modes), on the held command or (past cmd_timeout_s, or nothing to hold) in safe mode, so
    held_frames <= dropped_frames <= held_frames + safe_mode_frames [frames]."""
    injected_drops: int = 0
    """Of those, the actor's commands discarded by fault injection (`plant.inject_drop_fraction`);
    the telemetry marks each such frame (`plant/injected_drop`) [frames]."""
    stale_cmds: int = 0
    """Valid commands for an earlier frame: late, never applied out of order [messages]."""
    overridden_cmds: int = 0
    """Valid actor commands for the current frame that came in operator safe mode: taken, not applied
    (the frame is the internal integrator's, counted in safe_mode_frames) [messages]."""
    rejected_cmds: Rejections = rejections("Cmd", log)
    """Commands refused, by reason ('publisher': a session holding no actor token; 'frame': for a
    future frame; else the decoding's reason) [messages]."""


class LoopTiming:
    """The loop's timing as the plant sees it: obs published -> valid command taken, per answered
    frame, and the frames dropped (realtime: no command by the tick), over the newest frames (the
    status) and over the statistics window (from `stats_from` on: the summary's `window_*`)."""

    def __init__(self, stats_from: int, window_size: int = 1 << 17):
        self.stats_from = stats_from
        self.recent = LatencyRing(1 << 16)
        self.window = LatencyRing(window_size)
        """Latencies of the window's answered frames [ns] (its newest `window_size` when longer)."""
        self.frames = 0
        self.dropped = 0
        self.policy = 0
        """Window frames whose command came from a learned policy (PO4AO in the loop) [frames]."""

    def frame(self, frame: int, latency_ns: int | None, dropped: bool, policy: bool) -> None:
        if latency_ns is not None:
            self.recent.add(latency_ns)
        if frame < self.stats_from:
            return
        self.frames += 1
        self.dropped += dropped
        self.policy += policy
        if latency_ns is not None:
            self.window.add(latency_ns)

    def summary(self) -> dict[str, float]:
        """The window's figures (the run summary's `window_*`)."""
        out = {"window_frames": self.frames, "window_dropped_frames": self.dropped, "window_policy_frames": self.policy,
               "window_dropped_share": self.dropped / self.frames if self.frames else 0.0}
        out.update(self.window.stats_us("window_latency_us"))
        return out


__all__ = ["LoopTiming", "PlantCounters"]
