"""The in-process bus (po4ao.common.transport.fakebus): the same semantics as the Zenoh bus, no Zenoh."""

from __future__ import annotations

import argparse
import struct
import threading
import time

import pytest

from po4ao.common.config import BusConfig
from po4ao.common.service.cli import add_bus_args, bus_config_from_args
from po4ao.common.transport.bus_types import (
    BusLike,
    Sample,
    check_key_expr,
    includes,
    intersects,
)
from po4ao.common.transport.fakebus import FakeBus, FakeNetwork


@pytest.fixture
def net():
    network = FakeNetwork()
    plant = FakeBus(network, role="plant")
    actor = FakeBus(network, role="actor")
    yield plant, actor
    actor.close()
    plant.close()


def seq(i: int) -> bytes:
    return struct.pack("<q", i)


def unseq(s: Sample) -> int:
    return struct.unpack("<q", s.payload[:8])[0]


def until_blocked(sub, timeout_s: float = 10.0) -> None:
    """Return once a reader waits in `sub.recv` (CPython's Condition lists its waiters)."""
    deadline = time.monotonic() + timeout_s
    while not sub._not_empty._waiters:
        assert time.monotonic() < deadline, "the reader never blocked"
        time.sleep(0.001)  # the poll period of this deadline-bounded wait


# ---------------------------------------------------------------------------------------------
# Key expressions


MATCH_CASES = [
    # (expr, key, matches)
    ("po4ao/a/plant/obs", "po4ao/a/plant/obs", True),
    ("po4ao/a/plant/obs", "po4ao/a/plant/cmd", False),
    ("po4ao/a/*/obs", "po4ao/a/plant/obs", True),
    ("po4ao/a/*", "po4ao/a/plant/obs", False),  # '*' is exactly one chunk
    ("po4ao/a/*", "po4ao/a", False),
    ("po4ao/a/**", "po4ao/a/plant/obs", True),
    ("po4ao/a/**", "po4ao/a", True),  # '**' may match zero chunks
    ("po4ao/**/obs", "po4ao/obs", True),
    ("po4ao/**/obs", "po4ao/a/b/c/obs", True),
    ("po4ao/**/obs", "po4ao/a/b/c/cmd", False),
    ("**", "po4ao/a/plant/obs", True),
    ("po4ao/a/**", "po4ao/ab/plant/obs", False),  # chunk-wise, not a string prefix
    ("po4ao/papyrus/**", "po4ao/papyrus-test/x", False),
    ("*/a/**/x", "p/a/x", True),
    ("*/a/**/x", "p/a/b/c/x", True),
    ("*/a/**/x", "a/x", False),
]


@pytest.mark.parametrize("expr, key, matches", MATCH_CASES)
def test_key_matching(expr, key, matches):
    assert includes(expr, key) is matches
    assert intersects(expr, key) is matches
    assert intersects(key, expr) is matches


EXPR_PAIRS = [
    ("a/*", "*/b", True),
    ("a/**", "**/b", True),
    ("a/*/c", "a/**", True),
    ("a/*/c", "a/b/d", False),
    ("a/**/c", "a/*", True),  # "**" = zero chunks: a/c
    ("a/**/c", "b/*", False),
    ("a/**/c", "a/*/*", True),
    ("**", "a/*/b", True),
    ("a/*", "a/*/*", False),
    ("a/**", "b/**", False),
]


@pytest.mark.parametrize("a, b, expected", EXPR_PAIRS)
def test_wildcard_intersection(a, b, expected):
    assert intersects(a, b) is expected
    assert intersects(b, a) is expected


def test_matcher_agrees_with_zenoh():
    zenoh = pytest.importorskip("zenoh")
    for expr, key, _ in MATCH_CASES:
        assert includes(expr, key) == zenoh.KeyExpr(expr).includes(zenoh.KeyExpr(key)), (expr, key)
        assert intersects(expr, key) == zenoh.KeyExpr(expr).intersects(zenoh.KeyExpr(key)), (expr, key)
    for a, b, _ in EXPR_PAIRS:
        assert intersects(a, b) == zenoh.KeyExpr(a).intersects(zenoh.KeyExpr(b)), (a, b)
        assert includes(a, b) == zenoh.KeyExpr(a).includes(zenoh.KeyExpr(b)), (a, b)


@pytest.mark.parametrize("bad", ["", "/a", "a/", "a//b", "a/b*", "a/**/**", "a/$*", "a#b", "a?b"])
def test_bad_key_expressions(bad):
    with pytest.raises(ValueError):
        check_key_expr(bad)


def test_concrete_keys():
    assert check_key_expr("po4ao/a/b", concrete=True) == "po4ao/a/b"
    with pytest.raises(ValueError):
        check_key_expr("po4ao/*/b", concrete=True)


# ---------------------------------------------------------------------------------------------
# Publish / subscribe


def test_latest_delivers_and_ring_keeps_newest(net):
    plant, actor = net
    assert isinstance(plant, BusLike)
    sub = actor.subscribe("po4ao/a/plant/obs", kind="latest", size=4)
    pub = plant.publisher("po4ao/a/plant/obs", kind="latest")
    pub.put(b"first")
    assert sub.recv(0) == Sample(b"first", "po4ao/a/plant/obs")
    for i in range(50):
        pub.put(seq(i))
    assert [unseq(s) for s in sub.drain()] == [46, 47, 48, 49]
    assert sub.dropped == 46 and sub.received == 51
    assert sub.try_recv() is None
    assert sub.recv(0.01) is None
    default = actor.subscribe("po4ao/a/x", kind="latest")
    assert default.size == 8


def test_fifo_delivers_all_in_order_and_never_loses_reliable_samples(net):
    plant, actor = net
    sub = actor.subscribe("po4ao/a/actor/replay", kind="fifo", size=16)
    assert actor.subscribe("po4ao/a/y", kind="fifo").size == 1024
    pub = plant.publisher("po4ao/a/actor/replay", kind="reliable")
    for i in range(100):  # nobody reads: past its size the fifo grows, it drops nothing
        pub.put(seq(i) + b"\0" * 1000)
    assert sub.overflowed == 84 and sub.dropped == 0
    assert [unseq(s) for s in iter(sub.try_recv, None)] == list(range(100))


def test_fifo_drops_samples_of_a_latest_publisher_when_full(net):
    plant, actor = net
    sub = actor.subscribe("po4ao/a/k", kind="fifo", size=3)
    pub = plant.publisher("po4ao/a/k", kind="latest")
    for i in range(10):
        pub.put(seq(i))
    assert [unseq(s) for s in sub.drain()] == [0, 1, 2]
    assert sub.dropped == 7


def test_fifo_with_a_concurrent_reader(net):
    plant, actor = net
    sub = actor.subscribe("po4ao/a/actor/replay", kind="fifo", size=8)
    pub = plant.publisher("po4ao/a/actor/replay", kind="reliable")
    n = 2000
    got = []

    def read():
        for _ in range(n):
            s = sub.recv(10.0)
            if s is None:
                return
            got.append(unseq(s))

    t = threading.Thread(target=read)
    t.start()
    for i in range(n):
        pub.put(seq(i))
    t.join(10.0)
    assert got == list(range(n))


def test_recv_wakes_on_put_and_on_close(net):
    plant, actor = net
    sub = actor.subscribe("po4ao/a/k", kind="latest")
    pub = plant.publisher("po4ao/a/k", kind="latest")
    got = []
    t = threading.Thread(target=lambda: got.append(sub.recv(10.0)))
    t.start()
    until_blocked(sub)
    pub.put(b"wake")
    t.join(10.0)
    assert got[0].payload == b"wake"
    t = threading.Thread(target=lambda: got.append(sub.recv(None)))
    t.start()
    until_blocked(sub)
    sub.close()
    t.join(10.0)
    assert got[1] is None and not t.is_alive()
    pub.put(b"after close")  # a closed subscription receives nothing
    assert sub.try_recv() is None


def test_wait_matched_waits_for_a_matching_subscription(net):
    plant, actor = net
    pub = plant.publisher("po4ao/a/plant/obs", kind="latest")
    assert not pub.wait_matched(0.0)
    actor.subscribe("po4ao/b/**", kind="latest")  # another loop: no match
    assert not pub.wait_matched(0.01)
    t = threading.Thread(target=lambda: actor.subscribe("po4ao/a/*/obs", kind="latest"))
    t.start()  # declared from another thread while the publisher waits
    assert pub.wait_matched(10.0)
    t.join()


def test_wildcard_subscriptions_and_loop_isolation(net):
    plant, actor = net
    a_all = actor.subscribe("po4ao/loopA/**", kind="fifo")
    a_status = actor.subscribe("po4ao/loopA/*/status", kind="fifo")
    for key in ("po4ao/loopA/plant/obs", "po4ao/loopB/plant/obs", "po4ao/loopA/actor/status",
                "po4ao/loopAB/plant/obs", "po4ao/loopA/learner/policy/latest"):
        plant.publisher(key, kind="reliable").put(key.encode())
    assert [s.key for s in a_all.drain()] == ["po4ao/loopA/plant/obs", "po4ao/loopA/actor/status",
                                              "po4ao/loopA/learner/policy/latest"]
    assert [s.key for s in a_status.drain()] == ["po4ao/loopA/actor/status"]


def test_a_bus_hears_itself_and_callbacks(net):
    plant, actor = net
    own = plant.subscribe("po4ao/a/k", kind="latest")
    got = []
    h = actor.subscribe_callback("po4ao/a/*", got.append)
    actor.subscribe_callback("po4ao/a/k", lambda s: 1 / 0)  # logged, does not stop delivery
    plant.publisher("po4ao/a/k", kind="latest").put(b"x")
    assert own.try_recv().payload == b"x"
    assert [s.payload for s in got] == [b"x"]
    h.close()
    plant.publisher("po4ao/a/k", kind="latest").put(b"y")
    assert len(got) == 1


# ---------------------------------------------------------------------------------------------
# Queries


def test_queryable_get(net):
    plant, actor = net
    plant.queryable("po4ao/a/plant/calibration", lambda q: b"calib:" + (q if q is not None else b"-"))
    assert actor.get("po4ao/a/plant/calibration") == [b"calib:-"]
    assert actor.get("po4ao/a/plant/calibration", payload=b"x") == [b"calib:x"]
    assert actor.get("po4ao/a/plant/calibration", payload=b"") == [b"calib:"]
    assert actor.get("po4ao/a/plant/*") == [b"calib:-"]
    assert plant.get("po4ao/a/**") == [b"calib:-"]
    assert actor.get("po4ao/a/nobody", timeout_s=0.1) == []
    plant.queryable("po4ao/a/silent", lambda q: None)
    plant.queryable("po4ao/a/bad", lambda q: 1 / 0)
    assert actor.get("po4ao/a/silent") == [] and actor.get("po4ao/a/bad") == []
    plant.queryable("po4ao/a/two", lambda q: b"1")
    h = actor.queryable("po4ao/a/*", lambda q: b"2")
    assert sorted(actor.get("po4ao/a/two")) == [b"1", b"2"]
    h.close()
    assert actor.get("po4ao/a/two") == [b"1"]


# ---------------------------------------------------------------------------------------------
# Liveliness


def test_liveliness(net):
    plant, actor = net
    events = []
    actor.watch_liveliness("po4ao/a/alive/*", lambda k, alive: events.append((k, alive)))
    tok = plant.liveliness_token("po4ao/a/alive/plant")
    assert actor.alive("po4ao/a/alive/*") == {"po4ao/a/alive/plant"}
    assert actor.alive("po4ao/b/**") == set()
    assert actor.wait_alive("po4ao/a/alive/plant", timeout_s=0.01)
    late = []
    actor.watch_liveliness("po4ao/a/**", lambda k, alive: late.append((k, alive)))  # history
    assert late == [("po4ao/a/alive/plant", True)]
    tok2 = plant.liveliness_token("po4ao/a/alive/plant")  # a second token on the key counts once
    tok.close()
    assert actor.alive("po4ao/a/alive/*") == {"po4ao/a/alive/plant"}
    tok2.close()
    assert actor.alive("po4ao/a/alive/*") == set()
    assert events == [("po4ao/a/alive/plant", True), ("po4ao/a/alive/plant", False)]
    assert not actor.wait_alive("po4ao/a/alive/plant", timeout_s=0.01)


def test_tokens_vanish_when_the_bus_closes_or_is_killed():
    network = FakeNetwork()
    watcher = FakeBus(network, role="client")
    events = []
    watcher.watch_liveliness("po4ao/a/alive/*", lambda k, alive: events.append((k, alive)))
    for name in ("actor", "learner"):
        bus = FakeBus(network, role=name)
        bus.liveliness_token(f"po4ao/a/alive/{name}")
        assert watcher.alive("po4ao/a/alive/*") == {f"po4ao/a/alive/{name}"}
        assert bus.zid in watcher.peers()
        (bus.close if name == "actor" else bus.kill)()
        assert watcher.alive("po4ao/a/alive/*") == set()
        assert bus.zid not in watcher.peers()
    assert [alive for _, alive in events] == [True, False, True, False]


def test_wait_alive_sees_a_token_from_another_thread():
    network = FakeNetwork()
    a, b = FakeBus(network, role="actor"), FakeBus(network, role="plant")
    threading.Timer(0.05, lambda: b.liveliness_token("po4ao/a/alive/plant")).start()
    assert a.wait_alive("po4ao/a/alive/*", timeout_s=10.0)


# ---------------------------------------------------------------------------------------------
# Lifecycle and arguments


def test_close_undeclares_everything():
    network = FakeNetwork()
    with FakeBus(network, role="plant") as bus:
        sub = bus.subscribe("po4ao/a/k", kind="latest")
        pub = bus.publisher("po4ao/a/k", kind="latest")
        q = bus.queryable("po4ao/a/q", lambda p: b"")
        tok = bus.liveliness_token("po4ao/a/alive/plant")
    assert sub.closed and pub.closed and q.closed and tok.closed and bus.closed
    other = FakeBus(network, role="actor")
    assert other.get("po4ao/a/q") == [] and other.alive("**") == set()
    with pytest.raises(RuntimeError):
        pub.put(b"x")
    with pytest.raises(RuntimeError):
        bus.publisher("po4ao/a/k", kind="latest")


def test_bad_arguments(net):
    plant, _ = net
    with pytest.raises(ValueError):
        plant.publisher("po4ao/a/*", kind="latest")
    with pytest.raises(ValueError):
        plant.publisher("po4ao/a/k", kind="best-effort")
    with pytest.raises(ValueError):
        plant.subscribe("po4ao/a/k", kind="ring")
    with pytest.raises(ValueError):
        plant.subscribe("po4ao/a/k", kind="latest", size=0)
    with pytest.raises(ValueError):
        plant.liveliness_token("po4ao/a/*")
    with pytest.raises(ValueError):
        FakeBus(FakeNetwork(), role="router")


def test_bus_cli_arguments():
    p = argparse.ArgumentParser()
    add_bus_args(p)
    assert bus_config_from_args(p.parse_args([])) == BusConfig()
    cfg = bus_config_from_args(p.parse_args(
        ["--loop", "bench-1", "--mode", "client", "--connect", "tcp/10.0.0.1:7447", "--connect", "tcp/10.0.0.2:7447",
         "--listen", "tcp/127.0.0.1:0", "--zenoh-config", "z.json5"]))
    assert cfg == BusConfig(loop="bench-1", mode="client", connect=["tcp/10.0.0.1:7447", "tcp/10.0.0.2:7447"],
                            listen=["tcp/127.0.0.1:0"], zenoh_config="z.json5")
    assert "experiments on one network stay apart" in p.format_help()  # help from BusConfig's docstrings
    for bad in (["--loop", "a/b"], ["--mode", "router"], ["--connect", "127.0.0.1"]):
        with pytest.raises(SystemExit):
            p.parse_args(bad)
