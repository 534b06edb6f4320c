"""The policy link on the fake bus: the client's builder (only the newest built), its delivery and
its counters, the held version it answers; the publisher's latest queryable and its numbering after the loop's newest."""

from __future__ import annotations

import time

import numpy as np

from po4ao.common.config import BusConfig
from po4ao.common.transport import messages as m
from po4ao.common.transport.fakebus import FakeBus, FakeNetwork
from po4ao.common.transport.keys import Keys
from po4ao.common.transport.policy_link import PolicyClient, PolicyPublisher

LOOP = "unit"
ARCH = {"kind": "test", "n_act": 3}
OTHER = {"kind": "test", "n_act": 4}


def _until(cond, timeout_s: float = 10.0) -> None:
    """Return once `cond()` holds (the client's threads), failing after `timeout_s` [s]."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, "condition not met in time"
        time.sleep(0.001)  # the poll period of this deadline-bounded wait


def _tensors(version: int) -> dict:
    return {"w": np.full(3, float(version), np.float32)}


class _Runner:
    """The runner's rule: built only for its architecture; taken if newer than the newest taken."""

    def __init__(self):
        self.taken: list[int] = []
        self.built: list[int] = []

    def build_policy(self, arch, tensors):
        if arch != ARCH:
            return None
        self.built.append(int(tensors["w"][0]))
        return ("built", int(tensors["w"][0]))

    def offer_policy(self, built, version, trained_on_episode) -> bool:
        if self.taken and version <= self.taken[-1]:
            return False
        assert built == ("built", version) and trained_on_episode == 10 * version
        self.taken.append(version)
        return True


def test_the_client_offers_the_newest_first_and_counts_every_message_once():
    net = FakeNetwork()
    k = Keys(LOOP)
    with FakeBus(net, role="learner", cfg=BusConfig(loop=LOOP)) as lr, FakeBus(net, role="actor", cfg=BusConfig(loop=LOOP)) as actor:
        learner = PolicyPublisher(lr, k).start()
        learner.publish(2, ARCH, _tensors(2), trained_on_episode=20)  # what a starting actor finds at learner/policy/latest
        runner = _Runner()
        client = PolicyClient(actor, k, build=runner.build_policy)

        def held() -> int:
            (reply,) = lr.get(k.policy_held(actor.zid))
            answer = m.decode(reply, m.PolicyHeld, loop=LOOP)
            assert answer.session == actor.zid
            return answer.policy_version

        assert client.start() == 1 and client.settle() and client.waiting and held() == 0
        client.deliver(runner.offer_policy)
        assert runner.taken == [2] and held() == 2 and not client.waiting
        # between two frames: an old one, a good one, a newer one of another architecture, garbage
        pub = lr.publisher(k.policy, kind="reliable")
        for version, arch in ((1, ARCH), (4, ARCH), (3, ARCH), (5, OTHER)):
            pub.put(m.encode(m.PolicyWeights(loop=LOOP, policy_version=version, arch=arch, tensors=_tensors(version),
                                             trained_on_episode=10 * version)))
        pub.put(b"\x93\x01")
        # one frame loop's pause: the builder has built the newest it could before the loop takes it
        _until(lambda: client.counters.weights_received + client.counters.rejected_weights.total == 6)
        assert client.settle()
        client.deliver(runner.offer_policy)
        # 5 refused (architecture), 1 refused (not newer than 2), 4 built and taken; 3 superseded
        # (built or not, depending on when it came: never offered); the same counts in any order
        assert runner.taken == [2, 4] and held() == 4 and 1 not in runner.built and 5 not in runner.built
        client.deliver(runner.offer_policy)  # nothing waits: nothing happens
        c = client.counters.status()
        assert (c["weights_received"], c["weights_from_query"], c["weights_offered"], c["weights_refused"],
                c["weights_superseded"], c["rejected_weights"], c["rejected_weights_msgpack"]) == (5, 1, 2, 2, 1, 1, 1)
        assert c["weights_built"] in (2, 3)
        client.close()


def test_the_publisher_answers_latest_and_numbers_after_the_newest_version_on_the_loop():
    net = FakeNetwork()
    k = Keys(LOOP)
    with FakeBus(net, role="learner", cfg=BusConfig(loop=LOOP)) as a, FakeBus(net, role="learner", cfg=BusConfig(loop=LOOP)) as b, \
            FakeBus(net, role="actor", cfg=BusConfig(loop=LOOP)) as actor_bus:
        first = PolicyPublisher(a, k).start()
        assert a.get(k.policy_latest) == [] and first.newest_on_loop() == 0  # nothing anywhere yet
        runner = _Runner()
        client = PolicyClient(actor_bus, k, build=runner.build_policy)
        client.start()
        first.publish(6, ARCH, _tensors(6), trained_on_episode=60)
        first.publish(6, ARCH, _tensors(6), trained_on_episode=60, reannounce=True)  # a resumed version announced again: not counted
        _until(lambda: client.waiting)
        client.deliver(runner.offer_policy)
        assert client.held == 6 and first.counters.versions_published == 1
        (latest,) = actor_bus.get(k.policy_latest)
        assert m.decode(latest, m.PolicyWeights, loop=LOOP).policy_version == 6
        # another learner starting now sees 6 (the actor's, and the first learner's latest)
        second = PolicyPublisher(b, k).start()
        assert second.newest_on_loop() == 6
        # the first learner goes: the actor's held version alone still says 6
        a.close()
        assert second.newest_on_loop() == 6
        # its own latest does not count; a newer one taken by the actor does
        second.publish(9, ARCH, _tensors(9), trained_on_episode=90)
        assert second.newest_on_loop() == 6
        _until(lambda: client.waiting)
        client.deliver(runner.offer_policy)
        assert second.newest_on_loop() == 9
        client.close()


def test_a_real_time_actor_decodes_and_builds_weights_below_its_loop_thread():
    """Started from a SCHED_FIFO thread (the actor's loop), the client's callback only queues the
    payload; decoding and building run on the builder thread at the lowest FIFO priority, where the
    loop thread (priority 10 in the actor; 2 here) preempts them."""
    import os
    import threading

    import pytest

    net, k = FakeNetwork(), Keys(LOOP)
    seen: dict[str, object] = {}

    def build(arch, tensors):
        seen["policy"] = os.sched_getscheduler(0), os.sched_getparam(0).sched_priority, threading.current_thread().name
        return ("built", int(tensors["w"][0]))

    def run_as_realtime_loop() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(2))
        except (AttributeError, OSError) as exc:
            seen["skip"] = str(exc)
            return
        with FakeBus(net, role="learner", cfg=BusConfig(loop=LOOP)) as lr, \
                FakeBus(net, role="actor", cfg=BusConfig(loop=LOOP)) as actor:
            PolicyPublisher(lr, k).start()
            client = PolicyClient(actor, k, build=build)
            real_take = client._take
            client._take = lambda payload, source: (seen.setdefault("decode", (os.sched_getparam(0).sched_priority, source)),
                                                    real_take(payload, source))[1]
            client.start(query_timeout_s=0.2)
            seen["loop"] = os.sched_getparam(0).sched_priority
            lr.publisher(k.policy, kind="reliable").put(m.encode(m.PolicyWeights(
                loop=LOOP, policy_version=1, arch=ARCH, tensors=_tensors(1), trained_on_episode=10)))
            _until(lambda: client.counters.weights_built == 1)
            client.close()

    t = threading.Thread(target=run_as_realtime_loop)
    t.start()
    t.join(30)
    if "skip" in seen:
        pytest.skip(f"SCHED_FIFO not permitted here: {seen['skip']}")
    assert seen["loop"] == 2
    assert seen["decode"] == (1, "learner/policy")
    assert seen["policy"] == (os.SCHED_FIFO, 1, "policy-builder")


def test_payloads_beyond_the_builders_queue_are_decoded_on_arrival_and_counted_once():
    net, k = FakeNetwork(), Keys(LOOP)
    runner = _Runner()
    with FakeBus(net, role="learner", cfg=BusConfig(loop=LOOP)) as lr, FakeBus(net, role="actor", cfg=BusConfig(loop=LOOP)) as actor:
        PolicyPublisher(lr, k).start()
        client = PolicyClient(actor, k, build=runner.build_policy)
        n = 3 + client._raw.maxlen
        for version in range(1, n + 1):  # queued before the builder runs: as if it were held up that long
            client._queue(m.encode(m.PolicyWeights(loop=LOOP, policy_version=version, arch=ARCH,
                                                   tensors=_tensors(version), trained_on_episode=10 * version)))
        client._queue(b"\x93\x01")  # garbage in a flood: still rejected with its reason
        assert client.counters.weights_received == 4  # the 4 oldest, decoded on arrival
        client.start(query_timeout_s=0.1)
        assert client.settle()
        c = client.counters
        assert c.weights_received == n and c.rejected_weights.total == 1
        assert runner.built == [n]  # only the newest is built
        assert c.weights_superseded == n - 1  # every other one: one verdict each, none taken yet
        client.close()
