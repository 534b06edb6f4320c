"""The replay link on the fake bus: the sender's thread, resend cache and head; the receiver's
sequence tracking and its recovery of chunks lost on the way, between chunks and after the newest."""

from __future__ import annotations

import time

import numpy as np

from po4ao.common.config import BusConfig
from po4ao.common.transport import messages as m
from po4ao.common.transport.fakebus import FakeBus, FakeNetwork
from po4ao.common.transport.keys import Keys
from po4ao.common.transport.replay_link import ReplayReceiver, ReplaySender, SeqTracker

LOOP = "unit"
N_ACT = 7


def _until(cond, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, "condition not met in time"
        time.sleep(0.001)  # the poll period of this deadline-bounded wait


def _episode(episode: int, frames: int = 10, fill: float = 0.0) -> m.ReplayChunk:
    """A runner's record: the envelope left for the sender."""
    return m.ReplayChunk(loop="", episode=episode, first_frame=frames * episode, obs=np.full((frames, N_ACT), fill, np.float32),
                         actions=np.zeros((frames, N_ACT), np.float32),
                         frames=np.arange(frames * episode, frames * (episode + 1), dtype=np.int64),
                         flags=np.full(frames, m.FLAG_INTEGRATOR, np.uint8), warmup=True, policy_version=0)


def test_seq_tracker_gaps_restarts_duplicates():
    t = SeqTracker()
    assert t.check(5, "a") == ("ok", 0)  # joined under way
    assert t.check(6, "a") == ("ok", 0)
    assert t.check(9, "a") == ("gap", 2)
    assert t.check(9, "a") == ("duplicate", 0)
    assert t.check(0, "b") == ("restart", 0)  # another publisher: a new sequence
    assert t.check(1, "b") == ("ok", 0)
    assert t.check(0, "b") == ("restart", 0)  # seq went back: the actor restarted
    c = t.counts
    assert (c.seq_gaps, c.seq_gap_events, c.seq_restarts) == (2, 1, 2)


def test_seq_tracker_follows_missing_numbers_until_recovered_late_or_given_up():
    t = SeqTracker()
    c = t.counts
    t.check(0, "a", now=0.0)
    assert t.check(3, "a", now=1.0) == ("gap", 2) and t.missing == {1: 1.0, 2: 1.0}
    assert t.check(2, "a", now=1.5) == ("late", 0)  # out of order after all: not a restart
    assert t.take_recovered(1) and not t.take_recovered(1)  # fetched once; a second copy is not new
    assert t.check(1, "a") == ("duplicate", 0)  # the live copy of a recovered chunk
    assert t.missing == {} and (c.chunks_recovered, c.chunks_late, c.seq_gaps) == (1, 1, 2)
    # the sender's head says it shipped seqs 0..6: 4, 5, 6 never came (a loss after the newest chunk)
    assert t.note_shipped(7, "b", now=2.0) == 0  # another sender's head says nothing of this one
    assert t.note_shipped(4, "a", now=2.0) == 0  # nothing after 3 yet
    assert t.note_shipped(7, "a", now=2.0) == 3 and sorted(t.missing) == [4, 5, 6] and t.last == 6
    assert t.check(5, "a") == ("late", 0)
    assert t.give_up(older_than=1.0) == [] and sorted(t.give_up(older_than=3.0)) == [4, 6]
    assert t.check(7, "a") == ("ok", 0) and (c.chunks_abandoned, c.seq_gaps, c.seq_gap_events) == (2, 5, 2)
    t.check(10, "a", now=4.0)  # 8, 9 missing, then the sender restarts: they cannot be asked for
    assert t.check(0, "c") == ("restart", 0) and t.missing == {} and c.chunks_abandoned == 4
    # a learner resumed from a checkpoint continues the sequence it saved: what came since is a gap
    r = SeqTracker()
    r.resume("c", 3, [1])
    assert r.check(7, "c") == ("gap", 3) and sorted(r.missing) == [1, 4, 5, 6]


def test_sender_stamps_the_envelope_keeps_the_last_chunks_and_answers_its_head():
    net = FakeNetwork()
    k = Keys(LOOP)
    with FakeBus(net, role="actor", cfg=BusConfig(loop=LOOP)) as actor, FakeBus(net, role="learner", cfg=BusConfig(loop=LOOP)) as lr:
        live = lr.subscribe(k.replay, kind="fifo")
        sender = ReplaySender(actor, k, keep=3).start()

        def head() -> m.ReplayHead:
            (reply,) = lr.get(k.replay_head(actor.zid))
            return m.decode(reply, m.ReplayHead, loop=LOOP)

        assert head().shipped == 0 and head().session == actor.zid
        for e in range(5):
            sender.ship(_episode(e, fill=e))
        unsendable = _episode(5)
        unsendable.obs = np.full((10, N_ACT), np.nan, np.float32)
        sender.ship(unsendable)  # not encodable: not shipped, and no seq consumed
        sender.ship(_episode(6, fill=6))
        sender.close()
        chunks = [m.decode(s.payload, m.ReplayChunk, loop=LOOP, n_act=N_ACT) for s in live.drain()]
        assert [(ch.seq, ch.episode) for ch in chunks] == [(0, 0), (1, 1), (2, 2), (3, 3), (4, 4), (5, 6)]
        assert {ch.session for ch in chunks} == {actor.zid} and head().shipped == 6
        resend = k.replay_resend(actor.zid)
        again = [m.decode(p, m.ReplayChunk, loop=LOOP, n_act=N_ACT) for p in lr.get(resend, payload=b"3")]
        assert [(ch.seq, ch.episode) for ch in again] == [(3, 3)] and np.array_equal(again[0].obs, chunks[3].obs)
        assert lr.get(resend, payload=b"2") == []  # no longer kept (the last 3 are)
        assert lr.get(resend, payload=b"-1; drop") == [] and lr.get(resend) == []
        s = sender.status()
        assert (s["replay_chunks"], s["replay_frames"], s["replay_unsendable"], s["replay_queued"]) == (6, 60, 1, 0)
        assert (s["replay_resent"], s["replay_resend_misses"], s["rejected_resend"], s["rejected_resend_query"]) == (1, 1, 2, 2)


def test_receiver_recovers_a_gap_and_a_trailing_loss_from_the_senders_queryables_and_gives_up_on_the_unkept():
    """A fake sender: seq 2 never arrives (a gap), seq 4 neither, and it was the newest (only the
    head shows it): both are fetched from the resend queryable; seq 5, never kept, is given up."""
    net = FakeNetwork()
    k = Keys(LOOP)
    actor = FakeBus(net, role="actor", cfg=BusConfig(loop=LOOP))
    replay_pub = actor.publisher(k.replay, kind="reliable")

    def chunk(seq: int) -> bytes:
        return m.encode(m.ReplayChunk(loop=LOOP, session=actor.zid, seq=seq, episode=seq, first_frame=10 * seq,
                                      obs=np.full((10, N_ACT), seq, np.float32), actions=np.zeros((10, N_ACT), np.float32),
                                      frames=np.arange(10 * seq, 10 * seq + 10), flags=np.zeros(10, np.uint8),
                                      warmup=True, policy_version=0))

    asked: list[bytes] = []
    actor.queryable(k.replay_resend(actor.zid), lambda q: (asked.append(q), chunk(int(q)) if int(q) in (2, 4) else None)[1])
    actor.queryable(k.replay_head(actor.zid), lambda _q: m.encode(m.ReplayHead(loop=LOOP, session=actor.zid, shipped=6)))
    with FakeBus(net, role="learner", cfg=BusConfig(loop=LOOP)) as bus:
        rx = ReplayReceiver(bus, k, recover_period_s=0.02, tail_grace_s=0.05, give_up_s=60.0).subscribe()
        for seq in (0, 1):  # shipped before the receiver knows n_act: they wait in the FIFO
            replay_pub.put(chunk(seq))
        rx.start(N_ACT)
        replay_pub.put(chunk(3))
        seq = rx.seq
        _until(lambda: seq.counts.chunks_recovered == 2 and seq.missing.keys() == {5})
        replay_pub.put(chunk(4))  # the live copy of a recovered chunk, late: a duplicate
        _until(lambda: rx.counters.rejected_chunks.by_reason["duplicate"] == 1)
        rx.give_up_s = 0.0  # as if asked for in vain that long
        _until(lambda: seq.counts.chunks_abandoned == 1)
        got = rx.take()
        assert sorted(c.seq for c in got) == [0, 1, 2, 3, 4] and rx.take() == []
        chunks, position = rx.take_with_position()
        assert chunks == [] and position == {"source": actor.zid, "last": 5, "missing": []}
        rx.close()
    s = rx.status()
    assert (s["replay_chunks"], s["received_frames"], s["seq_gaps"], s["chunks_recovered"], s["chunks_abandoned"],
            s["chunks_missing"], s["queued_chunks"]) == (5, 50, 3, 2, 1, 0, 0)
    assert {b"2", b"4", b"5"} <= set(asked)
    actor.close()


def test_a_receiver_resumed_from_a_checkpoint_fetches_what_was_shipped_since_from_a_real_sender():
    net = FakeNetwork()
    k = Keys(LOOP)
    with FakeBus(net, role="actor", cfg=BusConfig(loop=LOOP)) as actor, FakeBus(net, role="learner", cfg=BusConfig(loop=LOOP)) as lr:
        sender = ReplaySender(actor, k).start()
        for e in range(4):  # shipped while no learner listened
            sender.ship(_episode(e))
        _until(lambda: sender.counters.replay_chunks == 4)
        rx = ReplayReceiver(lr, k, recover_period_s=0.02, tail_grace_s=0.05)
        rx.resume({"source": actor.zid, "last": 0, "missing": []})  # the checkpoint had seq 0
        rx.start(N_ACT)
        _until(lambda: rx.counters.replay_chunks == 3)  # 1, 2, 3: found from the head, fetched again
        assert sorted(c.seq for c in rx.take()) == [1, 2, 3] and sender.counters.replay_resent == 3
        sender.ship(_episode(4))
        _until(lambda: rx.counters.replay_chunks == 4)
        rx.close()
        sender.close()
    assert rx.seq.counts.seq_gaps == 3 and rx.seq.counts.seq_restarts == 0
