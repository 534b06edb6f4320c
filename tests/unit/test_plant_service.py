"""The plant service's frame accounting, on the in-process bus and simulated time.

A `SimClock` stands in for the plant's clock: time moves only when the plant waits (a paced sleep,
the tick, a command deadline), and the events scheduled meanwhile (a fake actor's answer, a token
appearing) run at their time. A `FakeActor` holds an actor token and answers each Obs after the
latency its pattern gives, so lockstep and realtime runs are exact and take no real time.

Pattern letters, one per frame: 'o' an answer within the tick (0.3 period after the Obs), 'l' an
answer 1.5 periods after it (after the tick; realtime: stale in the next frame), 'n' no answer,
'b' an answer that comes after the tick while the plant is busy (the actor takes 1.5 periods of the
plant's own time, so the plant finds the command only once its tick has passed), 'e' an answer
within the tick after which the actor exits at once (its token goes as soon as the command left),
'x' the actor's token goes (no answer from then on).

Every run also checks the Obs's applied_* fields against what the stepper applied, frame for frame
(`_check_applied`), and the fault-injection tests check the plant's injected drops against their
schedule, its counters and its telemetry.
"""

from __future__ import annotations

import heapq
import itertools

import h5py
import numpy as np
import pytest

from po4ao.common import telemetry as telemetry_mod
from po4ao.common.config import BusConfig
from po4ao.common.transport.fakebus import FakeBus, FakeNetwork
from po4ao.common.transport.keys import Keys
from po4ao.common.transport.messages import (
    APPLIED_SOURCES,
    Cmd,
    Obs,
    OpticalGains,
    Status,
    decode,
    encode,
)
from po4ao.plant.injection import DropInjector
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
        self.obs: list[Obs] = []
        """Every Obs received, decoded."""
        self.overshoot: set[int] = set()
        """Frames whose command puts actuator 1 past the stroke (+1.5): the plant must clamp it."""
        if join:
            self.join()

    def join(self) -> None:
        self.token = self.bus.liveliness_token(self.keys.alive_token("actor", self.bus.zid))

    def cmd(self, frame: int, session: str | None = None) -> bytes:
        command = np.full(self.n_act, (frame + 1) * UNIT, np.float32)
        if frame in self.overshoot:
            command[1] = 1.5
        return encode(Cmd(loop=LOOP, session=self.bus.zid if session is None else session, frame=frame,
                          command=command, policy_version=0, controller="integrator"))

    def _on_obs(self, sample) -> None:
        obs = decode(sample.payload, Obs, loop=LOOP, n_act=self.n_act)
        frame = obs.frame
        self.obs_frames.append(frame)
        self.obs.append(obs)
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
        if what == "e":  # the last answer, and the actor is gone before the plant reads it
            def last(payload=payload):
                self._pub.put(payload)
                self.token.close()
                self.token = None
            self.clock.at(self.clock.perf_counter() + ON_TIME, last)
            return
        latency = self.latency_s.get(frame, ON_TIME if what == "o" else LATE)
        self.clock.at(self.clock.perf_counter() + latency, lambda: self._pub.put(payload))


class Run:
    """A plant service on a FakeBus with a SimClock, and what it applied frame by frame."""

    def __init__(self, system, frames: int, pattern: str = "", actor: bool = True, join: bool = True, wait_actor: float = 0.0,
                 telemetry=None):
        self.clock = SimClock()
        self.t0 = self.clock.perf_counter()
        self.net = FakeNetwork(clock=self.clock)
        self.telemetry_path = telemetry
        self._tw = telemetry_mod.TelemetryWriter(telemetry) if telemetry is not None else None
        self.stepper = SystemStepper(system, frames=frames, telemetry=self._tw)
        self.applied: list[tuple[int, float, bool]] = []  # (frame, command[0], safe mode) as stepped
        self.commands: list[np.ndarray] = []  # the whole command of each step, as given to the stepper
        advance = self.stepper.advance

        def spy(command, safe_mode=False, **kw):
            self.applied.append((self.stepper.current.frame, float(command[0]), safe_mode))
            self.commands.append(np.array(command, dtype=float))
            return advance(command, safe_mode=safe_mode, **kw)

        self.stepper.advance = spy
        self.bus = FakeBus(self.net, role="plant", cfg=BusConfig(loop=LOOP))
        self.actor = FakeActor(self.net, self.clock, system.geometry.n_valid, pattern, join) if actor else None
        self.statuses = self.bus.subscribe(Keys(LOOP).status("plant"), kind="fifo")
        self.service = PlantService(self.stepper, self.bus, Keys(LOOP), PlantOptions(frames=frames, wait_actor=wait_actor),
                                    clock=self.clock)

    def run(self) -> dict:
        self.summary = self.service.run()
        _check_applied(self)
        if self._tw is not None:
            self._tw.close()
        return self.summary

    def telemetry(self) -> dict:
        """The plant group of the run's telemetry file."""
        return telemetry_mod.read(self.telemetry_path)["plant"]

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


def _check_applied(r: Run) -> None:
    """Obs t+1 says exactly what the stepper applied for frame t: its command clamped to +-1, and, from
    the command's value (frame t's own is (t + 1) * UNIT), 'actor' with frame t, 'held' with the earlier
    frame it answered, or 'safe' with -1; frame 0 says 'none'. Obs.safe_mode agrees."""
    if r.actor is None:
        return
    obs = r.actor.obs
    assert [o.frame for o in obs] == list(range(len(obs))) and len(obs) == len(r.applied)
    first = obs[0]
    assert (first.applied_source, first.applied_frame, first.safe_mode) == ("none", -1, False)
    assert first.applied_command.dtype == np.float32 and not first.applied_command.any()
    for (frame, c0, safe), command, o in zip(r.applied, r.commands, obs[1:]):
        assert o.frame == frame + 1
        np.testing.assert_array_equal(o.applied_command, np.clip(command, -1.0, 1.0).astype(np.float32))
        answered = round(c0 / UNIT) - 1
        want = ("safe", -1) if safe else ("actor", frame) if answered == frame else ("held", answered)
        assert answered < frame or safe or answered == frame
        assert (o.applied_source, o.applied_frame) == want, frame
        assert o.safe_mode == safe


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


def test_lockstep_prefetch_gives_the_same_frames(lockstep):
    """Measuring frame t + 1 while the actor answers frame t (loop delay 2) changes nothing the
    actor sees or the plant records."""
    runs, prefetched = [], []
    for ahead in (False, True):
        r = Run(lockstep, 40, "o" * 40)
        r.service.opts.lockstep_prefetch = ahead
        prefetch = r.stepper.prefetch
        r.stepper.prefetch = lambda prefetch=prefetch: prefetched.append(prefetch()) or prefetched[-1]
        runs.append((r, r.run()))
    (plain, s0), (ahead, s1) = runs
    assert lockstep.delay == 2 and prefetched == [True] * 40  # only the second run, every frame measured ahead
    assert [o.frame for o in ahead.actor.obs] == [o.frame for o in plain.actor.obs]
    for a, b in zip(ahead.actor.obs, plain.actor.obs):
        np.testing.assert_array_equal(a.obs, b.obs)
        assert a.residual_nm == b.residual_nm
    assert s1["residual_nm_rms"] == s0["residual_nm_rms"] and s1["cmd_frames"] == s0["cmd_frames"] == 40


def test_a_command_that_came_before_its_actors_token_went_is_applied(make_system):
    """An actor that answers its last frame and exits at once: its Cmd arrived while it held its
    token, the plant reads it after the token went (it was measuring the next frame meanwhile), and
    applies it. A Cmd of that session that arrives after its token went (a period later: paced) is refused."""
    r = Run(make_system("tiny", "plant.paced=true"), 6, "ooeooo")
    r.actor.intruders[3] = [r.actor.cmd(3, session=r.actor.bus.zid)]  # the departed session, after it went
    s = r.run()
    assert r.kinds() == "cccsss"
    assert s["cmd_frames"] == 3 and s["rejected_cmds"] == s["rejected_cmds_publisher"] == 1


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


# -- applied_* --------------------------------------------------------------------------------------

@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_applied_command_is_the_clamped_command(lockstep, realtime, mode):
    """An actuator commanded past the stroke: the next Obs says +1, what the DM took (the check of
    every run compares each Obs with the stepper's command clamped)."""
    r = Run(lockstep if mode == "lockstep" else realtime, 12, "o" * 12)
    r.actor.overshoot = {3, 4}
    r.run()
    assert r.commands[3][1] == pytest.approx(1.5)
    assert r.actor.obs[4].applied_command[1] == 1.0 and r.actor.obs[5].applied_command[1] == 1.0
    assert r.actor.obs[6].applied_command[1] == np.float32(6 * UNIT)  # frame 5: back in range


def test_realtime_first_frames_without_an_actor_say_safe_then_actor(realtime):
    """The actor answers from frame 3 on: Obs 1-3 say 'safe', Obs 4 'actor' with frame 3."""
    r = Run(realtime, 10, "nnn" + "o" * 7)
    r.run()
    got = [(o.applied_source, o.applied_frame) for o in r.actor.obs[:6]]
    assert got == [("none", -1), ("safe", -1), ("safe", -1), ("safe", -1), ("actor", 3), ("actor", 4)]


# -- fault injection -----------------------------------------------------------------------------------

class ScriptedDrops:
    """An injector with a hand-written schedule: 'd' drops that frame's command, anything else keeps it."""

    enabled, fraction, max_burst = True, 0.5, 8

    def __init__(self, schedule: str):
        self.schedule, self.i = schedule, 0

    def reset(self, seed: int) -> None:
        self.i = 0

    def drop(self) -> bool:
        self.i += 1
        return self.i <= len(self.schedule) and self.schedule[self.i - 1] == "d"


def _marks(r: Run) -> np.ndarray:
    """The frames the telemetry marks as injected drops."""
    return np.flatnonzero(r.telemetry()["injected_drop"])


def test_lockstep_injected_drops_hold_the_last_command(lockstep, tmp_path):
    """Frame 0 dropped: nothing to hold, safe mode; frames 4-5 dropped: frame 3's command held (not
    safe mode); frame 9 dropped but unanswered: an ordinary timeout (safe), no injected drop."""
    pattern = "o" * 9 + "n" + "o" * 4
    drops = "d..." + "dd" + "..." + "d" + "...."
    r = Run(lockstep, len(pattern), pattern, telemetry=tmp_path / "t.h5")
    r.service.injector = ScriptedDrops(drops)
    s = r.run()
    assert r.kinds() == "s" + "ccc" + "hh" + "ccc" + "s" + "cccc"
    _check_accounting(s, len(pattern))
    assert (s["injected_drops"], s["dropped_frames"], s["held_frames"], s["safe_mode_frames"]) == (3, 3, 2, 2)
    assert [(o.applied_source, o.applied_frame) for o in r.actor.obs[5:7]] == [("held", 3), ("held", 3)]
    tm = r.telemetry()
    assert list(_marks(r)) == [0, 4, 5]
    assert [APPLIED_SOURCES[c] for c in tm["command_source"]] == [
        {"c": "actor", "h": "held", "s": "safe"}[k] for k in r.kinds()]
    assert list(tm["command_frame"][:7]) == [-1, 1, 2, 3, 3, 3, 6]
    assert tm["injected_drop"].dtype == np.uint8
    with h5py.File(r.telemetry_path) as f:
        for name in ("injected_drop", "command_source", "command_frame"):
            assert f["plant"][name].attrs["unit"] and f["plant"][name].attrs["doc"]
    assert r.last_status().counters["injected_drops"] == 3


def test_realtime_injected_drops_are_missed_ticks(realtime, tmp_path):
    """Seven dropped commands in a row: held 5 ticks (cmd_timeout_s), then safe; a late answer in a
    dropped frame is a missed tick of its own (held), not an injected drop."""
    pattern = "oo" + "o" * 7 + "o" + "l" + "ooo"
    drops = ".." + "d" * 7 + "." + "d" + "..."
    r = Run(realtime, len(pattern), pattern, telemetry=tmp_path / "t.h5")
    r.service.injector = ScriptedDrops(drops)
    s = r.run()
    assert r.kinds() == "cc" + "hhhhhss" + "c" + "h" + "ccc"
    _check_accounting(s, len(pattern))
    assert (s["injected_drops"], s["dropped_frames"], s["held_frames"], s["safe_mode_frames"], s["cmd_frames"]) == (7, 8, 6, 2, 6)
    assert s["stale_cmds"] == 1
    assert list(_marks(r)) == list(range(2, 9))


@pytest.fixture
def injecting(make_system):
    return make_system("tiny", "plant.inject_drop_fraction=0.1", "plant.inject_drop_burst=4")


def _schedule(fraction: float, burst: int, seed: int, frames: int) -> np.ndarray:
    inj = DropInjector(fraction, burst, seed)
    return np.array([inj.drop() for _ in range(frames)])


def test_lockstep_injection_from_the_config(injecting, lockstep, tmp_path):
    """With an actor that answers every frame, the dropped frames are exactly the seed's schedule:
    each held (or safe when nothing is held), marked in the telemetry, counted once; the same run again
    gives the same frames and residuals; the turbulence is the run's without injection."""
    frames = 3000
    r = Run(injecting, frames, "o" * frames, telemetry=tmp_path / "a.h5")
    s = r.run()
    _check_accounting(s, frames)
    sched = _schedule(0.1, 4, injecting.cfg.plant.seed, frames)
    marks = _marks(r)
    assert list(marks) == list(np.flatnonzero(sched))
    assert s["injected_drops"] == len(marks) == s["dropped_frames"] == s["held_frames"] + s["safe_mode_frames"]
    assert s["cmd_frames"] == frames - len(marks)
    kinds = np.array(list(r.kinds()))
    assert set(kinds[marks]) <= {"h", "s"} and set(np.delete(kinds, marks)) == {"c"}
    assert abs(len(marks) / frames - 0.1) < 0.04  # about 4 sigma for ~120 bursts
    assert r.last_status().counters["injected_drops"] == s["injected_drops"]

    again = Run(injecting, frames, "o" * frames, telemetry=tmp_path / "b.h5")
    again.run()
    assert list(_marks(again)) == list(marks)
    assert np.array_equal(again.stepper.series("residual_nm"), r.stepper.series("residual_nm"))

    plain = Run(lockstep, frames, "o" * frames)
    p = plain.run()
    assert p["injected_drops"] == 0 and p["held_frames"] == 0
    assert np.array_equal(plain.stepper.series("open_loop_nm"), r.stepper.series("open_loop_nm"))
    assert not np.array_equal(plain.stepper.series("residual_nm"), r.stepper.series("residual_nm"))


def test_realtime_injection_drops_only_commands_on_time(make_system, tmp_path):
    """Under a random answer pattern, the injected drops are the scheduled frames whose command came on
    time; every frame is still counted once."""
    system = make_system("tiny", 'plant.mode="realtime"', "plant.cmd_timeout_s=0.01",
                         "plant.inject_drop_fraction=0.1", "plant.inject_drop_burst=4")
    rng = np.random.default_rng(5)
    frames = 600
    pattern = "".join(rng.choice(list("olnb"), size=frames, p=[0.7, 0.1, 0.1, 0.1]))
    r = Run(system, frames, pattern, telemetry=tmp_path / "t.h5")
    s = r.run()
    _check_accounting(s, frames)
    sched = _schedule(0.1, 4, system.cfg.plant.seed, frames)
    on_time = np.array([c == "o" for c in pattern])
    assert list(_marks(r)) == list(np.flatnonzero(sched & on_time))
    assert s["injected_drops"] == int(np.sum(sched & on_time)) > 0
    assert s["cmd_frames"] == int(np.sum(on_time & ~sched))


# -- the injector's schedule -----------------------------------------------------------------------------

def test_injector_schedule_share_bursts_and_determinism():
    frames, fraction, burst = 400_000, 0.05, 4
    a = _schedule(fraction, burst, 11, frames)
    # the share: ~8000 bursts, its standard deviation ~6e-4
    assert abs(a.mean() - fraction) < 0.003
    inj = DropInjector(fraction, burst, 11)
    for _ in range(frames):
        inj.drop()
    lengths = inj.bursts
    assert lengths[0] == 0 and np.all(lengths[1:] > 0)  # every length 1 .. burst, the longest reached
    assert int(np.dot(np.arange(burst + 1), lengths)) >= a.sum() > int(np.dot(np.arange(burst + 1), lengths)) - burst
    # uniform lengths: each about a quarter of the bursts
    assert np.allclose(lengths[1:] / lengths.sum(), 1 / burst, atol=0.03)
    # runs of dropped frames: bursts, or abutting bursts
    edges = np.flatnonzero(np.diff(np.r_[0, a.astype(np.int8), 0]))
    runs = edges[1::2] - edges[::2]
    assert runs.min() == 1 and runs.max() >= burst and np.sum(runs > burst) < 0.05 * len(runs)
    assert np.array_equal(_schedule(fraction, burst, 11, 5000), a[:5000])  # the seed's schedule
    assert not np.array_equal(_schedule(fraction, burst, 12, 5000), a[:5000])


def test_injector_off_draws_nothing_and_keeps_every_frame():
    inj = DropInjector(0.0, 3, 1)
    assert not inj.enabled and not any(inj.drop() for _ in range(1000)) and inj.bursts.sum() == 0
    with pytest.raises(ValueError):
        DropInjector(1.0, 1, 0)


def test_lockstep_training_waits_for_an_actor_that_waits_for_its_learner(make_system):
    """With po4ao.cycles_per_episode the actor may hold an episode's first answer until the learner's
    weights are in: lockstep waits for a live actor up to sync_timeout_s + 5 s (frame 10's answer
    after 20 s is taken, no safe mode), and gives up at once when the actor's token goes (frame 15)."""
    system = make_system("tiny", "po4ao.cycles_per_episode=2", "po4ao.sync_timeout_s=30")
    r = Run(system, 20, "o" * 15 + "x" + "n" * 4)
    r.actor.latency_s[10] = 20.0
    s = r.run()
    _check_accounting(s, 20)
    assert r.kinds() == "c" * 15 + "s" * 5
    assert (s["cmd_frames"], s["safe_mode_frames"], s["stale_cmds"]) == (15, 5, 0)
    waited = r.clock.perf_counter() - r.t0 - 14 * ON_TIME - 20.0  # frame 15 on: the token's going, then a period a frame
    assert 4 * PERIOD <= waited <= 0.25 + 5 * PERIOD + 1e-9


def test_lockstep_publishes_each_optical_gain_probe(lockstep):
    """Every probe of the stepper goes out once as an OpticalGains from the plant's session, with its frame and gains."""
    r = Run(lockstep, 60, "o" * 60)
    r.stepper.optical_gain_every = 20
    tap = FakeBus(r.net, role="client", cfg=BusConfig(loop=LOOP)).subscribe(Keys(LOOP).optical_gains, kind="fifo")
    r.run()
    got = []
    while (s := tap.try_recv()) is not None:
        got.append(decode(s.payload, OpticalGains, loop=LOOP))
    probes = r.stepper.optical_gains
    assert [t for t, _ in probes] == [10, 30, 50]  # stats_from = 30: every 20 frames in step with it
    assert [g.frame for g in got] == [10, 30, 50] and [g.seq for g in got] == [0, 1, 2]
    assert all(g.session == r.bus.zid for g in got)
    for g, (_, gains) in zip(got, probes):
        np.testing.assert_allclose(g.gains, gains, rtol=1e-6)
        assert g.gains.shape == (lockstep.calibration.n_controlled,) and np.all((g.gains > 0.5) & (g.gains < 1.2))
