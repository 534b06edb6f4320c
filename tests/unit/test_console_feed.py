"""The console's feed (po4ao.console.feed): decimated, bounded series and the latest values, fed by
Status and Science over a FakeBus; the images it serves (po4ao.console.images)."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
from PIL import Image

from po4ao.common.transport.fakebus import FakeBus, FakeNetwork
from po4ao.common.transport.keys import Keys
from po4ao.common.transport.messages import Science, Status, encode
from po4ao.console.feed import MAX_POINTS, Feed, Series, finite
from po4ao.console.images import Images, on_grid, render

LOOP = "console-test"


class Clock:
    """A hand-moved monotonic clock [s]."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def science(frame: int, residual_nm: float = 120.0, n_pupil: int = 8, n_px: int = 6, n_act: int = 5) -> Science:
    rmap = np.zeros((n_pupil, n_pupil), np.float32)
    rmap[2:6, 2:6] = np.linspace(-50, 50, 16, dtype=np.float32).reshape(4, 4)
    psf = np.full((n_px, n_px), 1e-3, np.float32)
    psf[n_px // 2, n_px // 2] = 0.6
    return Science(loop=LOOP, seq=frame, frame=frame, strehl=0.5, strehl_long=0.4, psf=psf, residual_nm=residual_nm,
                   residual_map=rmap, command=np.linspace(-0.2, 0.2, n_act, dtype=np.float32), psf_long=psf.copy())


def status(service: str, seq: int, counters: dict, state: str = "running", message: str = "") -> bytes:
    return encode(Status(loop=LOOP, seq=seq, service=service, state=state, counters=counters, message=message))


@pytest.fixture
def loop():
    net = FakeNetwork()
    console, plant = FakeBus(net, role="client"), FakeBus(net, role="plant")
    clock = Clock()
    feed = Feed(console, Keys(LOOP), period_s=1.0, history_s=5.0, clock=clock).start()
    yield feed, plant, clock
    plant.close()
    console.close()


def test_series_keeps_one_point_per_period_and_the_newest_maxlen():
    s = Series(period_s=1.0, maxlen=5)
    kept = [s.add(i / 10, float(i)) for i in range(100)]  # t = 0.0, 0.1, ..., 9.9 s
    assert sum(kept) == 10  # one per 1 s bucket: t = 0, 1, ..., 9
    assert list(s.t) == [5.0, 6.0, 7.0, 8.0, 9.0] and list(s.v) == [50.0, 60.0, 70.0, 80.0, 90.0]
    assert not s.add(10.5, float("nan")) and s.add(10.6, 1.0) and list(s.t)[-1] == 10.6
    assert not s.add(9.0, 2.0)  # time never goes back in a series


def test_science_is_decoded_once_per_tick_and_sampled_once_per_period(loop):
    feed, plant, clock = loop
    pub = plant.publisher(Keys(LOOP).science, kind="lossy")
    assert not feed.tick()  # nothing received yet
    for f in range(50):  # 50 Science messages within one period: one point
        pub.put(encode(science(f, residual_nm=100.0 + f)))
    assert feed.tick() and not feed.tick()  # the newest decoded, once
    assert feed.science.frame == 49 and feed.science_seq == 50
    clock.t += 0.5
    pub.put(encode(science(50, residual_nm=300.0)))
    assert feed.tick()
    assert feed.series["residual_nm"].as_dict() == {"t": [0.0], "v": [149.0]}  # same bucket: not kept
    for k in range(1, 20):  # 20 s more, one message per second: the series holds the newest 5 s
        clock.t += 1.0
        pub.put(encode(science(50 + k, residual_nm=float(k))))
        feed.tick()
    r = feed.series["residual_nm"]
    assert len(r) == 5 and list(r.v) == [15.0, 16.0, 17.0, 18.0, 19.0]
    assert list(feed.series["strehl"].v) == [0.5] * 5
    snap = feed.snapshot()
    assert snap["residual_nm"] == 19.0 and snap["science"]["frame"] == 69 and snap["science"]["strehl_long"] == 0.4


def test_status_latest_values_series_and_the_controller_in_the_loop(loop):
    feed, plant, clock = loop
    k = Keys(LOOP)
    pubs = {s: plant.publisher(k.status(s), kind="reliable") for s in ("plant", "actor", "learner")}
    token = plant.liveliness_token(k.alive_token("plant", plant.zid))
    for i in range(3):
        pubs["actor"].put(status("actor", i, {"frames": 100 * i, "latency_us_p50": 150.0 + i, "latency_us_p99": 300.0},
                                 state="policy", message="tiny, controller po4ao, integrator in the loop, policy 2"))
        pubs["learner"].put(status("learner", i, {"cycles": i, "policy_loss": 0.5}))
        clock.t += 1.0
    pubs["plant"].put(status("plant", 0, {"frames": 500, "safe_mode_frames": 7, "dropped_frames": 2, "residual_nm": 88.0}))
    snap = feed.snapshot()
    json.dumps(snap, allow_nan=False)  # what the page parses: no NaN anywhere
    a, ln, p = snap["services"]["actor"], snap["services"]["learner"], snap["services"]["plant"]
    assert a["state"] == "policy" and a["counters"]["frames"] == 200 and a["controller"] == "integrator"
    assert not a["alive"] and p["alive"]
    assert feed.series["actor.latency_us_p50"].as_dict() == {"t": [0.0, 1.0, 2.0], "v": [150.0, 151.0, 152.0]}
    assert len(feed.series["learner.dynamics_loss"]) == 0 and ln["counters"]["cycles"] == 2  # no loss before a cycle
    assert snap["residual_nm"] == 88.0  # no Science yet: the plant's status gauge
    # the control state, once a service answered, names the controller
    feed.set_reply("actor", {"state": {"controller": "po4ao", "gain": 0.4}}, answer=False)
    assert feed.snapshot()["services"]["actor"]["controller"] == "po4ao"
    token.close()
    assert not feed.snapshot()["services"]["plant"]["alive"]
    # a payload that is not a Status is counted, not kept
    pubs["plant"].put(b"\x81\xa1x\x01")
    assert feed.rejected == 1 and feed.latest_status("plant").counters["frames"] == 500


def test_finite_replaces_nan_and_inf_recursively():
    assert finite({"a": [1.0, float("nan")], "b": {"c": float("inf"), "d": "x"}, "e": 3}) == \
        {"a": [1.0, None], "b": {"c": None, "d": "x"}, "e": 3}


def test_images_have_the_arrays_shapes_and_are_rendered_once_per_science_frame():
    clock = Clock()
    mask = np.zeros((3, 3), bool)
    mask[[0, 1, 1, 1, 2], [1, 0, 1, 2, 1]] = True  # a plus: 5 actuators
    current = {"sci": science(1), "seq": 1}
    images = Images(lambda: (current["sci"], current["seq"], mask), min_period_s=0.25, clock=clock)
    sizes = {}
    for kind in ("residual", "command", "psf"):
        png = images.png(kind)
        im = Image.open(io.BytesIO(png))
        assert im.format == "PNG" and im.mode == "RGBA"
        sizes[kind] = im.size
    assert sizes == {"residual": (8, 8), "command": (3, 3), "psf": (6, 6)}
    assert images.renders == 3
    images.png("psf")
    assert images.renders == 3  # same frame: the cached PNG
    current.update(sci=science(2), seq=2)
    images.png("psf")
    assert images.renders == 3  # a new frame within min_period_s: still the cached one
    clock.t += 0.3
    images.png("psf")
    assert images.renders == 4
    # the DM map: actuators where the mask is, transparent elsewhere
    rgba = np.asarray(Image.open(io.BytesIO(images.png("command"))))
    assert (rgba[..., 3] > 0).tolist() == mask.tolist()
    # the residual map: transparent outside the pupil (where the plant writes 0), piston removed
    rgba = np.asarray(Image.open(io.BytesIO(images.png("residual"))))
    pupil = np.asarray(current["sci"].residual_map) != 0
    assert (rgba[..., 3] > 0).tolist() == pupil.tolist()
    flat = science(3)
    flat.residual_map[2:6, 2:6] = 70.0  # piston only: the middle of the colour map everywhere in the pupil
    rgba = np.asarray(Image.open(io.BytesIO(render("residual", flat, None))))
    assert len({tuple(p) for p in rgba[2:6, 2:6].reshape(-1, 4)}) == 1
    # a closed loop's map: a piston far above its shape (the DM has no piston, the turbulence's drifts):
    # the shape spans the colour map, red and blue, not one saturated disc
    sloped = science(4)
    sloped.residual_map[2:6, 2:6] = 1000.0 + 10.0 * np.arange(4)[:, None]  # a tilt of +-15 nm on 1000 nm
    rgba = np.asarray(Image.open(io.BytesIO(render("residual", sloped, None)))).astype(int)
    red_minus_blue = rgba[2:6, 2:6, 0] - rgba[2:6, 2:6, 2]
    assert (red_minus_blue[0] < -50).all() and (red_minus_blue[3] > 50).all()  # the ends of RdBu_r
    with pytest.raises(KeyError):
        images.png("slopes")


def test_the_page_gets_a_thinned_series_of_the_same_points_from_poll_to_poll():
    """A full history (600 s at 4 Hz) goes to the page as at most MAX_POINTS points, the newest
    included, the same points kept as new ones come: /api/state stays small at 3 Hz."""
    s = Series(period_s=0.25, maxlen=2400)
    for i in range(3000):
        s.add(i * 0.25, float(i))
    d = s.as_dict()
    assert 300 < len(d["t"]) <= MAX_POINTS and d["v"][-1] == 2999.0 and d["t"] == sorted(d["t"])
    k = d["v"][1] - d["v"][0]  # the values are the points' numbers: every k-th point ever added
    assert k > 1 and all(v % k == 0 for v in d["v"][:-1]) and d["v"][0] < 600 + k
    s.add(3000 * 0.25, 3000.0)
    after = s.as_dict()
    assert set(d["v"][:-1]) <= set(after["v"]) and after["v"][-1] == 3000.0
    short = Series(period_s=1.0, maxlen=10)
    for i in range(5):
        short.add(float(i), float(i))
    assert short.as_dict() == {"t": [0.0, 1.0, 2.0, 3.0, 4.0], "v": [0.0, 1.0, 2.0, 3.0, 4.0]}


def test_dm_grid_and_a_science_without_the_command_mask():
    mask = np.array([[True, False], [True, True]])
    g = on_grid(np.array([1.0, 2.0, 3.0]), mask)
    assert g[0, 0] == 1.0 and np.isnan(g[0, 1]) and g[1, 0] == 2.0 and g[1, 1] == 3.0
    assert render("command", science(1), None) is None  # no calibration yet
    assert render("command", science(1, n_act=4), mask) is None  # the wrong actuator count
