"""Counting: a service's counters (`Counters`), and what it refuses (`Rejections`: rejected messages by
reason, logged without flooding the log)."""

from __future__ import annotations

import dataclasses
import logging
from collections import Counter
from collections.abc import Mapping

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


@dataclasses.dataclass
class Counters:
    """Base of a service's (or a link's) counters: a subclass declares one field per counter (a
    plain int or float, so that a status thread may read it while the loop updates it), and one
    `Rejections` field per kind of message it refuses, named `rejected_<what>` (`rejections()`
    makes its default)."""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            if isinstance(getattr(self, f.name), Rejections) and not f.name.startswith("rejected_"):
                raise TypeError(f"{type(self).__name__}.{f.name}: a Rejections field is named rejected_<what>")

    def status(self) -> dict[str, float]:
        """{field name: value}, for a `Status`'s counters and the run's summary; a Rejections field
        gives `rejected_<what>` (the total) and `rejected_<what>_<reason>` (one per reason seen)."""
        out: dict[str, float] = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, Rejections):
                out.update(v.counters(f.name))
            else:
                out[f.name] = v
        return out


def rejections(what: str, logger: logging.Logger | None = None, **kwargs) -> Rejections:
    """A `Counters` field's default: a fresh `Rejections(what, logger, ...)` per instance."""
    return dataclasses.field(default_factory=lambda: Rejections(what, logger, **kwargs))


def merged(*parts: Mapping[str, float]) -> dict[str, float]:
    """One Status dict from several (a service's counters, its links', its gauges); a name in two
    parts is a bug (one would hide the other): ValueError."""
    out: dict[str, float] = {}
    for part in parts:
        if clash := out.keys() & part.keys():
            raise ValueError(f"counter names given twice: {', '.join(sorted(clash))}")
        out.update(part)
    return out
