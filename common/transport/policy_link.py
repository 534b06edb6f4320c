"""The policy link: the learner's versioned weights to the actor.

Keys (docs/protocol.md), under po4ao/<loop>/:
- `learner/policy`: `PolicyWeights`, one per training cycle; reliable, BLOCK;
- `learner/policy/latest`: the learner's queryable, the newest PolicyWeights it published (no
  reply before the first); an actor asks it once at start;
- `actor/policy/held/<zid>`: the actor's queryable, `PolicyHeld`: the newest version it took.

Versions increase across learner restarts: before it publishes, a learner asks every actor's held
version and every other learner's latest, and numbers after the newest (a learner killed after
publishing a version but before checkpointing it, or started without its checkpoint, would
otherwise publish numbers the actor refuses as not newer).

Sending end: `PolicyPublisher` (the learner). Receiving end: `PolicyClient` (the actor: decodes on
the bus thread, builds the newest on its own thread, hands it over between frames).
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from po4ao.common.service.affinity import background_thread
from po4ao.common.service.counting import Counters, Rejections, rejections
from po4ao.common.transport.keys import Keys
from po4ao.common.transport.messages import MessageError, PolicyHeld, PolicyWeights, decode, encode

from .bus_types import BusLike, Publisher

log = logging.getLogger(__name__)

PENDING_WEIGHTS = 8
"""Received weights waiting for the frame loop; the oldest beyond are dropped (superseded) [-]."""
LATEST_QUERY_S = 2.0
"""Longest wait for the learners' answers to the actor's `latest` query at start [s]."""
NUMBERING_WAIT_S = 2.5
"""Longest wait, at a learner's start, for the answers of the actors and learners it sees alive [s]."""


# ---------------------------------------------------------------------------------------------
# Sending end


@dataclass
class PublisherCounters(Counters):
    """What the sending end counts."""

    versions_published: int = 0
    """Trained versions published (a resumed version announced again is not counted) [-]."""


class PolicyPublisher:
    """The learner's end: `newest_on_loop()` before the first version, then `publish(...)` after
    each training cycle; the newest publication answers `learner/policy/latest`."""

    def __init__(self, bus: BusLike, keys: Keys, *, logger: logging.Logger | None = None):
        self.bus, self.keys = bus, keys
        self._log = logger or log
        self.counters = PublisherCounters()
        self._pub: Publisher | None = None
        self._seq = 0
        self._latest: bytes | None = None
        self._latest_lock = threading.Lock()

    def start(self) -> PolicyPublisher:
        """Declare the publisher and the `latest` queryable."""
        self._pub = self.bus.publisher(self.keys.policy, kind="reliable")
        self.bus.queryable(self.keys.policy_latest, self._answer_latest)
        return self

    def newest_on_loop(self, timeout_s: float = NUMBERING_WAIT_S, stop: threading.Event | None = None) -> int:
        """The newest policy version on the loop (0: none): the actors' held versions and the other
        learners' latest. Waits up to `timeout_s` [s] for an answer from each kind of service it
        sees alive (a just-opened session may not have their queryables' routes yet)."""
        k, bus = self.keys, self.bus
        want = {"actor": bool(bus.alive(k.alive_any("actor"), timeout_s=0.5)),
                "learner": bool(bus.alive(k.alive("learner"), timeout_s=0.5))}
        newest, answered = 0, {"actor": False, "learner": False}
        deadline = time.monotonic() + timeout_s
        while True:
            if not answered["actor"]:
                for held in self._replies(k.policy_held_all, PolicyHeld):
                    newest, answered["actor"] = max(newest, held.policy_version), True
            if not answered["learner"]:
                for latest in self._replies(k.policy_latest, PolicyWeights):
                    if latest.session != bus.zid:
                        newest, answered["learner"] = max(newest, latest.policy_version), True
            waiting = [s for s in want if want[s] and not answered[s]]
            if not waiting or time.monotonic() >= deadline or (stop is not None and stop.is_set()):
                break
            time.sleep(0.1)
        if waiting:
            self._log.info("no policy version from the %s seen alive in %.1f s", " and ".join(waiting), timeout_s)
        return newest

    def publish(self, version: int, arch: dict, tensors: dict[str, Any], *, trained_on_episode: int = -1,
                reannounce: bool = False) -> None:
        """Publish `version` (`reannounce`: a resumed version announced again, not counted);
        `trained_on_episode`: the newest actor episode in the replay it was trained on (-1: none)."""
        tensors = {name: np.ascontiguousarray(np.asarray(t), dtype=np.float32) for name, t in tensors.items()}
        payload = encode(PolicyWeights(loop=self.keys.loop_name, session=self.bus.zid, seq=self._seq,
                                       policy_version=int(version), arch=arch, tensors=tensors,
                                       trained_on_episode=int(trained_on_episode)))
        if self._pub is None:
            raise RuntimeError("PolicyPublisher.publish before start()")
        self._pub.put(payload)
        self._seq += 1
        with self._latest_lock:
            self._latest = payload
        if not reannounce:
            self.counters.versions_published += 1

    def _answer_latest(self, _query: bytes | None) -> bytes | None:
        with self._latest_lock:
            return self._latest  # None: no reply before the first policy

    def _replies(self, key: str, cls: type) -> list[Any]:
        out = []
        for payload in self.bus.get(key, timeout_s=1.0):
            try:
                out.append(decode(payload, cls, loop=self.keys.loop_name))
            except MessageError as exc:
                self._log.warning("a reply on %s not read: %s", key, exc)
        return out


# ---------------------------------------------------------------------------------------------
# Receiving end


@dataclass
class ClientCounters(Counters):
    """What the receiving end counts. Every weights message received ends in exactly one of
    rejected_weights, weights_offered (taken), weights_refused, weights_superseded."""

    weights_received: int = 0
    """Decoded and verified (live or from the query) [messages]."""
    weights_from_query: int = 0
    """Of those, replies of `learner/policy/latest` at start [messages]."""
    weights_built: int = 0
    """Built by the builder thread (torch modules, packed buffers) [messages]."""
    weights_offered: int = 0
    """Taken by the runner for its next episode boundary [messages]."""
    weights_refused: int = 0
    """Not newer than the newest built or taken, of another architecture, or refused by the runner [messages]."""
    weights_superseded: int = 0
    """Never built or never offered: a newer one came first, or more than PENDING_WEIGHTS waited [messages]."""
    rejected_weights: Rejections = rejections("PolicyWeights", log, first=20, every=100)


Build = Callable[[dict, dict], Any]
"""The runner's `build_policy(arch, tensors) -> built policy, or None (another architecture)`."""
Offer = Callable[[Any, int, int], bool]
"""The runner's `offer_policy(built, version, trained_on_episode) -> taken`."""


class PolicyClient:
    """The actor's end. Weights are decoded, verified and built (`build`: the runner's torch
    modules and packed buffers) on the client's own builder thread, at the lowest real-time priority, off the
    per-frame path (the bus's callback thread only queues the payload: on a real-time actor it
    runs above the loop thread, and milliseconds of Python there would hold off the next frame); only the newest waiting version is built (older ones are
    superseded; a newer one of another architecture does not hide a good one: the next newest is
    built then). `deliver(offer)`, called by the frame loop between frames, hands the newest built
    policy to the runner, which only keeps a reference until its episode boundary. `held` is the
    newest version taken, which `actor/policy/held/<zid>` answers."""

    def __init__(self, bus: BusLike, keys: Keys, *, build: Build | None = None, logger: logging.Logger | None = None):
        self.bus, self.keys = bus, keys
        self._build = build or (lambda arch, tensors: (arch, tensors))
        self._log = logger or log
        self.counters = ClientCounters(rejected_weights=Rejections("PolicyWeights", self._log, first=20, every=100))
        self.held = 0
        """The newest policy version taken (0: none) [-]."""
        self._pending: collections.deque[PolicyWeights] = collections.deque(maxlen=PENDING_WEIGHTS)
        self._raw: collections.deque[bytes] = collections.deque(maxlen=PENDING_WEIGHTS)  # from the subscription, not decoded yet
        self._ready: tuple[PolicyWeights, Any] | None = None
        self._building = False
        self._cond = threading.Condition()
        self._closed = False
        self._builder: threading.Thread | None = None
        self._held_seq = 0

    def answer_held(self) -> PolicyClient:
        """Declare the held queryable only (an actor that takes no weights holds version 0 and says so)."""
        self.bus.queryable(self.keys.policy_held(self.bus.zid), self._answer_held)
        return self

    def start(self, query_timeout_s: float = LATEST_QUERY_S) -> int:
        """Answer the held queryable, start the builder, subscribe, ask the learners' latest once;
        returns how many weights that query brought (0: no learner, or none published: a late
        learner is not an error). `settle()` then waits for them to be built."""
        k = self.keys
        self.answer_held()
        self._builder = threading.Thread(target=self._build_loop, name="policy-builder", daemon=True)
        self._builder.start()
        self.bus.subscribe_callback(k.policy, lambda sample: self._queue(sample.payload))
        n = sum(self._take(p, "learner/policy/latest") for p in self.bus.get(k.policy_latest, timeout_s=query_timeout_s))
        self.counters.weights_from_query += n
        return n

    def settle(self, timeout_s: float = 30.0) -> bool:
        """Wait up to `timeout_s` [s] until nothing waits to be built; True if so."""
        with self._cond:
            return self._cond.wait_for(lambda: not self._raw and not self._pending and not self._building, timeout_s)

    def close(self) -> None:
        """Stop the builder thread (what it was building is dropped)."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        if self._builder is not None:
            self._builder.join(5.0)

    @property
    def waiting(self) -> bool:
        """A built policy waits for `deliver` (a cheap check for every frame)."""
        return self._ready is not None

    def deliver(self, offer: Offer) -> None:
        """Offer the newest built policy to the runner (microseconds)."""
        with self._cond:
            ready, self._ready = self._ready, None
        if ready is None:
            return
        w, built = ready
        c = self.counters
        if offer(built, w.policy_version, w.trained_on_episode):
            self.held = max(self.held, w.policy_version)
            c.weights_offered += 1
            self._log.log(logging.INFO if c.weights_offered <= 3 or c.weights_offered % 50 == 0 else logging.DEBUG,
                          "policy version %d (trained on episodes up to %d) received; it takes over at the next "
                          "episode boundary", w.policy_version, w.trained_on_episode)
        else:
            c.weights_refused += 1
            self._log.warning("policy version %d refused by the runner (not newer than %d)", w.policy_version, self.held)

    def _build_loop(self) -> None:
        background_thread()  # below the real-time loop thread on its core: the loop preempts building
        c = self.counters
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._raw or self._pending or self._closed)
                if self._closed:
                    return
                raw = list(self._raw)
                self._raw.clear()
                self._building = True
            for payload in raw:
                self._take(payload, "learner/policy")
            with self._cond:
                waiting = sorted(self._pending, key=lambda w: w.policy_version, reverse=True)
                self._pending.clear()
                held, ready = self.held, self._ready[0].policy_version if self._ready else 0
                self._building = True
            try:
                for i, w in enumerate(waiting):
                    if w.policy_version <= max(held, ready):  # this one and all older: not newer than what is in hand
                        self._not_newer(waiting[i:], held)
                        break
                    try:
                        built = self._build(w.arch, w.tensors)
                    except Exception as exc:  # noqa: BLE001 - a bad message must not end the builder
                        self._log.warning("policy version %d could not be built: %s", w.policy_version, exc)
                        built = None
                    if built is None:
                        c.weights_refused += 1
                        self._log.warning("policy version %d refused (another architecture: %s)", w.policy_version, w.arch)
                        continue
                    self._not_newer(waiting[i + 1:], held)
                    with self._cond:
                        if self._ready is not None:
                            c.weights_superseded += 1  # built, never offered: this newer one replaces it
                        self._ready = (w, built)
                        c.weights_built += 1
                    break
            finally:
                with self._cond:
                    self._building = False
                    self._cond.notify_all()

    def _not_newer(self, older: list[PolicyWeights], held: int) -> None:
        """Count weights never built: refused when not newer than the version taken, superseded
        otherwise (a newer one is built or waiting); the same counts whatever the order they came in."""
        for w in older:
            if w.policy_version <= held:
                self.counters.weights_refused += 1
                self._log.warning("policy version %d refused (not newer than %d)", w.policy_version, held)
            else:
                self.counters.weights_superseded += 1

    def _queue(self, payload: bytes) -> None:
        """The subscription's callback: queue the payload for the builder thread (microseconds); with
        PENDING_WEIGHTS already waiting, the oldest is decoded here instead (its verdict counted)."""
        with self._cond:
            oldest = self._raw.popleft() if len(self._raw) == self._raw.maxlen else None
            self._raw.append(payload)
            self._cond.notify_all()
        if oldest is not None:  # a flood: decoded here, so that each one is still judged and counted
            self._take(oldest, "learner/policy")

    def _take(self, payload: bytes, source: str) -> bool:
        try:
            w = decode(payload, PolicyWeights, loop=self.keys.loop_name)
        except MessageError as exc:
            self.counters.rejected_weights.add(exc.reason, f"from {source}: {exc}")
            return False
        with self._cond:
            self.counters.weights_received += 1
            if len(self._pending) == self._pending.maxlen:
                self.counters.weights_superseded += 1  # the oldest waiting one is dropped: newer ones came since
            self._pending.append(w)
            self._cond.notify_all()
        return True

    def _answer_held(self, _query: bytes | None) -> bytes:
        self._held_seq += 1
        return encode(PolicyHeld(loop=self.keys.loop_name, session=self.bus.zid, seq=self._held_seq - 1,
                                 policy_version=self.held))


__all__ = ["ClientCounters", "PolicyClient", "PolicyPublisher", "PublisherCounters"]
