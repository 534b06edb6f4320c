"""An in-process bus with the interface and semantics of `po4ao.common.transport.bus.Bus`, without Zenoh.

`FakeNetwork()` is the shared in-memory broker; every `FakeBus(network, role=...)` on it sees the
others (and itself, as a Zenoh session does). So the whole loop (plant, actor, learner) runs in
one process in unit tests.

Same as `Bus`: publisher kinds ('latest' / 'reliable'), subscription kinds ('latest' ring /
'fifo' queue, same `Subscription` object), callbacks, queryables and `get` (every matching
queryable answers, ok replies only, a raising handler is logged and skipped), liveliness tokens
(several tokens on one key count once: the key appears with the first and goes with the last),
`watch_liveliness` reporting existing tokens first, key expressions with '*' (one chunk) and '**'
(any number of chunks), `zid` a random lowercase hex id like a Zenoh session's,
`Publisher.wait_matched` (true once a subscription on the network matches the key).

Different from `Bus`, on purpose:
- delivery is synchronous, in the publishing thread: when `put` returns, every matching
  subscription holds the sample and every callback has run. Deterministic, so tests need no sleeps.
  A callback that waits for the publishing thread would deadlock here (and not on Zenoh).
- nothing is ever lost to congestion; `get` and `alive` answer at once (the timeout is unused
  unless nobody answers, and then they return at once too: the fake knows there is nobody);
- no network config: `cfg.connect` / `cfg.listen` are ignored.
- `kill()` simulates a crashed process: its tokens vanish and its declarations go, like `close()`.
"""

from __future__ import annotations

import itertools
import logging
import threading
import time
import uuid
import weakref
from collections.abc import Callable
from typing import Any

from po4ao.common.config import BusConfig
from po4ao.common.transport.bus_types import (
    DEFAULT_SIZE,
    Handle,
    HandleOwner,
    Publisher,
    Sample,
    Subscription,
    check_key_expr,
    check_publisher_kind,
    check_role,
    includes,
    intersects,
    safe_call,
)
from po4ao.common.transport.keys import check_loop

__all__ = ["FakeBus", "FakeNetwork", "Handle", "Publisher", "Sample", "Subscription"]

log = logging.getLogger(__name__)


class FakeNetwork:
    """The shared in-memory broker of a set of FakeBus instances."""

    def __init__(self, clock: Any = None) -> None:
        self.clock = clock if clock is not None else time
        """The time base of the arrival stamps (`Sample.t_ns` = `clock.perf_counter_ns()`): `time`, or a
        test's simulated clock (the one it hands the service under test)."""
        self._lock = threading.RLock()
        self._subs_changed = threading.Condition(self._lock)
        self._ids = itertools.count(1)
        # id -> (key_expr, deliver(sample, reliable))
        self._subs: dict[int, tuple[str, Callable[[Sample, bool], None]]] = {}
        # id -> (key_expr, handler)
        self._queryables: dict[int, tuple[str, Callable[[bytes | None], bytes | None]]] = {}
        # key -> number of live tokens on it
        self._tokens: dict[str, int] = {}
        # id -> (key_expr, callback(key, alive))
        self._watchers: dict[int, tuple[str, Callable[[str, bool], None]]] = {}
        self._buses: weakref.WeakSet[FakeBus] = weakref.WeakSet()
        self.published = 0
        """Samples published on this network so far (all buses)."""
        self.drop: Callable[[Sample], bool] | None = None
        """A test's loss in transit: a publication it returns True for reaches no subscriber (counted
        in `dropped`; queries and liveliness are not affected)."""
        self.dropped = 0
        """Publications `drop` took [-]."""

    # -- pub/sub --

    def _add_sub(self, key_expr: str, deliver: Callable[[Sample, bool], None]) -> int:
        with self._lock:
            i = next(self._ids)
            self._subs[i] = (key_expr, deliver)
            self._subs_changed.notify_all()
            return i

    def _wait_matched(self, key: str, timeout_s: float) -> bool:
        """Whether a subscription matches concrete `key`, waiting up to `timeout_s` [s] for one."""
        with self._subs_changed:
            return self._subs_changed.wait_for(lambda: any(includes(e, key) for e, _ in self._subs.values()), timeout_s)

    def _remove_sub(self, i: int) -> None:
        with self._lock:
            self._subs.pop(i, None)

    def _publish(self, sample: Sample, reliable: bool) -> None:
        with self._lock:
            self.published += 1
            if self.drop is not None and self.drop(sample):
                self.dropped += 1
                return
            targets = [d for expr, d in self._subs.values() if includes(expr, sample.key)]
        for deliver in targets:
            deliver(sample, reliable)

    # -- queries --

    def _add_queryable(self, key_expr: str, handler: Callable[[bytes | None], bytes | None]) -> int:
        with self._lock:
            i = next(self._ids)
            self._queryables[i] = (key_expr, handler)
            return i

    def _remove_queryable(self, i: int) -> None:
        with self._lock:
            self._queryables.pop(i, None)

    def _get(self, key_expr: str, payload: bytes | None) -> list[bytes]:
        with self._lock:
            handlers = [(e, h) for e, h in self._queryables.values() if intersects(e, key_expr)]
        out = []
        for expr, handler in handlers:
            try:
                r = handler(payload)
            except Exception:  # noqa: BLE001 - on Zenoh this becomes an error reply, not in the list
                log.exception("queryable %s handler raised", expr)
                continue
            if r is not None:
                out.append(bytes(r))
        return out

    # -- liveliness --

    def _add_token(self, key: str) -> None:
        with self._lock:
            n = self._tokens.get(key, 0)
            self._tokens[key] = n + 1
            watchers = [cb for e, cb in self._watchers.values() if includes(e, key)] if n == 0 else []
        for cb in watchers:
            safe_call(cb, key, True, what="liveliness watcher")

    def _remove_token(self, key: str) -> None:
        with self._lock:
            n = self._tokens.get(key, 0)
            if n <= 1:
                self._tokens.pop(key, None)
            else:
                self._tokens[key] = n - 1
            watchers = [cb for e, cb in self._watchers.values() if includes(e, key)] if n == 1 else []
        for cb in watchers:
            safe_call(cb, key, False, what="liveliness watcher")

    def _alive(self, key_expr: str) -> set[str]:
        with self._lock:
            return {k for k in self._tokens if includes(key_expr, k)}

    def _add_watcher(self, key_expr: str, callback: Callable[[str, bool], None]) -> int:
        with self._lock:
            i = next(self._ids)
            self._watchers[i] = (key_expr, callback)
            existing = sorted(k for k in self._tokens if includes(key_expr, k))
        for k in existing:  # history, like Zenoh's liveliness subscriber with history=True
            safe_call(callback, k, True, what="liveliness watcher")
        return i

    def _remove_watcher(self, i: int) -> None:
        with self._lock:
            self._watchers.pop(i, None)


class FakeBus(HandleOwner):
    """`Bus` in one process: same methods, same return types (see the module docstring)."""

    def __init__(self, network: FakeNetwork, *, role: str, cfg: BusConfig | None = None) -> None:
        self.role = check_role(role)
        self.cfg = cfg if cfg is not None else BusConfig()
        self.loop = check_loop(self.cfg.loop)
        self.network = network
        self._zid = uuid.uuid4().hex
        self._init_handles()
        network._buses.add(self)

    @property
    def zid(self) -> str:
        """This bus's id (lowercase hex, like `Bus.zid`): what its services stamp in `session`."""
        return self._zid


    def peers(self) -> set[str]:
        """Zids of the other open buses on the network (everyone is linked to everyone here)."""
        self._check_open()
        return {b.zid for b in list(self.network._buses) if b is not self and not b.closed}




    def close(self) -> None:
        """Undeclare everything (newest first); idempotent. Tokens vanish for the watchers."""
        self._close_handles()

    kill = close
    """A crashed process: for the others it is the same as a close."""


    def __repr__(self) -> str:
        return f"<FakeBus {self.role} loop={self.loop!r} zid={self._zid}{' closed' if self._closed else ''}>"

    # -- publish / subscribe --

    def publisher(self, key: str, *, kind: str) -> Publisher:
        """A publisher on concrete `key` ('latest' or 'reliable')."""
        self._check_open()
        check_key_expr(key, concrete=True)
        check_publisher_kind(kind)
        reliable = kind == "reliable"
        net = self.network

        def put(payload: bytes | bytearray) -> None:
            net._publish(Sample(bytes(payload), key, net.clock.perf_counter_ns()), reliable)

        return self._track(Publisher(key, kind, put, matched_fn=lambda timeout_s: net._wait_matched(key, timeout_s)))  # type: ignore[return-value]

    def subscribe(self, key: str, *, kind: str, size: int | None = None) -> Subscription:
        """A buffered subscription ('latest' ring of `size`=8, or 'fifo' of `size`=1024)."""
        self._check_open()
        check_key_expr(key)
        sub = Subscription(key, kind, DEFAULT_SIZE.get(kind, 1) if size is None else size)
        push = sub._push
        def deliver(s: Sample, reliable: bool) -> None:
            push(s, reliable=reliable)

        i = self.network._add_sub(key, deliver)
        sub._close_fn = lambda: self.network._remove_sub(i)
        return self._track(sub)  # type: ignore[return-value]

    def subscribe_callback(self, key: str, callback: Callable[[Sample], None]) -> Handle:
        """Call `callback(sample)` (in the publishing thread) for each publication on `key`."""
        self._check_open()
        check_key_expr(key)
        what = f"subscriber callback on {key}"
        i = self.network._add_sub(key, lambda s, _reliable: safe_call(callback, s, what=what))
        return self._track(Handle(lambda: self.network._remove_sub(i), key=key))

    # -- queries --

    def queryable(self, key: str, handler: Callable[[bytes | None], bytes | None]) -> Handle:
        """Answer `get`s on `key` with `handler(query_payload)`; None means no reply."""
        self._check_open()
        check_key_expr(key)
        i = self.network._add_queryable(key, handler)
        return self._track(Handle(lambda: self.network._remove_queryable(i), key=key))

    def get(self, key: str, *, timeout_s: float = 2.0, payload: bytes | None = None) -> list[bytes]:
        """The non-None answers of every queryable intersecting `key` (at once; `timeout_s` unused)."""
        self._check_open()
        check_key_expr(key)
        return self.network._get(key, None if payload is None else bytes(payload))

    # -- liveliness --

    def liveliness_token(self, key: str) -> Handle:
        """A liveliness token on concrete `key`, gone on close."""
        self._check_open()
        check_key_expr(key, concrete=True)
        self.network._add_token(key)
        return self._track(Handle(lambda: self.network._remove_token(key), key=key))

    def alive(self, key_expr: str, *, timeout_s: float = 1.0) -> set[str]:
        """Keys of the live tokens matching `key_expr` (at once)."""
        self._check_open()
        check_key_expr(key_expr)
        return self.network._alive(key_expr)

    def watch_liveliness(self, key_expr: str, callback: Callable[[str, bool], None]) -> Handle:
        """`callback(key, alive)` on appear / disappear; existing tokens are reported first."""
        self._check_open()
        check_key_expr(key_expr)
        i = self.network._add_watcher(key_expr, callback)
        return self._track(Handle(lambda: self.network._remove_watcher(i), key=key_expr))
