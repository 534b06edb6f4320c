"""The actor's per-frame rerun columns: stored into a preallocated buffer by the frame loop (a few
array stores), sent to rerun from a thread of their own between episodes."""

from __future__ import annotations

import logging
import queue
import threading
import time

import numpy as np

from po4ao.common.rerun_log import ColumnBuffer, Recorder
from po4ao.common.service.affinity import background_thread

log = logging.getLogger("po4ao.actor")

COLUMNS = ("latency_us", "step_us", "policy_version", "po4ao_in_loop", "warmup")
"""Per-frame values buffered (sent as columns, plus jitter_us)."""
MAX_FRAMES = 4000
"""Frames buffered at most before a send when episodes are longer [frames]."""


class FrameLog:
    """`add` per frame (only when `enabled`: the loop checks it), `flush` at an episode end or when
    `full`; `close` sends the rest and stops the thread."""

    def __init__(self, recorder: Recorder, episode_frames: int):
        self.recorder = recorder
        self.enabled = recorder.enabled
        self._buf = ColumnBuffer(COLUMNS, min(max(int(episode_frames), 1), MAX_FRAMES))
        self._queue: queue.Queue = queue.Queue()
        self._thread = threading.Thread(target=self._send, name="actor-rerun", daemon=True)
        if self.enabled:
            self._thread.start()

    @property
    def full(self) -> bool:
        return self._buf.full

    def add(self, frame: int, latency_ns: int, step_ns: int, policy_version: int, controller: str, phase: str) -> None:
        self._buf.add(frame, time.time_ns(), latency_ns / 1e3, step_ns / 1e3, policy_version, controller == "po4ao",
                      phase == "warmup")

    def flush(self) -> None:
        if self._buf.n:
            self._queue.put(self._buf.take())

    def close(self) -> None:
        if self.enabled:
            self.flush()
            self._queue.put(None)
            self._thread.join(timeout=30)

    def _send(self) -> None:
        background_thread()  # logging must not hold off the frame loop on its core
        while (batch := self._queue.get()) is not None:
            frames, wall, values = batch
            lat = values[:, 0]
            jitter = lat - np.median(lat)  # obs->cmd latency about this batch's median [us]
            try:
                self.recorder.columns(frames, wall, (*COLUMNS, "jitter_us"), np.column_stack([values, jitter]))
            except Exception:  # noqa: BLE001 - the viewer going away must not stop the loop
                log.exception("rerun: %d frames not sent", len(frames))


__all__ = ["COLUMNS", "FrameLog"]
