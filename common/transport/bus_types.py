"""Bus-neutral types shared by the Zenoh bus (`po4ao.common.transport.bus`) and the in-process fake
(`po4ao.common.transport.fakebus`), so that both return the same objects and services can be written
against the `BusLike` protocol.

Nothing here imports zenoh.
"""

from __future__ import annotations

import collections
import functools
import logging
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

log = logging.getLogger(__name__)

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7448"
"""Where the plant listens and the others connect when no endpoint is given."""
ROLES = ("plant", "actor", "learner", "client")
"""Who opens a bus: the plant listens by default, the others connect."""
PUBLISHER_KINDS = ("latest", "reliable", "lossy")
"""'latest': express, REAL_TIME priority, congestion DROP (obs, cmd).
'reliable': congestion BLOCK, DATA priority (replay, policy, the actor's and learner's status).
'lossy': congestion DROP, DATA_LOW priority (the plant's science and status: published from its loop
thread, which must never wait for a slow viewer's link)."""
SUBSCRIBER_KINDS = ("latest", "fifo")
"""'latest': ring buffer keeping the newest `size` samples. 'fifo': queue that never drops a sample
from a 'reliable' publisher (past `size` it grows and warns)."""
DEFAULT_SIZE = {"latest": 8, "fifo": 1024}
"""Default subscription buffer sizes [samples]."""


class BusError(RuntimeError):
    """The bus could not do what was asked (e.g. open a session: listen port taken, bad config)."""


@dataclass(frozen=True, slots=True)
class Sample:
    """One received publication."""

    payload: bytes
    """The published bytes."""
    key: str
    """The concrete key it was published on."""
    t_ns: int = field(default=0, compare=False)
    """`time.perf_counter_ns()` when the bus received it (before any queue) [ns]: a reader that
    takes it later (the plant after measuring the next frame) still times its arrival."""


# ---------------------------------------------------------------------------------------------
# Handles


class Handle:
    """Something declared on a bus; `close()` undeclares it (idempotent). Also a context manager."""

    def __init__(self, close_fn: Callable[[], Any] | None = None, *, key: str = "") -> None:
        self.key = key
        self._close_fn = close_fn
        self._closed = False
        self._on_close: list[Callable[[Handle], Any]] = []

    @property
    def closed(self) -> bool:
        """True once closed (explicitly or by closing its bus)."""
        return self._closed

    def close(self) -> None:
        """Undeclare; a no-op the second time."""
        if self._closed:
            return
        self._closed = True
        self._mark_closed()
        try:
            self._do_close()
        finally:
            for fn in self._on_close:
                try:
                    fn(self)
                except Exception:  # noqa: BLE001 - bookkeeping must not mask the close
                    log.exception("bus handle close hook failed")

    def _mark_closed(self) -> None:
        """Runs right after the closed flag is set, before the undeclare."""

    def _do_close(self) -> None:
        if self._close_fn is not None:
            self._close_fn()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.key!r}{' closed' if self._closed else ''}>"


class Publisher(Handle):
    """Publishes on one concrete key. `put(payload)`; `wait_matched(timeout_s)`; `close()` undeclares."""

    def __init__(self, key: str, kind: str, put_fn: Callable[[bytes | bytearray], None], close_fn: Callable[[], Any] | None = None,
                 matched_fn: Callable[[float], bool] | None = None):
        super().__init__(close_fn, key=key)
        self.kind = kind
        self._put = put_fn
        self._matched = matched_fn

    def wait_matched(self, timeout_s: float) -> bool:
        """Wait up to `timeout_s` [s] until at least one subscriber matches this key (Zenoh's
        matching status: the route to it exists, so a put from now on reaches it); whether one
        does. For a put that must not be lost to a route still being set up (a freshly declared
        publisher or subscriber). With several subscribers, one matching says nothing of the others."""
        if self._matched is None:
            raise NotImplementedError("this publisher cannot tell whether a subscriber matches")
        return self._matched(timeout_s)

    def put(self, payload: bytes | bytearray) -> None:
        """Publish `payload` (bytes-like). 'reliable' publishers may block while the network is congested."""
        if self._closed:
            raise RuntimeError(f"publisher on {self.key!r} is closed")
        self._put(payload)


class Subscription(Handle):
    """A subscription's receive buffer.

    kind 'latest': a ring of the newest `size` samples; when full the oldest is dropped (counted in
    `dropped`). kind 'fifo': a queue that never loses a sample from a 'reliable' (BLOCK) publisher:
    past `size` samples it keeps queueing (counted in `overflowed`, logged) rather than make the
    delivering thread wait, because on Zenoh that thread is the link's receive task and stalling it
    makes Zenoh close the link and lose what is in flight (see `po4ao.common.transport.bus`). A sample from a
    'latest' (DROP) publisher into a full fifo is dropped instead (counted in `dropped`), as Zenoh's
    congestion control would. `size` is thus the backlog a healthy reader never exceeds.

    `recv(timeout_s)` waits on a condition variable (no spinning): None = wait until a sample
    arrives or the subscription closes; returns None on timeout or when closed and empty.
    """

    def __init__(self, key: str, kind: str, size: int) -> None:
        super().__init__(key=key)
        if kind not in SUBSCRIBER_KINDS:
            raise ValueError(f"subscription kind must be one of {SUBSCRIBER_KINDS}, not {kind!r}")
        if int(size) < 1:
            raise ValueError(f"subscription size must be >= 1, got {size}")
        self.kind = kind
        self.size = int(size)
        self._q: collections.deque[Sample] = collections.deque(maxlen=self.size if kind == "latest" else None)
        self._lock = threading.Lock()
        self._not_empty = threading.Condition(self._lock)
        self.received = 0
        """Samples delivered into this buffer so far."""
        self.dropped = 0
        """Samples lost here: overwritten in the ring ('latest'), or DROP-publisher samples refused by a full 'fifo'."""
        self.overflowed = 0
        """'fifo': reliable samples queued past `size` because the reader stayed behind (none lost)."""

    # -- delivery side (bus internals) --

    def _push(self, sample: Sample, *, reliable: bool = True) -> bool:
        """Deliver one sample without ever waiting; returns False if it was dropped.

        'latest': append, dropping the oldest when full. 'fifo', full: a DROP-publisher sample
        (`reliable` False) is dropped; a reliable one is queued past `size` anyway (counted in
        `overflowed`, logged): a reliable sample is never lost.
        """
        with self._lock:
            if self._closed:
                return False
            if self.kind == "latest":
                if len(self._q) == self.size:
                    self.dropped += 1
            elif len(self._q) >= self.size:
                if not reliable:
                    self.dropped += 1
                    return False
                self.overflowed += 1
                if self.overflowed & (self.overflowed - 1) == 0:  # 1, 2, 4, 8, ...: log sparsely
                    log.warning("fifo subscription on %r is behind: %d samples queued (size %d), "
                                "%d queued past its size so far", self.key, len(self._q) + 1, self.size,
                                self.overflowed)
            self._q.append(sample)
            self.received += 1
            self._not_empty.notify()
            return True

    # -- reader side --

    def recv(self, timeout_s: float | None = None) -> Sample | None:
        """The oldest buffered sample, waiting up to `timeout_s` [s] (None: no limit) for one."""
        with self._lock:
            if not self._q:
                if self._closed:
                    return None
                if timeout_s is None:
                    while not self._q and not self._closed:
                        self._not_empty.wait()
                elif timeout_s > 0:
                    deadline = time.monotonic() + timeout_s
                    while not self._q and not self._closed:
                        remaining = deadline - time.monotonic()
                        if remaining <= 0:
                            break
                        self._not_empty.wait(remaining)
                if not self._q:
                    return None
            return self._q.popleft()

    def try_recv(self) -> Sample | None:
        """The oldest buffered sample, or None at once if there is none."""
        return self.recv(0)

    def drain(self) -> list[Sample]:
        """Every buffered sample, oldest first, without waiting."""
        with self._lock:
            out = list(self._q)
            self._q.clear()
            return out

    def latest(self) -> Sample | None:
        """The newest buffered sample, discarding the older ones; None if empty (no waiting)."""
        with self._lock:
            if not self._q:
                return None
            s = self._q[-1]
            self._q.clear()
            return s

    def __len__(self) -> int:
        return len(self._q)

    def __iter__(self):
        """Iterate over samples until the subscription is closed."""
        while True:
            s = self.recv(None)
            if s is None:
                return
            yield s

    def _mark_closed(self) -> None:
        # wake readers: they get what is left, then None
        with self._lock:
            self._not_empty.notify_all()


# ---------------------------------------------------------------------------------------------
# Key expressions (the subset of Zenoh's syntax we use: '*' = one chunk, '**' = any number of chunks)

_BAD_CHARS = re.compile(r"[#?$]")


def check_key_expr(expr: str, *, concrete: bool = False) -> str:
    """Return `expr` if it is a canonical key expression of our subset, else raise ValueError.

    Chunks are separated by '/', none empty; '*' and '**' only as whole chunks, never '**/**';
    no '#', '?' or '$' (Zenoh's `$*` sub-chunk wildcard is not supported here).
    With `concrete`, no wildcard at all (publication and token keys).
    """
    if not isinstance(expr, str) or not expr:
        raise ValueError(f"key expression must be a non-empty str, got {expr!r}")
    if _BAD_CHARS.search(expr):
        raise ValueError(f"key expression {expr!r} contains one of '#', '?', '$'")
    chunks = expr.split("/")
    if any(c == "" for c in chunks):
        raise ValueError(f"key expression {expr!r} has an empty chunk (leading, trailing or double '/')")
    for i, c in enumerate(chunks):
        if "*" in c:
            if concrete:
                raise ValueError(f"key {expr!r} must be concrete (no '*')")
            if c not in ("*", "**"):
                raise ValueError(f"key expression {expr!r}: '*' must be a whole chunk ('*' or '**')")
            if c == "**" and i + 1 < len(chunks) and chunks[i + 1] == "**":
                raise ValueError(f"key expression {expr!r} is not canonical ('**/**')")
    return expr


def intersects(a: str, b: str) -> bool:
    """True if key expressions `a` and `b` (either may hold '*' / '**') share at least one key."""
    return _intersects(tuple(a.split("/")), tuple(b.split("/")))


@functools.lru_cache(maxsize=4096)
def _intersects(a: tuple[str, ...], b: tuple[str, ...]) -> bool:
    if not a or not b:
        # one side is used up: the other must be able to match nothing, i.e. only '**' chunks left
        return all(c == "**" for c in a) and all(c == "**" for c in b)
    ha, hb = a[0], b[0]
    if ha == "**":
        # '**' matches zero chunks, or eats one chunk of b and stays
        return _intersects(a[1:], b) or _intersects(a, b[1:])
    if hb == "**":
        return _intersects(a, b[1:]) or _intersects(a[1:], b)
    if ha == "*" or hb == "*" or ha == hb:
        return _intersects(a[1:], b[1:])
    return False


def includes(expr: str, key: str) -> bool:
    """True if every key matched by `key` is matched by `expr` (for a concrete `key`: `expr` matches it)."""
    return _includes(tuple(expr.split("/")), tuple(key.split("/")))


@functools.lru_cache(maxsize=4096)
def _includes(a: tuple[str, ...], b: tuple[str, ...]) -> bool:
    if not a:
        return not b
    if a[0] == "**":
        return _includes(a[1:], b) or (bool(b) and _includes(a, b[1:]))
    if not b:
        return False
    if b[0] == "**":
        return False
    if a[0] == "*" or a[0] == b[0]:
        return _includes(a[1:], b[1:])
    return False


def check_role(role: str) -> str:
    if role not in ROLES:
        raise ValueError(f"bus role must be one of {ROLES}, not {role!r}")
    return role


def check_publisher_kind(kind: str) -> str:
    if kind not in PUBLISHER_KINDS:
        raise ValueError(f"publisher kind must be one of {PUBLISHER_KINDS}, not {kind!r}")
    return kind


# ---------------------------------------------------------------------------------------------
# The interface both buses implement


class HandleOwner:
    """What Bus and FakeBus share: every handle they declare is tracked and closed with them."""

    def close(self) -> None:
        """Close every handle declared, then the transport (each bus's own)."""
        raise NotImplementedError

    def _init_handles(self) -> None:
        self._lock = threading.Lock()
        self._handles: dict[int, Handle] = {}
        self._closed = False

    @property
    def closed(self) -> bool:
        return self._closed

    def _track(self, h: Handle) -> Handle:
        with self._lock:
            if self._closed:
                h.close()
                raise RuntimeError("bus is closed")
            self._handles[id(h)] = h
        h._on_close.append(self._untrack)
        return h

    def _untrack(self, h: Handle) -> None:
        with self._lock:
            self._handles.pop(id(h), None)

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("bus is closed")

    def _close_handles(self) -> bool:
        """Mark closed and close every handle, newest first; False when it was already closed."""
        with self._lock:
            if self._closed:
                return False
            self._closed = True
            handles = list(self._handles.values())
        for h in reversed(handles):
            try:
                h.close()
            except Exception:  # noqa: BLE001 - keep closing the rest
                log.exception("closing %r failed", h)
        return True

    def wait_alive(self, key_expr: str, *, timeout_s: float) -> bool:
        """Wait up to `timeout_s` [s] for a live token matching `key_expr`; True if one is (or becomes)
        alive. Built on the bus's own `watch_liveliness` (Bus and FakeBus alike)."""
        ev = threading.Event()

        def on_change(_key: str, alive: bool) -> None:
            if alive:
                ev.set()

        with self.watch_liveliness(key_expr, on_change):  # type: ignore[attr-defined]
            return ev.wait(timeout_s)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@runtime_checkable
class BusLike(Protocol):
    """What services need from a bus; `Bus` (Zenoh) and `FakeBus` (in-process) both provide it."""

    role: str
    loop: str

    @property
    def zid(self) -> str: ...
    def peers(self) -> set[str]: ...
    def publisher(self, key: str, *, kind: str) -> Publisher: ...
    def subscribe(self, key: str, *, kind: str, size: int | None = None) -> Subscription: ...
    def subscribe_callback(self, key: str, callback: Callable[[Sample], None]) -> Handle: ...
    def queryable(self, key: str, handler: Callable[[bytes | None], bytes | None]) -> Handle: ...
    def get(self, key: str, *, timeout_s: float = 2.0, payload: bytes | None = None) -> list[bytes]: ...
    def liveliness_token(self, key: str) -> Handle: ...
    def alive(self, key_expr: str, *, timeout_s: float = 1.0) -> set[str]: ...
    def watch_liveliness(self, key_expr: str, callback: Callable[[str, bool], None]) -> Handle: ...
    def wait_alive(self, key_expr: str, *, timeout_s: float) -> bool: ...
    def close(self) -> None: ...
    def __enter__(self): ...
    def __exit__(self, *exc) -> None: ...


def safe_call(fn: Callable[..., Any], *args: Any, what: str = "bus callback") -> Any:
    """Call a user callback; log (never raise) its exception so a bad callback cannot kill delivery."""
    try:
        return fn(*args)
    except Exception:  # noqa: BLE001
        log.exception("%s %r raised", what, getattr(fn, "__qualname__", fn))
        return None
