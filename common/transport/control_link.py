"""The control link: an operator console's requests to a service, and the service's answers.

Each service declares a queryable on `<service>/control` (`ControlServer`); a console
(`ControlClient`) sends a `ControlRequest` as the query's payload and gets a `ControlReply` back,
always, also on refusal. A service obeys a request only when its envelope `session` holds a console
token of the loop (`alive/console/<zid>`) when it arrives, the rule the plant applies to Cmd with the
actor token; otherwise it is refused with reason 'untrusted', counted, logged, and changes nothing.
As for Cmd, the session is written by the sender: this guards against mistakes (a console on another
loop, a test tool); the router's ACL is the security of a multi-machine setup (docs/operations.md).

Checks, in order: the codec (a payload that is not a valid ControlRequest of this loop: its decode
reason), trust ('untrusted'), the addressee ('service'), the action (ACTIONS of the service, else
'action'); then the service's handler validates the arguments and records the request for its
effect point (raising `ControlRefused` with 'action' or 'value' to refuse). Action 'state' changes
nothing: the server answers it without calling the handler. Every reply carries the service's
control state after the request.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

from po4ao.common.service.counting import Counters, Rejections
from po4ao.common.transport.keys import Keys, check_service
from po4ao.common.transport.messages import (  # noqa: F401 - CONTROL_REASONS re-exported: the link's public name
    CONTROL_REASONS,
    ControlReply,
    ControlRequest,
    MessageError,
    decode,
    encode,
)

from .bus_types import BusLike

log = logging.getLogger(__name__)

ACTIONS = {
    "plant": ("state", "safe_mode"),
    "actor": ("state", "controller", "gain", "leak", "warmup", "hold"),
    "learner": ("state", "pause", "resume", "checkpoint"),
}
"""The actions each service takes (docs/protocol.md, "Control")."""
EFFECTS = ("now", "next frame", "episode boundary", "after the current cycle")
"""Values of ControlReply.effective for an accepted change."""
TRUST_GRACE_S = 2.0
"""How long after `ControlClient.start` a refusal as 'untrusted' is retried: the time the loop's
services may take to see the console's new token [s]."""


class ControlRefused(Exception):
    """Raised by a service's handler to refuse a request; `reason` is one of CONTROL_REASONS."""

    def __init__(self, reason: str, message: str) -> None:
        if reason not in CONTROL_REASONS:
            raise ValueError(f"not a control reason: {reason!r} (one of {', '.join(CONTROL_REASONS)})")
        super().__init__(message)
        self.reason, self.message = reason, message


@dataclasses.dataclass
class ControlCounters(Counters):
    """What a ControlServer counts (merged into its service's Status counters)."""

    control_requests: int = 0
    """Queries received on `<service>/control`, valid or not [requests]."""
    control_accepted: int = 0
    """Requests obeyed ('state' included) [requests]."""
    rejected_control: Rejections = dataclasses.field(default_factory=lambda: Rejections("ControlRequest", log))
    """Requests refused, by reason (a decode reason or one of CONTROL_REASONS) [requests]."""


def describe(req: ControlRequest) -> str:
    """`action` with the argument it uses, as the log and the replies say it."""
    if req.action == "controller":
        return f"controller {req.controller!r}"
    if req.action in ("gain", "leak"):
        return f"{req.action} {req.value:g}"
    if req.action in ("safe_mode", "hold"):
        return f"{req.action} {'on' if req.on else 'off'}"
    return req.action


class ControlServer:
    """A service's `<service>/control` queryable: decodes, checks trust and service, calls the handler,
    counts and logs, always replies with a ControlReply.

    `handle(req)` applies the request (or records it for its effect point) and returns `effective`
    (one of EFFECTS), or (`effective`, message) to say more than the default; it raises ControlRefused
    to refuse. It runs on Zenoh's thread: it must only validate and set fields under a lock, never
    block. Any other exception is logged and refused as 'action' with its text. `state()` gives the
    reply's state (str keys; str / int / float / bool values); both run under the server's lock, one
    request at a time.
    """

    def __init__(self, bus: BusLike, keys: Keys, service: str, handle: Callable[[ControlRequest], Any],
                 state: Callable[[], dict], *, logger: logging.Logger | None = None) -> None:
        self.bus, self.keys, self.service = bus, keys, check_service(service)
        self._handle, self._state = handle, state
        self._log = logger or log
        self.counters = ControlCounters(rejected_control=Rejections("ControlRequest", self._log, first=1000, every=1000))
        self._trusted: set[str] = set()
        """Zenoh sessions holding a console token of this loop now."""
        self._lock = threading.Lock()
        self._seq = 0
        self._handles: list[Any] = []

    def start(self) -> ControlServer:
        """Watch the console tokens, then declare the queryable (trust is known before the first query)."""
        self._handles.append(self.bus.watch_liveliness(self.keys.console_any, self._on_console))
        self._handles.append(self.bus.queryable(self.keys.control(self.service), self._answer))
        return self

    def close(self) -> None:
        """Undeclare the queryable and the watch (idempotent)."""
        while self._handles:
            h = self._handles.pop()
            try:
                h.close()
            except Exception:  # noqa: BLE001 - a closed bus took it already
                self._log.debug("control handle close failed", exc_info=True)

    def status(self) -> dict[str, float]:
        """The Status counters: control_requests, control_accepted, rejected_control(_<reason>)."""
        return self.counters.status()

    @property
    def trusted(self) -> frozenset[str]:
        """The console sessions obeyed now."""
        return frozenset(self._trusted)

    # -- Zenoh's threads ---------------------------------------------------------------------------
    def _on_console(self, key: str, alive: bool) -> None:
        zid = self.keys.console_zid(key)
        if zid is None:
            self._log.warning("a console token without a session id (%s): its requests will be refused", key)
            return
        with self._lock:
            (self._trusted.add if alive else self._trusted.discard)(zid)
        self._log.info("operator console %s %s", zid, "connected" if alive else "gone")

    def _answer(self, payload: bytes | None) -> bytes:
        with self._lock:
            self.counters.control_requests += 1
            try:
                req = decode(payload if payload is not None else b"", ControlRequest, loop=self.keys.loop_name)
            except MessageError as exc:
                return self._refuse(None, exc.reason, f"not a valid ControlRequest: {exc}")
            if req.session not in self._trusted:
                return self._refuse(req, "untrusted", f"session {req.session!r} holds no console token of loop "
                                                      f"{self.keys.loop_name!r}")
            if req.service != self.service:
                return self._refuse(req, "service", f"addressed to the {req.service}, this is the {self.service}")
            if req.action not in ACTIONS[self.service]:
                return self._refuse(req, "action", f"the {self.service} has no action {req.action!r} "
                                                   f"(its actions: {', '.join(ACTIONS[self.service])})")
            if req.action == "state":
                self.counters.control_accepted += 1
                return self._reply(req, True, "", f"state of the {self.service}", "")
            try:
                out = self._handle(req)
            except ControlRefused as exc:
                return self._refuse(req, exc.reason, exc.message)
            except Exception as exc:  # noqa: BLE001 - a handler bug must not leave the console without an answer
                self._log.exception("control handler of the %s raised on %s", self.service, describe(req))
                return self._refuse(req, "action", f"{type(exc).__name__}: {exc}")
            effective, message = out if isinstance(out, tuple) else (out, "")
            message = message or f"{describe(req)}: accepted, takes effect {effective}"
            self.counters.control_accepted += 1
            self._log.info("control: console %s asked the %s for %s: accepted, effective %s (%s)",
                           req.session, self.service, describe(req), effective, message)
            return self._reply(req, True, "", message, effective)

    def _refuse(self, req: ControlRequest | None, reason: str, message: str) -> bytes:
        who = f"session {req.session!r}, {describe(req)}" if req is not None else "undecodable"
        self.counters.rejected_control.add(reason, f"{who}: {message}")
        return self._reply(req, False, reason, message, "")

    def _reply(self, req: ControlRequest | None, accepted: bool, reason: str, message: str, effective: str) -> bytes:
        try:
            state = dict(self._state())
        except Exception:  # noqa: BLE001 - the answer still goes out
            self._log.exception("control state of the %s failed", self.service)
            state = {}
        reply = ControlReply(loop=self.keys.loop_name, session=self.bus.zid, seq=self._seq, service=self.service,
                             action=req.action if req is not None else "", accepted=accepted, reason=reason,
                             message=message, effective=effective, state=state)
        self._seq += 1
        try:
            return encode(reply)
        except MessageError:
            self._log.exception("control state of the %s not encodable: answered without it", self.service)
            reply.state = {}
            return encode(reply)


class ControlClient:
    """The console's end: declares this session's console token and sends requests."""

    def __init__(self, bus: BusLike, keys: Keys) -> None:
        self.bus, self.keys = bus, keys
        self._token: Any = None
        self._started = 0.0
        self._seq = 0
        self._lock = threading.Lock()

    def start(self) -> ControlClient:
        """Declare `keys.console_token(bus.zid)`: the loop's services obey this session from now on."""
        self._token = self.bus.liveliness_token(self.keys.console_token(self.bus.zid))
        self._started = time.monotonic()
        return self

    def close(self) -> None:
        """Withdraw the console token (idempotent)."""
        if self._token is not None:
            self._token.close()
            self._token = None

    def request(self, service: str, action: str, *, controller: str = "", value: float = 0.0, on: bool = False,
                timeout_s: float = 2.0) -> ControlReply | None:
        """Send one request to `service` and return its reply; None when no service answered within
        `timeout_s` [s]. A request that cannot be sent (a service not in SERVICES, a value of the wrong
        type or not finite) gets a local refusal with the encoding's reason and `session` ''. Refused
        as 'untrusted' within TRUST_GRACE_S of `start` (the service had not seen the token yet), it
        is sent again."""
        with self._lock:
            seq = self._seq
            self._seq += 1
        req = ControlRequest(loop=self.keys.loop_name, session=self.bus.zid, seq=seq, service=service, action=action,
                             controller=controller, value=value, on=on)
        try:
            payload = encode(req)
        except MessageError as exc:
            return _local_refusal(self.keys, req, exc.reason, f"not sent: {exc}")
        deadline = time.monotonic() + timeout_s
        while True:
            reply = self._send(service, payload, max(deadline - time.monotonic(), 0.05))
            grace = self._token is not None and time.monotonic() < self._started + TRUST_GRACE_S
            if reply is None or reply.reason != "untrusted" or not grace or time.monotonic() >= deadline:
                return reply
            time.sleep(0.05)  # the service has not seen this console's token yet: ask again

    def _send(self, service: str, payload: bytes, timeout_s: float) -> ControlReply | None:
        for raw in self.bus.get(self.keys.control(service), timeout_s=timeout_s, payload=payload):
            try:
                return decode(raw, ControlReply, loop=self.keys.loop_name)
            except MessageError as exc:
                log.warning("rejected ControlReply from the %s (%s): %s", service, exc.reason, exc)
        return None


def _local_refusal(keys: Keys, req: ControlRequest, reason: str, message: str) -> ControlReply:
    """The reply of a request that never left this process."""
    return ControlReply(loop=keys.loop_name, session="", service=req.service if isinstance(req.service, str) else "",
                        action=req.action if isinstance(req.action, str) else "", accepted=False, reason=reason,
                        message=message, effective="", state={})


__all__ = ["ACTIONS", "CONTROL_REASONS", "EFFECTS", "ControlClient", "ControlCounters", "ControlRefused", "ControlServer",
           "describe"]
