"""The control link: trust from console tokens, every refusal with its reason, counted, changing
nothing; the keys; one real-Zenoh check of the trust rule.

The service under test is an actor-like handler (controller and gain, recorded for the episode
boundary) on the in-process bus, so the answers are exact."""

from __future__ import annotations

import threading
import time
import uuid

import msgpack
import pytest

from po4ao.common.config import BusConfig
from po4ao.common.transport import messages as M
from po4ao.common.transport.control_link import (
    ACTIONS,
    CONTROL_REASONS,
    ControlClient,
    ControlRefused,
    ControlServer,
)
from po4ao.common.transport.fakebus import FakeBus, FakeNetwork
from po4ao.common.transport.keys import Keys

LOOP = "unit"
CONTROLLERS = ("integrator", "po4ao")


class ActorLike:
    """Controller and gain, validated and recorded for the next episode boundary."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.controller, self.gain = "po4ao", 0.4
        self.calls = 0

    def handle(self, req: M.ControlRequest) -> str:
        self.calls += 1
        with self.lock:
            if req.action == "controller":
                if req.controller not in CONTROLLERS:
                    raise ControlRefused("value", f"unknown controller {req.controller!r}")
                self.controller = req.controller
            elif req.action == "gain":
                if not 0.0 <= req.value <= 1.0:
                    raise ControlRefused("value", f"gain {req.value} not in 0 .. 1")
                self.gain = req.value
            elif req.action == "warmup":
                raise RuntimeError("a bug in the handler")
            else:
                raise ControlRefused("action", f"{req.action} is not available here")
        return "episode boundary"

    def state(self) -> dict:
        return {"controller": self.controller, "gain": self.gain}


@pytest.fixture
def loop():
    net = FakeNetwork()
    k = Keys(LOOP)
    service_bus = FakeBus(net, role="actor", cfg=BusConfig(loop=LOOP))
    actor = ActorLike()
    server = ControlServer(service_bus, k, "actor", actor.handle, actor.state).start()
    console_bus = FakeBus(net, role="client", cfg=BusConfig(loop=LOOP))
    yield net, k, server, actor, console_bus
    server.close()


def test_keys_of_the_control_link():
    k = Keys("papyrus")
    assert k.control("learner") == "po4ao/papyrus/learner/control"
    assert k.console_token("9b95") == "po4ao/papyrus/alive/console/9b95"
    assert k.console_any == "po4ao/papyrus/alive/console/**"
    assert k.console_zid(k.console_token("9b95")) == "9b95" and k.console_zid(k.alive_token("actor", "9b95")) is None
    with pytest.raises(ValueError):
        k.control("console")
    with pytest.raises(ValueError):
        k.console_token("a/b")


def test_a_trusted_request_is_applied_and_answered_with_the_new_state(loop):
    _, k, server, actor, console_bus = loop
    client = ControlClient(console_bus, k).start()
    assert server.trusted == {console_bus.zid}
    reply = client.request("actor", "gain", value=0.25)
    assert (reply.accepted, reply.reason, reply.effective, reply.action) == (True, "", "episode boundary", "gain")
    assert reply.state == {"controller": "po4ao", "gain": 0.25} and actor.gain == 0.25
    assert reply.service == "actor" and reply.session == server.bus.zid and "gain 0.25" in reply.message
    reply = client.request("actor", "controller", controller="integrator")
    assert reply.accepted and reply.state["controller"] == "integrator"
    state = client.request("actor", "state")
    assert (state.accepted, state.effective, state.state) == (True, "", {"controller": "integrator", "gain": 0.25})
    assert actor.calls == 2  # 'state' is the server's: the handler never sees it
    assert server.status() == {"control_requests": 3, "control_accepted": 3, "rejected_control": 0}


def test_a_session_without_a_console_token_is_refused_counted_and_changes_nothing(loop):
    net, k, server, actor, console_bus = loop
    ControlClient(console_bus, k).start()  # another console is trusted: not this one
    stranger = ControlClient(FakeBus(net, role="client", cfg=BusConfig(loop=LOOP)), k)  # never started: no token
    reply = stranger.request("actor", "gain", value=0.9)
    assert (reply.accepted, reply.reason, reply.effective) == (False, "untrusted", "")
    assert "holds no console token" in reply.message and reply.state == {"controller": "po4ao", "gain": 0.4}
    assert stranger.request("actor", "state").reason == "untrusted"  # even the state needs trust
    assert actor.gain == 0.4 and actor.calls == 0
    assert server.status() == {"control_requests": 2, "control_accepted": 0, "rejected_control": 2,
                               "rejected_control_untrusted": 2}


def test_a_console_whose_token_went_is_no_longer_obeyed(loop):
    _, k, server, actor, console_bus = loop
    client = ControlClient(console_bus, k).start()
    assert client.request("actor", "gain", value=0.5).accepted
    client.close()
    assert server.trusted == frozenset()
    assert client.request("actor", "gain", value=0.6).reason == "untrusted" and actor.gain == 0.5


def _raw(console_bus, k, payload, service="actor"):
    """A hand-made query payload to `service`'s control key: the decoded reply."""
    (raw,) = console_bus.get(k.control(service), payload=payload)
    return M.decode(raw, M.ControlReply, loop=LOOP)


def _request_map(zid: str, **fields) -> dict:
    d = msgpack.unpackb(M.encode(M.ControlRequest(loop=LOOP, session=zid, service="actor", action="gain", value=0.3)))
    d.update(fields)
    return d


@pytest.mark.parametrize("build, reason, words", [
    (lambda zid: b"\xc1 not msgpack", "msgpack", "not a valid ControlRequest: not a msgpack map"),
    (lambda zid: None, "msgpack", "not a msgpack map"),
    (lambda zid: msgpack.packb(_request_map(zid, value="0.3")), "type", "ControlRequest.value: expected float, got str"),
    (lambda zid: msgpack.packb(_request_map(zid, on=1)), "type", "ControlRequest.on: expected bool, got int"),
    (lambda zid: msgpack.packb(_request_map(zid, loop="other")), "loop", "loop 'other' where 'unit' was expected"),
    (lambda zid: msgpack.packb(_request_map(zid, schema="po4ao.Cmd")), "schema", "schema 'po4ao.Cmd'"),
    (lambda zid: msgpack.packb(_request_map(zid, extra=1)), "field", "unknown field 'extra'"),
    (lambda zid: msgpack.packb(_request_map(zid, service="console")), "field", "'console' is not one of plant, actor, learner"),
    (lambda zid: msgpack.packb(_request_map(zid, value=1.5)), "value", "gain 1.5 not in 0 .. 1"),
    (lambda zid: msgpack.packb(_request_map(zid, value=-0.1)), "value", "gain -0.1 not in 0 .. 1"),
    (lambda zid: msgpack.packb(_request_map(zid, action="controller", controller="pid")), "value", "unknown controller 'pid'"),
    (lambda zid: msgpack.packb(_request_map(zid, action="reboot")), "action", "the actor has no action 'reboot'"),
    (lambda zid: msgpack.packb(_request_map(zid, action="hold")), "action", "hold is not available here"),
    (lambda zid: msgpack.packb(_request_map(zid, action="warmup")), "action", "RuntimeError: a bug in the handler"),
    (lambda zid: msgpack.packb(_request_map(zid, service="plant")), "service", "addressed to the plant, this is the actor"),
])
def test_a_malformed_request_gets_its_reason_back_and_changes_nothing(loop, build, reason, words):
    _, k, server, actor, console_bus = loop
    ControlClient(console_bus, k).start()
    reply = _raw(console_bus, k, build(console_bus.zid))
    assert (reply.accepted, reason, reply.effective) == (False, reply.reason, ""), reply.message
    assert words in reply.message
    assert reply.state == {"controller": "po4ao", "gain": 0.4} and (actor.controller, actor.gain) == ("po4ao", 0.4)
    assert (reply.action == "") == (reason in M.REASONS)  # an undecodable request has no action to name
    s = server.status()
    assert (s["control_requests"], s["control_accepted"], s["rejected_control"], s[f"rejected_control_{reason}"]) == (1, 0, 1, 1)


def test_every_control_reason_is_reachable_and_documented():
    assert set(CONTROL_REASONS) <= set(M.SERVICE_REASONS)
    assert all("state" in actions for actions in ACTIONS.values()) and set(ACTIONS) == {"plant", "actor", "learner"}
    with pytest.raises(ValueError):
        ControlRefused("nope", "not a reason")


def test_the_client_refuses_locally_what_it_cannot_send(loop):
    _, k, server, actor, console_bus = loop
    client = ControlClient(console_bus, k).start()
    reply = client.request("actor", "gain", value=float("nan"))
    assert (reply.accepted, reply.reason, reply.session) == (False, "nonfinite", "") and "not sent" in reply.message
    assert client.request("console", "state").reason == "field"
    assert client.request("learner", "pause") is None  # nobody serves learner/control here
    assert server.status()["control_requests"] == 0 and actor.calls == 0


def _answered(send, timeout_s: float = 10.0):
    """The first reply `send()` gets, asking until `timeout_s` [s] has passed (None then)."""
    deadline = time.monotonic() + timeout_s
    while (reply := send()) is None and time.monotonic() < deadline:
        time.sleep(0.01)  # the poll period of this deadline-bounded wait
    return reply


def test_trust_over_real_zenoh():
    """Two sessions over loopback: the console's first request right after declaring its token is
    obeyed; a session without a token is refused 'untrusted'."""
    pytest.importorskip("zenoh")
    from po4ao.common.transport.bus import Bus, endpoint, free_port

    loop_name = "t" + uuid.uuid4().hex[:10]
    k = Keys(loop_name)
    ep = endpoint(free_port())
    with Bus(BusConfig(loop=loop_name, listen=[ep]), role="plant") as service_bus, \
            Bus(BusConfig(loop=loop_name, connect=[ep]), role="client") as console_bus, \
            Bus(BusConfig(loop=loop_name, connect=[ep]), role="client") as stranger_bus:
        actor = ActorLike()
        server = ControlServer(service_bus, k, "actor", actor.handle, actor.state).start()
        client = ControlClient(console_bus, k).start()
        # a get finds no queryable until the service's declaration reached the session: ask again
        reply = _answered(lambda: client.request("actor", "gain", value=0.3, timeout_s=5.0))
        assert reply is not None and reply.accepted, reply and reply.message
        assert actor.gain == 0.3 and reply.state["gain"] == 0.3
        stranger = ControlClient(stranger_bus, k)
        refused = _answered(lambda: stranger.request("actor", "gain", value=0.9, timeout_s=5.0))
        assert refused is not None and refused.reason == "untrusted" and actor.gain == 0.3
        assert server.status()["rejected_control_untrusted"] >= 1
        server.close()
