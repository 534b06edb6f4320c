"""PO4AO's algorithm against systems whose answer is known (no Zenoh: the fake bus where a bus is needed)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from po4ao.actor.episodes import EpisodeRunner
from po4ao.common import config
from po4ao.common.control.networks import (
    Policy,
    load_policy,
    make_arch,
    modal_filter,
    modal_projection,
    policy_tensors,
)
from po4ao.common.transport import messages as m
from po4ao.common.transport.fakebus import FakeBus, FakeNetwork
from po4ao.common.transport.keys import Keys
from po4ao.learner.replay import Replay
from po4ao.learner.training import Trainer

N = 5  # a 5x5 DM, all cells valid
MASK = np.ones((N, N), bool)
N_ACT = N * N


def _basis(n_controlled: int, seed: int = 0) -> np.ndarray:
    q, _ = np.linalg.qr(np.random.default_rng(seed).standard_normal((N_ACT, N_ACT)))
    return q


def test_modal_filter_is_a_projector_onto_the_controlled_modes():
    B = _basis(18)
    F = modal_filter(B, 18)
    M = B[:, :18]
    np.testing.assert_allclose(F @ F, F, atol=1e-10)
    np.testing.assert_allclose(F @ M, M, atol=1e-10)
    np.testing.assert_allclose(F @ B[:, 18:], 0.0, atol=1e-10)
    # its thin factor: orthonormal columns, Q Q^T = F, of the modes' rank (a repeated mode adds none)
    Q = modal_projection(B, 18)
    np.testing.assert_allclose(Q.T @ Q, np.eye(18), atol=1e-10)
    np.testing.assert_allclose(Q @ Q.T, F, atol=1e-10)
    assert modal_projection(np.concatenate([B[:, :5], B[:, :1]], axis=1), 6).shape == (B.shape[0], 5)
    # the policy's output lies in that span whatever its weights
    pol = Policy(make_arch(MASK, 4, 8, 3.0), Q)
    a = pol(torch.randn(7, 8, N, N)).detach().numpy().astype(float)
    np.testing.assert_allclose(a @ F.T, a, atol=1e-5)


def test_weights_with_a_modal_factor_that_is_not_orthonormal_are_refused():
    arch = make_arch(MASK, 4, 8, 3.0)
    tensors = policy_tensors(Policy(arch, modal_projection(_basis(18), 18)))
    assert load_policy(arch, tensors) is not None
    for bad in (2.0 * tensors["modal_q"], np.full_like(tensors["modal_q"], np.nan), tensors["modal_q"][:5]):
        with pytest.raises(ValueError, match="modal_q"):
            load_policy(arch, {**tensors, "modal_q": bad})


def test_replay_windows_never_cross_episode_boundaries_and_respect_the_warmup_share():
    r = Replay(10, window=12)
    rng = np.random.default_rng(0)
    for e in range(3):  # frame values encode (episode, t) so a crossing window is visible
        t = np.arange(50, dtype=np.float32)
        r.add(np.tile((1000 * e + t)[:, None], (1, 4)), np.zeros((50, 4)), warmup=True)
    for e in range(3, 8):
        t = np.arange(37, dtype=np.float32)
        r.add(np.tile((1000 * e + t)[:, None], (1, 4)), np.zeros((37, 4)), warmup=False)
    obs, _ = r.sample(4000, rng, warmup_share=0.25)
    frames = obs[:, :, 0]
    assert np.all(np.diff(frames, axis=1) == 1)  # consecutive frames of one episode, always
    episode = frames[:, 0] // 1000
    assert np.mean(episode < 3) == pytest.approx(0.25, abs=1e-9)  # exactly round(B * share) per batch
    # every valid start is reachable, none past the end
    assert frames[:, -1].min() >= 11 and (frames % 1000).max() <= 49


class DelayedLinearSystem:
    """o_t = d_t + v_(t-d) + noise: the DM command cancels the disturbance d_t after d frames.

    d_t: a sinusoid (period 12 frames, a random phase per actuator) plus an AR(1) drift.
    """

    def __init__(self, delay: int = 2, noise: float = 0.01, seed: int = 0):
        self.delay, self.noise = delay, noise
        self.rng = np.random.default_rng(seed)
        self.phase = self.rng.uniform(0, 2 * np.pi, N_ACT)
        self.reset()

    def reset(self) -> np.ndarray:
        self.t = 0
        self.drift = np.zeros(N_ACT)
        self.queue = [np.zeros(N_ACT)] * self.delay
        return self._observe()

    def _observe(self) -> np.ndarray:
        d = np.sin(2 * np.pi * self.t / 12 + self.phase) + self.drift
        self.residual = d + self.queue[0]
        return self.residual + self.noise * self.rng.standard_normal(N_ACT)

    def step(self, v: np.ndarray) -> np.ndarray:
        self.queue = self.queue[1:] + [np.asarray(v, float)]
        self.t += 1
        self.drift = 0.99 * self.drift + 0.05 * self.rng.standard_normal(N_ACT)
        return self._observe()


def _hp(**kw) -> config.PO4AOConfig:
    hp = config.PO4AOConfig(episode_frames=200, warmup_episodes=6, warmup_noise=0.2, history=8, filters=16,
                            ensemble=1, pretrain_cycles=40, dynamics_steps=20, policy_steps=10, seed=3)
    for k, v in kw.items():
        setattr(hp, k, v)
    return hp


class _DM:
    """What the plant's Obs says of the DM, for a runner driven directly: the DM takes every command."""

    def __init__(self):
        self.frame, self.c = 0, np.zeros(N_ACT, np.float32)

    def step(self, runner, o: np.ndarray) -> np.ndarray:
        obs = m.Obs(loop="alg", session="p", frame=self.frame, obs=np.asarray(o, np.float32), residual_nm=0.0,
                    safe_mode=False, applied_command=self.c, applied_source="actor" if self.frame else "none",
                    applied_frame=self.frame - 1)
        v = runner.step(obs)
        self.c = v.astype(np.float32)
        self.frame += 1
        return v


def test_dynamics_learns_a_known_linear_delayed_system():
    sys_ = DelayedLinearSystem(seed=1)
    hp = _hp()
    trainer = Trainer(hp, MASK, np.eye(N_ACT), N_ACT, leak=1.0, seed=0)
    rng = np.random.default_rng(5)
    for _ in range(hp.warmup_episodes):
        obs, act = [], []
        o, v = sys_.reset(), np.zeros(N_ACT)
        for _ in range(hp.episode_frames):
            a = -0.3 * o + 0.3 * rng.standard_normal(N_ACT)  # integrator + exploration
            obs.append(o)
            act.append(a)
            v = v + a
            o = sys_.step(v)
        trainer.add_episode(np.array(obs), np.array(act), warmup=True)
    for _ in range(70):
        trainer.train_cycle()
    state, action, target = trainer._batch()
    with torch.no_grad():
        pred = trainer.dynamics(state, action).mean(0)
    # Normalised error: the one-step prediction explains the observation's change; the floor is the
    # measurement noise plus the unpredictable drift increment.
    err = float(((pred - target) ** 2).mean() / ((target - state[:, 0].flatten(1)) ** 2).mean())
    assert err < 0.1, err


def _run(system: DelayedLinearSystem, frames: int, controller) -> float:
    o = system.reset()
    res = []
    for _ in range(frames):
        v = controller(o)
        o = system.step(v)
        res.append(np.mean(system.residual**2))
    return float(np.mean(res[frames // 5 :]))


def test_policy_optimisation_beats_the_best_integrator_on_a_delayed_sinusoid():
    """Actor (EpisodeRunner) and learner (Trainer) exchange ReplayChunk and PolicyWeights messages
    over the fake bus in one process; after warm-up and training the closed-loop residual variance
    is well below the best integrator gain's on the same system."""
    best = np.inf
    for g in (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7):
        v = np.zeros(N_ACT)

        def integ(o, v=v, g=g):
            v[:] = v - g * o
            return v.copy()

        best = min(best, _run(DelayedLinearSystem(seed=2), 2000, integ))

    cfg = config.Config()
    cfg.control.gain, cfg.control.leak = 0.4, 1.0
    cfg.po4ao = _hp()
    net = FakeNetwork()
    k = Keys("alg")
    actor_bus, learner_bus = FakeBus(net, role="actor"), FakeBus(net, role="learner")
    replay_pub = actor_bus.publisher(k.replay, kind="reliable")
    replay_sub = learner_bus.subscribe(k.replay, kind="fifo")
    weights_pub = learner_bus.publisher(k.policy, kind="reliable")
    weights_sub = actor_bus.subscribe(k.policy, kind="fifo")

    runner = EpisodeRunner(cfg, MASK, np.eye(N_ACT), N_ACT)
    trainer = Trainer(cfg.po4ao, MASK, np.eye(N_ACT), N_ACT, leak=1.0, seed=0)
    system = DelayedLinearSystem(seed=2)
    o = system.reset()
    dm = _DM()
    residual = []
    episodes = cfg.po4ao.warmup_episodes + 14
    for _ in range(episodes * cfg.po4ao.episode_frames):
        o = system.step(dm.step(runner, o))
        residual.append(np.mean(system.residual**2))
        rec = runner.take_finished()
        if rec is None:
            continue
        rec.loop, rec.seq = "alg", rec.episode  # the runner's record is the chunk; its envelope is the sender's to stamp
        replay_pub.put(m.encode(rec))
        while (s := replay_sub.try_recv()) is not None:
            chunk = m.decode(s.payload, m.ReplayChunk, loop="alg", n_act=N_ACT)
            trainer.add_episode(chunk.obs, chunk.actions, chunk.warmup, frames=chunk.frames, flags=chunk.flags,
                                episode=chunk.episode)
        if trainer.warmup_done:
            while trainer.pretraining:  # the learner service runs these while the loop goes on
                trainer.train_cycle()
            for _ in range(3):
                stats = trainer.train_cycle()
            arch, tensors = trainer.policy_message()
            weights_pub.put(m.encode(m.PolicyWeights(loop="alg", policy_version=trainer.version, arch=arch, tensors=tensors,
                                                     trained_on_episode=trainer.trained_on_episode)))
        while (s := weights_sub.try_recv()) is not None:
            w = m.decode(s.payload, m.PolicyWeights, loop="alg")
            runner.offer_weights(w.arch, dict(w.tensors), w.policy_version, w.trained_on_episode)
    assert runner.policy_version > 0 and stats["dynamics_loss"] < 1.0
    last = float(np.mean(residual[-3 * cfg.po4ao.episode_frames :]))
    print(f"po4ao {last:.4f} vs best integrator {best:.4f} ({last / best:.2f}x), guard events {runner.guard_events}")
    assert last < 0.5 * best, (last, best, runner.guard_events)


def test_divergence_guard_hands_the_loop_to_the_integrator_until_weights_trained_on_the_tripped_episode():
    """A policy that pushes the DM away: once the observation power stays above guard_factor x the
    reference (the median of the unguarded episodes') for guard_frames frames, the integrator runs the
    rest of the episode (recording goes on), and the policy comes back only with a newer version
    trained on the episode that tripped it. An episode is closed by the first Obs of the next."""
    cfg = config.Config()
    cfg.po4ao = _hp(episode_frames=50, warmup_episodes=2, warmup_noise=0.0, guard_factor=5.0, guard_frames=3)
    runner = EpisodeRunner(cfg, MASK, np.eye(N_ACT), N_ACT)
    dm = _DM()
    quiet = 0.01 * np.ones(N_ACT)

    def episode(o: np.ndarray, controllers: list | None = None) -> m.ReplayChunk:
        """The rest of the open episode, then the first frame of the next (which closes it)."""
        for _ in range(49 if dm.frame else 50):
            dm.step(runner, o)
            if controllers is not None:
                controllers.append(runner.controller)
        dm.step(runner, quiet)
        return runner.take_finished()

    episode(quiet)
    episode(quiet)  # warm-up at a low observation power
    assert runner.phase == "policy" and runner.reference_power == pytest.approx(1e-4)
    trainer = Trainer(cfg.po4ao, MASK, np.eye(N_ACT), N_ACT, leak=cfg.control.leak)
    arch, tensors = trainer.policy_message()
    assert runner.offer_weights(arch, tensors, 1, trained_on_episode=1)
    rec = episode(quiet)  # weights that arrive mid-episode wait for its end: this one stays on the integrator
    assert rec is not None and rec.policy_version == 0 and runner.guard_events == 0  # the integrator ran it
    assert runner.controller == "po4ao" and runner.policy_version == 1  # swapped at the boundary
    loud = 10 * quiet  # power 100x the reference
    controllers: list = []
    rec = episode(loud, controllers)
    assert rec.episode == 3 and rec.policy_version == 1 and runner.guard_events == 1 and rec.obs.shape == (50, N_ACT)
    assert controllers[:2] == ["po4ao", "po4ao"] and controllers[2] == "integrator"  # third loud frame trips it
    assert runner.suspended_version == 1 and runner.tripped_episode == 3
    assert (rec.flags[:4] == m.FLAG_POLICY).all() and (rec.flags[4:] == m.FLAG_INTEGRATOR).all()
    rec = episode(quiet)  # next episode, no new version: still the integrator, however quiet
    assert rec.policy_version == 0 and runner.guard_events == 1 and runner.controller == "integrator"
    assert runner.offer_weights(arch, tensors, 2, trained_on_episode=2)  # newer, but not trained on episode 3
    episode(quiet)
    assert runner.policy_version == 2 and runner.controller == "integrator"
    assert runner.offer_weights(arch, tensors, 3, trained_on_episode=4)
    episode(quiet)
    assert runner.policy_version == 3 and runner.controller == "po4ao"  # the newer version is back in the loop


def test_trainer_refuses_short_episodes_and_trains_when_warmup_episodes_were_missed():
    hp = _hp(warmup_episodes=4)
    trainer = Trainer(hp, MASK, np.eye(N_ACT), N_ACT, leak=1.0)
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="shorter than a training window"):
        trainer.add_episode(rng.standard_normal((hp.history + 1, N_ACT)), rng.standard_normal((hp.history + 1, N_ACT)), True)
    trainer.add_episode(rng.standard_normal((50, N_ACT)), rng.standard_normal((50, N_ACT)), warmup=True)
    assert not trainer.warmup_done  # 1 of 4 warm-up episodes, no policy episode yet
    # the other warm-up episodes were lost (or came before this learner started): the actor has moved on
    trainer.add_episode(rng.standard_normal((50, N_ACT)), rng.standard_normal((50, N_ACT)), warmup=False)
    assert trainer.warmup_done
    assert np.isfinite(trainer.train_cycle()["dynamics_loss"])


def test_config_rejects_po4ao_settings_that_cannot_train():
    with pytest.raises(config.ConfigError, match="training window"):
        config.load("tiny", ["po4ao.episode_frames=10", "po4ao.history=16"])
    with pytest.raises(config.ConfigError, match="warmup_episodes"):
        config.load("tiny", ["po4ao.warmup_episodes=0"])
