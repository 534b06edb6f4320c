"""Lockstep training (po4ao.cycles_per_episode = N): the learner runs N cycles on each new episode and
publishes the N-th; the actor waits at each policy episode's start for the weights trained on the
episode before last. Checked on the runner's own rule, then with the real actor and learner services
(a real Trainer) in one process on the fake bus, the test driving the plant's side frame by frame:
which version answered each episode, how many cycles each took, and that two runs answer the same
commands (the run no longer depends on how fast the learner happens to be)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from po4ao.actor.episodes import EpisodeRunner
from po4ao.actor.options import ActorOptions
from po4ao.actor.service import ActorService
from po4ao.common import config as config_mod
from po4ao.common.config import BusConfig, ConfigError
from po4ao.common.control.networks import Policy, make_arch, modal_projection
from po4ao.common.transport import messages as m
from po4ao.common.transport.fakebus import FakeBus, FakeNetwork
from po4ao.common.transport.keys import Keys
from po4ao.learner.options import LearnerOptions
from po4ao.learner.service import LearnerService

LOOP = "lockstep"
N = 2
"""Cycles per episode in these tests."""
SIDE = 5
MASK = np.ones((SIDE, SIDE), bool)
N_ACT = SIDE * SIDE
BASIS = np.linalg.qr(np.random.default_rng(0).standard_normal((N_ACT, N_ACT)))[0].astype(np.float32)


def _cfg(*overrides: str) -> config_mod.Config:
    """10-frame episodes, one warm-up episode, 2 pre-training cycles, small networks, no guard."""
    return config_mod.load("tiny", ["po4ao.episode_frames=10", "po4ao.warmup_episodes=1", "po4ao.history=4",
                                    "po4ao.filters=8", "po4ao.pretrain_cycles=2", "po4ao.guard_factor=1e9",
                                    "po4ao.warmup_noise=0", *overrides])


class _Plant:
    """The plant's side by hand: a calibration, Obs saying the DM took every command, a loop to learn
    (o_(t+1) = 0.5 o_t + noise - 0.3 v_t)."""

    def __init__(self, net: FakeNetwork, cfg: config_mod.Config):
        self.bus = FakeBus(net, role="plant", cfg=BusConfig(loop=LOOP))
        self.k = Keys(LOOP)
        cal = m.Calibration(loop=LOOP, mask=MASK, modal_basis=BASIS[:, 1:], n_controlled=N_ACT - 3,
                            command_matrix=np.zeros((N_ACT, 2 * N_ACT), np.float32), loop_hz=500.0,
                            delay_frames=2, config_toml=config_mod.to_toml(cfg))
        payload = m.encode(cal)
        self.bus.queryable(self.k.calibration, lambda _p: payload)
        self.bus.liveliness_token(self.k.alive_token("plant", self.bus.zid))
        self.obs_pub = self.bus.publisher(self.k.obs, kind="latest")
        self.cmds = self.bus.subscribe(self.k.cmd, kind="fifo")
        self.rng = np.random.default_rng(5)
        self.o = np.zeros(N_ACT, np.float32)
        self.c = np.zeros(N_ACT, np.float32)

    def obs(self, frame: int) -> None:
        source = "actor" if frame else "none"
        self.obs_pub.put(m.encode(m.Obs(loop=LOOP, session=self.bus.zid, seq=frame, frame=frame, obs=self.o,
                                        residual_nm=1.0, safe_mode=False, applied_command=self.c,
                                        applied_source=source, applied_frame=frame - 1 if frame else -1)))

    def cmd(self) -> m.Cmd:
        s = self.cmds.recv(timeout_s=60)  # the actor may be waiting for the learner
        assert s is not None, "no command"
        c = m.decode(s.payload, m.Cmd, loop=LOOP, n_act=N_ACT)
        self.c = np.clip(c.command, -1, 1).astype(np.float32)
        self.o = (0.5 * self.o + 0.02 * self.rng.standard_normal(N_ACT) - 0.3 * self.c).astype(np.float32)
        return c


def _start(service) -> tuple[threading.Thread, dict]:
    out: dict = {}
    t = threading.Thread(target=lambda: out.setdefault("summary", service.run()), daemon=True)
    t.start()
    return t, out


def _policy(cfg: config_mod.Config) -> Policy:
    hp = cfg.po4ao
    return Policy(make_arch(MASK, hp.history, hp.filters, hp.action_clip), modal_projection(BASIS, N_ACT - 3)).eval()


def _obs(frame: int, command: np.ndarray) -> m.Obs:
    return m.Obs(loop=LOOP, session="aa", frame=frame, obs=np.full(N_ACT, 1e-3, np.float32), residual_nm=1.0,
                 safe_mode=False, applied_command=command, applied_source="actor" if frame else "none",
                 applied_frame=frame - 1 if frame else -1)


def test_the_runner_waits_for_weights_trained_on_the_episode_before_last():
    cfg = _cfg(f"po4ao.cycles_per_episode={N}")
    runner = EpisodeRunner(cfg, MASK, BASIS, N_ACT - 3)
    v = np.zeros(N_ACT, np.float32)
    awaited = []
    for frame in range(60):
        obs = _obs(frame, v)
        awaited.append(runner.awaited_training(obs))
        if frame == 20:  # episode 2 opens: weights trained on episode 0 let it go on
            runner.offer_policy(_policy(cfg), 2, trained_on_episode=0)
            assert runner.awaited_training(obs) == -1
        if frame == 30:  # episode 3 needs episode 1: a newer version trained on 0 does not do
            runner.offer_policy(_policy(cfg), 3, trained_on_episode=0)
            assert runner.awaited_training(obs) == 1
            runner.offer_policy(_policy(cfg), 4, trained_on_episode=1)
            assert runner.awaited_training(obs) == -1
        if frame == 40:  # under the operator's hold nothing is awaited (newer versions wait anyway)
            assert runner.awaited_training(obs) == 2
            runner.configure(0.4, 0.99, hold=True)
            assert runner.awaited_training(obs) == -1
            runner.configure(0.4, 0.99, hold=False)
        if frame == 49:  # a warm-up restart asked: its episodes wait for nothing
            runner.restart_warmup()
        v = np.clip(runner.step(obs), -1, 1).astype(np.float32)
    # episode 0 warm-up, episode 1 the first policy episode (the integrator until weights come):
    # neither waits; every later boundary does, for the episode before last; inside episodes nothing
    expected = [-1] * 60
    expected[20], expected[30], expected[40] = 0, 1, 2
    assert awaited == expected
    off = EpisodeRunner(_cfg(), MASK, BASIS, N_ACT - 3)  # without lockstep training: never
    v = np.zeros(N_ACT, np.float32)
    for frame in range(30):
        obs = _obs(frame, v)
        assert off.awaited_training(obs) == -1
        v = np.clip(off.step(obs), -1, 1).astype(np.float32)


def test_lockstep_training_needs_a_lockstep_plant():
    with pytest.raises(ConfigError, match="lockstep"):
        config_mod.load("tiny", ["po4ao.cycles_per_episode=2", "plant.mode=realtime"])
    with pytest.raises(ConfigError, match="cycles_per_episode"):
        config_mod.load("tiny", ["po4ao.cycles_per_episode=-1"])


def _run(episodes: int) -> tuple[list[tuple[int, str, np.ndarray]], list[m.ReplayChunk], dict, dict]:
    """A PO4AO actor and a learner with a real Trainer, N cycles per episode, the test's plant."""
    from po4ao.learner.training import Trainer

    net = FakeNetwork()
    cfg = _cfg(f"po4ao.cycles_per_episode={N}", "po4ao.sync_timeout_s=60")
    plant = _Plant(net, cfg)
    k = Keys(LOOP)
    tap = FakeBus(net, role="client", cfg=BusConfig(loop=LOOP))
    replay = tap.subscribe(k.replay, kind="fifo")
    frames = 10 * episodes
    commands = []
    with FakeBus(net, role="learner", cfg=BusConfig(loop=LOOP)) as lbus, \
            FakeBus(net, role="actor", cfg=BusConfig(loop=LOOP)) as abus:
        stop = threading.Event()
        learner = LearnerService(cfg, lbus, k, LearnerOptions(), stop=stop,
                                 trainer_factory=lambda c, mask, basis, nc, dev: Trainer(c.po4ao, mask, basis, nc, c.control.leak, seed=0))
        lthread, lout = _start(learner)
        assert plant.bus.wait_alive(k.alive("learner"), timeout_s=30)
        actor = ActorService(cfg, abus, k, ActorOptions(controller="po4ao", frames=frames))
        athread, aout = _start(actor)
        assert plant.bus.wait_alive(k.alive_any("actor"), timeout_s=30)
        for f in range(frames):
            plant.obs(f)
            c = plant.cmd()
            commands.append((c.policy_version, c.controller, c.command.copy()))
        plant.obs(frames)  # the actor's leave rule: the next Obs, then its token goes
        athread.join(30)
        stop.set()
        lthread.join(60)
        chunks = [m.decode(x.payload, m.ReplayChunk, loop=LOOP, n_act=N_ACT) for x in replay.drain()]
    tap.close()
    plant.bus.close()
    return commands, chunks, aout["summary"], lout["summary"]


def test_the_loop_waits_for_n_cycles_per_episode_and_two_runs_answer_the_same():
    episodes = 6
    commands, chunks, actor, learner = _run(episodes)
    # episode 0 warm-up; episode 1 the integrator (no policy yet, as without lockstep training);
    # episode e >= 2 answered by the version made by the N-th cycle on episodes up to e - 2: N (e - 1)
    by_episode = [sorted({(v, who) for v, who, _ in commands[10 * e: 10 * e + 10]}) for e in range(episodes)]
    assert by_episode[0] == by_episode[1] == [(0, "integrator")]
    for e in range(2, episodes):
        assert by_episode[e] == [(N * (e - 1), "po4ao")], (e, by_episode[e])
    assert [c.policy_version for c in chunks[2:episodes]] == [N * (e - 1) for e in range(2, episodes)]
    assert actor["learner_waits"] == episodes - 2 and actor["learner_wait_timeouts"] == 0
    assert actor["learner_wait_s"] > 0
    # the learner: pre-training's first cycle makes no version, its last (the 2nd) makes version 1; from
    # there N cycles on each state of the replay (episodes up to 0, 1, .. 3 before the last episode; the
    # test stops the learner once the actor is done), each making a version, every N-th published
    versions = [r["version"] for r in learner["history"]]
    assert versions[: 1 + N * (episodes - 2)] == list(range(1 + N * (episodes - 2)))
    assert learner["versions_published"] == (len(versions) - 1) // N
    again, _, _, _ = _run(episodes)
    assert [(v, who) for v, who, _ in again] == [(v, who) for v, who, _ in commands]
    for (_, _, a), (_, _, b) in zip(commands, again):
        np.testing.assert_array_equal(a, b)


def test_with_no_learner_alive_the_actor_does_not_wait_out_the_timeout():
    net = FakeNetwork()
    cfg = _cfg(f"po4ao.cycles_per_episode={N}", "po4ao.sync_timeout_s=60")
    plant = _Plant(net, cfg)
    k = Keys(LOOP)
    with FakeBus(net, role="actor", cfg=BusConfig(loop=LOOP)) as abus:
        actor = ActorService(cfg, abus, k, ActorOptions(controller="po4ao", frames=30, wait_learner=0))
        athread, aout = _start(actor)
        assert plant.bus.wait_alive(k.alive_any("actor"), timeout_s=30)
        for f in range(30):
            plant.obs(f)
            plant.cmd()
        plant.obs(30)
        athread.join(30)
    plant.bus.close()
    s = aout["summary"]
    # episode 2 would wait for weights trained on episode 0: no learner is alive, so it goes on at once
    assert (s["learner_waits"], s["learner_wait_timeouts"], s["frames"]) == (1, 1, 30)
    assert s["learner_wait_s"] < 30  # not the 60 s timeout
