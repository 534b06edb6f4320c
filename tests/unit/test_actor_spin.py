"""The actor's between-frames polling (`spin_wait`): when it is chosen, and that it returns as soon
as an Obs is buffered or at its deadline."""

from __future__ import annotations

import threading
import time

import pytest

from po4ao.actor.options import ActorOptions
from po4ao.actor.service import poll_for_obs, spin_wanted
from po4ao.common.transport.bus_types import Sample, Subscription


@pytest.mark.parametrize("placement, want", [
    ({"cpus": [3], "realtime": True}, True),
    ({"cpus": [3], "realtime": False}, False),  # a shared core at normal priority: polling takes its time
    ({"cpus": [0, 1], "realtime": True}, False),
    ({}, False),
])
def test_auto_polls_only_on_a_core_of_its_own(placement, want):
    on, why = spin_wanted("auto", placement)
    assert on is want and why


def test_on_and_off_override_the_placement():
    assert spin_wanted("on", {})[0] is True
    assert spin_wanted("off", {"cpus": [3], "realtime": True})[0] is False


def test_an_unknown_mode_is_refused():
    with pytest.raises(ValueError, match="--spin-wait"):
        ActorOptions(controller="integrator", spin_wait="sometimes").check()


def test_poll_returns_at_the_deadline_when_nothing_comes():
    sub = Subscription("a/b", "latest", 4)
    ticks = iter(range(0, 100, 10))  # a fake clock [ns]: the deadline passes on the 4th look
    assert poll_for_obs(sub, 35, clock=lambda: next(ticks)) is False


def test_poll_returns_when_a_sample_is_pushed_from_another_thread():
    sub = Subscription("a/b", "latest", 4)
    pusher = threading.Timer(0.05, lambda: sub._push(Sample(b"x", "a/b", time.perf_counter_ns())))
    pusher.start()
    try:
        assert poll_for_obs(sub, time.perf_counter_ns() + int(30e9)) is True
    finally:
        pusher.join()
    assert len(sub) == 1
