"""The plant's clock: every time the plant reads and every wait of its loops goes through one object.

`SystemClock` is the real one. A test hands the plant a simulated clock with the same methods, so
that lateness, held commands and safe mode are reproduced exactly, without waiting in real time
(tests/unit/test_plant_service.py). The arrival stamps of received samples (`Sample.t_ns`) must be
on the same time base as `perf_counter_ns`.
"""

from __future__ import annotations

import threading
import time
from typing import Protocol

from po4ao.common.transport.bus_types import Sample, Subscription

SPIN_S = 1e-4
"""`sleep_until` asks the OS to wake it this long before the target, then spins (an OS sleep
overshoots by ~50-100 us) [s]."""


class Clock(Protocol):
    """What the plant's loops use of time."""

    def perf_counter(self) -> float:
        """Monotonic time [s]."""

    def perf_counter_ns(self) -> int:
        """The same monotonic time [ns] (the base of `Sample.t_ns`)."""

    def time_ns(self) -> int:
        """Wall-clock time, for message and rerun stamps [ns since the epoch]."""

    def sleep_until(self, t: float) -> None:
        """Return when `perf_counter() >= t` [s]."""

    def recv(self, sub: Subscription, timeout_s: float) -> Sample | None:
        """The next sample of `sub`, waiting at most `timeout_s` [s] (0: a look, no wait)."""

    def wait(self, event: threading.Event, timeout_s: float) -> bool:
        """Wait at most `timeout_s` [s] for `event`; whether it is set."""


class SystemClock:
    """The real clock: `time.perf_counter`, `time.time_ns`, blocking receives and waits."""

    perf_counter = staticmethod(time.perf_counter)
    perf_counter_ns = staticmethod(time.perf_counter_ns)
    time_ns = staticmethod(time.time_ns)

    @staticmethod
    def sleep_until(t: float) -> None:
        """The OS sleep to SPIN_S before `t`, then spin: the tick lands within a few us."""
        while (now := time.perf_counter()) < t:
            if t - now > 2 * SPIN_S:
                time.sleep(t - now - SPIN_S)

    @staticmethod
    def recv(sub: Subscription, timeout_s: float) -> Sample | None:
        return sub.recv(timeout_s=max(timeout_s, 0.0))

    @staticmethod
    def wait(event: threading.Event, timeout_s: float) -> bool:
        return event.wait(max(timeout_s, 0.0))


__all__ = ["Clock", "SystemClock", "SPIN_S"]
