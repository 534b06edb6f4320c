"""The actor and learner services' plumbing, in one process on the fake bus: pinning, the latency
ring, sequence tracking, checkpoints, the actor's frame loop (validation, ordering, weight swaps at
episode boundaries, replay) and the learner's (gaps, versions, the latest-policy queryable)."""

from __future__ import annotations

import os
import threading
import time

import numpy as np
import pytest

from po4ao.actor.options import ActorOptions
from po4ao.common import config as config_mod
from po4ao.common.config import BusConfig
from po4ao.common.control.integrator import integrator_step
from po4ao.common.service.affinity import AffinityError, available_cpus, pin_to_cpu
from po4ao.common.service.counting import Counters, Rejections, merged, rejections
from po4ao.common.service.latency import LatencyRing
from po4ao.common.transport import messages as m
from po4ao.common.transport.fakebus import FakeBus, FakeNetwork
from po4ao.common.transport.keys import Keys
from po4ao.learner.options import LearnerOptions
from po4ao.learner.service import LearnerService

LOOP = "unit"


# ---------------------------------------------------------------------------------------------
# Small pieces


def test_pin_to_a_missing_core_names_the_available_ones():
    before = available_cpus()
    with pytest.raises(AffinityError) as exc:
        pin_to_cpu(4096)
    text = str(exc.value)
    assert "4096" in text and "available cores" in text and str(before[0]) in text
    assert available_cpus() == before  # nothing changed
    assert pin_to_cpu(None) == before


def test_pin_to_an_available_core_and_back():
    before = available_cpus()
    try:
        assert pin_to_cpu(before[-1]) == [before[-1]]
    finally:
        os.sched_setaffinity(0, before)


def test_actor_cli_refuses_a_core_that_does_not_exist(capsys):
    from po4ao.actor.service import main

    assert main(["--scenario", "tiny", "--cpu", "4096"]) == 2
    assert "core 4096 is not available" in capsys.readouterr().err


_PRIORITY_SPLIT = """
import os, threading
from po4ao.common.service.affinity import lower_this_thread, try_realtime_priority
assert try_realtime_priority(11)
seen = {}
ready, done = threading.Event(), threading.Event()
def io():  # stands for a Zenoh thread, started after the process asked for 11
    seen["io"] = os.sched_getparam(0).sched_priority
    ready.set(); done.wait(5)
t = threading.Thread(target=io); t.start(); ready.wait(5)
lower_this_thread(10)
seen["loop"] = os.sched_getparam(0).sched_priority
seen["io_after"] = os.sched_getparam(t.native_id).sched_priority
done.set(); t.join()
print(seen["loop"], seen["io"], seen["io_after"])
"""


def _fifo_permitted() -> bool:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    except (PermissionError, AttributeError, OSError):
        return False
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    return True


@pytest.mark.skipif(not _fifo_permitted(), reason="SCHED_FIFO is not permitted here")
def test_the_loop_thread_runs_one_fifo_priority_below_the_threads_started_before_it_was_lowered():
    """The services' split: Zenoh's threads keep the priority they inherited (11), the loop thread
    drops to 10, so they preempt it on a shared core. In a child process: this one keeps its
    normal scheduling whatever happens."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", _PRIORITY_SPLIT], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["10", "11", "11"]


def test_latency_ring_keeps_the_newest_and_reports_percentiles():
    ring = LatencyRing(8)
    assert ring.stats_us("x") == {}
    for ns in range(1, 13):  # 1..12 us
        ring.add(ns * 1000)
    assert sorted(ring.window()) == [n * 1000 for n in range(5, 13)]
    assert list(ring.window(3)) == [10_000, 11_000, 12_000]
    s = ring.stats_us("lat", last=4)
    assert s["lat_max"] == 12.0 and s["lat_p50"] == pytest.approx(10.5)
    assert ring.max_ns == 12_000 and ring.n == 12


def test_rejections_count_by_reason():
    r = Rejections("Obs")
    r.add("shape", "x")
    r.add("shape", "y")
    r.add("loop", "z")
    assert r.counters("rejected_obs") == {"rejected_obs": 3, "rejected_obs_shape": 2, "rejected_obs_loop": 1}


def test_counters_give_their_fields_and_rejections_under_one_scheme():
    from dataclasses import dataclass

    @dataclass
    class Some(Counters):
        frames: int = 0
        rejected_cmds: Rejections = rejections("Cmd")

    a, b = Some(), Some()
    a.frames += 2
    a.rejected_cmds.add("shape", "x")
    assert a.status() == {"frames": 2, "rejected_cmds": 1, "rejected_cmds_shape": 1}
    assert b.status() == {"frames": 0, "rejected_cmds": 0}  # each instance its own Rejections
    assert merged(a.status(), {"latency_us_p50": 3.0}) == {**a.status(), "latency_us_p50": 3.0}
    with pytest.raises(ValueError, match="frames"):
        merged(a.status(), {"frames": 1})  # one name twice would hide a counter

    @dataclass
    class Misnamed(Counters):
        refused: Rejections = rejections("Cmd")

    with pytest.raises(TypeError, match="rejected_"):
        Misnamed()


def test_checkpoint_is_atomic_and_round_trips(tmp_path, monkeypatch):
    torch = pytest.importorskip("torch")
    from po4ao.learner import checkpoint as ckpt

    path = tmp_path / "c.ckpt"
    state = {"w": torch.arange(4.0), "version": 7, "replay": [np.ones((3, 2), np.float32)]}
    ckpt.save(path, state, {"note": "x"})
    got, meta = ckpt.load(path)
    assert got["version"] == 7 and torch.equal(got["w"], state["w"]) and meta["note"] == "x"
    np.testing.assert_array_equal(got["replay"][0], state["replay"][0])

    # a crash while writing leaves the previous checkpoint intact and no temporary behind
    def boom(*_a, **_k):
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", boom)
    with pytest.raises(OSError):
        ckpt.save(path, {"version": 8})
    monkeypatch.undo()
    assert ckpt.load(path)[0]["version"] == 7
    assert [p.name for p in tmp_path.iterdir()] == ["c.ckpt"]

    (tmp_path / "junk.ckpt").write_bytes(b"not a checkpoint")
    with pytest.raises(ckpt.CheckpointError):
        ckpt.load(tmp_path / "junk.ckpt")


def test_both_runners_implement_the_whole_runner_protocol_and_the_integrator_law_is_one():
    """The frame loop asks no runner what it can do; in warm-up without noise PO4AO's runner gives
    the plant's integrator (the one law of po4ao.common.control.integrator), from the DM's command."""
    from po4ao.actor.episodes import EpisodeRunner
    from po4ao.actor.runner import IntegratorRunner, Learning, Runner

    cal = _calibration()
    n = int(cal.mask.sum())
    cfg = _cfg("po4ao.warmup_noise=0.0", "po4ao.warmup_episodes=3")
    runners = [IntegratorRunner(cfg, n), EpisodeRunner(cfg, cal.mask, cal.modal_basis, cal.n_controlled)]
    assert all(isinstance(r, Runner) for r in runners)
    rng = np.random.default_rng(1)
    applied = np.zeros(n, np.float32)  # the DM takes every command: the next Obs says so
    for t in range(25):
        o = (0.3 * rng.standard_normal(n)).astype(np.float32)  # large enough to hit the +-1 clamp
        obs = m.Obs(loop=LOOP, session="p", frame=t, obs=o, residual_nm=1.0, safe_mode=False, applied_command=applied,
                    applied_source="actor" if t else "none", applied_frame=t - 1)
        want = integrator_step(applied.astype(float), o.astype(float), cfg.control.gain, cfg.control.leak)
        vs = [r.step(obs) for r in runners]
        for r, v in zip(runners, vs):
            np.testing.assert_allclose(v, want, rtol=1e-6, atol=1e-7)  # float32 o_t in the warm-up's a_t
            r.prepare_next()
        assert np.array_equal(vs[0], want)
        applied = vs[0].astype(np.float32)
    chunk = runners[1].take_finished()
    assert not isinstance(runners[0], Learning) and isinstance(runners[1], Learning)  # no replay, no weights
    assert runners[0].episode == runners[1].episode == 2
    assert chunk.episode == 0 and list(chunk.flags) == [m.FLAG_INTEGRATOR] * 10
    assert runners[0].counters["rows_integrator"] == runners[1].counters["rows_integrator"] == 24
    assert runners[0].policy_version == 0


# ---------------------------------------------------------------------------------------------
# The services on the fake bus


def _calibration(n_across: int = 5) -> m.Calibration:
    yy, xx = np.mgrid[:n_across, :n_across] - (n_across - 1) / 2
    mask = (xx**2 + yy**2) <= (n_across / 2) ** 2
    n_act = int(mask.sum())
    rng = np.random.default_rng(3)
    q, _ = np.linalg.qr(rng.standard_normal((n_act, n_act - 1)))
    return m.Calibration(loop=LOOP, mask=mask, modal_basis=q.astype(np.float32), n_controlled=n_act - 3,
                         command_matrix=rng.standard_normal((n_act, 2 * n_act)).astype(np.float32),
                         loop_hz=500.0, delay_frames=2, config_toml=config_mod.to_toml(config_mod.load("tiny")))


def _cfg(*overrides: str) -> config_mod.Config:
    return config_mod.load("tiny", ["po4ao.episode_frames=10", "po4ao.warmup_episodes=1", "po4ao.history=4",
                                    "po4ao.filters=8", *overrides])


class _Plant:
    """The test's plant: serves a calibration, publishes Obs, collects Cmds."""

    def __init__(self, net: FakeNetwork, cal: m.Calibration):
        self.bus = FakeBus(net, role="plant", cfg=BusConfig(loop=LOOP))
        self.k = Keys(LOOP)
        payload = m.encode(cal)
        self.bus.queryable(self.k.calibration, lambda _p: payload)
        self.bus.liveliness_token(self.k.alive_token("plant", self.bus.zid))  # the actor answers this session only
        self.obs_pub = self.bus.publisher(self.k.obs, kind="latest")
        self.cmds = self.bus.subscribe(self.k.cmd, kind="fifo")
        self.n_act = int(cal.mask.sum())
        self.seq = 0
        self.applied, self.applied_frame = np.zeros(self.n_act, np.float32), -1  # the DM: the last Cmd taken

    def obs(self, frame: int, o: np.ndarray, n_act: int | None = None) -> None:
        f = self.applied_frame
        source = "none" if f < 0 or f >= frame else "actor" if f == frame - 1 else "held"
        self.obs_pub.put(m.encode(m.Obs(loop=LOOP, session=self.bus.zid, seq=self.seq, frame=frame, obs=np.asarray(o, np.float32),
                                        residual_nm=1.0, safe_mode=False, applied_command=self.applied,
                                        applied_source=source, applied_frame=f if source != "none" else -1)))
        self.seq += 1

    def cmd(self, timeout_s: float = 10.0) -> m.Cmd:
        s = self.cmds.recv(timeout_s=timeout_s)
        assert s is not None, "no command"
        c = m.decode(s.payload, m.Cmd, loop=LOOP, n_act=self.n_act)
        self.applied, self.applied_frame = np.clip(c.command, -1, 1).astype(np.float32), c.frame
        return c


def _until(cond, timeout_s: float = 10.0) -> None:
    """Return once `cond()` holds (a service thread's counter), failing after `timeout_s` [s]."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, "condition not met in time"
        time.sleep(0.001)  # the poll period of this deadline-bounded wait


def _start(service) -> tuple[threading.Thread, dict]:
    out: dict = {}
    t = threading.Thread(target=lambda: out.setdefault("summary", service.run()), daemon=True)
    t.start()
    return t, out


@pytest.mark.parametrize("spin_wait", ["off", "on"])  # on: the loop polls for the next Obs between frames
def test_actor_integrator_answers_every_frame_and_rejects_bad_obs(spin_wait):
    from po4ao.actor.service import ActorService

    net = FakeNetwork()
    cal = _calibration()
    plant = _Plant(net, cal)
    n = plant.n_act
    cfg = _cfg()
    with FakeBus(net, role="actor", cfg=BusConfig(loop=LOOP)) as bus:
        svc = ActorService(cfg, bus, Keys(LOOP), ActorOptions(controller="integrator", frames=30, spin_wait=spin_wait))
        thread, out = _start(svc)
        assert plant.bus.wait_alive(plant.k.alive_any("actor"), timeout_s=10)
        rng = np.random.default_rng(0)
        for f in range(30):
            o = (0.01 * rng.standard_normal(n)).astype(np.float32)
            if f == 5:
                plant.obs_pub.put(m.encode(m.Obs(loop=LOOP, frame=f, obs=np.zeros(n - 1, np.float32), residual_nm=1.0,
                                                 safe_mode=False, applied_command=np.zeros(n - 1, np.float32),
                                                 applied_source="none", applied_frame=-1)))  # wrong actuator count
                _until(lambda: svc.counters.rejected_obs.total == 1)
                plant.obs_pub.put(b"\x01garbage")
                _until(lambda: svc.counters.rejected_obs.total == 2)
            want = integrator_step(plant.applied.astype(float), o.astype(float), cfg.control.gain, cfg.control.leak)
            plant.obs(f, o)
            c = plant.cmd()
            assert c.frame == f and c.controller == "integrator" and c.policy_version == 0
            assert c.session == bus.zid  # the plant applies a Cmd only when this names an actor token's session
            np.testing.assert_array_equal(c.command, want.astype(np.float32))  # from the DM's command
            if f == 7:
                plant.obs(7, o)  # duplicate frame: skipped, never answered twice
                _until(lambda: svc.counters.stale_obs == 1)
            if f == 9:
                plant.obs(0, o)  # far back, from the same plant session: stale too, not a restart
                _until(lambda: svc.counters.stale_obs == 2)
        thread.join(10)
    s = out["summary"]
    assert s["frames"] == 30 and s["rejected_obs"] == 2 and s["rejected_obs_shape"] == 1 and s["rejected_obs_msgpack"] == 1
    assert s["stale_obs"] == 2 and s["plant_restarts"] == 0 and plant.cmds.try_recv() is None
    assert s["latency_us_p50"] > 0 and s["replay_chunks"] == 0 and s["spin_wait"] is (spin_wait == "on")


def test_actor_answers_only_plant_sessions_and_follows_a_restarted_plant():
    """Obs from a session without a plant token are refused ('publisher'); Obs from a new plant
    session (a restarted plant, frames from 0 again) are followed: answered, counted as a restart."""
    from po4ao.actor.service import ActorService

    net = FakeNetwork()
    cal = _calibration()
    plant = _Plant(net, cal)
    n = plant.n_act
    o = np.full(n, 1e-3, np.float32)
    with FakeBus(net, role="actor", cfg=BusConfig(loop=LOOP)) as bus, FakeBus(net, role="client") as stranger:
        svc = ActorService(_cfg(), bus, Keys(LOOP), ActorOptions(controller="integrator", frames=8))
        thread, out = _start(svc)
        assert plant.bus.wait_alive(plant.k.alive_any("actor"), timeout_s=10)
        for f in range(4):
            plant.obs(f, o)
            assert plant.cmd().frame == f
        stranger.publisher(plant.k.obs, kind="latest").put(m.encode(m.Obs(loop=LOOP, session=stranger.zid, frame=4, obs=o,
                                                                                   residual_nm=1.0, safe_mode=False, applied_command=o,
                                                                                   applied_source="none", applied_frame=-1)))
        _until(lambda: svc.counters.rejected_obs.by_reason["publisher"] == 1)
        plant.bus.close()  # the plant stops; a new one starts from frame 0
        plant2 = _Plant(net, cal)
        for f in range(4):
            plant2.obs(f, o)
            assert plant2.cmd().frame == f
        thread.join(10)
    s = out["summary"]
    assert s["frames"] == 8 and s["plant_restarts"] == 1 and s["rejected_obs"] == 1 and s["stale_obs"] == 0


def test_every_obs_of_a_burst_is_answered_or_counted_skipped_even_when_the_ring_overwrote_it():
    """A burst of frames faster than the actor reads: it answers the newest it finds; every other one
    is counted in skipped_obs, whether it waited in the subscription's ring or was overwritten there."""
    from po4ao.actor.service import ActorService

    net = FakeNetwork()
    plant = _Plant(net, _calibration())
    o = np.full(plant.n_act, 1e-3, np.float32)
    with FakeBus(net, role="actor", cfg=BusConfig(loop=LOOP)) as bus:
        svc = ActorService(_cfg(), bus, Keys(LOOP), ActorOptions(controller="integrator"))
        thread, out = _start(svc)
        assert plant.bus.wait_alive(plant.k.alive_any("actor"), timeout_s=10)
        plant.obs(0, o)
        assert plant.cmd().frame == 0  # the history starts at frame 0
        for f in range(1, 200):
            plant.obs(f, o)
        c = svc.counters
        _until(lambda: c.frames + c.skipped_obs == 200)
        svc.stop.set()
        thread.join(10)
    s = out["summary"]
    assert s["frames"] + s["skipped_obs"] == 200 and s["frames"] >= 1 and s["stale_obs"] == s["rejected_obs"] == 0
    # every frame is one row of the runner's history: the skipped ones that were read entered it
    # (observe; held: nothing here takes the commands after frame 0's), the overwritten ones and
    # those before a gap are missing rows, and so is the last (never final)
    rows = [s[f"rows_{name}"] for name in m.REPLAY_FLAGS]
    assert sum(rows) == 200 and s["rows_missing"] >= s["missed_frames"] + 1
    assert s["rows_held"] + s["rows_integrator"] + s["rows_missing"] == 200 and s["rows_integrator"] <= 1


def test_actor_po4ao_swaps_weights_at_episode_boundaries_and_ships_replay():
    from po4ao.actor.service import ActorService
    from po4ao.common.control.networks import (
        Policy,
        make_arch,
        modal_projection,
        policy_tensors,
    )

    net = FakeNetwork()
    cal = _calibration()
    plant = _Plant(net, cal)
    n = plant.n_act
    cfg = _cfg()
    hp = cfg.po4ao
    learner = FakeBus(net, role="learner", cfg=BusConfig(loop=LOOP))
    k = Keys(LOOP)
    replay = learner.subscribe(k.replay, kind="fifo")
    policy_pub = learner.publisher(k.policy, kind="reliable")
    arch = make_arch(cal.mask, hp.history, hp.filters, hp.action_clip)
    policy = Policy(arch, modal_projection(cal.modal_basis, cal.n_controlled))
    tensors = {name: np.zeros_like(t) if name.startswith("net.") else t for name, t in policy_tensors(policy).items()}

    def weights(version: int, arch_: dict = arch) -> bytes:
        return m.encode(m.PolicyWeights(loop=LOOP, policy_version=version, arch=arch_, tensors=tensors))

    with FakeBus(net, role="actor", cfg=BusConfig(loop=LOOP)) as bus:
        svc = ActorService(cfg, bus, k, ActorOptions(controller="po4ao", frames=40))
        thread, out = _start(svc)
        assert plant.bus.wait_alive(k.alive_any("actor"), timeout_s=10)
        versions = []
        for f in range(40):
            if f == 12:  # mid-episode 1 (the first policy episode): kept for the boundary at frame 20
                policy_pub.put(weights(1))
                policy_pub.put(weights(3, {**arch, "filters": 16}))  # another architecture: refused
                pc = svc.policy.counters
                _until(lambda pc=pc: pc.weights_built + pc.weights_refused == 2)  # on the builder thread, off the loop
            plant.obs(f, np.full(n, 1e-3, np.float32))
            c = plant.cmd()
            versions.append((c.policy_version, c.controller))
        thread.join(10)
        chunks = [m.decode(x.payload, m.ReplayChunk, loop=LOOP, n_act=n) for x in replay.drain()]
        # a learner that missed a chunk asks this actor session for it again, by seq
        resend = k.replay_resend(bus.zid)
        again = [m.decode(p, m.ReplayChunk, loop=LOOP, n_act=n) for p in learner.get(resend, payload=b"2")]
        assert [(c.seq, c.episode) for c in again] == [(2, 2)] and np.array_equal(again[0].obs, chunks[2].obs)
        assert learner.get(resend, payload=b"99") == [] and learner.get(resend, payload=b"-1; drop") == []
        assert learner.get(resend) == []
        c = svc.status()
        assert (c["replay_resent"], c["replay_resend_misses"], c["rejected_resend"]) == (1, 1, 2)
    s = out["summary"]
    # episode 0 warm-up, episode 1 policy phase without weights (integrator), episode 2 policy 1
    assert versions[:20] == [(0, "integrator")] * 20
    assert versions[20:] == [(1, "po4ao")] * 20
    assert s["policy_version"] == 1 and s["policy_swaps"] == 1 and s["weights_offered"] == 1 and s["weights_refused"] == 1
    assert [c.seq for c in chunks] == [0, 1, 2, 3] and [c.episode for c in chunks] == [0, 1, 2, 3]
    assert [c.warmup for c in chunks] == [True, False, False, False]
    assert [c.policy_version for c in chunks] == [0, 0, 1, 1]
    assert [c.first_frame for c in chunks] == [0, 10, 20, 30] and all(c.obs.shape == (10, n) for c in chunks)
    learner.close()


def test_an_actor_that_starts_while_a_policy_exists_resumes_on_it():
    """Weights at learner/policy/latest when the actor starts: no warm-up episode, episodes numbered
    after the one the policy was trained on, the integrator until the history is full (k + 1
    frames), then the policy; the first command starts from the DM's command."""
    from po4ao.actor.service import ActorService
    from po4ao.common.control.networks import (
        Policy,
        make_arch,
        modal_projection,
        policy_tensors,
    )
    from po4ao.common.transport.policy_link import PolicyPublisher

    net = FakeNetwork()
    cal = _calibration()
    plant = _Plant(net, cal)
    n = plant.n_act
    cfg = _cfg()
    hp = cfg.po4ao
    k = Keys(LOOP)
    arch = make_arch(cal.mask, hp.history, hp.filters, hp.action_clip)
    policy = Policy(arch, modal_projection(cal.modal_basis, cal.n_controlled))
    with FakeBus(net, role="learner", cfg=BusConfig(loop=LOOP)) as learner:
        replay = learner.subscribe(k.replay, kind="fifo")
        PolicyPublisher(learner, k).start().publish(5, arch, policy_tensors(policy), trained_on_episode=30)
        plant.applied = np.full(n, 0.25, np.float32)  # what the DM holds from before
        with FakeBus(net, role="actor", cfg=BusConfig(loop=LOOP)) as bus:
            svc = ActorService(cfg, bus, k, ActorOptions(controller="po4ao", frames=25))
            thread, out = _start(svc)
            assert plant.bus.wait_alive(k.alive_any("actor"), timeout_s=10)
            cmds = []
            for f in range(25):
                plant.obs(f, np.full(n, 1e-3, np.float32))
                cmds.append(plant.cmd())
            thread.join(10)
        chunks = [m.decode(x.payload, m.ReplayChunk, loop=LOOP, n_act=n) for x in replay.drain()]
    s = out["summary"]
    assert s["resumed_version"] == 5 and s["phase"] == "policy" and s["history_refill_frames"] == hp.history
    assert [(c.controller, c.policy_version) for c in cmds] == [("integrator", 0)] * 4 + [("po4ao", 5)] * 21
    assert np.max(np.abs(cmds[0].command - 0.25)) < 0.01  # from the DM's command: no jump to zero
    assert [c.episode for c in chunks] == [31, 32] and not any(c.warmup for c in chunks)  # the rest: too short
    assert [c.policy_version for c in chunks] == [5, 5] and s["unshipped_rows"] == 5


class _StubTrainer:
    """Trainer stand-in: warm-up done after `need` warm-up episodes; each cycle makes a version."""

    def __init__(self, need: int = 2):
        self.need, self.warm, self.other, self.version = need, 0, 0, 0

    pretraining = False
    trained_on_episode = -1

    @property
    def warmup_done(self) -> bool:
        return self.warm >= self.need

    def add_episode(self, obs, actions, warmup, *, frames, flags, episode):
        from po4ao.learner.replay import valid_starts

        assert obs.shape == actions.shape and frames.shape == flags.shape == obs.shape[:1]
        if warmup:
            self.warm += 1
        else:
            self.other += 1
        return valid_starts(frames, flags, 3)[1]

    def train_cycle(self):
        time.sleep(0.01)  # a training cycle takes time: the service runs while it trains
        self.version += 1
        return {"dynamics_loss": 0.5, "policy_loss": 1.5, "cycle_s": 0.01, "replay_frames": 10.0 * (self.warm + self.other)}

    def policy_message(self):
        return {"kind": "stub", "n_act": 3}, {"w": np.full(3, float(self.version), np.float32)}


def test_learner_trains_after_warmup_publishes_versions_and_answers_latest():
    net = FakeNetwork()
    cal = _calibration()
    plant = _Plant(net, cal)
    n = plant.n_act
    k = Keys(LOOP)
    actor = FakeBus(net, role="actor", cfg=BusConfig(loop=LOOP))
    replay_pub = actor.publisher(k.replay, kind="reliable")
    policy_sub = actor.subscribe(k.policy, kind="fifo")
    assert actor.get(k.policy_latest) == []
    trainer = _StubTrainer(need=2)
    with FakeBus(net, role="learner", cfg=BusConfig(loop=LOOP)) as bus:
        svc = LearnerService(_cfg(), bus, k, LearnerOptions(max_versions=5), trainer_factory=lambda *a: trainer)
        thread, out = _start(svc)
        assert actor.wait_alive(k.alive("learner"), timeout_s=10)
        assert actor.get(k.policy_latest) == []  # no reply before the first policy
        for seq, warm in ((0, True), (1, True), (3, False)):
            replay_pub.put(m.encode(m.ReplayChunk(loop=LOOP, seq=seq, episode=seq, first_frame=10 * seq,
                                                  obs=np.zeros((10, n), np.float32), actions=np.zeros((10, n), np.float32),
                                                  frames=np.arange(10 * seq, 10 * seq + 10), flags=np.zeros(10, np.uint8),
                                                  warmup=warm, policy_version=0)))
        thread.join(20)
        assert not thread.is_alive()
    s = out["summary"]
    assert s["versions_published"] == 5 and s["policy_version"] == 5 and s["seq_gaps"] == 1
    assert s["warmup_episodes"] == 2 and s["replay_chunks"] == 3 and s["received_frames"] == 30
    assert s["dynamics_loss"] == 0.5 and s["cycles"] == 5
    got = [m.decode(x.payload, m.PolicyWeights, loop=LOOP) for x in policy_sub.drain()]
    assert [w.policy_version for w in got] == [1, 2, 3, 4, 5]
    assert float(got[-1].tensors["w"][0]) == 5.0
    actor.close()


class _RealArchTrainer(_StubTrainer):
    """A Trainer stand-in whose weights the actor's runner takes (the calibration's architecture);
    its versions stop at `cap`."""

    def __init__(self, weights: tuple[dict, dict], need: int, cap: int):
        super().__init__(need)
        self.weights, self.cap = weights, cap

    def train_cycle(self):
        time.sleep(0.01)  # a training cycle takes time: the service runs while it trains
        self.version = min(self.version + 1, self.cap)
        return {"dynamics_loss": 0.5, "policy_loss": 1.5, "cycle_s": 0.01}

    def policy_message(self):
        return self.weights


def test_the_learners_recovery_and_version_numbering_keep_working_when_the_actors_status_is_never_received():
    """The network never delivers the actor's Status; replay seq 2 is lost in transit, and so is seq 5,
    the newest (no later chunk shows that one). The learner recovers both through the replay link
    (the gap from seq 3, the trailing loss from the actor's ReplayHead) and, restarted without a
    checkpoint, numbers its first version after the one the actor holds (its PolicyClient's answer)."""
    from po4ao.actor.service import ActorService
    from po4ao.common.control.networks import (
        Policy,
        make_arch,
        modal_projection,
        policy_tensors,
    )

    net = FakeNetwork()
    cal = _calibration()
    plant = _Plant(net, cal)
    n = plant.n_act
    k = Keys(LOOP)
    cfg = _cfg()
    hp = cfg.po4ao
    arch = make_arch(cal.mask, hp.history, hp.filters, hp.action_clip)
    policy = Policy(arch, modal_projection(cal.modal_basis, cal.n_controlled))
    weights = arch, {name: np.zeros_like(t) if name.startswith("net.") else t for name, t in policy_tensors(policy).items()}
    blocked = {"status": 0, "replay": []}
    lose = {2, 5}

    def drop(sample) -> bool:
        if sample.key == k.status("actor"):
            blocked["status"] += 1
            return True
        if sample.key == k.replay and (seq := m.decode(sample.payload, m.ReplayChunk, loop=LOOP).seq) in lose:
            lose.discard(seq)  # lost once, on the way; the actor keeps it for resend
            blocked["replay"].append(seq)
            return True
        return False

    net.drop = drop
    watcher = FakeBus(net, role="client", cfg=BusConfig(loop=LOOP))
    statuses = watcher.subscribe(k.status("actor"), kind="fifo")
    published = watcher.subscribe(k.policy, kind="fifo")
    o = np.full(n, 1e-3, np.float32)
    frame = 0

    def episodes(count: int) -> None:
        """`count` episodes, and the first frame of the next: it makes the last one's last row final."""
        nonlocal frame
        for _ in range(count * hp.episode_frames + 1):
            plant.obs(frame, o)
            assert plant.cmd().frame == frame
            frame += 1

    with FakeBus(net, role="actor", cfg=BusConfig(loop=LOOP)) as actor_bus:
        actor = ActorService(cfg, actor_bus, k, ActorOptions(controller="po4ao"))
        lbus1 = FakeBus(net, role="learner", cfg=BusConfig(loop=LOOP))
        learner1 = LearnerService(cfg, lbus1, k, LearnerOptions(), trainer_factory=lambda *a: _RealArchTrainer(weights, 1, 3))
        t1, out1 = _start(learner1)
        assert watcher.wait_alive(k.alive("learner"), timeout_s=10)
        ta, out_a = _start(actor)
        assert watcher.wait_alive(k.alive_any("actor"), timeout_s=10)
        episodes(6)  # seqs 0 .. 5 shipped, 2 and 5 lost on the way
        rx = learner1.replay
        _until(lambda: rx.counters.replay_chunks == 6 and not rx.seq.missing, 20)
        _until(lambda: actor.policy.held == 3)  # learner 1 published versions 1 .. 3; the actor took them
        learner1.stop.set()
        t1.join(20)
        lbus1.close()  # gone, with its latest queryable: only the actor knows version 3 now
        s1 = out1["summary"]
        assert blocked["replay"] == [2, 5] and s1["replay_chunks"] == 6 and s1["received_frames"] == 6 * hp.episode_frames
        assert (s1["seq_gaps"], s1["chunks_recovered"], s1["chunks_abandoned"], s1["chunks_missing"]) == (2, 2, 0, 0)
        assert actor.replay.counters.replay_resent == 2

        with FakeBus(net, role="learner", cfg=BusConfig(loop=LOOP)) as lbus2:  # restarted, no checkpoint
            learner2 = LearnerService(cfg, lbus2, k, LearnerOptions(max_versions=1),
                                      trainer_factory=lambda *a: _RealArchTrainer(weights, 0, 10))
            t2, out2 = _start(learner2)
            t2.join(20)
            assert not t2.is_alive()
            versions = [(w.session, w.policy_version) for w in
                        (m.decode(s.payload, m.PolicyWeights, loop=LOOP) for s in published.drain())]
            assert versions == [(lbus1.zid, 1), (lbus1.zid, 2), (lbus1.zid, 3), (lbus2.zid, 4)], versions
            s2 = out2["summary"]
            assert s2["policy_version"] == 4 and s2["versions_published"] == 1 and s2["resumed_version"] == 0
            _until(lambda: actor.policy.held == 4)  # newer than what it held: taken
        actor.stop.set()
        ta.join(20)
    assert blocked["status"] >= 2 and statuses.try_recv() is None  # the actor spoke; nobody ever heard it
    assert out_a["summary"]["replay_chunks"] == 6 and out_a["summary"]["weights_refused"] == 0
    watcher.close()
