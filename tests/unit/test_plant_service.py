"""The plant service's frame accounting, on the in-process bus and simulated time.

A `SimClock` stands in for the plant's clock: time moves only when the plant waits (a paced sleep,
the tick, a command deadline), and the events scheduled meanwhile (a fake actor's answer, a token
appearing) run at their time. A `FakeActor` holds an actor token and answers each Obs after the
latency its pattern gives, so lockstep and realtime runs are exact and take no real time.

Pattern letters, one per frame: 'o' an answer within the tick (0.3 period after the Obs), 'l' an
answer 1.5 periods after it (after the tick; realtime: stale in the next frame), 'n' no answer,
'b' an answer that comes after the tick while the plant is busy (the actor takes 1.5 periods of the
plant's own time, so the plant finds the command only once its tick has passed), 'x' the actor's
token goes (no answer from then on).
"""

from __future__ import annotations

import heapq
import itertools

import numpy as np
import pytest

from po4ao.common.config import BusConfig
from po4ao.common.transport.fakebus import FakeBus, FakeNetwork
from po4ao.common.transport.keys import Keys
from po4ao.common.transport.messages import Cmd, Obs, Status, decode, encode
from po4ao.plant.options import PlantOptions
from po4ao.plant.service import PlantService
from po4ao.plant.stepper import SystemStepper

LOOP = "unit"
PERIOD = 1 / 500  # tiny's loop_hz [s]
ON_TIME, LATE = 0.3 * PERIOD, 1.5 * PERIOD  # [s]
UNIT = 1e-5  # frame t's command is (t + 1) * UNIT on every actuator: which frame's command the DM got


class SimClock:
    """Simulated time with the plant's clock interface (po4ao.plant.clock.Clock) and scheduled events."""

    def __init__(self, t0_s: float = 100.0):
        self.ns = round(t0_s * 1e9)
        self._events: list = []
        self._order = itertools.count()

    def perf_counter(self) -> float:
        return self.ns / 1e9

    def perf_counter_ns(self) -> int:
        return self.ns

    def time_ns(self) -> int:
        return 1_700_000_000 * 10**9 + self.ns

    def at(self, t_s: float, fn) -> None:
        """Run `fn()` once time reaches `t_s` [s]."""
        heapq.heappush(self._events, (round(t_s * 1e9), next(self._order), fn))

    def _run_until(self, t_ns: int, done=lambda: False) -> None:
        """Run the events due by `t_ns` in time order (time jumps to each) until `done()`; then, if not done, time is `t_ns`."""
        while not done() and self._events and self._events[0][0] <= t_ns:
            t, _, fn = heapq.heappop(self._events)
            self.ns = max(self.ns, t)
            fn()
        if not done():
            self.ns = max(self.ns, t_ns)

    def sleep_until(self, t: float) -> None:
        self._run_until(round(t * 1e9))

    def recv(self, sub, timeout_s: float):
        self._run_until(self.ns + round(max(timeout_s, 0.0) * 1e9), done=lambda: len(sub) > 0)
        return sub.try_recv()

    def wait(self, event, timeout_s: float) -> bool:
        self._run_until(self.ns + round(max(timeout_s, 0.0) * 1e9), done=event.is_set)
        return event.is_set()


class FakeActor:
    """Answers the plant's Obs on the FakeBus as `pattern[frame]` says (see the module docstring);
    `latency_s[frame]` overrides an answer's latency [s], `intruders[frame]` are payloads put first."""

    def __init__(self, net: FakeNetwork, clock: SimClock, n_act: int, pattern: str, join: bool = True):
        self.clock, self.n_act, self.pattern = clock, n_act, pattern
        self.latency_s: dict[int, float] = {}
        self.intruders: dict[int, list[bytes]] = {}
        self.keys = Keys(LOOP)
        self.bus = FakeBus(net, role="actor", cfg=BusConfig(loop=LOOP))
        self._pub = self.bus.publisher(self.keys.cmd, kind="latest")
        self.bus.subscribe_callback(self.keys.obs, self._on_obs)
        self.token = None
        self.obs_frames: list[int] = []
        if join:
            self.join()

    def join(self) -> None:
        self.token = self.bus.liveliness_token(self.keys.alive_token("actor", self.bus.zid))

    def cmd(self, frame: int, session: str | None = None) -> bytes:
        return encode(Cmd(loop=LOOP, session=self.bus.zid if session is None else session, frame=frame,
                          command=np.full(self.n_act, (frame + 1) * UNIT, np.float32), policy_version=0, controller="integrator"))

    def _on_obs(self, sample) -> None:
        frame = decode(sample.payload, Obs, loop=LOOP, n_act=self.n_act).frame
        self.obs_frames.append(frame)
        what = self.pattern[frame]
        if what == "x" and self.token is not None:
            self.token.close()
            self.token = None
        for payload in self.intruders.get(frame, []):
            self._pub.put(payload)
        if self.token is None or what == "n":
            return
        payload = self.cmd(frame)
        if what == "b":  # the plant is held up until after its tick, then finds the command
            self.clock.sleep_until(self.clock.perf_counter() + LATE)
            self._pub.put(payload)
            return
        latency = self.latency_s.get(frame, ON_TIME if what == "o" else LATE)
        self.clock.at(self.clock.perf_counter() + latency, lambda: self._pub.put(payload))


class Run:
    """A plant service on a FakeBus with a SimClock, and what it applied frame by frame."""

    def __init__(self, system, frames: int, pattern: str = "", actor: bool = True, join: bool = True, wait_actor: float = 0.0):
        self.clock = SimClock()
        self.t0 = self.clock.perf_counter()
        self.net = FakeNetwork(clock=self.clock)
        self.stepper = SystemStepper(system, frames=frames)
        self.applied: list[tuple[int, float, bool]] = []  # (frame, command[0], safe mode) as stepped
        advance = self.stepper.advance

        def spy(command, safe_mode=False, policy_version=0):
            self.applied.append((self.stepper.current.frame, float(command[0]), safe_mode))
            return advance(command, safe_mode=safe_mode, policy_version=policy_version)

        self.stepper.advance = spy
        self.bus = FakeBus(self.net, role="plant", cfg=BusConfig(loop=LOOP))
        self.actor = FakeActor(self.net, self.clock, system.geometry.n_valid, pattern, join) if actor else None
        self.statuses = self.bus.subscribe(Keys(LOOP).status("plant"), kind="fifo")
        self.service = PlantService(self.stepper, self.bus, Keys(LOOP), PlantOptions(frames=frames, wait_actor=wait_actor),
                                    clock=self.clock)

    def run(self) -> dict:
        self.summary = self.service.run()
        return self.summary

    def kinds(self) -> str:
        """Per applied frame: 'c' its own command, 'h' an earlier frame's command (held), 's' safe mode."""
        out = []
        for frame, c0, safe in self.applied:
            out.append("s" if safe else "c" if round(c0 / UNIT) - 1 == frame else "h")
        return "".join(out)

    def last_status(self) -> Status:
        last = None
        while (s := self.statuses.try_recv()) is not None:
            last = decode(s.payload, Status, loop=LOOP)
        return last


def _check_accounting(s: dict, frames: int) -> None:
    assert s["frames"] == frames
    assert s["cmd_frames"] + s["held_frames"] + s["safe_mode_frames"] == frames, s
    assert s["held_frames"] <= s["dropped_frames"] <= s["held_frames"] + s["safe_mode_frames"], s


@pytest.fixture
def lockstep(make_system):
    return make_system("tiny")


@pytest.fixture
def realtime(make_system):
    # cmd_timeout_s 10 ms: a command is held for at most 5 ticks at 500 Hz
    return make_system("tiny", 'plant.mode="realtime"', "plant.cmd_timeout_s=0.01")


# -- lockstep -------------------------------------------------------------------------------------

def test_lockstep_answers_every_frame_with_its_own_command(lockstep):
    r = Run(lockstep, 60, "o" * 60)
    s = r.run()
    _check_accounting(s, 60)
    assert (s["cmd_frames"], s["safe_mode_frames"], s["stale_cmds"], s["rejected_cmds"]) == (60, 0, 0, 0)
    assert r.kinds() == "c" * 60 and r.actor.obs_frames == list(range(60))
    assert s["latency_us_p50"] == pytest.approx(ON_TIME * 1e6) and s["latency_us_max"] == pytest.approx(ON_TIME * 1e6)
    assert r.clock.perf_counter() - r.t0 == pytest.approx(60 * ON_TIME)  # not paced: each frame as soon as answered
    st = r.last_status()
    assert st.state == "stopped" and st.counters["cmd_frames"] == 60 and st.counters["frames"] == 60


def test_lockstep_paced_steps_at_the_loop_rate(make_system):
    r = Run(make_system("tiny", "plant.paced=true"), 40, "o" * 40)
    s = r.run()
    assert s["cmd_frames"] == 40 and s["paced"] is True
    # one period before each frame's Obs, the answer 0.3 period after it, the next Obs at the next period
    assert r.clock.perf_counter() - r.t0 == pytest.approx(40 * PERIOD + ON_TIME)


def test_lockstep_without_an_actor_runs_safe_mode_after_waiting_for_one(lockstep):
    r = Run(lockstep, 30, actor=False, wait_actor=5.0)
    s = r.run()
    _check_accounting(s, 30)
    assert s["safe_mode_frames"] == 30 and s["cmd_frames"] == 0 and s["dropped_frames"] == 0
    assert r.kinds() == "s" * 30
    assert r.clock.perf_counter() - r.t0 == pytest.approx(5.0 + 30 * PERIOD)  # the wait, then a period a frame


def test_lockstep_actor_joining_late_takes_over_from_safe_mode(lockstep):
    """No actor at frame 0 (no wait): safe mode, one period a frame; its token appears during frame 4;
    it answers from frame 5 on and the plant leaves safe mode at once."""
    r = Run(lockstep, 20, "o" * 20, join=False)
    r.clock.at(r.t0 + 4.5 * PERIOD, r.actor.join)
    s = r.run()
    _check_accounting(s, 20)
    assert r.kinds() == "s" * 5 + "c" * 15
    assert (s["safe_mode_frames"], s["cmd_frames"]) == (5, 15)
    assert r.last_status().state == "stopped"


def test_lockstep_slow_actor_sends_the_plant_to_safe_mode_and_back(lockstep):
    """Frame 10's answer comes after cmd_timeout_s (1 s): safe mode. In safe mode the plant waits
    only a short grace per frame (20 ms at 500 Hz), so frames 11 and 12 (no answer) go quickly; the
    late answer to frame 10 arrives during frame 11 (stale), and frame 13's answer ends safe mode."""
    pattern = "o" * 10 + "lnn" + "o" * 11
    r = Run(lockstep, 24, pattern)
    r.actor.latency_s[10] = 1.01  # past the 1 s timeout, within frame 11's grace
    s = r.run()
    _check_accounting(s, 24)
    assert r.kinds() == "c" * 10 + "sss" + "c" * 11
    assert (s["cmd_frames"], s["safe_mode_frames"], s["stale_cmds"], s["dropped_frames"]) == (21, 3, 1, 0)
    # 10 answered frames, the 1 s timeout, the 20 ms grace twice, 11 answered frames
    assert r.clock.perf_counter() - r.t0 == pytest.approx(21 * ON_TIME + 1.0 + 2 * 0.02)


def test_lockstep_counts_rejected_commands_by_reason(lockstep):
    """A foreign session's command and one for a future frame never reach the DM: counted under
    rejected_cmds and rejected_cmds_<reason>."""
    r = Run(lockstep, 12, "o" * 12)
    for frame in (3, 7):
        r.actor.intruders[frame] = [r.actor.cmd(frame, session="0123abcd"),  # holds no actor token
                                    r.actor.cmd(frame + 1)]
    s = r.run()
    assert r.kinds() == "c" * 12
    assert (s["rejected_cmds"], s["rejected_cmds_publisher"], s["rejected_cmds_frame"]) == (4, 2, 2)
    assert r.last_status().counters["rejected_cmds_publisher"] == 2


# -- realtime -------------------------------------------------------------------------------------

def test_realtime_hand_built_pattern(realtime):
    """No command yet (safe, dropped: the actor is alive); on time; late (held, then stale); no
    answer (held up to 5 ticks in all, then safe); back; a command found after the tick (held); the
    actor's token gone (safe, not dropped)."""
    pattern = "nn" + "ooo" + "lll" + "nnnnnnn" + "oo" + "b" + "o" + "xnn"
    r = Run(realtime, len(pattern), pattern)
    s = r.run()
    assert r.kinds() == "ss" + "ccc" + "hhh" + "hhsssss" + "cc" + "h" + "c" + "sss"
    _check_accounting(s, len(pattern))
    assert (s["cmd_frames"], s["held_frames"], s["safe_mode_frames"]) == (6, 6, 10)
    assert s["dropped_frames"] == 2 + 3 + 7 + 1  # every tick a live actor missed
    assert s["stale_cmds"] == 3 and s["rejected_cmds"] == 0
    assert s["latency_us_max"] == pytest.approx(ON_TIME * 1e6)
    # a tick a period: the busy frame, under a period late, does not shift the ticks after it
    assert r.clock.perf_counter() - r.t0 == pytest.approx(22 * PERIOD)


def test_realtime_with_no_actor_is_all_safe_mode_and_nothing_dropped(realtime):
    r = Run(realtime, 40, actor=False)
    s = r.run()
    _check_accounting(s, 40)
    assert (s["safe_mode_frames"], s["dropped_frames"], s["held_frames"]) == (40, 0, 0)
    assert r.clock.perf_counter() - r.t0 == pytest.approx(40 * PERIOD)


@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_realtime_accounting_under_random_patterns(realtime, seed):
    rng = np.random.default_rng(seed)
    frames = 300
    pattern = "".join(rng.choice(list("olnb"), size=frames - 3, p=[0.5, 0.2, 0.2, 0.1])) + "ooo"
    r = Run(realtime, frames, pattern)
    s = r.run()
    _check_accounting(s, frames)
    kinds = r.kinds()
    assert s["cmd_frames"] == pattern.count("o") == kinds.count("c")  # an answer within the tick is never missed
    assert s["held_frames"] == kinds.count("h") and s["safe_mode_frames"] == kinds.count("s")
    assert s["dropped_frames"] == s["held_frames"] + s["safe_mode_frames"]  # the actor was alive throughout
    assert s["stale_cmds"] == pattern.count("l")
    assert "h" * 6 not in kinds and "sh" not in kinds  # held at most 5 ticks, and only an actor's command
    for i, k in enumerate(kinds):
        if k == "h":  # a held tick applies the command of the tick before it
            assert r.applied[i][1] == r.applied[i - 1][1]
    assert "hhhhhs" in kinds  # this pattern also exhausts the hold at least once
