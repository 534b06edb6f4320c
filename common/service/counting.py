"""Counting what a service refuses: rejected messages by reason, logged without flooding the log."""

from __future__ import annotations

import logging
from collections import Counter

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
