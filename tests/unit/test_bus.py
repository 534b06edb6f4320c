"""The Zenoh bus (po4ao.common.transport.bus): real Zenoh sessions over loopback, in-process and one subprocess.

No fixed ports (free_port), no wall-clock assertions: waits have generous timeouts and only bound
how long a failing test takes.
"""

from __future__ import annotations

import json
import os
import re
import signal
import statistics
import struct
import subprocess
import sys
import threading
import time
import uuid

import pytest

zenoh = pytest.importorskip("zenoh")

from po4ao.common.config import BusConfig  # noqa: E402
from po4ao.common.transport.bus import (  # noqa: E402
    DEFAULT_ENDPOINT,
    LEASE_MS,
    Bus,
    BusError,
    Sample,
    Subscription,
    endpoint,
    free_port,
    zenoh_config,
)
from po4ao.common.transport.bus_types import BusLike  # noqa: E402

WAIT_S = 10.0
"""Upper bound of every wait (only reached when a test fails)."""


def wait_for(pred, timeout_s: float = WAIT_S, period_s: float = 0.01) -> bool:
    """Whether `pred()` holds within `timeout_s` [s], asked every `period_s` (for states with no event to wait on)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(period_s)  # the poll period of this deadline-bounded wait
    return bool(pred())


def blocked_in_recv(sub: Subscription) -> bool:
    """A reader waits in `sub.recv` (CPython's Condition lists its waiters)."""
    return bool(sub._not_empty._waiters)


def unique_loop() -> str:
    return "t" + uuid.uuid4().hex[:10]


def put_until_received(pub, sub: Subscription, payload: bytes = b"probe", timeout_s: float = WAIT_S) -> Sample:
    """Publish until `sub` gets something: subscriptions take a moment to reach remote publishers."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        pub.put(payload)
        s = sub.recv(0.05)
        if s is not None:
            return s
    raise AssertionError(f"nothing received on {sub.key} within {timeout_s} s")


@pytest.fixture
def net():
    """A listening 'plant' session and a connecting 'actor' session on a fresh loopback port."""
    ep = endpoint(free_port())
    loop = unique_loop()
    plant = Bus(BusConfig(loop=loop, listen=[ep]), role="plant")
    actor = Bus(BusConfig(loop=loop, connect=[ep]), role="actor")
    try:
        yield plant, actor, f"po4ao/{loop}"
    finally:
        actor.close()
        plant.close()


# ---------------------------------------------------------------------------------------------
# Config


def test_zenoh_config_defaults():
    plant = zenoh_config(BusConfig(), role="plant")
    assert json.loads(plant.get_json("listen/endpoints")) == [DEFAULT_ENDPOINT]
    assert json.loads(plant.get_json("connect/endpoints")) == []
    for role in ("actor", "learner", "client"):
        c = zenoh_config(BusConfig(), role=role)
        assert json.loads(c.get_json("connect/endpoints")) == [DEFAULT_ENDPOINT]
        assert json.loads(c.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]  # so gossip can link peers
    c = zenoh_config(BusConfig(mode="client"), role="plant")  # a client never listens: it connects
    assert json.loads(c.get_json("connect/endpoints")) == [DEFAULT_ENDPOINT]
    assert json.loads(c.get_json("mode")) == "client"
    for c in (plant, zenoh_config(BusConfig(connect=["tcp/10.0.0.1:7448"]), role="actor")):
        assert json.loads(c.get_json("scouting/multicast/enabled")) is False
        assert json.loads(c.get_json("transport/link/tx/lease")) == LEASE_MS == 1000
        assert json.loads(c.get_json("transport/unicast/lowlatency")) is False
        assert json.loads(c.get_json("connect/timeout_ms")) == -1
        assert json.loads(c.get_json("connect/exit_on_failure")) is False
        assert json.loads(c.get_json("connect/retry"))["period_max_ms"] <= 1000
        assert json.loads(c.get_json("scouting/gossip/enabled")) in (None, True)
    remote = zenoh_config(BusConfig(connect=["tcp/10.0.0.1:7448"]), role="actor")
    assert json.loads(remote.get_json("listen/endpoints")) != ["tcp/127.0.0.1:0"]  # zenoh's default listener


def test_zenoh_config_file_then_flags(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text("""{
      // a comment: this is JSON5
      mode: "client",
      connect: { endpoints: ["tcp/127.0.0.1:1"] },
      transport: { link: { tx: { lease: 3000 } }, unicast: { lowlatency: true } },
      scouting: { multicast: { enabled: true } },
    }""")
    c = zenoh_config(BusConfig(zenoh_config=str(f), mode="peer"), role="actor")
    assert json.loads(c.get_json("mode")) == "peer"  # the flag wins
    assert json.loads(c.get_json("connect/endpoints")) == ["tcp/127.0.0.1:1"]  # file's endpoints kept, no default added
    assert json.loads(c.get_json("transport/link/tx/lease")) == 3000  # what the file sets stays
    assert json.loads(c.get_json("scouting/multicast/enabled")) is True
    assert json.loads(c.get_json("transport/unicast/lowlatency")) is False  # never on
    c = zenoh_config(BusConfig(zenoh_config=str(f), connect=["tcp/127.0.0.1:2"]), role="actor")
    assert json.loads(c.get_json("connect/endpoints")) == ["tcp/127.0.0.1:2"]  # a flag overrides the file
    with pytest.raises(FileNotFoundError):
        zenoh_config(BusConfig(zenoh_config=str(tmp_path / "missing.json5")), role="actor")
    with pytest.raises(ValueError):
        zenoh_config(BusConfig(mode="mesh"), role="actor")
    with pytest.raises(ValueError):
        zenoh_config(BusConfig(), role="observer")


def test_endpoint_and_free_port():
    p = free_port()
    assert 0 < p < 65536
    assert endpoint(p) == f"tcp/127.0.0.1:{p}"
    assert endpoint(7448, "::1") == "tcp/[::1]:7448"


# ---------------------------------------------------------------------------------------------
# Publish / subscribe


def test_latest_pubsub_delivers_with_its_qos(net):
    plant, actor, root = net
    assert isinstance(plant, BusLike)
    key = f"{root}/plant/obs"
    sub = actor.subscribe(key, kind="latest")
    raw = []  # the same samples as zenoh sees them, to check the publisher kind's QoS
    actor._session.declare_subscriber(key, raw.append)
    pub = plant.publisher(key, kind="latest")
    s = put_until_received(pub, sub, b"frame")
    assert s == Sample(b"frame", key)
    # the zid a sender stamps in its messages' `session`: zenoh's own text form, lowercase hex
    assert plant.zid == str(plant._session.zid()) != actor.zid
    assert re.fullmatch(r"[0-9a-f]{1,32}", plant.zid) and re.fullmatch(r"[0-9a-f]{1,32}", actor.zid)
    assert wait_for(lambda: raw)
    assert raw[0].express is True
    assert raw[0].priority == zenoh.Priority.REAL_TIME
    assert raw[0].congestion_control == zenoh.CongestionControl.DROP

    rkey = f"{root}/actor/replay"
    rsub = plant.subscribe(rkey, kind="fifo")
    raw_r = []
    plant._session.declare_subscriber(rkey, raw_r.append)
    rpub = actor.publisher(rkey, kind="reliable")
    assert put_until_received(rpub, rsub, b"chunk") == Sample(b"chunk", rkey)
    assert wait_for(lambda: raw_r)
    assert raw_r[0].priority == zenoh.Priority.DATA
    assert raw_r[0].congestion_control == zenoh.CongestionControl.BLOCK

    skey = f"{root}/plant/science"  # 'lossy': what the plant's loop thread publishes besides obs
    ssub = actor.subscribe(skey, kind="latest")
    raw_s = []
    actor._session.declare_subscriber(skey, raw_s.append)
    spub = plant.publisher(skey, kind="lossy")
    assert put_until_received(spub, ssub, b"psf") == Sample(b"psf", skey)
    assert wait_for(lambda: raw_s)
    assert raw_s[0].priority == zenoh.Priority.DATA_LOW
    assert raw_s[0].congestion_control == zenoh.CongestionControl.DROP and raw_s[0].express is False


def test_recv_timeout_and_wakeup(net):
    plant, actor, root = net
    key = f"{root}/plant/obs"
    sub = actor.subscribe(key, kind="latest")
    assert sub.try_recv() is None
    assert sub.recv(0.05) is None
    pub = plant.publisher(key, kind="latest")
    put_until_received(pub, sub)
    sub.drain()
    got = []
    t = threading.Thread(target=lambda: got.append(sub.recv(WAIT_S)))  # a blocked reader is woken by a sample
    t.start()
    assert wait_for(lambda: blocked_in_recv(sub))
    pub.put(b"wake")
    t.join(WAIT_S)
    assert got and got[0].payload == b"wake"
    t = threading.Thread(target=lambda: got.append(sub.recv(None)))  # ... and by close
    t.start()
    assert wait_for(lambda: blocked_in_recv(sub))
    sub.close()
    t.join(WAIT_S)
    assert got[-1] is None and not t.is_alive()


def test_wait_matched_follows_zenohs_matching_status(net):
    """A publisher waits for a remote subscriber's route, then its first put arrives; without a
    subscriber it times out, and an undeclared subscriber no longer matches."""
    plant, actor, root = net
    pub = plant.publisher(f"{root}/plant/obs", kind="reliable")
    assert not pub.wait_matched(0.2)
    sub = actor.subscribe(f"{root}/plant/*", kind="fifo")
    assert pub.wait_matched(WAIT_S)
    pub.put(b"first")
    s = sub.recv(WAIT_S)
    assert s is not None and s.payload == b"first"
    sub.close()
    assert wait_for(lambda: not pub.wait_matched(0.0))


def test_latest_ring_keeps_newest(net):
    plant, actor, root = net
    key, probe_key = f"{root}/plant/obs", f"{root}/probe"
    size, n = 4, 50
    sub = actor.subscribe(key, kind="latest", size=size)
    probe = actor.subscribe(probe_key, kind="latest")  # declared after `sub`: once it gets data, so does `sub`
    put_until_received(plant.publisher(probe_key, kind="latest"), probe)
    pub = plant.publisher(key, kind="latest")
    for i in range(n):
        pub.put(struct.pack("<q", i))
    assert wait_for(lambda: sub.received >= n), f"only {sub.received} of {n} arrived"
    got = [struct.unpack("<q", s.payload)[0] for s in sub.drain()]
    assert got == list(range(n - size, n))
    assert sub.dropped == n - size


def test_fifo_reliable_delivers_everything_in_order(net):
    plant, actor, root = net
    key, probe_key = f"{root}/actor/replay", f"{root}/probe"
    n, body = 2000, b"\xab" * 100_000
    sub = plant.subscribe(key, kind="fifo", size=64)
    probe = plant.subscribe(probe_key, kind="latest")
    put_until_received(actor.publisher(probe_key, kind="latest"), probe)
    pub = actor.publisher(key, kind="reliable")

    def produce():
        for i in range(n):
            pub.put(struct.pack("<q", i) + body)

    producer = threading.Thread(target=produce)
    producer.start()
    time.sleep(0.2)  # the thing under test: a reader that starts late, the fifo runs past its size and must lose nothing
    got = []
    for _ in range(n):
        s = sub.recv(WAIT_S)
        assert s is not None, f"stalled after {len(got)} of {n}"
        assert len(s.payload) == 8 + len(body)
        got.append(struct.unpack("<q", s.payload[:8])[0])
    producer.join(WAIT_S)
    assert got == list(range(n))
    assert sub.dropped == 0


def test_fifo_survives_a_reader_stall_longer_than_the_lease(net):
    """A reader that stops for longer than the 1 s lease loses nothing and keeps the link.

    (Holding Zenoh's delivery thread while the fifo is full, i.e. a blocking queue, lost
    samples here: the link expired and Zenoh reconnected.)"""
    plant, actor, root = net
    key, probe_key = f"{root}/actor/replay", f"{root}/probe"
    n, body = 300, b"\x01" * 100_000
    sub = plant.subscribe(key, kind="fifo", size=8)
    probe = plant.subscribe(probe_key, kind="latest")
    probe_pub = actor.publisher(probe_key, kind="latest")
    put_until_received(probe_pub, probe)
    pub = actor.publisher(key, kind="reliable")
    producer = threading.Thread(target=lambda: [pub.put(struct.pack("<q", i) + body) for i in range(n)])
    producer.start()
    time.sleep(2.5 * LEASE_MS / 1000)  # the thing under test: a reader stalled past the link lease
    got = []
    for _ in range(n):
        s = sub.recv(WAIT_S)
        assert s is not None, f"stalled after {len(got)} of {n}"
        got.append(struct.unpack("<q", s.payload[:8])[0])
    producer.join(WAIT_S)
    assert got == list(range(n))
    assert sub.overflowed > 0  # it did run past its size
    put_until_received(probe_pub, probe)  # the link is still up


def test_subscribe_callback(net):
    plant, actor, root = net
    key = f"{root}/plant/science"
    got = []
    h = actor.subscribe_callback(f"{root}/plant/*", got.append)
    h_bad = actor.subscribe_callback(key, lambda s: 1 / 0)  # a raising callback is logged, nothing more
    pub = plant.publisher(key, kind="reliable")
    assert wait_for(lambda: (pub.put(b"psf"), bool(got))[1])
    assert got[0].key == key and got[0].payload == b"psf"
    h.close()
    h_bad.close()
    assert h.closed


def test_loop_isolation(net):
    plant, actor, _ = net
    a_sub = actor.subscribe("po4ao/loopA/**", kind="fifo")
    b_sub = actor.subscribe("po4ao/loopB/**", kind="fifo")  # proves loopB samples did flow
    pub_a = plant.publisher("po4ao/loopA/plant/obs", kind="reliable")
    pub_b = plant.publisher("po4ao/loopB/plant/obs", kind="reliable")
    put_until_received(pub_a, a_sub, b"A")
    put_until_received(pub_b, b_sub, b"B")
    for _ in range(20):
        pub_b.put(b"B")
    pub_a.put(b"A-last")  # same link, same priority: sent after every loopB sample
    got: list[Sample] = []
    assert wait_for(lambda: (got.extend(a_sub.drain()), any(s.payload == b"A-last" for s in got))[1])
    assert wait_for(lambda: b_sub.received >= 21)
    assert got and all(s.key == "po4ao/loopA/plant/obs" for s in got)


# ---------------------------------------------------------------------------------------------
# Queries


def test_queryable_get_round_trip(net):
    plant, actor, root = net
    key = f"{root}/plant/calibration"
    plant.queryable(key, lambda q: b"calib:" + (q if q is not None else b"-"))
    assert wait_for(lambda: actor.get(key, timeout_s=1.0) == [b"calib:-"])  # declarations take a moment
    assert actor.get(key, payload=b"x") == [b"calib:x"]
    assert actor.get(key, payload=b"") == [b"calib:"]
    assert actor.get(f"{root}/plant/*") == [b"calib:-"]  # wildcard query, concrete reply
    assert plant.get(key) == [b"calib:-"]  # a session answers itself too

    silent_key, bad_key = f"{root}/learner/policy/latest", f"{root}/bad"
    plant.queryable(silent_key, lambda q: None)  # None: no reply
    plant.queryable(bad_key, lambda q: 1 / 0)  # raising: an error reply, not in the list
    plant.queryable(f"{root}/two", lambda q: b"1")
    actor.queryable(f"{root}/two", lambda q: b"2")
    assert wait_for(lambda: sorted(actor.get(f"{root}/two", timeout_s=1.0)) == [b"1", b"2"])
    assert actor.get(silent_key, timeout_s=1.0) == []
    assert actor.get(bad_key, timeout_s=1.0) == []


def test_get_with_no_queryable_returns_empty(net):
    _, actor, root = net
    assert actor.get(f"{root}/nobody/home", timeout_s=0.3) == []


# ---------------------------------------------------------------------------------------------
# Liveliness


def test_liveliness_token_appears_and_vanishes_on_close(net):
    plant, actor, root = net
    key = f"{root}/alive/plant"
    events = []
    actor.watch_liveliness(f"{root}/alive/*", lambda k, alive: events.append((k, alive)))
    plant.liveliness_token(key)
    assert actor.wait_alive(f"{root}/alive/*", timeout_s=WAIT_S)
    assert wait_for(lambda: actor.alive(f"{root}/alive/*") == {key})
    assert wait_for(lambda: (key, True) in events)
    late = []  # history: a watcher declared after the token still hears of it
    actor.watch_liveliness(f"{root}/alive/**", lambda k, alive: late.append((k, alive)))
    assert wait_for(lambda: (key, True) in late)
    assert actor.alive(f"{root}/alive/actor") == set()
    plant.close()
    assert wait_for(lambda: (key, False) in events)
    assert wait_for(lambda: actor.alive(f"{root}/alive/*") == set())
    assert not actor.wait_alive(f"{root}/alive/*", timeout_s=0.05)


def test_token_close_alone(net):
    plant, actor, root = net
    key = f"{root}/alive/learner"
    tok = plant.liveliness_token(key)
    assert actor.wait_alive(key, timeout_s=WAIT_S)
    tok.close()
    assert wait_for(lambda: actor.alive(key) == set())


# ---------------------------------------------------------------------------------------------
# Topology


def test_gossip_links_two_connecting_peers_directly():
    """actor and learner both connect to the plant only; gossip makes them link to each other.

    The traffic is direct, not relayed: peers do not relay for other peers, each sees the other
    in its direct links (`peers()`), and traffic keeps flowing after the plant (the only
    session they were told about) is gone."""
    ep = endpoint(free_port())
    loop = unique_loop()
    hub = Bus(BusConfig(loop=loop, listen=[ep]), role="plant")
    a = Bus(BusConfig(loop=loop, connect=[ep]), role="actor")
    b = Bus(BusConfig(loop=loop, connect=[ep]), role="learner")
    try:
        key = f"po4ao/{loop}/actor/replay"
        sub = b.subscribe(key, kind="fifo")
        pub = a.publisher(key, kind="reliable")
        put_until_received(pub, sub, b"via gossip")
        assert wait_for(lambda: a.zid in b.peers() and b.zid in a.peers())
        hub.close()
        assert wait_for(lambda: hub.zid not in a.peers())
        sub.drain()
        assert put_until_received(pub, sub, b"hub gone").payload == b"hub gone"
    finally:
        b.close()
        a.close()
        hub.close()


def test_actor_started_before_the_listener_connects_when_it_comes_up():
    ep = endpoint(free_port())
    loop = unique_loop()
    key = f"po4ao/{loop}/plant/obs"
    with Bus(BusConfig(loop=loop, connect=[ep]), role="actor") as actor:  # nobody listens yet
        sub = actor.subscribe(key, kind="latest")
        time.sleep(0.3)  # the thing under test: the actor runs a while with nobody to connect to
        with Bus(BusConfig(loop=loop, listen=[ep]), role="plant") as plant:
            s = put_until_received(plant.publisher(key, kind="latest"), sub, b"late plant")
            assert s.payload == b"late plant"


_CHILD = """
import sys, time
from po4ao.common.transport.bus import Bus
from po4ao.common.config import BusConfig
ep, loop = sys.argv[1], sys.argv[2]
bus = Bus(BusConfig(loop=loop, connect=[ep]), role="actor")
bus.liveliness_token(f"po4ao/{loop}/alive/actor")
pub = bus.publisher(f"po4ao/{loop}/actor/cmd", kind="latest")
print(bus.zid, flush=True)
i = 0
while True:
    pub.put(i.to_bytes(8, "little"))
    i += 1
    time.sleep(0.01)  # paces the publisher: 100 Hz
"""


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGSTOP], ids=["killed", "hung"])
def test_real_process_publishes_and_its_token_vanishes_when_killed(sig):
    """A subprocess publishes to this one; its token goes when it is killed (at once) or hangs
    (SIGSTOP: after the 1 s lease)."""
    ep = endpoint(free_port())
    loop = unique_loop()
    alive_key = f"po4ao/{loop}/alive/actor"
    with Bus(BusConfig(loop=loop, listen=[ep]), role="plant") as plant:
        sub = plant.subscribe(f"po4ao/{loop}/actor/cmd", kind="latest")
        gone = threading.Event()
        plant.watch_liveliness(f"po4ao/{loop}/alive/*", lambda k, alive: (not alive and k == alive_key) and gone.set())
        child = subprocess.Popen([sys.executable, "-c", _CHILD, ep, loop], stdout=subprocess.PIPE, text=True)
        try:
            assert plant.wait_alive(alive_key, timeout_s=30.0), "child never came up"
            child_zid = child.stdout.readline().strip()
            s = sub.recv(WAIT_S)
            assert s is not None and len(s.payload) == 8
            assert child_zid in plant.peers() and child_zid != plant.zid
            assert plant.alive(f"po4ao/{loop}/alive/*") == {alive_key}
            os.kill(child.pid, sig)
            if sig == signal.SIGKILL:
                child.wait(WAIT_S)
            assert gone.wait(WAIT_S), "token of the dead process still alive"
            assert wait_for(lambda: plant.alive(f"po4ao/{loop}/alive/*") == set())
        finally:
            if child.poll() is None:
                child.kill()  # SIGKILL also ends a stopped process
                child.wait(WAIT_S)


# ---------------------------------------------------------------------------------------------
# Lifecycle


def test_close_undeclares_everything_and_is_idempotent():
    ep = endpoint(free_port())
    bus = Bus(BusConfig(listen=[ep]), role="plant")
    sub = bus.subscribe("po4ao/x/a", kind="latest")
    pub = bus.publisher("po4ao/x/a", kind="latest")
    tok = bus.liveliness_token("po4ao/x/alive/plant")
    q = bus.queryable("po4ao/x/q", lambda p: b"")
    bus.close()
    bus.close()
    assert bus.closed and sub.closed and pub.closed and tok.closed and q.closed
    assert sub.recv(0.01) is None
    with pytest.raises(RuntimeError):
        pub.put(b"x")
    with pytest.raises(RuntimeError):
        bus.subscribe("po4ao/x/a", kind="latest")


def test_bad_arguments():
    with Bus(BusConfig(listen=[endpoint(free_port())]), role="plant") as bus:
        with pytest.raises(ValueError):
            bus.publisher("po4ao/x/*", kind="latest")  # publication keys are concrete
        with pytest.raises(ValueError):
            bus.publisher("po4ao/x/a", kind="fast")
        with pytest.raises(ValueError):
            bus.subscribe("po4ao//a", kind="latest")
        with pytest.raises(ValueError):
            bus.subscribe("po4ao/x/a", kind="ring")
        with pytest.raises(ValueError):
            bus.liveliness_token("po4ao/x/**")
    with pytest.raises(ValueError):
        Bus(BusConfig(), role="observer")
    with pytest.raises(ValueError):
        Bus(BusConfig(loop="a/b"), role="plant")


def test_listen_on_a_busy_port_fails_loudly():
    ep = endpoint(free_port())
    with Bus(BusConfig(listen=[ep]), role="plant"):
        with pytest.raises(BusError, match="cannot open"):
            Bus(BusConfig(listen=[ep]), role="plant")


# ---------------------------------------------------------------------------------------------
# Latency (printed, never asserted)


def test_latency_printout(net, capsys):
    """Ping-pong of 2.3 KB through two sessions of this process, via Subscription.recv(timeout)."""
    plant, actor, root = net
    ping_sub = plant.subscribe(f"{root}/ping", kind="latest")
    pong_sub = actor.subscribe(f"{root}/pong", kind="latest")
    ping = actor.publisher(f"{root}/ping", kind="latest")
    pong = plant.publisher(f"{root}/pong", kind="latest")
    stop = threading.Event()

    def echo():
        while not stop.is_set():
            s = ping_sub.recv(0.1)
            if s is not None:
                pong.put(s.payload)

    t = threading.Thread(target=echo, daemon=True)
    t.start()
    try:
        put_until_received(ping, pong_sub, b"warm-up")
        pong_sub.drain()
        payload, rtt = b"x" * 2300, []
        for _ in range(300):
            t0 = time.perf_counter()
            ping.put(payload)
            if pong_sub.recv(1.0) is None:
                continue
            rtt.append(time.perf_counter() - t0)
    finally:
        stop.set()
        t.join(1.0)
    rtt.sort()
    with capsys.disabled():
        if rtt:
            print(f"\n[bus] in-process 2.3 KB round trip via recv(timeout): p50 {statistics.median(rtt) * 1e6:.0f} us, "
                  f"p99 {rtt[int(0.99 * (len(rtt) - 1))] * 1e6:.0f} us over {len(rtt)}")
    assert len(rtt) > 0
