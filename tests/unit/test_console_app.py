"""The console's HTTP side (po4ao.console.app) through FastAPI's TestClient, against a FakeBus loop
whose fake actor answers control requests with the real ControlServer."""

from __future__ import annotations

import io
import math
import types

import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image

from po4ao.actor.options import CONTROLLERS
from po4ao.common.transport.control_link import (
    ControlClient,
    ControlRefused,
    ControlServer,
)
from po4ao.common.transport.fakebus import FakeBus, FakeNetwork
from po4ao.common.transport.keys import Keys
from po4ao.common.transport.messages import Science, encode
from po4ao.console.app import BadRequest, make_app, parse_control
from po4ao.console.feed import Feed
from po4ao.console.images import Images

LOOP = "console-test"

PAGE_IDS = ("residual", "strehl", "controller-now", "controller-select", "controller-apply", "safe-on", "safe-off",
            "pause", "resume", "answer-actor", "answer-plant", "answer-learner", "learner-cycles", "plant-safe-frames",
            "actor-frames", "gain-input", "gain-apply", "img-residual", "img-command", "img-psf")


def science(frame: int) -> Science:
    """A Science of an 8 x 8 pupil, a 6 x 6 PSF and 5 actuators, 120 nm of residual."""
    psf = np.full((6, 6), 1e-3, np.float32)
    rmap = np.zeros((8, 8), np.float32)
    rmap[2:6, 2:6] = 40.0
    return Science(loop=LOOP, seq=frame, frame=frame, strehl=0.5, strehl_long=0.4, psf=psf, residual_nm=120.0,
                   residual_map=rmap, command=np.linspace(-0.2, 0.2, 5, dtype=np.float32), psf_long=psf.copy())


class FakeActor:
    """The actor's control state and validation, as console_api.md gives them (no frame loop)."""

    def __init__(self) -> None:
        self.controller, self.requested, self.gain = "po4ao", "po4ao", 0.4
        self.changes = 0

    def handle(self, req):
        if req.action == "controller":
            if req.controller not in CONTROLLERS:
                raise ControlRefused("value", f"unknown controller {req.controller!r}")
            self.requested = req.controller
        elif req.action == "gain":
            if not 0.0 <= req.value <= 1.0:
                raise ControlRefused("value", f"gain {req.value:g} not in [0, 1]")
            self.gain = req.value
        else:
            raise ControlRefused("action", f"{req.action} is not available here")
        self.changes += 1
        return "episode boundary"

    def state(self) -> dict:
        return {"controller": self.controller, "controller_requested": self.requested, "gain": self.gain}


@pytest.fixture
def console():
    net = FakeNetwork()
    bus, actor_bus = FakeBus(net, role="client"), FakeBus(net, role="actor")
    keys = Keys(LOOP)
    actor = FakeActor()
    server = ControlServer(actor_bus, keys, "actor", actor.handle, actor.state).start()
    feed = Feed(bus, keys, period_s=0.25).start()
    mask = np.ones((3, 3), bool)
    mask[0, 0] = mask[2, 2] = mask[0, 2] = mask[2, 0] = False  # 5 actuators
    feed.set_calibration(types.SimpleNamespace(mask=mask, loop_hz=500.0, delay_frames=2))
    images = Images(lambda: (feed.science, feed.science_seq, mask), min_period_s=0.0)

    def client(control=None) -> TestClient:
        control = control if control is not None else ControlClient(bus, keys).start()
        return TestClient(make_app(feed, images, control, controllers=CONTROLLERS, rerun_url="rerun+http://x/proxy",
                                   timeout_s=0.5))

    yield types.SimpleNamespace(bus=bus, actor_bus=actor_bus, keys=keys, actor=actor, server=server, feed=feed,
                                client=client)
    server.close()
    actor_bus.close()
    bus.close()


def test_the_page_has_the_stable_ids_and_loads_nothing_from_outside(console):
    html = console.client().get("/").text
    for i in PAGE_IDS:
        assert f'id="{i}"' in html, i
    assert "http://" not in html and "https://" not in html and "<script src" not in html  # works with no internet


def test_an_accepted_request_comes_back_with_the_services_new_state(console):
    c = console.client()
    r = c.post("/api/control", json={"service": "actor", "action": "controller", "controller": "integrator"})
    assert r.status_code == 200
    a = r.json()
    assert a["accepted"] and a["reason"] == "" and a["effective"] == "episode boundary"
    assert a["state"]["controller_requested"] == "integrator" and a["state"]["controller"] == "po4ao"
    snap = c.get("/api/state").json()
    actor = snap["services"]["actor"]
    assert actor["answer"]["accepted"] and actor["control"]["controller_requested"] == "integrator"
    assert snap["controllers"] == list(CONTROLLERS) and snap["rerun_url"] == "rerun+http://x/proxy"
    assert snap["calibration"] == {"n_act": 5, "loop_hz": 500.0, "delay_frames": 2}


@pytest.mark.parametrize("body, reason", [
    ({"service": "actor", "action": "controller", "controller": "pid"}, "value"),  # unknown controller
    ({"service": "actor", "action": "gain", "value": 1.5}, "value"),  # gain out of range
    ({"service": "actor", "action": "pause"}, "action"),  # the learner's action
    ({"service": "actor", "action": "dance"}, "action"),  # no such action
])
def test_a_refused_request_gets_its_reason_back_and_changes_nothing(console, body, reason):
    r = console.client().post("/api/control", json=body)
    assert r.status_code == 200, r.text
    a = r.json()
    assert not a["accepted"] and a["reason"] == reason and a["message"] and a["effective"] == ""
    assert a["state"] == {"controller": "po4ao", "controller_requested": "po4ao", "gain": 0.4}
    assert console.actor.changes == 0
    assert console.server.status()[f"rejected_control_{reason}"] == 1


@pytest.mark.parametrize("body, reason", [
    ({"service": "actor", "action": "gain", "value": "0.3"}, "type"),  # a string where a number goes
    ({"service": "actor", "action": "gain", "value": None}, "type"),  # the page's empty input (NaN -> null)
    ({"service": "actor", "action": "hold", "on": 1}, "type"),
    ({"service": "actor", "action": "gain", "value": True}, "type"),  # a bool is not a number
    ({"service": "dome", "action": "state"}, "service"),
    ({"service": "actor"}, "field"),
    ({"service": "actor", "action": "gain", "gain": 0.3}, "field"),
    ([1, 2], "type"),
])
def test_a_malformed_body_is_answered_by_the_console_and_sends_nothing(console, body, reason):
    r = console.client().post("/api/control", json=body)
    assert r.status_code == 400
    a = r.json()
    assert not a["accepted"] and a["reason"] == reason and a["message"]
    assert console.server.status()["control_requests"] == 0 and console.actor.changes == 0


@pytest.mark.parametrize("headers, why", [
    ({"Content-Type": "text/plain"}, "application/json"),  # a cross-site form or no-cors fetch: no preflight
    ({"Content-Type": "application/json", "Origin": "http://evil.example"}, "another site"),
])
def test_a_request_from_another_site_in_the_browser_is_refused_and_sends_nothing(console, headers, why):
    body = b'{"service": "actor", "action": "controller", "controller": "integrator"}'
    r = console.client().post("/api/control", content=body, headers=headers)
    assert r.status_code == 403 and r.json()["reason"] == "untrusted" and why in r.json()["message"]
    assert console.server.status()["control_requests"] == 0 and console.actor.requested == "po4ao"
    same = console.client().post("/api/control", content=body, headers={"Content-Type": "application/json",
                                                                         "Origin": "http://testserver"})
    assert same.status_code == 200 and same.json()["accepted"]  # the page itself (TestClient's host)


def test_parse_control_fills_the_defaults():
    assert parse_control({"service": "plant", "action": "safe_mode", "on": True}) == \
        {"service": "plant", "action": "safe_mode", "controller": "", "value": 0.0, "on": True}
    assert parse_control({"service": "actor", "action": "gain", "value": 1})["value"] == 1.0
    with pytest.raises(BadRequest):
        parse_control({"service": "actor", "action": "gain", "value": math.inf})


def test_a_console_without_its_token_is_refused_untrusted_and_counted(console):
    untrusted = ControlClient(console.bus, console.keys)  # never started: holds no console token
    r = console.client(untrusted).post("/api/control", json={"service": "actor", "action": "gain", "value": 0.2})
    assert r.status_code == 200
    a = r.json()
    assert not a["accepted"] and a["reason"] == "untrusted"
    assert console.actor.gain == 0.4 and console.actor.changes == 0
    assert console.server.status()["rejected_control_untrusted"] == 1


def test_no_answer_is_a_504_with_a_clear_message(console):
    r = console.client().post("/api/control", json={"service": "learner", "action": "pause"})
    assert r.status_code == 504
    a = r.json()
    assert a["reason"] == "timeout" and "learner" in a["message"] and LOOP in a["message"]
    assert console.client().get("/api/state").json()["services"]["learner"]["answer"]["reason"] == "timeout"


def test_image_endpoints_serve_pngs_of_the_arrays_shapes(console):
    c = console.client()
    assert c.get("/api/image/psf.png").status_code == 404  # no Science yet
    pub = console.actor_bus.publisher(console.keys.science, kind="lossy")
    pub.put(encode(science(3)))
    assert console.feed.tick()
    for kind, size in (("residual", (8, 8)), ("command", (3, 3)), ("psf", (6, 6))):
        r = c.get(f"/api/image/{kind}.png")
        assert r.status_code == 200 and r.headers["content-type"] == "image/png"
        im = Image.open(io.BytesIO(r.content))
        assert im.format == "PNG" and im.size == size, kind
    assert c.get("/api/image/slopes.png").status_code == 404
    snap = c.get("/api/state").json()
    assert snap["science"]["frame"] == 3 and snap["residual_nm"] == 120.0
