"""The plant's and the learner's control: operator safe mode frame by frame (lockstep and realtime, on
the in-process bus and simulated time, with the plant tests' harness), and the learner's pause,
resume and checkpoint while replay keeps arriving."""

from __future__ import annotations

import importlib.util
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from po4ao.common import config as config_mod
from po4ao.common.config import BusConfig
from po4ao.common.transport import messages as M
from po4ao.common.transport.control_link import ControlClient
from po4ao.common.transport.fakebus import FakeBus, FakeNetwork
from po4ao.common.transport.keys import Keys
from po4ao.learner.options import LearnerOptions
from po4ao.learner.service import LearnerService

_spec = importlib.util.spec_from_file_location("plant_service_harness", Path(__file__).with_name("test_plant_service.py"))
harness = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(harness)  # SimClock, FakeActor and Run: the plant tests' harness, not their tests

LOOP = harness.LOOP
PERIOD, ON_TIME = harness.PERIOD, harness.ON_TIME


def _console(net: FakeNetwork, trusted: bool = True) -> ControlClient:
    client = ControlClient(FakeBus(net, role="client", cfg=BusConfig(loop=LOOP)), Keys(LOOP))
    return client.start() if trusted else client


# -- plant ----------------------------------------------------------------------------------------

@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_operator_safe_mode_takes_the_next_frames_and_gives_them_back(make_system, mode):
    """Safe mode asked during frame 10 takes frames 11 .. 20 (the actor still answers them: counted,
    not applied), off during frame 20 gives frame 21 on back to the actor; a stranger's request
    during frame 5 is refused and changes nothing."""
    system = make_system("tiny") if mode == "lockstep" else make_system("tiny", 'plant.mode="realtime"', "plant.cmd_timeout_s=0.01")
    r = harness.Run(system, 40, "o" * 40)
    step = ON_TIME if mode == "lockstep" else PERIOD  # lockstep goes as fast as the actor answers
    console, stranger = _console(r.net), _console(r.net, trusted=False)
    replies = {}
    r.clock.at(r.t0 + 5.5 * step, lambda: replies.setdefault("stranger", stranger.request("plant", "safe_mode", on=True)))
    r.clock.at(r.t0 + 10.5 * step, lambda: replies.setdefault("on", console.request("plant", "safe_mode", on=True)))
    r.clock.at(r.t0 + 15.5 * step, lambda: replies.setdefault("during", console.request("plant", "state")))
    r.clock.at(r.t0 + 20.5 * step, lambda: replies.setdefault("off", console.request("plant", "safe_mode", on=False)))
    s = r.run()
    assert r.kinds() == "c" * 11 + "s" * 10 + "c" * 19
    harness._check_accounting(s, 40)
    assert (s["cmd_frames"], s["safe_mode_frames"], s["overridden_cmds"], s["dropped_frames"]) == (30, 10, 10, 0)
    assert s["operator_safe_mode"] == 0 and s["control_accepted"] == 3 and s["rejected_control_untrusted"] == 1
    assert (replies["stranger"].accepted, replies["stranger"].reason) == (False, "untrusted")
    assert not replies["stranger"].state["safe_mode"] and replies["stranger"].state["frames"] == 5
    on, off = replies["on"], replies["off"]
    assert (on.accepted, on.effective, on.state["safe_mode"], on.state["safe_mode_active"]) == (True, "next frame", True, False)
    assert replies["during"].state == {"safe_mode": True, "safe_mode_active": True, "frames": 15}
    assert (off.accepted, off.effective, off.state["safe_mode"], off.state["safe_mode_active"]) == (True, "next frame", False, True)
    states = [M.decode(x.payload, M.Status, loop=LOOP) for x in r.statuses.drain()]
    assert any(st.state == "safe_mode" and st.counters["operator_safe_mode"] == 1 for st in states)


def test_the_plant_refuses_what_it_does_not_do(make_system):
    r = harness.Run(make_system("tiny"), 4, "o" * 4)
    console, replies = _console(r.net), []
    r.clock.at(r.t0 + 1.5 * ON_TIME, lambda: replies.extend([console.request("plant", "pause"),
                                                             console.request("actor", "gain", value=0.3)]))
    s = r.run()
    assert (replies[0].accepted, replies[0].reason) == (False, "action") and "has no action 'pause'" in replies[0].message
    assert replies[1] is None  # the plant does not answer on the actor's key
    assert r.kinds() == "cccc" and s["rejected_control_action"] == 1 and s["control_requests"] == 1


# -- learner --------------------------------------------------------------------------------------

class _Trainer:
    """Trainer stand-in: warm-up done after one warm-up episode; each cycle makes a version."""

    pretraining = False
    trained_on_episode = -1

    def __init__(self) -> None:
        self.version, self.episodes = 0, 0

    @property
    def warmup_done(self) -> bool:
        return self.episodes >= 1

    def add_episode(self, obs, actions, warmup, *, frames, flags, episode):
        from po4ao.learner.replay import valid_starts

        self.episodes += 1
        return valid_starts(frames, flags, 3)[1]

    def train_cycle(self):
        time.sleep(0.005)  # a training cycle takes time: requests come while one runs
        self.version += 1
        return {"dynamics_loss": 0.5, "policy_loss": 1.5, "cycle_s": 0.005}

    def policy_message(self):
        return {"kind": "stub"}, {"w": np.full(3, float(self.version), np.float32)}

    def state_dict(self):
        return {"version": self.version}


def _calibration() -> M.Calibration:
    mask = np.ones((3, 3), bool)
    return M.Calibration(loop=LOOP, mask=mask, modal_basis=np.eye(9, 8, dtype=np.float32), n_controlled=6,
                         command_matrix=np.ones((9, 18), np.float32), loop_hz=500.0, delay_frames=2,
                         config_toml=config_mod.to_toml(config_mod.load("tiny")))


def _until(cond, timeout_s: float = 10.0) -> None:
    """Return once `cond()` holds (the learner thread's counters), failing after `timeout_s` [s]."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, "condition not met in time"
        time.sleep(0.001)  # the poll period of this deadline-bounded wait


class _Learner:
    """A LearnerService on a FakeBus with a plant (calibration) and an actor (replay) beside it."""

    def __init__(self, checkpoint: Path | None):
        self.net, self.k = FakeNetwork(), Keys(LOOP)
        plant = FakeBus(self.net, role="plant", cfg=BusConfig(loop=LOOP))
        payload = M.encode(_calibration())
        plant.queryable(self.k.calibration, lambda _p: payload)
        self.replay = FakeBus(self.net, role="actor", cfg=BusConfig(loop=LOOP)).publisher(self.k.replay, kind="reliable")
        self.seq = 0
        self.bus = FakeBus(self.net, role="learner", cfg=BusConfig(loop=LOOP))
        self.svc = LearnerService(config_mod.load("tiny"), self.bus, self.k, LearnerOptions(checkpoint=checkpoint),
                                  trainer_factory=lambda *a: _Trainer())
        self.thread = threading.Thread(target=self.svc.run, daemon=True)
        self.thread.start()
        _until(lambda: self.svc.state == "waiting_warmup")

    def chunk(self) -> None:
        s = self.seq
        self.replay.put(M.encode(M.ReplayChunk(loop=LOOP, seq=s, episode=s, first_frame=10 * s,
                                               obs=np.zeros((10, 9), np.float32), actions=np.zeros((10, 9), np.float32),
                                               frames=np.arange(10 * s, 10 * s + 10), flags=np.zeros(10, np.uint8),
                                               warmup=s == 0, policy_version=0)))
        self.seq += 1

    def stop(self) -> None:
        self.svc.stop.set()
        self.thread.join(10)
        assert not self.thread.is_alive()


def test_pause_stops_cycles_while_replay_still_comes_in_and_resume_restarts_them(tmp_path):
    ckpt = tmp_path / "learner.ckpt"
    lr = _Learner(ckpt)
    svc, c = lr.svc, lr.svc.counters
    console = _console(lr.net)
    lr.chunk()
    _until(lambda: c.cycles >= 3)
    reply = console.request("learner", "pause")
    assert (reply.accepted, reply.effective, reply.state["paused"]) == (True, "after the current cycle", True)
    _until(lambda: svc.state == "paused")
    paused_at = c.cycles
    for _ in range(3):  # replay still received and added while paused
        lr.chunk()
    _until(lambda: c.replay_episodes == 4)
    assert c.cycles == paused_at and svc.status()["paused"] == 1
    reply = console.request("learner", "checkpoint")
    assert (reply.accepted, reply.effective) == (True, "now")
    _until(lambda: c.checkpoints == 1)
    assert ckpt.exists() and not svc.checkpoint_requested
    lr.chunk()  # one more pass of the paused loop: no second checkpoint
    _until(lambda: c.replay_episodes == 5)
    assert c.checkpoints == 1 and c.cycles == paused_at
    assert console.request("learner", "state").state == {"paused": True, "cycles": paused_at, "checkpoints": 1,
                                                          "version": paused_at, "checkpoint_requested": False}
    reply = console.request("learner", "resume")
    assert (reply.accepted, reply.effective, reply.state["paused"]) == (True, "now", False)
    _until(lambda: c.cycles >= paused_at + 3)
    assert svc.state == "training"
    console.request("learner", "pause")
    _until(lambda: svc.state == "paused")
    lr.stop()  # promptly, while paused
    s = svc.status()
    assert s["control_accepted"] == 5 and s["rejected_control"] == 0


def test_checkpoint_without_a_file_is_refused_and_a_stranger_cannot_pause(tmp_path):
    lr = _Learner(None)
    c = lr.svc.counters
    lr.chunk()
    _until(lambda: c.cycles >= 2)
    reply = _console(lr.net).request("learner", "checkpoint")
    assert (reply.accepted, reply.reason) == (False, "action") and "without --checkpoint" in reply.message
    stranger = _console(lr.net, trusted=False).request("learner", "pause")
    assert (stranger.accepted, stranger.reason, stranger.state["paused"]) == (False, "untrusted", False)
    before = c.cycles
    _until(lambda: c.cycles > before + 2)  # still training
    assert not lr.svc.paused and not lr.svc.checkpoint_requested and c.checkpoints == 0
    lr.stop()
    s = lr.svc.status()
    assert (s["rejected_control_action"], s["rejected_control_untrusted"], s["control_accepted"]) == (1, 1, 0)
