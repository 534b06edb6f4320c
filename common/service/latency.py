"""Durations kept on the per-frame path without allocating: a preallocated ring and its percentiles."""

from __future__ import annotations

import numpy as np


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
