"""Small pieces the actor and learner services share: rejection counting, a preallocated latency
ring, a ~1 Hz status thread, and fetching the plant's calibration.

Nothing here imports zenoh: services pass their bus (`Bus` or `FakeBus`) in.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from typing import Any, Callable

import numpy as np

from po4ao.common.keys import Keys
from po4ao.common.messages import Calibration, MessageError, Status, decode, encode

log = logging.getLogger(__name__)


class Rejections:
    """Counts rejected messages by reason and logs them without flooding the log
    (the first `first` of each reason, then every `every`-th)."""

    def __init__(self, what: str, logger: logging.Logger | None = None, first: int = 5, every: int = 1000):
        self.what = what
        self.by_reason: Counter[str] = Counter()
        self._log = logger or log
        self._first, self._every = first, every

    def add(self, reason: str, detail: str) -> None:
        self.by_reason[reason] += 1
        n = self.by_reason[reason]
        if n <= self._first or n % self._every == 0:
            self._log.warning("rejected %s (%s, #%d): %s", self.what, reason, n, detail)

    @property
    def total(self) -> int:
        return sum(self.by_reason.values())

    def counters(self, prefix: str) -> dict[str, int]:
        """{'<prefix>': total, '<prefix>_<reason>': n, ...}."""
        out = {prefix: self.total}
        out.update({f"{prefix}_{r}": n for r, n in self.by_reason.items()})
        return out


class LatencyRing:
    """Durations in ns kept in a preallocated int64 ring (no allocation when adding), with
    percentiles over the newest samples. `add` is meant for the per-frame path; `stats_us` for
    another thread (it copies what it reads; a sample being overwritten meanwhile only shifts the
    window by one)."""

    def __init__(self, size: int = 1 << 16):
        if size & (size - 1):
            raise ValueError("size must be a power of two")
        self.buf = np.zeros(size, np.int64)
        self._mask = size - 1
        self.n = 0
        """Samples added so far (the ring keeps the newest len(buf))."""
        self.max_ns = 0
        """Largest sample ever added [ns]."""

    def add(self, ns: int) -> None:
        self.buf[self.n & self._mask] = ns
        self.n += 1
        if ns > self.max_ns:
            self.max_ns = ns

    def window(self, last: int | None = None) -> np.ndarray:
        """A copy of the newest `last` samples (default: all the ring holds) [ns]."""
        n, size = self.n, self.buf.size
        k = min(n, size if last is None else min(last, size))
        if k == 0:
            return np.empty(0, np.int64)
        end = n & self._mask
        start = (n - k) & self._mask
        if start < end:
            return self.buf[start:end].copy()
        return np.concatenate((self.buf[start:], self.buf[:end]))

    def stats_us(self, prefix: str, last: int | None = None) -> dict[str, float]:
        """{'<prefix>_p50', '<prefix>_p99', '<prefix>_max'} in us over the newest `last` samples;
        {} before the first sample."""
        w = self.window(last)
        if w.size == 0:
            return {}
        p50, p99 = np.percentile(w, (50, 99))
        return {f"{prefix}_p50": float(p50) / 1e3, f"{prefix}_p99": float(p99) / 1e3, f"{prefix}_max": float(w.max()) / 1e3}


class StatusPublisher:
    """Publishes `Status` on `<service>/status` every `period_s` from its own thread (so a slow
    training cycle or the per-frame loop never delays it, nor does it delay them).

    `snapshot()` -> (state, counters, message) is called on that thread: keep it cheap and
    tolerant of values being updated concurrently (plain ints and floats are).
    """

    def __init__(self, bus: Any, keys: Keys, service: str, snapshot: Callable[[], tuple[str, dict, str]],
                 period_s: float = 1.0):
        self.keys, self.service, self.snapshot, self.period_s = keys, service, snapshot, period_s
        self._pub = bus.publisher(keys.status(service), kind="reliable")
        self._seq = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"{service}-status", daemon=True)

    def start(self) -> "StatusPublisher":
        self._thread.start()
        return self

    def publish(self) -> None:
        """Publish one status now (thread-safe)."""
        state, counters, message = self.snapshot()
        with self._lock:
            msg = Status(loop=self.keys.loop, seq=self._seq, service=self.service, state=state,
                         counters=counters, message=message)
            try:
                self._pub.put(encode(msg))
            except MessageError:
                log.exception("status of %s not encodable", self.service)
                return
            self._seq += 1

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            try:
                self.publish()
            except Exception:  # noqa: BLE001 - a status must never kill the service
                log.exception("status publication failed")

    def stop(self, final: bool = True) -> None:
        """Stop the thread; with `final`, publish one last status from the caller."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5)
        if final:
            try:
                self.publish()
            except Exception:  # noqa: BLE001
                log.exception("final status publication failed")


def fetch_calibration(bus: Any, keys: Keys, *, timeout_s: float, stop: threading.Event | None = None,
                      logger: logging.Logger | None = None) -> Calibration | None:
    """Query `plant/calibration` until a valid reply comes, at most `timeout_s` [s]; None on
    timeout or stop. Invalid replies are logged and the query retried."""
    lg = logger or log
    deadline = time.monotonic() + timeout_s
    next_note = time.monotonic() + 5.0
    first = True
    while True:
        if stop is not None and stop.is_set():
            return None
        replies = bus.get(keys.calibration, timeout_s=2.0)
        for payload in replies:
            try:
                return decode(payload, Calibration, loop=keys.loop)
            except MessageError as exc:
                lg.warning("rejected Calibration reply (%s): %s", exc.reason, exc)
        now = time.monotonic()
        if now >= deadline:
            lg.error("no valid calibration from %s within %.0f s: is the plant running on loop %r?",
                     keys.calibration, timeout_s, keys.loop)
            return None
        if first or now >= next_note:
            lg.info("waiting for the plant's calibration on %s (up to %.0f s more)", keys.calibration, deadline - now)
            next_note = now + 5.0
            first = False
        if stop is not None:
            if stop.wait(0.2):
                return None
        else:
            time.sleep(0.2)
