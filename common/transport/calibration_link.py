"""The calibration link: the plant serves its `Calibration` on `plant/calibration`; the actor and the
learner fetch it (retried until a valid reply comes) before anything else."""

from __future__ import annotations

import logging
import threading
import time

from po4ao.common.transport.keys import Keys
from po4ao.common.transport.messages import Calibration, MessageError, decode

from .bus_types import BusLike

log = logging.getLogger(__name__)


def fetch_calibration(bus: BusLike, keys: Keys, *, timeout_s: float, stop: threading.Event | None = None,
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
                return decode(payload, Calibration, loop=keys.loop_name)
            except MessageError as exc:
                lg.warning("rejected Calibration reply (%s): %s", exc.reason, exc)
        now = time.monotonic()
        if now >= deadline:
            lg.error("no valid calibration from %s within %.0f s: is the plant running on loop %r?",
                     keys.calibration, timeout_s, keys.loop_name)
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
