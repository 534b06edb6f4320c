"""The replay link: the actor's episodes to the learner, with nothing lost for good.

Keys (docs/protocol.md), under po4ao/<loop>/:
- `actor/replay`: one `ReplayChunk` per episode, seq 0, 1, 2, ... per actor session (its `session`
  names the sequence); reliable, BLOCK, a FIFO subscriber;
- `actor/replay/resend/<zid>`: query payload the seq in ASCII digits; reply that chunk byte for
  byte as shipped if it is among the sender's last `REPLAY_KEEP`, else none;
- `actor/replay/head/<zid>`: reply `ReplayHead(shipped)`, how many chunks that session has shipped.

A reliable publisher and a FIFO subscriber lose nothing while the link holds, but Zenoh drops what
is in flight when a starved process lets its link's lease expire. The receiver notices a missing
seq when a later chunk arrives (a gap) or, for the newest ones, from the sender's head: a seq below
`shipped` still absent `TAIL_GRACE_S` after the answer is missing. It fetches every missing seq
from the resend queryable, once every `RECOVER_PERIOD_S`, for up to `RECOVER_GIVE_UP_S`.

Sending end: `ReplaySender` (the actor). Receiving end: `ReplayReceiver` (the learner), with the
sequence bookkeeping in `SeqTracker`.
"""

from __future__ import annotations

import collections
import logging
import queue
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from po4ao.common.service.affinity import background_thread
from po4ao.common.service.counting import Counters, Rejections, merged, rejections
from po4ao.common.transport.keys import Keys
from po4ao.common.transport.messages import MessageError, ReplayChunk, ReplayHead, decode, encode

from .bus_types import BusLike, Subscription

log = logging.getLogger(__name__)

REPLAY_KEEP = 32
"""Shipped chunks the sender keeps for its resend queryable: 32 PAPYRUS episodes are ~60 MiB and a
minute of loop at 500 Hz [chunks]."""
RESEND_QUERY_MAX = 20
"""Longest accepted resend query (a seq in ASCII digits) [bytes]."""
RECOVER_PERIOD_S = 1.0
"""How often the receiver asks the sender's head and asks again for every missing chunk [s]."""
RECOVER_GIVE_UP_S = 30.0
"""A missing chunk not recovered this long after it was found missing is given up [s]."""
TAIL_GRACE_S = 2.0
"""The sender's head says it shipped chunk n: if chunk n is not here this long after that answer,
it is missing (lost after the last chunk received, so no later chunk shows the gap) [s]."""
QUERY_TIMEOUT_S = 2.0
"""Longest wait for the sender's answer to one head or resend query [s]."""


# ---------------------------------------------------------------------------------------------
# Sending end


@dataclass
class SenderCounters(Counters):
    """What the sending end counts."""

    replay_chunks: int = 0
    """Chunks published (seqs 0 .. replay_chunks-1) [chunks]."""
    replay_frames: int = 0
    """Frames in them [frames]."""
    replay_unsendable: int = 0
    """Episodes not shipped: not encodable (no seq consumed, so the receiver's gaps count bus losses only) [episodes]."""
    replay_resent: int = 0
    """Chunks sent again on a resend query [chunks]."""
    replay_resend_misses: int = 0
    """Resend queries for a seq no longer (or never) kept [queries]."""
    rejected_resend: Rejections = rejections("replay resend query", log)


class ReplaySender:
    """The actor's end: `ship(chunk)` from the frame loop (a queue put); a thread of its own stamps
    the envelope (loop, session, seq), encodes (~2 MB) and publishes (a BLOCK put may wait), off the
    per-frame path; the last `keep` chunks answer resend queries; the head queryable answers how many
    were shipped."""

    def __init__(self, bus: BusLike, keys: Keys, *, keep: int = REPLAY_KEEP, logger: logging.Logger | None = None):
        self.bus, self.keys, self.keep = bus, keys, keep
        self._log = logger or log
        self.counters = SenderCounters(rejected_resend=Rejections("replay resend query", self._log))
        self._queue: queue.Queue[ReplayChunk | None] = queue.Queue()
        self._kept: collections.OrderedDict[int, bytes] = collections.OrderedDict()
        self._kept_lock = threading.Lock()
        self._seq = 0
        self._head_seq = 0
        self._thread: threading.Thread | None = None

    def start(self) -> ReplaySender:
        """Declare the publisher and both queryables, start the sender thread."""
        pub = self.bus.publisher(self.keys.replay, kind="reliable")
        self.bus.queryable(self.keys.replay_resend(self.bus.zid), self._answer_resend)
        self.bus.queryable(self.keys.replay_head(self.bus.zid), self._answer_head)
        self._thread = threading.Thread(target=self._send, args=(pub,), name="actor-replay", daemon=True)
        self._thread.start()
        return self

    def ship(self, chunk: ReplayChunk) -> None:
        """Queue an episode's chunk (its envelope is stamped here); returns at once."""
        self._queue.put(chunk)

    def close(self, timeout_s: float = 60.0) -> None:
        """Ship what is queued, then stop the thread (waits up to `timeout_s` [s])."""
        if self._thread is None:
            return
        self._queue.put(None)
        self._thread.join(timeout=timeout_s)
        if self._thread.is_alive():
            self._log.error("replay sender still busy after %.0f s: %d chunks not shipped", timeout_s, self._queue.qsize())

    def status(self) -> dict[str, float]:
        return merged(self.counters.status(), {"replay_queued": self._queue.qsize()})

    def _send(self, pub) -> None:
        background_thread()  # encoding a chunk must not hold off a real-time loop on its core
        c = self.counters
        while (chunk := self._queue.get()) is not None:
            chunk.loop, chunk.session, chunk.seq = self.keys.loop_name, self.bus.zid, self._seq
            try:
                payload = encode(chunk)
            except MessageError as exc:
                c.replay_unsendable += 1
                self._log.error("episode %s not shipped: %s", chunk.episode, exc)
                continue
            try:
                pub.put(payload)
            except Exception:  # noqa: BLE001 - a closed bus at shutdown
                self._log.exception("replay chunk of episode %s not published", chunk.episode)
                continue
            with self._kept_lock:
                self._kept[self._seq] = payload
                while len(self._kept) > self.keep:
                    self._kept.popitem(last=False)
            self._seq += 1  # after it is kept: a head that counts it can be asked for it
            c.replay_chunks += 1
            c.replay_frames += int(chunk.obs.shape[0])
            self._log.debug("episode %d shipped: %d frames from frame %d, warm-up %s, policy %d", chunk.episode,
                            chunk.obs.shape[0], chunk.first_frame, chunk.warmup, chunk.policy_version)

    def _answer_resend(self, query: bytes | None) -> bytes | None:
        """The chunk of one seq (bus thread): its bytes as shipped, or no reply when no longer kept."""
        if query is None or not 0 < len(query) <= RESEND_QUERY_MAX or not query.isdigit():
            self.counters.rejected_resend.add("query", f"not a sequence number: {bytes(query or b'')[:40]!r}")
            return None
        seq = int(query)
        with self._kept_lock:
            payload = self._kept.get(seq)
        if payload is None:
            self.counters.replay_resend_misses += 1
            self._log.warning("replay seq %d asked again but not kept (the last %d are)", seq, self.keep)
            return None
        self.counters.replay_resent += 1
        self._log.info("replay seq %d sent again on request", seq)
        return payload

    def _answer_head(self, _query: bytes | None) -> bytes:
        self._head_seq += 1
        return encode(ReplayHead(loop=self.keys.loop_name, session=self.bus.zid, seq=self._head_seq - 1,
                                 shipped=self._seq))


# ---------------------------------------------------------------------------------------------
# Receiving end


@dataclass
class SeqCounters(Counters):
    """What the sequence bookkeeping counts."""

    seq_gaps: int = 0
    """Sequence numbers found missing (between accepted chunks, or below the sender's head): lost on
    the way, or rejected here (an undecodable chunk's seq cannot be read) [chunks]."""
    seq_gap_events: int = 0
    """Times numbers were found missing [-]."""
    seq_restarts: int = 0
    """New sequences: another sender session, or seq going back [-]."""
    chunks_late: int = 0
    """Missing numbers that arrived after all, out of order [chunks]."""
    chunks_recovered: int = 0
    """Missing numbers fetched from the sender's resend queryable [chunks]."""
    chunks_abandoned: int = 0
    """Missing numbers given up: not recovered in time, or their sender went away [chunks]."""


class SeqTracker:
    """Sequence numbers of one key: gaps, restarts (a new sender, or seq going back), duplicates,
    and the missing numbers of the current sender until they are recovered, arrive late or are
    given up."""

    def __init__(self) -> None:
        self.source: str | None = None
        """The sender session whose sequence this is."""
        self.last: int | None = None
        """The newest seq accepted (or known shipped) [-]."""
        self.counts = SeqCounters()
        self.missing: dict[int, float] = {}
        """seq -> when it was found missing [monotonic s], of the current sender."""
        self._fetched: set[int] = set()

    def check(self, seq: int, source: str | None, now: float | None = None) -> tuple[str, int]:
        """(verdict, missing): verdict 'ok', 'gap' (missing > 0 chunks lost before this one),
        'late' (a missing one after all), 'restart' (a new sender, or seq back to an earlier
        value) or 'duplicate'."""
        now = time.monotonic() if now is None else now
        if self.last is None or (source is not None and source != self.source):
            fresh = self.last is None
            self._new_sequence(seq, source)
            if fresh:
                return "ok", 0  # a stream joined under way: what came before was not ours to see
            self.counts.seq_restarts += 1
            return "restart", 0
        if seq == self.last or seq in self._fetched:
            return "duplicate", 0
        if seq < self.last:
            if self.missing.pop(seq, None) is not None:
                self.counts.chunks_late += 1
                return "late", 0
            self.counts.seq_restarts += 1
            self._new_sequence(seq, source)
            return "restart", 0
        missing = self._mark_missing(seq, now)
        self.last = seq
        return ("gap", missing) if missing else ("ok", 0)

    def note_shipped(self, shipped: int, source: str | None, now: float | None = None) -> int:
        """The sender `source` has shipped seqs 0 .. shipped-1: the ones after `last` are missing
        (call it with an answer old enough for those chunks to have arrived). Returns how many."""
        if source is None or source != self.source or self.last is None or shipped - 1 <= self.last:
            return 0
        missing = self._mark_missing(shipped, time.monotonic() if now is None else now)
        self.last = shipped - 1
        return missing

    def resume(self, source: str | None, last: int, missing: Sequence[int] = ()) -> None:
        """Continue a sequence saved with a checkpoint: `last` the newest seq in its replay, `missing`
        the ones still looked for then (looked for again from now)."""
        self.source, self.last = source, last
        now = time.monotonic()
        self.missing = dict.fromkeys(missing, now)
        self._fetched.clear()

    def take_recovered(self, seq: int) -> bool:
        """A fetched chunk of seq: True if it was still missing (then it counts as recovered)."""
        if self.missing.pop(seq, None) is None:
            return False
        self._fetched.add(seq)
        self.counts.chunks_recovered += 1
        return True

    def give_up(self, older_than: float) -> list[int]:
        """Stop looking for the missing numbers found before `older_than` [monotonic s]."""
        gone = [q for q, t in self.missing.items() if t < older_than]
        for q in gone:
            del self.missing[q]
        self.counts.chunks_abandoned += len(gone)
        return gone

    def _mark_missing(self, upto: int, now: float) -> int:
        last = self.last
        assert last is not None  # a sequence is open: its callers checked
        n = upto - last - 1
        if n > 0:
            self.missing.update(dict.fromkeys(range(last + 1, upto), now))
            self.counts.seq_gaps += n
            self.counts.seq_gap_events += 1
        return max(n, 0)

    def _new_sequence(self, seq: int, source: str | None) -> None:
        self.counts.chunks_abandoned += len(self.missing)  # the old sequence's sender cannot be asked any more
        self.missing.clear()
        self._fetched.clear()
        self.source, self.last = source, seq


@dataclass
class ReceiverCounters(Counters):
    """What the receiving end counts (besides its `SeqCounters`)."""

    replay_chunks: int = 0
    """Chunks accepted: live, late or recovered [chunks]."""
    received_frames: int = 0
    """Frames in them [frames]."""
    rejected_chunks: Rejections = rejections("ReplayChunk", log)


class ReplayReceiver:
    """The learner's end: `subscribe()` early (chunks shipped meanwhile wait in the FIFO), `start(n_act)`
    once the actuator count is known; then a receive thread checks every chunk and its seq and a
    recovery thread asks the sender's head and fetches what is missing. Accepted chunks queue up
    for `take()` (`wait()` blocks until one is there)."""

    def __init__(self, bus: BusLike, keys: Keys, *, logger: logging.Logger | None = None,
                 recover_period_s: float = RECOVER_PERIOD_S, give_up_s: float = RECOVER_GIVE_UP_S,
                 tail_grace_s: float = TAIL_GRACE_S):
        self.bus, self.keys = bus, keys
        self._log = logger or log
        self.recover_period_s, self.give_up_s, self.tail_grace_s = recover_period_s, give_up_s, tail_grace_s
        self.counters = ReceiverCounters(rejected_chunks=Rejections("ReplayChunk", self._log))
        self.seq = SeqTracker()
        self.n_act: int | None = None
        self._lock = threading.Lock()
        """Held while a chunk is checked and queued, and while the queue and the position are taken together."""
        self._queue: collections.deque[ReplayChunk] = collections.deque()
        self._ready = threading.Condition()
        self._stop = threading.Event()
        self._sub: Subscription | None = None
        self._threads: list[threading.Thread] = []

    # -- the service's side ------------------------------------------------------------------------
    def subscribe(self) -> ReplayReceiver:
        self._sub = self.bus.subscribe(self.keys.replay, kind="fifo")
        return self

    def start(self, n_act: int) -> ReplayReceiver:
        """Decode with `n_act` actuators from now on; start the receive and recovery threads."""
        if self._sub is None:
            self.subscribe()
        self.n_act = n_act
        self._threads = [threading.Thread(target=self._receive, name="replay-receive", daemon=True),
                         threading.Thread(target=self._recover, name="replay-recover", daemon=True)]
        for t in self._threads:
            t.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._sub is not None:
            self._sub.close()
        for t in self._threads:
            t.join(timeout=5)

    def take(self) -> list[ReplayChunk]:
        """The chunks accepted since the last take, in arrival order."""
        with self._ready:
            chunks = list(self._queue)
            self._queue.clear()
        return chunks

    def take_with_position(self) -> tuple[list[ReplayChunk], dict[str, Any]]:
        """`take()` and the sequence position those chunks reach, together (for a checkpoint that
        saves both): {'source', 'last', 'missing'}."""
        with self._lock:
            chunks = self.take()
            return chunks, {"source": self.seq.source, "last": self.seq.last, "missing": sorted(self.seq.missing)}

    def resume(self, position: dict[str, Any] | None) -> None:
        """Continue the sequence a checkpoint saved (`take_with_position`): the chunks shipped since
        show as a gap at the next chunk, and are fetched again."""
        if isinstance(position, dict) and position.get("last") is not None:
            with self._lock:
                self.seq.resume(position.get("source"), int(position["last"]), [int(q) for q in position.get("missing", [])])

    def wait(self, timeout_s: float) -> bool:
        """Wait up to `timeout_s` [s] for an accepted chunk; True if one is queued."""
        with self._ready:
            if not self._queue:
                self._ready.wait(timeout_s)
            return bool(self._queue)

    def status(self) -> dict[str, float]:
        return merged(self.counters.status(), self.seq.counts.status(),
                      {"chunks_missing": len(self.seq.missing), "queued_chunks": len(self._queue)})

    # -- receive thread ----------------------------------------------------------------------------
    def _receive(self) -> None:
        sub, c = self._sub, self.counters
        assert sub is not None  # subscribe() came first
        while True:
            sample = sub.recv(timeout_s=0.5)
            if sample is None:
                if sub.closed or self._stop.is_set():
                    return
                continue
            try:
                chunk = decode(sample.payload, ReplayChunk, loop=self.keys.loop_name, n_act=self.n_act)
            except MessageError as exc:
                c.rejected_chunks.add(exc.reason, str(exc))
                continue
            with self._lock:  # checked and queued at once: a checkpoint sees both or neither
                verdict, missing = self.seq.check(chunk.seq, chunk.session or None)  # the sender's session names its sequence
                if verdict != "duplicate":
                    self._accept(chunk)
            if verdict == "gap":
                self._log.warning("replay: %d chunk(s) missing before seq %d (episode %d; lost on the way or rejected "
                                  "here; asking the actor again); %d missing so far",
                                  missing, chunk.seq, chunk.episode, self.seq.counts.seq_gaps)
            elif verdict == "late":
                self._log.info("replay: missing seq %d arrived late", chunk.seq)
            elif verdict == "restart":
                self._log.info("replay: new sequence from %s at seq %d (actor restarted?)", chunk.session, chunk.seq)
            elif verdict == "duplicate":
                c.rejected_chunks.add("duplicate", f"ReplayChunk seq {chunk.seq} received twice")

    def _accept(self, chunk: ReplayChunk) -> None:
        self.counters.replay_chunks += 1
        self.counters.received_frames += int(chunk.obs.shape[0])
        with self._ready:
            self._queue.append(chunk)
            self._ready.notify()

    # -- recovery thread ---------------------------------------------------------------------------
    def _recover(self) -> None:
        """Every recover_period_s: ask the sender's head; turn heads older than tail_grace_s into
        missing numbers (losses after the newest chunk); fetch each missing chunk; give up old ones."""
        heads: collections.deque[tuple[float, int, str]] = collections.deque()
        while not self._stop.wait(self.recover_period_s):
            now = time.monotonic()
            source = self.seq.source
            if source and (shipped := self._ask_head(source)) is not None:
                heads.append((now, shipped, source))
            with self._lock:
                while heads and heads[0][0] <= now - self.tail_grace_s:
                    _, shipped, source = heads.popleft()
                    if (n := self.seq.note_shipped(shipped, source, now)):
                        self._log.warning("replay: the actor shipped %d chunk(s) after seq %d that never came; asking again",
                                          n, shipped - 1 - n)
                wanted, source = sorted(self.seq.missing), self.seq.source
            for seq in wanted:
                self._fetch(seq, source)
            with self._lock:
                gone = self.seq.give_up(now - self.give_up_s)
            if gone:
                self._log.error("replay: %d chunk(s) lost for good (seq %s): not recovered in %.0f s", len(gone),
                                ", ".join(map(str, gone[:10])), self.give_up_s)

    def _ask_head(self, source: str) -> int | None:
        """How many chunks the sender `source` says it shipped (None: no answer)."""
        try:
            replies = self.bus.get(self.keys.replay_head(source), timeout_s=QUERY_TIMEOUT_S)
        except ValueError:  # a session id that cannot name a key: nothing to ask
            return None
        for payload in replies:
            try:
                head = decode(payload, ReplayHead, loop=self.keys.loop_name)
            except MessageError:
                continue  # informative only: a bad answer is no answer
            if head.session == source:
                return head.shipped
        return None

    def _fetch(self, seq: int, source: str | None) -> None:
        if source is None or self._stop.is_set():
            return
        try:
            replies = self.bus.get(self.keys.replay_resend(source), payload=str(seq).encode(), timeout_s=QUERY_TIMEOUT_S)
        except ValueError:
            return
        for payload in replies:
            try:
                chunk = decode(payload, ReplayChunk, loop=self.keys.loop_name, n_act=self.n_act)
            except MessageError as exc:
                self.counters.rejected_chunks.add(exc.reason, f"resent seq {seq}: {exc}")
                continue
            if chunk.seq != seq:
                self.counters.rejected_chunks.add("resend_seq", f"asked for seq {seq}, got {chunk.seq}")
                continue
            with self._lock:
                fresh = self.seq.take_recovered(seq)
                if fresh:
                    self._accept(chunk)
            if fresh:
                self._log.info("replay: seq %d (episode %d) recovered from the actor", seq, chunk.episode)
            return


__all__ = ["REPLAY_KEEP", "ReplayReceiver", "ReplaySender", "SeqTracker", "SenderCounters", "ReceiverCounters",
           "SeqCounters"]
