"""The console's view of a loop: the services' Status, the plant's Science and liveliness, as
latest values and decimated, bounded time series.

It subscribes to what the services publish for people (Status about once a second, Science every
science.decimation frames), never to the per-frame Obs / Cmd: the loop does not know the console is
there beyond those publications' subscriber. Zenoh's callbacks only store (a Status decoded, a
Science kept as its raw payload); `tick()`, on the console's own thread, decodes the newest Science
and samples the series, at most one point per `period_s`.
"""

from __future__ import annotations

import functools
import math
import re
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

from po4ao.common.transport.bus_types import BusLike
from po4ao.common.transport.keys import SERVICES, Keys
from po4ao.common.transport.messages import Calibration, MessageError, Science, Status, decode

STATUS_SERIES = {
    "plant": ("residual_nm", "dropped_frames"),
    "actor": ("latency_us_p50", "latency_us_p99"),
    "learner": ("dynamics_loss", "policy_loss", "cycle_s"),
}
"""Status counters kept as time series, per service (series '<service>.<counter>')."""
SCIENCE_SERIES = ("residual_nm", "strehl", "strehl_long")
"""Science fields kept as time series (the residual only when the plant's Science carries it)."""
MAX_POINTS = 400
"""Most points of one series the page gets per poll (a plot's width): a full history is thinned,
so that /api/state stays small and cheap to build at 3 Hz however long the console runs [points]."""

_IN_LOOP = re.compile(r", ([\w.-]+) in the loop")


def finite(v: Any) -> Any:
    """`v` with non-finite floats as None, recursively (JSON has no NaN)."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: finite(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [finite(x) for x in v]
    return v


class Series:
    """A bounded time series keeping at most one point per `period_s` bucket of time (the first that
    falls in it), the newest `maxlen` points."""

    def __init__(self, period_s: float, maxlen: int):
        self.period_s = period_s
        self.t: deque[float] = deque(maxlen=maxlen)
        self.v: deque[float] = deque(maxlen=maxlen)
        self._bucket: int | None = None
        self.added = 0
        """Points kept since the start (those that fell out of the window included) [points]."""

    def add(self, t: float, value: float) -> bool:
        """Keep (`t` [s], `value`) unless its bucket already has a point or the value is not finite."""
        if not math.isfinite(value):
            return False
        bucket = math.floor(t / self.period_s)
        if self._bucket is not None and bucket <= self._bucket:
            return False
        self._bucket = bucket
        self.t.append(round(t, 3))
        self.v.append(float(value))
        self.added += 1
        return True

    def as_dict(self, max_points: int = MAX_POINTS) -> dict[str, list[float]]:
        """The points, every k-th one where there are more than `max_points` (the newest always in)."""
        t, v = list(self.t), list(self.v)
        n = len(t)
        if n <= max_points:
            return {"t": t, "v": v}
        k = math.ceil((n - 1) / (max_points - 1))
        first = -(self.added - n) % k  # every k-th point ever added: the same ones from poll to poll (no flicker)
        keep = list(range(first, n - 1, k)) + [n - 1]
        return {"t": [t[i] for i in keep], "v": [v[i] for i in keep]}

    def __len__(self) -> int:
        return len(self.t)


class Feed:
    """Latest values and series of one loop, fed by `bus` (a Bus or FakeBus); `start()` subscribes.

    `clock()` [s] is the series' time base (monotonic; the series' t is from the feed's creation)."""

    def __init__(self, bus: BusLike, keys: Keys, *, period_s: float = 0.25, history_s: float = 600.0,
                 clock: Callable[[], float] = time.monotonic):
        self.bus, self.keys, self.period_s, self.clock = bus, keys, period_s, clock
        self.t0 = clock()
        maxlen = max(1, math.ceil(history_s / period_s))
        self.series: dict[str, Series] = {name: Series(period_s, maxlen) for name in SCIENCE_SERIES}
        for service, names in STATUS_SERIES.items():
            self.series.update({f"{service}.{n}": Series(period_s, maxlen) for n in names})
        self._lock = threading.Lock()
        self._status: dict[str, tuple[Status, float]] = {}
        self._alive: dict[str, set[str]] = {s: set() for s in SERVICES}
        self._science_raw: bytes | None = None
        self._science_received = 0
        self._science_decoded = 0
        self.science: Science | None = None
        """The newest Science decoded by `tick()`."""
        self.science_seq = 0
        """Science messages received when `science` was decoded (an image cache's key)."""
        self.rejected = 0
        """Status / Science payloads that did not decode [messages]."""
        self.calibration: Calibration | None = None
        self.control_state: dict[str, dict] = {}
        """Each service's control state, from its answer to action 'state' (or to the last request)."""
        self.answers: dict[str, dict] = {}
        """The last answer of each service to a request from this console (the reply as a dict)."""

    def start(self) -> Feed:
        for s in SERVICES:
            self.bus.subscribe_callback(self.keys.status(s), self._on_status)
            self.bus.watch_liveliness(self.keys.alive_any(s), functools.partial(self._on_alive, s))
        self.bus.subscribe_callback(self.keys.science, self._on_science)
        return self

    # -- Zenoh's thread: store, nothing more ---------------------------------------------------------
    def _on_status(self, sample: Any) -> None:
        try:
            st = decode(sample.payload, Status, loop=self.keys.loop_name)
        except MessageError:
            with self._lock:
                self.rejected += 1
            return
        if st.service not in SERVICES:
            return
        t = self.clock() - self.t0
        with self._lock:
            self._status[st.service] = (st, t)
            for name in STATUS_SERIES[st.service]:
                v = st.counters.get(name)
                if isinstance(v, (int, float)):
                    self.series[f"{st.service}.{name}"].add(t, float(v))

    def _on_science(self, sample: Any) -> None:
        with self._lock:
            self._science_raw = sample.payload
            self._science_received += 1

    def _on_alive(self, service: str, key: str, up: bool) -> None:
        with self._lock:
            (self._alive[service].add if up else self._alive[service].discard)(key)

    # -- the console's thread --------------------------------------------------------------------------
    def tick(self) -> bool:
        """Decode the newest Science (when one came since the last tick) and sample its series;
        True when a new Science was decoded."""
        with self._lock:
            raw, n = self._science_raw, self._science_received
        if raw is None or n == self._science_decoded:
            return False
        self._science_decoded = n
        try:
            sci = decode(raw, Science, loop=self.keys.loop_name)
        except MessageError:
            with self._lock:
                self.rejected += 1
            return False
        t = self.clock() - self.t0
        with self._lock:
            self.science, self.science_seq = sci, n
            for name in SCIENCE_SERIES:
                v = getattr(sci, name, None)
                if isinstance(v, (int, float)):
                    self.series[name].add(t, float(v))
        return True

    def set_calibration(self, cal: Calibration) -> None:
        with self._lock:
            self.calibration = cal

    def set_reply(self, service: str, reply: dict, *, answer: bool) -> None:
        """Record a service's reply: its control state, and with `answer` the console's last answer."""
        with self._lock:
            if reply.get("state"):
                self.control_state[service] = dict(reply["state"])
            if answer:
                self.answers[service] = dict(reply)

    def latest_status(self, service: str) -> Status | None:
        with self._lock:
            got = self._status.get(service)
        return got[0] if got else None

    # -- what the page reads -----------------------------------------------------------------------------
    def snapshot(self) -> dict[str, Any]:
        """Everything the page shows, JSON-ready (no NaN)."""
        now = self.clock() - self.t0
        with self._lock:
            services: dict[str, dict[str, Any]] = {}
            for s in SERVICES:
                st, t = self._status.get(s, (None, None))
                services[s] = {
                    "alive": bool(self._alive[s]),
                    "state": st.state if st else "",
                    "message": st.message if st else "",
                    "counters": dict(st.counters) if st else {},
                    "age_s": round(now - t, 3) if t is not None else None,
                    "control": dict(self.control_state.get(s, {})),
                    "answer": dict(self.answers[s]) if s in self.answers else None,
                }
            sci = self.science
            science = None if sci is None else {
                "frame": sci.frame, "seq": self.science_seq, "strehl": sci.strehl, "strehl_long": sci.strehl_long,
                "residual_nm": getattr(sci, "residual_nm", None)}
            series = {name: s.as_dict() for name, s in self.series.items()}
            cal = self.calibration
        actor = services["actor"]
        found = _IN_LOOP.search(actor["message"])
        actor["controller"] = actor["control"].get("controller") or (found.group(1) if found else "")
        residual = science["residual_nm"] if science and science["residual_nm"] is not None else \
            services["plant"]["counters"].get("residual_nm")
        return finite({
            "loop": self.keys.loop_name, "t": round(now, 3), "services": services, "science": science,
            "residual_nm": residual, "series": series, "rejected": self.rejected,
            "calibration": None if cal is None else {"n_act": int(cal.mask.sum()), "loop_hz": cal.loop_hz,
                                                     "delay_frames": cal.delay_frames},
        })


__all__ = ["SCIENCE_SERIES", "STATUS_SERIES", "Feed", "Series", "finite"]
