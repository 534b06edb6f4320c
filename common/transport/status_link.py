"""The status link: each service's `Status` about once a second, from its own thread.

Status is for people and monitors (the supervisor's progress bar, the console, the tests): no
service reads another's Status to run its protocol.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

from po4ao.common.service.affinity import background_thread
from po4ao.common.transport.keys import Keys
from po4ao.common.transport.messages import MessageError, Status, decode, encode

from .bus_types import BusLike

log = logging.getLogger(__name__)


class StatusPublisher:
    """Publishes `Status` on `<service>/status` every `period_s` from its own thread (so a slow
    training cycle or the per-frame loop never delays it, nor does it delay them).

    `snapshot()` -> (state, counters, message) is called on that thread: keep it cheap and
    tolerant of values being updated concurrently (plain ints and floats are).
    """

    def __init__(self, bus: BusLike, keys: Keys, service: str, snapshot: Callable[[], tuple[str, dict, str]],
                 period_s: float = 1.0):
        self.keys, self.service, self.snapshot, self.period_s = keys, service, snapshot, period_s
        self._session = bus.zid
        self._pub = bus.publisher(keys.status(service), kind="reliable")
        self._seq = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"{service}-status", daemon=True)

    def start(self) -> StatusPublisher:
        self._thread.start()
        return self

    def publish(self) -> None:
        """Publish one status now (thread-safe)."""
        state, counters, message = self.snapshot()
        with self._lock:
            msg = Status(loop=self.keys.loop_name, session=self._session, seq=self._seq, service=self.service, state=state,
                         counters=counters, message=message)
            try:
                self._pub.put(encode(msg))
            except MessageError:
                log.exception("status of %s not encodable", self.service)
                return
            self._seq += 1

    def _run(self) -> None:
        background_thread()  # a status must not hold off a real-time loop on its core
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


def wait_status(bus: BusLike, keys: Keys, service: str, pred: Callable[[Status], bool], timeout_s: float) -> Status | None:
    """The first `Status` of `service` received from now on for which `pred` holds, waiting at most
    `timeout_s` [s]; None if none did (undecodable ones are skipped). For monitors and tests: a
    wait on a state the services report (a counter reached, safe mode entered), never a fixed sleep."""
    deadline = time.monotonic() + timeout_s
    with bus.subscribe(keys.status(service), kind="latest", size=16) as sub:
        while (left := deadline - time.monotonic()) > 0:
            sample = sub.recv(timeout_s=left)
            if sample is None:
                continue
            try:
                st = decode(sample.payload, Status, loop=keys.loop_name)
            except MessageError:
                continue
            if pred(st):
                return st
    return None
