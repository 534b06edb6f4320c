"""The bus: every Zenoh call of the project goes through here (the ONLY module that imports zenoh).

A `Bus` is one Zenoh session with the project's QoS conventions baked in:

- publisher kind ``"latest"`` (obs, cmd): express, priority REAL_TIME, congestion DROP;
  kind ``"reliable"`` (replay, policy, status, science): priority DATA, congestion BLOCK.
- subscription kind ``"latest"``: ring of the newest `size` samples (default 8);
  kind ``"fifo"``: queue (default size 1024) that never drops a 'reliable' sample.
- queryables / `get` for state (a late subscriber gets no history), liveliness tokens per service.

Receiving: Zenoh's Python channels have no receive timeout, so every subscription is a Zenoh
callback feeding a `bus_types.Subscription` (deque + condition variable). `recv(timeout_s)` then
waits on the condition, without spinning. Cost measured on a 2-vCPU Xeon, 2.3 KB ping-pong process to
process on loopback: ~225 us p50 / ~260 us p99 round trip, against ~140 / ~200 us with Zenoh's own
blocking `RingChannel.recv()` (which cannot time out): ~45 us per hop for the extra thread
hand-off (Zenoh runs Python callbacks on a Python thread of its own). `indirect=False` callbacks
(run on Zenoh's network thread) were slower (~265 us), polling `try_recv` + `sleep(100 us)` too
(~330 us). `tests/unit/test_bus.py::test_latency_printout` prints the in-process figure.

FIFO and loss: Zenoh delivers to callbacks (and to its FifoChannel's blocking push) from the link's
receive task. Measured here: a delivery that blocks longer than the lease (1 s) makes the link
expire ("expired after 1000 milliseconds"), Zenoh reconnects, and the samples in flight are lost
(250 of 2000 x 100 KB in a 3 s reader stall, with a blocking bounded queue). Holding the callback
only 50 ms per sample (to push back on the BLOCK publisher) still lost samples in a 12 s stall
(probably zenoh closing a link whose BLOCK publisher waits past
`transport/link/tx/queue/congestion_control/block/wait_before_close`, 5 s). So delivery never
waits: a 'fifo' subscription queues past its `size` (counted in `overflowed`, logged) and memory
grows while the reader stays behind; nothing is lost (2000 x 100 KB through a size-8 fifo whose
reader sleeps 12 s: all delivered, in order, link kept). A DROP ('latest') sample into a full
fifo is dropped (counted in `dropped`).

Queries and liveliness are answered from what the session knows: `get` / `alive` return at once
(empty) when no matching queryable / token has been declared to it yet, e.g. just after
connecting. Callers that need an answer retry (or `wait_alive` first).
Routes likewise: a put right after a publisher or a remote subscriber is declared may find no
route yet; `Publisher.wait_matched(timeout_s)` waits for Zenoh's matching status (a subscriber
matches the key).

Only stable zenoh-python APIs are used: no `SourceInfo` (unstable in zenoh 1.x). A sender names
itself in the message envelope (`session`, see `messages.Message`), not in Zenoh's sample metadata.

Network setup (measured with zenoh 1.x; docs/operations.md): multicast scouting off; with no endpoints given the plant
listens on `DEFAULT_ENDPOINT` and every other role connects to it; connecting peers also listen on
an ephemeral loopback port so that gossip (left on) links actor and learner directly: Zenoh peers
do not relay for each other. Connection attempts retry forever (an actor started before the plant
waits for it); the link lease is 1 s so a hung process's liveliness token goes within ~1 s.
"""

from __future__ import annotations

import atexit
import json
import logging
import socket
import threading
import time
import weakref
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh

from po4ao.common.config import BusConfig
from po4ao.common.transport.bus_types import (
    DEFAULT_ENDPOINT,
    DEFAULT_SIZE,
    BusError,
    Handle,
    HandleOwner,
    Publisher,
    Sample,
    Subscription,
    check_key_expr,
    check_publisher_kind,
    check_role,
    safe_call,
)
from po4ao.common.transport.keys import check_loop

__all__ = [
    "DEFAULT_ENDPOINT",
    "Bus",
    "BusError",
    "Handle",
    "Publisher",
    "Sample",
    "Subscription",
    "endpoint",
    "free_port",
    "zenoh_config",
]

log = logging.getLogger(__name__)

LEASE_MS = 1000
"""Link lease [ms]: a hung peer's transport (and its liveliness tokens) is dropped after this."""
CONNECT_RETRY = {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}
"""Reconnection back-off for `connect` endpoints [ms]: a peer that is not up yet is retried forever."""
SCOUTING_DELAY_MS = 100
"""Longest `zenoh.open` waits for its connect endpoints (and gossiped peers) before returning [ms].
Zenoh's default (500 ms) was often spent in full on loopback although the link was up in ~2 ms."""
MODES = ("peer", "client", "router")
"""Zenoh modes a Bus accepts ('router': zenoh's own router, for a session that serves as one)."""

_LOG_LOCK = threading.Lock()
_log_initialised = False


def _init_zenoh_log() -> None:
    """`zenoh.init_log_from_env_or("error")`, once per process (RUST_LOG still wins)."""
    global _log_initialised
    with _LOG_LOCK:
        if not _log_initialised:
            _log_initialised = True
            try:
                zenoh.init_log_from_env_or("error")
            except Exception:  # noqa: BLE001 - a logger already installed is not an error
                log.debug("zenoh log already initialised", exc_info=True)


_init_zenoh_log()


# ---------------------------------------------------------------------------------------------
# Configuration


def _get(c: zenoh.Config, key: str) -> Any:
    try:
        return json.loads(c.get_json(key))
    except Exception:  # noqa: BLE001 - unknown key in this zenoh version
        return None


def _put(c: zenoh.Config, key: str, value: Any) -> None:
    c.insert_json5(key, json.dumps(value))


def _is_loopback(ep: str) -> bool:
    """True for tcp/udp endpoints on 127.x, localhost or ::1 (a '#...' metadata suffix is ignored)."""
    addr = ep.split("#", 1)[0].split("/", 1)[-1]
    host = addr.rsplit(":", 1)[0].strip("[]")
    return host.startswith("127.") or host in ("localhost", "::1")


def zenoh_config(cfg: BusConfig, *, role: str) -> zenoh.Config:
    """The Zenoh config of a session: the one place one is built.

    Order: `cfg.zenoh_config` (a JSON5 file) if given; then the flags (`cfg.mode`, and
    `cfg.listen` / `cfg.connect` when non-empty) override it; then the project's policy fills
    what the file left unset (multicast scouting off, connect retried forever, 1 s lease, 100 ms
    scouting delay);
    `transport/unicast/lowlatency` is always forced off (it drops messages over ~48 KB).

    Endpoints when neither the flags nor the file give any: the plant in peer mode (and a
    router) listens on DEFAULT_ENDPOINT; every other role, and every client, connects to it.
    A peer whose connect endpoints are all loopback and that has no listen endpoint listens on
    ``tcp/127.0.0.1:0`` (ephemeral port) so gossip can link it directly to the other peers;
    otherwise Zenoh's default peer listener (``tcp/[::]:0``) is kept.

    Client mode: `zenoh.open` waits until a router (or peer) at a connect endpoint answers.
    """
    check_role(role)
    if cfg.mode not in MODES:
        raise ValueError(f"zenoh mode must be one of {MODES}, not {cfg.mode!r}")
    default_listen = _get(zenoh.Config(), "listen/endpoints")
    if cfg.zenoh_config:
        path = Path(cfg.zenoh_config)
        if not path.is_file():
            raise FileNotFoundError(f"zenoh config file {path} does not exist")
        c = zenoh.Config.from_file(str(path))
    else:
        c = zenoh.Config()
    file_listen = _get(c, "listen/endpoints")
    file_connect = _get(c, "connect/endpoints")
    file_has_listen = bool(file_listen) and file_listen != default_listen
    file_has_endpoints = file_has_listen or bool(file_connect)

    _put(c, "mode", cfg.mode)
    listen, connect = list(cfg.listen), list(cfg.connect)
    if not listen and not connect and not file_has_endpoints:
        if (role == "plant" and cfg.mode == "peer") or cfg.mode == "router":
            listen = [DEFAULT_ENDPOINT]
        else:
            connect = [DEFAULT_ENDPOINT]
    if connect:
        _put(c, "connect/endpoints", connect)
    if listen:
        _put(c, "listen/endpoints", listen)
    elif cfg.mode == "peer" and not file_has_listen:
        effective_connect = connect or (file_connect if isinstance(file_connect, list) else [])
        if effective_connect and all(_is_loopback(e) for e in effective_connect):
            _put(c, "listen/endpoints", ["tcp/127.0.0.1:0"])

    # policy defaults, where the file said nothing
    if _get(c, "scouting/multicast/enabled") is None:
        _put(c, "scouting/multicast/enabled", False)
    if _get(c, "scouting/gossip/enabled") is False:
        log.warning("zenoh config disables gossip: peers that only connect to the plant will not reach each other")
    if _get(c, "scouting/delay") is None:
        _put(c, "scouting/delay", SCOUTING_DELAY_MS)
    if _get(c, "connect/timeout_ms") is None:
        _put(c, "connect/timeout_ms", -1)
    if _get(c, "connect/exit_on_failure") is None:
        _put(c, "connect/exit_on_failure", False)
    if _get(c, "connect/retry") is None:
        _put(c, "connect/retry", CONNECT_RETRY)
    if _get(c, "transport/link/tx/lease") in (None, 10000):
        _put(c, "transport/link/tx/lease", LEASE_MS)
    if _get(c, "transport/unicast/lowlatency"):
        log.warning("zenoh config enables transport/unicast/lowlatency (drops messages > ~48 KB): forced off")
    _put(c, "transport/unicast/lowlatency", False)
    return c


# ---------------------------------------------------------------------------------------------
# Helpers


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free on `host` right now (the OS picks it; another process may take it later)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def endpoint(port: int, host: str = "127.0.0.1") -> str:
    """The Zenoh TCP endpoint of `host`:`port`, e.g. ``tcp/127.0.0.1:7448``."""
    return f"tcp/[{host}]:{port}" if ":" in host else f"tcp/{host}:{port}"


_BLOCK = zenoh.CongestionControl.BLOCK
_PUT = zenoh.SampleKind.PUT


def _to_sample(s: zenoh.Sample) -> Sample:
    return Sample(s.payload.to_bytes(), str(s.key_expr), time.perf_counter_ns())


def _as_bytes(payload: Any) -> bytes | bytearray:
    return payload if isinstance(payload, (bytes, bytearray)) else bytes(payload)


_OPEN_BUSES: weakref.WeakSet[Bus] = weakref.WeakSet()


@atexit.register
def _close_open_buses() -> None:
    """Close sessions left open at exit (Zenoh threads calling into a finalising interpreter hang)."""
    for bus in list(_OPEN_BUSES):
        try:
            bus.close()
        except Exception:  # noqa: BLE001
            pass


# ---------------------------------------------------------------------------------------------
# The bus


class Bus(HandleOwner):
    """One Zenoh session with the project's conventions. A context manager; `close()` undeclares
    everything it declared and closes the session.

    `role` in ROLES decides the default endpoints (see `zenoh_config`). Keys are full key
    expressions (build them with `po4ao.common.transport.keys.Keys`); publication and token keys are concrete.
    """

    def __init__(self, cfg: BusConfig, *, role: str) -> None:
        self.role = check_role(role)
        self.loop = check_loop(cfg.loop)
        self.cfg = cfg
        self._init_handles()
        zcfg = zenoh_config(cfg, role=role)
        try:
            self._session = zenoh.open(zcfg)
        except zenoh.ZError as exc:
            raise BusError(f"cannot open the zenoh session of {role} (mode {cfg.mode}, listen "
                           f"{zcfg.get_json('listen/endpoints')}, connect {zcfg.get_json('connect/endpoints')}): "
                           f"{exc}") from exc
        self._zid = str(self._session.zid())
        _OPEN_BUSES.add(self)
        log.debug("bus %s (%s) open: zid %s", role, cfg.mode, self._zid)

    # -- bookkeeping --

    @property
    def zid(self) -> str:
        """This session's Zenoh id: `str(session.zid())`, lowercase hex; what its messages' `session` holds."""
        return self._zid


    def peers(self) -> set[str]:
        """Zids of the Zenoh nodes (peers and routers) this session has a direct link to (diagnostics)."""
        self._check_open()
        info = self._session.info
        return {str(z) for z in info.peers_zid()} | {str(z) for z in info.routers_zid()}




    def close(self) -> None:
        """Undeclare everything (newest first) and close the session; idempotent."""
        if not self._close_handles():
            return
        try:
            self._session.close()
        finally:
            _OPEN_BUSES.discard(self)


    def __repr__(self) -> str:
        return f"<Bus {self.role} loop={self.loop!r} zid={self._zid}{' closed' if self._closed else ''}>"

    # -- publish / subscribe --

    def publisher(self, key: str, *, kind: str) -> Publisher:
        """A publisher on concrete `key`. kind 'latest': express, REAL_TIME, DROP (obs, cmd);
        'reliable': DATA, BLOCK (replay, policy, the actor's and learner's status); 'lossy': DATA_LOW,
        DROP (the plant's science and status, from its loop thread)."""
        self._check_open()
        check_key_expr(key, concrete=True)
        check_publisher_kind(kind)
        if kind == "latest":
            zpub = self._session.declare_publisher(
                key, express=True, priority=zenoh.Priority.REAL_TIME,
                congestion_control=zenoh.CongestionControl.DROP)
        elif kind == "lossy":
            zpub = self._session.declare_publisher(
                key, priority=zenoh.Priority.DATA_LOW, congestion_control=zenoh.CongestionControl.DROP)
        else:
            zpub = self._session.declare_publisher(
                key, priority=zenoh.Priority.DATA, congestion_control=zenoh.CongestionControl.BLOCK)
        put = zpub.put

        def put_fn(payload: bytes | bytearray) -> None:
            put(_as_bytes(payload))

        def matched_fn(timeout_s: float) -> bool:
            matched = threading.Event()
            listener = zpub.declare_matching_listener(lambda status: matched.set() if status.matching else None)
            try:  # the status after the listener exists: a match in between is not missed
                return bool(zpub.matching_status.matching) or matched.wait(timeout_s)  # type: ignore[attr-defined]
            finally:
                listener.undeclare()

        return self._track(Publisher(key, kind, put_fn, zpub.undeclare, matched_fn))  # type: ignore[return-value]

    def subscribe(self, key: str, *, kind: str, size: int | None = None) -> Subscription:
        """A buffered subscription on key expression `key` ('*', '**' allowed).

        kind 'latest': ring keeping the newest `size` samples (default 8); kind 'fifo': bounded
        queue (default 1024) that never drops a 'reliable' publisher's sample. Only PUT samples
        are delivered (deletes are ignored)."""
        self._check_open()
        check_key_expr(key)
        sub = Subscription(key, kind, DEFAULT_SIZE.get(kind, 1) if size is None else size)
        push = sub._push

        def on_sample(s: zenoh.Sample) -> None:
            if s.kind != _PUT:
                return
            push(_to_sample(s), reliable=s.congestion_control == _BLOCK)

        zsub = self._session.declare_subscriber(key, on_sample)
        sub._close_fn = zsub.undeclare
        return self._track(sub)  # type: ignore[return-value]

    def subscribe_callback(self, key: str, callback: Callable[[Sample], None]) -> Handle:
        """Call `callback(sample)` on Zenoh's callback thread for each PUT on `key`; exceptions
        are logged. The callback must not close its own handle or the bus."""
        self._check_open()
        check_key_expr(key)

        def on_sample(s: zenoh.Sample) -> None:
            if s.kind == _PUT:
                safe_call(callback, _to_sample(s), what=f"subscriber callback on {key}")

        zsub = self._session.declare_subscriber(key, on_sample)
        return self._track(Handle(zsub.undeclare, key=key))

    # -- queries --

    def queryable(self, key: str, handler: Callable[[bytes | None], bytes | None]) -> Handle:
        """Answer `get`s on `key` with `handler(query_payload)`; None means no reply. An exception
        in the handler is logged and sent as an error reply (the getter does not see it in its list)."""
        self._check_open()
        check_key_expr(key)
        concrete = "*" not in key

        def on_query(q: zenoh.Query) -> None:
            try:
                payload = q.payload.to_bytes() if q.payload is not None else None
                try:
                    out = handler(payload)
                except Exception as exc:  # noqa: BLE001
                    log.exception("queryable %s handler raised", key)
                    q.reply_err(f"{type(exc).__name__}: {exc}".encode())
                    return
                if out is not None:
                    q.reply(key if concrete else q.key_expr, _as_bytes(out))
            except Exception:  # noqa: BLE001
                log.exception("queryable %s failed to reply", key)
            finally:
                q.drop()  # finalise now so the getter's `get` returns without waiting for its timeout

        zq = self._session.declare_queryable(key, on_query)
        return self._track(Handle(zq.undeclare, key=key))

    def get(self, key: str, *, timeout_s: float = 2.0, payload: bytes | None = None) -> list[bytes]:
        """Query every matching queryable; the payloads of the ok replies, in arrival order.

        Returns as soon as every queryable has answered, or after `timeout_s` [s] ([] if none)."""
        self._check_open()
        check_key_expr(key)
        replies = self._session.get(
            key, target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE,
            timeout=float(timeout_s), payload=None if payload is None else _as_bytes(payload))
        out = []
        for reply in replies:
            ok = reply.ok
            if ok is not None:
                out.append(ok.payload.to_bytes())
        return out

    # -- liveliness --

    def liveliness_token(self, key: str) -> Handle:
        """Declare a liveliness token on concrete `key`; it vanishes on close, on exit, or when the
        process dies (killed: ~10 ms; hung: after the 1 s lease)."""
        self._check_open()
        check_key_expr(key, concrete=True)
        token = self._session.liveliness().declare_token(key)
        return self._track(Handle(token.undeclare, key=key))

    def alive(self, key_expr: str, *, timeout_s: float = 1.0) -> set[str]:
        """Keys of the live tokens matching `key_expr` (returns when the network has answered,
        at most after `timeout_s` [s])."""
        self._check_open()
        check_key_expr(key_expr)
        replies = self._session.liveliness().get(key_expr, timeout=float(timeout_s))
        return {str(r.ok.key_expr) for r in replies if r.ok is not None}

    def watch_liveliness(self, key_expr: str, callback: Callable[[str, bool], None]) -> Handle:
        """Call `callback(key, alive)` when a token matching `key_expr` appears (True) or goes
        (False); tokens already alive are reported first (history)."""
        self._check_open()
        check_key_expr(key_expr)

        def on_sample(s: zenoh.Sample) -> None:
            safe_call(callback, str(s.key_expr), s.kind == _PUT, what=f"liveliness watcher on {key_expr}")

        zsub = self._session.liveliness().declare_subscriber(key_expr, on_sample, history=True)
        return self._track(Handle(zsub.undeclare, key=key_expr))
